"""Names of the bodies (and BVH/glTF joints) that say where they are.

The rule, from the skeleton's geometry in the reference frame (frame 0):

* Body 0, the root of the tree, is ``root``.
* Every chain leaving the root (a child of the root and everything below it)
  leaves it in the direction from the root body's centroid to the centroid of
  the chain's first body. That direction, split into up, forward and left
  components (see `body_axes`), and where the chain reaches name it:

  - ``spine`` — the only chain leaving upwards (more than 30° above the
    horizontal), or of several, the one nearest the root's vertical axis if its
    first body's centroid lies within one standard deviation of the root's
    widest horizontal spread from it; at most one;
  - ``Leg`` — reaching down from where it touches the root to the ground
    (within a tenth of the subject's extent of its lowest voxel);
  - otherwise by its horizontal direction: ``Arm`` when it leaves sideways (more
    left or right than forward or backward), ``neck`` forwards, ``tail``
    backwards.

  Arms and legs take the side they leave on, ``left`` or ``right`` of the
  subject's facing; chains of the same kind on the same side are told apart by
  ``front``/``back`` (two of them, e.g. a quadruped's legs) or letters ``A``,
  ``B``, … ordered front to back (more).
* Bodies are numbered by depth along their chain from 1: ``spine1``,
  ``leftArm1``, ``leftArm2``, ``frontLeftLeg1``, ``neck1``. Where a chain
  branches, each branch adds a letter after the depth (``leftArm3a``,
  ``leftArm3b``, then ``leftArm4a`` below ``leftArm3a``).

Facing (`body_axes`): an upright root body (taller than it is long) is widest
across its shoulders, so its largest horizontal axis is left–right; a lying one
(a quadruped's torso) is longest front to back. The sign of the forward axis
follows the root's net travel over the sequence when it moves more than a twentieth
of the subject's extent along that axis; otherwise it is the convention of the
BVH/glTF axes that `mcubed.bvh.bvh_axes` maps the world to (the subject faces
+Z there, as three.js and Blender's importers expect).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .skeleton import contact_centers

__all__ = ["BodyAxes", "body_axes", "body_names"]

#: sin(30°): a chain leaving the root more steeply than this leaves upwards.
_UPWARDS = 0.5


@dataclass(frozen=True)
class BodyAxes:
    """The subject's own directions in world coordinates (unit vectors).

    Attributes
    ----------
    up, forward, left : ndarray [3]
        A right-handed frame: ``left = up × forward``.
    """

    up: np.ndarray
    forward: np.ndarray
    left: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def body_axes(root_points: np.ndarray, up: int, travel: np.ndarray | None = None,
              extent: float = 1.0) -> BodyAxes:
    """Up, forward and left of a subject from its root body (see the module doc).

    Parameters
    ----------
    root_points : ndarray [N, 3]
        Points of the root body in the reference frame (any unit).
    up : int
        Index of the world axis that points up.
    travel : ndarray [3], optional
        The root's net displacement over the sequence (same unit).
    extent : float
        The subject's size (same unit), the scale of "moves".
    """
    from .bvh import bvh_axes

    u = np.zeros(3)
    u[up] = 1.0
    h = [a for a in range(3) if a != up]
    pts = np.asarray(root_points, dtype=float)
    if len(pts) >= 3:
        centred = pts - pts.mean(axis=0)
        cov = np.cov(centred[:, h].T)
        w, v = np.linalg.eigh(cov)
        e1 = np.zeros(3)
        e1[h] = v[:, -1]
        lying = float(w[-1]) > float(np.var(centred[:, up]))
    else:
        e1, lying = np.eye(3)[h[0]], False
    # Largest horizontal axis: front-back for a lying body, left-right for an upright one.
    forward = e1 if lying else np.cross(e1, u)
    forward = _unit(forward - forward.dot(u) * u)
    moved = 0.0 if travel is None else float(np.dot(travel, forward))
    if abs(moved) > 0.05 * extent:
        sign = np.sign(moved)
    else:
        # BVH/glTF convention: the subject faces +Z of the file's axes.
        sign = np.sign(bvh_axes(up)[2] @ forward) or 1.0
    forward = sign * forward
    # Keep the convention exact for axis-aligned bodies (no -0.0, no 1e-17 noise).
    forward = np.where(np.abs(forward) < 1e-12, 0.0, forward)
    return BodyAxes(up=u, forward=forward, left=np.cross(u, forward))


def _subtree(children: dict[int, list[int]], b: int) -> list[int]:
    out, stack = [], [b]
    while stack:
        k = stack.pop()
        out.append(k)
        stack.extend(children.get(k, []))
    return out


def _chain_name(kind: str, side: str, tag: str) -> str:
    """``leftArm``, ``frontLeftLeg``, ``leftArmB``, ``neck``, ``frontNeck``, ``tailA``."""
    if tag in ("front", "back"):
        return tag + side.capitalize() + kind.capitalize()
    return f"{side}{kind}{tag}"


def body_names(parents: np.ndarray, joints: np.ndarray, points: np.ndarray, labels: np.ndarray,
               up: int, travel: np.ndarray | None = None) -> list[str]:
    """Names of the bodies by the module's rule.

    Parameters
    ----------
    parents : ndarray [B]
        Parent body, -1 for the root (body 0); parents before children.
    joints : ndarray [B, 3]
        Joint positions in the reference frame (joint b: where body b hangs).
    points : ndarray [N, 3]
        Voxels of the reference frame (same unit as ``joints``).
    labels : ndarray [N]
        Body of each voxel, -1 for none.
    up : int
        Index of the world axis that points up.
    travel : ndarray [3], optional
        The root's net displacement over the sequence (same unit).

    Returns
    -------
    list of str
        One unique name per body.
    """
    parents = np.asarray(parents)
    n = len(parents)
    joints = np.asarray(joints, dtype=float)
    points = np.asarray(points, dtype=float)
    labels = np.asarray(labels)
    children: dict[int, list[int]] = {}
    for b in range(n):
        if parents[b] >= 0:
            children.setdefault(int(parents[b]), []).append(b)
    names = ["root"] + [""] * (n - 1)
    if n == 1:
        return names
    known = labels >= 0
    extent = float(np.ptp(points[known], axis=0).max()) if known.any() else 1.0
    root_pts = points[labels == 0]
    axes = body_axes(root_pts if len(root_pts) else joints[:1], up, travel, extent)
    c0 = root_pts.mean(axis=0) if len(root_pts) else joints[0]

    # A spine leaves from the middle of the root's top: within one standard
    # deviation of the root's widest horizontal spread from its centroid.
    spread = root_pts - c0 if len(root_pts) else np.zeros((1, 3))
    half_width = float(max(np.std(spread @ axes.forward), np.std(spread @ axes.left)))
    chains = []  # [child of the root, kind, side, forward, horizontal offset] per chain
    bottom = float((points[known] @ axes.up).min()) if known.any() else 0.0
    # Where each chain touches the root (one pass over the voxels for all).
    touching = contact_centers(points, labels, [(0, c) for c in children.get(0, [])]) if known.any() else {}
    for c in children.get(0, []):
        first = labels == c
        mine = np.isin(labels, _subtree(children, c))
        # Where the chain leaves the root: its first body's centroid (a joint can
        # be undetermined along a hinge axis); where it goes: all of it.
        start = points[first].mean(axis=0) if first.any() else joints[c]
        d = _unit(start - c0)
        du, df, dl = float(d @ axes.up), float(d @ axes.forward), float(d @ axes.left)
        # Down from where it touches the root, not from its joint: a joint
        # solved from a mistracked limb's motion can lie anywhere.
        attach = touching.get((0, c), joints[c])
        down = float((points[mine].mean(axis=0) - attach) @ axes.up) < 0 if mine.any() else False
        grounded = mine.any() and float((points[mine] @ axes.up).min()) - bottom < 0.1 * extent
        sideways = "Arm" if abs(dl) >= abs(df) else "neck" if df > 0 else "tail"
        kind = "Leg" if grounded and down else "up" if du > _UPWARDS else sideways
        offset = float(np.hypot(df, dl) * np.linalg.norm(start - c0))
        chains.append([c, kind, "left" if dl >= 0 else "right", df, offset, sideways])
    upwards = [ch for ch in chains if ch[1] == "up"]
    middle = min(upwards, key=lambda ch: (ch[4], ch[0])) if upwards else None
    for ch in upwards:
        ch[1] = "spine" if ch is middle and (len(upwards) == 1 or ch[4] < half_width) else ch[5]
    groups: dict[tuple[str, str], list] = {}
    for ch in chains:
        side = ch[2] if ch[1] in ("Arm", "Leg") else ""
        groups.setdefault((ch[1], side), []).append(ch)
    for (kind, side), members in groups.items():
        members.sort(key=lambda ch: (-ch[3], ch[0]))  # front to back
        if len(members) == 1:
            tags = [""]
        elif len(members) == 2:
            tags = ["front", "back"]
        else:
            tags = [chr(ord("A") + i) for i in range(len(members))]
        for ch, tag in zip(members, tags):
            base = _chain_name(kind, side, tag)
            stack = [(ch[0], "", 1)]
            while stack:
                b, branch, depth = stack.pop()
                names[b] = f"{base}{depth}{branch}"
                kids = children.get(b, [])
                for i, k in enumerate(kids):
                    stack.append((k, branch if len(kids) == 1 else branch + chr(ord("a") + i), depth + 1))
    return names
