"""Timings and voxel statistics of the synthetic studio's voxelisers.

Usage: ``.venv/bin/python benchmarks/bench_synth.py`` (the horse and CMU parts
need ``../shared/data`` beside the repository and are skipped without it).
Figures depend on the machine: quote them with this command.

Reports, per subject, the median time to voxelise one frame at 128³ and 256³
and the solid and surface voxel counts; for the horse gallop mesh sequence the
time per frame at 128³ and 256³ and whether every frame is one clean solid; for
the CMU walk dressed by `bvh_model`, the same per-frame figures.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from scipy import ndimage

from mcubed.synth.subjects import SUBJECTS
from mcubed.synth.voxelize import fit_grid, mesh_topology, voxelize_mesh, voxelize_model

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _surface(occ: np.ndarray) -> int:
    """Occupied voxels with at least one empty face neighbour."""
    return int((occ & ~ndimage.binary_erosion(occ)).sum())


def bench_subjects() -> None:
    for name, make in SUBJECTS.items():
        seq = make()
        lo, hi = seq.model.swept_bounds(seq.body_transforms)
        for res in (128, 256):
            grid = fit_grid(lo, hi, res)
            times, solid, surface = [], [], []
            for t in range(0, seq.n_frames, 3):
                t0 = time.perf_counter()
                occ, _ = voxelize_model(seq.model, seq.body_transforms[t], grid)
                times.append(time.perf_counter() - t0)
                solid.append(int(occ.sum()))
                surface.append(_surface(occ))
            print(f"{name:10s} {res}³  voxel {grid.voxel_size * 100:.2f} cm  "
                  f"{1000 * np.median(times):6.1f} ms/frame (median)  "
                  f"solid {int(np.median(solid)):7d}  surface {int(np.median(surface)):6d}")


def bench_horse() -> None:
    path = SHARED / "horse_gallop_mesh_sequence.npz"
    if not path.is_file():
        print("horse: skipped (no ../shared/data)")
        return
    with np.load(path) as f:
        verts = f["vertices"].astype(np.float64)
        faces = f["faces"].astype(np.int64)
    watertight, oriented = mesh_topology(faces)
    axes = (0,) if watertight else (0, 1, 2)
    rule = "winding" if oriented else "parity"
    for res in (128, 256):
        grid = fit_grid(verts.min(axis=(0, 1)), verts.max(axis=(0, 1)), res, up=1)
        times, comp6, comp26, cavities, solid = [], [], [], [], []
        for t in range(len(verts)):
            t0 = time.perf_counter()
            occ = voxelize_mesh(verts[t], faces, grid, axes=axes, rule=rule)
            times.append(time.perf_counter() - t0)
            comp6.append(ndimage.label(occ)[1])
            comp26.append(ndimage.label(occ, structure=np.ones((3, 3, 3)))[1])
            cavities.append(int((ndimage.binary_fill_holes(occ) & ~occ).sum()))
            solid.append(int(occ.sum()))
        print(f"horse      {res}³  voxel {grid.voxel_size:.4f}  watertight={watertight} oriented={oriented} "
              f"rule={rule} axes={axes}  {1000 * np.median(times):6.1f} ms/frame (median)  "
              f"solid {int(np.median(solid))}  components 26-conn max {max(comp26)}, "
              f"6-conn max {max(comp6)}  enclosed empty voxels max {max(cavities)}")


def bench_cmu() -> None:
    path = SHARED / "cmu_131_01_walk.bvh"
    if not path.is_file():
        print("cmu: skipped (no ../shared/data)")
        return
    from mcubed.bvh import read_bvh
    from mcubed.synth.bvh_body import bvh_model

    seq = bvh_model(read_bvh(path))
    lo, hi = seq.model.swept_bounds(seq.body_transforms)
    for res in (128, 256):
        grid = fit_grid(lo, hi, res, up=1)
        times, solid, comp, shown = [], [], [], []
        for t in range(0, seq.n_frames, 4):
            t0 = time.perf_counter()
            occ, lab = voxelize_model(seq.model, seq.body_transforms[t], grid)
            times.append(time.perf_counter() - t0)
            solid.append(int(occ.sum()))
            comp.append(ndimage.label(occ)[1])
            shown.append(len(np.unique(lab[occ])))
        print(f"cmu walk   {res}³  voxel {grid.voxel_size * 100:.2f} cm  {seq.model.n_bodies} bodies, "
              f"{seq.n_frames} frames @ {seq.fps:.0f} fps  {1000 * np.median(times):6.1f} ms/frame (median)  "
              f"solid {int(np.median(solid))}  frames with >1 component {np.mean(np.array(comp) > 1):.0%}  "
              f"frames missing a body {np.mean(np.array(shown) < seq.model.n_bodies):.0%}")


if __name__ == "__main__":
    bench_subjects()
    bench_horse()
    bench_cmu()
