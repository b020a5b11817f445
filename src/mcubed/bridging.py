"""Frames that hold no voxel (a dropped or failed frame).

An empty frame carries no evidence of the subject, so the pipeline analyses the
other frames as if the empty ones had never been recorded (`FrameSubset`) and
then puts them back, bridged: each body's rotation interpolated by spherical
linear interpolation between the nearest frames on either side that hold
voxels, and a point of the body (its joint) moved along a straight line, so
that the body neither jumps nor swings about the grid origin (`bridge_motion`,
`expand_motion`). Empty frames after the last occupied one keep its poses. The
first frame is the reference and is never empty (`mcubed.volumes`).

Analysing the occupied frames only matters: holding the ellipsoids still over
the gap, registering around it and bridging the poses in place shifted joints
of the human by up to 2 voxels (`benchmarks/bench_robustness.py`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .bodies import BodyMotion

__all__ = [
    "FrameSubset",
    "bridge_motion",
    "expand_motion",
    "expand_offsets",
    "expand_positions",
    "held_frames",
    "missing_frames",
]


def missing_frames(n_occupied) -> np.ndarray:
    """Indices of the frames with no occupied voxel, from per-frame voxel counts."""
    return np.flatnonzero(np.asarray(n_occupied) == 0)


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


@dataclass
class FrameSubset:
    """The frames ``frames`` of a volume sequence (or of its working or cleaned
    view), renumbered 0, 1, …: what the analysis reads when some frames are
    empty. ``source`` is the same subset of the wrapped view's input, so the
    labelling stage reads the same frames at the input's resolution."""

    volumes: object
    frames: np.ndarray

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def grid(self):
        return self.volumes.grid

    @property
    def source(self) -> FrameSubset:
        return FrameSubset(self.volumes.source, self.frames)

    @property
    def factor(self) -> int:
        return self.volumes.factor

    def frame(self, t: int) -> np.ndarray:
        return self.volumes.frame(int(self.frames[t]))

    def frame_source(self, t: int):
        return self.volumes.frame_source(int(self.frames[t]))


def expand_motion(motion: BodyMotion, present: np.ndarray, n_frames: int,
                  centers: np.ndarray | None = None) -> BodyMotion:
    """Poses of the ``present`` frames [T', B] put back among ``n_frames`` frames,
    the others bridged (`bridge_motion`)."""
    if len(present) == n_frames:
        return motion
    n_bodies = motion.rotations.shape[1]
    rot = np.tile(np.eye(3), (n_frames, n_bodies, 1, 1))
    trans = np.zeros((n_frames, n_bodies, 3))
    rot[present], trans[present] = motion.rotations, motion.translations
    return bridge_motion(BodyMotion(rot, trans), np.setdiff1d(np.arange(n_frames), present), centers)


def expand_positions(positions: np.ndarray, present: np.ndarray, n_frames: int) -> np.ndarray:
    """Per-frame positions [T', ...] put back among ``n_frames`` frames, the
    others interpolated linearly (held after the last present frame)."""
    if len(present) == n_frames:
        return positions
    flat = positions.reshape(len(present), -1)
    t = np.arange(n_frames)
    out = np.stack([np.interp(t, present, flat[:, k]) for k in range(flat.shape[1])], axis=1)
    return out.reshape((n_frames,) + positions.shape[1:])


def expand_offsets(offsets: np.ndarray, present: np.ndarray, n_frames: int) -> np.ndarray:
    """Per-frame label offsets [T' + 1] with the missing frames put back, empty."""
    counts = np.zeros(n_frames, dtype=np.int64)
    counts[present] = np.diff(offsets)
    return np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)


def held_frames(present: np.ndarray, n_frames: int) -> np.ndarray:
    """For every frame, the index (among the present frames) of the last present
    frame at or before it: how per-frame records are put back, held."""
    return np.maximum(np.searchsorted(present, np.arange(n_frames), side="right") - 1, 0)
