"""Bodies that identification missed, found from the bodies' own motion.

Identification (step 3) sees only ellipsoid centres. A part whose motion barely
moves the centres it carries (a head nodding about a neck just below it, a foot
turning at the ankle, a turntable yawing about its own axis) can end up inside a
neighbour's body. Once every body's pose is known exactly (`mcubed.registration`),
each reference surface voxel can be carried to other frames by the pose of the
body it was given: a voxel of a missed part then lands off the subject's surface
whenever the part has moved against its host. Connected groups of such
unexplained voxels, large enough to be a part, become new bodies if a pose of
their own explains them; the pose is registered frame by frame from the host's.

The tolerance is relative: the distance of an explained voxel to the surface is
the registration's own noise, estimated as the median over all voxels, and a
voxel is unexplained beyond ``noise_factor`` times that, never below
``min_voxels``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .bodies import BodyMotion
from .registration import RegistrationParameters, Templates, register_frame


@dataclass(frozen=True)
class RefineParameters:
    """Parameters of the search for missed bodies.

    Attributes
    ----------
    enabled : bool
    quantile : float
        A voxel's inconsistency is this quantile of its distances to the surface
        over the probe frames (a part may move against its host only part of the
        time).
    noise_factor : float
    min_voxels : float
        Lower bound of the tolerance, voxels.
    min_part : float
        Smallest new part, as a fraction of the reference surface voxels.
    max_rounds : int
    merge_voxels : float
        Neighbouring bodies that move apart by less than this (voxels, at the
        smaller one's voxels, in 90 % of the frames) are one body.
    min_body : float
        Bodies with fewer reference voxels than this fraction of the subject's are
        given to the neighbour they touch most.
    """

    enabled: bool = True
    quantile: float = 0.75
    noise_factor: float = 2.5
    min_voxels: float = 1.5
    min_part: float = 0.01
    max_rounds: int = 3
    merge_voxels: float = 1.25
    min_body: float = 0.002


def inconsistency(points: np.ndarray, labels: np.ndarray, motion: BodyMotion,
                  trees: dict[int, cKDTree], quantile: float) -> np.ndarray:
    """How far each reference surface voxel, moved by its body's pose, lands from
    the surface, as a quantile over the probe frames (voxels)."""
    d = np.zeros((len(trees), len(points)))
    for i, (t, tree) in enumerate(trees.items()):
        moved = np.einsum("nij,nj->ni", motion.rotations[t, labels], points) + motion.translations[t, labels]
        d[i], _ = tree.query(moved, k=1)
    return np.quantile(d, quantile, axis=0) if len(trees) else np.zeros(len(points))


def _components(points: np.ndarray, mask: np.ndarray) -> list[np.ndarray]:
    """Indices of the 26-connected groups of the masked voxels."""
    ijk = points[mask].astype(np.int64)
    if len(ijk) == 0:
        return []
    lo = ijk.min(axis=0)
    vol = np.zeros(tuple(ijk.max(axis=0) - lo + 1), bool)
    rel = ijk - lo
    vol[rel[:, 0], rel[:, 1], rel[:, 2]] = True
    lab, n = ndimage.label(vol, structure=np.ones((3, 3, 3)))
    comp = lab[rel[:, 0], rel[:, 1], rel[:, 2]]
    idx = np.flatnonzero(mask)
    return [idx[comp == c] for c in range(1, n + 1)]


def track_part(template: Templates, host: int, motion: BodyMotion,
               targets: list[np.ndarray], params: RegistrationParameters,
               reference: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose of a new part in every frame, each frame started from the previous
    frame's pose moved on by the host's motion.

    Returns rotations [T, 3, 3], translations [T, 3], residuals [T].
    """
    t_count = motion.n_frames
    rot = np.tile(np.eye(3), (t_count, 1, 1))
    trans = np.zeros((t_count, 3))
    res = np.zeros(t_count)
    hr, ht = motion.rotations[:, host], motion.translations[:, host]
    for step in (1, -1):
        frames = range(reference + 1, t_count) if step == 1 else range(reference - 1, -1, -1)
        for t in frames:
            prev = t - step
            # Host delta from frame prev to t, applied to the part's pose at prev.
            d_rot = hr[t] @ hr[prev].T
            d_trans = ht[t] - d_rot @ ht[prev]
            r0 = d_rot @ rot[prev]
            t0 = d_rot @ trans[prev] + d_trans
            r, tr, rs = register_frame(template, targets[t], r0[None], t0[None], params)
            rot[t], trans[t], res[t] = r[0], tr[0], rs[0]
    return rot, trans, res


def find_missed_bodies(
    surface_points: np.ndarray,
    surface_normals: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    targets: list[np.ndarray],
    trees: dict[int, cKDTree],
    reg: RegistrationParameters,
    params: RefineParameters,
) -> tuple[np.ndarray, BodyMotion, int]:
    """One search for the bodies identification missed (see module notes).

    Parameters
    ----------
    surface_points, surface_normals : ndarray [S, 3]
        Reference-frame surface voxels and their normals.
    labels : ndarray [S] int
        Their bodies.
    motion : BodyMotion
    targets : list of ndarray
        Surface voxels of every frame.
    trees : dict of int to cKDTree
        Search trees of the probe frames' surface voxels.
    reg : RegistrationParameters
    params : RefineParameters

    Returns
    -------
    labels : ndarray [S]
        Surface labels with the new bodies (numbered after the existing ones).
    motion : BodyMotion
        With the new bodies' poses appended.
    added : int
        Number of new bodies.
    """
    labels = labels.copy()
    added = 0
    min_size = max(12, int(params.min_part * len(surface_points)))
    u = inconsistency(surface_points, labels, motion, trees, params.quantile)
    tol = max(params.noise_factor * float(np.median(u)), params.min_voxels)
    for comp in _components(surface_points, u > tol):
        if comp.size < min_size:
            continue
        host = int(np.bincount(labels[comp]).argmax())
        tpl = Templates(surface_points[comp], surface_normals[comp], np.zeros(comp.size, np.int64), 1)
        rot, trans, _ = track_part(tpl, host, motion, targets, reg)
        part = BodyMotion(np.concatenate([motion.rotations, rot[:, None]], axis=1),
                          np.concatenate([motion.translations, trans[:, None]], axis=1))
        trial = labels.copy()
        trial[comp] = motion.rotations.shape[1]
        u_new = inconsistency(surface_points[comp], trial[comp], part, trees, params.quantile)
        # A real part is explained by a pose of its own.
        if np.median(u_new) > 0.5 * tol:
            continue
        labels, motion = trial, part
        added += 1
    return labels, motion, added


def refine_bodies(
    occupied: np.ndarray,
    surface: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    targets: list[np.ndarray],
    crops: dict[int, tuple[np.ndarray, np.ndarray]],
    reg: RegistrationParameters,
    params: RefineParameters,
) -> tuple[np.ndarray, BodyMotion]:
    """Correct the reference labels with the bodies' motion and add missed bodies.

    Alternates, for at most ``params.max_rounds`` rounds: relabelling the
    reference voxels by motion consistency (`mcubed.labelling`), adding the
    missed bodies, and re-registering every body with its new template.

    Parameters
    ----------
    occupied : ndarray [M, 3] int
        Occupied voxels of the reference frame.
    surface : ndarray [M] bool
        Which are surface voxels (their normals are ``normals``).
    labels : ndarray [M] int
        Body of each.
    motion : BodyMotion
    targets : list of ndarray
        Surface voxels of every frame.
    crops : dict of int to (lo, crop)
        Occupancy of the probe frames.
    reg : RegistrationParameters
    params : RefineParameters

    Returns
    -------
    labels : ndarray [M]
    motion : BodyMotion
    """
    from .labelling import nearest_labels, refine_reference_labels
    from .registration import register_sequence

    points = occupied.astype(float)
    surf_points = points[surface]
    trees = {t: cKDTree(targets[t]) for t in crops if len(targets[t])}
    n_bodies = motion.rotations.shape[1]
    labels = refine_reference_labels(occupied, labels, motion, crops, n_bodies)
    if not params.enabled:
        return labels, motion
    for _ in range(params.max_rounds):
        surf_labels, motion, added = find_missed_bodies(
            surf_points, normals, labels[surface], motion, targets, trees, reg, params)
        if not added:
            break
        n_bodies += added
        # The interior follows the nearest surface voxel, then the motion test.
        labels = nearest_labels(points, surf_points, surf_labels)
        tpl = Templates.from_labels(surf_points, normals, labels[surface], n_bodies, reg.max_template_points)
        motion, _ = register_sequence(tpl, targets, motion, reg, iterations=reg.refine_iterations)
        labels = refine_reference_labels(occupied, labels, motion, crops, n_bodies)
    return labels, motion


def merge_and_prune(
    occupied: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    params: RefineParameters,
    max_points: int = 300,
) -> tuple[np.ndarray, BodyMotion]:
    """Join neighbouring bodies that move as one, and drop bodies too small to be
    parts, so that every body left moves against each of its neighbours.

    Parameters
    ----------
    occupied : ndarray [M, 3] int
        Reference voxels.
    labels : ndarray [M] int
    motion : BodyMotion
    params : RefineParameters

    Returns
    -------
    labels : ndarray [M]
        Renumbered 0..B'-1 (in order of the surviving bodies).
    motion : BodyMotion
        Poses of the surviving bodies.
    mapping : ndarray [B] int
        New index of every old body (of the body it joined, for those that left).
    """
    from .skeleton import contact_counts

    n = motion.rotations.shape[1]
    points = occupied.astype(float)
    alive = np.ones(n, bool)
    into = np.arange(n)
    while True:
        sizes = np.bincount(labels, minlength=n)
        contact = contact_counts(occupied, labels, n)
        best = None
        for a in range(n):
            for b in range(a + 1, n):
                if not (alive[a] and alive[b]) or contact[a, b] == 0:
                    continue
                small = a if sizes[a] < sizes[b] else b
                idx = np.flatnonzero(labels == small)
                if idx.size > max_points:
                    idx = idx[np.linspace(0, idx.size - 1, max_points).round().astype(int)]
                x = points[idx]
                pa = np.einsum("tij,nj->tni", motion.rotations[:, a], x) + motion.translations[:, a, None]
                pb = np.einsum("tij,nj->tni", motion.rotations[:, b], x) + motion.translations[:, b, None]
                apart = np.sqrt(((pa - pb) ** 2).sum(-1).mean(-1))
                stat = float(np.quantile(apart, 0.9))
                if stat < params.merge_voxels and (best is None or stat < best[0]):
                    best = (stat, a, b)
        if best is None:
            break
        _, a, b = best
        keep, drop = (a, b) if sizes[a] >= sizes[b] else (b, a)
        labels = np.where(labels == drop, keep, labels)
        into[into == drop] = keep
        alive[drop] = False
    # Bodies too small to be parts go to the neighbour they touch most.
    sizes = np.bincount(labels, minlength=n)
    floor = max(20, int(params.min_body * len(labels)))
    contact = contact_counts(occupied, labels, n)
    for b in np.argsort(sizes):
        if not alive[b] or sizes[b] >= floor or alive.sum() == 1:
            continue
        touch = np.where(alive, contact[b], -1)
        touch[b] = -1
        target = int(np.argmax(touch)) if touch.max() > 0 else int(np.argmax(np.where(alive, sizes, -1)))
        if target == b:
            continue
        labels = np.where(labels == b, target, labels)
        into[into == b] = target
        alive[b] = False
        sizes = np.bincount(labels, minlength=n)
        contact = contact_counts(occupied, labels, n)
    keep = np.flatnonzero(alive)
    mapping = np.full(n, -1, dtype=np.int64)
    mapping[keep] = np.arange(keep.size)
    mapping = mapping[into]
    return (mapping[labels].astype(labels.dtype),
            BodyMotion(motion.rotations[:, keep], motion.translations[:, keep]), mapping)
