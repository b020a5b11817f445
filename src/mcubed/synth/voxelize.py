"""Solid voxelisation of posed articulated models.

A voxel is occupied when its *centre* lies inside a primitive, as for meshes
(`mcubed.voxelize`, whose grid helpers are re-exported here).
"""

from __future__ import annotations

import numpy as np

from ..volumes import Grid
from ..voxelize import fit_grid, fit_grid_voxel_size, mesh_topology, voxelize_mesh
from .model import ArticulatedModel, Primitive

__all__ = ["fit_grid", "fit_grid_voxel_size", "mesh_topology", "voxelize_mesh", "voxelize_model",
           "voxelize_primitives"]


# --------------------------------------------------------------------------- models
def _index_range(lo: np.ndarray, hi: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Voxel index range [i0, i1) whose centres may lie in the world box [lo, hi]."""
    org = np.asarray(grid.origin)
    shape = np.asarray(grid.shape)
    i0 = np.ceil((lo - org) / grid.voxel_size - 1e-9).astype(np.int64)
    i1 = np.floor((hi - org) / grid.voxel_size + 1e-9).astype(np.int64) + 1
    return np.clip(i0, 0, shape), np.clip(i1, 0, shape)


def voxelize_primitives(primitives: list[Primitive], grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Voxelise world-space primitives (see `voxelize_model`)."""
    occupancy = np.zeros(grid.shape, dtype=bool)
    labels = np.full(grid.shape, -1, dtype=np.int16)
    if not primitives:
        return occupancy, labels
    boxes = [_index_range(*p.bounds(), grid) for p in primitives]
    # Depths are kept only on the union box of all primitives: a frame covers a
    # small part of a grid fitted to a whole sequence.
    u0 = np.min([b[0] for b in boxes], axis=0)
    u1 = np.max([b[1] for b in boxes], axis=0)
    if np.any(u1 <= u0):
        return occupancy, labels
    best = np.full(tuple(u1 - u0), np.inf, dtype=np.float64)
    lab = np.full(best.shape, -1, dtype=np.int16)
    org = np.asarray(grid.origin)
    vs = grid.voxel_size
    for prim, (i0, i1) in zip(primitives, boxes):
        if np.any(i1 <= i0):
            continue  # entirely outside the grid
        # Separable voxel-centre coordinates: the SDF broadcasts them to the box.
        x = (org[0] + vs * np.arange(i0[0], i1[0]))[:, None, None]
        y = (org[1] + vs * np.arange(i0[1], i1[1]))[None, :, None]
        z = (org[2] + vs * np.arange(i0[2], i1[2]))[None, None, :]
        d = prim.signed_distance(x, y, z)
        sl = tuple(slice(a - o, b - o) for a, b, o in zip(i0, i1, u0))
        sub = best[sl]
        deeper = d < sub
        sub[deeper] = d[deeper]
        lab[sl][deeper] = prim.body
    inside = best <= 0.0
    box = tuple(slice(a, b) for a, b in zip(u0, u1))
    occupancy[box] = inside
    labels[box] = np.where(inside, lab, np.int16(-1))
    return occupancy, labels


def voxelize_model(model: ArticulatedModel, transforms: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """Solid voxelisation of a posed model in one frame.

    Parameters
    ----------
    model : ArticulatedModel
    transforms : ndarray [B, 4, 4]
        Body transforms of the frame (rest-pose world → frame world).
    grid : Grid

    Returns
    -------
    occupancy : ndarray [X, Y, Z] bool
        True where the voxel centre lies inside any primitive.
    labels : ndarray [X, Y, Z] int16
        Body of the primitive in which the centre lies deepest (smallest signed
        distance), -1 exactly where ``occupancy`` is False.
    """
    transforms = np.asarray(transforms, dtype=float)
    prims = [p.transformed(transforms[p.body]) for p in model.primitives]
    return voxelize_primitives(prims, grid)
