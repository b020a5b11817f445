"""Degradations of voxel sequences, for measuring the pipeline's robustness.

Real volumes are never as clean as rendered ones: silhouette noise flips
voxels, a camera drops a frame, a limb rests against the torso. These functions
apply such faults to an occupancy array, reproducibly from a seed, so the
pipeline can be scored against the ground truth of the clean sequence (the
labels of a degraded sequence are not those of its ground truth, but the joints
and bodies are). A limb held against the torso is a motion, not a fault of the
volumes: see ``human(arm_rest=True)`` in `mcubed.synth.subjects`.

Every function leaves its input untouched and returns a new array.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..groundtruth import GroundTruth

__all__ = ["degraded_ground_truth", "drop_frames", "empty_frames", "flip_frame", "flip_voxels", "noise_box",
           "pick_frames"]


def noise_box(frame: np.ndarray, margin: float = 0.1) -> tuple[slice, slice, slice] | None:
    """The box in which `flip_frame` flips voxels: the bounding box of the
    occupied voxels, grown on every side by ``margin`` times its longest side
    (at least one voxel) and clipped to the grid.

    Returns None for an empty frame.
    """
    occupied = np.argwhere(frame)
    if len(occupied) == 0:
        return None
    lo, hi = occupied.min(axis=0), occupied.max(axis=0) + 1
    grow = max(1, int(np.ceil(margin * float((hi - lo).max()))))
    lo = np.maximum(lo - grow, 0)
    hi = np.minimum(hi + grow, frame.shape)
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))


def flip_frame(frame: np.ndarray, fraction: float, rng: np.random.Generator,
               margin: float = 0.1) -> np.ndarray:
    """Flip voxels of one frame at random.

    The number of flipped voxels is ``round(fraction × occupied voxels)``; they
    are distinct voxels drawn uniformly from the subject's grown bounding box
    (`noise_box`). Voxels of the subject become holes and voxels around it
    become isolated specks, in proportion to how much of the box the subject
    fills, as with silhouette noise that is independent from voxel to voxel. The
    box keeps the count meaningful: flips spread over a mostly empty grid would
    all land far from the subject, where any pipeline ignores them.

    Parameters
    ----------
    frame : ndarray [X, Y, Z] bool
    fraction : float
        Flips as a fraction of the frame's occupied voxels (0.02 = 2 %).
    rng : numpy.random.Generator
    margin : float
        Growth of the bounding box, as a fraction of its longest side.

    Returns
    -------
    ndarray [X, Y, Z] bool
        A flipped copy (an empty frame stays empty).
    """
    if fraction < 0:
        raise ValueError(f"fraction must be non-negative, got {fraction}")
    out = np.array(frame, dtype=bool, copy=True)
    box = noise_box(out, margin)
    if box is None:
        return out
    view = out[box]  # a view: flipping it flips ``out``
    n_flip = min(round(fraction * np.count_nonzero(out)), view.size)
    picked = rng.choice(view.size, size=n_flip, replace=False)
    flat = np.unravel_index(picked, view.shape)
    view[flat] = ~view[flat]
    return out


def flip_voxels(occupancy: np.ndarray, fraction: float = 0.02, seed: int = 0,
                margin: float = 0.1) -> np.ndarray:
    """`flip_frame` on every frame of a sequence [T, X, Y, Z].

    Frame ``t`` draws from its own generator, seeded by ``(seed, t)``, so a
    frame's noise does not depend on the other frames (a sequence can be
    degraded frame by frame with the same result).
    """
    occupancy = np.asarray(occupancy)
    out = np.empty(occupancy.shape, dtype=bool)
    for t in range(occupancy.shape[0]):
        out[t] = flip_frame(occupancy[t], fraction, np.random.default_rng([seed, t]), margin)
    return out


def pick_frames(n_frames: int, count: int, seed: int = 0) -> np.ndarray:
    """``count`` distinct frames drawn uniformly among ``1 … n_frames − 2``.

    The first frame is the pipeline's reference and the last one has no
    successor to bridge towards, so neither is picked.

    Returns
    -------
    ndarray [count] int, sorted
    """
    inner = n_frames - 2
    if count < 0 or count > max(inner, 0):
        raise ValueError(f"cannot pick {count} inner frames of {n_frames}")
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(np.arange(1, n_frames - 1), size=count, replace=False)) if count else np.zeros(0, int)


def empty_frames(occupancy: np.ndarray, frames) -> np.ndarray:
    """A copy of ``occupancy`` [T, X, Y, Z] with the given frames emptied (a
    camera or reconstruction failure: the frame exists but holds no voxel)."""
    out = np.array(occupancy, dtype=bool, copy=True)
    out[np.asarray(frames, dtype=int)] = False
    return out


def degraded_ground_truth(gt: GroundTruth, clean: np.ndarray, degraded: np.ndarray) -> GroundTruth:
    """The ground truth of a degraded sequence, for `mcubed.evaluate.evaluate`.

    Joints and body poses are the clean sequence's; the voxel labels are those
    of the degraded sequence's occupied voxels (in its ``flatnonzero`` order):
    a voxel of the subject keeps its body, a spurious voxel gets -1, which the
    segmentation scores skip, and holes and emptied frames simply have no label.

    Parameters
    ----------
    gt : GroundTruth
        Of the clean sequence.
    clean, degraded : ndarray [T, X, Y, Z] bool
        The clean occupancy ``gt`` labels and its degraded version.
    """
    if clean.shape != degraded.shape or clean.shape[0] != gt.n_frames:
        raise ValueError(f"shapes {clean.shape} and {degraded.shape} do not match {gt.n_frames} frames")
    labels, offsets = [], np.zeros(gt.n_frames + 1, dtype=np.int64)
    for t in range(gt.n_frames):
        full = np.full(clean.shape[1:], -1, dtype=np.int32)
        full[clean[t]] = gt.frame_labels(t)
        labels.append(full[degraded[t]])
        offsets[t + 1] = offsets[t] + labels[-1].size
    return replace(gt, voxel_labels=np.concatenate(labels), voxel_label_offsets=offsets)


def drop_frames(occupancy: np.ndarray, gt: GroundTruth, frames) -> tuple[np.ndarray, GroundTruth]:
    """The sequence and its ground truth without the given frames: frames lost
    without a trace, so the motion jumps where they were (compare
    `empty_frames`, where the frame is still there, empty)."""
    frames = np.asarray(frames, dtype=int)
    keep = np.setdiff1d(np.arange(gt.n_frames), frames)
    labels = [gt.frame_labels(t) for t in keep]
    offsets = np.concatenate([[0], np.cumsum([len(lab) for lab in labels])]).astype(np.int64)
    out = replace(gt, joint_positions=gt.joint_positions[keep], body_transforms=gt.body_transforms[keep],
                  voxel_labels=np.concatenate(labels) if labels else np.zeros(0, np.int32),
                  voxel_label_offsets=offsets)
    return np.asarray(occupancy)[keep], out
