"""The working resolution: fine grids are analysed on coarser voxels.

The cost of steps 1–4 grows with the number of voxels on the subject's surface,
while what they find (which parts, where they turn, how they move) depends on
the subject's shape, not on how finely it was sampled. A subject that spans more
than ``max_extent`` voxels is therefore analysed on blocks of f³ voxels, with f
the smallest integer that brings it within ``max_extent``; the results are given
in world units as always, and every occupied voxel of the input is still
labelled (through the block it falls in).

A block is occupied when at least half of its voxels are, so solid volumes keep
their shape and size; surface-only volumes (shells one voxel thick, which no
majority would keep) use "any voxel occupied" instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .surface import _bounds
from .volumes import Grid, VolumeSequence, make_grid


@dataclass
class WorkingVolumes:
    """A volume sequence seen at the working resolution.

    Attributes
    ----------
    source : VolumeSequence
        The input at its own resolution.
    factor : int
        Input voxels per working voxel along each axis (1: the input itself).
    solid : bool
        Blocks are occupied by majority (solid input) or by any voxel (shells).
    grid : Grid
        The working grid: voxel (I, J, K) covers input voxels f·I … f·I + f − 1.
    """

    source: VolumeSequence
    factor: int
    solid: bool
    grid: Grid

    @property
    def n_frames(self) -> int:
        return self.source.n_frames

    def frame_source(self, t: int):
        return self.source.frame_source(t)

    def frame(self, t: int) -> np.ndarray:
        """Occupancy of frame ``t`` on the working grid."""
        vol = self.source.frame(t)
        if self.factor == 1:
            return vol
        return downsample(vol, self.factor, self.solid)

    def to_working(self, ijk: np.ndarray) -> np.ndarray:
        """Working-grid coordinates of input voxel indices."""
        f = self.factor
        return (np.asarray(ijk, dtype=float) - 0.5 * (f - 1)) / f


def downsample(volume: np.ndarray, factor: int, solid: bool) -> np.ndarray:
    """Blocks of ``factor``³ voxels, occupied by majority (``solid``) or by any.

    Only the bounding box of the occupied voxels is reduced, so the cost follows
    the subject rather than the grid.
    """
    f = factor
    shape = tuple(math.ceil(s / f) for s in volume.shape)
    out = np.zeros(shape, dtype=bool)
    b = _bounds(volume)
    if b is None:
        return out
    lo = (b[0] // f) * f
    hi = -(-b[1] // f) * f
    crop = volume[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
    n = np.array(crop.shape)
    full = -(-n // f) * f
    if np.any(full != n):
        padded = np.zeros(tuple(full), dtype=bool)
        padded[: n[0], : n[1], : n[2]] = crop
        crop = padded
    m = full // f
    counts = crop.reshape(m[0], f, m[1], f, m[2], f).sum(axis=(1, 3, 5), dtype=np.int32)
    blo = lo // f
    out[blo[0] : blo[0] + m[0], blo[1] : blo[1] + m[1], blo[2] : blo[2] + m[2]] = counts >= (
        max(1, (f**3 + 1) // 2) if solid else 1)
    return out


def working_volumes(volumes: VolumeSequence, max_extent: int | None) -> WorkingVolumes:
    """Choose the working resolution from the first frame's extent.

    Parameters
    ----------
    volumes : VolumeSequence
    max_extent : int or None
        Largest extent of the subject, in working voxels (None: never coarsen).
    """
    first = volumes.frame(0)
    factor = 1
    solid = True
    if max_extent is not None and first.any():
        idx = [np.flatnonzero(first.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
        extent = max(int(i[-1] - i[0] + 1) for i in idx)
        factor = max(1, math.ceil(extent / max_extent))
        if factor > 1:
            interior = ndimage.binary_erosion(first)
            solid = interior.sum() >= 0.3 * first.sum()
    g = volumes.grid
    shape = tuple(math.ceil(s / factor) for s in g.shape)
    origin = np.asarray(g.origin) + g.voxel_size * 0.5 * (factor - 1)
    grid = make_grid(shape, origin, g.voxel_size * factor, g.fps, g.up, source=volumes.source)
    return WorkingVolumes(source=volumes, factor=factor, solid=solid, grid=grid)
