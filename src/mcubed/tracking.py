"""Fast bodies tracked down the skeleton, frame after frame.

Every frame's poses are first registered from the ellipsoid poses
(`mcubed.registration`). That holds while each body moves less than about its
own thickness between frames; a galloping horse's legs move several times
their thickness, their ellipsoids swap and flip, and ICP from there settles on
wrong poses (on the horse gallop, ICP started from the true poses stays near
them: the start is what fails, not the fit).

Once the skeleton is known, a fast body's pose can be searched where it must
be: hanging from its joint, which its parent (tracked first) carries. Frame
after frame, root to leaves, each fast body is registered with its joint
anchored to the parent's, from several starts: its own registered pose, the
previous frame's pose relative to its parent, that relative pose turned by
``turn`` degrees either way about each axis, and the relative pose's constant-
velocity prediction. The start whose result leaves the fewest template points
off the frame's surface wins; the turned starts are only tried for bodies that
the first three leave more than ``accept`` off the surface. A body that even
those leave off is lost: the previous frame's pose put it on the wrong side of
a turn too large to search around. It is searched again from the poses
relative to its parent at which the tracking fitted it before (those unlike
the others kept by half a ``turn``), since walks and gallops come back to
their poses: ``memory_starts`` of them, spread over those kept.

The fast bodies are fitted to what the others leave: a frame's surface voxels
within ``exclusive_radius`` voxels of the other bodies' reference voxels,
carried by their poses, are taken out of the target. A leg's template
otherwise settles as well on the torso's side or on the next leg, whose
surface is as near as its own; on the horse at 128³ this brought the mesh
error from 60.4 to 31.6 ‰ (radius 0.5: 54.8, 2: 42.9).

The joints the fast bodies hang from were solved from their registered poses,
which had lost them, and a tracking anchored at a joint keeps it where it is.
With ``free_joints``, where the tracking leaves more than ``refit_above`` of
the fast bodies' templates off the surface (`tracking_fit`), the pipeline
tracks them once more without the anchor, solves their joints from that
motion, and where one moved by more than ``joint_move`` voxels tracks them
again, anchored at the new joints, keeping whichever of the two anchored
trackings fits better. On the horse at 112³ and 128³ this gave 64.7 → 56.8 and
31.6 → 29.0 ‰ (one leg's joint moved 8.7 voxels); the CMU walk (0.03 off the
surface) and the quadruped's fast leg (0.01 to 0.02) are left as they were.

A body is fast when its centre moves, in a tenth of the frames or more, by more
than ``fast_step`` times its thickness (twice the middle standard deviation of
its template points): ICP's reach is about a body's thickness. The horse's
legs move 2.8 to 8 times theirs; of the built-in subjects at 64³ and 128³ on
seeds 0–2 only one quadruped leg (seed 1) does, and the rest are left
untouched, at no cost. On the
horse at 128³ it brought the mesh error from 100.5 to 68.0 ‰ when it was added
(one rigid motion of the whole mesh: 80.7 ‰; `benchmarks/bench_shared.py` gives
today's figure).

A body whose registration was lost is tracked too, however little its poses
move: once lost, registration follows wherever the lost poses lead, at its own
pace. It is lost when its registered poses leave more than ``lost_above`` of its
template off the surface in half of the frames or more (`lost_bodies`). On
the built-in human at 128³ (seed 0) no body is (at most 0.08 of a template
off in half of the frames); on the quadruped (seed 0) four are, at 0.11 to
0.30; on the horse at 96³ the body holding both hind legs is, at 0.35, as are
two fast legs. The pipeline searches for only the fast bodies from the turned
and remembered starts (``searched``): a slow body is found again from its
previous pose, and the searches nearly doubled the quadruped's tracking time.

A joint anchor holds a limb where its parent's pose carries the joint, and a
real joint need not stay put there: a horse's foreleg hangs from a shoulder
blade that glides on the trunk, and the galloping trunk flexes while its pose
is one rigid motion. On the horse at 128³ the best rigid poses of a leg's
vertices and of the trunk's disagree at any fixed joint by up to 5 to 16
voxels, and the anchored pose of the back left leg slid along the leg by up to
9 voxels, where its own best rigid pose leaves no template point off the
surface. ICP from the anchored pose does not find that: the leg's sides leave
a slide along it free, and its far end lies beyond the trimming distance. So
each fast body's tracked pose is searched once more without the anchor, from
starts slid along its long axis by ``slides`` spreads (standard deviations of
its template along that axis) either way, and the slides are chosen over the
sequence (`slide_tracked`). A body is only slid where the smallest slide is
at least the score's tolerance: shorter limbs' slides are within the score's
noise (on the solid CMU walk and the human's visual hull at 2 cm, whose fast
bodies are 2.5 to 4.6 voxels in spread, sliding them lost a key joint and
took one seed's joints over the acceleration bar). On the horse this brought
the mesh error from 27.8 to 25.7 ‰ at 128³ and from 25.9 to 25.2 ‰ at 112³
(at 96³ no leg is long enough).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .articulation import tree_levels
from .bodies import BodyMotion
from .labelling import ReferenceLabels, explained
from .neighbours import SurfaceTree
from .registration import (
    FrameSurfaces,
    RegistrationParameters,
    Templates,
    outlier_fraction,
    register_frame,
    rodrigues,
)
from .steady import steady_path


@dataclass(frozen=True)
class TrackingParameters:
    """Parameters of the tracking of fast bodies.

    Attributes
    ----------
    enabled : bool
    fast_step : float
        A body is fast when its 90th-percentile step per frame exceeds this
        multiple of its thickness.
    turn : float
        Degrees by which the perturbed starts turn the previous relative pose.
    anchor_weight : float
        Weight of the joint anchor, as a fraction of the body's surface points.
    iterations : int
        ICP iterations from each start.
    accept : float
        A body whose best fit from its own, the previous relative and the
        predicted pose leaves at most this fraction of its template off the
        surface is not searched further (the turned starts).
    exclusive_radius : float
        Voxels: a frame's surface points within this distance of the other
        bodies' reference voxels, carried by their poses, are left out of the
        fast bodies' target (0 keeps every point).
    free_joints : bool
        Solve the fast bodies' joints again from a tracking without the joint
        anchor, track again from those joints, and keep that when it fits
        better (`mcubed.pipeline._track_fast`).
    refit_above : float
        The joints are only solved again where the tracking leaves more than
        this fraction of the fast bodies' templates off the surface
        (`tracking_fit`: the built-in quadruped's one fast leg 0.01 to 0.02,
        the CMU walk 0.03, the horse 0.26 to 0.30).
    joint_move : float
        Voxels: the tracking from the joints solved again is only tried when
        one of them moved farther than this (less is within the joints' noise).
    memory_starts : int
        Starts from the poses a lost body fitted at before (0: none).
    lost_above : float
        Bodies whose registered poses leave more than this fraction of their
        template off the surface in half of the frames or more are lost, and
        tracked however slowly they seem to move (`lost_bodies`; 1: none).
    slides : tuple of float
        Distances, in standard deviations of a tracked body's template along
        its long axis, by which its tracked pose is slid both ways along that
        axis to start a search without the joint anchor (`slide_tracked`;
        empty: none).
    slide_iterations : int
        ICP iterations from each slid start.
    slide_steadiness : float
        Cost of a change in a body's slide from one frame to the next, per
        spread, against the fraction of its template off the surface: the
        slides are chosen over the whole sequence (`mcubed.steady`), so that a
        limb does not jitter along its axis where its fit hardly tells.
    """

    enabled: bool = True
    fast_step: float = 2.0
    turn: float = 25.0
    anchor_weight: float = 0.2
    iterations: int = 4
    accept: float = 0.05
    exclusive_radius: float = 1.0
    free_joints: bool = True
    refit_above: float = 0.1
    joint_move: float = 1.5
    memory_starts: int = 4
    lost_above: float = 0.1
    slides: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
    slide_iterations: int = 4
    slide_steadiness: float = 0.1


def fast_bodies(templates: Templates, motion: BodyMotion, params: TrackingParameters) -> np.ndarray:
    """Mask [B] of the bodies that move more than ``fast_step`` of their thickness
    per frame in at least a tenth of the frames."""
    fast = np.zeros(templates.n_bodies, bool)
    if motion.n_frames < 3:
        return fast
    for b in range(templates.n_bodies):
        pts = templates.points[templates.body == b]
        if len(pts) < 4:
            continue
        thickness = 2.0 * np.sqrt(max(float(np.linalg.eigvalsh(np.cov(pts.T))[1]), 1e-12))
        centre = np.einsum("tij,j->ti", motion.rotations[:, b], pts.mean(axis=0)) + motion.translations[:, b]
        step = np.linalg.norm(np.diff(centre, axis=0), axis=1)
        fast[b] = np.quantile(step, 0.9) > params.fast_step * thickness
    return fast


def lost_bodies(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion, tol: float,
                params: TrackingParameters) -> np.ndarray:
    """Mask [B] of the bodies whose poses leave more than ``lost_above`` of their
    template farther than ``tol`` voxels from the frame's surface
    (`outlier_fraction`) in at least half of the frames."""
    frames = [t for t in range(motion.n_frames) if len(surfaces.points[t])]
    if params.lost_above >= 1.0 or not frames:
        return np.zeros(templates.n_bodies, bool)
    off = np.stack([outlier_fraction(templates, surfaces.tree(t), motion.rotations[t], motion.translations[t], tol)
                    for t in frames])
    return np.median(off, axis=0) > params.lost_above


def _best_start(templates: Templates, tree, starts: list[np.ndarray], joints: np.ndarray, targets: np.ndarray,
                icp: RegistrationParameters, params: TrackingParameters, tol: float):
    """Anchored ICP from each start rotation; per body, the result that leaves the
    fewest template points off the surface, the earliest start on a tie
    (rotations, translations, scores)."""
    # All starts in one batch of copies of the bodies: a body's ICP does not
    # depend on what it is batched with, and one call for the lot costs the
    # tracking a third to a sixth of the calls.
    k, n = len(starts), templates.n_bodies
    r0 = np.concatenate(starts)
    joint, target = np.tile(joints, (k, 1)), np.tile(targets, (k, 1))
    copies = templates.repeat(k)
    t0 = target - np.einsum("bij,bj->bi", r0, joint)
    r, tr, _ = register_frame(copies, tree, r0, t0, icp, anchors=(joint, target),
                              anchor_weight=params.anchor_weight)
    score = outlier_fraction(copies, tree, r, tr, tol).reshape(k, n)
    pick = np.argmin(score, axis=0) * n + np.arange(n)
    return r[pick], tr[pick], score.reshape(-1)[pick]


def _remembered(memory: dict[int, list[np.ndarray]], bodies: np.ndarray, parent_rot: np.ndarray,
                count: int) -> list[np.ndarray]:
    """Start rotations [n, 3, 3] from the bodies' remembered poses relative to
    their parents, at most ``count``, spread evenly over those each has, under
    the parents' rotations ``parent_rot`` [n, 3, 3]."""
    kept = [memory[int(b)] for b in bodies]
    n = min(count, max(len(k) for k in kept))
    picks = [[k[int(round(i * (len(k) - 1) / max(n - 1, 1)))] for k in kept] for i in range(n)]
    return [np.einsum("bij,bjk->bik", parent_rot, np.stack(p)) for p in picks]


def _search_lost(sub: Templates, tree, lost: np.ndarray, starts: list[np.ndarray], joints: np.ndarray,
                 targets: np.ndarray, icp: RegistrationParameters, params: TrackingParameters, tol: float,
                 best_r: np.ndarray, best_t: np.ndarray, best: np.ndarray) -> None:
    """`_best_start` of the ``lost`` bodies of ``sub`` from more ``starts``;
    where it fits better, the poses and scores are replaced in place."""
    r, tr, score = _best_start(sub.take(lost), tree, starts, joints[lost], targets[lost], icp, params, tol)
    better = score < best[lost]
    pick = lost[better]
    best_r[pick], best_t[pick], best[pick] = r[better], tr[better], score[better]


def _target_tree(surfaces: FrameSurfaces, t: int, reference_labels: ReferenceLabels | None,
                 rotations: np.ndarray, translations: np.ndarray, slow: np.ndarray, radius: float) -> SurfaceTree:
    """Frame ``t``'s surface that the fast bodies are fitted to: all of it, or,
    with reference labels, what the ``slow`` bodies (at these poses) leave."""
    tree = surfaces.tree(t)
    if reference_labels is None or radius <= 0:
        return tree
    # A leg's template otherwise settles on the torso or on the next leg, whose
    # surface is as close as its own.
    pts = surfaces.points[t].astype(float)
    free = ~explained(pts, reference_labels, rotations, translations, slow, radius)
    return SurfaceTree(pts[free]) if free.any() else tree


class TargetTrees:
    """The fast bodies' target per frame (`_target_tree`), kept while the slow
    bodies' poses stay what they were: the pipeline tracks the fast bodies and
    scores the trackings several times from the same registered poses
    (`mcubed.pipeline._track_fast`), and each frame's target is built once."""

    def __init__(self):
        self._kept: dict[int, tuple] = {}

    def get(self, surfaces: FrameSurfaces, t: int, reference_labels: ReferenceLabels | None,
            rotations: np.ndarray, translations: np.ndarray, slow: np.ndarray, radius: float) -> SurfaceTree:
        kept = self._kept.get(t)
        if kept is not None:
            labels, r, tr, was_slow, was_radius, tree = kept
            if (labels is reference_labels and was_radius == radius and np.array_equal(was_slow, slow)
                    and np.array_equal(r, rotations[slow]) and np.array_equal(tr, translations[slow])):
                return tree
        tree = _target_tree(surfaces, t, reference_labels, rotations, translations, slow, radius)
        self._kept[t] = (reference_labels, rotations[slow].copy(), translations[slow].copy(), slow.copy(), radius,
                         tree)
        return tree


def tracking_fit(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion, tracked: np.ndarray,
                 reg: RegistrationParameters, params: TrackingParameters,
                 reference_labels: ReferenceLabels | None = None, targets: TargetTrees | None = None) -> float:
    """How well the tracked bodies' poses fit: the fraction of their template points
    off the surface they are tracked on, averaged over bodies and frames (the
    tracking's own score, `track_fast_bodies`).

    Parameters
    ----------
    templates : Templates
    surfaces : FrameSurfaces
    motion : BodyMotion
    tracked : ndarray [B] bool
        The bodies to score (the others are the slow ones, whose surface is
        taken out with ``reference_labels``).
    reg : RegistrationParameters
    params : TrackingParameters
    reference_labels : ReferenceLabels, optional
    targets : TargetTrees, optional
        Targets already built from these slow bodies' poses, and where to keep
        those built here.

    Returns
    -------
    float
        0 when no body is tracked or no frame has voxels.
    """
    ids = np.flatnonzero(tracked)
    if not ids.size:
        return 0.0
    slow = np.flatnonzero(~tracked)
    sub = templates.take(ids)
    targets = targets or TargetTrees()
    scores = [outlier_fraction(sub, targets.get(surfaces, t, reference_labels, motion.rotations[t],
                                                motion.translations[t], slow, params.exclusive_radius),
                               motion.rotations[t, ids], motion.translations[t, ids], reg.min_trim_voxels)
              for t in range(motion.n_frames) if len(surfaces.points[t])]
    return float(np.mean(scores)) if scores else 0.0


def track_fast_bodies(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion,
                      parents: np.ndarray, joints: np.ndarray, reg: RegistrationParameters,
                      params: TrackingParameters, reference: int = 0,
                      tracked: np.ndarray | None = None,
                      reference_labels: ReferenceLabels | None = None,
                      targets: TargetTrees | None = None,
                      searched: np.ndarray | None = None) -> BodyMotion:
    """Poses of the fast (or lost) bodies tracked down the skeleton (see the module notes).

    Parameters
    ----------
    templates : Templates
    surfaces : FrameSurfaces
    motion : BodyMotion
        Registered poses (the reference frame's are the identity).
    parents : ndarray [B] int
    joints : ndarray [B, 3]
        Reference-frame joint by which each body hangs from its parent.
    reg : RegistrationParameters
    params : TrackingParameters
    tracked : ndarray [B] bool, optional
        The bodies to track (default `fast_bodies` of these templates and
        poses); roots are never tracked.
    reference_labels : ReferenceLabels, optional
        The reference frame's labelled voxels; with them, the surface the other
        bodies explain is taken out of the fast bodies' target.
    targets : TargetTrees, optional
        Targets already built from these slow bodies' poses, and where to keep
        those built here.
    searched : ndarray [B] bool, optional
        The bodies searched for from turned and remembered poses when the
        first starts leave them off the surface (default: every tracked body).

    Returns
    -------
    BodyMotion
        The same object when no body is tracked.
    """
    if not params.enabled:
        return motion
    if tracked is None:
        tracked = fast_bodies(templates, motion, params)
    tracked = tracked & (parents >= 0)
    if not tracked.any():
        return motion
    searched = tracked if searched is None else searched & tracked
    rot = motion.rotations.copy()
    trans = motion.translations.copy()
    slow = np.flatnonzero(~tracked)
    targets = targets or TargetTrees()
    turns = [rodrigues(np.radians(params.turn) * sign * np.eye(3)[axis])
             for axis in range(3) for sign in (1.0, -1.0)]
    icp = replace(reg, iterations=params.iterations)
    levels = tree_levels(parents)
    t_count = rot.shape[0]
    order = [t for t in range(reference + 1, t_count)] + [t for t in range(reference - 1, -1, -1)]
    # Poses relative to the parent at which each fast body fitted (module notes).
    memory: dict[int, list[np.ndarray]] = {int(b): [] for b in np.flatnonzero(tracked)}
    spacing = 1.0 + 2.0 * np.cos(np.radians(params.turn / 2))  # trace of a turn by half the search's turn
    for t in order:
        prev = t - 1 if t > reference else t + 1
        before = prev - 1 if t > reference else prev + 1
        if len(surfaces.points[t]) == 0:
            continue
        tree = targets.get(surfaces, t, reference_labels, rot[t], trans[t], slow, params.exclusive_radius)
        for level in levels:
            ids = level[tracked[level]]
            if not ids.size:
                continue
            sub = templates.take(ids)
            par = parents[ids]
            j = joints[ids]
            target = np.einsum("bij,bj->bi", rot[t, par], j) + trans[t, par]
            rel_prev = np.einsum("bji,bjk->bik", rot[prev, par], rot[prev, ids])  # R_p^T R_c
            base = np.einsum("bij,bjk->bik", rot[t, par], rel_prev)
            starts = [rot[t, ids], base]
            if 0 <= before < t_count and before != prev:
                rel_before = np.einsum("bji,bjk->bik", rot[before, par], rot[before, ids])
                step = np.einsum("bij,bkj->bik", rel_prev, rel_before)
                starts.append(np.einsum("bij,bjk,bkl->bil", rot[t, par], step, rel_prev))
            best_r, best_t, best = _best_start(sub, tree, starts, j, target, icp, params, reg.min_trim_voxels)
            # Bodies that none of those fits: search around the previous relative
            # pose, then, for those still lost, from the poses they fitted at before.
            found = (best_r, best_t, best)
            lost = np.flatnonzero((best > params.accept) & searched[ids])
            if lost.size:
                _search_lost(sub, tree, lost, [base[lost] @ q for q in turns], j, target, icp, params,
                             reg.min_trim_voxels, *found)
            lost = np.array([i for i in np.flatnonzero((best > params.accept) & searched[ids]) if memory[int(ids[i])]],
                            np.intp)
            if lost.size and params.memory_starts > 0:
                _search_lost(sub, tree, lost, _remembered(memory, ids[lost], rot[t, par[lost]], params.memory_starts),
                             j, target, icp, params, reg.min_trim_voxels, *found)
            rot[t, ids], trans[t, ids] = best_r, best_t
            for i in np.flatnonzero(best <= params.accept):
                rel = rot[t, par[i]].T @ best_r[i]
                kept = memory[int(ids[i])]
                # Only poses unlike those kept: a gait's poses, once each.
                if all(np.trace(q.T @ rel) < spacing for q in kept):
                    kept.append(rel)
    return BodyMotion(rot, trans)


def slide_tracked(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion, tracked: np.ndarray,
                  reg: RegistrationParameters, params: TrackingParameters,
                  reference_labels: ReferenceLabels | None = None,
                  targets: TargetTrees | None = None, searched: np.ndarray | None = None) -> BodyMotion:
    """The tracked bodies' poses searched once more without the joint anchor,
    from starts slid along each body's long axis (see the module notes).

    Parameters
    ----------
    templates, surfaces : Templates, FrameSurfaces
    motion : BodyMotion
        The tracking's poses.
    tracked : ndarray [B] bool
        The tracked bodies (the others are the slow ones, whose surface is
        taken out of the target with ``reference_labels``).
    reg : RegistrationParameters
    params : TrackingParameters
        ``slides``, ``slide_iterations`` and ``slide_steadiness``;
        ``exclusive_radius`` for the target.
    reference_labels : ReferenceLabels, optional
    targets : TargetTrees, optional
        Targets already built from these slow bodies' poses.
    searched : ndarray [B] bool, optional
        The tracked bodies to search (default: all of them).

    Returns
    -------
    BodyMotion
        Per body and frame, the tracked pose or one of the slid starts'
        results: over the sequence, the fewest template points off the target
        plus ``slide_steadiness`` per spread of change in the slide between
        frames, the tracked pose on a tie. The same object when no body is
        long enough to slide.
    """
    ids = np.flatnonzero(tracked if searched is None else tracked & searched)
    if not params.slides or not ids.size:
        return motion
    axis = np.zeros((len(ids), 3))
    spread = np.zeros(len(ids))
    for i, b in enumerate(ids):
        pts = templates.points[templates.body == b]
        if len(pts) >= 4:
            w, e = np.linalg.eigh(np.cov(pts.T))
            axis[i], spread[i] = e[:, -1], np.sqrt(max(float(w[-1]), 0.0))
    # A slide finer than the score's tolerance cannot be told from none.
    long = min(params.slides) * spread >= reg.min_trim_voxels
    ids, axis, spread = ids[long], axis[long], spread[long]
    if not ids.size:
        return motion
    sub = templates.take(ids)
    steps = np.concatenate([[0.0], np.ravel([(s, -s) for s in params.slides])])
    k, n, frames = len(steps), len(ids), motion.n_frames
    copies = sub.repeat(k)  # every start of every body in one batch, as in `_best_start`
    icp = replace(reg, iterations=params.slide_iterations)
    slow = np.flatnonzero(~tracked)
    targets = targets or TargetTrees()
    centre = np.array([sub.points[sub.body == i].mean(axis=0) for i in range(n)])
    # Per frame, choice 0 is the tracked pose and 1..k the slid starts' results.
    cand_r = np.repeat(motion.rotations[:, None, ids], k + 1, axis=1)  # [T, k+1, n, 3, 3]
    cand_t = np.repeat(motion.translations[:, None, ids], k + 1, axis=1)
    cost = np.full((frames, k + 1, n), np.inf)
    cost[:, 0] = 0.0
    offset = np.zeros((frames, k + 1, n))  # along the axis from the tracked pose, in spreads
    for t in range(frames):
        if len(surfaces.points[t]) == 0:
            continue
        tree = targets.get(surfaces, t, reference_labels, motion.rotations[t], motion.translations[t], slow,
                           params.exclusive_radius)
        r0, t0 = motion.rotations[t, ids], motion.translations[t, ids]
        unit = np.einsum("bij,bj->bi", r0, axis)
        starts_t = (t0[None] + steps[:, None, None] * (unit * spread[:, None])[None]).reshape(k * n, 3)
        r, tr, _ = register_frame(copies, tree, np.tile(r0, (k, 1, 1)), starts_t, icp)
        cand_r[t, 1:], cand_t[t, 1:] = r.reshape(k, n, 3, 3), tr.reshape(k, n, 3)
        cost[t, 0] = outlier_fraction(sub, tree, r0, t0, reg.min_trim_voxels)
        cost[t, 1:] = outlier_fraction(copies, tree, r, tr, reg.min_trim_voxels).reshape(k, n)
        moved = np.einsum("cbij,bj->cbi", cand_r[t], centre) + cand_t[t]
        offset[t] = np.einsum("cbi,bi->cb", moved - moved[:1], unit) / np.maximum(spread, 1e-9)
    pick = steady_path(cost, offset, params.slide_steadiness)
    rows = np.arange(n)
    rot, trans = motion.rotations.copy(), motion.translations.copy()
    rot[:, ids] = cand_r[np.arange(frames)[:, None], pick, rows]
    trans[:, ids] = cand_t[np.arange(frames)[:, None], pick, rows]
    return BodyMotion(rot, trans)
