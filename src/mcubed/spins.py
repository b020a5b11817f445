"""A limb's turn about its own bone, where its voxels do not show it, kept steady.

A limb that is round about its bone fits its voxels equally well at any turn
about that line, so each frame's registration leaves the turn where its start
and the voxel noise put it: on the built-in human at 128³ the registered limbs
turn by up to 140° relative to their parents between consecutive frames, where
the true motion never turns by more than 5°. Joint positions do not see it, as
they lie on the bones, but the output motion does: the smoothing averages poses
half a turn apart, and the BVH spun a thigh by 160° in one frame. An animator's
rig shows every such spin.

So, for each body below the root, the turn of its pose relative to its parent's
is split into a swing and a twist about the body's bone (the swing-twist
decomposition of a rotation; the bone runs from the body's joint to its one
child's joint, or to the centre of its template when it has none or several).
The candidates in every frame are the registered pose and that pose turned
about the bone by ``turns`` even steps of a full turn, those of them that carry
the body's template onto its own reference-frame surface within ``margin``:
turns its shape does not show (all of them for a round limb, a half turn for a
flat one, none for a torso or a shin with its foot, which are left alone). The
choice over the whole sequence (`mcubed.steady`) minimises, per frame, how much
more of the template is off the surface than under the frame's best
candidate, beyond ``margin`` (fits that close are not told apart), plus
``steadiness`` per radian of change in the twist between frames. It never
changes the twist between two frames by more than the registered poses do
there, or one candidate step: it can steady a spin but never start one. And
a body's new twists are kept only where they make its turns from frame to
frame smaller in all and leave no turn larger, its own or a child's (a turn
about a bone also turns what hangs from it). Every
turn is about the joint, so the skeleton's joints, and the bones' lengths, stay
where they were. The reference frame's poses are its voxels' own, and stay the
identity.

Parents are settled before their children, since a child's twist is measured
relative to its parent's settled pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .articulation import tree_levels
from .bodies import BodyMotion, frame_turns
from .parallel import Threads, stage_task
from .registration import FrameSurfaces, Templates, outlier_fraction
from .skeleton import child_bones
from .steady import steady_path

__all__ = ["SpinParameters", "bone_axes", "steady_spins"]


@dataclass(frozen=True)
class SpinParameters:
    """Parameters of `steady_spins`.

    Attributes
    ----------
    enabled : bool
    turns : int
        Candidate poses per frame, turned about the bone by even steps of a
        full turn, the registered pose (no turn) among them.
    margin : float
        Fraction of a body's template: candidates that leave at most this much
        more of it off the surface than the frame's best are not told apart,
        and the turns that leave at most this much of it off its own
        reference-frame surface are those its shape does not show.
    steadiness : float
        Cost of a change of one radian in a body's twist between consecutive
        frames, against the fraction of its template off the surface (0.05: a
        half-turn jump is made where it takes about 16 % of the template off the
        surface for one frame, or 2 % for eight).
    """

    enabled: bool = True
    turns: int = 12
    margin: float = 0.02
    steadiness: float = 0.05


def bone_axes(templates: Templates, parents: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each body's bone: the unit direction [B, 3] from its joint to its one
    child's joint (`mcubed.skeleton.child_bones`), or to its template's centre
    when it has no child or several, and the bone's length [B] (voxels)."""
    n = len(parents)
    lever = child_bones(parents, joints)
    counts = np.bincount(templates.body, minlength=n)
    for b in np.flatnonzero(~lever.any(axis=1) & (counts > 0)):
        lever[b] = templates.points[templates.body == b].mean(axis=0) - joints[b]
    length = np.linalg.norm(lever, axis=1)
    return lever / np.maximum(length, 1e-12)[:, None], length


def _twists(rotations: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Twist angles [T, m] of rotations [T, m, 3, 3] about unit axes [m, 3]
    (radians, in (-π, π]), from their quaternions' parts along the axes."""
    shape = rotations.shape[:-2]
    q = Rotation.from_matrix(rotations.reshape(-1, 3, 3)).as_quat().reshape(*shape, 4)  # x, y, z, w
    return 2.0 * np.arctan2(np.einsum("tmi,mi->tm", q[..., :3], axes), q[..., 3])


def _spins(turns: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Rotations [k, m, 3, 3] by each of the angles ``turns`` [k] about each of
    the unit ``axes`` [m, 3]."""
    vectors = turns[:, None, None] * axes[None]
    return Rotation.from_rotvec(vectors.reshape(-1, 3)).as_matrix().reshape(*vectors.shape[:2], 3, 3)


def _turned(rot: np.ndarray, trans: np.ndarray, spin: np.ndarray, pivot: np.ndarray):
    """Poses [m] (``rot``, ``trans``) turned in their own frames by ``spin``
    ([m] or [k, m] rotations) about the points ``pivot`` [m, 3], which stay put."""
    r = np.einsum("bij,...bjl->...bil", rot, spin)
    fixed = np.einsum("bij,bj->bi", rot, pivot) + trans
    return r, fixed - np.einsum("...bij,bj->...bi", r, pivot)


#: Template points per body that the candidates are scored on.
_SCORED_POINTS = 100


@stage_task("skeleton")
def _frame_scores(t: int, copies: Templates, surfaces: FrameSurfaces, rot: np.ndarray, trans: np.ndarray,
                  spin: np.ndarray, pivot: np.ndarray, scored: np.ndarray, tol: float) -> np.ndarray:
    """The share of each ``scored`` candidate's template off frame ``t``'s
    surface (0 in a frame without voxels), the poses [T, m] turned by ``spin``."""
    if not len(surfaces.points[t]):
        return np.zeros(len(scored))
    r, tr = _turned(rot[t], trans[t], spin, pivot)
    return outlier_fraction(copies, surfaces.tree(t), r.reshape(-1, 3, 3)[scored], tr.reshape(-1, 3)[scored], tol)


def steady_spins(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion, parents: np.ndarray,
                 joints: np.ndarray, tol: float, params: SpinParameters = SpinParameters(),
                 reference: int = 0, engine=None) -> BodyMotion:
    """The bodies' twists about their bones chosen steady over the sequence
    (see the module notes).

    Parameters
    ----------
    templates, surfaces : Templates, FrameSurfaces
    motion : BodyMotion
        Registered poses (the reference frame's are the identity).
    parents : ndarray [B] int
    joints : ndarray [B, 3]
        Reference-frame joint by which each body hangs from its parent.
    tol : float
        Voxels: a template point farther than this from the frame's surface is off it.
    params : SpinParameters
    reference : int
        The reference frame.
    engine : Threads or DaskEngine, optional
        Scores the frames (default `mcubed.parallel.Threads`); the result does
        not depend on it.

    Returns
    -------
    BodyMotion
        The same object when disabled or when no body's bone is longer than
        twice ``tol`` (a shorter body's turn about it is its voxels' to tell).
    """
    axes, length = bone_axes(templates, parents, joints)
    turnable = (parents >= 0) & (length > 2.0 * tol)
    if not params.enabled or params.turns < 1 or not turnable.any():
        return motion
    engine = engine or Threads()
    # A hundred points per body count a template's share off the surface to a
    # percent, finer than the margin: four times fewer queries than the
    # registration's templates.
    templates = Templates.from_labels(templates.points, templates.normals, templates.body, templates.n_bodies,
                                      _SCORED_POINTS)
    surfaces.build_trees()  # before the workers fork, so that they inherit the trees
    rot, trans = motion.rotations.copy(), motion.translations.copy()
    frames = rot.shape[0]
    turns = 2.0 * np.pi * np.arange(params.turns) / params.turns  # turn 0: the registered pose
    k = len(turns)
    for ids in tree_levels(parents):
        ids = ids[turnable[ids]]
        if not ids.size:
            continue
        # Only the turns that the body's own shape does not show: those that
        # carry its template onto its reference frame's surface (all of them
        # for a round limb, a half turn for a flat one, none for most torsos).
        spin = _spins(turns, axes[ids])
        r, tr = _turned(rot[reference, ids], trans[reference, ids], spin, joints[ids])
        every = templates.take(ids).repeat(k)
        selfsame = outlier_fraction(every, surfaces.tree(reference), r.reshape(-1, 3, 3), tr.reshape(-1, 3),
                                    tol).reshape(k, -1) <= params.margin
        keep = selfsame[1:].any(axis=0)
        if not keep.any():
            continue
        # Only those candidates are scored in the other frames (copy c of body
        # i is row c·m + i, before and after the bodies left alone are dropped).
        copies = every.take(np.flatnonzero((selfsame & keep).ravel()))
        ids, spin, selfsame = ids[keep], spin[:, keep], selfsame[:, keep]
        m, par, axis, pivot = len(ids), parents[ids], axes[ids], joints[ids]
        scored = np.flatnonzero(selfsame.ravel())
        rel = np.einsum("tbji,tbjk->tbik", rot[:, par], rot[:, ids])  # R_parent^T R_body
        twist = _twists(rel, axis)[:, None, :] + turns[None, :, None]  # [T, k, m]
        off = np.full((frames, k * m), np.inf)
        off[:, scored] = np.stack(list(engine.map(_frame_scores, range(frames), gil_bound=True, copies=copies,
                                                  surfaces=surfaces, rot=rot[:, ids], trans=trans[:, ids],
                                                  spin=spin, pivot=pivot, scored=scored, tol=tol)))
        off = off.reshape(frames, k, m)
        cost = np.maximum(off - off.min(axis=1, keepdims=True) - params.margin, 0.0)
        cost[reference, 1:] = np.inf  # the templates are the reference frame's own voxels
        # No change of twist between two frames larger than the registered
        # poses' own there, or than one step of the candidates: the choice can
        # only steady a spin, never start one.
        own = np.abs(np.diff(twist[:, 0], axis=0, prepend=twist[:1, 0]))
        own = np.minimum(own, 2.0 * np.pi - own)
        limit = np.maximum(own, 2.0 * np.pi / params.turns) + 1e-9
        pick = steady_path(cost, twist, params.steadiness, period=2.0 * np.pi, limit=limit)
        new_r, new_t = rot[:, ids].copy(), trans[:, ids].copy()
        for t in np.flatnonzero(pick.any(axis=1)):
            new_r[t], new_t[t] = _turned(rot[t, ids], trans[t, ids], spin[pick[t], np.arange(m)], pivot)
        # A body's new twists are kept only where they leave its turns from
        # frame to frame smaller in all, and neither its largest turn nor its
        # children's larger: a turn about the bone also turns what hangs from it.
        before = rot.copy()
        rot[:, ids] = new_r
        for i, b in enumerate(ids):
            mine, kids = [b], list(np.flatnonzero(parents == b))
            old, new = frame_turns(before, parents, mine + kids), frame_turns(rot, parents, mine + kids)
            if not (new[:, 0].sum() < old[:, 0].sum() and np.all(new.max(axis=0) <= old.max(axis=0) + 1e-6)):
                rot[:, b] = before[:, b]
            else:
                trans[:, b] = new_t[:, i]
    return BodyMotion(rot, trans)

