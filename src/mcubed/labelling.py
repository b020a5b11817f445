"""A body for every occupied voxel of every frame.

Reference labels
    In the reference frame every occupied voxel first takes the body of its
    nearest tracked sample (whose body comes from identification). Where that
    is wrong, the body's motion says so: a voxel of body b, carried to frame t by
    b's pose, lands inside the subject in every frame, while carried by a
    neighbour's pose it leaves the subject whenever the joint between them bends.
    Each reference voxel therefore takes, among the bodies near it, the one whose
    motion keeps it inside the subject most often over a set of frames (its
    first label when no neighbour does better).

Frame labels
    A voxel of frame t belongs to body b when b's inverse pose carries it onto a
    reference voxel of b. Where several bodies claim a voxel (they overlap in
    frame t, e.g. behind a bent knee), the one it lies deepest in wins; a voxel no
    body claims (the subject's shape changed, or a phantom volume) takes the body
    of its nearest claimed voxel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .bodies import BodyMotion


@dataclass
class ReferenceLabels:
    """Body labels of the reference frame on a dense crop.

    Attributes
    ----------
    lo : ndarray [3] int
        Voxel index of the crop's first corner.
    labels : ndarray [X', Y', Z'] int16
        Body of each voxel, -1 where empty.
    depth : ndarray [X', Y', Z'] float32
        Distance (voxels) from each labelled voxel to the nearest voxel of another
        body or of empty space.
    n_bodies : int
    """

    lo: np.ndarray
    labels: np.ndarray
    depth: np.ndarray
    n_bodies: int

    @classmethod
    def from_points(cls, occupied: np.ndarray, labels: np.ndarray, n_bodies: int) -> "ReferenceLabels":
        occupied = np.asarray(occupied, dtype=np.int64)
        lo = occupied.min(axis=0) - 2
        shape = tuple(occupied.max(axis=0) - lo + 3)
        vol = np.full(shape, -1, dtype=np.int16)
        rel = occupied - lo
        vol[rel[:, 0], rel[:, 1], rel[:, 2]] = labels
        return cls(lo=lo, labels=vol, depth=_depth(vol, n_bodies), n_bodies=n_bodies)

    def lookup(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Label and depth at (fractional) voxel positions, -1 / 0 outside the crop."""
        idx = np.rint(points).astype(np.int64) - self.lo
        inside = np.all((idx >= 0) & (idx < np.array(self.labels.shape)), axis=1)
        lab = np.full(len(points), -1, dtype=np.int16)
        dep = np.zeros(len(points), dtype=np.float32)
        i = idx[inside]
        lab[inside] = self.labels[i[:, 0], i[:, 1], i[:, 2]]
        dep[inside] = self.depth[i[:, 0], i[:, 1], i[:, 2]]
        return lab, dep


def _depth(vol: np.ndarray, n_bodies: int) -> np.ndarray:
    depth = np.zeros(vol.shape, dtype=np.float32)
    for b in range(n_bodies):
        mask = vol == b
        if not mask.any():
            continue
        sl = ndimage.find_objects(mask.astype(np.int8))[0]
        sl = tuple(slice(max(s.start - 1, 0), s.stop + 1) for s in sl)
        sub = mask[sl]
        d = ndimage.distance_transform_edt(sub).astype(np.float32)
        depth[sl][sub] = d[sub]
    return depth


def nearest_labels(points: np.ndarray, sample_points: np.ndarray, sample_labels: np.ndarray) -> np.ndarray:
    """Label of the nearest labelled sample for each point."""
    keep = sample_labels >= 0
    tree = cKDTree(sample_points[keep])
    _, nearest = tree.query(points, k=1)
    return sample_labels[keep][nearest]


def refine_reference_labels(
    occupied: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    frames: dict[int, tuple[np.ndarray, np.ndarray]],
    n_bodies: int,
    reach: float = 4.0,
    margin: float = 0.1,
) -> np.ndarray:
    """Relabel reference voxels by which nearby body's motion keeps them inside.

    Parameters
    ----------
    occupied : ndarray [M, 3] int
        Occupied voxels of the reference frame.
    labels : ndarray [M] int
        Their first labels.
    motion : BodyMotion
    frames : dict of int to (lo, crop)
        Occupancy crops of the frames to test against.
    n_bodies : int
    reach : float
        Bodies within this many voxels of a voxel are its candidates.
    margin : float
        A candidate must keep the voxel inside in this fraction of the frames more
        often than its first label does to take it.

    Returns
    -------
    ndarray [M] int
    """
    ref = ReferenceLabels.from_points(occupied, labels, n_bodies)
    rel = np.asarray(occupied, dtype=np.int64) - ref.lo
    ball = ndimage.generate_binary_structure(3, 1)
    iterations = max(1, int(round(reach)))
    x = occupied.astype(float)
    score = np.full((len(x), n_bodies), -np.inf)
    for b in range(n_bodies):
        near = ndimage.binary_dilation(ref.labels == b, ball, iterations=iterations)
        cand = near[rel[:, 0], rel[:, 1], rel[:, 2]]
        if not cand.any():
            continue
        pts = x[cand]
        inside = np.zeros(len(pts))
        for t, (lo, crop) in frames.items():
            moved = pts @ motion.rotations[t, b].T + motion.translations[t, b]
            idx = np.rint(moved).astype(np.int64) - lo
            ok = np.all((idx >= 0) & (idx < np.array(crop.shape)), axis=1)
            hit = np.zeros(len(pts), bool)
            i = idx[ok]
            hit[ok] = crop[i[:, 0], i[:, 1], i[:, 2]]
            inside += hit
        score[cand, b] = inside / max(len(frames), 1)
    own = score[np.arange(len(x)), labels]
    best = np.argmax(score, axis=1)
    better = score[np.arange(len(x)), best] > own + margin
    return np.where(better, best, labels).astype(labels.dtype)


def label_frame(occupied: np.ndarray, ref: ReferenceLabels, motion: BodyMotion, t: int) -> np.ndarray:
    """Body of every occupied voxel of frame ``t`` (see module notes).

    Parameters
    ----------
    occupied : ndarray [M, 3]
        The frame's occupied voxels.
    ref : ReferenceLabels
    motion : BodyMotion
    t : int

    Returns
    -------
    ndarray [M] int16
    """
    x = occupied.astype(float)
    best = np.full(len(x), -1, dtype=np.int16)
    best_depth = np.full(len(x), -np.inf, dtype=np.float32)
    for b in range(ref.n_bodies):
        back = (x - motion.translations[t, b]) @ motion.rotations[t, b]  # R^T (x - t)
        lab, dep = ref.lookup(back)
        claim = (lab == b) & (dep > best_depth)
        best[claim] = b
        best_depth[claim] = dep[claim]
    missing = best < 0
    if missing.any() and (~missing).any():
        best[missing] = nearest_labels(x[missing], x[~missing], best[~missing])
    return best
