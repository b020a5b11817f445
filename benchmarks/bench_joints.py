"""Joints beyond the paper, against the paper's, on the same volumes.

For every subject the pipeline runs three times on the same volumes, with the
default joints (fixed in both bodies, solved over the sequence, moved by the
smoothed poses of `mcubed.smoothing`), the same joints without the smoothing
(``--no-smoothing``), and the paper's per-frame axis-growing joints
(``--joints paper``). Printed per run, as `mcubed evaluate` computes them: key
joints (shoulders, elbows, hips, knees) found and their mean error, all joints
found and their mean error, the median and largest coefficient of variation of
the bone lengths, and the joints' mean acceleration over the ground truth's.

Subjects: the built-in ones at ``--resolution`` (default: the human), and the
CMU 131_01 walk from ``../shared/data`` (a capsule body driven by the BVH,
voxelised at ``--cmu-voxel``, every ``--cmu-step``-th frame) when present.

Usage::

    python benchmarks/bench_joints.py [--subjects human,robot_arm] [--resolution 128]
                                      [--seed 0] [--cmu-voxel 0.02] [--no-cmu]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

from mcubed.bvh import read_bvh
from mcubed.cli.options import subject_list
from mcubed.evaluate import evaluate
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.synth.bvh_body import bvh_model
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
MODES = {
    "default": Parameters(),
    "no smoothing": replace(Parameters(), smoothing=False),
    "paper joints": replace(Parameters(), joints="paper"),
}


def _f(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def compare(name: str, occ, grid, gt) -> None:
    volumes = VolumeSequence.from_array(occ, grid, source=name)
    shape = "×".join(str(n) for n in grid.shape)
    print(f"\n{name}: {occ.shape[0]} frames, {shape} voxels of {grid.voxel_size:.4g}")
    print(f"  {'joints':13s} {'key found':>9s} {'key err vox':>11s} {'key err':>8s} "
          f"{'all found':>9s} {'err vox':>7s} {'bone CV med/max %':>17s} {'accel x':>7s} {'ms/frame':>8s}")
    for mode, params in MODES.items():
        start = time.perf_counter()
        result = run(volumes, params)
        ms = 1000.0 * (time.perf_counter() - start) / occ.shape[0]
        ev = evaluate(motion_arrays(result), gt)
        print(f"  {mode:13s} {ev.n_key_found:>4d}/{ev.n_key_joints:<4d} "
              f"{_f(ev.key_mean_error_voxels, '.2f'):>11s} {_f(ev.key_mean_error_world, '.4f'):>8s} "
              f"{ev.n_found:>4d}/{ev.n_gt_joints:<4d} {_f(ev.mean_error_voxels, '.2f'):>7s} "
              f"{_f(ev.bone_cv_median_pct, '.2f'):>8s}/{_f(ev.bone_cv_max_pct, '.2f'):<8s} "
              f"{_f(ev.accel_ratio, '.2f'):>7s} {ms:8.0f}", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=partial(subject_list, allow_empty=True), default="human", help="comma-separated built-in subjects")
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--cmu-voxel", type=float, default=0.02)
    ap.add_argument("--cmu-step", type=int, default=4, help="use every N-th frame of the 120 fps take")
    ap.add_argument("--no-cmu", action="store_true")
    args = ap.parse_args(argv)

    for subject in args.subjects:
        seq = SUBJECTS[subject](n_frames=args.frames, seed=args.seed)
        occ, grid, gt = render_sequence(seq, resolution=args.resolution)
        compare(f"{subject} at {args.resolution}³, seed {args.seed}", occ, grid, gt)
    bvh = args.data / "cmu_131_01_walk.bvh"
    if not args.no_cmu:
        if bvh.exists():
            seq = bvh_model(read_bvh(bvh), frame_step=args.cmu_step)
            occ, grid, gt = render_sequence(seq, voxel_size=args.cmu_voxel)
            compare(f"CMU 131_01 walk at {seq.fps:.0f} fps", occ, grid, gt)
        else:
            print(f"\n(CMU walk skipped: {bvh} not found)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
