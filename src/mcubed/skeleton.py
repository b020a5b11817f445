"""Step 4 of M³: the kinematic skeleton (which bodies connect, and where).

Topology
    Bodies are connected where they touch. The contact between two bodies is
    the number of touching voxel pairs summed over a set of frames; the tree is
    the maximum spanning tree of that contact graph grown from the root body
    (the largest one), so each body hangs from the neighbour it shares most
    surface with, whatever order identification found them in. Only pairs
    that touch in the reference frame, whose labels are the identification's
    own rather than a motion's, can be connected.

Joint centres (``joints="motion"``, default)
    A joint is the one point that stays fixed in both adjacent bodies' frames.
    With the bodies' poses ``x_t = R_t x + t_t`` (from the reference frame), the
    reference-frame joint ``j`` solves ``(R_p,t − R_c,t) j = t_c,t − t_p,t`` for all
    t in the least-squares sense (the symmetric centre-of-rotation estimate of
    biomechanics), robustly reweighted. Directions the motion does not determine
    are taken from the voxels: along a hinge's axis, halfway between the parts
    that only one of the two bodies' motions explains (`hinge_position`; a part
    of revolution about the axis, such as a turntable's drum, could belong to
    either); for bodies that barely move against each other, from their contact
    centre. The joint is then constant in both bodies, so bone lengths are
    constant by construction. Where no point stays fixed in both bodies (the
    RMS residual is several times the child's thickness: the child's poses are
    wrong, as a galloping horse's front leg's are once registration loses it),
    the least-squares point means nothing; if it also lies far from where the
    two bodies touch (beyond a third of the child's length), the contact
    centre is kept instead, so that whatever then tracks the child swings it
    about the right place. A limb lost for a stretch of frames (a forearm
    settled on the thigh it swings past) pulls the least-squares point off
    even where its other frames hold one: given each pose's reliability
    (`mcubed.reliability`), the joint is solved from the frames in which both
    bodies' poses are about as reliable as at their best.

Joint centres (``joints="paper"``)
    As in M³, per frame: points are grown along each ellipsoid's axes from its
    centre until they enter an ellipsoid of the adjacent body; the joint is the
    mean of those entry points. Such joints move within the bodies from frame to
    frame (the paper's "may jump").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .bodies import BodyMotion
from .fitting import _FORWARD_26
from .labelling import lookup
from .matching import Paths
from .reliability import reliable_frames

JOINT_METHODS = ("motion", "paper")


@dataclass
class Skeleton:
    """A tree of bodies with a joint per body.

    Attributes
    ----------
    parents : ndarray [B] int
        Parent body of each body, -1 for the root.
    order : list of int
        Bodies with every parent before its children (the root first).
    joints : ndarray [B, 3]
        Reference-frame position (voxel units) of the joint by which each body hangs
        from its parent; for the root, its centroid.
    contact : ndarray [B, B]
        Touching voxel pairs between bodies (summed over the sampled frames).
    joint_residuals : ndarray [B]
        RMS of the joint-fit residual (voxels), 0 for the root.
    """

    parents: np.ndarray
    order: list[int]
    joints: np.ndarray
    contact: np.ndarray
    joint_residuals: np.ndarray

    def bones(self) -> np.ndarray:
        """Each body's bone [B, 3]: from its joint to its one child's joint, in
        the reference frame; zeros for a body with no child or several."""
        return child_bones(self.parents, self.joints)


def child_bones(parents: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """`Skeleton.bones` of a tree ``parents`` [B] with ``joints`` [B, 3]."""
    parents = np.asarray(parents)
    bones = np.zeros((len(parents), 3))
    children = np.bincount(parents[parents >= 0], minlength=len(parents))
    for c in np.flatnonzero(parents >= 0):
        if children[parents[c]] == 1:
            bones[parents[c]] = joints[c] - joints[parents[c]]
    return bones


def contact_counts(points: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Touching voxel pairs between labelled sets (26-connectivity) [n, n].

    Parameters
    ----------
    points : ndarray [N, 3] int-valued
    labels : ndarray [N] int, -1 for points of no set.
    """
    out = np.zeros((n, n), dtype=np.int64)
    keep = labels >= 0
    ijk = np.asarray(points[keep], dtype=np.int64)
    lab = labels[keep]
    if len(ijk) == 0:
        return out
    lo = ijk.min(axis=0) - 1
    ijk = ijk - lo
    shape = ijk.max(axis=0) + 2
    grid = np.full(tuple(shape), -1, dtype=np.int64)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = lab
    for off in _FORWARD_26:
        nb = ijk + off
        other = grid[nb[:, 0], nb[:, 1], nb[:, 2]]
        sel = (other >= 0) & (other != lab)
        if sel.any():
            np.add.at(out, (lab[sel], other[sel]), 1)
    return out + out.T


def spanning_tree(contact: np.ndarray, root: int) -> tuple[np.ndarray, list[int]]:
    """Maximum spanning tree of the contact graph grown from ``root`` (Prim).

    Bodies that touch nothing hang from the root (they still get a joint).

    Returns
    -------
    parents : ndarray [B] int
    order : list of int
        The order bodies joined the tree (parents before children).
    """
    n = contact.shape[0]
    parents = np.full(n, -1, dtype=np.intp)
    in_tree = np.zeros(n, dtype=bool)
    in_tree[root] = True
    order = [root]
    while not in_tree.all():
        sub = np.where(in_tree[:, None] & ~in_tree[None, :], contact, -1)
        p, c = np.unravel_index(np.argmax(sub), sub.shape)
        if sub[p, c] <= 0:
            c = int(np.flatnonzero(~in_tree)[0])
            p = root
        parents[c] = p
        in_tree[c] = True
        order.append(int(c))
    return parents, order


def contact_centers(points: np.ndarray, labels: np.ndarray, pairs: list[tuple[int, int]]) -> dict:
    """Mean position of the voxels where each pair of sets touch."""
    keep = labels >= 0
    ijk = np.asarray(points[keep], dtype=np.int64)
    lab = labels[keep]
    lo = ijk.min(axis=0) - 1
    rel = ijk - lo
    shape = rel.max(axis=0) + 2
    grid = np.full(tuple(shape), -1, dtype=np.int64)
    grid[rel[:, 0], rel[:, 1], rel[:, 2]] = lab
    sums: dict[tuple[int, int], list] = {}
    wanted = {tuple(sorted(p)) for p in pairs}
    for off in _FORWARD_26:
        nb = rel + off
        other = grid[nb[:, 0], nb[:, 1], nb[:, 2]]
        sel = (other >= 0) & (other != lab)
        if not sel.any():
            continue
        a = np.minimum(lab[sel], other[sel])
        b = np.maximum(lab[sel], other[sel])
        mid = ijk[sel] + off / 2.0
        for pair in wanted:
            m = (a == pair[0]) & (b == pair[1])
            if m.any():
                acc = sums.setdefault(pair, [np.zeros(3), 0])
                acc[0] += mid[m].sum(axis=0)
                acc[1] += int(m.sum())
    return {p: s / n for p, (s, n) in sums.items()}


@dataclass
class SharedRegion:
    """Reference voxels of two adjacent bodies, by whose motion explains them.

    Attributes
    ----------
    shared : ndarray [N, 3]
        Voxels that both bodies' poses carry onto occupied voxels.
    parent_only, child_only : ndarray [M, 3]
        The other voxels of each body: those only its own motion explains.
    """

    shared: np.ndarray
    parent_only: np.ndarray
    child_only: np.ndarray


def shared_regions(points: np.ndarray, labels: np.ndarray, motion: BodyMotion,
                   frames: dict[int, tuple[np.ndarray, np.ndarray]],
                   pairs: list[tuple[int, int]], min_fraction: float = 0.95,
                   max_points: int = 1500) -> dict[tuple[int, int], SharedRegion]:
    """Split two adjacent bodies' voxels into those either motion explains and
    those only one does.

    A reference voxel of body ``p`` or ``c`` is shared when, carried by the pose
    of ``p`` and by the pose of ``c``, it lands on an occupied voxel in at least
    ``min_fraction`` of ``frames``: a part of revolution about a hinge (a
    turntable's drum, a wrist's shaft) is such a region, and which body it
    belongs to is not in the data.

    Parameters
    ----------
    points, labels : ndarray
        Reference voxels and their body.
    motion : BodyMotion
    frames : dict
        ``t -> (lo, occupancy crop)`` of the frames to test.
    pairs : list of (int, int)
        (parent, child) pairs.
    max_points : int
        Voxels tested per pair, evenly thinned beyond that (positions and
        extents need no more).

    Returns
    -------
    dict
        ``(parent, child) -> SharedRegion``.
    """
    out = {}
    if not frames:
        return out
    x = points.astype(float)
    chosen = []
    for p, c in pairs:
        idx = np.flatnonzero((labels == p) | (labels == c))
        if len(idx) > max_points:
            idx = idx[np.linspace(0, len(idx) - 1, max_points).round().astype(np.int64)]
        chosen.append(idx)
    if not sum(len(i) for i in chosen):
        return out
    # All pairs at once, each voxel twice (under the parent's pose, then the
    # child's): one lookup per frame.
    rows = np.concatenate(chosen)
    pose_p = np.concatenate([np.full(len(i), p) for i, (p, _) in zip(chosen, pairs)])
    pose_c = np.concatenate([np.full(len(i), c) for i, (_, c) in zip(chosen, pairs)])
    body = np.concatenate([pose_p, pose_c])
    pts = np.concatenate([x[rows], x[rows]])
    held = np.zeros(len(rows))
    for t, (lo, crop) in frames.items():
        moved = np.einsum("nij,nj->ni", motion.rotations[t][body], pts) + motion.translations[t][body]
        inside = lookup(crop, lo, moved, False)
        held += inside[: len(rows)] & inside[len(rows):]
    shared_all = held >= min_fraction * len(frames)
    start = 0
    for idx, (p, c) in zip(chosen, pairs):
        shared = shared_all[start:start + len(idx)]
        start += len(idx)
        if not len(idx):
            continue
        own = labels[idx]
        out[(p, c)] = SharedRegion(x[idx[shared]], x[idx[~shared & (own == p)]], x[idx[~shared & (own == c)]])
    return out


def hinge_position(region: SharedRegion, axis: np.ndarray, quantile: float = 0.25) -> float | None:
    """Where along a hinge axis the joint is, as a coordinate along ``axis``.

    Neither the motion nor the voxels say it: along the axis, the parts either
    body could own (`shared_regions`) lie between the parts only one of them
    explains. The joint is put halfway across that gap, between the parent's
    own voxels nearest the child and the child's own voxels nearest the parent.
    Those ends are the ``quantile`` and ``1 - quantile`` of the projections,
    inner quartiles by default: voxels of the shared part that narrowly failed
    the shared test (a few percent of frames off) straggle into the gap, and
    extreme quantiles would follow them (the arm's waist, 7 voxels off at the
    5 % quantile). Where the two overlap along the axis (a knee's axis runs
    across both bodies), the result is the middle of the overlap.

    Returns
    -------
    float or None
        None when either body has no voxel of its own.
    """
    if len(region.parent_only) == 0 or len(region.child_only) == 0:
        return None
    a = region.parent_only @ axis
    b = region.child_only @ axis
    if b.mean() < a.mean():
        a, b = -a, -b
        sign = -1.0
    else:
        sign = 1.0
    return sign * 0.5 * (float(np.quantile(a, 1.0 - quantile)) + float(np.quantile(b, quantile)))


def solve_joint(
    motion: BodyMotion, parent: int, child: int, prior: np.ndarray,
    min_ratio: float = 0.02, iterations: int = 3,
) -> tuple[np.ndarray, float]:
    """Reference-frame point fixed in both bodies (see module notes).

    Parameters
    ----------
    motion : BodyMotion
    parent, child : int
    prior : ndarray [3]
        Position for directions the motion does not determine.
    min_ratio : float
        Directions whose information is below this fraction of the best-determined
        direction's are taken from the prior.

    Returns
    -------
    joint : ndarray [3]
    residual : float
        RMS distance between the joint as carried by either body (voxels).
    """
    joint, residual, _ = _solve_joint(motion, parent, child, prior, min_ratio, iterations)
    return joint, residual


def _solve_joint(motion: BodyMotion, parent: int, child: int, prior: np.ndarray,
                 min_ratio: float, iterations: int) -> tuple[np.ndarray, float, np.ndarray]:
    """`solve_joint`, and the directions [3, k] the motion left to the prior."""
    a = motion.rotations[:, parent] - motion.rotations[:, child]  # [T, 3, 3]
    y = motion.translations[:, child] - motion.translations[:, parent]  # [T, 3]
    w = np.ones(len(a))
    j = prior.astype(float)
    open_dirs = np.eye(3)
    for _ in range(iterations):
        s = np.einsum("t,tki,tkj->ij", w, a, a)
        rhs = np.einsum("t,tki,tk->i", w, a, y)
        evals, evecs = np.linalg.eigh(s)
        top = evals.max()
        if top <= 1e-9 * max(w.sum(), 1.0):
            break
        good = evals > min_ratio * top
        open_dirs = evecs[:, ~good]
        # Solve in the eigenbasis: determined directions from the data, the rest
        # from the prior.
        coef = evecs.T @ prior
        coef[good] = (evecs[:, good].T @ rhs) / evals[good]
        j = evecs @ coef
        r = np.linalg.norm(np.einsum("tij,j->ti", a, j) - y, axis=1)
        scale = max(float(np.median(r)), 1e-3)
        w = 1.0 / np.maximum(r, scale)  # Huber-like: frames far off count less
    return j, _joint_residual(motion, parent, child, j), open_dirs


def body_extent(points: np.ndarray) -> tuple[float, float]:
    """Length and thickness of a set of points: its extent along its main axis,
    and twice the standard deviation along its middle axis (zeros for fewer
    than two points)."""
    if len(points) < 2:
        return 0.0, 0.0
    centred = points - points.mean(axis=0)
    evals, evecs = np.linalg.eigh(centred.T @ centred / len(points))
    proj = centred @ evecs[:, -1]
    return float(proj.max() - proj.min()), 2.0 * float(np.sqrt(max(evals[1], 0.0)))


def _joint_residual(motion: BodyMotion, parent: int, child: int, joint: np.ndarray) -> float:
    """RMS distance (voxels) between ``joint`` as carried by the parent and by the child."""
    a = motion.rotations[:, parent] - motion.rotations[:, child]
    y = motion.translations[:, child] - motion.translations[:, parent]
    r = np.linalg.norm(np.einsum("tij,j->ti", a, joint) - y, axis=1)
    return float(np.sqrt(np.mean(r**2)))


def _reference_gated(contact: np.ndarray, reference_points: np.ndarray, reference_labels: np.ndarray,
                     n: int) -> np.ndarray:
    """The contact graph restricted to the pairs that touch in the reference
    frame, for every body that touches anything there.

    Only the reference frame's labels are the identification's own; in the
    other frames voxels are labelled by the bodies' poses, and a body whose
    poses went wrong (a galloping horse's front leg, lost for twenty frames)
    "touches" whatever its misplaced voxels land beside, often more than its
    true neighbour in all the frames together.
    """
    touch = contact_counts(reference_points, reference_labels, n) > 0
    alone = ~touch.any(axis=1)
    allowed = touch | alone[:, None] | alone[None, :]
    return np.where(allowed, contact, 0)


def _joint_frames(motion: BodyMotion, reliability: np.ndarray | None, parent: int, child: int,
                  share: float) -> BodyMotion:
    """The motion a joint is solved from: the frames where both bodies' poses
    are reliable (`mcubed.reliability.reliable_frames`), or all of them."""
    if reliability is None:
        return motion
    frames = reliable_frames(reliability[:, parent], reliability[:, child], share,
                             max(10, int(np.ceil(0.1 * motion.n_frames))))
    if frames is None:
        return motion
    return BodyMotion(motion.rotations[frames], motion.translations[frames])


def build_skeleton(
    motion: BodyMotion,
    frame_points: list[np.ndarray],
    frame_labels: list[np.ndarray],
    reference_points: np.ndarray,
    reference_labels: np.ndarray,
    sizes: np.ndarray,
    frames: dict[int, tuple[np.ndarray, np.ndarray]] | None = None,
    contact: np.ndarray | None = None,
    unheld_residual: float = 5.0,
    unheld_offset: float = 1.0 / 3.0,
    reliability: np.ndarray | None = None,
    reliable_share: float = 0.8,
) -> Skeleton:
    """Topology and reference-frame joints of the identified bodies.

    Parameters
    ----------
    motion : BodyMotion
        Poses of the bodies (voxel units).
    frame_points, frame_labels : list of ndarray
        Voxels and their body in a few frames, for the contact graph.
    reference_points, reference_labels : ndarray
        Voxels and their body in the reference frame (contact centres).
    sizes : ndarray [B]
        Voxel count of each body (the largest is the root).
    frames : dict, optional
        ``t -> (lo, occupancy crop)`` of a few frames. Where given, a hinge's
        position along its axis comes from the parts that only one of the two
        bodies' motions explains (`hinge_position`) instead of the contact.
    contact : ndarray [B, B], optional
        The contact graph, if already counted (``frame_points`` and
        ``frame_labels`` are then not used).
    unheld_residual, unheld_offset : float
        A joint whose residual exceeds ``unheld_residual`` times the child's
        thickness and which lies farther than ``unheld_offset`` times the
        child's length from the contact centre is replaced by that centre
        (module notes; thickness and length as in `body_extent`).
    reliability : ndarray [T, B], optional
        `mcubed.reliability.pose_reliability` of ``motion``. Where given, each
        joint is solved from the frames in which both of its bodies' poses
        reach ``reliable_share`` of their own best (`reliable_frames`; all
        frames when fewer than a tenth of them, or 10, are left); its residual
        is still measured over every frame.
    """
    n = len(sizes)
    if contact is None:
        contact = np.zeros((n, n), dtype=np.int64)
        for pts, lab in zip(frame_points, frame_labels):
            contact += contact_counts(pts, lab, n)
    root = int(np.argmax(sizes))
    parents, order = spanning_tree(_reference_gated(contact, reference_points, reference_labels, n), root)
    pairs = [(int(parents[c]), c) for c in range(n) if parents[c] >= 0]
    centres = contact_centers(reference_points, reference_labels, pairs)
    regions = shared_regions(reference_points, reference_labels, motion, frames, pairs) if frames else {}
    joints = np.zeros((n, 3))
    residuals = np.zeros(n)
    ref = reference_points.astype(float)
    for b in range(n):
        m = reference_labels == b
        centroid = ref[m].mean(axis=0) if m.any() else np.zeros(3)
        if parents[b] < 0:
            joints[b] = centroid
            continue
        p = int(parents[b])
        prior = centres.get(tuple(sorted((p, b))))
        if prior is None:
            # Not touching in the reference frame: halfway between the bodies.
            other = ref[reference_labels == p].mean(axis=0)
            prior = 0.5 * (centroid + other)
        prior = np.asarray(prior, float)
        fit = _joint_frames(motion, reliability, p, b, reliable_share)
        joints[b], residuals[b], open_dirs = _solve_joint(fit, p, b, prior, 0.02, 3)
        if fit is not motion:
            # The residual speaks for every frame, the unreliable ones too.
            residuals[b] = _joint_residual(motion, p, b, joints[b])
        length, thickness = body_extent(ref[m])
        if (residuals[b] > unheld_residual * thickness
                and np.linalg.norm(joints[b] - prior) > unheld_offset * length):
            joints[b] = prior
            residuals[b] = _joint_residual(motion, p, b, prior)
            continue
        if open_dirs.shape[1] == 1 and (p, b) in regions:
            # A hinge: its position along the axis from the bodies' own parts.
            axis = open_dirs[:, 0]
            along = hinge_position(regions[(p, b)], axis)
            if along is not None:
                joints[b] += (along - joints[b] @ axis) * axis
    return Skeleton(parents=parents, order=order, joints=joints, contact=contact,
                    joint_residuals=residuals)


def forward_joint_positions(skeleton: Skeleton, motion: BodyMotion) -> np.ndarray:
    """Joint positions [T, B, 3] of the rigid skeleton driven by the body rotations.

    The root joint follows the root body; every other joint sits at its fixed
    offset from its parent joint in the parent body's frame, so bones keep their
    reference-frame lengths exactly.
    """
    t_count = motion.n_frames
    out = np.zeros((t_count, len(skeleton.parents), 3))
    for b in skeleton.order:
        p = skeleton.parents[b]
        if p < 0:
            out[:, b] = np.einsum("tij,j->ti", motion.rotations[:, b], skeleton.joints[b]) + motion.translations[:, b]
        else:
            offset = skeleton.joints[b] - skeleton.joints[p]
            out[:, b] = out[:, p] + np.einsum("tij,j->ti", motion.rotations[:, p], offset)
    return out


def paper_joints(paths: Paths, body_of_path: np.ndarray, skeleton: Skeleton,
                 steps: int = 40, fallback: np.ndarray | None = None) -> np.ndarray:
    """Per-frame joints by axis growing, as in M³ [T, B, 3] (voxel units).

    For every pair of an ellipsoid of the child body and one of the parent body,
    points are grown from the ellipsoid's centre along ± each of its axes, out to
    twice its radius, and the first one inside the other ellipsoid is an entry
    point (tried both ways). The joint of a frame is the mean of its entry points;
    where none exists (the bodies' shells do not meet), the midpoint of the two
    closest centres. The root joint follows the root body's ellipsoids' centroid.
    Where a body or its parent has no ellipsoids (found in the voxels by the
    refinement), the joint is taken from ``fallback`` [T, B, 3] (zeros if None).
    """
    t_count = paths.n_frames
    n = len(skeleton.parents)
    out = np.zeros((t_count, n, 3)) if fallback is None else fallback.copy()
    frac = np.linspace(0.0, 2.0, steps)[1:]
    for b in range(n):
        mine = np.flatnonzero(body_of_path == b)
        theirs = np.flatnonzero(body_of_path == skeleton.parents[b]) if skeleton.parents[b] >= 0 else mine
        if mine.size == 0 or theirs.size == 0:
            continue  # a body found from the voxels alone has no ellipsoids to grow
        if skeleton.parents[b] < 0:
            w = paths.counts[:, mine].astype(float)
            out[:, b] = (w[..., None] * paths.centers[:, mine]).sum(1) / np.maximum(w.sum(1), 1)[:, None]
            continue
        for t in range(t_count):
            entries = []
            for src, dst in ((mine, theirs), (theirs, mine)):
                c = paths.centers[t, src]
                ax = paths.axes[t, src]
                r = paths.radii[t, src]
                # Samples along ± each axis: [n_src, 6, steps, 3]
                dirs = np.concatenate([ax, -ax], axis=2).transpose(0, 2, 1)  # [n, 6, 3]
                lengths = np.concatenate([r, r], axis=1)  # [n, 6]
                pts = c[:, None, None, :] + dirs[:, :, None, :] * (lengths[:, :, None, None] * frac[None, None, :, None])
                flat = pts.reshape(-1, 3)
                d = flat[:, None, :] - paths.centers[t, dst][None]
                local = np.einsum("nkj,kji->nki", d, paths.axes[t, dst]) / paths.radii[t, dst][None]
                inside = (np.einsum("nki,nki->nk", local, local) <= 1.0).any(axis=1)
                inside = inside.reshape(pts.shape[:3])
                hit = inside.any(axis=2)
                first = np.argmax(inside, axis=2)
                sel = np.nonzero(hit)
                if sel[0].size:
                    entries.append(pts[sel[0], sel[1], first[sel]])
            if entries:
                out[t, b] = np.concatenate(entries).mean(axis=0)
            else:
                cm = paths.centers[t, mine]
                ct = paths.centers[t, theirs]
                dd = np.linalg.norm(cm[:, None] - ct[None], axis=2)
                i, k = np.unravel_index(np.argmin(dd), dd.shape)
                out[t, b] = 0.5 * (cm[i] + ct[k])
    return out
