"""Voxel volumes and ground truth from a synthetic sequence."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..groundtruth import GroundTruth
from ..volumes import Grid, save_volumes
from .model import SyntheticSequence
from .voxelize import fit_grid, fit_grid_voxel_size, voxelize_model

__all__ = ["render_sequence", "write_sequence"]


def render_sequence(
    seq: SyntheticSequence, resolution: int = 128, margin: float = 0.08,
    voxel_size: float | None = None,
) -> tuple[np.ndarray, Grid, GroundTruth]:
    """Voxelise every frame of a sequence on one grid and build its ground truth.

    The grid is fitted (`fit_grid`) to the analytic bounds of all primitives
    over all frames, so the whole motion fits with ``margin`` to spare.

    Parameters
    ----------
    seq : SyntheticSequence
    resolution : int
        Voxels along each axis of the cubic grid.
    margin : float
        Free space on every side, as a fraction of the largest swept extent.
    voxel_size : float, optional
        Instead of a cube of ``resolution``³: a box grid of voxels of this size
        around the swept bounds (`fit_grid_voxel_size`).

    Returns
    -------
    occupancy : ndarray [T, X, Y, Z] bool
    grid : Grid
    gt : GroundTruth
        Joints and bodies of the model (joint ``b`` is where body ``b`` turns),
        the body transforms, and the body label of every occupied voxel.
    """
    model = seq.model
    lo, hi = model.swept_bounds(seq.body_transforms)
    if voxel_size is None:
        grid = fit_grid(lo, hi, resolution, margin=margin, fps=seq.fps, up=model.up)
    else:
        grid = fit_grid_voxel_size(lo, hi, voxel_size, margin=margin, fps=seq.fps, up=model.up)
    n_t = seq.n_frames
    occupancy = np.empty((n_t,) + grid.shape, dtype=bool)
    labels = []
    offsets = np.zeros(n_t + 1, dtype=np.int64)
    for t in range(n_t):
        occ, lab = voxelize_model(model, seq.body_transforms[t], grid)
        occupancy[t] = occ
        labels.append(lab[occ].astype(np.int32))  # boolean indexing is C (flatnonzero) order
        offsets[t + 1] = offsets[t] + labels[-1].size
    gt = GroundTruth(
        subject=model.name,
        joint_names=list(model.joint_names),
        joint_parents=model.parents.copy(),
        joint_positions=seq.joint_positions,
        body_names=list(model.body_names),
        body_transforms=np.array(seq.body_transforms, dtype=float),
        voxel_labels=np.concatenate(labels) if labels else np.zeros(0, np.int32),
        voxel_label_offsets=offsets,
        origin=np.asarray(grid.origin, dtype=float),
        voxel_size=grid.voxel_size,
        grid_shape=grid.shape,
        fps=seq.fps,
        up=model.up,
    )
    return occupancy, grid, gt


def write_sequence(
    seq: SyntheticSequence, out_dir: str | Path, resolution: int = 128, margin: float = 0.08
) -> tuple[Path, Path]:
    """Render a sequence and write ``volumes.npz`` and ``ground_truth.npz``.

    Both files are written atomically into ``out_dir`` (created if needed).

    Returns
    -------
    volumes_path, gt_path : Path
    """
    out = Path(out_dir)
    occupancy, grid, gt = render_sequence(seq, resolution=resolution, margin=margin)
    volumes_path = out / "volumes.npz"
    gt_path = out / "ground_truth.npz"
    save_volumes(volumes_path, occupancy, grid)
    gt.save(gt_path)
    return volumes_path, gt_path
