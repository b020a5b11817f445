"""``mcubed demo`` and ``mcubed evaluate``: the built-in subjects, scored."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from ..errors import McubedError
from .options import _print_json, check_output_folder

#: What a demo subject folder holds.
DEMO_FILES = frozenset({"volumes.npz", "ground_truth.npz", "evaluation.json", "result"})
DEMO_DEFAULT_SUBJECTS = ("human", "robot_arm", "quadruped")
DEMO_DEFAULT_RESOLUTION = 128
#: The benchmark's length: in 60 frames (2.4 s) the arm's slowest axis turns
#: through less than half a cycle, too little motion to find all its joints.
DEMO_DEFAULT_FRAMES = 90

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
  mcubed evaluate out/ studio/ground_truth.npz --volumes studio/   # a studio's hulls

OUT is a result folder (or its motion.npz); GROUND_TRUTH is a ground_truth.npz
as written by 'mcubed demo' or 'mcubed synth' (the synthetic generators).
"""


def cmd_evaluate(args: argparse.Namespace) -> int:
    from ..evaluate import evaluate, evaluation_dict, format_evaluation

    ev = evaluate(args.result, args.ground_truth, volumes=args.volumes)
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
    from ..evaluate import evaluate, evaluation_dict, headline_figures
    from ..export import write_result
    from ..output import atomic_directory, atomic_file
    from ..pipeline import run
    from ..synth.render import write_sequence
    from ..synth.subjects import SUBJECTS
    from ..volumes import open_volumes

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
