"""Body poses registered again with their joints held together.

Each body is first registered on its own (`mcubed.registration`), which is
exact for a body whose surface pins its pose down. A thin limb's does not: a
cylinder four voxels thick slides along its axis and tilts at almost no cost,
and a visual hull's phantom volume beside it pulls it further. Its poses then
disagree with its parent's at any fixed joint (on the built-in human through
the synthetic studio's hull at 2 cm, by 1 to 6 voxels at the elbows, median
over frames), and the joint solved from them, and the skeleton's motion, share
the error.

Once the skeleton is known, every frame's poses are registered again root to
leaves, each body with its joint anchored where its parent's new pose carries
it (point-to-plane ICP plus a point-to-point term for the joint, as in
`mcubed.tracking`), starting from its own pose. The anchor takes away the
motions the surface leaves free near the joint without overruling the
surface elsewhere; the joints are then solved again from these poses. Bodies
whose poses already agree with their parent's at the joint, to a voxel, keep
them (on solid volumes of the built-in subjects, most bodies).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .bodies import BodyMotion
from .parallel import Threads, stage_task
from .progress import progress
from .registration import (
    FrameSurfaces,
    RegistrationParameters,
    Templates,
    register_frame,
)


@dataclass(frozen=True)
class ArticulationParameters:
    """Parameters of the articulated registration.

    Attributes
    ----------
    enabled : bool
    anchor_weight : float
        Weight of a body's joint, as a fraction of its kept surface points (1:
        the joint counts as much as the whole surface).
    iterations : int
        ICP iterations per body and frame (from poses already close: a third
        changed the human's joints by at most 0.02 voxels).
    min_gap : float
        A body whose joint, carried by its own poses, lies within this many
        voxels of where its parent's poses carry it (median over the frames)
        keeps its poses, unless a body above it is registered again: the two
        already agree to the voxels' precision. The choice is made for the
        whole sequence, since poses registered again in some frames and not in
        others would jitter (on the human through the studio's hull, choosing
        frame by frame made the joints accelerate 1.48 times as much as the
        truth; for the whole sequence, 1.30).
    """

    enabled: bool = True
    anchor_weight: float = 1.0
    iterations: int = 2
    min_gap: float = 1.0


def tree_levels(parents: np.ndarray) -> list[np.ndarray]:
    """Bodies by depth below the root: ``levels[d]`` are those ``d`` joints down
    (the root, at depth 0, is not listed)."""
    depth = np.zeros(len(parents), dtype=int)
    for _ in range(len(parents)):  # relaxation: the tree is small
        depth = np.where(parents >= 0, depth[np.maximum(parents, 0)] + 1, 0)
    return [np.flatnonzero(depth == d) for d in range(1, int(depth.max(initial=0)) + 1)]


def _apart(motion: BodyMotion, parents: np.ndarray, joints: np.ndarray, reference: int,
           min_gap: float) -> np.ndarray:
    """Bodies whose joint, carried by their own poses, lies more than ``min_gap``
    voxels from where their parent's poses carry it (median over the frames),
    and every body below one of them."""
    child = np.flatnonzero(parents >= 0)
    own = np.einsum("tbij,bj->tbi", motion.rotations[:, child], joints[child]) + motion.translations[:, child]
    par = np.einsum("tbij,bj->tbi", motion.rotations[:, parents[child]], joints[child]) + motion.translations[
        :, parents[child]]
    gap = np.linalg.norm(own - par, axis=2)
    frames = np.arange(motion.n_frames) != reference
    apart = np.zeros(len(parents), bool)
    apart[child] = np.median(gap[frames], axis=0) > min_gap
    for ids in tree_levels(parents):
        apart[ids] |= apart[parents[ids]]
    return apart


@stage_task("articulated registration")
def articulate_frame(t: int, templates: Templates, surfaces: FrameSurfaces, rotations: np.ndarray,
                     translations: np.ndarray, parents: np.ndarray, levels: list[np.ndarray],
                     joints: np.ndarray, params: ArticulationParameters,
                     icp: RegistrationParameters) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``t``'s poses [B, 3, 3], [B, 3], registered root to leaves with each
    body's joint anchored to its parent's (the root's pose is kept); the task of
    `register_articulated`, one frame of ``rotations`` [T, B, 3, 3] and
    ``translations`` [T, B, 3]. ``levels`` is ``tree_levels(parents)``."""
    rot = rotations[t].copy()
    trans = translations[t].copy()
    if len(surfaces.points[t]) == 0:
        return rot, trans
    tree = surfaces.tree(t)
    for ids in levels:
        # Against the parent's pose as it is now (registered again or not).
        target = np.einsum("bij,bj->bi", rot[parents[ids]], joints[ids]) + trans[parents[ids]]
        r, tr, _ = register_frame(templates.take(ids), tree, rot[ids], trans[ids], icp,
                                  anchors=(joints[ids], target), anchor_weight=params.anchor_weight)
        rot[ids], trans[ids] = r, tr
    return rot, trans


def register_articulated(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion,
                         parents: np.ndarray, joints: np.ndarray, reg: RegistrationParameters,
                         params: ArticulationParameters, reference: int = 0, engine=None,
                         show: bool = False, keep: np.ndarray | None = None) -> BodyMotion:
    """Every frame's poses registered with the joints held together (module notes).

    Parameters
    ----------
    templates : Templates
    surfaces : FrameSurfaces
    motion : BodyMotion
        Poses to start from (the reference frame's stay the identity).
    parents : ndarray [B] int
    joints : ndarray [B, 3]
        Reference-frame joint by which each body hangs from its parent.
    reg : RegistrationParameters
        ICP settings (the iterations are ``params.iterations``).
    params : ArticulationParameters
    engine : Threads or DaskEngine, optional
        Where the frames are registered (frames are independent).
    keep : ndarray [B] bool, optional
        Bodies whose poses are kept as given (their children still hang from
        them).

    Returns
    -------
    BodyMotion
        The same object when disabled or when no body is to be registered.
    """
    if not params.enabled:
        return motion
    if keep is not None:
        parents = np.where(keep, -1, parents)  # a kept body is treated like a root: not registered
    if params.min_gap > 0:
        parents = np.where(_apart(motion, parents, joints, reference, params.min_gap), parents, -1)
    if not (parents >= 0).any():
        return motion
    engine = engine or Threads()
    icp = replace(reg, iterations=params.iterations)
    rot = motion.rotations.copy()
    trans = motion.translations.copy()
    frames = [t for t in range(motion.n_frames) if t != reference]
    done = engine.map(articulate_frame, frames, gil_bound=True, templates=templates, surfaces=surfaces,
                      rotations=motion.rotations, translations=motion.translations, parents=parents,
                      levels=tree_levels(parents), joints=joints, params=params, icp=icp)
    for t, (r, tr) in zip(frames, progress(done, "articulation", show, len(frames))):
        rot[t], trans[t] = r, tr
    return BodyMotion(rot, trans)
