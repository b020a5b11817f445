"""Poses over frames that hold no voxel (a dropped or failed frame).

An empty frame carries no evidence of the subject's pose, so the stages that
fit poses to voxels skip it and its poses are bridged: interpolated between
the nearest frames on either side that hold voxels, each body's rotation by
spherical linear interpolation and a point of the body (its centre) along a
straight line, so that the body neither jumps nor swings about the grid
origin. Empty frames after the last occupied one keep its poses. The first
frame is the reference and is never empty (`mcubed.volumes`).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .bodies import BodyMotion

__all__ = ["body_centers", "bridge_motion", "missing_frames"]


def missing_frames(n_occupied) -> np.ndarray:
    """Indices of the frames with no occupied voxel, from per-frame voxel counts."""
    return np.flatnonzero(np.asarray(n_occupied) == 0)


def body_centers(points: np.ndarray, labels: np.ndarray, n_bodies: int,
                 weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted centroid [B, 3] of each body's reference points (labels -1
    ignored; a body without points gets the centroid of all points)."""
    points = np.asarray(points, dtype=float)
    w = np.ones(len(points)) if weights is None else np.asarray(weights, dtype=float)
    keep = labels >= 0
    total = np.bincount(labels[keep], weights=w[keep], minlength=n_bodies)[:n_bodies]
    sums = np.stack([np.bincount(labels[keep], weights=w[keep] * points[keep, k], minlength=n_bodies)[:n_bodies]
                     for k in range(3)], axis=1)
    overall = (w @ points) / max(float(w.sum()), 1e-12)
    return np.where(total[:, None] > 0, sums / np.maximum(total, 1e-12)[:, None], overall)


def bridge_motion(motion: BodyMotion, missing, centers: np.ndarray | None = None) -> BodyMotion:
    """Replace the poses of the ``missing`` frames by ones bridged from their
    neighbours (see the module notes).

    Parameters
    ----------
    motion : BodyMotion
        Poses [T, B]; those of the missing frames are ignored.
    missing : sequence of int
        Frames to bridge (never 0).
    centers : ndarray [B, 3], optional
        A reference-frame point of each body, moved along a straight line
        (default: the grid origin, i.e. translations interpolated linearly).

    Returns
    -------
    BodyMotion
        ``motion`` itself when nothing is missing, else a new one.
    """
    missing = np.unique(np.asarray(missing, dtype=int))
    if missing.size == 0:
        return motion
    t_count, n_bodies = motion.rotations.shape[:2]
    if missing[0] <= 0 or missing[-1] >= t_count:
        raise ValueError(f"cannot bridge frames {missing.tolist()} of {t_count} (frame 0 is the reference)")
    centers = np.zeros((n_bodies, 3)) if centers is None else np.asarray(centers, dtype=float)
    rot = motion.rotations.copy()
    trans = motion.translations.copy()
    valid = np.setdiff1d(np.arange(t_count), missing)
    # Each missing frame lies between the last valid frame before it and the
    # first one after it (if any).
    before = valid[np.searchsorted(valid, missing) - 1]
    after_idx = np.searchsorted(valid, missing)
    tail = after_idx >= valid.size
    rot[missing[tail]] = rot[before[tail]]
    trans[missing[tail]] = trans[before[tail]]
    inner, lo = missing[~tail], before[~tail]
    hi = valid[after_idx[~tail]]
    if inner.size:
        s = (inner - lo) / (hi - lo)
        path = np.einsum("tbij,bj->tbi", rot, centers) + trans  # each body centre's path
        for b in range(n_bodies):
            for a, c in set(zip(lo.tolist(), hi.tolist())):
                frames = (lo == a) & (hi == c)
                slerp = Slerp([0.0, 1.0], Rotation.from_matrix(rot[[a, c], b]))
                rot[inner[frames], b] = slerp(s[frames]).as_matrix()
            p = (1.0 - s)[:, None] * path[lo, b] + s[:, None] * path[hi, b]
            trans[inner, b] = p - rot[inner, b] @ centers[b]
    return BodyMotion(rot, trans)
