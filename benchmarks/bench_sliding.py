"""How far tracked ellipsoids slide inside a subject that moves rigidly.

The first frame of a built-in subject is moved, as one rigid body, by its root
body's true motion (or by its translation alone, ``--translate-only``), by
nearest-neighbour resampling, so that every frame holds the same solid. The
centres of ellipsoids that track material points would keep their mutual
distances; this prints how much they change over the sequence in the first pass
(median and 90th percentile over all pairs, voxels), with the number of passes
and levels of the iterative variant and the bodies left at the end (1 is right).

Distances that drift make identification cut a rigid body into pieces, which
the later merge step joins again at the cost of registering every piece: on the
quadruped at 128³ the pairs drift by about 8 voxels, even under the translation
alone, while frames that do not move at all leave them within half a voxel
(``--static``).

Usage::

    python benchmarks/bench_sliding.py                      # quadruped, 128³, 90 frames
    python benchmarks/bench_sliding.py --subject human --translate-only
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy import ndimage

from mcubed.pipeline import Parameters, run
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence


def rigid_sequence(occupancy: np.ndarray, grid, root_transforms: np.ndarray, translate_only: bool = False,
                   static: bool = False) -> np.ndarray:
    """Frame 0 of ``occupancy`` moved in every frame by the root's motion relative
    to frame 0 (world transforms [T, 4, 4]), resampled to the nearest voxel."""
    vol0 = occupancy[0]
    origin = np.asarray(grid.origin, dtype=float)
    size = float(grid.voxel_size)
    first_inv = np.linalg.inv(root_transforms[0])
    frames = []
    for m in root_transforms:
        a = m @ first_inv  # world: x_t = R x_0 + t
        rot, trans = a[:3, :3], a[:3, 3]
        if static:
            rot, trans = np.eye(3), np.zeros(3)
        elif translate_only:
            rot = np.eye(3)
        # In voxel indices i = (x - origin) / size: i_t = R i_0 + c.
        c = (rot @ origin + trans - origin) / size
        frames.append(ndimage.affine_transform(vol0, rot.T, offset=-rot.T @ c, order=0))
    return np.stack(frames)


def pair_drift(centers: np.ndarray) -> np.ndarray:
    """Range over frames of every pair's distance, [N (N - 1) / 2], from paths [T, N, 3]."""
    d = np.linalg.norm(centers[:, :, None] - centers[:, None, :], axis=-1)
    iu = np.triu_indices(centers.shape[1], 1)
    return (d.max(axis=0) - d.min(axis=0))[iu]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", default="quadruped", choices=sorted(SUBJECTS))
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--translate-only", action="store_true", help="move by the root's translation alone")
    ap.add_argument("--static", action="store_true", help="do not move at all (the drift of the tracking itself)")
    args = ap.parse_args(argv)

    occ, grid, gt = render_sequence(SUBJECTS[args.subject](n_frames=args.frames, seed=args.seed),
                                    resolution=args.resolution)
    root = list(gt.joint_parents).index(-1) if -1 in list(gt.joint_parents) else 0
    moved = rigid_sequence(occ, grid, gt.body_transforms[:, root], args.translate_only, args.static)
    kind = ("not moved" if args.static else "moved by its root's translation" if args.translate_only
            else "moved by its root's motion")
    start = time.perf_counter()
    r = run(VolumeSequence.from_array(moved, grid, source=f"{args.subject} ({kind})"), Parameters())
    elapsed = time.perf_counter() - start
    drift = pair_drift(r.passes[0].paths.centers)
    levels = max(p.depth for p in r.passes) + 1
    print(f"{args.subject}: frame 0 at {args.resolution}³ {kind}, {args.frames} frames "
          f"({int(moved[0].sum())} voxels per frame)")
    print(f"  first pass: {r.passes[0].paths.centers.shape[1]} ellipsoids, pair distances change by "
          f"{np.median(drift):.2f} voxels (median), {np.percentile(drift, 90):.2f} (90th percentile)")
    print(f"  {len(r.passes)} passes in {levels} levels, {r.n_bodies} final bodies (1 is right), "
          f"{1000 * elapsed / args.frames:.0f} ms/frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
