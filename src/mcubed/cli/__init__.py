"""The ``mcubed`` command line: ``run``, ``convert``, ``carve``, ``demo``, ``evaluate``,
``report``, ``view`` and ``synth``.

The parser and the entry point are here; each command lives in the module of
its kind (`run`: run and convert; `studio`: carve and synth; `demo`: demo and
evaluate; `report`: report and view), the shared option types and checks in
`options`.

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
import os
import signal
import sys
import textwrap
import traceback
from typing import Sequence

from .. import __version__
from ..errors import McubedError, ParameterError
from ..output import clear_interruption, interrupt
from .demo import (
    _DEMO_EXAMPLES,
    _EVALUATE_EXAMPLES,
    DEMO_DEFAULT_FRAMES,
    DEMO_DEFAULT_RESOLUTION,
    DEMO_DEFAULT_SUBJECTS,
    cmd_demo,
    cmd_evaluate,
)
from .options import (
    PROG,
    UsageError,
    _add_output_flags,
    _add_voxel_flags,
    _fraction,
    _int_at_least,
    _non_negative,
    _one_line,
    _Parser,
    _positive,
    subject_list,
    parameters_from_args,
)
from .report import _add_report_commands, _add_report_flag
from .run import _RUN_EXAMPLES, cmd_convert, cmd_run
from .studio import _add_carve_parser, _add_synth_parser


def build_parser() -> argparse.ArgumentParser:
    """The ``mcubed`` argument parser with its subcommands."""
    from ..pipeline import Parameters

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
    match.add_argument("--match-distance", choices=("euclidean", "mahalanobis"),
                       help="centre distance of the 'paper' matching: 'euclidean' (default, the "
                            "paper's) or 'mahalanobis' (in the previous ellipsoid's shape, the "
                            "paper's future work)")
    match.add_argument("--match-predict", action="store_true",
                       help="'paper' matching against the previous ellipsoids moved on by their "
                            "velocity (the 'track' default always predicts)")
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
    ident.add_argument("--no-hidden-parts", action="store_true",
                       help="do not look for parts that pull their host body's pose "
                            "(each half of a body registered alone)")
    skel = run.add_argument_group("step 4: skeleton")
    skel.add_argument("--no-tracking", action="store_true",
                      help="do not track bodies that move over twice their thickness per frame, "
                           "or whose registration was lost, down the skeleton (mcubed.tracking)")
    skel.add_argument("--no-articulation", action="store_true",
                      help="keep every body's own registered poses instead of registering them again "
                           "with the joints held together (mcubed.articulation)")
    skel.add_argument("--no-steady-spins", action="store_true",
                      help="keep each limb's registered turns about its own bone, where its voxels do "
                           "not show them, instead of holding them steady (mcubed.spins)")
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
                          help="workers for the per-frame stages (forked processes, this one "
                               "among them), default all cores; results do not depend on it")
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
    demo.add_argument("--subjects", type=subject_list, metavar="LIST",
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
    ev.add_argument("--volumes", metavar="INPUT",
                    help="the input the result was computed from (volumes, or a studio, carved again "
                         "on the result's grid): for a result on another grid than the truth, such as "
                         "a studio's visual hulls, the truth's labels are carried onto its voxels "
                         "(from the solid/ folder beside GROUND_TRUTH) and its segmentation and body "
                         "poses are scored too")
    ev.add_argument("--json", action="store_true", help="print the figures as JSON")
    ev.set_defaults(func=cmd_evaluate)
    _add_report_commands(sub, common)
    _add_synth_parser(sub, common)
    return parser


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
    clear_interruption()
    previous = _catch_signals()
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
        _restore_signals(previous)
        clear_interruption()


class _Terminated(BaseException):
    """SIGTERM arrived (a BaseException, like KeyboardInterrupt, so that only the
    clean-up code sees it)."""


def _catch_signals() -> dict | None:
    """Turn SIGTERM into `_Terminated` and SIGINT into KeyboardInterrupt, both
    remembered so that no output is committed after either (`output.interrupt`),
    in the main thread only; returns the previous handlers, or None where
    signals cannot be set."""
    kinds = {signal.SIGTERM: _Terminated, signal.SIGINT: KeyboardInterrupt}
    previous = {}
    try:
        for signum, kind in kinds.items():
            previous[signum] = signal.signal(signum, lambda n, f, kind=kind: interrupt(kind))
    except (ValueError, OSError, AttributeError):  # not the main thread, or no such signal
        _restore_signals(previous)
        return None
    return previous


def _restore_signals(previous: dict | None) -> None:
    for signum, handler in (previous or {}).items():
        signal.signal(signum, handler)


__all__ = ["ParameterError", "UsageError", "build_parser", "main", "parameters_from_args"]
