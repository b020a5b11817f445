"""Speck removal: voxels of noise the analysis should not see.

Silhouette noise, a flickering camera or a carving artefact leaves voxels that
belong to no part of the subject: specks floating around it and pinholes in it.
Each speck is a little surface of its own, so a few percent of them distort the
ellipsoids that fit the surface, the identification that compares their
motion and the registration that matches surfaces: with 2 % of the voxels of
the built-in human flipped at random (`mcubed.synth.degrade`), 10 of its 11
joints were lost.

A subject is a few large connected pieces (usually one), so before the
analysis each frame is cleaned of the connected groups of occupied voxels
(26-connected) smaller than a fraction of the frame's occupied voxels. A
first look at the frame's 2×2×2 blocks, eight times cheaper to label, passes
the frames that are in one piece. The
threshold scales with the subject, so the grid's resolution and the subject's
size do not matter, and a subject in one piece is left exactly as it is.

Pinholes are left alone: filling enclosed cavities made no measurable
difference under noise (the holes lie inside the bodies, away from the
surface the stages fit), but it does change clean subjects, where a voxel or
two can be enclosed between touching parts. The labels of the output still
cover every occupied voxel of the input, specks included
(`mcubed.pipeline.label_voxels` reads the input itself).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .resolution import WorkingVolumes
from .surface import _bounds

__all__ = ["CleanVolumes", "remove_specks"]

_FULL = ndimage.generate_binary_structure(3, 3)  # 26-connected occupied voxels


def remove_specks(volume: np.ndarray, fraction: float = 0.001) -> np.ndarray:
    """A bool volume [X, Y, Z] without its small groups of occupied voxels.

    Parameters
    ----------
    volume : ndarray [X, Y, Z] bool
    fraction : float
        Groups (26-connected) of fewer voxels than this fraction of the frame's
        occupied voxels are removed; 0 returns the volume as is.

    Returns
    -------
    ndarray [X, Y, Z] bool
        ``volume`` itself when nothing is removed, else a cleaned copy. The
        largest group is always kept, so an occupied frame stays occupied.
    """
    if fraction <= 0:
        return volume
    b = _bounds(volume)
    if b is None:
        return volume
    box = tuple(slice(int(a), int(c)) for a, c in zip(*b))
    crop = volume[box]
    if _one_piece(crop):
        return volume
    labels, n = ndimage.label(crop, structure=_FULL)
    if n <= 1:
        return volume
    sizes = np.bincount(labels.ravel(), minlength=n + 1)
    sizes[0] = 0
    keep = sizes >= min(fraction * float(sizes.sum()), float(sizes.max()))
    keep[0] = False
    if keep[1:].all():
        return volume
    out = np.zeros_like(volume)
    out[box] = keep[labels]
    return out


def _one_piece(crop: np.ndarray) -> bool:
    """Whether the occupied 2×2×2 blocks of ``crop`` form one 26-connected
    group: a cheap first look (eight times fewer cells to label, most frames
    are one piece). A speck nearly touching the subject can hide in its block
    group; it is then a bump on the surface rather than a surface of its own."""
    pad = [(0, int(n % 2)) for n in crop.shape]
    fine = np.pad(crop, pad) if any(p[1] for p in pad) else np.ascontiguousarray(crop)
    f8 = fine.view(np.uint8)
    # Eight strided views ORed: far cheaper than a reduction over a reshape.
    blocks = np.zeros(tuple(n // 2 for n in fine.shape), dtype=np.uint8)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                blocks |= f8[i::2, j::2, k::2]
    return ndimage.label(blocks, structure=_FULL)[1] <= 1


@dataclass
class CleanVolumes:
    """Working volumes (`mcubed.resolution.WorkingVolumes`) seen through
    `remove_specks`: what the analysis stages read.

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
        return remove_specks(self.volumes.frame(t), self.fraction)
