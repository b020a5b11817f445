"""Robustness of the pipeline: noise, a limb held against the torso, empty frames.

Renders the built-in human, degrades it (`mcubed.synth.degrade`), runs the
pipeline with its default parameters and scores it against the ground truth of
the clean motion (spurious voxels are not scored in the segmentation, see
`degraded_ground_truth`). Cases:

* ``clean``: the human as rendered;
* ``flip``: 2 % of each frame's occupied voxels flipped at random in the
  subject's grown bounding box (holes and specks);
* ``arm_rest``: ``human(arm_rest=True)``, the left arm held against the torso
  for the middle third of the sequence;
* ``arm_rest+flip``: both;
* ``empty``: two inner frames emptied (a dropped frame is bridged);
* ``drop``: the same two frames deleted from the sequence (the motion jumps).

Usage::

    python benchmarks/bench_robustness.py                        # all cases, seeds 0 and 1
    python benchmarks/bench_robustness.py --cases clean,flip --seeds 0
    python benchmarks/bench_robustness.py --json robustness.json

The seed sets both the motion's phases and the degradation's random draws.
Times are wall-clock seconds of the pipeline alone on this machine (rendering
and degrading are not counted).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from mcubed.evaluate import evaluate, headline_figures
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.synth.degrade import (
    degraded_ground_truth,
    drop_frames,
    empty_frames,
    flip_voxels,
    pick_frames,
)
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import human
from mcubed.volumes import VolumeSequence

CASES = ("clean", "flip", "arm_rest", "arm_rest+flip", "empty", "drop")
#: The joints the issue's bars name.
KEY_JOINTS = ("shoulder_l", "shoulder_r", "elbow_l", "elbow_r", "hip_l", "hip_r", "knee_l", "knee_r")


def degrade(case: str, seed: int, resolution: int, frames: int, fraction: float, n_empty: int):
    """The case's volumes and the ground truth to score them against."""
    seq = human(n_frames=frames, seed=seed, arm_rest=case.startswith("arm_rest"))
    clean, grid, gt = render_sequence(seq, resolution=resolution)
    occ = clean
    if case.endswith("flip"):
        occ = flip_voxels(occ, fraction, seed=seed)
    if case == "empty":
        occ = empty_frames(occ, pick_frames(frames, n_empty, seed=seed))
    if case == "drop":
        occ, gt = drop_frames(clean, gt, pick_frames(frames, n_empty, seed=seed))
        return occ, grid, gt
    if occ is not clean:
        gt = degraded_ground_truth(gt, clean, occ)
    return occ, grid, gt


def bench(case: str, seed: int, resolution: int, frames: int, fraction: float, n_empty: int) -> dict:
    occ, grid, gt = degrade(case, seed, resolution, frames, fraction, n_empty)
    volumes = VolumeSequence.from_array(occ, grid, source=f"<human {case} {resolution}³>")
    start = time.perf_counter()
    result = run(volumes, Parameters())
    seconds = time.perf_counter() - start
    ev = evaluate(motion_arrays(result), gt)
    found = {j.gt_name: j for j in ev.joints}
    key = {n: (found[n].error_voxels if found[n].found else None) for n in KEY_JOINTS if n in found}
    return {
        "case": case,
        "seed": seed,
        "resolution": resolution,
        "frames": int(occ.shape[0]),
        **headline_figures(ev),
        "key_joints_error_voxels": key,
        "accel_ratio": ev.accel_ratio,
        "missing_frames": result.missing_frames,
        "bodies": result.n_bodies,
        "seconds": seconds,
        "ms_per_frame": 1000.0 * seconds / occ.shape[0],
    }


def _fmt(v, spec=".2f"):
    return "-" if v is None else format(v, spec)


def print_row(r: dict) -> None:
    key = " ".join(f"{n}={_fmt(e, '.1f')}" for n, e in r["key_joints_error_voxels"].items())
    print(
        f"{r['case']:14s} seed {r['seed']}  bodies {r['bodies']:2d}/{r['true_bodies']:2d}  "
        f"joints {r['joints_found']:2d}/{r['joints_true']:2d}  key {r['key_found']}/{r['key_true']}  "
        f"err {_fmt(r['mean_error_voxels'])} vox  F {_fmt(r['f_measure'], '.3f')}  "
        f"CV {_fmt(r['bone_cv_median_pct'])}%  accel {_fmt(r['accel_ratio'])}x  "
        f"{r['ms_per_frame']:.0f} ms/frame"
    )
    print(f"{'':22s}key joint errors (vox): {key}")
    if r["missed"]:
        print(f"{'':22s}missed: {', '.join(r['missed'])}")
    if r["missing_frames"]:
        print(f"{'':22s}empty frames bridged: {r['missing_frames']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", default=",".join(CASES), help=f"comma-separated, from {', '.join(CASES)}")
    ap.add_argument("--seeds", default="0,1", help="comma-separated seeds")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--fraction", type=float, default=0.02, help="voxels flipped per occupied voxel")
    ap.add_argument("--empty", type=int, default=2, help="frames emptied (deleted) in the 'empty' ('drop') case")
    ap.add_argument("--json", help="also write the figures to this JSON file")
    args = ap.parse_args(argv)
    cases = args.cases.split(",")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"unknown case {unknown[0]!r} (choose from {', '.join(CASES)})")
    rows = []
    for case in cases:
        for seed in (int(s) for s in args.seeds.split(",")):
            row = bench(case, seed, args.resolution, args.frames, args.fraction, args.empty)
            print_row(row)
            sys.stdout.flush()
            rows.append(row)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2, default=lambda o: o.item() if isinstance(o, np.generic) else str(o))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
