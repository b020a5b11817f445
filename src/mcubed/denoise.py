"""Speck and pinhole removal: voxel noise the analysis should not see.

Silhouette noise, a flickering camera or a carving artefact leaves voxels that
belong to no part of the subject: specks floating around it and pinholes in it.
Each speck is a surface voxel of its own and each pinhole adds surface voxels
inside the body, so a few percent of them distort the ellipsoids that fit the
surface, the identification that compares their motion, and the registration
that matches surfaces; all joints can be lost.

A subject is a few large connected pieces (usually one) and holds no small
enclosed cavity, so before the analysis each frame is cleaned of

* connected groups of occupied voxels (26-connected) smaller than a fraction of
  the frame's occupied voxels, and
* enclosed cavities (6-connected empty voxels that cannot reach the outside)
  smaller than the same fraction, which are filled.

Both thresholds scale with the subject, so the grid's resolution and the
subject's size do not matter; a clean subject is left exactly as it is. The
labels of the output still cover every occupied voxel of the input, specks
included (`mcubed.pipeline.label_voxels` reads the input itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .resolution import WorkingVolumes
from .surface import _bounds

__all__ = ["CleanVolumes", "clean_frame"]

_FULL = ndimage.generate_binary_structure(3, 3)  # 26-connected occupied voxels
_FACE = ndimage.generate_binary_structure(3, 1)  # 6-connected empty voxels (its dual)


def clean_frame(volume: np.ndarray, fraction: float = 0.001) -> np.ndarray:
    """A copy of a bool volume [X, Y, Z] without its specks and pinholes.

    Parameters
    ----------
    volume : ndarray [X, Y, Z] bool
    fraction : float
        Occupied groups and enclosed cavities smaller than this fraction of the
        frame's occupied voxels are removed (filled); 0 returns the volume as is.

    Returns
    -------
    ndarray [X, Y, Z] bool
        The largest group is always kept, so an occupied frame stays occupied.
    """
    if fraction <= 0:
        return volume
    b = _bounds(volume)
    if b is None:
        return volume
    lo, hi = b
    box = tuple(slice(int(a), int(c)) for a, c in zip(lo, hi))
    crop = volume[box]
    floor = fraction * float(np.count_nonzero(crop))
    labels, n = ndimage.label(crop, structure=_FULL)
    cleaned = crop
    if n > 1:
        sizes = np.bincount(labels.ravel(), minlength=n + 1)
        sizes[0] = 0
        keep = sizes >= min(floor, float(sizes.max()))
        keep[0] = False
        cleaned = keep[labels]
    # Cavities: empty components of the padded crop that do not touch its border.
    padded = np.ones(tuple(s + 2 for s in crop.shape), bool)  # empty all around
    padded[1:-1, 1:-1, 1:-1] = ~cleaned
    empty, m = ndimage.label(padded, structure=_FACE)
    if m > 1:
        cavity = np.bincount(empty.ravel(), minlength=m + 1)
        cavity[0] = 0
        cavity[empty[0, 0, 0]] = 0  # the outside (the padding is all one component)
        fill = (cavity > 0) & (cavity < floor)
        if fill.any():
            cleaned = cleaned | fill[empty[1:-1, 1:-1, 1:-1]]
    if cleaned is crop:
        return volume
    out = np.zeros_like(volume)
    out[box] = cleaned
    return out


@dataclass
class CleanVolumes:
    """Working volumes (`mcubed.resolution.WorkingVolumes`) seen through
    `clean_frame`: what the analysis stages read.

    ``source`` and ``factor`` are those of the wrapped volumes, so the labelling
    stage still labels every voxel of the input.
    """

    volumes: WorkingVolumes
    fraction: float

    @property
    def n_frames(self) -> int:
        return self.volumes.n_frames

    @property
    def grid(self):
        return self.volumes.grid

    @property
    def source(self):
        return self.volumes.source

    @property
    def factor(self) -> int:
        return self.volumes.factor

    def frame_source(self, t: int):
        return self.volumes.frame_source(t)

    def frame(self, t: int) -> np.ndarray:
        return clean_frame(self.volumes.frame(t), self.fraction)
