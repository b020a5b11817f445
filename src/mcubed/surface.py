"""Surface voxels of an occupancy volume.

M³ fits its ellipsoidal shells to the surface of the subject; volumes may be solid
or surface-only, so the surface is taken as the occupied voxels with at least one
empty face neighbour (6-connectivity), which is the whole volume for a shell input.
All work happens on the bounding box of the occupied voxels, so cost follows the
subject, not the grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage


@dataclass
class FrameVoxels:
    """The occupied voxels of one frame, cropped to their bounding box.

    Attributes
    ----------
    lo : ndarray [3] int
        Voxel index of the crop's first corner in the full grid.
    crop : ndarray [X', Y', Z'] bool
        Occupancy inside the crop.
    occupied : ndarray [M, 3] int16
        Indices (full grid) of every occupied voxel, in `numpy.flatnonzero` order of
        the full volume.
    surface : ndarray [M] bool
        Which occupied voxels are surface voxels.
    """

    lo: np.ndarray
    crop: np.ndarray
    occupied: np.ndarray
    surface: np.ndarray

    @property
    def surface_points(self) -> np.ndarray:
        """Surface voxel indices as float [S, 3]."""
        return self.occupied[self.surface].astype(float)

    @property
    def n_occupied(self) -> int:
        return int(self.occupied.shape[0])

    def surface_normals(self, sigma: float = 1.0) -> np.ndarray:
        """Outward unit normals [S, 3] of the surface voxels (in `occupied` order).

        The normal is minus the gradient of the occupancy smoothed by a Gaussian of
        ``sigma`` voxels, by central differences at each surface voxel; smoothing
        first turns the staircase of a voxel surface into the direction of the
        surface it samples.
        """
        pad = 3
        vol = np.pad(self.crop.astype(np.float32), pad)
        smooth = ndimage.gaussian_filter(vol, sigma, truncate=2.5)
        ijk = self.occupied[self.surface].astype(np.int64) - self.lo + pad
        i, j, k = ijk.T
        grad = np.stack([
            smooth[i + 1, j, k] - smooth[i - 1, j, k],
            smooth[i, j + 1, k] - smooth[i, j - 1, k],
            smooth[i, j, k + 1] - smooth[i, j, k - 1],
        ], axis=1)
        norm = np.linalg.norm(grad, axis=1, keepdims=True)
        return np.where(norm > 1e-6, -grad / np.maximum(norm, 1e-6), 0.0).astype(np.float32)

    def sample(self, interior_share: float = 0.5) -> "VoxelSample":
        """A weighted subset of the voxels for fitting and tracking.

        Every surface voxel is kept (the fitting error D is measured on them); the
        interior, which only contributes to the moments, is pooled in blocks of
        s³ voxels, each block one sample at the centroid of its interior voxels
        weighted by their number, with s the smallest block size that keeps at
        most ``interior_share`` interior samples per surface voxel. The number of
        points, and the cost of what follows, then grows with the subject's
        surface rather than its volume, at any voxel size. Pooling (rather than
        keeping one voxel in s³ with weight s³) keeps the first moments exact, so
        a piece's centroid moves smoothly with the subject instead of jumping as
        lattice voxels enter and leave it.
        """
        surface = self.surface
        n_surf = int(surface.sum())
        n_int = self.n_occupied - n_surf
        stride = 1
        while n_int / stride**3 > interior_share * max(n_surf, 1):
            stride += 1
        if stride == 1:
            return VoxelSample(points=self.occupied.astype(np.float32), surface=surface.copy(),
                               weights=np.ones(self.n_occupied, np.float32), stride=1)
        inner = self.occupied[~surface].astype(np.int64)
        block = inner // stride
        span = block.max(axis=0) + 1 if len(block) else np.ones(3, np.int64)
        key = (block[:, 0] * span[1] + block[:, 1]) * span[2] + block[:, 2]
        _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        centroids = np.stack([np.bincount(inverse, inner[:, i], len(counts)) for i in range(3)], axis=1)
        centroids /= counts[:, None]
        n_blocks = len(counts)
        return VoxelSample(
            # float32 holds voxel indices exactly and halves what a long
            # sequence keeps in memory; arithmetic with it promotes to float64.
            points=np.concatenate([self.occupied[surface], centroids]).astype(np.float32),
            surface=np.concatenate([np.ones(n_surf, bool), np.zeros(n_blocks, bool)]),
            weights=np.concatenate([np.ones(n_surf), counts]).astype(np.float32),
            stride=stride,
        )


@dataclass
class VoxelSample:
    """A weighted subset of a frame's occupied voxels (see `FrameVoxels.sample`).

    Attributes
    ----------
    points : ndarray [S, 3] float
        Voxel coordinates: the surface voxels, then the interior blocks' centroids.
    surface : ndarray [S] bool
    weights : ndarray [S] float
        Voxels each sample stands for.
    stride : int
        Edge of the interior blocks.
    """

    points: np.ndarray
    surface: np.ndarray
    weights: np.ndarray
    stride: int


def _bounds(volume: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Inclusive-exclusive bounding box of the occupied voxels, or None if empty."""
    # Reduce along x first on a flat view: one pass over the data instead of three.
    yz = volume.any(axis=0)
    if not yz.any():
        return None
    ys = np.flatnonzero(yz.any(axis=1))
    zs = np.flatnonzero(yz.any(axis=0))
    slab = volume[:, ys[0] : ys[-1] + 1, zs[0] : zs[-1] + 1]
    xs = np.flatnonzero(slab.any(axis=(1, 2)))
    lo = np.array([xs[0], ys[0], zs[0]])
    hi = np.array([xs[-1], ys[-1], zs[-1]]) + 1
    return lo, hi


def _nonzero(crop: np.ndarray, lo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices into ``crop`` of its occupied voxels, and their indices [M, 3]
    (int16) in the volume whose voxel ``lo`` is the crop's first, in C order.

    `numpy.nonzero` of a 3-D array is several times slower than the flat search
    and the unravelling done here by integer division (and holds the GIL)."""
    flat = np.flatnonzero(crop)
    ijk = np.empty((flat.size, 3), np.int16)
    rest, ijk[:, 2] = np.divmod(flat, crop.shape[2])
    ijk[:, 0], ijk[:, 1] = np.divmod(rest, crop.shape[1])
    ijk += lo.astype(np.int16)
    return flat, ijk


def occupied_voxels(volume: np.ndarray) -> np.ndarray:
    """Indices [M, 3] (int16) of the occupied voxels, in `numpy.flatnonzero` order."""
    b = _bounds(volume)
    if b is None:
        return np.zeros((0, 3), np.int16)
    lo, hi = b
    return _nonzero(volume[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]], lo)[1]


def occupancy_crop(volume: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bounding box of a volume's occupied voxels: its first voxel ``lo`` [3]
    and the volume's view on it (an empty crop at the origin for an empty volume)."""
    b = _bounds(volume)
    if b is None:
        return np.zeros(3, int), np.zeros((0, 0, 0), bool)
    lo, hi = b
    return lo, volume[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]


def frame_voxels(volume: np.ndarray) -> FrameVoxels:
    """Occupied and surface voxels of a bool volume [X, Y, Z].

    Returns an empty `FrameVoxels` (no occupied voxel) for an empty volume.
    """
    lo, crop = occupancy_crop(volume)
    if crop.size == 0:
        return FrameVoxels(lo, crop, np.zeros((0, 3), np.int16), np.zeros(0, bool))
    # Pad so that voxels on the crop's border see the empty outside.
    shape = tuple(n + 2 for n in crop.shape)
    padded = np.zeros(shape, bool)  # (np.pad is slow on small arrays)
    padded[1:-1, 1:-1, 1:-1] = crop
    # Padding keeps C order, so the padded volume's flat indices list the
    # occupied voxels as the crop's would; a face neighbour is a fixed flat
    # offset away. Looking up the six neighbours of the occupied voxels only,
    # rather than eroding the whole crop (`scipy.ndimage.binary_erosion` with
    # its default cross gives the same voxels), took this function from 1.5 to
    # 1.1 ms per frame of the built-in human at 128³.
    flat = np.flatnonzero(padded)
    values = padded.ravel()
    interior = values[flat - 1] & values[flat + 1]
    for step in (shape[2], shape[1] * shape[2]):
        interior &= values[flat - step]
        interior &= values[flat + step]
    occupied = np.empty((flat.size, 3), np.int16)
    rest, occupied[:, 2] = np.divmod(flat, shape[2])
    occupied[:, 0], occupied[:, 1] = np.divmod(rest, shape[1])
    occupied += (lo - 1).astype(np.int16)
    return FrameVoxels(lo=lo, crop=crop, occupied=occupied, surface=~interior)
