"""How far each body's pose can be trusted, frame by frame.

A body's pose is registered to the frame's whole surface, and a thin limb that
has lost its own surface fits as well on the next one: a forearm swinging past
the thigh settles on the thigh and stays there, its points as near a surface
voxel as ever. What gives it away is whose surface it is. Carried by its pose,
a body's template should land on surface voxels that no other body, at its
own pose, explains (`mcubed.labelling.explained`). A lost pose leaves most of
its template on other bodies' surfaces or off the surface, where the body's
true pose would leave little of it there.

The share of a body's template that lands on such a voxel is its pose's
*reliability* in that frame. Its level depends on the body (a thin part has
many points beside the joint, whose surface the neighbour explains as well),
so a frame is judged against the body's own best frames: `reliable_frames`
keeps the frames in which both bodies of a joint reach ``share`` of their
90th-percentile reliability, and the joint is solved from those
(`mcubed.skeleton.build_skeleton`). A body whose poses are all as good keeps
every frame.
"""

from __future__ import annotations

import numpy as np

from .bodies import BodyMotion
from .labelling import ReferenceLabels, claims
from .parallel import Threads, stage_task
from .registration import FrameSurfaces, Templates


def pose_reliability(templates: Templates, surfaces: FrameSurfaces, reference: ReferenceLabels,
                     motion: BodyMotion, radius: float, tolerance: float,
                     engine=None) -> np.ndarray:
    """Share of each body's template that its pose puts on its own surface.

    Parameters
    ----------
    templates : Templates
        The bodies' reference surface points.
    surfaces : FrameSurfaces
        Every frame's surface voxels.
    reference : ReferenceLabels
        The reference frame's labelled voxels (what each body explains).
    motion : BodyMotion
        Every frame's poses.
    radius : float
        Voxels: a surface voxel within this distance of a body's reference
        voxels, carried by its pose, is explained by that body.
    tolerance : float
        Voxels: a template point farther than this from every surface voxel is
        off the surface.
    engine : Threads or DaskEngine, optional
        Runs the frames (default `mcubed.parallel.Threads`, which gives them to
        forked processes).

    Returns
    -------
    ndarray [T, B]
        For every frame and body, the share of the body's template points
        whose nearest surface voxel lies within ``tolerance`` and is explained
        by no other body (0 for frames without voxels and bodies without
        points).
    """
    engine = engine or Threads()
    frames = range(motion.n_frames)
    surfaces.build_trees()  # in this process, which queries them again
    return np.stack(list(engine.map(_frame_reliability, frames, gil_bound=True, templates=templates,
                                    surfaces=surfaces, reference=reference, motion=motion, radius=radius,
                                    tolerance=tolerance)))


@stage_task("skeleton")
def _frame_reliability(t: int, templates: Templates, surfaces: FrameSurfaces, reference: ReferenceLabels,
                       motion: BodyMotion, radius: float, tolerance: float) -> np.ndarray:
    """`pose_reliability` of frame ``t`` [B]."""
    n = templates.n_bodies
    if not len(surfaces.points[t]):
        return np.zeros(n)
    body, points = templates.body, templates.points
    rot, trans = motion.rotations[t], motion.translations[t]
    moved = np.einsum("pij,pj->pi", rot[body], points) + trans[body]
    dist, near = surfaces.tree(t).query(moved)
    # Only the surface voxels some template point landed nearest to matter.
    hit, slot = np.unique(near, return_inverse=True)
    pts = np.asarray(surfaces.points[t], dtype=float)[hit]
    claimed = claims(pts, reference, rot, trans, range(n), radius)  # [B, H]
    others = claimed.sum(axis=0)[slot] - claimed[body, slot]
    own = (dist <= tolerance) & (others == 0)
    counts = np.bincount(body, minlength=n).astype(float)
    return np.bincount(body, weights=own, minlength=n) / np.maximum(counts, 1.0)


def reliable_frames(parent: np.ndarray, child: np.ndarray, share: float,
                    min_frames: int) -> np.ndarray | None:
    """Frames in which both bodies' poses are about as reliable as at their best.

    Parameters
    ----------
    parent, child : ndarray [T]
        The two bodies' `pose_reliability`.
    share : float
        A frame is kept when each body reaches this share of its own 90th
        percentile.
    min_frames : int
        With fewer frames kept, None.

    Returns
    -------
    ndarray of int or None
        The frames kept, in order; None when there are too few (the caller
        then uses every frame) or when every frame is kept.
    """
    keep = np.ones(len(parent), dtype=bool)
    for w in (parent, child):
        keep &= w >= share * np.quantile(w, 0.9)
    if keep.all() or keep.sum() < min_frames:
        return None
    return np.flatnonzero(keep)
