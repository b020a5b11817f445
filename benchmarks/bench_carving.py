"""Space carving on synthetic studio data: phantom volume removed, truth kept, time.

Usage::

    .venv/bin/python benchmarks/bench_carving.py [--frames 2] [--size 640x480]
        [--cameras 8] [--k 2,2.5,3] [--subjects human,quadruped,robot_arm] [--cmu]
        [--no-robust]

For each subject a studio data set is rendered with `render_studio` (timed per
frame), read back from its PNG files, and per frame: the visual hull of the
exact silhouettes (voxel centres against the masks dilated by a pixel,
`mask_hull`), the noise estimated from the background images, then
`space_carve` with each ``k``. Against the exact solid of the ground truth:

* phantom = hull voxels outside the true solid (as a fraction of the solid);
* removed = fraction of that phantom volume carving removes; the same for the
  phantom farther than 1.5 voxels from the solid (the concavities, without
  the boundary shell every hull of sampled silhouettes has);
* eaten = fraction of the true solid's voxels carving removes, and of those
  deeper than its outer voxel layer;
* time per frame of the carving (median over frames).

``--cmu`` adds the CMU walk from ``../shared/data`` (skipped when absent).
Figures depend on the machine and its load: quote them with the command.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from functools import partial
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from scipy import ndimage

from mcubed.cli.options import subject_list
from mcubed.studio.cameras import read_cameras_json
from mcubed.studio.render import model_subject, render_studio
from mcubed.studio.space_carving import estimate_noise, mask_hull, space_carve
from mcubed.synth.model import SyntheticSequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import make_grid, read_grid_json

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def bench_studio(name: str, seq: SyntheticSequence, args, ks: list[float]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / name
        t0 = time.perf_counter()
        s = render_studio(model_subject(seq), root, n_cameras=args.cameras, size=args.size)
        render = (time.perf_counter() - t0) / seq.n_frames
        print(f"{name}: {s.cameras} cameras {s.width}×{s.height}, grid {'×'.join(map(str, s.grid_shape))} "
              f"voxels of {s.voxel_size * 100:.2f} cm, render {render:.2f} s/frame")
        cams, _ = read_cameras_json(root / "cameras.json")
        meta = read_grid_json(root / "solid" / "grid.json")
        grid = make_grid(meta["shape"], meta["origin"], meta["voxel_size"], meta["fps"], meta["up"])
        backgrounds = [iio.imread(root / "background" / f"{c.name}.png") for c in cams]
        rows = {k: [] for k in ks}
        for t in range(seq.n_frames):
            images = [iio.imread(root / "images" / c.name / f"{t:06d}.png") for c in cams]
            masks = [iio.imread(root / "masks" / c.name / f"{t:06d}.png") > 0 for c in cams]
            true = np.load(root / "solid" / f"{t:06d}.npy")
            t1 = time.perf_counter()
            hull = mask_hull(grid, cams, masks)
            hull_s = time.perf_counter() - t1
            sigma = estimate_noise(images, backgrounds, masks)
            phantom = hull & ~true
            # Phantom beyond the solid's boundary layer: the hull's concavity
            # fill, not the sub-voxel shell that any hull has.
            deep = phantom & (ndimage.distance_transform_edt(~true) > 1.5)
            inner = ndimage.distance_transform_edt(true) > 1.5  # below the outer voxel layer
            for k in ks:
                r = space_carve(hull, grid, cams, images, sigma, masks=masks, k=k, robust=args.robust)
                gone = ~r.occupancy
                rows[k].append((phantom.sum() / true.sum(), (phantom & gone).sum() / phantom.sum(),
                                deep.sum() / true.sum(), (deep & gone).sum() / max(deep.sum(), 1),
                                (true & gone).sum() / true.sum(), (inner & gone).sum() / true.sum(),
                                r.seconds, r.sweeps, hull_s, sigma))
        for k in ks:
            a = np.array(rows[k])
            print(f"  k={k:g}: phantom {100 * a[:, 0].mean():5.1f} % of the solid, removed "
                  f"{100 * a[:, 1].mean():5.1f} %; beyond 1.5 voxels {100 * a[:, 2].mean():5.1f} %, removed "
                  f"{100 * a[:, 3].mean():5.1f} %; true solid eaten {100 * a[:, 4].mean():5.2f} % "
                  f"({100 * a[:, 5].mean():.2f} % below its outer layer); "
                  f"carving {np.median(a[:, 6]):5.2f} s/frame ({np.median(a[:, 7]):.0f} sweeps), "
                  f"hull {np.median(a[:, 8]):.2f} s, noise {a[:, 9].mean():.4f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=2)
    p.add_argument("--size", default="640x480")
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--k", default="2,2.5,3")
    p.add_argument("--subjects", type=partial(subject_list, allow_empty=True), default="human,quadruped,robot_arm")
    p.add_argument("--cmu", action="store_true")
    p.add_argument("--no-robust", dest="robust", action="store_false",
                   help="judge voxels on all their views, without leaving one out")
    args = p.parse_args()
    args.size = tuple(int(v) for v in args.size.lower().split("x"))
    ks = [float(k) for k in args.k.split(",")]
    for name in args.subjects:
        # Frames spread over the default 90-frame motion.
        seq = SUBJECTS[name](n_frames=90)
        idx = np.linspace(10, 80, args.frames).astype(int)
        bench_studio(name, SyntheticSequence(seq.model, seq.body_transforms[idx], seq.fps), args, ks)
    if args.cmu:
        path = SHARED / "cmu_131_01_walk.bvh"
        if not path.is_file():
            print("cmu walk: skipped (no ../shared/data)")
            return
        from mcubed.bvh import read_bvh
        from mcubed.synth.bvh_body import bvh_model

        seq = bvh_model(read_bvh(path))
        idx = np.linspace(60, 120, args.frames).astype(int)
        bench_studio("cmu_walk", SyntheticSequence(seq.model, seq.body_transforms[idx], seq.fps), args, ks)


if __name__ == "__main__":
    main()
