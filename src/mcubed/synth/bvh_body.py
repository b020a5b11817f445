"""A capsule body driven by a BVH motion (e.g. the CMU walk).

Every BVH joint whose rotation moves a bone of real length becomes one rigid
body; the rest is folded into the parent body:

* joints whose rotation never changes (CMU's ``LHipJoint``, ``LeftCollar``,
  ``lhand``, ...) are rigid with their parent, so merging them is exact;
* finger, thumb and toe joints (named so) are folded into the hand or foot,
  whose solid is then rigid with the wrist or ankle (their small motions are
  dropped on purpose);
* any remaining body whose bones are all shorter than ``min_bone`` is merged,
  as long as that keeps every joint fixed on its parent body.

Solids are sized from bone lengths and an overall figure scale with per-segment
rules keyed on common joint names (CMU, Mixamo-like): a thick pelvis and
spine, tapering limbs, a head ellipsoid, flat hands and feet; unknown names get
a generic tapering round cone.

The rest pose is the BVH rest pose (all varying rotations zero; constant ones
kept), so ``M[t, b] @ x_rest`` maps a rest point of body ``b`` to frame ``t``
and the joint of body ``b`` is the BVH joint whose rotation moves it.
"""

from __future__ import annotations

import numpy as np

from ..bvh import BvhMotion, forward_kinematics
from .model import ArticulatedModel, Primitive, SyntheticSequence

__all__ = ["bvh_model", "segment_category"]

_CATEGORIES = (
    ("finger", ("finger", "thumb", "index", "middle", "ring", "pinky", "little")),
    ("toe", ("toe",)),
    ("foot", ("foot", "ankle")),
    ("hand", ("hand", "wrist")),
    ("forearm", ("forearm", "elbow", "lowerarm")),
    ("collar", ("collar", "clavicle")),
    ("upper_arm", ("shoulder", "arm", "humerus")),
    ("thigh", ("upleg", "thigh", "hip", "femur")),
    ("shin", ("knee", "shin", "leg", "tibia", "calf")),
    ("head", ("head",)),
    ("neck", ("neck",)),
    ("spine", ("spine", "back", "chest", "torso", "abdomen", "pelvis", "waist")),
)
#: Round-cone radii as fractions of the bone length (start, end) per limb segment.
_LIMB_RADII = {
    "thigh": (0.18, 0.125),
    "shin": (0.125, 0.085),
    "upper_arm": (0.19, 0.16),
    "forearm": (0.20, 0.15),
    "other": (0.15, 0.11),
}


#: A channel whose values vary by less than this is treated as constant.
_CONSTANT_DEGREES = 0.01
_CONSTANT_LENGTH = 1e-5


def segment_category(name: str, is_root: bool = False) -> str:
    """Body-segment kind guessed from a joint name (``"other"`` if unknown)."""
    if is_root:
        return "pelvis"
    n = name.lower()
    for cat, words in _CATEGORIES:
        if any(w in n for w in words):
            return cat
    return "other"


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _frame(along: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """Rotation with columns (hint ⟂ along, along, their cross product)."""
    a = _unit(along)
    h = hint - (hint @ a) * a
    if np.linalg.norm(h) < 1e-6:  # hint parallel to the bone: any perpendicular will do
        h = np.eye(3)[np.argmin(np.abs(a))]
        h = h - (h @ a) * a
    h = _unit(h)
    return np.stack([h, a, np.cross(h, a)], axis=1)


def bvh_model(
    motion: BvhMotion,
    frame_step: int = 4,
    scale: float = 1.0,
    up: int = 1,
    min_bone: float = 0.02,
    name: str = "bvh_body",
) -> SyntheticSequence:
    """Dress a BVH motion in capsules, round cones and ellipsoids.

    Parameters
    ----------
    motion : BvhMotion
        From `mcubed.bvh.read_bvh`.
    frame_step : int
        Keep every ``frame_step``-th frame (120 fps → 30 fps with 4).
    scale : float
        Multiplies all BVH lengths (use it to convert the file's units to metres).
    up : int
        World up axis of the BVH (1 for the usual +Y).
    min_bone : float
        Bodies whose bones are all shorter than this (after scaling) are merged
        into their parent.
    name : str
        Subject name recorded in the ground truth.

    Returns
    -------
    SyntheticSequence
        Bodies and joints named after the BVH joints that move them (the root
        is the BVH root, e.g. ``Hips``); ``fps = 1 / (frame_time · frame_step)``.
    """
    frame_step = int(frame_step)
    if frame_step < 1:
        raise ValueError(f"frame_step must be positive, got {frame_step}")
    if not scale > 0:
        raise ValueError(f"scale must be positive, got {scale}")
    sk = motion.skeleton
    parents = np.asarray(sk.parents, dtype=np.int64)
    n_j = len(sk.names)
    if n_j == 0 or parents[0] != -1 or np.any(parents[1:] < 0):
        raise ValueError("the BVH must have a single root, joint 0")
    values = np.asarray(motion.values, dtype=float)[::frame_step]

    # Channels that never change are part of the rest pose (exact merges). Files
    # store values to ~6 decimals, so "never" allows a rounding-sized wobble.
    starts = sk.channel_starts()
    all_values = np.asarray(motion.values, dtype=float)
    is_rot = np.array([ch.endswith("rotation") for chans in sk.channels for ch in chans], dtype=bool)
    tol = np.where(is_rot, _CONSTANT_DEGREES, _CONSTANT_LENGTH)
    constant_col = np.ptp(all_values, axis=0) <= tol if len(all_values) else np.ones(all_values.shape[1], bool)
    rigid = np.zeros(n_j, dtype=bool)
    rest_values = np.zeros((1, all_values.shape[1]))
    for j in range(n_j):
        cols = np.arange(starts[j], starts[j + 1])
        rot_cols = [c for c, ch in zip(cols, sk.channels[j]) if ch.endswith("rotation")]
        rigid[j] = j > 0 and all(constant_col[c] for c in cols)
        keep_cols = cols if j > 0 else rot_cols  # the root's position is motion, not rest
        for c in keep_cols:
            if constant_col[c]:
                rest_values[0, c] = all_values[:, c].mean()
    pos, rot = forward_kinematics(BvhMotion(sk, motion.frame_time, values))
    rest_pos, rest_rot = forward_kinematics(BvhMotion(sk, motion.frame_time, rest_values))
    pos, rest_pos = pos * scale, rest_pos[0] * scale
    rest_rot = rest_rot[0]

    # Bones: from each joint to each child and to its End Site, rigid with the joint.
    bones: list[tuple[int, np.ndarray, np.ndarray]] = []  # (owner joint, start, end) in rest world
    for j in range(1, n_j):
        bones.append((int(parents[j]), rest_pos[parents[j]], rest_pos[j]))
    for j, off in sk.end_sites.items():
        end = rest_pos[j] + rest_rot[j] @ (np.asarray(off, dtype=float) * scale)
        bones.append((int(j), rest_pos[j], end))

    cats = [segment_category(n, j == 0) for j, n in enumerate(sk.names)]
    keep = ~rigid & np.array([c not in ("finger", "toe") for c in cats])
    keep[0] = True
    keep = _merge_short(keep, rigid, parents, bones, min_bone)
    body_of = np.empty(n_j, dtype=np.int64)
    for j in range(n_j):
        body_of[j] = j if keep[j] else body_of[parents[j]]
    kept = np.flatnonzero(keep)
    index = {int(j): b for b, j in enumerate(kept)}

    # Figure scale from the rest pose's height (skeleton ~1.65 m for an adult).
    ends = np.array([b[2] for b in bones] + [rest_pos[0]])
    fig = max(float(np.ptp(ends[:, up])), 1e-6) / 1.65
    lateral = _lateral_axis(rest_pos, up)
    up_vec = np.eye(3)[up]

    prims: list[Primitive] = []
    for j in kept:
        body_bones = [(o, a, e) for o, a, e in bones if body_of[o] == j and np.linalg.norm(e - a) > 1e-9]
        prims += _body_solids(index[int(j)], cats[j], rest_pos[j], body_bones, cats, fig, up_vec, lateral)

    names = [sk.names[j] for j in kept]
    model = ArticulatedModel(
        name=name,
        body_names=list(names),
        joint_names=list(names),
        parents=np.array([-1] + [index[int(body_of[parents[j]])] for j in kept[1:]]),
        rest_joints=rest_pos[kept],
        primitives=prims,
        up=up,
    )
    # M[t, b] = [G R0ᵀ | P − G R0ᵀ P0]: rest-pose world → frame world.
    g = rot[:, kept] @ np.swapaxes(rest_rot[kept], -1, -2)[None]
    m = np.zeros((len(values), len(kept), 4, 4))
    m[..., :3, :3] = g
    m[..., :3, 3] = pos[:, kept] - np.einsum("tbij,bj->tbi", g, rest_pos[kept])
    m[..., 3, 3] = 1.0
    fps = 1.0 / (motion.frame_time * frame_step)
    return SyntheticSequence(model=model, body_transforms=m, fps=fps)


def _merge_short(keep, rigid, parents, bones, min_bone) -> np.ndarray:
    """Merge bodies whose bones are all shorter than ``min_bone`` into their parents.

    A body may merge only if its joint is rigid with its parent or no kept body
    hangs below it: otherwise a child joint would move on the merged body.
    """
    keep = keep.copy()
    n_j = len(parents)
    while True:
        body_of = np.empty(n_j, dtype=np.int64)
        for j in range(n_j):
            body_of[j] = j if keep[j] else body_of[parents[j]]
        extent = np.zeros(n_j)
        for o, a, e in bones:
            extent[body_of[o]] = max(extent[body_of[o]], float(np.linalg.norm(e - a)))
        has_kept_child = np.zeros(n_j, dtype=bool)
        for j in range(n_j - 1, 0, -1):  # children after parents: propagate upwards
            if keep[j] or has_kept_child[j]:
                has_kept_child[parents[j]] = True
        cand = [j for j in range(1, n_j) if keep[j] and extent[j] < min_bone and (rigid[j] or not has_kept_child[j])]
        if not cand:
            return keep
        keep[cand[-1]] = False  # deepest first, then re-measure


def _lateral_axis(rest_pos: np.ndarray, up: int) -> np.ndarray:
    """The horizontal direction of largest spread of the rest joints (left-right)."""
    others = [d for d in range(3) if d != up]
    p = rest_pos[:, others] - rest_pos[:, others].mean(axis=0)
    w, v = np.linalg.eigh(p.T @ p)
    out = np.zeros(3)
    out[others] = v[:, -1]
    return out


def _round_cone(body, a, e, r0, r1, fig) -> Primitive:
    lo, hi = 0.012 * fig, 0.09 * fig
    return Primitive.capsule(body, a, e, float(np.clip(r0, lo, hi)), float(np.clip(r1, lo, hi)))


def _body_solids(body, cat, joint, bones, cats, fig, up, lateral) -> list[Primitive]:
    """Solids of one body from its bones (owner joint, start, end) in rest coordinates."""
    out: list[Primitive] = []
    pts = np.array([joint] + [p for _, a, e in bones for p in (a, e)])
    if cat == "pelvis":
        spread = float(np.ptp(pts @ lateral)) if len(pts) > 1 else 0.0
        centre = pts.mean(axis=0) + 0.02 * fig * up
        axes = _frame(up, lateral)  # columns: lateral, up, depth
        out.append(Primitive.ellipsoid(body, centre, [max(0.5 * spread + 0.07 * fig, 0.13 * fig), 0.11 * fig, 0.10 * fig], axes))
        return out
    if cat in ("foot", "hand"):
        far = pts[np.argmax(np.linalg.norm(pts - joint, axis=1))]
        length = float(np.linalg.norm(far - joint))
        if length < 1e-6:
            out.append(Primitive.ellipsoid(body, joint, [0.04 * fig] * 3))
            return out
        u = (far - joint) / length
        if cat == "foot":
            heel = joint - 0.15 * (far - joint)  # the heel sits behind the ankle
            centre = 0.5 * (heel + far)
            axes = _frame(u, up)  # columns: up ⟂ foot (thin), along, width
            radii = [0.035 * fig, 0.5 * float(np.linalg.norm(far - heel)), 0.045 * fig]
        else:
            # The thumb (the point farthest from the hand's axis) spans the palm.
            rel = pts - joint
            side = rel - np.outer(rel @ u, u)
            k = int(np.argmax(np.linalg.norm(side, axis=1)))
            hint = side[k] if np.linalg.norm(side[k]) > 1e-3 * fig else np.cross(u, lateral)
            centre = joint + 0.5 * (far - joint)
            axes = _frame(u, hint)  # columns: palm width, along, palm normal (thin)
            radii = [0.045 * fig, 0.5 * length + 0.02 * fig, 0.02 * fig]
        out.append(Primitive.ellipsoid(body, centre, radii, axes))
        return out
    for owner, a, e in bones:
        d = e - a
        length = float(np.linalg.norm(d))
        own = cats[owner]
        if cat == "head":
            centre = a + 0.25 * d
            axes = _frame(d, lateral)  # lateral, along, depth
            out.append(Primitive.ellipsoid(body, centre, [0.075 * fig, 0.105 * fig, 0.095 * fig], axes))
            out.append(_round_cone(body, a - 0.3 * d, centre, 0.05 * fig, 0.05 * fig, fig))
        elif cat == "spine" and abs(_unit(d) @ up) > 0.7:
            axes = _frame(d, lateral)
            out.append(Primitive.ellipsoid(body, a + 0.5 * d, [0.14 * fig, 0.5 * length + 0.04 * fig, 0.10 * fig], axes))
        elif cat in ("spine", "collar", "neck") or own == "collar":
            out.append(_round_cone(body, a, e, 0.06 * fig if own != "neck" else 0.055 * fig, 0.05 * fig, fig))
        else:
            f0, f1 = _LIMB_RADII.get(cat, _LIMB_RADII["other"])
            out.append(_round_cone(body, a, e, f0 * length, f1 * length, fig))
    if cat == "spine" and not any(abs(_unit(e - a) @ up) > 0.7 for _, a, e in bones):
        # An upper chest carried only by collar bones still needs a ribcage.
        # It stays below the collar line so that a lower-neck body above still shows.
        out.append(Primitive.ellipsoid(body, joint - 0.03 * fig * up, [0.15 * fig, 0.08 * fig, 0.10 * fig], _frame(up, lateral)))
    if not out:  # a body with no bone of its own still needs some volume
        out.append(Primitive.ellipsoid(body, joint, [0.03 * fig] * 3))
    return out
