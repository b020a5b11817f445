"""Throughput of the per-frame stages with 1 and with N worker threads.

Runs the pipeline once on the built-in human (to get the bodies, poses and
reference labels), then times the three per-frame stages on their own, serially
and with ``--workers`` threads, each the median of ``--repeat`` runs:

* surface: reading each frame and taking its weighted voxel sample;
* registration: the final ICP of every body in every frame;
* labelling: a body for every occupied voxel of every frame.

Usage::

    python benchmarks/bench_workers.py [--resolution 128] [--frames 90] [--workers 2] [--repeat 3]

The results of the stages do not depend on the number of workers (checked here).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mcubed import pipeline
from mcubed.parallel import Threads
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence


def _median_seconds(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return float(np.median(times)), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", default="human", choices=sorted(SUBJECTS))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    occ, grid, _ = render_sequence(SUBJECTS[args.subject](n_frames=args.frames), resolution=args.resolution)
    volumes = VolumeSequence.from_array(occ, grid, source=args.subject)
    captured = {}
    real_register, real_label = pipeline.register_sequence, pipeline.label_voxels

    def register(*a, **k):
        captured["register"] = (a, k)
        return real_register(*a, **k)

    def label(*a, **k):
        captured["label"] = a
        return real_label(*a, **k)

    pipeline.register_sequence, pipeline.label_voxels = register, label
    try:
        pipeline.run(volumes)
    finally:
        pipeline.register_sequence, pipeline.label_voxels = real_register, real_label
    working = pipeline.working_volumes(volumes, pipeline.Parameters().max_extent)
    reg_args, reg_kwargs = captured["register"]
    lab_args = captured["label"]

    stages = {
        "surface": lambda w: pipeline.sample_sequence(working, pipeline._Timer(), False, Threads(w))[0].points,
        "registration": lambda w: real_register(*reg_args, **{**reg_kwargs, "engine": Threads(w)})[0].rotations,
        "labelling": lambda w: real_label(*lab_args[:4], Threads(w))[0],
    }
    print(f"{args.subject} at {args.resolution}³, {args.frames} frames; ms per frame (median of "
          f"{args.repeat}), 1 thread against {args.workers}")
    total_1 = total_n = 0.0
    for name, stage in stages.items():
        t1, out1 = _median_seconds(lambda: stage(1), args.repeat)
        tn, outn = _median_seconds(lambda: stage(args.workers), args.repeat)
        same = (all(np.array_equal(a, b) for a, b in zip(out1, outn)) if isinstance(out1, list)
                else np.array_equal(out1, outn))
        total_1 += t1
        total_n += tn
        print(f"  {name:12s} {1000 * t1 / args.frames:6.2f} -> {1000 * tn / args.frames:6.2f}  "
              f"speed-up {t1 / tn:4.2f}x  identical results: {same}")
    print(f"  {'all three':12s} {1000 * total_1 / args.frames:6.2f} -> {1000 * total_n / args.frames:6.2f}  "
          f"speed-up {total_1 / total_n:4.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
