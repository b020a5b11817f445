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

A part large enough to pull its host's registered pose towards its own motion
(a thigh left in the pelvis) stays within that tolerance under the compromise
pose. `hidden_parts` (``RefineParameters.hidden``) registers each
half of a body alone and tests the body under the half's pose instead; what it
frees must also turn about a point fixed in its host, since a piece cut off a
surface that deforms (a galloping horse's trunk) drifts along it instead.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .bodies import BodyMotion
from .registration import (
    FrameSurfaces,
    RegistrationParameters,
    Templates,
    register_frame,
)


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
    merge_extra : float
        Neighbouring bodies are one when a single pose leaves at most this
        fraction more of either one's surface unexplained than their own poses.
    merge_iterations : int
        ICP iterations of the pose two bodies would share in the merge test (it
        starts from the larger body's registered pose, already close).
    min_body : float
        Bodies with fewer reference voxels than this fraction of the subject's are
        given to the neighbour they touch most.
    hidden : bool
        Also look for parts that pull their host's pose (`hidden_parts`): it
        finds more of the joints of the CMU walk, the quadruped and the
        human's hull (docs/results.md, stops 29 and 30).
    hidden_rounds : int
        Rounds of `refine_bodies`, the first ones, in which it runs.
    hidden_joint : float
        A hidden part must turn about a point fixed in its host: the joint, as
        each of the two carries it, may be this many tolerances apart (RMS).
        The pieces a flexing trunk sheds miss any such point by 3.7-12 voxels.
    hidden_size : float
        Fewest surface voxels of a hidden part, as a multiple of the smallest
        new part's: a part too small to pull its host's pose is left to the
        plain test, which sees it leave the surface.
    probe_frames : int
        Frames, spread evenly over the sequence, in which motion consistency is
        tested.
    """

    enabled: bool = True
    quantile: float = 0.75
    noise_factor: float = 2.5
    min_voxels: float = 1.5
    min_part: float = 0.004
    max_rounds: int = 3
    merge_extra: float = 0.03
    merge_iterations: int = 2
    min_body: float = 0.008
    probe_frames: int = 24
    hidden: bool = True
    hidden_rounds: int = 3
    hidden_joint: float = 2.0
    hidden_size: float = 4.0


def inconsistency(points: np.ndarray, labels: np.ndarray, motion: BodyMotion,
                  surfaces: FrameSurfaces, probe: list[int], quantile: float) -> np.ndarray:
    """How far each reference surface voxel, moved by its body's pose, lands from
    the surface, as a quantile over the probe frames (voxels)."""
    if not len(probe):
        return np.zeros(len(points))
    bodies, inverse = np.unique(labels, return_inverse=True)
    members = [np.flatnonzero(inverse == i) for i in range(len(bodies))]

    def one(t: int) -> np.ndarray:
        moved = np.empty((len(points), 3))
        for b, idx in zip(bodies, members):
            moved[idx] = points[idx] @ motion.rotations[t, b].T + motion.translations[t, b]
        return surfaces.tree(t).query(moved)[0]

    # In this thread: a probe frame is too little work to hand to another
    # (two threads ran these tests about twice as slowly as one, for the GIL).
    d = np.stack(list(map(one, probe)))
    return np.quantile(d, quantile, axis=0)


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
               surfaces: FrameSurfaces, params: RegistrationParameters,
               frames: list[int] | None = None,
               reference: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pose of a new part, registered frame after frame along ``frames`` (default
    all) from the reference frame outwards, each started from the previous one's
    pose moved on by the host's motion in between.

    Returns rotations [T, 3, 3], translations [T, 3], residuals [T] (identity and
    zero for frames not in ``frames``).
    """
    t_count = motion.n_frames
    frames = sorted(set(range(t_count) if frames is None else frames) | {reference})
    rot = np.tile(np.eye(3), (t_count, 1, 1))
    trans = np.zeros((t_count, 3))
    res = np.zeros(t_count)
    hr, ht = motion.rotations[:, host], motion.translations[:, host]
    ref_pos = frames.index(reference)
    for chain in (frames[ref_pos:], frames[ref_pos::-1]):
        for prev, t in zip(chain[:-1], chain[1:]):
            # Host delta from frame prev to t, applied to the part's pose at prev.
            d_rot = hr[t] @ hr[prev].T
            d_trans = ht[t] - d_rot @ ht[prev]
            r0 = d_rot @ rot[prev]
            t0 = d_rot @ trans[prev] + d_trans
            r, tr, rs = register_frame(template, surfaces.tree(t), r0[None], t0[None], params)
            rot[t], trans[t], res[t] = r[0], tr[0], rs[0]
    return rot, trans, res


def find_missed_bodies(
    surface_points: np.ndarray,
    surface_normals: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    surfaces: FrameSurfaces,
    probe: list[int],
    reg: RegistrationParameters,
    params: RefineParameters,
) -> tuple[np.ndarray, BodyMotion, int, np.ndarray]:
    """One search for the bodies identification missed (see module notes);
    with ``params.hidden``, `hidden_parts` then looks for the parts their host's
    pose bends to.

    Parameters
    ----------
    surface_points, surface_normals : ndarray [S, 3]
        Reference-frame surface voxels and their normals.
    labels : ndarray [S] int
        Their bodies.
    motion : BodyMotion
    surfaces : FrameSurfaces
        Surface voxels of every frame.
    probe : list of int
        Frames to test consistency in.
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
    inconsistency : ndarray [S]
        Of every surface voxel under the given labels and motion (before any
        change), as `inconsistency` gives it.
    """
    labels = labels.copy()
    added = 0
    min_size = max(12, int(params.min_part * len(surface_points)))
    u = inconsistency(surface_points, labels, motion, surfaces, probe, params.quantile)
    tol = max(params.noise_factor * float(np.median(u)), params.min_voxels)
    near = cKDTree(surface_points)
    for comp in _components(surface_points, u > tol):
        if comp.size < min_size:
            continue
        host = int(np.bincount(labels[comp]).argmax())
        labels, motion, new = _settle(surface_points, surface_normals, comp, host, labels, motion, surfaces, probe,
                                      reg, params, tol, near)
        added += new
    if params.hidden:
        labels, motion, more = hidden_parts(surface_points, surface_normals, labels, motion, surfaces, probe, reg,
                                            params, tol, min_size)
        added += more
    return labels, motion, added, u


def _settle(points, normals, comp, host, labels, motion, surfaces, probe, reg, params, tol,
            near: cKDTree | None = None, jointed: bool = False) -> tuple[np.ndarray, BodyMotion, bool]:
    """Give unexplained voxels ``comp`` of body ``host`` to the neighbour whose
    pose explains them (if ``near``, a tree of ``points``, is given to find the
    neighbours), or make them a body of their own if a pose of their own does
    (and, if ``jointed``, if that pose turns about a point fixed in the host:
    `_joint_residual`); returns the labels, the motion and whether a body was
    added."""
    labels = labels.copy()
    if near is not None:
        # Voxels given to the wrong neighbour (near a joint) are explained by
        # that neighbour's pose: they change hands, they are not a new part.
        around = np.unique(labels[np.concatenate(near.query_ball_point(points[comp], r=3.0))])
        best_body, best_frac = -1, 0.0
        for b in around:
            if b == host:
                continue
            u_b = inconsistency(points[comp], np.full(comp.size, b), motion, surfaces, probe, params.quantile)
            frac = float((u_b <= tol).mean())
            if frac > best_frac:
                best_body, best_frac = int(b), frac
        if best_frac >= 0.7:
            labels[comp] = best_body
            return labels, motion, False
    tpl = Templates(points[comp], normals[comp], np.zeros(comp.size, np.int64), 1)

    def with_part(frames):
        rot, trans, _ = track_part(tpl, host, motion, surfaces, reg, frames)
        return BodyMotion(np.concatenate([motion.rotations, rot[:, None]], axis=1),
                          np.concatenate([motion.translations, trans[:, None]], axis=1))

    # Judge the candidate on the probe frames alone (a cheap chain of
    # registrations); only a real part is tracked through every frame.
    on_probe = with_part(probe)
    u_new = inconsistency(points[comp], np.full(comp.size, motion.rotations.shape[1]), on_probe,
                          surfaces, probe, params.quantile)
    # A real part is explained by a pose of its own.
    if np.median(u_new) > 0.5 * tol:
        return labels, motion, False
    if jointed and _joint_residual(points, comp, labels == host, on_probe, host, probe) > params.hidden_joint * tol:
        return labels, motion, False
    labels[comp] = motion.rotations.shape[1]
    return labels, with_part(None), True


def _joint_residual(points: np.ndarray, comp: np.ndarray, in_host: np.ndarray, motion: BodyMotion, host: int,
                    probe: list[int]) -> float:
    """How far (RMS over the probe frames, voxels) the last body of ``motion``,
    the candidate ``comp``, is from turning about a point fixed in ``host``
    (infinite if that point is farther from where the two touch than the
    candidate is long).

    A piece cut off a surface that bends (a flexing trunk) stays on that
    surface whatever it does, and its pose drifts along it; a part turns about
    a joint. The joint is solved as in `mcubed.skeleton.solve_joint`, from the
    voxels where the candidate touches the rest of its host for the directions
    its motion leaves open. A slide passes for a turn about a point far away
    (the solver buys the translation with small rotations), but a part's
    joint lies where it meets its host.
    """
    from .skeleton import solve_joint

    outside = in_host.copy()
    outside[comp] = False
    rest = points[outside]
    touching = points[comp]
    if len(rest):
        close = cKDTree(rest).query(touching, distance_upper_bound=2.0)[0] < np.inf
        touching = touching[close] if close.any() else touching
    contact = touching.mean(axis=0)
    sub = BodyMotion(motion.rotations[probe], motion.translations[probe])
    joint, residual = solve_joint(sub, host, motion.rotations.shape[1] - 1, contact)
    if np.linalg.norm(joint - contact) > np.ptp(points[comp], axis=0).max():
        return np.inf
    return residual


def hidden_parts(points: np.ndarray, normals: np.ndarray, labels: np.ndarray, motion: BodyMotion,
                 surfaces: FrameSurfaces, probe: list[int], reg: RegistrationParameters,
                 params: RefineParameters, tol: float, min_size: int) -> tuple[np.ndarray, BodyMotion, int]:
    """Parts that a body's own pose keeps on the surface by bending to them.

    A body registered as one piece can hold a missed part large enough to pull
    its pose (a thigh left in the pelvis): the pose then compromises between the
    two, and under it both stay close enough to the surface for the test of
    `find_missed_bodies`. Each half of the body, cut across its longest axis at
    the median, is registered alone on the probe frames from the body's pose;
    under the pose of the half without the part, the part leaves the surface.
    Such voxels, flagged mostly outside the half, become a body when a pose of
    their own explains them, as in `find_missed_bodies`, and turns about a
    point fixed in the host (within ``params.hidden_joint`` tolerances): the
    halves of a host that deforms (a flexing trunk) free pieces too, whose
    poses slide along the surface.

    Parameters
    ----------
    points, normals : ndarray [S, 3]
        Reference-frame surface voxels and their normals.
    labels : ndarray [S] int
    motion : BodyMotion
    surfaces : FrameSurfaces
    probe : list of int
    reg : RegistrationParameters
    params : RefineParameters
    tol : float
        Inconsistency beyond which a voxel is unexplained (voxels).
    min_size : int
        Fewest surface voxels of a new part (a hidden one has
        ``params.hidden_size`` times as many); bodies of fewer than four
        times this many are not cut.

    Returns
    -------
    labels, motion, added
    """
    added = 0
    if not len(probe):
        return labels, motion, added
    for host in range(motion.rotations.shape[1]):
        mine = np.flatnonzero(labels == host)
        if mine.size < 4 * min_size:
            continue
        x = points[mine]
        along = (x - x.mean(axis=0)) @ np.linalg.eigh(np.cov(x.T))[1][:, -1]
        halves = [mine[along <= np.median(along)], mine[along > np.median(along)]]
        sel = [_thin(h, reg.max_template_points) for h in halves]
        tpl = Templates(points[np.concatenate(sel)], normals[np.concatenate(sel)],
                        np.repeat([0, 1], [len(sel[0]), len(sel[1])]), 2)
        rot = np.repeat(motion.rotations[:, host][:, None], 2, axis=1)
        trans = np.repeat(motion.translations[:, host][:, None], 2, axis=1)
        for t in probe:
            rot[t], trans[t], _ = register_frame(tpl, surfaces.tree(t), rot[t], trans[t], reg)
        for h in range(2):
            mine = np.flatnonzero(labels == host)
            u_h = inconsistency(points[mine], np.zeros(mine.size, np.int64),
                                BodyMotion(rot[:, h:h + 1], trans[:, h:h + 1]), surfaces, probe, params.quantile)
            off = np.zeros(len(points), bool)
            off[mine] = u_h > tol
            for comp in _components(points, off):
                # Flagged mostly inside the half: its own pose is what is off.
                # Not handed over: the host's pose explained these voxels, so a
                # neighbour's doing so too (the thigh's lower end under the
                # shank's pose) says nothing of where they belong.
                if comp.size >= params.hidden_size * min_size and np.isin(comp, halves[h]).mean() <= 0.5:
                    labels, motion, new = _settle(points, normals, comp, host, labels, motion, surfaces, probe,
                                                  reg, params, tol, jointed=True)
                    added += new
    return labels, motion, added


def _thin(idx: np.ndarray, most: int) -> np.ndarray:
    """At most ``most`` of ``idx``, evenly spread."""
    return idx if idx.size <= most else idx[np.linspace(0, idx.size - 1, most).round().astype(int)]


def refine_bodies(
    occupied: np.ndarray,
    surface: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    surfaces: FrameSurfaces,
    crops: dict[int, tuple[np.ndarray, np.ndarray]],
    reg: RegistrationParameters,
    params: RefineParameters,
) -> tuple[np.ndarray, BodyMotion, np.ndarray | None]:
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
    surfaces : FrameSurfaces
        Surface voxels of every frame.
    crops : dict of int to (lo, crop)
        Occupancy of the probe frames.
    reg : RegistrationParameters
    params : RefineParameters

    Returns
    -------
    labels : ndarray [M]
    motion : BodyMotion
    inconsistency : ndarray [S] or None
        Of the surface voxels under the returned labels and motion, when the
        last search computed it (for `merge_and_prune`, which starts from it).
    """
    from .labelling import nearest_labels, refine_reference_labels
    from .registration import register_sequence

    points = occupied.astype(float)
    surf_points = points[surface]
    probe = sorted(crops)
    n_bodies = motion.rotations.shape[1]
    labels = refine_reference_labels(occupied, labels, motion, crops, n_bodies)
    if not params.enabled:
        return labels, motion, None
    for round_ in range(params.max_rounds):
        surf_labels, motion, added, u = find_missed_bodies(
            surf_points, normals, labels[surface], motion, surfaces, probe, reg,
            params if round_ < params.hidden_rounds else replace(params, hidden=False))
        if not added:
            # Nothing changed since the search measured the voxels (its
            # hand-overs between neighbours are only kept with a new body).
            return labels, motion, u
        n_bodies += added
        # The interior follows the nearest surface voxel, then the motion test.
        labels = nearest_labels(points, surf_points, surf_labels)
        tpl = Templates.from_labels(surf_points, normals, labels[surface], n_bodies, reg.max_template_points)
        motion, _ = register_sequence(tpl, surfaces, motion, reg, iterations=reg.refine_iterations)
        labels = refine_reference_labels(occupied, labels, motion, crops, n_bodies)
    return labels, motion, None


def _one_body(points, normals, labels, small, large, motion, surfaces, probe, reg, params, tol,
              own_u) -> tuple[bool, np.ndarray, np.ndarray]:
    """Whether one rigid pose per frame explains the surfaces of two bodies.

    The pose is registered to both bodies' surface voxels together, starting
    from the larger body's. Under it, hardly more of either body's surface may
    leave the subject's surface (inconsistency above the tolerance) than under
    the bodies' own poses: a region-wise test, since a part that turns about its
    own axis of symmetry shows only in its asymmetric minority of voxels.
    ``own_u`` is the inconsistency of every surface voxel under its own body's
    pose, kept up to date by the caller. Where the larger body's pose leaves
    more of the smaller one off than the merge allows, the smaller body's own
    poses may have been lost: it is measured against poses registered to it
    alone from the larger body's as well, whichever leave less of it off.

    Returns
    -------
    same : bool
    tested, carried : ndarray
        The smaller body's surface voxels tested and their inconsistency under
        the larger body's pose (what they get if the two join).
    """
    sel_s = np.flatnonzero(labels == small)
    sel_l = np.flatnonzero(labels == large)
    if sel_s.size == 0 or sel_l.size == 0:
        return True, np.zeros(0, np.intp), np.zeros(0)

    sel_s, sel_l = _thin(sel_s, reg.max_template_points), _thin(sel_l, reg.max_template_points)
    # Cheap first look: carried by the larger body's own pose, does the smaller
    # one stay on the surface about as well as by its own? If far worse, no
    # common pose will do (a shared pose only differs from the larger one's where
    # the larger body is itself ambiguous, i.e. symmetric, which this test
    # forgives since a symmetric surface stays on itself).
    by_l = inconsistency(points[sel_s], np.full(sel_s.size, large), motion, surfaces, probe, params.quantile)
    off_by_l = (by_l > tol).mean()
    own_s = (own_u[sel_s] > tol).mean()
    if off_by_l - own_s > 0.25:
        return False, sel_s, by_l
    if off_by_l > params.merge_extra:
        # The smaller body's own registration may have been lost, and a lost pose
        # explains its surface no better than any other: it is measured against
        # its best pose, its own or one registered alone from the larger body's.
        alone = _registered_distances(points[sel_s], normals[sel_s], motion, large, surfaces, probe, reg)
        own_s = min(own_s, float((np.quantile(alone, params.quantile, axis=0) > tol).mean()))
    # The larger body's own pose is itself one pose for both: it adds nothing
    # unexplained to the larger body, so if it adds little to the smaller one the
    # test is passed without registering (most candidates are slivers the
    # identification split off a body).
    if off_by_l - own_s <= params.merge_extra:
        return True, sel_s, by_l
    both = np.concatenate([sel_s, sel_l])
    joint = _registered_distances(points[both], normals[both], motion, large, surfaces, probe,
                                  replace(reg, iterations=params.merge_iterations))
    u_joint = np.quantile(joint, params.quantile, axis=0) > tol
    n_s = sel_s.size
    extra_s = u_joint[:n_s].mean() - own_s
    extra_l = u_joint[n_s:].mean() - (own_u[sel_l] > tol).mean()
    return bool(extra_s <= params.merge_extra and extra_l <= params.merge_extra), sel_s, by_l


def _registered_distances(points: np.ndarray, normals: np.ndarray, motion: BodyMotion, start: int,
                          surfaces: FrameSurfaces, probe: list[int], reg: RegistrationParameters) -> np.ndarray:
    """Distances [P, N] from ``points`` to each probe frame's surface under one
    pose registered to them there, from body ``start``'s pose."""
    tpl = Templates(points, normals, np.zeros(len(points), np.int64), 1)

    def one(t: int) -> np.ndarray:
        tree = surfaces.tree(t)
        r, tr, _ = register_frame(tpl, tree, motion.rotations[t, start][None], motion.translations[t, start][None],
                                  reg)
        return tree.query(points @ r[0].T + tr[0])[0]

    return np.stack(list(map(one, probe)))


def merge_and_prune(
    occupied: np.ndarray,
    surface: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    surfaces: FrameSurfaces,
    probe: list[int],
    reg: RegistrationParameters,
    params: RefineParameters,
    known: np.ndarray | None = None,
) -> tuple[np.ndarray, BodyMotion, np.ndarray]:
    """Join neighbouring bodies that move as one, and drop bodies too small to be
    parts, so that every body left moves against each of its neighbours.

    Two touching bodies are one when a single pose, registered to both of their
    surfaces, leaves hardly more of either unexplained (beyond the tolerance of
    `find_missed_bodies`) than their own poses do. Comparing the two
    bodies' own poses instead would keep apart two pieces of one cylinder whose
    registrations spun differently about its axis, which the voxels cannot tell
    apart; carrying one body by the other's pose alone would join a part that
    moves along its neighbour's surface.

    Parameters
    ----------
    occupied : ndarray [M, 3] int
        Reference voxels.
    surface : ndarray [M] bool
    normals : ndarray [S, 3]
        Normals of the surface voxels.
    labels : ndarray [M] int
    motion : BodyMotion
    surfaces : FrameSurfaces
        Surface voxels of every frame.
    probe : list of int
        Frames to test in.
    reg : RegistrationParameters
    params : RefineParameters
    known : ndarray [S], optional
        The surface voxels' `inconsistency` under ``labels`` and ``motion`` on
        ``probe``, if already measured (`refine_bodies` returns it).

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
    surf_points = points[surface]
    alive = np.ones(n, bool)
    into = np.arange(n)
    u = known.copy() if known is not None else inconsistency(surf_points, labels[surface], motion, surfaces,
                                                               probe, params.quantile)
    tol = max(params.noise_factor * float(np.median(u)), params.min_voxels)
    rejected: set[tuple[int, int]] = set()
    contact = contact_counts(occupied, labels, n)
    while alive.sum() > 1:
        sizes = np.bincount(labels, minlength=n)
        pairs = sorted(
            ((a, b) for a in range(n) for b in range(a + 1, n)
             if alive[a] and alive[b] and contact[a, b] > 0 and (a, b) not in rejected),
            key=lambda ab: min(sizes[ab[0]], sizes[ab[1]]),
        )
        merged = False
        for a, b in pairs:
            small, large = (a, b) if sizes[a] < sizes[b] else (b, a)
            same, tested, carried = _one_body(surf_points, normals, labels[surface], small, large, motion,
                                              surfaces, probe, reg, params, tol, u)
            if same:
                # The joined voxels now move with the larger body (the test
                # measured that for those it looked at; it is per voxel).
                moved = labels[surface] == small
                u[tested] = carried
                moved[tested] = False
                if moved.any():
                    u[moved] = inconsistency(surf_points[moved], np.full(int(moved.sum()), large), motion,
                                             surfaces, probe, params.quantile)
                labels = np.where(labels == small, large, labels)
                _join_contact(contact, small, large)
                into[into == small] = large
                alive[small] = False
                merged = True
                break
            rejected.add((a, b))
        if not merged:
            break
    # Bodies too small to be parts go to the neighbour they touch most.
    labels = _absorb_small(occupied, labels, alive, into, small_body_floor(len(labels), params))
    return _renumber(labels, motion, alive, into)


def small_body_floor(n_voxels: int, params: RefineParameters) -> int:
    """Fewest reference voxels a body may have: smaller ones are slivers, not parts."""
    return max(20, int(params.min_body * n_voxels))


def _absorb_small(occupied: np.ndarray, labels: np.ndarray, alive: np.ndarray, into: np.ndarray,
                  floor: int) -> np.ndarray:
    """Give every living body under ``floor`` voxels to the living neighbour it
    touches most (the largest body if it touches none), smallest first; updates
    ``alive`` and ``into`` in place and returns the new labels."""
    from .skeleton import contact_counts

    n = len(alive)
    sizes = np.bincount(labels, minlength=n)
    contact = contact_counts(occupied, labels, n)
    for b in np.argsort(sizes, kind="stable"):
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
        _join_contact(contact, b, target)
    return labels


def _join_contact(contact: np.ndarray, gone: int, into: int) -> None:
    """Update touching-pair counts (`contact_counts`) in place when body ``gone``
    joins body ``into``: its contacts become the other's, and the pairs between
    the two are inside one body now."""
    contact[into] += contact[gone]
    contact[:, into] += contact[:, gone]
    contact[gone] = 0
    contact[:, gone] = 0
    contact[into, into] = 0


def _renumber(labels, motion, alive, into):
    keep = np.flatnonzero(alive)
    mapping = np.full(len(alive), -1, dtype=np.int64)
    mapping[keep] = np.arange(keep.size)
    mapping = mapping[into]
    return (mapping[labels].astype(labels.dtype),
            BodyMotion(motion.rotations[:, keep], motion.translations[:, keep]), mapping)
