"""The ``mcubed`` command line: ``run``, ``convert``, ``carve``, ``demo`` and ``evaluate``.

Every error caused by the input or the options (`mcubed.errors.McubedError`,
including bad option values) is printed as one line ``mcubed: error: ...`` on
stderr with exit status 2; an interrupt prints one line and exits with 130; any
other exception is a bug and is reported in one line with exit status 1
(``--debug`` shows the traceback). Outputs are only created once the input has
been validated, and each output folder is written atomically, so a failed or
interrupted command never leaves a partial folder behind.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import textwrap
import time
import traceback
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

from . import __version__
from .errors import McubedError, ParameterError

PROG = "mcubed"
#: Stages of `mcubed.pipeline.run` in the order they happen (for the summary).
STAGE_ORDER = ("surface", "split", "merge", "matching", "identification", "registration",
               "skeleton", "labelling")
#: What a result folder written by `mcubed.export.write_result` holds.
RESULT_FILES = frozenset({"motion.npz", "ellipsoids.npz", "skeleton.bvh", "subject.glb", "run.json", "report"})
#: What a demo subject folder holds.
DEMO_FILES = frozenset({"volumes.npz", "ground_truth.npz", "evaluation.json", "result"})
DEMO_DEFAULT_SUBJECTS = ("human", "robot_arm", "quadruped")
DEMO_DEFAULT_RESOLUTION = 128
#: The benchmark's length: in 60 frames (2.4 s) the arm's slowest axis turns
#: through less than half a cycle, too little motion to find all its joints.
DEMO_DEFAULT_FRAMES = 90


class UsageError(McubedError):
    """A command line that argparse rejects (unknown option, bad value, ...)."""


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one-line `UsageError` exceptions."""

    def error(self, message: str):  # type: ignore[override]
        sub = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        hint = f"see '{PROG} {sub} --help'" if sub else f"see '{PROG} --help'"
        raise UsageError(f"{message} ({hint})")


# --------------------------------------------------------------------------- option types


def _number(kind: Callable, text: str, name: str):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{name} must be {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
    return value


def _fraction(text: str) -> float:
    v = _number(float, text, "value")
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1 (exclusive), got {text}")
    return v


def _positive(text: str) -> float:
    v = _number(float, text, "value")
    if not v > 0.0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return v


def _non_negative(text: str) -> float:
    v = _number(float, text, "value")
    if v < 0.0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {text}")
    return v


def _int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    def parse(text: str) -> int:
        v = _number(int, text, "value")
        if v < low or (high is not None and v > high):
            span = f"at least {low}" if high is None else f"between {low} and {high}"
            raise argparse.ArgumentTypeError(f"must be an integer {span}, got {text}")
        return v

    parse.__name__ = "integer"
    return parse


def _subject_list(text: str) -> list[str]:
    from .synth.subjects import SUBJECTS

    names = [s.strip() for s in text.split(",") if s.strip()]
    if not names:
        raise argparse.ArgumentTypeError("give at least one subject")
    unknown = [s for s in names if s not in SUBJECTS]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown subject {unknown[0]!r} (choose from {', '.join(SUBJECTS)})")
    return list(dict.fromkeys(names))  # drop repeats, keep order


# --------------------------------------------------------------------------- parser

_RUN_EXAMPLES = """\
examples:
  mcubed run volumes.npz --out result/
  mcubed run frames/ --out result/                # folder of .npy frames + grid.json
  mcubed run volumes.npz --out result/ --matching paper --grouping seed --curve paper
  mcubed run volumes.npz --out result/ --split-fraction 0.02 --no-iterative --json

  mcubed run scan.nii.gz --out result/            # 4-D NIfTI (or NRRD, binvox frames)
  mcubed run horse.npz --out result/ --voxel-size 0.02   # mesh sequence, voxelised
  mcubed run stacks/ --out result/                # grid.json + per-frame slice images
  mcubed run frames/ --out result/ --dask tcp://head:8786  # per-frame stages on a cluster
  mcubed run studio/ --out result/ --resolution 128  # camera images, carved (mcubed carve --help)

INPUT is an .npz with occupancy [T, X, Y, Z] (bool or integer), origin [3],
voxel_size and optional fps and up, or a folder of per-frame .npy volumes with a
grid.json holding the same metadata (see the README, "Input contract"). Other
kinds are detected from the path: NRRD, NIfTI and binvox files (or folders of
them), a grid.json beside per-frame folders of slice images (PNG/TIFF) or
multi-page TIFFs, mesh sequences (.npz of vertices and faces, or a folder of per-frame
.obj/.ply/.off/.stl/.glb) and point clouds (.npz of points and point_offsets, or
a folder of per-frame .ply/.xyz), the last two voxelised (--voxel-size).
DIR receives motion.npz, ellipsoids.npz, skeleton.bvh, subject.glb (skinned,
animated glTF 2.0), run.json and report/index.html (see 'mcubed view DIR'); it
is written atomically (complete or not at all) and replaces an earlier result.
"""

_DEMO_EXAMPLES = """\
examples:
  mcubed demo                                   # human, robot_arm, quadruped into out/demo
  mcubed demo --subjects human --resolution 96 --frames 40
  mcubed demo --out /tmp/demo --json

For each subject, DIR/<subject>/ receives volumes.npz (the input),
ground_truth.npz, result/ (motion.npz, ellipsoids.npz, skeleton.bvh,
subject.glb, run.json, report/, as written by 'mcubed run') and evaluation.json (as printed by 'mcubed evaluate --json').
Each subject folder is written atomically.
"""

_EVALUATE_EXAMPLES = """\
examples:
  mcubed evaluate out/demo/human/result out/demo/human/ground_truth.npz
  mcubed evaluate result/motion.npz ground_truth.npz --json

OUT is a result folder (or its motion.npz); GROUND_TRUTH is a ground_truth.npz
as written by 'mcubed demo' (the synthetic generators).
"""


def build_parser() -> argparse.ArgumentParser:
    """The ``mcubed`` argument parser with its subcommands."""
    from .pipeline import Parameters

    d = Parameters()  # the defaults quoted in --help
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true",
                        help="show the traceback of an error")

    parser = _Parser(
        prog=PROG,
        description=textwrap.fill(
            "Marker-free model reconstruction and motion tracking from 3D voxel data "
            "(the M³ method and beyond): finds a subject's rigid bodies, skeleton and "
            "motion in a sequence of voxel volumes, with no body model given."),
        epilog="Run 'mcubed COMMAND --help' for the options and examples of a command.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        parents=[common],
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    # ---- run
    run = sub.add_parser(
        "run", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="find bodies, skeleton and motion in a volume sequence",
        description=textwrap.fill(
            "Run the pipeline (steps 1-4) on a voxel-volume sequence and write "
            "motion.npz, ellipsoids.npz and skeleton.bvh, then print a summary."),
        epilog=_RUN_EXAMPLES,
    )
    run.add_argument("input", metavar="INPUT", help="volume sequence, volume files, meshes or point clouds")
    run.add_argument("--out", "-o", metavar="DIR", required=True, help="output folder")
    _add_output_flags(run)
    _add_report_flag(run)
    _add_voxel_flags(run)
    fit = run.add_argument_group("step 1: ellipsoid fitting (split and merge stages)")
    fit.add_argument("--split-fraction", type=_fraction, metavar="F",
                     help=f"T_split as a fraction of the subject's largest radius (default {d.fit.split_fraction:g})")
    fit.add_argument("--merge-fraction", type=_fraction, metavar="F",
                     help="T_merge as the same fraction (default: the split fraction)")
    fit.add_argument("--min-error-voxels", type=_non_negative, metavar="V",
                     help=f"lower bound of both thresholds, voxels (default {d.fit.min_error_voxels:g})")
    fit.add_argument("--max-levels", type=_int_at_least(0, 20), metavar="N",
                     help=f"deepest level of the split tree (default {d.fit.max_levels}; the paper: about 7)")
    fit.add_argument("--min-points", type=_int_at_least(1), metavar="N",
                     help=f"shells with fewer than twice this many voxels are not split (default {d.fit.min_points})")
    fit.add_argument("--surface-fit", action="store_true",
                     help="fit the moments to surface voxels as the paper does "
                          "(default: to the solid voxels of each piece)")
    match = run.add_argument_group("step 2: ellipsoid matching")
    match.add_argument("--matching", choices=("track", "paper"),
                       help="'track' (default): partition each frame with the previous "
                            "ellipsoids; 'paper': split every frame and match, with the "
                            "duplicate-split and missing-merge repairs")
    match.add_argument("--match-iterations", type=_int_at_least(1, 100), metavar="N",
                       help=f"partition/refit rounds per frame for 'track' (default {d.match.iterations})")
    ident = run.add_argument_group("step 3: body-part identification")
    ident.add_argument("--grouping", choices=("linkage", "seed"),
                       help="'linkage' (default): average linkage on the rigidity integrals; "
                            "'seed': the paper's seed strategy")
    ident.add_argument("--curve", choices=("distance", "paper"),
                       help="'distance' (default): distance curves between paths; "
                            "'paper': curves between mean-subtracted paths")
    ident.add_argument("--noise-factor", type=_positive, metavar="K",
                       help=f"T_sp as a multiple of the estimated path noise (default {d.identify.noise_factor:g})")
    ident.add_argument("--t-sp", type=_positive, metavar="V",
                       help="fixed T_sp in voxels, instead of the one from the statistics")
    ident.add_argument("--no-iterative", action="store_true",
                       help="one pass of steps 1-3 (default: repeat them on each remainder "
                            "after removing the largest body)")
    ident.add_argument("--max-depth", type=_int_at_least(0, 20), metavar="N",
                       help=f"deepest level of that repetition (default {d.max_depth})")
    ident.add_argument("--no-refine", action="store_true",
                       help="skip the search for bodies identification missed")
    skel = run.add_argument_group("step 4: skeleton")
    skel.add_argument("--no-tracking", action="store_true",
                      help="do not track bodies that move over twice their thickness per frame "
                           "down the skeleton (mcubed.tracking)")
    skel.add_argument("--no-smoothing", action="store_true",
                      help="keep every frame's registered body poses as they are (default: "
                           "smooth them over time, the strength chosen by cross-validation)")
    skel.add_argument("--joints", choices=("motion", "paper"),
                      help="'motion' (default): joints fixed in both bodies, from their motion; "
                           "'paper': per-frame joints by axis growing")
    # ---- noise (robustness branch): specks the analysis ignores
    noise = run.add_argument_group("voxel noise")
    noise.add_argument("--speck-fraction", type=_non_negative, metavar="F",
                       help="ignore groups of occupied voxels smaller than this fraction of "
                            f"the frame's occupied voxels (default {d.speck_fraction:g}; 0: "
                            "analyse every voxel); every voxel is labelled either way")
    if hasattr(d, "workers"):
        perf = run.add_argument_group("performance")
        perf.add_argument("--workers", type=_int_at_least(1, 1024), metavar="N",
                          help="workers for the per-frame stages (threads; labelling on forked "
                               "processes), default all cores; results do not depend on it")
        perf.add_argument("--dask", metavar="ADDRESS",
                          help="run the per-frame stages on a dask.distributed cluster: a "
                               "scheduler address (tcp://host:8786), or 'local' / 'local:N' for "
                               "N worker processes here; results are identical to a local run")
    run.set_defaults(func=cmd_run)

    # ---- convert
    conv = sub.add_parser(
        "convert", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="write any input as a volume-sequence .npz (the input contract)",
        description=textwrap.fill(
            "Read any input mcubed runs on (volume files, meshes, point clouds; see "
            "'mcubed run --help') and write it as an .npz volume sequence."),
        epilog="examples:\n  mcubed convert scan.nrrd -o volumes.npz\n"
               "  mcubed convert meshes/ -o volumes.npz --voxel-size 0.01\n",
    )
    conv.add_argument("input", metavar="INPUT", help="volume files, meshes or point clouds")
    conv.add_argument("--out", "-o", metavar="FILE", required=True, help="the .npz to write")
    conv.add_argument("--quiet", "-q", action="store_true", help="print nothing")
    _add_voxel_flags(conv)
    conv.set_defaults(func=cmd_convert)

    # ---- carve (step 0: studio images to volumes)
    _add_carve_parser(sub, common)

    # ---- demo
    demo = sub.add_parser(
        "demo", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="render the built-in subjects, run the pipeline and score it",
        description=textwrap.fill(
            "Render built-in procedural subjects as voxel volumes with ground truth, "
            "run the pipeline on each with its default parameters, write the results "
            "and print how they score against the ground truth. Needs nothing but the "
            "package."),
        epilog=_DEMO_EXAMPLES,
    )
    demo.add_argument("--out", "-o", metavar="DIR", default=os.path.join("out", "demo"),
                      help="output folder (default: out/demo)")
    demo.add_argument("--subjects", type=_subject_list, metavar="LIST",
                      default=list(DEMO_DEFAULT_SUBJECTS),
                      help="comma-separated subjects (default: human,robot_arm,quadruped)")
    demo.add_argument("--resolution", type=_int_at_least(16, 512), metavar="N",
                      default=DEMO_DEFAULT_RESOLUTION,
                      help=f"voxels along each axis (default {DEMO_DEFAULT_RESOLUTION})")
    demo.add_argument("--frames", type=_int_at_least(2, 100000), metavar="N",
                      default=DEMO_DEFAULT_FRAMES,
                      help=f"frames per subject (default {DEMO_DEFAULT_FRAMES}, at 25 fps)")
    demo.add_argument("--seed", type=_int_at_least(0), metavar="N", default=0,
                      help="varies the subjects' motion (default 0)")
    _add_output_flags(demo)
    _add_report_flag(demo)
    demo.set_defaults(func=cmd_demo)

    # ---- evaluate
    ev = sub.add_parser(
        "evaluate", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="score a result against ground truth",
        description=textwrap.fill(
            "Score a result against the ground truth of a synthetic sequence: joints "
            "found within 5 voxels after optimal matching, joint errors, segmentation "
            "purity/coverage/F, bone-length variation."),
        epilog=_EVALUATE_EXAMPLES,
    )
    ev.add_argument("result", metavar="OUT", help="result folder or its motion.npz")
    ev.add_argument("ground_truth", metavar="GROUND_TRUTH", help="ground_truth.npz")
    ev.add_argument("--json", action="store_true", help="print the figures as JSON")
    ev.set_defaults(func=cmd_evaluate)
    _add_report_commands(sub, common)
    _add_synth_parser(sub, common)
    return parser


def _add_voxel_flags(p: argparse.ArgumentParser) -> None:
    from .inputs import DEFAULT_RESOLUTION

    g = p.add_argument_group("meshes, point clouds and camera studios")
    g.add_argument("--voxel-size", type=_positive, metavar="S",
                   help="voxel edge in the input's world units (default: the longest extent "
                        "over all frames / --resolution)")
    g.add_argument("--resolution", type=_int_at_least(8, 2048), metavar="N", default=DEFAULT_RESOLUTION,
                   help=f"voxels along the longest extent when no voxel size is given (default {DEFAULT_RESOLUTION})")
    g.add_argument("--fps", type=_positive, metavar="F",
                   help="frame rate for meshes, point clouds and NRRD/NIfTI/binvox files that record "
                        "none (default 15; a volume .npz or grid.json keeps its own)")
    g.add_argument("--up", type=int, choices=(0, 1, 2),
                   help="world up axis for the same inputs (default 2)")


def _voxel_options(args: argparse.Namespace):
    from .inputs import VoxelOptions

    return VoxelOptions(voxel_size=args.voxel_size, resolution=args.resolution, fps=args.fps, up=args.up)


def _add_output_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("output")
    g.add_argument("--quiet", "-q", action="store_true",
                   help="no progress bars and no printed summary (with --json: only the JSON)")
    g.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")


def parameters_from_args(args: argparse.Namespace):
    """`Parameters` from the defaults and the options given."""
    from .pipeline import Parameters

    p = Parameters()
    fit = {k: v for k, v in {
        "split_fraction": args.split_fraction,
        "merge_fraction": args.merge_fraction,
        "min_error_voxels": args.min_error_voxels,
        "max_levels": args.max_levels,
        "min_points": args.min_points,
    }.items() if v is not None}
    if args.surface_fit:
        fit["solid"] = False
    match = {k: v for k, v in {"method": args.matching, "iterations": args.match_iterations}.items()
             if v is not None}
    ident = {k: v for k, v in {"grouping": args.grouping, "curve": args.curve,
                               "noise_factor": args.noise_factor, "t_sp": args.t_sp}.items()
             if v is not None}
    top = {}
    if args.joints is not None:
        top["joints"] = args.joints
    if args.no_iterative:
        top["iterative"] = False
    if args.max_depth is not None:
        top["max_depth"] = args.max_depth
    if getattr(args, "workers", None) is not None:
        top["workers"] = args.workers
    if args.no_refine:
        top["refine"] = replace(p.refine, enabled=False)
    if args.no_tracking:
        top["tracking"] = replace(p.tracking, enabled=False)
    if args.no_smoothing:
        top["smoothing"] = False
    # noise (robustness branch)
    if getattr(args, "speck_fraction", None) is not None:
        top["speck_fraction"] = args.speck_fraction
    p = replace(p, fit=replace(p.fit, **fit), match=replace(p.match, **match),
                identify=replace(p.identify, **ident), **top)
    p.validate()
    return p


# --------------------------------------------------------------------------- output folders


def check_output_folder(path: Path, allowed: frozenset[str], what: str) -> None:
    """Refuse, before any work, an output location that cannot or must not be replaced.

    The output folder is replaced as a whole when the new one is complete, so it
    must not be a file, must not hold anything but an earlier output (``allowed``
    names; hidden leftovers of interrupted writes are ignored), and its nearest
    existing ancestor must be writable.
    """
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise McubedError(f"{path}: exists and is not a folder")
        others = sorted(p.name for p in path.iterdir()
                        if p.name not in allowed and not p.name.startswith("."))
        if others:
            raise McubedError(
                f"{path}: folder holds files that are not {what} ({', '.join(others[:3])}"
                f"{', ...' if len(others) > 3 else ''}); choose an empty or new folder")
        if not os.access(path.parent if str(path.parent) else ".", os.W_OK):
            raise McubedError(f"{path.parent}: folder is not writable")
        return
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise McubedError(f"{parent}: exists and is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise McubedError(f"{parent}: folder is not writable")


def _same_or_inside(a: Path, b: Path) -> bool:
    """Whether ``a`` is ``b`` or inside it (after resolving links)."""
    try:
        a, b = a.resolve(), b.resolve()
    except OSError:
        return False
    return a == b or b in a.parents


# --------------------------------------------------------------------------- summaries


def _stage_rows(timings: dict[str, float]) -> list[str]:
    known = [s for s in STAGE_ORDER if s in timings]
    return known + sorted(s for s in timings if s not in STAGE_ORDER)


def run_summary(result, input_path: Path, out_dir: Path, read_seconds: float,
                run_seconds: float, write_seconds: float) -> dict:
    """The figures ``mcubed run`` prints, as a JSON-able dict."""
    n = result.n_frames
    grid = result.grid
    parents = [int(p) for p in result.joint_parents]
    names = list(result.joint_names)
    stages = {s: {"seconds": float(result.timings[s]),
                  "ms_per_frame": 1000.0 * float(result.timings[s]) / n}
              for s in _stage_rows(result.timings)}
    total = read_seconds + run_seconds + write_seconds
    return {
        "input": str(input_path),
        "output": str(out_dir),
        "files": sorted(p.name for p in out_dir.iterdir()) if out_dir.is_dir() else [],
        "frames": n,
        "grid_shape": list(grid.shape),
        "voxel_size": grid.voxel_size,
        "fps": grid.fps,
        "n_bodies": result.n_bodies,
        "bodies": list(result.body_names),
        "n_joints": len(names),
        "joints": [{"name": names[j], "body": result.body_names[j],
                    "parent": names[parents[j]] if parents[j] >= 0 else None}
                   for j in range(len(names))],
        "stages": stages,
        "pipeline_seconds": run_seconds,
        "read_seconds": read_seconds,
        "write_seconds": write_seconds,
        "total_seconds": total,
        "total_ms_per_frame": 1000.0 * total / n,
    }


def format_run_summary(s: dict) -> str:
    """Human-readable form of `run_summary`."""
    shape = "×".join(str(v) for v in s["grid_shape"])
    lines = [
        f"{s['input']}: {s['frames']} frames of {shape} voxels "
        f"(voxel size {s['voxel_size']:g}, {s['fps']:g} fps)",
        f"wrote {s['output']}/ ({', '.join(s['files'])})",
        "",
        f"bodies  {s['n_bodies']}",
        f"joints  {s['n_joints']} (joint <- parent joint)",
    ]
    width = max(len(j["name"]) for j in s["joints"]) if s["joints"] else 4
    for j in s["joints"]:
        lines.append(f"  {j['name']:<{width}}  " + (f"<- {j['parent']}" if j["parent"] else "(root)"))
    lines += ["", f"{'time per stage':<16}{'s':>9}{'ms/frame':>11}"]
    n = s["frames"]

    def row(label: str, seconds: float) -> str:
        return f"  {label:<14}{seconds:9.2f}{1000.0 * seconds / n:11.1f}"

    lines.append(row("reading", s["read_seconds"]))
    for stage, v in s["stages"].items():
        lines.append(row(stage, v["seconds"]))
    lines.append(row("writing", s["write_seconds"]))
    lines.append(row("total", s["total_seconds"]))
    return "\n".join(lines)


def _print_json(data) -> None:
    json.dump(data, sys.stdout, indent=2, default=_json_default)
    sys.stdout.write("\n")


def _json_default(o):
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


# --------------------------------------------------------------------------- commands


def cmd_run(args: argparse.Namespace) -> int:
    from .export import write_result
    from .inputs import open_input
    from .pipeline import run

    params = parameters_from_args(args)
    input_path = Path(args.input)
    out_dir = Path(args.out)
    # Everything is checked before the (long) run and before anything is created.
    check_output_folder(out_dir, RESULT_FILES, "an mcubed result")
    if input_path.exists() and _same_or_inside(input_path, out_dir):
        raise McubedError(f"{out_dir}: the output folder would replace the input {input_path}")
    start = time.perf_counter()
    volumes = open_input(input_path, _voxel_options(args))
    read_seconds = time.perf_counter() - start
    start = time.perf_counter()
    if getattr(args, "dask", None):
        from .parallel import DaskEngine

        with DaskEngine(args.dask) as engine:
            result = run(volumes, params, show_progress=not args.quiet, engine=engine)
    else:
        result = run(volumes, params, show_progress=not args.quiet)
    run_seconds = time.perf_counter() - start
    start = time.perf_counter()
    write_result(result, out_dir, volumes=volumes, report=not args.no_report, show_progress=not args.quiet)
    write_seconds = time.perf_counter() - start
    summary = run_summary(result, input_path, out_dir, read_seconds, run_seconds, write_seconds)
    if args.json:
        _print_json(summary)
    elif not args.quiet:
        print(format_run_summary(summary))
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    import numpy as np

    from .inputs import input_kind, open_input
    from .volumes import save_volumes

    input_path, out = Path(args.input), Path(args.out)
    if out.suffix.lower() != ".npz":
        raise McubedError(f"{out}: the output must be an .npz file")
    if out.is_dir():
        raise McubedError(f"{out}: is a folder")
    if input_path.exists() and out.resolve() == input_path.resolve():
        raise McubedError(f"{out}: would overwrite the input")
    kind = input_kind(input_path)
    volumes = open_input(input_path, _voxel_options(args), kind)
    occupancy = np.empty((volumes.n_frames,) + volumes.grid.shape, dtype=bool)
    for t in range(volumes.n_frames):
        occupancy[t] = volumes.frame(t)
    save_volumes(out, occupancy, volumes.grid)
    if not args.quiet:
        g = volumes.grid
        print(f"{input_path} ({kind}) -> {out}: {volumes.n_frames} frames of "
              f"{'×'.join(map(str, g.shape))} voxels of {g.voxel_size:g}, origin {list(g.origin)}, "
              f"fps {g.fps:g}, up {g.up}")
    return 0


# --------------------------------------------------------------------------- carve (step 0)

_CARVE_EXAMPLES = """\
examples:
  mcubed carve studio/ -o volumes.npz
  mcubed carve studio/ -o frames/ --resolution 256         # folder of .npy frames + grid.json
  mcubed carve studio/ -o volumes.npz --grid=-1,-1,0,0.02,100,100,100 --masks-out masks/
  mcubed run studio/ --out result/                         # images to BVH in one go

STUDIO is a folder with the calibration (cameras.json, calibration/<camera>.yml
|.xml|.txt or calibration.yml), images/<camera>/<frame>.png (or images/<camera>.mp4),
optional masks/<camera>/<frame>.png and background/<camera>.png (see the README,
"Studio data set"). OUT ending in .npz is one archive (the input contract); any
other OUT is a folder of per-frame .npy volumes beside a grid.json, written frame
by frame (for long sequences). --grid fixes the grid: the centre of voxel
(0, 0, 0), the voxel size and the voxel counts; without it the grid is fitted
around the subject with --resolution voxels along its longest axis (write
--grid=X,... with '=' when X is negative).
"""


def _add_carve_parser(sub, common) -> None:
    from .studio.hull_sequence import DEFAULT_RESOLUTION

    carve = sub.add_parser(
        "carve", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="carve a studio's camera images into a volume sequence (visual hulls)",
        description=textwrap.fill(
            "Step 0: take silhouettes from a studio's calibrated, synchronised camera "
            "images (background subtraction, or the studio's own masks) and carve their "
            "visual hull on a voxel grid, frame by frame; write the volumes as the "
            "pipeline's input."),
        epilog=_CARVE_EXAMPLES,
    )
    carve.add_argument("studio", metavar="STUDIO", help="studio folder")
    carve.add_argument("--out", "-o", metavar="OUT", required=True,
                       help="volumes.npz, or a folder for per-frame .npy volumes")
    carve.add_argument("--grid", metavar="X,Y,Z,VOXEL_SIZE,NX,NY,NZ",
                       help="the grid: centre of voxel (0, 0, 0), voxel size, voxels per axis")
    carve.add_argument("--resolution", type=_int_at_least(8, 2048), metavar="N",
                       default=DEFAULT_RESOLUTION,
                       help=f"voxels along the longest axis of a fitted grid (default {DEFAULT_RESOLUTION})")
    carve.add_argument("--voxel-size", type=_positive, metavar="S",
                       help="instead: the voxel edge of a fitted grid, in the cameras' world units")
    carve.add_argument("--space-carving", action="store_true",
                       help="carve each visual hull further by colour consistency across the views "
                            "that see a voxel (removes phantom volume; a few seconds per frame)")
    carve.add_argument("--masks-out", metavar="DIR",
                       help="also write the silhouettes as DIR/<camera>/<frame>.png")
    carve.add_argument("--quiet", "-q", action="store_true", help="print nothing")
    carve.set_defaults(func=cmd_carve)


def cmd_carve(args: argparse.Namespace) -> int:
    from .studio.dataset import open_studio
    from .studio.hull_sequence import CarveOptions, parse_grid, write_carved

    out = Path(args.out)
    studio_path = Path(args.studio)
    if studio_path.exists() and (_same_or_inside(out, studio_path) or _same_or_inside(studio_path, out)):
        raise McubedError(f"{out}: the output would overwrite the studio {studio_path}")
    if out.suffix.lower() == ".npz":
        if out.is_dir():
            raise McubedError(f"{out}: is a folder")
    else:
        _check_frames_folder(out)
    masks_out = Path(args.masks_out) if args.masks_out else None
    if masks_out is not None and studio_path.exists() and (
            _same_or_inside(masks_out, studio_path) or _same_or_inside(masks_out, out)):
        raise McubedError(f"{masks_out}: the masks would be written inside the studio or the volumes")
    grid = parse_grid(args.grid) if args.grid else None  # checked before any work
    studio = open_studio(studio_path)
    if masks_out is not None:
        check_output_folder(masks_out, frozenset(studio.names), "silhouettes of this studio")
    if grid is not None:
        grid = parse_grid(args.grid, studio.fps, studio.up)
    start = time.perf_counter()
    summary = write_carved(studio, out, CarveOptions(grid=grid, resolution=args.resolution,
                                                        voxel_size=args.voxel_size,
                                                        space_carving=args.space_carving),
                           masks_out=masks_out, show_progress=not args.quiet)
    seconds = time.perf_counter() - start
    if not args.quiet:
        g = summary["grid"]
        print(f"{studio_path} ({len(studio.cameras)} cameras) -> {out}: {summary['frames']} frames of "
              f"{'×'.join(map(str, g.shape))} voxels of {g.voxel_size:g}, origin "
              f"{[round(v, 6) for v in g.origin]}, fps {g.fps:g}, up {g.up}; "
              f"{summary['occupied_mean']:.0f} occupied voxels per frame; {seconds:.1f} s "
              f"({1000 * summary['carve_seconds'] / summary['frames']:.0f} ms/frame carving)"
              + (f"; silhouettes in {masks_out}/" if masks_out else ""))
    if summary["empty_frames"]:
        empty = summary["empty_frames"]
        print(f"{PROG}: warning: {len(empty)} frame(s) have an empty visual hull (first: frame "
              f"{empty[0]}); 'mcubed run' refuses empty frames", file=sys.stderr)
    return 0


def _check_frames_folder(out: Path) -> None:
    """A folder output of `mcubed carve` may replace only an earlier one (.npy frames
    and grid.json)."""
    if out.exists() and out.is_dir():
        others = sorted(p.name for p in out.iterdir() if not p.name.startswith(".")
                        and p.name != "grid.json" and p.suffix.lower() != ".npy")
        if others:
            raise McubedError(f"{out}: folder holds files that are not per-frame volumes "
                              f"({', '.join(others[:3])}); choose an empty or new folder")
    check_output_folder(out, frozenset(p.name for p in out.iterdir()) if out.is_dir() else frozenset(),
                        "per-frame volumes")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import evaluate, evaluation_dict, format_evaluation

    ev = evaluate(args.result, args.ground_truth)
    if args.json:
        _print_json(evaluation_dict(ev))
    else:
        print(format_evaluation(ev))
    return 0


def demo_subject(name: str, out_dir: Path, resolution: int, frames: int, seed: int,
                 show_progress: bool, report: bool = True) -> dict:
    """Render, run, write and score one built-in subject into ``out_dir`` (atomically).

    Returns the figures of the demo summary (JSON-able).
    """
    from .evaluate import evaluate, evaluation_dict, headline_figures
    from .export import write_result
    from .output import atomic_directory, atomic_file
    from .pipeline import run
    from .synth.render import write_sequence
    from .synth.subjects import SUBJECTS
    from .volumes import open_volumes

    start = time.perf_counter()
    seq = SUBJECTS[name](n_frames=frames, seed=seed)
    with atomic_directory(out_dir) as tmp:
        volumes_path, gt_path = write_sequence(seq, tmp, resolution=resolution)
        render_seconds = time.perf_counter() - start
        volumes = open_volumes(volumes_path)
        start = time.perf_counter()
        result = run(volumes, show_progress=show_progress)
        run_seconds = time.perf_counter() - start
        write_result(result, tmp / "result", volumes=volumes, report=report, show_progress=show_progress,
                     title=f"mcubed demo: {name}")
        ev = evaluate(tmp / "result", gt_path)
        ev.result = str(out_dir / "result" / "motion.npz")
        ev.ground_truth = str(out_dir / "ground_truth.npz")
        evd = evaluation_dict(ev)
        with atomic_file(tmp / "evaluation.json") as f:
            f.write_text(json.dumps(evd, indent=2) + "\n")
        n_voxels = int(volumes.frame(0).sum())
    return {
        "subject": name,
        "output": str(out_dir),
        "frames": result.n_frames,
        "resolution": resolution,
        "voxel_size": result.grid.voxel_size,
        "voxels_frame0": n_voxels,
        "bodies": result.n_bodies,
        **headline_figures(ev),
        "render_seconds": render_seconds,
        "pipeline_seconds": run_seconds,
        "pipeline_ms_per_frame": 1000.0 * run_seconds / result.n_frames,
        "stages": {s: float(v) for s, v in result.timings.items()},
    }


def format_demo_row(r: dict) -> str:
    def f(v, spec=".2f"):
        return "n/a" if v is None else format(v, spec)

    missed = f"  missed: {', '.join(r['missed'])}" if r["missed"] else ""
    return (
        f"{r['subject']:<10} bodies {r['bodies']:2d} (true {r['true_bodies']:2d})  "
        f"joints found {r['joints_found']}/{r['joints_true']}  key {r['key_found']}/{r['key_true']}  "
        f"mean error {f(r['mean_error_voxels'])} voxels = {f(r['mean_error_m'], '.3f')} m  "
        f"segmentation F {f(r['f_measure'], '.3f')}  "
        f"time {r['pipeline_seconds']:.1f} s ({r['pipeline_ms_per_frame']:.0f} ms/frame)"
        f"{missed}"
    )


def cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    # The demo folder itself may hold anything of earlier demos (other subjects);
    # each subject folder is replaced as a whole, so it must hold only a demo's files.
    if out.exists() and not out.is_dir():
        raise McubedError(f"{out}: exists and is not a folder")
    for name in args.subjects:
        check_output_folder(out / name, DEMO_FILES, "an mcubed demo")
    start = time.perf_counter()
    rows = []
    quiet_text = args.quiet or args.json
    if not quiet_text:
        print(f"mcubed demo: {', '.join(args.subjects)} at {args.resolution}³ voxels, "
              f"{args.frames} frames each -> {out}/", flush=True)
    for name in args.subjects:
        args.interrupt_note = (f"{out / name} was not written"
                               + (f"; finished subjects are in {out}" if rows else ""))
        row = demo_subject(name, out / name, args.resolution, args.frames, args.seed,
                           show_progress=not args.quiet, report=not args.no_report)
        rows.append(row)
        if not quiet_text:
            print(format_demo_row(row), flush=True)
    total = time.perf_counter() - start
    if args.json:
        _print_json({"output": str(out), "resolution": args.resolution, "frames": args.frames,
                     "subjects": rows, "total_seconds": total})
    elif not args.quiet:
        print(f"total {total:.1f} s; results in {out}/<subject>/result/, scores in "
              f"{out}/<subject>/evaluation.json (mcubed evaluate {out}/{args.subjects[0]}/result "
              f"{out}/{args.subjects[0]}/ground_truth.npz)")
    return 0


# --------------------------------------------------------------------------- synth (synthetic studio)
#: What a studio folder written by `mcubed.studio.render.render_studio` holds.
STUDIO_FILES = frozenset({"cameras.json", "images", "masks", "background", "ground_truth.npz", "solid"})
SYNTH_DEFAULT_FRAMES = 30

_SYNTH_EXAMPLES = """\
examples:
  mcubed synth out/studio_human --subject human               # 8 cameras, 640x480, 30 frames
  mcubed synth out/studio_arm --subject robot_arm --cameras 12 --size 320x240 --frames 10
  mcubed synth out/studio_walk --bvh ../shared/data/cmu_131_01_walk.bvh --frames 60
  mcubed synth out/studio_horse --mesh ../shared/data/horse_gallop_mesh_sequence.npz --up 1
  mcubed synth out/studio_again --subject quadruped --calibration out/studio_human/cameras.json
  mcubed synth out/studio_shadow --subject human --shadow     # soft shadow on the floor

OUT_DIR receives cameras.json, images/<cam>/<frame:06d>.png (colour),
masks/<cam>/<frame:06d>.png (exact silhouettes), background/<cam>.png (the
empty studio), ground_truth.npz (joints, body transforms, body label per voxel)
and solid/ (the exact solid volume per frame, a volume folder 'mcubed run'
reads). The folder is written atomically and replaces an earlier studio there.
"""


def _image_size(text: str) -> tuple[int, int]:
    parts = text.lower().replace("×", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, not {text!r}") from None
    if not (8 <= w <= 16384 and 8 <= h <= 16384):
        raise argparse.ArgumentTypeError(f"image size {w}x{h} out of range (8 to 16384 pixels a side)")
    return w, h


def _add_synth_parser(sub, common) -> None:
    from .synth.subjects import SUBJECTS

    syn = sub.add_parser(
        "synth", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="render a synthetic multi-camera studio data set with ground truth",
        description=textwrap.fill(
            "Render a studio data set: colour images of a textured moving subject in a "
            "textured studio seen by calibrated cameras, exact silhouettes, the empty "
            "background, and the ground truth (joints, body label per voxel, the exact "
            "solid volume). The subject is a BVH motion dressed in capsules, an "
            "animated mesh, or a built-in procedural subject."),
        epilog=_SYNTH_EXAMPLES,
    )
    syn.add_argument("out", metavar="OUT_DIR", help="studio folder to write")
    src = syn.add_mutually_exclusive_group(required=True)
    src.add_argument("--bvh", metavar="FILE", help="a BVH motion, dressed in capsules sized from its bones")
    src.add_argument("--mesh", metavar="FILE.npz", help="a mesh sequence: vertices [T, V, 3] + faces [F, 3]")
    src.add_argument("--subject", choices=tuple(SUBJECTS), help="a built-in procedural subject")
    cams = syn.add_mutually_exclusive_group()
    cams.add_argument("--cameras", type=_int_at_least(1, 256), metavar="N", default=8,
                      help="cameras in a ring around the motion (default 8)")
    cams.add_argument("--calibration", metavar="cameras.json", help="use these cameras instead of a ring")
    syn.add_argument("--size", type=_image_size, metavar="WxH",
                     help="image size (default 640x480; with --calibration: rescale its cameras)")
    syn.add_argument("--frames", type=_int_at_least(1, 1000000), metavar="N",
                     help=f"frames to render (default: all of a BVH or mesh, "
                          f"{SYNTH_DEFAULT_FRAMES} of a procedural subject)")
    syn.add_argument("--every", type=_int_at_least(1, 10000), metavar="K",
                     help="keep every K-th frame of the source (default 4 for a BVH, i.e. 120 -> 30 fps; else 1)")
    syn.add_argument("--voxel-size", type=_positive, metavar="V",
                     help="ground-truth voxel edge, world units (default: the subject's extent / 96)")
    syn.add_argument("--up", type=int, choices=(0, 1, 2),
                     help="world up axis of a BVH (default 1) or mesh (default 2)")
    syn.add_argument("--seed", type=_int_at_least(0), metavar="N", default=0,
                     help="seeds the sensor noise and a procedural subject's motion (default 0)")
    syn.add_argument("--shadow", action="store_true",
                     help="cast the subject's soft shadow on the floor (background/ stays unshadowed)")
    _add_output_flags(syn)
    syn.set_defaults(func=cmd_synth)


def synth_subject(args: argparse.Namespace):
    """The `StudioSubject` the options of ``mcubed synth`` describe."""
    from .errors import InputError
    from .studio.render import mesh_subject, model_subject
    from .synth.model import SyntheticSequence

    if args.subject is not None:
        from .synth.subjects import SUBJECTS

        every = args.every or 1
        n = (args.frames or SYNTH_DEFAULT_FRAMES) * every
        seq = SUBJECTS[args.subject](n_frames=n, seed=args.seed)
        seq = SyntheticSequence(seq.model, seq.body_transforms[::every], seq.fps / every)
        return model_subject(seq)
    if args.bvh is not None:
        from .bvh import read_bvh
        from .synth.bvh_body import bvh_model

        motion = read_bvh(args.bvh)
        try:
            seq = bvh_model(motion, frame_step=args.every or 4, up=1 if args.up is None else args.up,
                            name=Path(args.bvh).stem)
        except ValueError as exc:
            raise InputError(args.bvh, str(exc)) from None
        seq = SyntheticSequence(seq.model, seq.body_transforms[: args.frames], seq.fps)
        return model_subject(seq)
    from .mesh_files import MeshSequence, load_mesh_sequence

    ms = load_mesh_sequence(args.mesh)
    every = args.every or 1
    v = ms.vertices[::every][: args.frames]
    ms = MeshSequence(vertices=v, faces=ms.faces, fps=ms.fps / every)
    return mesh_subject(ms, up=2 if args.up is None else args.up, name=Path(args.mesh).stem)


def cmd_synth(args: argparse.Namespace) -> int:
    from .studio.cameras import read_cameras_json
    from .studio.render import render_studio

    out = Path(args.out)
    check_output_folder(out, STUDIO_FILES, "an mcubed studio")
    cameras = None
    if args.calibration is not None:
        cameras, _ = read_cameras_json(args.calibration)
        if args.size is not None:
            cameras = [c.with_size(*args.size) for c in cameras]
    subject = synth_subject(args)
    start = time.perf_counter()
    s = render_studio(subject, out, cameras=cameras, n_cameras=args.cameras,
                      size=args.size or (640, 480), voxel_size=args.voxel_size, seed=args.seed,
                      shadow=args.shadow, show_progress=not args.quiet)
    total = time.perf_counter() - start
    summary = {"output": str(out), "subject": subject.name, "cameras": s.cameras,
               "width": s.width, "height": s.height, "frames": s.frames,
               "grid_shape": list(s.grid_shape), "voxel_size": s.voxel_size,
               "seconds": total, "seconds_per_frame": total / max(s.frames, 1)}
    if args.json:
        _print_json(summary)
    elif not args.quiet:
        print(f"mcubed synth: {subject.name}, {s.cameras} cameras {s.width}×{s.height}, "
              f"{s.frames} frames -> {out}/ (ground truth on {'×'.join(map(str, s.grid_shape))} "
              f"voxels of {s.voxel_size:.4g}) in {total:.1f} s ({total / max(s.frames, 1):.2f} s/frame)")
    return 0


# --------------------------------------------------------------------------- entry point


def _one_line(text: str) -> str:
    return " ".join(str(text).split()) or "(no message)"


# --------------------------------------------------------------------------- report and view


_REPORT_EXAMPLES = """\
examples:
  mcubed report result/                              # result/report/index.html
  mcubed report out/demo/human/result --input out/demo/human/volumes.npz
  mcubed view result/                                # then open the printed address

The report is one self-contained HTML page (three.js embedded, no network): a
3D viewer with a timeline (voxels, the ellipsoids of each stage coloured by
body, the skeleton), the distance curves and rigidity integrals against T_sp,
ellipsoids per frame through the repairs, bone lengths, time per stage and a
summary table. 'mcubed run' and 'mcubed demo' write it unless --no-report.
"""

_VIEW_EXAMPLES = """\
examples:
  mcubed view result/                 # serves result/report/ on http://127.0.0.1:PORT/
  mcubed view result/report --port 8000

Serves the report on localhost only and prints its address; Ctrl-C stops it.
"""


def _add_report_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-report", action="store_true",
                   help="do not write report/index.html (the HTML report) into the result")


def _add_report_commands(sub, common) -> None:
    rep = sub.add_parser(
        "report", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="write the HTML report of a result folder",
        description=textwrap.fill(
            "Write DIR/report/index.html, a self-contained offline page about the "
            "result in DIR: 3D viewer with timeline, figures and summary."),
        epilog=_REPORT_EXAMPLES,
    )
    rep.add_argument("result", metavar="DIR", help="a result folder written by 'mcubed run'")
    rep.add_argument("--input", metavar="INPUT",
                     help="the run's input, whose surface voxels the viewer draws (default: "
                          "the input run.json records, if it is still there)")
    rep.add_argument("--quiet", "-q", action="store_true", help="do not print the report's path")
    _add_voxel_flags(rep)
    rep.set_defaults(func=cmd_report)
    view = sub.add_parser(
        "view", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="serve a result's HTML report on localhost",
        description="Serve DIR/report (or DIR, if it holds index.html) over HTTP on 127.0.0.1.",
        epilog=_VIEW_EXAMPLES,
    )
    view.add_argument("result", metavar="DIR", help="a result folder, or its report folder")
    view.add_argument("--port", type=_int_at_least(0, 65535), metavar="N", default=0,
                      help="port to listen on (default: any free port)")
    view.set_defaults(func=cmd_view)


def cmd_report(args: argparse.Namespace) -> int:
    from .report import write_report

    from .inputs import open_input
    from .report.data import recorded_input

    result_dir = Path(args.result)
    source = Path(args.input) if args.input else recorded_input(result_dir)
    volumes = open_input(source, _voxel_options(args)) if source is not None else None
    out = write_report(result_dir, volumes, show_progress=not args.quiet)
    if not args.quiet:
        print(out / "index.html")
    return 0


def report_folder(path: Path) -> Path:
    """The report folder of a result folder (or the folder itself if it is one)."""
    from .errors import InputError

    if (path / "index.html").is_file():
        return path
    if (path / "report" / "index.html").is_file():
        return path / "report"
    if not path.is_dir():
        raise InputError(path, "no such folder")
    raise InputError(path, "holds no report (index.html); write one with 'mcubed report DIR'")


def cmd_view(args: argparse.Namespace) -> int:
    from .report import serve

    folder = report_folder(Path(args.result))

    def announce(url: str) -> None:
        print(f"serving {folder} at {url} (Ctrl-C to stop)", flush=True)

    try:
        serve(folder, port=args.port, announce=announce)
    except OSError as exc:
        raise McubedError(f"port {args.port}: cannot listen ({exc.strerror or exc})") from None
    except KeyboardInterrupt:
        return 0
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``mcubed`` command line; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    for stream in (sys.stdout, sys.stderr):
        # A terminal or pipe that cannot show "³" or "×" must not turn a result
        # into an internal error.
        if hasattr(stream, "reconfigure"):
            try:
                stream.reconfigure(errors="replace")
            except (ValueError, OSError):
                pass
    parser = build_parser()
    args: argparse.Namespace | None = None
    # SIGTERM (a scheduler or 'kill' stopping the run) ends it like Ctrl-C: the
    # output being written is removed and the run says so.
    previous = _catch_sigterm()
    try:
        try:
            args = parser.parse_args(argv)
        except SystemExit as exc:  # --help and --version
            return int(exc.code or 0) if not isinstance(exc.code, str) else 2
        if getattr(args, "func", None) is None:
            parser.print_help(sys.stderr)
            return 2
        # (--debug before the command is shadowed by the subcommand's default.)
        debug = debug or args.debug
        return int(args.func(args) or 0)
    except McubedError as exc:
        if debug:
            traceback.print_exc()
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, _Terminated) as exc:
        if debug:
            traceback.print_exc()
        note = getattr(args, "interrupt_note", "no output written")
        print(f"{PROG}: {'terminated' if isinstance(exc, _Terminated) else 'interrupted'}; {note}",
              file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130
    except BrokenPipeError:
        # The reader of stdout went away (e.g. '| head'): not an error of ours.
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 1
    except Exception as exc:  # a bug: one line, the traceback only on request
        if debug:
            traceback.print_exc()
        print(f"{PROG}: internal error: {type(exc).__name__}: {_one_line(exc)} "
              f"(run with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class _Terminated(BaseException):
    """SIGTERM arrived (a BaseException, like KeyboardInterrupt, so that only the
    clean-up code sees it)."""


def _catch_sigterm():
    """Turn SIGTERM into `_Terminated` (in the main thread only); returns the
    previous handler, or None where signals cannot be set."""

    def handler(signum, frame):
        raise _Terminated()

    try:
        return signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError, AttributeError):  # not the main thread, or no SIGTERM
        return None


__all__ = ["ParameterError", "UsageError", "build_parser", "main", "parameters_from_args"]
