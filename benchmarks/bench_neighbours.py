"""The registration's nearest-neighbour queries and its batching, on their own.

Runs the pipeline once on a built-in subject (default: the quadruped at 128³,
whose first registration has the most candidate bodies) and keeps the first
registration's templates, frames and starting poses. Then, serially, in
alternating rounds:

* k-d trees of every frame's surface voxels built with SciPy's ``cKDTree``
  (leaves of 32, as mcubed had it) and with `mcubed.neighbours.SurfaceTree`
  (pykdtree), and the template points at their starting poses queried in them,
  three times per frame as the ICP's three iterations do;
* `mcubed.registration.register_frame` on every frame, bodies in batches of
  similar size (`Templates.batches`), against one batch of every body padded
  to the largest.

Usage::

    python benchmarks/bench_neighbours.py [--subject quadruped] [--resolution 128] [--repeat 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import cKDTree
from stage_calls import run_capturing
from threadpoolctl import threadpool_limits

from mcubed.neighbours import SurfaceTree
from mcubed.registration import _register_padded, register_frame
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence


def _first_registration(subject: str, resolution: int, frames: int):
    occ, grid, _ = render_sequence(SUBJECTS[subject](n_frames=frames), resolution=resolution)
    calls = run_capturing(VolumeSequence.from_array(occ, grid, source=subject), ("register_sequence",))
    args, _, _ = calls["register_sequence"][0]
    return args[:4]  # templates, surfaces, motion, parameters


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", default="quadruped", choices=sorted(SUBJECTS))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)

    templates, surfaces, motion, reg = _first_registration(args.subject, args.resolution, args.frames)
    frames = range(1, len(surfaces))
    points = [np.asarray(surfaces.points[t], dtype=np.float64) for t in frames]
    queries = [np.einsum("pij,pj->pi", motion.rotations[t][templates.body], templates.points)
               + motion.translations[t][templates.body] for t in frames]
    counts = np.bincount(templates.body, minlength=templates.n_bodies)
    print(f"{args.subject} at {args.resolution}³: first registration of {templates.n_bodies} bodies, "
          f"{len(templates.points)} template points ({templates.n_bodies * counts.max()} padded to the largest), "
          f"batches of {[len(ids) for ids, _ in templates.batches()]} bodies; "
          f"ms per frame, serial, medians of {args.repeat} alternating rounds")
    libraries = {"cKDTree": lambda p: cKDTree(p, leafsize=32), "SurfaceTree": SurfaceTree}
    times = {(name, part): [] for name in libraries for part in ("build", "query")}
    times.update({("register_frame", part): [] for part in ("batched", "one batch")})
    ms = 1000.0 / len(points)
    for _ in range(args.repeat):
        for name, build in libraries.items():
            start = time.perf_counter()
            trees = [build(p) for p in points]
            times[name, "build"].append(ms * (time.perf_counter() - start))
            start = time.perf_counter()
            for tree, q in zip(trees, queries):
                for _ in range(3):
                    tree.query(q)
            times[name, "query"].append(ms * (time.perf_counter() - start))
        for part, fn in (("batched", register_frame),
                         ("one batch", lambda *a: _register_padded(*a, None, 0.2))):
            start = time.perf_counter()
            for t in frames:
                fn(templates, surfaces.tree(t), motion.rotations[t], motion.translations[t], reg)
            times["register_frame", part].append(ms * (time.perf_counter() - start))
    for (name, part), values in times.items():
        print(f"  {name:14s} {part:9s} {np.median(values):7.2f}")
    return 0


if __name__ == "__main__":
    # As in `mcubed.pipeline.run`: one BLAS thread.
    with threadpool_limits(limits=1, user_api="blas"):
        raise SystemExit(main())
