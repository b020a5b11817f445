"""BVH (Biovision Hierarchy) reading, writing and forward kinematics.

Conventions follow the readers animators use (three.js ``BVHLoader``, Blender's
``import_bvh``):

* A joint's rotation channels are intrinsic rotations applied in the order they
  are listed: ``CHANNELS 3 Zrotation Xrotation Yrotation`` means
  ``L = R_Z(z) @ R_X(x) @ R_Y(y)``; angles are in degrees, rotations right-handed.
* Global rotation ``G_j = G_parent @ L_j``; global position
  ``P_j = P_parent + G_parent @ (offset_j + t_j)`` where ``t_j`` are the joint's
  own position channels (zero without them).  For a root, ``P = offset + t``.

three.js adds position channels to the OFFSET (as above), while Blender's
importer lets them replace it (``P = t``).  The two agree when OFFSET is zero,
which is how `write_bvh` writes roots (and CMU files are laid out): root
OFFSET 0 0 0 with absolute position channels, other joints rotation-only.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .output import atomic_file

__all__ = [
    "BvhMotion",
    "BvhSkeleton",
    "bvh_axes",
    "end_site_positions",
    "euler_to_matrix",
    "forward_kinematics",
    "matrix_to_euler",
    "motion_from_transforms",
    "read_bvh",
    "unwrap_euler",
    "write_bvh",
]

_AXIS = {"X": 0, "Y": 1, "Z": 2}
_CHANNELS = {
    "xposition": "Xposition",
    "yposition": "Yposition",
    "zposition": "Zposition",
    "xrotation": "Xrotation",
    "yrotation": "Yrotation",
    "zrotation": "Zrotation",
}
#: Cyclic axis orders: R_i R_j R_k with (i, j, k) an even permutation of XYZ.
_EVEN = {(0, 1, 2), (1, 2, 0), (2, 0, 1)}


@dataclass
class BvhSkeleton:
    """Joint hierarchy of a BVH file.

    Attributes
    ----------
    names : list of str
        Joint names.
    parents : ndarray [J] int
        Parent index, -1 for a root.  Parents come before their children;
        `read_bvh` gives the file's depth-first order.
    offsets : ndarray [J, 3]
        Rest offset of each joint from its parent (a root: its OFFSET).
    channels : list of list of str
        Channel names of each joint in file order, e.g.
        ``["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]``.
    end_sites : dict of int to ndarray [3]
        ``End Site`` offset of a joint (usually a leaf), in the joint's frame.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def n_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def channel_starts(self) -> np.ndarray:
        """Column of each joint's first channel in `BvhMotion.values` [J + 1]."""
        return np.concatenate([[0], np.cumsum([len(c) for c in self.channels])]).astype(int)

    def children(self, j: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(np.asarray(self.parents) == j)]


@dataclass
class BvhMotion:
    """A skeleton and its per-frame channel values.

    Attributes
    ----------
    skeleton : BvhSkeleton
    frame_time : float
        Seconds per frame.
    values : ndarray [T, C]
        Channel values in the skeleton's channel order (degrees for rotations).
    """

    skeleton: BvhSkeleton
    frame_time: float
    values: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.values.shape[0])


# --------------------------------------------------------------------------- rotations


def _order_axes(order: str) -> list[int]:
    try:
        axes = [_AXIS[c] for c in order.upper()]
    except (KeyError, AttributeError):
        raise ValueError(f"rotation order must be made of X, Y, Z, got {order!r}") from None
    return axes


def _axis_rotation(axis: int, angle_rad: np.ndarray) -> np.ndarray:
    """Elementary right-handed rotation matrices about ``axis`` [..., 3, 3]."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.zeros(np.shape(angle_rad) + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def euler_to_matrix(angles_deg, order: str) -> np.ndarray:
    """Rotation matrices of BVH Euler angles.

    Parameters
    ----------
    angles_deg : array_like [..., k]
        Angles in degrees, one per letter of ``order``.
    order : str
        Axes in channel order, e.g. ``"ZXY"``; the result is
        ``R_Z(a0) @ R_X(a1) @ R_Y(a2)`` (intrinsic rotations, as BVH defines them).
        One to three letters.

    Returns
    -------
    ndarray [..., 3, 3]
    """
    axes = _order_axes(order)
    a = np.deg2rad(np.asarray(angles_deg, dtype=float))
    if a.shape[-1:] != (len(axes),):
        raise ValueError(f"angles have shape {a.shape}, expected [..., {len(axes)}] for order {order!r}")
    if not axes:
        return np.broadcast_to(np.eye(3), a.shape[:-1] + (3, 3)).copy()
    r = _axis_rotation(axes[0], a[..., 0])
    for n in range(1, len(axes)):
        r = r @ _axis_rotation(axes[n], a[..., n])
    return r


def matrix_to_euler(R, order: str) -> np.ndarray:
    """Euler angles (degrees) of rotation matrices, the inverse of `euler_to_matrix`.

    Works for the six Tait-Bryan orders.  The middle angle is in [-90, 90] and the
    others in (-180, 180].  Near gimbal lock the first angle is taken from the
    well-conditioned pair of matrix entries and the last is computed from the
    remaining rotation, so `euler_to_matrix` of the result reproduces ``R`` to
    float precision even at the lock (where the first angle is set to 0).

    Parameters
    ----------
    R : array_like [..., 3, 3]
    order : str
        Three distinct axes, e.g. ``"ZXY"``.

    Returns
    -------
    ndarray [..., 3]
    """
    axes = _order_axes(order)
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"matrix_to_euler needs a Tait-Bryan order (3 distinct axes), got {order!r}")
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be [..., 3, 3], got {R.shape}")
    i, j, k = axes
    s = 1.0 if (i, j, k) in _EVEN else -1.0
    # R = R_i(a) R_j(b) R_k(c):  R[j, k] = -s sin(a) cos(b),  R[k, k] = cos(a) cos(b).
    num = -s * R[..., j, k]
    den = R[..., k, k]
    a = np.arctan2(num, den)
    # At the lock cos(b) = 0 and both entries are rounding noise: any a is valid,
    # 0 is the deterministic choice.
    a = np.where(np.hypot(num, den) < 1e-12, 0.0, a)
    # M = R_i(a)^T R = R_j(b) R_k(c), whose entries give b and c without dividing by cos(b).
    M = np.swapaxes(_axis_rotation(i, a), -1, -2) @ R
    b = np.arctan2(s * M[..., i, k], M[..., k, k])
    c = np.arctan2(s * M[..., j, i], M[..., j, j])
    return np.rad2deg(np.stack([a, b, c], axis=-1))


def unwrap_euler(angles_deg, flip_branches: bool = False) -> np.ndarray:
    """Remove jumps between consecutive frames of Euler angle curves.

    Parameters
    ----------
    angles_deg : array_like [T, 3]
        Euler angles per frame (degrees), e.g. from `matrix_to_euler`.
    flip_branches : bool
        Also choose, frame by frame, between the two Euler triples of the same
        rotation, ``(a, b, c)`` and ``(a + 180, 180 - b, c + 180)`` (valid for
        every Tait-Bryan order), whichever is nearer the previous frame.  This
        removes the 180° jumps that `matrix_to_euler` makes when the middle angle
        passes ±90°, which 360° unwrapping alone cannot.  Only for 3-angle
        Tait-Bryan triples.

    Returns
    -------
    ndarray [T, 3]
        Angles describing the same rotations, differing from the previous frame
        by less than 180° per angle.
    """
    x = np.asarray(angles_deg, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"angles must be [T, k], got shape {x.shape}")
    if x.shape[0] < 2:
        return x.copy()
    if not flip_branches:
        return np.unwrap(x, period=360.0, axis=0)
    if x.shape[1] != 3:
        raise ValueError("flip_branches needs [T, 3] Tait-Bryan angles")
    alt = np.stack([x[:, 0] + 180.0, 180.0 - x[:, 1], x[:, 2] + 180.0], axis=1)
    out = np.empty_like(x)
    out[0] = x[0]
    # Sequential by nature (each frame follows the previous); O(T) scalar work.
    for t in range(1, x.shape[0]):
        prev = out[t - 1]
        best, best_d = None, np.inf
        for cand in (x[t], alt[t]):
            shifted = cand + 360.0 * np.round((prev - cand) / 360.0)
            d = float(np.sum((shifted - prev) ** 2))
            if d < best_d - 1e-9:
                best, best_d = shifted, d
        out[t] = best
    return out


def bvh_axes(up: int) -> np.ndarray:
    """The rotation from world axes to BVH's (and glTF's) Y-up axes.

    BVH readers take +Y as up (three.js's ``BVHLoader``; Blender's importer
    turns the file's Y into its own Z and the file's -Z into its -Y). With
    ``A = bvh_axes(up)``, a world point ``p`` is ``A @ p`` in the file and a world
    rotation ``R`` is ``A @ R @ A.T``. For ``up = 2`` (Z up) ``A`` maps
    ``(x, y, z)`` to ``(x, z, -y)``, which Blender's importer maps back to
    ``(x, y, z)``; for ``up = 1`` it is the identity; for ``up = 0`` it maps to
    ``(y, x, -z)``.

    Returns
    -------
    ndarray [3, 3]
        A proper rotation whose rows are the world directions of the file's X, Y, Z.
    """
    if up == 1:
        return np.eye(3)
    if up == 2:
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    if up == 0:
        return np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    raise ValueError(f"up must be 0, 1 or 2, got {up!r}")


# --------------------------------------------------------------------------- kinematics


def _layout(skeleton: BvhSkeleton):
    """Per joint: position columns [(axis, col)], rotation columns, rotation order."""
    starts = skeleton.channel_starts()
    out = []
    for j, chans in enumerate(skeleton.channels):
        pos, rot_cols, order = [], [], ""
        for n, ch in enumerate(chans):
            col = int(starts[j] + n)
            if ch.endswith("position"):
                pos.append((_AXIS[ch[0]], col))
            else:
                rot_cols.append(col)
                order += ch[0]
        out.append((pos, rot_cols, order))
    return out


def _check_motion(motion: BvhMotion) -> None:
    sk = motion.skeleton
    parents = np.asarray(sk.parents)
    n = sk.n_joints
    if parents.shape != (n,) or np.asarray(sk.offsets).shape != (n, 3) or len(sk.channels) != n:
        raise ValueError("skeleton names, parents, offsets and channels must have one entry per joint")
    for j, p in enumerate(parents):
        if not -1 <= p < j:
            raise ValueError(f"joint {j} ({sk.names[j]}) has parent {p}: parents must come before children")
    for chans in sk.channels:
        for ch in chans:
            if ch not in _CHANNELS.values():
                raise ValueError(f"unknown BVH channel {ch!r}")
    values = np.asarray(motion.values)
    if values.ndim != 2 or values.shape[1] != sk.n_channels:
        raise ValueError(f"values have shape {values.shape}, expected [T, {sk.n_channels}]")


def forward_kinematics(motion: BvhMotion) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions and rotations of every frame.

    Returns
    -------
    positions : ndarray [T, J, 3]
    rotations : ndarray [T, J, 3, 3]
        ``G_j``: maps the joint's local frame (its children's offsets and End
        Site) to world.
    """
    _check_motion(motion)
    sk = motion.skeleton
    values = np.asarray(motion.values, dtype=float)
    offsets = np.asarray(sk.offsets, dtype=float)
    t_count, n = values.shape[0], sk.n_joints
    positions = np.empty((t_count, n, 3))
    rotations = np.empty((t_count, n, 3, 3))
    for j, (pos, rot_cols, order) in enumerate(_layout(sk)):
        local_t = np.repeat(offsets[j][None], t_count, axis=0)
        for axis, col in pos:
            local_t[:, axis] += values[:, col]
        if rot_cols:
            local_r = euler_to_matrix(values[:, rot_cols], order)
        else:
            local_r = np.broadcast_to(np.eye(3), (t_count, 3, 3))
        p = int(sk.parents[j])
        if p < 0:
            rotations[:, j] = local_r
            positions[:, j] = local_t
        else:
            rotations[:, j] = rotations[:, p] @ local_r
            positions[:, j] = positions[:, p] + np.einsum("tab,tb->ta", rotations[:, p], local_t)
    return positions, rotations


def end_site_positions(motion: BvhMotion, positions=None, rotations=None) -> dict[int, np.ndarray]:
    """World positions [T, 3] of the End Sites, keyed by their joint.

    ``positions`` and ``rotations`` from `forward_kinematics` may be passed to
    avoid recomputing them.
    """
    if positions is None or rotations is None:
        positions, rotations = forward_kinematics(motion)
    return {
        int(j): positions[:, j] + rotations[:, j] @ np.asarray(off, dtype=float)
        for j, off in motion.skeleton.end_sites.items()
    }


def default_end_sites(skeleton: BvhSkeleton) -> dict[int, np.ndarray]:
    """End Site offsets for leaves that lack one: half the incoming bone, along it.

    A leaf whose own offset is zero borrows the nearest non-zero ancestor bone's
    direction; without any, it points along +Y (BVH's usual up).
    """
    parents = np.asarray(skeleton.parents)
    offsets = np.asarray(skeleton.offsets, dtype=float)
    lengths = np.linalg.norm(offsets[parents >= 0], axis=1) if np.any(parents >= 0) else np.zeros(0)
    nonzero = lengths[lengths > 0]
    typical = float(np.median(nonzero)) if nonzero.size else 1.0
    has_child = np.zeros(len(parents), bool)
    has_child[parents[parents >= 0]] = True
    out = dict(skeleton.end_sites)
    for j in np.flatnonzero(~has_child):
        j = int(j)
        if j in out:
            continue
        k, vec = j, None
        while k >= 0 and parents[k] >= 0:
            if np.linalg.norm(offsets[k]) > 0:
                vec = offsets[k]
                break
            k = int(parents[k])
        if vec is None:
            out[j] = np.array([0.0, 0.5 * typical, 0.0])
        else:
            out[j] = 0.5 * vec * (typical / np.linalg.norm(vec) if k != j else 1.0)
    return out


def _nearest_rotation(m: np.ndarray) -> np.ndarray:
    """Project matrices [..., 3, 3] to the nearest rotation (polar decomposition)."""
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    if np.any(np.linalg.det(r) < 0):
        raise ValueError("global_rotations contain reflections (determinant < 0)")
    return r


def motion_from_transforms(
    names,
    parents,
    rest_positions,
    root_positions,
    global_rotations,
    frame_time: float,
    order: str = "ZXY",
    end_sites: dict[int, np.ndarray] | None = None,
) -> BvhMotion:
    """Build a BVH motion from joint rest positions and per-frame body rotations.

    Parameters
    ----------
    names : sequence of str [J]
    parents : array_like [J] int
        -1 for the single root; parents before children.
    rest_positions : array_like [J, 3]
        World joint positions of the rest pose (rotations = identity).
    root_positions : array_like [T, 3]
        World position of the root joint in each frame.
    global_rotations : array_like [T, J, 3, 3]
        Rotation, relative to the rest pose, of the body that joint ``j`` turns
        (identity = rest).  Matrices are projected to the nearest rotation.
    frame_time : float
        Seconds per frame.
    order : str
        Tait-Bryan order of every joint's rotation channels, e.g. ``"ZXY"``.
    end_sites : dict of int to array [3], optional
        End Site offsets in the rest frame; leaves without one get
        `default_end_sites`.

    Returns
    -------
    BvhMotion
        Root OFFSET 0 0 0 with Xposition Yposition Zposition + rotation channels,
        other joints rotation-only; Euler curves unwrapped (including branch
        flips).  Its `forward_kinematics` reproduces ``root_positions`` and
        ``root + G_parent @ (rest_j - rest_parent)`` chains to float precision.
    """
    names = [str(n) for n in names]
    parents = np.asarray(parents, dtype=np.int64).reshape(-1)
    rest = np.asarray(rest_positions, dtype=float)
    root_pos = np.asarray(root_positions, dtype=float)
    rots = np.asarray(global_rotations, dtype=float)
    n = len(names)
    if parents.shape != (n,) or rest.shape != (n, 3):
        raise ValueError(f"need {n} parents and rest positions [J, 3], got {parents.shape} and {rest.shape}")
    if root_pos.ndim != 2 or root_pos.shape[1] != 3:
        raise ValueError(f"root_positions must be [T, 3], got {root_pos.shape}")
    t_count = root_pos.shape[0]
    if rots.shape != (t_count, n, 3, 3):
        raise ValueError(f"global_rotations must be [{t_count}, {n}, 3, 3], got {rots.shape}")
    roots = np.flatnonzero(parents < 0)
    if roots.tolist() != [0]:
        raise ValueError("the skeleton must have a single root, joint 0")
    for j in range(1, n):
        if not 0 <= parents[j] < j:
            raise ValueError(f"joint {j} ({names[j]}) has parent {parents[j]}: parents must come before children")
    for what, arr in (("rest_positions", rest), ("root_positions", root_pos), ("global_rotations", rots)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{what} contain NaN or infinite values")
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"frame_time must be positive, got {frame_time}")
    axes = _order_axes(order)
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"order must be a Tait-Bryan order such as 'ZXY', got {order!r}")
    order = order.upper()
    rot_channels = [f"{c}rotation" for c in order]

    rots = _nearest_rotation(rots) if t_count else rots
    offsets = np.zeros((n, 3))
    offsets[1:] = rest[1:] - rest[parents[1:]]
    channels = [["Xposition", "Yposition", "Zposition", *rot_channels]] + [list(rot_channels) for _ in range(1, n)]
    blocks = [root_pos]
    for j in range(n):
        local = rots[:, j] if j == 0 else np.swapaxes(rots[:, parents[j]], -1, -2) @ rots[:, j]
        angles = matrix_to_euler(local, order) if t_count else np.zeros((0, 3))
        blocks.append(unwrap_euler(angles, flip_branches=True))
    # The root's absolute position: with OFFSET 0 both the "added" (three.js) and
    # "replacing" (Blender) readings of root position channels agree.
    skeleton = BvhSkeleton(names=names, parents=parents, offsets=offsets, channels=channels, end_sites={})
    given = {int(k): np.asarray(v, dtype=float).reshape(3) for k, v in (end_sites or {}).items()}
    skeleton.end_sites = default_end_sites(BvhSkeleton(names, parents, offsets, channels, given))
    return BvhMotion(skeleton=skeleton, frame_time=float(frame_time), values=np.concatenate(blocks, axis=1))


# --------------------------------------------------------------------------- writing


def _depth_first(parents: np.ndarray) -> list[int]:
    children: dict[int, list[int]] = {}
    for j, p in enumerate(parents):
        children.setdefault(int(p), []).append(j)
    order: list[int] = []
    stack = list(reversed(children.get(-1, [])))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children.get(j, [])))
    return order


def _clean_names(names: list[str]) -> list[str]:
    """Names a BVH reader splits back into one token each, unique."""
    out, seen = [], set()
    for j, name in enumerate(names):
        clean = re.sub(r"[\s{}]+", "_", str(name)).strip("_") or f"joint{j}"
        base, k = clean, 2
        while clean in seen:
            clean = f"{base}_{k}"
            k += 1
        seen.add(clean)
        out.append(clean)
    return out


def write_bvh(path, motion: BvhMotion, precision: int = 6) -> None:
    """Write a motion as a BVH file (atomically).

    Joints are written depth first (children in index order), so a skeleton
    already in that order reads back with the same joint indices.  Leaves get an
    ``End Site`` (the skeleton's own, or `default_end_sites`).  Whitespace and
    braces in names become ``_`` and duplicate names get a suffix.

    Raises
    ------
    ValueError
        If any value or offset is not finite, or the motion is inconsistent.
    """
    _check_motion(motion)
    sk = motion.skeleton
    values = np.asarray(motion.values, dtype=float)
    offsets = np.asarray(sk.offsets, dtype=float)
    if not np.all(np.isfinite(values)):
        bad = np.argwhere(~np.isfinite(values))[0]
        raise ValueError(f"BVH values must be finite: frame {bad[0]}, channel {bad[1]} is {values[tuple(bad)]}")
    if not np.all(np.isfinite(offsets)):
        raise ValueError("BVH offsets must be finite")
    ends = default_end_sites(sk)
    if not all(np.all(np.isfinite(v)) for v in ends.values()):
        raise ValueError("BVH End Site offsets must be finite")
    ft = float(motion.frame_time)
    if not (np.isfinite(ft) and ft > 0):
        raise ValueError(f"frame_time must be positive, got {motion.frame_time}")
    precision = int(precision)
    fmt = f"%.{precision}f"

    def num(v: float) -> str:
        r = round(float(v), precision)
        return fmt % (r + 0.0 if r != 0 else 0.0)

    names = _clean_names(sk.names)
    parents = np.asarray(sk.parents)
    order = _depth_first(parents)
    children: dict[int, list[int]] = {}
    for j in order:
        children.setdefault(int(parents[j]), []).append(j)

    lines = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        ind = "\t" * depth
        lines.append(f"{ind}{'ROOT' if parents[j] < 0 else 'JOINT'} {names[j]}")
        lines.append(f"{ind}{{")
        lines.append(f"{ind}\tOFFSET {' '.join(num(v) for v in offsets[j])}")
        lines.append(f"{ind}\tCHANNELS {len(sk.channels[j])}{''.join(' ' + c for c in sk.channels[j])}")
        for c in children.get(j, []):
            emit(c, depth + 1)
        if j in ends and (j in sk.end_sites or not children.get(j)):
            lines.append(f"{ind}\tEnd Site")
            lines.append(f"{ind}\t{{")
            lines.append(f"{ind}\t\tOFFSET {' '.join(num(v) for v in ends[j])}")
            lines.append(f"{ind}\t}}")
        lines.append(f"{ind}}}")

    for root in children.get(-1, []):
        emit(root, 0)
    starts = sk.channel_starts()
    cols = np.concatenate([np.arange(starts[j], starts[j + 1]) for j in order]).astype(int)
    data = np.round(values[:, cols], precision) + 0.0  # + 0.0 turns -0.0 into 0.0
    data[data == 0] = 0.0
    lines += ["MOTION", f"Frames: {values.shape[0]}", f"Frame Time: {ft:.10g}"]
    if data.shape[1]:
        row = " ".join([fmt] * data.shape[1])
        lines += [row % tuple(r) for r in data.tolist()]
    else:
        lines += [""] * data.shape[0]
    with atomic_file(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write("\n".join(lines))
            f.write("\n")


# --------------------------------------------------------------------------- reading


def _show(text: str, limit: int = 20) -> str:
    """A file's text made safe for a one-line message (printable, short)."""
    clean = "".join(c if c.isprintable() else "?" for c in text)
    return clean if len(clean) <= limit else clean[: limit - 3] + "..."


class _Tokens:
    """Whitespace tokens of the HIERARCHY lines, each with its line number."""

    def __init__(self, path: Path, lines: list[str], motion_follows: bool):
        self.path = path
        self.motion_follows = motion_follows
        self.items: list[tuple[str, int]] = []
        for no, line in enumerate(lines, start=1):
            for tok in line.split():
                # "{" and "}" glued to a word ("Hips{") still count as braces.
                for part in re.split(r"([{}])", tok):
                    if part:
                        self.items.append((part, no))
        self.pos = 0
        self.end_line = len(lines)

    def error(self, line: int, problem: str) -> InputError:
        return InputError(self.path, f"line {line}: {problem}")

    def peek(self) -> tuple[str, int] | None:
        return self.items[self.pos] if self.pos < len(self.items) else None

    def next(self, what: str) -> tuple[str, int]:
        if self.pos >= len(self.items):
            if self.motion_follows:
                raise self.error(self.end_line + 1, f"expected {what} before MOTION")
            raise InputError(self.path, f"file is truncated (expected {what} after line {self.end_line})")
        item = self.items[self.pos]
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next(f"'{word}'")
        if tok.upper() != word.upper():
            raise self.error(line, f"expected '{word}', got '{_show(tok)}'")
        return line

    def number(self, what: str) -> float:
        tok, line = self.next(what)
        try:
            v = float(tok)
        except ValueError:
            raise self.error(line, f"{what}: '{_show(tok)}' is not a number") from None
        if not np.isfinite(v):
            raise self.error(line, f"{what}: '{_show(tok)}' is not finite")
        return v


def _parse_hierarchy(tk: _Tokens):
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}

    def offset() -> list[float]:
        tk.expect("OFFSET")
        return [tk.number("OFFSET value") for _ in range(3)]

    def joint(parent: int, keyword_line: int) -> None:
        # The name is the rest of the keyword's line (spaces become "_", as Blender does).
        parts = []
        while (nxt := tk.peek()) is not None and nxt[1] == keyword_line and nxt[0] not in "{}":
            parts.append(tk.next("a joint name")[0])
        if not parts:
            raise tk.error(keyword_line, "joint without a name")
        j = len(names)
        names.append("_".join(parts))
        parents.append(parent)
        tk.expect("{")
        offsets.append(offset())
        tok, line = tk.next("'CHANNELS'")
        if tok.upper() != "CHANNELS":
            raise tk.error(line, f"expected 'CHANNELS', got '{_show(tok)}'")
        tok, line = tk.next("the channel count")
        if not re.fullmatch(r"\d+", tok) or int(tok) > 6:
            raise tk.error(line, f"channel count must be 0 to 6, got '{_show(tok)}'")
        chans = []
        for _ in range(int(tok)):
            name, cl = tk.next("a channel name")
            canon = _CHANNELS.get(name.lower())
            if canon is None:
                raise tk.error(cl, f"unknown channel '{_show(name)}'")
            if canon in chans:
                raise tk.error(cl, f"channel '{canon}' listed twice")
            chans.append(canon)
        channels.append(chans)
        while True:
            tok, line = tk.next("'}'")
            key = tok.upper()
            if key == "}":
                return
            if key == "JOINT":
                joint(j, line)
            elif key == "END":
                tk.expect("Site")
                # Some exporters name the End Site; the name is ignored.
                while (nxt := tk.peek()) is not None and nxt[1] == line and nxt[0] != "{":
                    tk.next("'{'")
                tk.expect("{")
                off = offset()
                tk.expect("}")
                end_sites.setdefault(j, np.array(off))
            else:
                raise tk.error(line, f"expected 'JOINT', 'End Site' or '}}', got '{_show(tok)}'")

    tok, line = tk.next("'HIERARCHY'")
    if tok.upper() != "HIERARCHY":
        raise tk.error(line, f"expected 'HIERARCHY', got '{_show(tok)}' (not a BVH file?)")
    tok, line = tk.next("'ROOT'")
    if tok.upper() != "ROOT":
        raise tk.error(line, f"expected 'ROOT', got '{_show(tok)}'")
    joint(-1, line)
    while tk.peek() is not None:
        tok, line = tk.next("'ROOT'")
        if tok.upper() != "ROOT":
            raise tk.error(line, f"expected 'ROOT' or 'MOTION', got '{_show(tok)}'")
        joint(-1, line)
    return BvhSkeleton(
        names=names,
        parents=np.array(parents, dtype=np.int64),
        offsets=np.array(offsets, dtype=float).reshape(-1, 3),
        channels=channels,
        end_sites=end_sites,
    )


_FRAMES = re.compile(r"frames\s*:\s*(\S*)\s*$", re.IGNORECASE)
_FRAME_TIME = re.compile(r"frame\s+time\s*:\s*(\S*)\s*$", re.IGNORECASE)


def _parse_motion(path: Path, lines: list[str], first_no: int, n_channels: int) -> tuple[float, np.ndarray]:
    """Parse the lines after ``MOTION``; ``first_no`` is the line number of lines[0]."""
    body = [(first_no + i, ln) for i, ln in enumerate(lines) if ln.strip()]
    if not body:
        raise InputError(path, "file is truncated (no 'Frames:' after MOTION)")
    no, ln = body[0]
    m = _FRAMES.match(ln.strip())
    if not m:
        raise InputError(path, f"line {no}: expected 'Frames: <count>', got '{_show(ln.strip(), 40)}'")
    if not re.fullmatch(r"\d+", m.group(1)):
        raise InputError(path, f"line {no}: frame count must be a whole number, got '{_show(m.group(1))}'")
    n_frames = int(m.group(1))
    if len(body) < 2:
        raise InputError(path, "file is truncated (no 'Frame Time:' after 'Frames:')")
    no, ln = body[1]
    m = _FRAME_TIME.match(ln.strip())
    if not m:
        raise InputError(path, f"line {no}: expected 'Frame Time: <seconds>', got '{_show(ln.strip(), 40)}'")
    try:
        frame_time = float(m.group(1))
    except ValueError:
        raise InputError(path, f"line {no}: frame time '{_show(m.group(1))}' is not a number") from None
    if not (np.isfinite(frame_time) and frame_time > 0):
        raise InputError(path, f"line {no}: frame time must be positive, got {_show(m.group(1))}")
    data = body[2:]
    rows = [ln.split() for _, ln in data]
    for f, (toks, (no, _)) in enumerate(zip(rows, data)):
        if len(toks) != n_channels:
            hint = " (file is truncated)" if f == len(rows) - 1 and len(toks) < n_channels else ""
            raise InputError(
                path, f"line {no}: frame {f + 1} has {len(toks)} values, expected {n_channels}{hint}"
            )
    if len(rows) < n_frames:
        raise InputError(path, f"file is truncated: 'Frames: {n_frames}' but only {len(rows)} frame lines follow")
    if len(rows) > n_frames:
        raise InputError(path, f"'Frames: {n_frames}' but {len(rows)} frame lines follow")
    try:
        values = np.array([v for r in rows for v in r], dtype=float).reshape(n_frames, n_channels)
    except ValueError:
        for f, (toks, (no, _)) in enumerate(zip(rows, data)):
            for tok in toks:
                try:
                    float(tok)
                except ValueError:
                    raise InputError(path, f"line {no}: frame {f + 1}: '{_show(tok)}' is not a number") from None
        raise InputError(path, "unreadable frame values") from None  # pragma: no cover
    if not np.all(np.isfinite(values)):
        f, c = np.argwhere(~np.isfinite(values))[0]
        raise InputError(path, f"line {data[f][0]}: frame {f + 1}: value {rows[f][c]!r} is not finite")
    return frame_time, values


def read_bvh(path) -> BvhMotion:
    """Read a BVH file.

    Raises
    ------
    InputError
        For a missing, unreadable or malformed file, with a one-line message
        naming the file and, where there is one, the line at fault.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, "no such file") from None
    except IsADirectoryError:
        raise InputError(path, "is a folder, not a BVH file") from None
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    if not raw.strip():
        raise InputError(path, "file is empty")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        text = raw.decode("latin-1")  # old exporters write Latin-1 joint names
    lines = text.splitlines()
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    head = lines if motion_at is None else lines[:motion_at]
    tk = _Tokens(path, head, motion_follows=motion_at is not None)
    skeleton = _parse_hierarchy(tk)
    if motion_at is None:
        raise InputError(path, "no MOTION section after the hierarchy")
    frame_time, values = _parse_motion(path, lines[motion_at + 1 :], motion_at + 2, skeleton.n_channels)
    return BvhMotion(skeleton=skeleton, frame_time=frame_time, values=values)
