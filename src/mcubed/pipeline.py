"""The M³ pipeline, steps 1–4, from a volume sequence to bodies, skeleton and motion.

Data flow::

    VolumeSequence ──denoise (specks)──surface──▶ per-frame voxel samples (kept
        for the whole run; empty frames are set aside and bridged at the end)
        ──fitting (frame 1)──▶ ellipsoids ──matching (frames 2…T)──▶ Paths
        ──identification──▶ bodies        (iterated on each remainder, see below)
        ──registration, refinement (`register_bodies`)──▶ labelled reference
        voxels, BodyMotion ──skeleton, tracking, articulation (`articulate`)──▶
        Skeleton, joint positions
        ──labelling──▶ a body for every occupied voxel

Iterative variant (default, as in M³): after a pass of steps 1–3, the largest body
is kept, its voxels are removed from every frame, and steps 1–3 are repeated on
each isolated remainder (the ellipsoids of the pass that touch each other without
the removed body), recursively, until a pass finds a single body. Each remainder
gets its own thresholds from its own extent and statistics, so small parts are
resolved as finely as the whole subject.

Only a weighted sample of each frame's voxels is kept between stages (all surface
voxels plus the interior pooled in blocks, see `FrameVoxels.sample`); the volumes are
read a second time at the end to label every occupied voxel, so memory stays
bounded by the samples, not the volumes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from threadpoolctl import threadpool_limits

from .articulation import ArticulationParameters, register_articulated
from .bodies import BodyMotion, body_motion
from .bridging import (
    FrameSubset,
    expand_motion,
    expand_offsets,
    expand_positions,
    held_frames,
    missing_frames,
)
from .denoise import CleanVolumes
from .ellipsoid import EllipsoidSet
from .errors import InputError, ParameterError
from .fitting import FitParameters, Thresholds, adjacency, merge_stage, split_stage
from .identification import (
    GROUPINGS,
    IDENTIFICATION_CURVES,
    IdentifyParameters,
    identify_bodies,
)
from .labelling import (
    ReferenceLabels,
    label_frame,
    nearest_labels,
    refine_reference_labels,
)
from .matching import (
    MATCH_DISTANCES,
    MATCHING_METHODS,
    MatchParameters,
    Paths,
    match_frame_paper,
    predict,
    track_frame,
)
from .naming import body_names
from .parallel import DaskEngine, Processes, Threads, map_ordered, stage_task, worker_count
from .progress import progress
from .refinement import RefineParameters, merge_and_prune, refine_bodies
from .registration import (
    FrameSurfaces,
    RegistrationParameters,
    Templates,
    register_sequence,
)
from .reliability import pose_reliability
from .resolution import WorkingVolumes, working_volumes
from .skeleton import (
    JOINT_METHODS,
    Skeleton,
    build_skeleton,
    forward_joint_positions,
    paper_joints,
)
from .smoothing import smooth_motion
from .spins import SpinParameters, steady_spins
from .surface import frame_voxels, occupancy_crop, occupied_voxels
from .tracking import (
    TargetTrees,
    TrackingParameters,
    fast_bodies,
    lost_bodies,
    slide_tracked,
    track_fast_bodies,
    tracking_fit,
)
from .volumes import Grid, VolumeSequence

#: What runs the per-frame stages (`mcubed.parallel`).
Engine = Threads | Processes | DaskEngine


@dataclass(frozen=True)
class Parameters:
    """Every parameter of the pipeline; the defaults hold across subjects and scales.

    Attributes
    ----------
    fit : FitParameters
    match : MatchParameters
    identify : IdentifyParameters
    registration : RegistrationParameters
    refine : RefineParameters
        The search for bodies identification missed (`mcubed.refinement`).
    tracking : TrackingParameters
        Fast bodies tracked down the skeleton (`mcubed.tracking`).
    articulation : ArticulationParameters
        Poses registered again with the joints held together
        (`mcubed.articulation`; not with ``joints="paper"``).
    spins : SpinParameters
        The bodies' turns about their own bones, where the voxels do not show
        them, held steady (`mcubed.spins`; not with ``joints="paper"``).
    joints : str
        ``"motion"`` (default) or ``"paper"`` (see `mcubed.skeleton`).
    smoothing : bool
        Smooth the body poses over time, with the strength chosen by
        cross-validation (`mcubed.smoothing`).
    iterative : bool
        Repeat steps 1–3 on each remainder after removing the largest body.
    max_depth : int
        Deepest level of that repetition.
    revisit_largest : bool
        Repeat steps 1–3 on the largest body too (the paper only repeats them on
        the remainders).
    workers : int or None
        Workers for the per-frame stages (None: all cores; `mcubed.parallel.Threads`,
        which runs them on forked processes, the calling one among them);
        results do not depend on it.
    max_extent : int or None
        Subjects larger than this many voxels are analysed on coarser blocks
        (`mcubed.resolution`); None analyses every input at its own resolution.
    min_part_voxels : float
        Remainders smaller than this fraction of the subject's voxels are kept as
        one body (too few voxels to split meaningfully).
    speck_fraction : float
        The analysis ignores groups of occupied voxels smaller than this
        fraction of the frame's occupied voxels (specks of noise,
        `mcubed.denoise`); 0 analyses the frames as they are. Every input
        voxel is labelled either way.
    """

    fit: FitParameters = field(default_factory=FitParameters)
    match: MatchParameters = field(default_factory=MatchParameters)
    identify: IdentifyParameters = field(default_factory=IdentifyParameters)
    registration: RegistrationParameters = field(default_factory=RegistrationParameters)
    refine: RefineParameters = field(default_factory=RefineParameters)
    tracking: TrackingParameters = field(default_factory=TrackingParameters)
    articulation: ArticulationParameters = field(default_factory=ArticulationParameters)
    spins: SpinParameters = field(default_factory=SpinParameters)
    joints: str = "motion"
    smoothing: bool = True
    iterative: bool = True
    max_depth: int = 4
    min_part_voxels: float = 0.004
    speck_fraction: float = 0.001
    revisit_largest: bool = False
    workers: int | None = None
    max_extent: int | None = 140

    def validate(self) -> None:
        if self.match.method not in MATCHING_METHODS:
            raise ParameterError(f"matching must be one of {', '.join(MATCHING_METHODS)}")
        if self.match.distance not in MATCH_DISTANCES:
            raise ParameterError(f"match distance must be one of {', '.join(MATCH_DISTANCES)}")
        if self.identify.grouping not in GROUPINGS:
            raise ParameterError(f"identification grouping must be one of {', '.join(GROUPINGS)}")
        if self.identify.curve not in IDENTIFICATION_CURVES:
            raise ParameterError(f"identification curve must be one of {', '.join(IDENTIFICATION_CURVES)}")
        if self.joints not in JOINT_METHODS:
            raise ParameterError(f"joints must be one of {', '.join(JOINT_METHODS)}")
        if not 0 < self.fit.split_fraction < 1:
            raise ParameterError("split fraction must be between 0 and 1")
        if self.fit.max_levels < 0 or self.max_depth < 0:
            raise ParameterError("levels and depth must be non-negative")
        if not 0 <= self.speck_fraction < 1:
            raise ParameterError("speck fraction must be at least 0 and below 1")
        if any(s <= 0 for s in self.tracking.slides) or self.tracking.slide_steadiness < 0:
            raise ParameterError("tracking slides must be positive and their steadiness non-negative")
        if self.spins.turns < 1 or self.spins.margin < 0 or self.spins.steadiness < 0:
            raise ParameterError("spin turns must be at least 1, their margin and steadiness non-negative")


@dataclass
class Samples:
    """Per-frame weighted voxel samples of (part of) a sequence."""

    points: list[np.ndarray]  # [S_t, 3] float voxel coordinates
    surface: list[np.ndarray]  # [S_t] bool
    weights: list[np.ndarray]  # [S_t] float

    @property
    def n_frames(self) -> int:
        return len(self.points)

    def subset(self, masks: list[np.ndarray]) -> "Samples":
        return Samples([p[m] for p, m in zip(self.points, masks)],
                       [s[m] for s, m in zip(self.surface, masks)],
                       [w[m] for w, m in zip(self.weights, masks)])


@dataclass
class PassResult:
    """Steps 1–3 on one (part of the) sequence.

    Attributes
    ----------
    depth : int
        0 for the whole subject, 1 for the remainders after removing its largest
        body, and so on.
    paths : Paths
    labels : list of ndarray
        Ellipsoid of each sample point of the pass, per frame.
    body_of_path : ndarray [N]
    thresholds : Thresholds
    t_sp : float
    integrals : ndarray [N, N]
    """

    depth: int
    paths: Paths
    labels: list[np.ndarray]
    body_of_path: np.ndarray
    thresholds: Thresholds
    t_sp: float
    integrals: np.ndarray


@dataclass
class Result:
    """Everything the pipeline found.

    Attributes
    ----------
    grid : Grid
        The input's grid.
    working_grid : Grid
        The grid the analysis ran on (see `mcubed.resolution`); voxel-unit
        quantities (paths, motion, skeleton) are in its voxels.
    n_frames : int
    passes : list of PassResult
        Steps 1–3 of every pass, the whole subject first.
    paths : Paths
        The ellipsoids that define the final bodies (from the pass that found each).
    body_of_path : ndarray [N]
    motion : BodyMotion
        Poses that move the skeleton (voxel units): the registered poses,
        smoothed over time unless ``parameters.smoothing`` is off.
    skeleton : Skeleton
        Bodies in tree order: body 0 is the root and parents precede children.
    joint_positions : ndarray [T, B, 3]
        World positions of the joints (joint b is where body b hangs from its parent).
    body_transforms : ndarray [T, B, 4, 4]
        World poses as registered to each frame's voxels: a point x0 of body b
        in frame 0 is at ``M[t,b] @ inv(M[0,b]) @ x0``.
    voxel_labels : ndarray [Σ M_t] int16
    voxel_label_offsets : ndarray [T + 1] int64
    body_names, joint_names : list of str
    timings : dict of str to float
        Seconds per stage.
    parameters : Parameters
    missing_frames : list of int
        Frames without any occupied voxel: the analysis ran without them; they
        have no voxel labels, their poses and joints are bridged from the
        neighbouring frames and the ellipsoids hold still over them, with no
        voxels (`mcubed.bridging`).
    """

    grid: Grid
    working_grid: Grid
    n_frames: int
    passes: list[PassResult]
    paths: Paths
    body_of_path: np.ndarray
    motion: BodyMotion
    skeleton: Skeleton
    joint_positions: np.ndarray
    body_transforms: np.ndarray
    voxel_labels: np.ndarray
    voxel_label_offsets: np.ndarray
    body_names: list[str]
    joint_names: list[str]
    timings: dict[str, float]
    parameters: Parameters
    missing_frames: list[int] = field(default_factory=list)

    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    @property
    def joint_parents(self) -> np.ndarray:
        return self.skeleton.parents


class _Timer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, stage: str, start: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - start
        return now


@stage_task("surface")
def _sample_frame(t: int, volumes):
    """Task of the surface stage: frame ``t``'s weighted sample (and, for the
    reference frame, its surface normals)."""
    fv = frame_voxels(volumes.frame(t))
    if fv.n_occupied == 0 and t == 0:
        raise InputError(volumes.frame_source(t), f"frame {t} is empty (no occupied voxel)")
    return fv.sample(), fv.n_occupied, fv.surface_normals() if t == 0 else None


def sample_sequence(volumes: VolumeSequence, timer: _Timer, show: bool, engine: Engine):
    """Read every frame once and keep its weighted voxel sample.

    Returns
    -------
    samples : Samples
    n_occupied : list of int
        Occupied voxels per frame.
    normals0 : ndarray [S, 3]
        Outward normals of the first frame's surface voxels (for the templates).
    """
    pts, surf, wts, n_occ = [], [], [], []
    start = time.perf_counter()
    frames = range(volumes.n_frames)
    done = engine.map(_sample_frame, frames, gil_bound=True, volumes=volumes)
    for t, (s, n, normals) in zip(frames, progress(done, "surface", show, len(frames))):
        pts.append(s.points)
        surf.append(s.surface)
        wts.append(s.weights)
        n_occ.append(n)
        if t == 0:
            normals0 = normals
    timer.add("surface", start)
    return Samples(pts, surf, wts), n_occ, normals0


def run_passes(groups: list[Samples], params: Parameters, timer: _Timer, depth: int,
               show: bool) -> list[PassResult]:
    """Steps 1–3 on several independent sets of per-frame samples (the remainders
    of one level of the iterative variant).

    Each set gets its own thresholds, split, merge and identification; their
    ellipsoids are tracked together, each set's voxels only among its own
    ellipsoids, which gives the same paths as tracking them one by one at a
    fraction of the per-frame overhead.
    """
    fit, match = params.fit, params.match
    start = time.perf_counter()
    first = []
    for g in groups:
        p0, s0, w0 = g.points[0], g.surface[0], g.weights[0]
        th = Thresholds.from_subject(p0, s0, fit)
        lab0, ell0 = split_stage(p0, s0, th.t_split, fit, weights=w0)
        start = timer.add("split", start)
        lab0, ell0 = merge_stage(p0, s0, lab0, th.t_merge, fit, weights=w0)
        start = timer.add("merge", start)
        first.append((th, lab0.astype(np.int16), ell0))
    label = "matching" if depth == 0 else f"matching (parts, level {depth})"
    results = []
    if match.method == "paper":
        for g, (th, lab0, ell0) in zip(groups, first):
            results.append(_match_paper(g, th, lab0, ell0, params, label, show and depth == 0))
    else:
        results = _track_together(groups, first, params, label, show and depth == 0)
    start = timer.add("matching", start)
    out = []
    for (th, _, _), (paths, labels) in zip(first, results):
        ident = identify_bodies(paths.centers, paths.counts[0], params.identify)
        out.append(PassResult(depth=depth, paths=paths, labels=labels, body_of_path=ident.body_of_path,
                              thresholds=th, t_sp=ident.t_sp, integrals=ident.integrals))
    timer.add("identification", start)
    return out


def _match_paper(g: Samples, th: Thresholds, lab0, ell0, params: Parameters, label: str, show: bool):
    """The paper's per-frame split and matching with repairs, for one set."""
    frames, labels = [ell0], [lab0]
    n_t = g.n_frames
    splits = np.zeros(n_t, int)
    merges = np.zeros(n_t, int)
    raw = np.full(n_t, len(ell0))
    for t in progress(range(1, n_t), label, show):
        if len(g.points[t]) == 0:
            frames.append(frames[-1])
            labels.append(np.zeros(0, np.int16))
            continue
        lab, ell, raw[t], splits[t], merges[t] = match_frame_paper(
            g.points[t], g.surface[t], frames[-1], th.t_split, params.fit, params.match, weights=g.weights[t],
            before=frames[-2] if len(frames) > 1 else None)
        frames.append(ell)
        labels.append(lab.astype(np.int16))
    return Paths.stack(frames, splits, merges, raw), labels


def _track_together(groups: list[Samples], first, params: Parameters, label: str, show: bool):
    """Track every set's first-frame ellipsoids through the sequence at once."""
    fit, match = params.fit, params.match
    sizes = [len(e) for _, _, e in first]
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    ell_group = np.repeat(np.arange(len(groups)), sizes)
    ell = EllipsoidSet.concatenate([e for _, _, e in first])
    radii = ell.radii
    frames = [ell]
    per_group_labels: list[list[np.ndarray]] = [[lab0] for _, lab0, _ in first]
    n_t = groups[0].n_frames
    for t in progress(range(1, n_t), label, show):
        pts = np.concatenate([g.points[t] for g in groups])
        surf = np.concatenate([g.surface[t] for g in groups])
        wts = np.concatenate([g.weights[t] for g in groups])
        counts = [len(g.points[t]) for g in groups]
        point_group = np.repeat(np.arange(len(groups)), counts)
        if len(pts) == 0:
            frames.append(frames[-1])
            for lst in per_group_labels:
                lst.append(np.zeros(0, np.int16))
            continue
        pred = predict(frames[-1], frames[-2] if t > 1 else None, match.velocity_damping)
        lab, new = track_frame(pts, surf, pred, fit, match, radii=radii, weights=wts,
                               point_group=point_group, ell_group=ell_group)
        frames.append(new)
        bounds = np.concatenate([[0], np.cumsum(counts)])
        for i, lst in enumerate(per_group_labels):
            # Ellipsoid indices fit int16; per-frame labels of every pass are kept.
            lst.append((lab[bounds[i] : bounds[i + 1]] - offsets[i]).astype(np.int16))
    paths = Paths.stack(frames)
    out = []
    for i in range(len(groups)):
        cols = slice(offsets[i], offsets[i + 1])
        out.append((Paths(paths.centers[:, cols], paths.axes[:, cols], paths.radii[:, cols],
                          paths.counts[:, cols], paths.errors[:, cols],
                          np.zeros(n_t, int), np.zeros(n_t, int), np.full(n_t, sizes[i])),
                    per_group_labels[i]))
    return out


@dataclass
class _Body:
    """A final body: the pass that found it and its ellipsoids there."""

    pass_index: int
    paths: np.ndarray
    mask0: np.ndarray  # which of the first frame's samples it holds


def discover_bodies(samples: Samples, params: Parameters, timer: _Timer, show: bool):
    """Steps 1–3 with the iterative variant, level by level; returns the passes
    (the whole subject first) and the final bodies."""
    passes: list[PassResult] = []
    bodies: list[_Body] = []
    total = float(samples.weights[0].sum())
    level = [([np.arange(len(p)) for p in samples.points], None)]
    depth = 0
    while level:
        results = run_passes([samples.subset(s) for s, _ in level], params, timer, depth, show)
        next_level = []
        for (index_sets, parent_bodies), pr in zip(level, results):
            if parent_bodies is not None:
                pr.body_of_path = _keep_parent_boundaries(pr.body_of_path, pr.labels[0], parent_bodies)
            passes.append(pr)
            next_level += _split_pass(pr, len(passes) - 1, index_sets, samples.points[0][index_sets[0]],
                                      depth, params, total, bodies)
        level = next_level
        depth += 1
    return passes, bodies


def _keep_parent_boundaries(body_of_path: np.ndarray, labels0: np.ndarray,
                            parent_bodies: np.ndarray) -> np.ndarray:
    """Split a remainder pass's bodies along the boundaries the previous pass found.

    A remainder is re-analysed with finer thresholds, but its smaller ellipsoids
    can also miss a boundary the coarser pass saw; a body boundary found by
    either pass is kept, and parts split in error are joined again once their
    motion is known (`mcubed.refinement.merge_and_prune`).

    Parameters
    ----------
    body_of_path : ndarray [N]
        Body of each ellipsoid of the remainder pass.
    labels0 : ndarray [S]
        Ellipsoid of each first-frame sample of the remainder.
    parent_bodies : ndarray [S]
        Body of the same samples in the previous pass.
    """
    n = len(body_of_path)
    keys = np.unique(parent_bodies)
    votes = np.zeros((n, len(keys)))
    np.add.at(votes, (labels0, np.searchsorted(keys, parent_bodies)), 1.0)
    parent = votes.argmax(axis=1)
    _, new = np.unique(body_of_path.astype(np.int64) * len(keys) + parent, return_inverse=True)
    return new.reshape(-1)


def _split_pass(pr: PassResult, k: int, index_sets, points0: np.ndarray, depth: int, params: Parameters,
                total: float, bodies: list) -> list:
    """Keep the bodies a pass found and return the remainders to examine next."""
    body = pr.body_of_path
    n_b = int(body.max()) + 1
    size = np.bincount(body, weights=pr.paths.counts[0], minlength=n_b)

    def keep(b_ids) -> None:
        for b in b_ids:
            bodies.append(_Body(k, np.flatnonzero(body == b), index_sets[0][body[pr.labels[0]] == b]))

    if not params.iterative or depth >= params.max_depth or n_b == 1:
        keep(range(n_b))
        return []
    largest = int(np.argmax(size))
    rest = np.flatnonzero(body != largest)
    # Remainders: the other ellipsoids, grouped by touching in the first frame.
    comp = _components(points0, pr.labels[0], rest)
    mine = np.flatnonzero(body == largest)
    if params.revisit_largest and mine.size > 1:
        # Beyond the paper: the largest body is examined on its own too, with
        # thresholds from its own extent, so a part it swallowed (a head, a
        # turntable) is not lost for good; parts split in error are joined again
        # once their motion is known (`mcubed.refinement`).
        comp = [mine] + comp
    else:
        keep([largest])
    out = []
    for c in comp:
        in_c = np.zeros(len(pr.paths.counts[0]), bool)
        in_c[c] = True
        sets = [idx[in_c[lab]] for idx, lab in zip(index_sets, pr.labels)]
        voxels = float(pr.paths.counts[0, c].sum())
        if voxels < params.min_part_voxels * total or min(len(s) for s in sets) == 0:
            # Too small (or vanishing) to analyse on its own: keep what this pass found.
            keep(sorted(set(body[c].tolist())))
            continue
        out.append((sets, body[pr.labels[0][in_c[pr.labels[0]]]]))
    return out


def _components(points: np.ndarray, labels: np.ndarray, ids: np.ndarray) -> list[np.ndarray]:
    """Groups of the ellipsoids ``ids`` whose voxels touch (without the others)."""
    keep = np.isin(labels, ids)
    pairs = adjacency(points[keep], labels[keep])
    parent = {int(i): int(i) for i in ids}

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in sorted(pairs):
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    groups: dict[int, list[int]] = {}
    for i in sorted(parent):
        groups.setdefault(find(i), []).append(i)
    return [np.array(g) for g in groups.values()]


@dataclass
class RegisteredBodies:
    """The bodies between registration and the skeleton (`register_bodies`).

    Attributes
    ----------
    occupied : ndarray [M, 3] int
        The reference frame's occupied voxels.
    labels : ndarray [M] int
        Their bodies.
    motion : BodyMotion
        Every frame's pose of every body.
    templates : Templates
        The bodies' surface voxels, as registered.
    surfaces : FrameSurfaces
        Every frame's surface voxels.
    probe : list of int
        The frames the refinement tested in.
    crops : dict of int to (lo, crop)
        Those frames' occupancy (`_compact_crop`).
    body_of_path : ndarray [P] int
        Body of every ellipsoid path.
    """

    occupied: np.ndarray
    labels: np.ndarray
    motion: BodyMotion
    templates: Templates
    surfaces: FrameSurfaces
    probe: list[int]
    crops: dict
    body_of_path: np.ndarray


def register_bodies(volumes: WorkingVolumes, samples: Samples, normals0: np.ndarray, labels0: np.ndarray,
                    motion: BodyMotion, body_of_path: np.ndarray, params: Parameters, engine: Engine,
                    show: bool) -> RegisteredBodies:
    """Exact body motion: register each body's reference voxels to every frame,
    correct the reference labels with that motion, look for parts the
    identification missed, and register again.

    Parameters
    ----------
    volumes : WorkingVolumes
    samples : Samples
    normals0 : ndarray [S, 3]
        Normals of the reference frame's surface voxels.
    labels0 : ndarray [N] int
        Bodies of the reference frame's samples (from identification).
    motion : BodyMotion
        Poses from the ellipsoid paths (`body_motion`).
    body_of_path : ndarray [P] int
    params : Parameters
    engine : Engine
    show : bool
        Progress bars.
    """
    reg = params.registration
    t_count = samples.n_frames
    surfaces = FrameSurfaces([p[s] for p, s in zip(samples.points, samples.surface)])
    ref_voxels = frame_voxels(volumes.frame(0))
    occupied = ref_voxels.occupied
    ref_surface = occupied[ref_voxels.surface].astype(float)
    labels = nearest_labels(occupied.astype(float), samples.points[0], labels0)
    templates = Templates.from_labels(ref_surface, normals0, labels[ref_voxels.surface],
                                      motion.rotations.shape[1], reg.max_template_points)
    motion, _ = register_sequence(templates, surfaces, motion, reg, engine=engine, show=show)
    probe = np.unique(np.linspace(0, t_count - 1, min(t_count, params.refine.probe_frames)).round().astype(int))
    probe = [int(t) for t in probe if t != 0]
    # Reading (and cleaning) the probe frames is independent work: threads.
    crops = dict(zip(probe, map_ordered(lambda t: _compact_crop(volumes.frame(t)), probe)))
    labels, motion, known = refine_bodies(occupied, ref_voxels.surface, normals0, labels, motion,
                                          surfaces, crops, reg, params.refine)
    labels, motion, mapping = merge_and_prune(occupied, ref_voxels.surface, normals0, labels,
                                              motion, surfaces, probe, reg, params.refine, known=known)
    body_of_path = mapping[np.minimum(body_of_path, len(mapping) - 1)]
    templates = Templates.from_labels(ref_surface, normals0, labels[ref_voxels.surface],
                                      motion.rotations.shape[1], reg.max_template_points)
    motion, _ = register_sequence(templates, surfaces, motion, reg, iterations=reg.refine_iterations,
                                  engine=engine, show=show)
    return RegisteredBodies(occupied, labels, motion, templates, surfaces, probe, crops, body_of_path)


def articulate(bodies: RegisteredBodies, samples: Samples, params: Parameters, engine: Engine,
               show: bool) -> tuple[Skeleton, BodyMotion, np.ndarray, np.ndarray]:
    """Step 4 on the registered bodies: the skeleton, the fast bodies tracked down
    it, the articulated registration, and the bodies renumbered in tree order.

    Returns
    -------
    skeleton : Skeleton
        In tree order (root first, parents before children).
    motion : BodyMotion
    labels : ndarray [M] int16
        The reference voxels' bodies, refined at the joints.
    body_of_path : ndarray [P] int
    """
    reg = params.registration
    occupied, ref_labels, motion = bodies.occupied, bodies.labels, bodies.motion
    templates, surfaces, crops = bodies.templates, bodies.surfaces, bodies.crops
    n_bodies = motion.rotations.shape[1]
    reference = ReferenceLabels.from_points(occupied, ref_labels, n_bodies)
    sizes = np.bincount(ref_labels, minlength=n_bodies)
    contact_frames = [0] + bodies.probe[:: max(1, len(bodies.probe) // 8)]

    def skeleton_of(motion: BodyMotion, contact: np.ndarray | None = None) -> Skeleton:
        labels = [] if contact is not None else list(
            map_ordered(lambda t: label_frame(samples.points[t], reference, motion, t), contact_frames))
        # Joints from the frames where both bodies' poses hold (`mcubed.reliability`):
        # a lost limb's poses otherwise put its joint wherever they were lost.
        reliability = pose_reliability(templates, surfaces, reference, motion, params.tracking.exclusive_radius,
                                       reg.min_trim_voxels, engine=engine)
        return build_skeleton(
            motion,
            [samples.points[t] for t in contact_frames],
            labels,
            occupied,
            ref_labels,
            sizes,
            frames=crops,
            contact=contact,
            reliability=reliability,
        )

    skeleton = skeleton_of(motion)
    # Bodies too fast for frame-by-frame registration, or whose registration
    # was lost, are tracked down the skeleton, and the joints solved again
    # from their new motion. Only the fast ones are searched for from turned
    # and remembered poses: a slow body is found again from its previous pose.
    fast = fast_bodies(templates, motion, params.tracking)
    to_track = fast | lost_bodies(templates, surfaces, motion, reg.min_trim_voxels, params.tracking)
    tracked = _track_fast(templates, surfaces, motion, skeleton, skeleton_of, to_track, reference, params, engine,
                          fast)
    if tracked is not motion:
        motion = tracked
        skeleton = skeleton_of(motion)
    # Thin limbs' poses, registered body by body, disagree at their joints:
    # registered again with the joints held together, and the joints solved
    # again from those poses (`mcubed.articulation`). The tracked bodies keep
    # the poses the tracking gave them, anchored already.
    if params.joints != "paper":
        articulated = register_articulated(templates, surfaces, motion, skeleton.parents, skeleton.joints, reg,
                                           params.articulation, engine=engine, show=show, keep=to_track)
        if articulated is not motion:
            # The same bodies touch: only the joints are solved again.
            motion = articulated
            skeleton = skeleton_of(motion, contact=skeleton.contact)
        # Last, with the joints settled: each limb's turn about its bone that
        # its voxels do not show, held steady (`mcubed.spins`).
        motion = steady_spins(templates, surfaces, motion, skeleton.parents, skeleton.joints, reg.min_trim_voxels,
                              params.spins, engine=engine)
    # Renumber bodies in tree order: root first, parents before children.
    order = np.array(skeleton.order)
    rank = np.empty(n_bodies, dtype=np.intp)
    rank[order] = np.arange(n_bodies)
    skeleton = Skeleton(
        parents=np.array([rank[p] if p >= 0 else -1 for p in skeleton.parents[order]]),
        order=list(range(n_bodies)),
        joints=skeleton.joints[order],
        contact=skeleton.contact[np.ix_(order, order)],
        joint_residuals=skeleton.joint_residuals[order],
    )
    motion = BodyMotion(motion.rotations[:, order], motion.translations[:, order])
    labels = rank[ref_labels].astype(np.int16)
    # With the joints known, voxels near a joint that both bodies' motions
    # explain go to the side of the joint they lie on.
    labels = refine_reference_labels(occupied, labels, motion, crops, n_bodies,
                                     joint_planes=_joint_planes(skeleton, occupied, labels))
    return skeleton, motion, labels, rank[bodies.body_of_path]


def _track_fast(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion, skeleton: Skeleton,
                skeleton_of: Callable[[BodyMotion], Skeleton], tracked: np.ndarray, reference: ReferenceLabels,
                params: Parameters, engine: Engine, searched: np.ndarray | None = None) -> BodyMotion:
    """The bodies ``tracked`` (fast or lost) tracked down the skeleton
    (`mcubed.tracking`; ``searched``: those also searched for from turned and
    remembered poses); the same ``motion`` when there are none.

    Where the tracking fits poorly, their joints are solved again from a
    tracking without the joint anchor (``skeleton_of`` of that motion), and the
    tracking from those joints is kept if it fits better. The kept tracking's
    poses are then searched once more without the anchor, slid along each
    body's long axis (`mcubed.tracking.slide_tracked`).
    """
    reg, tracking = params.registration, params.tracking
    moving = tracked & (skeleton.parents >= 0)  # a root is never tracked
    if not tracking.enabled or not moving.any():
        return motion
    # Every tracking and score below starts from the same slow bodies' poses:
    # each frame's target is built once (per process).
    targets = TargetTrees()
    kept = _anchored_tracking(templates, surfaces, motion, skeleton, skeleton_of, tracked, moving, reference,
                              params, engine, searched, targets)
    return slide_tracked(templates, surfaces, kept, moving, reg, tracking, reference, targets, searched)


def _anchored_tracking(templates: Templates, surfaces: FrameSurfaces, motion: BodyMotion, skeleton: Skeleton,
                       skeleton_of: Callable[[BodyMotion], Skeleton], tracked: np.ndarray, moving: np.ndarray,
                       reference: ReferenceLabels, params: Parameters, engine: Engine, searched: np.ndarray | None,
                       targets: TargetTrees) -> BodyMotion:
    """`_track_fast`'s tracking anchored at the skeleton's joints or, where that
    fits poorly, at the joints solved again from the free tracking."""
    reg, tracking = params.registration, params.tracking
    # The tracking without the anchor does not depend on the anchored one: it
    # runs beside it on another core, and is stopped if it is not needed.
    variants = [tracking, replace(tracking, anchor_weight=0.0)] if tracking.free_joints else [tracking]
    runs = engine.map(_tracking_task, variants, gil_bound=True, batch=1, templates=templates, surfaces=surfaces,
                      motion=motion, parents=skeleton.parents, joints=skeleton.joints, reg=reg, tracked=tracked,
                      searched=searched, reference_labels=reference, targets=targets)
    try:
        anchored = next(runs)
        if not tracking.free_joints:
            return anchored
        fit = tracking_fit(templates, surfaces, anchored, moving, reg, tracking, reference, targets)
        if fit <= tracking.refit_above:
            return anchored
        # Those joints were solved from registered poses that the fast bodies'
        # fits had lost, and a tracking anchored at them keeps them where they are.
        free = next(runs)
    finally:
        runs.close()
    retry = skeleton_of(free)
    moved = np.linalg.norm(retry.joints - skeleton.joints, axis=1)[moving]
    if not np.array_equal(retry.parents, skeleton.parents) or moved.max() <= tracking.joint_move:
        return anchored
    again = track_fast_bodies(templates, surfaces, motion, retry.parents, retry.joints, reg, tracking,
                              tracked=tracked, searched=searched, reference_labels=reference, targets=targets)
    better = tracking_fit(templates, surfaces, again, moving, reg, tracking, reference, targets) < fit
    return again if better else anchored


@stage_task("skeleton")
def _tracking_task(tracking: TrackingParameters, templates: Templates, surfaces: FrameSurfaces,
                   motion: BodyMotion, parents: np.ndarray, joints: np.ndarray, reg: RegistrationParameters,
                   tracked: np.ndarray, searched: np.ndarray | None, reference_labels: ReferenceLabels,
                   targets: TargetTrees) -> BodyMotion:
    """`track_fast_bodies` with these ``tracking`` parameters (a task of `_track_fast`)."""
    return track_fast_bodies(templates, surfaces, motion, parents, joints, reg, tracking, tracked=tracked,
                             searched=searched, reference_labels=reference_labels, targets=targets)


def run(
    volumes: VolumeSequence,
    params: Parameters | None = None,
    show_progress: bool = False,
    engine: Engine | None = None,
) -> Result:
    """Run steps 1–4 on a volume sequence.

    Parameters
    ----------
    volumes : VolumeSequence
        The input (see `mcubed.volumes.open_volumes`).
    params : Parameters, optional
        Defaults hold across subjects, scales and voxel sizes.
    show_progress : bool
        Show progress bars on stderr.
    engine : Threads or DaskEngine, optional
        Where the per-frame stages run (`mcubed.parallel`); default:
        ``Threads(params.workers)``, which forks processes for them.

    Returns
    -------
    Result
    """
    params = params or Parameters()
    params.validate()
    # The per-frame stages are parallel already, and their matrices are small
    # (3×3 to a few thousand rows): a BLAS thread pool on top only fights the
    # workers for the cores (on this 2-core machine the matching stage took up
    # to 3 times longer under load with it).
    with threadpool_limits(limits=1, user_api="blas"), worker_count(params.workers):
        return _run(volumes, params, show_progress, engine)


def _run(volumes: VolumeSequence, params: Parameters, show_progress: bool, engine: Engine | None) -> Result:
    timer = _Timer()
    engine = engine or Threads(params.workers)
    start = time.perf_counter()
    source = volumes
    volumes = working_volumes(source, params.max_extent)
    if params.speck_fraction > 0:
        volumes = CleanVolumes(volumes, params.speck_fraction)
    timer.add("surface", start)
    samples, n_occupied, normals0 = sample_sequence(volumes, timer, show_progress, engine)
    # Empty frames (dropped by the capture) hold no evidence: the analysis runs
    # on the other frames, as if the empty ones had never been recorded, and its
    # results are bridged over them at the end (`mcubed.bridging`).
    n_full = samples.n_frames
    missing = missing_frames(n_occupied)
    present = np.setdiff1d(np.arange(n_full), missing)
    if len(present) < 2:
        raise InputError(source.source, "only frame 0 holds voxels; at least two frames must")
    if missing.size:
        samples = Samples([samples.points[t] for t in present], [samples.surface[t] for t in present],
                          [samples.weights[t] for t in present])
        volumes = FrameSubset(volumes, present)

    passes, found = discover_bodies(samples, params, timer, show_progress)
    start = time.perf_counter()

    paths, body_of_path = _found_paths(passes, found)
    # Bodies of the first frame's samples: the start of the reference labels.
    labels0 = np.full(len(samples.points[0]), -1, dtype=np.int16)
    for i, b in enumerate(found):
        labels0[b.mask0] = i

    motion = body_motion(paths, body_of_path, len(found))
    start = timer.add("skeleton", start)

    bodies = register_bodies(volumes, samples, normals0, labels0, motion, body_of_path, params, engine,
                             show_progress)
    start = timer.add("registration", start)
    skeleton, motion, ref_labels, body_of_path = articulate(bodies, samples, params, engine, show_progress)
    ref_occupied, n_bodies = bodies.occupied, motion.rotations.shape[1]
    reference = ReferenceLabels.from_points(ref_occupied, ref_labels, n_bodies)

    # The skeleton moves by smoothed poses: registration noise, not motion, is
    # what makes joints jitter from frame to frame. The bodies keep the poses
    # their voxels gave, which are what carries each voxel (labels, transforms).
    # The paper's per-frame joints are kept as the paper has them.
    # Poses over the empty frames are bridged from their neighbours, before
    # smoothing, which needs the frames evenly spaced in time.
    full_motion = expand_motion(motion, present, n_full, skeleton.joints)
    smooth = params.smoothing and params.joints != "paper"
    articulated = smooth_motion(full_motion, skeleton.joints, skeleton.bones()) if smooth else full_motion
    if params.joints == "paper":
        # Bodies that the refinement found in the voxels have no ellipsoids;
        # their joints are the motion's.
        joints_vox = expand_positions(
            paper_joints(paths, body_of_path, skeleton, fallback=forward_joint_positions(skeleton, motion)),
            present, n_full)
    else:
        joints_vox = forward_joint_positions(skeleton, articulated)
    grid = volumes.grid
    joint_positions = grid.to_world(joints_vox)
    body_transforms = _world_transforms(full_motion, grid)
    start = timer.add("skeleton", start)

    labels, offsets = label_voxels(volumes, reference, motion, show_progress, engine)
    offsets = expand_offsets(offsets, present, n_full)
    timer.add("labelling", start)
    if missing.size:
        # Per-frame records of the tracked ellipsoids: held over the empty frames.
        paths = _held_paths(paths, present, n_full)
        passes = [replace(pr, paths=_held_paths(pr.paths, present, n_full),
                          labels=_expand_labels(pr.labels, present, n_full)) for pr in passes]

    names = body_names(skeleton.parents, joints_vox[0], ref_occupied, ref_labels, grid.up,
                       travel=joints_vox[-1, 0] - joints_vox[0, 0])
    return Result(
        grid=source.grid,
        working_grid=volumes.grid,
        n_frames=n_full,
        passes=passes,
        paths=paths,
        body_of_path=body_of_path,
        motion=articulated,
        skeleton=skeleton,
        joint_positions=joint_positions,
        body_transforms=body_transforms,
        voxel_labels=labels,
        voxel_label_offsets=offsets,
        body_names=names,
        # Joint b turns body b, so it carries the body's name (as BVH joints do).
        joint_names=list(names),
        timings=timer.seconds,
        parameters=params,
        missing_frames=[int(t) for t in missing],
    )


def _found_paths(passes: list[PassResult], found: list[_Body]) -> tuple[Paths, np.ndarray]:
    """The found bodies' ellipsoid paths gathered from their passes into one set,
    with the body of every path."""
    seg_paths = [passes[b.pass_index].paths for b in found]

    def gather(field: str) -> np.ndarray:
        return np.concatenate([getattr(p, field)[:, b.paths] for p, b in zip(seg_paths, found)], axis=1)

    paths = Paths(centers=gather("centers"), axes=gather("axes"), radii=gather("radii"), counts=gather("counts"),
                  errors=gather("errors"))
    return paths, np.concatenate([np.full(len(b.paths), i) for i, b in enumerate(found)])


def _compact_crop(volume: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`occupancy_crop` copied out of its frame: the probe frames' crops are
    looked up thousands of times, and a view of the whole frame would be copied
    flat at each lookup (and would keep the whole frame in memory)."""
    lo, crop = occupancy_crop(volume)
    return lo, np.ascontiguousarray(crop)


def _held_paths(paths: Paths, present: np.ndarray, n_frames: int) -> Paths:
    """Paths of the present frames put back among ``n_frames`` frames: the
    ellipsoids hold still over an empty frame, with no voxels."""
    idx = held_frames(present, n_frames)
    counts = paths.counts[idx].copy()
    counts[np.setdiff1d(np.arange(n_frames), present)] = 0

    def per_frame(a: np.ndarray) -> np.ndarray:
        return a[idx] if len(a) == len(present) else a

    return Paths(paths.centers[idx], paths.axes[idx], paths.radii[idx], counts, paths.errors[idx],
                 per_frame(paths.splits), per_frame(paths.merges), per_frame(paths.raw_counts))


def _expand_labels(labels: list[np.ndarray], present: np.ndarray, n_frames: int) -> list[np.ndarray]:
    """Per-frame sample labels with the empty frames put back (no samples)."""
    out = [np.zeros(0, np.int16)] * n_frames
    for k, t in enumerate(present):
        out[int(t)] = labels[k]
    return out


def _joint_planes(skeleton: Skeleton, occupied: np.ndarray, labels: np.ndarray):
    """(parent, child, joint, unit direction from the joint into the child) per joint."""
    planes = []
    for c in range(1, len(skeleton.parents)):
        p = int(skeleton.parents[c])
        mine = occupied[labels == c]
        if p < 0 or len(mine) == 0:
            continue
        direction = mine.mean(axis=0) - skeleton.joints[c]
        norm = float(np.linalg.norm(direction))
        if norm > 1e-6:
            planes.append((p, c, skeleton.joints[c], direction / norm))
    return planes


def _world_transforms(motion: BodyMotion, grid: Grid) -> np.ndarray:
    """Body poses in world units: x_world(t) = R x_world(0) + (o − R o + s t)."""
    m = motion.matrices()
    o = np.asarray(grid.origin)
    r = m[..., :3, :3]
    m[..., :3, 3] = o - np.einsum("tbij,j->tbi", r, o) + grid.voxel_size * m[..., :3, 3]
    return m


@stage_task("labelling")
def _label_frame(t: int, source: VolumeSequence, factor: int, reference: ReferenceLabels,
                 motion: BodyMotion) -> np.ndarray:
    """Task of the labelling stage: the body of each occupied input voxel of frame ``t``."""
    occupied = occupied_voxels(source.frame(t))
    if factor == 1:
        return label_frame(occupied, reference, motion, t)
    # Every input voxel takes the label of the working voxel it falls in.
    blocks = occupied.astype(np.int64) // factor
    key = (blocks[:, 0] * (1 << 21) + blocks[:, 1]) * (1 << 21) + blocks[:, 2]
    uniq, inverse = np.unique(key, return_inverse=True)
    first = np.zeros(uniq.size, dtype=np.int64)
    first[inverse[::-1]] = np.arange(len(key))[::-1]
    return label_frame(blocks[first], reference, motion, t)[inverse]


def label_voxels(volumes: WorkingVolumes, reference: ReferenceLabels, motion: BodyMotion, show: bool,
                 engine: Engine):
    """Body of every occupied voxel of the input (at its own resolution), frames
    concatenated in flatnonzero order, and the offsets of the frames."""
    frames = range(volumes.n_frames)
    done = engine.map(_label_frame, frames, gil_bound=True, source=volumes.source, factor=volumes.factor,
                      reference=reference, motion=motion)
    parts = list(progress(done, "labelling", show, len(frames)))
    offsets = np.zeros(len(parts) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(p) for p in parts])
    out = np.concatenate(parts).astype(np.int16) if parts else np.zeros(0, np.int16)
    return out, offsets
