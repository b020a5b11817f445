"""Accuracy and speed of the pipeline on the built-in subjects.

Renders each procedural subject at each resolution (solid volumes), runs the
pipeline with its default parameters, scores it against the ground truth and
prints the figures with the time per stage, beside the paper's Table 1.

Usage::

    python benchmarks/bench_pipeline.py                      # all subjects, 64³ 128³ 256³
    python benchmarks/bench_pipeline.py --subjects human --resolutions 128
    python benchmarks/bench_pipeline.py --json results.json
    python benchmarks/bench_pipeline.py --repeat 1          # one run per case (quicker)
    python benchmarks/bench_pipeline.py --resolutions 128 --seeds 0,1,2,3 --repeat 1
    python benchmarks/bench_pipeline.py --resolutions 128 --seeds 0,1,2,3 --repeat 1 --no-steady-spins

Beside the joints' acceleration over the truth's, each row gives the largest
turn of a body relative to its parent between two frames, of the registered
poses (``body_transforms``, what `mcubed evaluate` scores) and of the smoothed
motion the BVH is written from, and the truth's.

Times are wall-clock seconds of this process on this machine; the rendering of
the volumes is not counted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace

import numpy as np

from mcubed.bodies import frame_turns
from mcubed.cli.options import subject_list
from mcubed.evaluate import evaluate, headline_figures
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence

PAPER_TABLE_1 = (
    "M³ paper, Table 1 (its hardware, 2004): split 6.5 s/frame, merge 13 s on frame 1, "
    "identification 51 s for 220 frames, skeleton 0.5 s/frame (about 7 s per frame in all)."
)
STAGES = ("surface", "split", "merge", "matching", "identification", "registration",
          "skeleton", "labelling")


def bench(subject: str, resolution: int, frames: int, params: Parameters, repeat: int = 1,
          seed: int = 0) -> dict:
    seq = SUBJECTS[subject](n_frames=frames, seed=seed)
    occupancy, grid, gt = render_sequence(seq, resolution=resolution)
    volumes = VolumeSequence.from_array(occupancy, grid, source=f"<{subject} {resolution}³>")
    # The result is deterministic; repeats only steady the timing (the median
    # run is reported, with its time per stage).
    runs = []
    for _ in range(max(1, repeat)):
        start = time.perf_counter()
        result = run(volumes, params)
        runs.append((time.perf_counter() - start, result))
    runs.sort(key=lambda r: r[0])
    seconds, result = runs[len(runs) // 2]
    ev = evaluate(motion_arrays(result), gt)
    # The evaluation's turns are of the registered poses (body_transforms);
    # the BVH is written from the smoothed motion.
    smoothed_turns = np.degrees(frame_turns(result.motion.rotations, result.skeleton.parents))
    return {
        "subject": subject,
        "seed": seed,
        "resolution": resolution,
        "frames": frames,
        "voxels_per_frame": int(occupancy[0].sum()),
        "bodies": result.n_bodies,
        **headline_figures(ev),
        "bvh_turn_max_deg": float(smoothed_turns.max(initial=0.0)),
        "seconds": seconds,
        "ms_per_frame": 1000.0 * seconds / frames,
        "runs_ms_per_frame": [1000.0 * r[0] / frames for r in runs],
        "stage_ms_per_frame": {k: 1000.0 * v / frames for k, v in result.timings.items()},
        "stage_seconds": dict(result.timings),
    }


def _fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def print_row(r: dict) -> None:
    stages = " ".join(f"{k}={r['stage_ms_per_frame'].get(k, 0.0):.1f}" for k in STAGES)
    print(
        f"{r['subject']:10s} {r['resolution']:4d}³  bodies {r['bodies']:2d}/{r['true_bodies']:2d}  "
        f"joints {r['joints_found']:2d}/{r['joints_true']:2d}  key {r['key_found']}/{r['key_true']}  "
        f"err {_fmt(r['mean_error_voxels'])} vox ({_fmt(r['mean_error_m'], '.4f')} m)  "
        f"F {_fmt(r['f_measure'], '.3f')}  CV {_fmt(r['bone_cv_median_pct'])}%  "
        f"{r['ms_per_frame']:.1f} ms/frame"
    )
    print(f"{'':16s}ms/frame by stage: {stages}")
    print(f"{'':16s}body poses at the true joints: {_fmt(r['pose_error_voxels'])} vox, "
          f"root {_fmt(r['root_pose_error_voxels'])} vox; joints accelerate {_fmt(r['accel_ratio'])}× "
          f"the truth's; largest turn between frames {_fmt(r['turn_max_deg'], '.0f')}°, "
          f"in the BVH's smoothed motion {_fmt(r['bvh_turn_max_deg'], '.0f')}° (truth {_fmt(r['gt_turn_max_deg'], '.0f')}°)")
    if r["missed"]:
        print(f"{'':16s}missed: {', '.join(r['missed'])}")


def print_summary(rows: list[dict]) -> None:
    """Totals over the seeds of one subject and grid."""
    r0 = rows[0]
    found = sum(r["joints_found"] for r in rows)
    true = sum(r["joints_true"] for r in rows)
    key = sum(r["key_found"] for r in rows)
    key_true = sum(r["key_true"] for r in rows)
    errors = [r["mean_error_voxels"] for r in rows if r["mean_error_voxels"] is not None]
    fs = [r["f_measure"] for r in rows if r["f_measure"] is not None]
    poses = [r["pose_error_voxels"] for r in rows if r["pose_error_voxels"] is not None]
    print(f"{r0['subject']:10s} {r0['resolution']:4d}³  over seeds {','.join(str(r['seed']) for r in rows)}: "
          f"joints {found}/{true}  key {key}/{key_true}  mean error {_fmt(np.mean(errors) if errors else None)} vox  "
          f"mean F {_fmt(np.mean(fs) if fs else None, '.3f')}  "
          f"body poses {_fmt(np.mean(poses) if poses else None)} vox  "
          f"{np.median([r['ms_per_frame'] for r in rows]):.1f} ms/frame (median)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=subject_list, default=",".join(SUBJECTS),
                    help="comma-separated subject names")
    ap.add_argument("--resolutions", default="64,128,256", help="comma-separated grid sizes")
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=3, help="runs per case; the median time is reported")
    ap.add_argument("--seeds", default="0",
                    help="comma-separated generator seeds (differently phased motions); "
                         "with several, a line of totals per subject and grid follows")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    ap.add_argument("--no-steady-spins", action="store_true",
                    help="keep the limbs' registered turns about their bones (mcubed run --no-steady-spins)")
    args = ap.parse_args(argv)
    params = Parameters()
    if args.no_steady_spins:
        params = replace(params, spins=replace(params.spins, enabled=False))
    rows = []
    print(PAPER_TABLE_1)
    seeds = [int(v) for v in args.seeds.split(",")]
    for subject in args.subjects:
        for res in (int(r) for r in args.resolutions.split(",")):
            group = []
            for seed in seeds:
                row = bench(subject, res, args.frames, params, args.repeat, seed)
                if len(seeds) > 1:
                    print(f"seed {seed}:", end=" ")
                print_row(row)
                sys.stdout.flush()
                group.append(row)
            if len(seeds) > 1:
                print_summary(group)
            rows += group
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
