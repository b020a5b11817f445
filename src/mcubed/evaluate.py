"""Scoring a result (``motion.npz``) against the ground truth of a synthetic sequence.

Both sides share one layout (see `mcubed.groundtruth`): joints with parents,
per-frame joint positions, per-frame body transforms and one body label per
occupied voxel.  The ground truth is over the same occupancy as the input, so
labels compare voxel by voxel.

Figures
-------
* Joints: predicted and true joints are paired one to one; a true joint is
  *found* when its partner stays within ``found_radius_voxels`` on average.
  Root joints (parent -1) are reference points, not joints, and are left out on
  both sides.
* Segmentation: purity, coverage (inverse purity) and their F measure over all
  occupied voxels of all frames, after merging true bodies that never move
  relative to each other (no method could tell them apart); and per predicted
  body, the true bodies its voxels come from, which says why a joint was missed
  (a body holding two true parts has no joint between them).
* Bone lengths: coefficient of variation over frames (a rigid skeleton has 0).
* Smoothness: mean joint acceleration against the ground truth's.
* Body poses: each body's motion at the true joints it holds.
* Turns: the largest turn of a body relative to its parent from one frame to
  the next, and how many turns exceed twice the truth's largest. A limb's spin
  about its own bone moves no joint, so only this sees it; an animator's rig
  shows it.

A result on another grid than the truth (a studio's visual hulls) has the
truth's labels carried onto its own voxels first (`carried_labels`). Mesh
sequences, whose vertices correspond over time, are scored by
`mcubed.mesh_scores`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .bodies import frame_turns
from .errors import InputError
from .groundtruth import GroundTruth

__all__ = [
    "BodyComposition",
    "Evaluation",
    "JointMatch",
    "KEY_JOINT_WORDS",
    "carried_labels",
    "evaluate",
    "evaluation_dict",
    "format_evaluation",
]

KEY_JOINT_WORDS = ("shoulder", "elbow", "hip", "knee")
#: Two true bodies count as one when their relative pose never changes by more
#: than this rotation ...
RIGID_ANGLE_DEG = 0.5
#: ... or moves any point of their extent by more than this many voxels.
RIGID_SHIFT_VOXELS = 0.25
#: Voxels per chunk when building the label contingency table (bounds memory).
_CHUNK = 1 << 22
#: A predicted body's composition lists the true bodies holding at least this
#: share of its voxels.
COMPOSITION_SHARE = 0.05


@dataclass
class JointMatch:
    """One true joint and the predicted joint paired with it."""

    gt_name: str
    pred_name: str | None
    error_voxels: float | None  # mean over frames of the distance, in voxels
    found: bool
    key: bool


@dataclass
class BodyComposition:
    """Where one predicted body's voxels (all frames) truly belong.

    ``parts`` pairs true body names (rigidly attached ones joined by ``+``) with
    their share of the body's voxels, largest first, down to
    `COMPOSITION_SHARE`; ``other`` is the share of the true bodies below it.
    """

    name: str
    n_voxels: int
    parts: list[tuple[str, float]]
    other: float


@dataclass
class Evaluation:
    """Scores of a result against the ground truth.

    Errors are in voxels (``*_voxels``) and world units (``*_world``); figures
    that are undefined (no joint found, fewer than 3 frames, ...) are None.
    """

    result: str
    ground_truth: str
    n_frames: int
    voxel_size: float
    found_radius_voxels: float
    # joints
    n_gt_joints: int
    n_pred_joints: int
    n_found: int
    n_key_joints: int
    n_key_found: int
    missed: list[str]
    key_missed: list[str]
    mean_error_voxels: float | None
    mean_error_world: float | None
    key_mean_error_voxels: float | None
    key_mean_error_world: float | None
    rms_error_voxels: float | None
    rms_error_world: float | None
    joints: list[JointMatch] = field(default_factory=list)
    # segmentation
    purity: float | None = None
    coverage: float | None = None
    f_measure: float | None = None
    n_voxels: int = 0
    unassigned_fraction: float | None = None
    n_pred_bodies: int | None = None
    segmentation_note: str | None = None
    n_true_bodies: int = 0
    n_gt_bodies: int = 0
    merged_bodies: list[list[str]] = field(default_factory=list)
    bodies: list[BodyComposition] = field(default_factory=list)
    # bone lengths (coefficient of variation over frames, %)
    bone_cv_median_pct: float | None = None
    bone_cv_max_pct: float | None = None
    gt_bone_cv_median_pct: float | None = None
    gt_bone_cv_max_pct: float | None = None
    # smoothness (world units per frame², mean over found joints and frames)
    accel_pred: float | None = None
    accel_gt: float | None = None
    accel_ratio: float | None = None
    # body poses, measured at the true joints each body carries (`_pose_errors`)
    pose_error_voxels: float | None = None
    root_pose_error_voxels: float | None = None
    # turns relative to the parent between consecutive frames (`_turns`)
    turn_max_deg: float | None = None
    gt_turn_max_deg: float | None = None
    turn_jumps: int | None = None


# --------------------------------------------------------------------------- loading


@dataclass
class _Result:
    source: str
    joint_names: list[str]
    joint_parents: np.ndarray
    joint_positions: np.ndarray
    body_names: list[str] | None
    voxel_labels: np.ndarray | None
    voxel_label_offsets: np.ndarray | None
    grid: tuple[np.ndarray, float, tuple[int, int, int]] | None = None  # origin, voxel size, shape
    body_transforms: np.ndarray | None = None  # [T, B, 4, 4], world


def _load_result(result) -> _Result:
    if isinstance(result, GroundTruth):
        data = {k: getattr(result, k) for k in (
            "joint_names", "joint_parents", "joint_positions", "body_names",
            "voxel_labels", "voxel_label_offsets", "body_transforms")}
        source = "result"
    elif isinstance(result, dict):
        data, source = result, "result"
    else:
        path = Path(result)
        if path.is_dir():
            path = path / "motion.npz"
        if not path.is_file():
            raise InputError(path, "no such result (expected an output folder or its motion.npz)")
        source = str(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                data = {k: f[k] for k in f.files}
        except Exception as exc:
            raise InputError(path, f"not a readable .npz ({type(exc).__name__})") from None
    for key in ("joint_names", "joint_parents", "joint_positions"):
        if key not in data:
            raise InputError(source, f"missing key '{key}'")
    try:
        names = [str(n) for n in np.asarray(data["joint_names"]).reshape(-1)]
        parents = np.asarray(data["joint_parents"]).astype(np.int64).reshape(-1)
        pos = np.asarray(data["joint_positions"], dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, "joint arrays have the wrong type") from None
    j = len(names)
    if pos.ndim != 3 or pos.shape[1:] != (j, 3):
        raise InputError(source, f"joint_positions must be [T, {j}, 3], got {list(pos.shape)}")
    if parents.shape != (j,) or np.any(parents < -1) or np.any(parents >= j):
        raise InputError(source, f"joint_parents must be {j} indices in [-1, {j - 1}]")
    labels = offsets = None
    if "voxel_labels" in data:
        if "voxel_label_offsets" not in data:
            raise InputError(source, "has voxel_labels but no voxel_label_offsets")
        labels = np.asarray(data["voxel_labels"]).reshape(-1)
        offsets = np.asarray(data["voxel_label_offsets"]).astype(np.int64).reshape(-1)
        if not np.issubdtype(labels.dtype, np.integer):
            raise InputError(source, f"voxel_labels must be integers, got {labels.dtype}")
    body_names = [str(n) for n in np.asarray(data["body_names"]).reshape(-1)] if "body_names" in data else None
    grid = None
    if all(k in data for k in ("origin", "voxel_size", "grid_shape")):
        try:
            origin = np.asarray(data["origin"], dtype=float).reshape(3)
            size = float(np.asarray(data["voxel_size"]))
            shape = tuple(int(n) for n in np.asarray(data["grid_shape"]).reshape(3))
        except (TypeError, ValueError):
            raise InputError(source, "origin, voxel_size or grid_shape has the wrong type or size") from None
        if not (np.all(np.isfinite(origin)) and np.isfinite(size) and size > 0 and min(shape) > 0):
            raise InputError(source, "origin, voxel_size or grid_shape is not a valid grid")
        grid = (origin, size, shape)
    transforms = None
    if "body_transforms" in data:
        try:
            transforms = np.asarray(data["body_transforms"], dtype=float)
        except (TypeError, ValueError):
            raise InputError(source, "body_transforms has the wrong type") from None
        if transforms.ndim != 4 or transforms.shape[0] != pos.shape[0] or transforms.shape[2:] != (4, 4):
            raise InputError(source, f"body_transforms must be [{pos.shape[0]}, B, 4, 4], "
                                     f"got {list(transforms.shape)}")
    return _Result(source, names, parents, pos, body_names, labels, offsets, grid, transforms)


def _same_cells(origin, size: float, shape, origin2, size2: float, shape2) -> bool:
    """Whether two grids have the same voxels (to a millionth of a voxel)."""
    return (tuple(int(n) for n in shape) == tuple(int(n) for n in shape2)
            and np.allclose(origin, origin2, rtol=0, atol=1e-6 * size)
            and abs(float(size) - float(size2)) <= 1e-9 * size)


def _same_grid(res: _Result, gt: GroundTruth) -> bool:
    if res.grid is None:
        return True  # nothing to compare: the labels must then follow the truth's voxels
    return _same_cells(*res.grid, gt.origin, float(gt.voxel_size), gt.grid_shape)


def _input_volumes(path: Path, res: _Result):
    """The volumes of the input at ``path``; a studio carved on the result's grid."""
    from .inputs import input_kind, open_input

    kind = input_kind(path)
    if kind != "studio":
        return open_input(path, kind=kind)
    from .studio.hull_sequence import CarveOptions, studio_volumes
    from .volumes import Grid

    origin, size, shape = res.grid
    return studio_volumes(path, CarveOptions(grid=Grid(tuple(shape), tuple(float(v) for v in origin), size)))


def carried_labels(result, gt: GroundTruth, volumes, truth_volumes) -> np.ndarray:
    """The truth's body labels carried onto the voxels of a result on another grid.

    Each voxel the result labels (its input's occupied voxels, frame by frame
    in `numpy.flatnonzero` order) takes the true body of the truth's voxel whose
    cell holds its centre, or -1 where that voxel is empty: what a visual hull
    adds to the subject (its phantom volume) belongs to no body. Memory stays at
    one frame of each side.

    Parameters
    ----------
    result : str or Path or dict
        As for `evaluate`; it must carry its grid and voxel labels.
    gt : GroundTruth
    volumes : VolumeSequence
        The volumes the result was computed from, on the result's grid.
    truth_volumes : VolumeSequence
        The truth's occupancy, on its grid, whose voxels its labels follow.

    Returns
    -------
    ndarray [N] int64
        Aligned with the result's ``voxel_labels``.

    Raises
    ------
    InputError
        If either side's volumes are not the ones its labels follow (grid, frame
        count or occupied voxels per frame).
    """
    res = result if isinstance(result, _Result) else _load_result(result)
    if res.grid is None or res.voxel_labels is None:
        raise InputError(res.source, "has no grid or no voxel labels to carry the truth onto")
    origin, size, shape = res.grid
    n = gt.n_frames
    if not _same_cells(origin, size, shape, volumes.grid.origin, volumes.grid.voxel_size, volumes.grid.shape):
        raise InputError(volumes.source, "the volumes are not on the result's grid")
    if not _same_cells(gt.origin, float(gt.voxel_size), gt.grid_shape, truth_volumes.grid.origin,
                       truth_volumes.grid.voxel_size, truth_volumes.grid.shape):
        raise InputError(truth_volumes.source, "the truth's volumes are not on the ground truth's grid")
    for seq, what in ((volumes, "volumes"), (truth_volumes, "truth's volumes")):
        if seq.n_frames != n:
            raise InputError(seq.source, f"the {what} have {seq.n_frames} frames, the ground truth {n}")
    offsets = res.voxel_label_offsets
    if offsets.shape != (n + 1,) or offsets[-1] != res.voxel_labels.size:
        raise InputError(res.source, "voxel_label_offsets do not have one entry per frame plus one")
    step = np.asarray(origin, dtype=float) - np.asarray(gt.origin, dtype=float)
    bound = np.asarray(gt.grid_shape, dtype=np.int64)
    dense = np.full(tuple(int(k) for k in gt.grid_shape), -1, np.int64)
    out = np.full(res.voxel_labels.size, -1, np.int64)
    for t in range(n):
        solid = truth_volumes.frame(t)
        labels = gt.frame_labels(t)
        if int(np.count_nonzero(solid)) != labels.size:
            raise InputError(truth_volumes.source, f"frame {t} has {int(np.count_nonzero(solid))} occupied "
                                                   f"voxels, the ground truth labels {labels.size}")
        dense.fill(-1)
        dense[solid] = labels
        ijk = np.argwhere(volumes.frame(t))
        if len(ijk) != offsets[t + 1] - offsets[t]:
            raise InputError(volumes.source, f"frame {t} has {len(ijk)} occupied voxels, the result labels "
                                             f"{int(offsets[t + 1] - offsets[t])}: not the volumes it was "
                                             f"computed from")
        cell = np.rint((step + size * ijk) / float(gt.voxel_size)).astype(np.int64)
        inside = np.all((cell >= 0) & (cell < bound), axis=1)
        got = np.full(len(ijk), -1, np.int64)
        got[inside] = dense[tuple(cell[inside].T)]
        out[offsets[t]:offsets[t + 1]] = got
    return out


# --------------------------------------------------------------------------- joints


def _is_key(name: str) -> bool:
    low = name.lower()
    return any(w in low for w in KEY_JOINT_WORDS)


def _match_joints(pred: np.ndarray, gt: np.ndarray, radius: float, voxel: float):
    """Pair predicted joints [T, P, 3] with true joints [T, G, 3].

    Returns, per true joint, the paired predicted index (-1 for none) and the
    mean distance in voxels.  The pairing first maximises the number of pairs
    within ``radius`` and, among those, minimises their total error; the joints
    left over are then paired by distance, for reporting only.  (A plain
    minimum-total-distance pairing can give up one good pair to improve two bad
    ones, under-counting the found joints.)
    """
    n_pred, n_gt = pred.shape[1], gt.shape[1]
    match = np.full(n_gt, -1)
    err = np.full(n_gt, np.nan)
    if n_pred == 0 or n_gt == 0:
        return match, err
    cost = np.empty((n_pred, n_gt))
    for i in range(n_pred):  # [T, G] per predicted joint keeps memory at T·G
        d = np.linalg.norm(pred[:, i, None, :] - gt, axis=-1) / voxel
        ok = np.isfinite(d)  # frames where a joint was not tracked (NaN) are skipped
        n_ok = ok.sum(axis=0)
        total = np.where(ok, d, 0.0).sum(axis=0)
        cost[i] = np.where(n_ok > 0, total / np.maximum(n_ok, 1), np.inf)
    within = cost <= radius
    # Every pair outside the radius costs more than all inside ones together.
    big = radius * (min(n_pred, n_gt) + 1) + 1.0
    rows, cols = linear_sum_assignment(np.where(within, cost, big))
    keep = within[rows, cols]
    match[cols[keep]] = rows[keep]
    err[cols[keep]] = cost[rows[keep], cols[keep]]
    free_p = np.setdiff1d(np.arange(n_pred), rows[keep])
    free_g = np.setdiff1d(np.arange(n_gt), cols[keep])
    if free_p.size and free_g.size:
        sub = cost[np.ix_(free_p, free_g)]
        finite_max = np.max(sub[np.isfinite(sub)]) if np.isfinite(sub).any() else 0.0
        r2, c2 = linear_sum_assignment(np.where(np.isfinite(sub), sub, 10 * finite_max + 1e6))
        ok = np.isfinite(sub[r2, c2])
        match[free_g[c2[ok]]] = free_p[r2[ok]]
        err[free_g[c2[ok]]] = sub[r2[ok], c2[ok]]
    return match, err


def _bone_cv(pos: np.ndarray, parents: np.ndarray, scale: float) -> tuple[float | None, float | None]:
    """Median and max over bones of std/mean of the bone length over frames, in %."""
    cvs = []
    for j, p in enumerate(parents):
        if p < 0:
            continue
        length = np.linalg.norm(pos[:, j] - pos[:, p], axis=-1)
        length = length[np.isfinite(length)]
        if length.size < 2:
            continue
        mean = float(np.mean(length))
        if mean <= 1e-9 * scale:  # coincident joints: no bone to measure
            continue
        cvs.append(float(np.std(length)) / mean * 100.0)
    if not cvs:
        return None, None
    return float(np.median(cvs)), float(np.max(cvs))


def _turns(transforms: np.ndarray | None, parents: np.ndarray) -> np.ndarray | None:
    """Angles (degrees) [T-1, B] by which each body turns relative to its
    parent between consecutive frames (`mcubed.bodies.frame_turns`), from
    transforms [T, B, 4, 4] whose bodies are the joints ``parents`` turn; None
    without them."""
    if transforms is None or transforms.ndim != 4 or transforms.shape[1] != len(parents) or len(transforms) < 2:
        return None
    return np.degrees(frame_turns(np.asarray(transforms, dtype=float)[..., :3, :3], parents))


def _mean_accel(pos: np.ndarray) -> float | None:
    """Mean |second difference| of positions [T, K, 3] (units per frame²)."""
    if pos.shape[0] < 3 or pos.shape[1] == 0:
        return None
    acc = np.linalg.norm(pos[2:] - 2 * pos[1:-1] + pos[:-2], axis=-1)
    acc = acc[np.isfinite(acc)]
    return float(np.mean(acc)) if acc.size else None


# --------------------------------------------------------------------------- segmentation


def _rigid_groups(gt: GroundTruth) -> np.ndarray:
    """Merged true body index of every ground-truth body [B].

    Bodies a and b merge when ``inv(M_a(t)) @ M_b(t)`` stays equal to its frame-0
    value within `RIGID_ANGLE_DEG` and, for the points spanning the two bodies,
    `RIGID_SHIFT_VOXELS`; merging is transitive.
    """
    m = np.asarray(gt.body_transforms, dtype=float)
    n_bodies = m.shape[1] if m.ndim == 4 else 0
    if n_bodies < 2 or m.shape[0] < 1:
        return np.arange(n_bodies)
    inv = np.linalg.inv(m)  # [T, B, 4, 4]
    joints0 = np.asarray(gt.joint_positions[0], dtype=float)
    parents = np.asarray(gt.joint_parents)
    one_to_one = len(gt.joint_names) == n_bodies
    cos_tol = math.cos(math.radians(RIGID_ANGLE_DEG))
    shift_tol = RIGID_SHIFT_VOXELS * gt.voxel_size
    rows, cols = [], []
    for a in range(n_bodies):
        for b in range(a + 1, n_bodies):
            rel = inv[:, a] @ m[:, b]  # [T, 4, 4]
            # Change of b's pose seen from a, expressed in world frame-0 coordinates:
            # D(t) = M_a(0) rel(t) inv(rel(0)) inv(M_a(0)) maps a point's frame-0
            # position to where it would be if b were glued to a.
            d = m[0, a] @ rel @ np.linalg.inv(rel[0]) @ inv[0, a]
            rot = d[:, :3, :3]
            cos_angle = (np.trace(rot, axis1=1, axis2=2) - 1.0) / 2.0
            if np.any(cos_angle < cos_tol):
                continue
            if one_to_one:
                pts = np.flatnonzero((parents == a) | (parents == b))
                pts = joints0[np.unique(np.concatenate([[a, b], pts]))]
            else:
                pts = joints0
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            if pts.size == 0:
                pts = m[0, [a, b], :3, 3]
            moved = np.einsum("tij,pj->tpi", rot, pts) + d[:, None, :3, 3] - pts[None]
            if np.max(np.linalg.norm(moved, axis=-1)) <= shift_tol:
                rows.append(a)
                cols.append(b)
    if not rows:
        return np.arange(n_bodies)
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_bodies, n_bodies))
    _, labels = connected_components(graph, directed=False)
    # Number merged groups by their first body so the output is deterministic.
    _, first = np.unique(labels, return_index=True)
    rank = np.empty(len(first), int)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[labels]


def _segmentation(pred: np.ndarray, true: np.ndarray, n_true: int):
    """Purity, coverage, F, voxel count, unassigned fraction, cluster count, the
    contingency table [predicted body, true body] and the predicted label of each
    of its rows (both None without voxels).

    ``pred`` and ``true`` are voxel labels (-1 = none); voxels without a true
    label are skipped, predicted -1 voxels count as wrong on both sides (they
    form no cluster).  The contingency table is accumulated in chunks with
    `numpy.bincount`, so memory stays bounded for long sequences.
    """
    pred = np.asarray(pred)
    top = int(pred.max()) if pred.size else -1
    row_ids = None
    if top >= 1 << 20:  # sparse, huge label values: renumber compactly first
        uniq, inv = np.unique(pred, return_inverse=True)
        pred = np.where(uniq[inv] >= 0, inv - np.count_nonzero(uniq < 0), -1)
        row_ids = uniq[uniq >= 0]
        top = int(pred.max())
    n_pred = max(top + 1, 1)
    if row_ids is None:
        row_ids = np.arange(n_pred)
    table = np.zeros(n_pred * n_true, dtype=np.int64)
    n_total = n_unassigned = 0
    for start in range(0, pred.size, _CHUNK):
        p = pred[start : start + _CHUNK].astype(np.int64)
        g = true[start : start + _CHUNK].astype(np.int64)
        keep = g >= 0
        p, g = p[keep], g[keep]
        n_total += p.size
        assigned = p >= 0
        n_unassigned += int(p.size - np.count_nonzero(assigned))
        table += np.bincount(p[assigned] * n_true + g[assigned], minlength=table.size)
    if n_total == 0:
        return None, None, None, 0, None, 0, None, None
    table = table.reshape(n_pred, n_true)
    purity = float(table.max(axis=1).sum()) / n_total
    coverage = float(table.max(axis=0).sum()) / n_total
    f = 2 * purity * coverage / (purity + coverage) if purity + coverage > 0 else 0.0
    n_clusters = int(np.count_nonzero(table.sum(axis=1)))
    return purity, coverage, f, n_total, n_unassigned / n_total, n_clusters, table, row_ids


def _compositions(table: np.ndarray, row_ids: np.ndarray, pred_names: list[str] | None,
                  true_names: list[str]) -> list[BodyComposition]:
    """Every predicted body that holds voxels, by its row of the contingency table
    (``row_ids``: the predicted label of each row, which indexes ``pred_names``)."""
    out = []
    for r in np.flatnonzero(table.sum(axis=1)):
        row = table[r]
        total = int(row.sum())
        share = row / total
        order = [int(g) for g in np.argsort(-row, kind="stable") if share[g] >= COMPOSITION_SHARE]
        b = int(row_ids[r])
        name = pred_names[b] if pred_names is not None and b < len(pred_names) else f"body {b}"
        out.append(BodyComposition(name=str(name), n_voxels=total,
                                   parts=[(true_names[g], float(share[g])) for g in order],
                                   other=float(1.0 - share[order].sum())))
    return out


# --------------------------------------------------------------------------- evaluate


def _mean_or_none(x) -> float | None:
    x = np.asarray(x, dtype=float)
    return float(np.mean(x)) if x.size else None


def evaluate(result, ground_truth, found_radius_voxels: float = 5.0, volumes=None,
             truth_volumes=None) -> Evaluation:
    """Score a result against the ground truth.

    Parameters
    ----------
    result : str or Path or dict or GroundTruth
        An output folder, its ``motion.npz``, or the arrays themselves.
    ground_truth : str or Path or GroundTruth
    found_radius_voxels : float
        A true joint is found when its paired prediction is on average within
        this many voxels (5 voxels ≈ 10 cm at the default 2 cm voxels).
    volumes : VolumeSequence or str or Path, optional
        The volumes the result was computed from, or the input they came from
        (anything `mcubed.inputs.open_input` reads; a studio is carved again on
        the result's grid). Only used when the result is on another grid than
        the truth (a studio's visual hulls): the truth's labels are then carried
        onto the result's voxels (`carried_labels`), so that its segmentation
        and body poses are scored, not only its joints.
    truth_volumes : VolumeSequence, optional
        The truth's own occupancy, which its labels follow (a synthetic studio's
        ``solid`` folder); by default the ``solid`` folder beside a ground-truth
        file, when there is one.

    Raises
    ------
    InputError
        If a file cannot be read or the result does not cover the same frames and
        voxels as the ground truth (or as ``volumes``).
    """
    if isinstance(ground_truth, GroundTruth):
        gt, gt_source = ground_truth, "ground truth"
    else:
        gt, gt_source = GroundTruth.load(ground_truth), str(ground_truth)
    res = _load_result(result)
    if volumes is not None and not _same_grid(res, gt) and isinstance(volumes, (str, Path)):
        volumes = _input_volumes(Path(volumes), res)
    t_res, t_gt = res.joint_positions.shape[0], gt.n_frames
    if t_res != t_gt:
        raise InputError(res.source, f"result has {t_res} frames, ground truth {t_gt}")
    voxel = float(gt.voxel_size)

    # ---- joints (roots are reference points, not joints, on both sides)
    gt_idx = np.flatnonzero(np.asarray(gt.joint_parents) >= 0)
    pr_idx = np.flatnonzero(res.joint_parents >= 0)
    gt_pos = np.asarray(gt.joint_positions, dtype=float)
    match, err = _match_joints(res.joint_positions[:, pr_idx], gt_pos[:, gt_idx], found_radius_voxels, voxel)
    found = np.isfinite(err) & (err <= found_radius_voxels)
    gt_names = [gt.joint_names[j] for j in gt_idx]
    key = np.array([_is_key(n) for n in gt_names], dtype=bool)
    rows = [
        JointMatch(
            gt_name=gt_names[g],
            pred_name=res.joint_names[pr_idx[match[g]]] if match[g] >= 0 else None,
            error_voxels=float(err[g]) if np.isfinite(err[g]) else None,
            found=bool(found[g]),
            key=bool(key[g]),
        )
        for g in range(len(gt_idx))
    ]
    mean_vox = _mean_or_none(err[found])
    key_vox = _mean_or_none(err[found & key])
    rms_vox = None
    accel_pred = accel_gt = None
    if found.any():
        pp = res.joint_positions[:, pr_idx[match[found]]]
        gp = gt_pos[:, gt_idx[found]]
        d2 = np.sum((pp - gp) ** 2, axis=-1)
        d2 = d2[np.isfinite(d2)]
        rms_vox = float(np.sqrt(np.mean(d2))) / voxel if d2.size else None
        accel_pred, accel_gt = _mean_accel(pp), _mean_accel(gp)
    accel_ratio = None
    if accel_pred is not None and accel_gt is not None and accel_gt > 0:
        accel_ratio = accel_pred / accel_gt

    def world(v):
        return None if v is None else v * voxel

    # ---- segmentation
    groups = _rigid_groups(gt)
    n_true = int(groups.max()) + 1 if groups.size else 0
    members = [[gt.body_names[b] for b in np.flatnonzero(groups == g)] for g in range(n_true)]
    merged = [m for m in members if len(m) > 1]
    purity = coverage = f = unassigned = None
    pose_err = root_pose_err = None
    n_vox = 0
    bodies: list[BodyComposition] = []
    n_pred_bodies = len(res.body_names) if res.body_names is not None else None
    segmentation_note = None
    true_labels = None  # the true body of every voxel the result labels
    if res.voxel_labels is not None and not _same_grid(res, gt):
        # A result on another grid (a studio's visual hull) labels other voxels:
        # its joints compare; its labels only once the truth's are carried onto
        # its voxels, which needs both sides' occupancy.
        origin, size, shape = res.grid
        if volumes is not None and truth_volumes is None and not isinstance(ground_truth, GroundTruth):
            solid = Path(ground_truth).parent / "solid"
            if (solid / "grid.json").is_file():
                from .volumes import open_volumes

                truth_volumes = open_volumes(solid)
        if volumes is not None and truth_volumes is not None:
            true_labels = carried_labels(res, gt, volumes, truth_volumes)
            outside = float(np.mean(true_labels < 0)) if true_labels.size else 0.0
            segmentation_note = (f"on the result's {'×'.join(map(str, shape))} grid, each voxel given the "
                                 f"true body of the truth's voxel its centre lies in; {100 * outside:.1f} % "
                                 f"lie outside the truth (phantom volume) and are not scored")
        else:
            missing = ("the volumes the result was computed from are needed" if volumes is None else
                       "the truth's own volumes are needed (no solid/ folder beside it)")
            segmentation_note = (f"not compared: the result is on a {'×'.join(map(str, shape))} grid of "
                                 f"{size:g}, the ground truth on "
                                 f"{'×'.join(str(int(n)) for n in gt.grid_shape)} of {float(gt.voxel_size):g};"
                                 f" {missing} to carry its labels over")
    elif res.voxel_labels is not None:
        if res.voxel_labels.size != gt.voxel_labels.size:
            raise InputError(
                res.source, f"result labels {res.voxel_labels.size} voxels, ground truth {gt.voxel_labels.size}"
            )
        if not np.array_equal(res.voxel_label_offsets, gt.voxel_label_offsets):
            if res.voxel_label_offsets.shape != gt.voxel_label_offsets.shape:
                raise InputError(res.source, "voxel_label_offsets do not have one entry per frame plus one")
            t = int(np.flatnonzero(res.voxel_label_offsets != gt.voxel_label_offsets)[0])
            t = max(t - 1, 0)
            n_r = int(res.voxel_label_offsets[t + 1] - res.voxel_label_offsets[t])
            n_g = int(gt.voxel_label_offsets[t + 1] - gt.voxel_label_offsets[t])
            raise InputError(res.source, f"frame {t} has {n_r} labelled voxels, ground truth {n_g}")
        true_labels = np.asarray(gt.voxel_labels, dtype=np.int64)
    if true_labels is not None:
        if true_labels.size and true_labels.max() >= groups.size:
            raise InputError(gt_source, f"voxel label {int(true_labels.max())} but only {groups.size} bodies")
        true = np.where(true_labels >= 0, groups[np.maximum(true_labels, 0)] if groups.size else -1, -1)
        purity, coverage, f, n_vox, unassigned, n_clusters, table, row_ids = _segmentation(
            res.voxel_labels, true, max(n_true, 1))
        if n_pred_bodies is None:
            n_pred_bodies = n_clusters
        if table is not None:
            bodies = _compositions(table, row_ids, res.body_names, ["+".join(m) for m in members])
        first = slice(int(res.voxel_label_offsets[0]), int(res.voxel_label_offsets[1]))
        pose_err, root_pose_err = _pose_errors(res, gt, true_labels[first])

    cv_med, cv_max = _bone_cv(res.joint_positions, res.joint_parents, voxel)
    gcv_med, gcv_max = _bone_cv(gt_pos, np.asarray(gt.joint_parents), voxel)
    turns = _turns(res.body_transforms, res.joint_parents)
    gt_turns = _turns(np.asarray(gt.body_transforms, dtype=float), np.asarray(gt.joint_parents))
    return Evaluation(
        result=res.source,
        ground_truth=gt_source,
        n_frames=t_gt,
        voxel_size=voxel,
        found_radius_voxels=float(found_radius_voxels),
        n_gt_joints=len(gt_idx),
        n_pred_joints=len(pr_idx),
        n_found=int(found.sum()),
        n_key_joints=int(key.sum()),
        n_key_found=int((found & key).sum()),
        missed=[r.gt_name for r in rows if not r.found],
        key_missed=[r.gt_name for r in rows if r.key and not r.found],
        mean_error_voxels=mean_vox,
        mean_error_world=world(mean_vox),
        key_mean_error_voxels=key_vox,
        key_mean_error_world=world(key_vox),
        rms_error_voxels=rms_vox,
        rms_error_world=world(rms_vox),
        joints=rows,
        purity=purity,
        coverage=coverage,
        f_measure=f,
        n_voxels=n_vox,
        unassigned_fraction=unassigned,
        n_pred_bodies=n_pred_bodies,
        segmentation_note=segmentation_note,
        n_true_bodies=n_true,
        n_gt_bodies=int(groups.size),
        merged_bodies=merged,
        bodies=bodies,
        bone_cv_median_pct=cv_med,
        bone_cv_max_pct=cv_max,
        gt_bone_cv_median_pct=gcv_med,
        gt_bone_cv_max_pct=gcv_max,
        accel_pred=accel_pred,
        accel_gt=accel_gt,
        accel_ratio=accel_ratio,
        pose_error_voxels=pose_err,
        root_pose_error_voxels=root_pose_err,
        turn_max_deg=None if turns is None else float(turns.max(initial=0.0)),
        gt_turn_max_deg=None if gt_turns is None else float(gt_turns.max(initial=0.0)),
        turn_jumps=None if turns is None or gt_turns is None else int(np.sum(turns > 2.0 * gt_turns.max(initial=0.0))),
    )


def _pose_errors(res: _Result, gt: GroundTruth, true: np.ndarray) -> tuple[float | None, float | None]:
    """How far each recovered body's motion carries the true joints it holds
    from where the truth carries them: (mean over bodies, the root body), in
    voxels.

    A body is the true body that most of its reference-frame voxels belong to.
    The points are that true body's own joint and its children's, which are
    rigid in it: what a pose gets wrong about them moves the skeleton. A turn
    of a limb about its own axis, which its voxels do not show, moves neither
    (both lie on the axis); a turn of a torso about its axis moves every limb
    that hangs from it. Per body: the RMS over its points, the median over
    frames; None where the result has no body transforms or the truth's joints
    are not one per body. ``true`` is the true body of each voxel the result
    labels in the first frame.
    """
    if res.body_transforms is None or res.voxel_labels is None:
        return None, None
    n_gt = len(gt.body_names)
    gt_tf = np.asarray(gt.body_transforms, dtype=float)
    if len(gt.joint_names) != n_gt or gt_tf.shape[1] != n_gt:
        return None, None
    pred = res.voxel_labels[res.voxel_label_offsets[0]:res.voxel_label_offsets[1]].astype(np.int64)
    n_pred = res.body_transforms.shape[1]
    ok = (pred >= 0) & (pred < n_pred) & (true >= 0) & (true < n_gt)
    if not ok.any():
        return None, None
    counts = np.zeros((n_pred, n_gt), np.int64)
    np.add.at(counts, (pred[ok], true[ok]), 1)
    parents = np.asarray(gt.joint_parents)
    joints0 = np.asarray(gt.joint_positions[0], dtype=float)
    gt_rel = gt_tf @ np.linalg.inv(gt_tf[0])
    try:
        with np.errstate(invalid="ignore"):
            pr_rel = res.body_transforms @ np.linalg.inv(res.body_transforms[0])
    except np.linalg.LinAlgError:
        raise InputError(res.source, "body_transforms of the first frame are not invertible") from None
    errors = np.full(n_pred, np.nan)
    for b in np.flatnonzero(counts.sum(axis=1) > 0):
        g = int(counts[b].argmax())
        x = joints0[np.concatenate([[g], np.flatnonzero(parents == g)])]  # [K, 3], world
        xh = np.concatenate([x, np.ones((len(x), 1))], axis=1)
        d = (xh @ pr_rel[:, b].transpose(0, 2, 1))[..., :3] - (xh @ gt_rel[:, g].transpose(0, 2, 1))[..., :3]
        per_frame = np.sqrt(np.mean(np.sum(d**2, axis=-1), axis=-1)) / float(gt.voxel_size)
        if np.isfinite(per_frame).any():
            errors[b] = float(np.nanmedian(per_frame))
    roots = np.flatnonzero(res.joint_parents < 0)
    root = float(errors[roots[0]]) if roots.size and roots[0] < n_pred and np.isfinite(errors[roots[0]]) else None
    return _mean_or_none(errors[np.isfinite(errors)]), root


# --------------------------------------------------------------------------- reporting


def headline_figures(ev: Evaluation) -> dict:
    """The figures a one-line summary of a result shows (demo, benchmarks)."""
    return {
        "true_bodies": ev.n_true_bodies,
        "joints_found": ev.n_found,
        "joints_true": ev.n_gt_joints,
        "key_found": ev.n_key_found,
        "key_true": ev.n_key_joints,
        "missed": list(ev.missed),
        "key_missed": list(ev.key_missed),
        "mean_error_voxels": ev.mean_error_voxels,
        "mean_error_m": ev.mean_error_world,
        "purity": ev.purity,
        "coverage": ev.coverage,
        "f_measure": ev.f_measure,
        "bone_cv_median_pct": ev.bone_cv_median_pct,
        "pose_error_voxels": ev.pose_error_voxels,
        "root_pose_error_voxels": ev.root_pose_error_voxels,
        "accel_ratio": ev.accel_ratio,
        "turn_max_deg": ev.turn_max_deg,
        "gt_turn_max_deg": ev.gt_turn_max_deg,
    }


def evaluation_dict(ev: Evaluation) -> dict:
    """The evaluation as JSON-able nested dicts and lists (NaN becomes None)."""

    def clean(v):
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, (np.floating, float)):
            return float(v) if math.isfinite(v) else None
        if isinstance(v, np.integer):
            return int(v)
        if isinstance(v, np.bool_):
            return bool(v)
        return v

    return clean(asdict(ev))


def _f(v, spec: str = ".2f", unit: str = "") -> str:
    return "n/a" if v is None else f"{v:{spec}}{unit}"


def format_evaluation(ev: Evaluation) -> str:
    """Human-readable report, as ``mcubed evaluate`` prints it."""
    vs = ev.voxel_size
    lines = [
        f"result        {ev.result}",
        f"ground truth  {ev.ground_truth}",
        f"frames        {ev.n_frames}, voxel size {vs:g}",
        "",
        f"Joints (found = mean error <= {ev.found_radius_voxels:g} voxels; roots excluded)",
        f"  found         {ev.n_found} / {ev.n_gt_joints} true joints ({ev.n_pred_joints} predicted)",
        f"  key joints    {ev.n_key_found} / {ev.n_key_joints}"
        + (f"  missed: {', '.join(ev.key_missed)}" if ev.key_missed else ""),
        f"  mean error    {_f(ev.mean_error_voxels)} voxels = {_f(ev.mean_error_world, '.4g')} (found joints)",
        f"  key error     {_f(ev.key_mean_error_voxels)} voxels = {_f(ev.key_mean_error_world, '.4g')} (found key joints)",
        f"  RMS error     {_f(ev.rms_error_voxels)} voxels = {_f(ev.rms_error_world, '.4g')}",
    ]
    if ev.joints:
        width = max(12, *(len(r.gt_name) for r in ev.joints))
        pwidth = max(9, *(len(r.pred_name or "-") for r in ev.joints))
        lines.append("")
        lines.append(f"  {'true joint':<{width}}  {'predicted':<{pwidth}}  {'error':>8}  found")
        for r in ev.joints:
            name = r.gt_name + (" *" if r.key else "")
            lines.append(
                f"  {name:<{width}}  {r.pred_name or '-':<{pwidth}}  {_f(r.error_voxels):>8}  "
                f"{'yes' if r.found else 'NO'}"
            )
        lines.append("  (* key joint; error = mean over frames, voxels)")
    bodies = (f"  bodies        {_f(ev.n_pred_bodies, 'd')} predicted, {ev.n_true_bodies} true"
              + (f" (from {ev.n_gt_bodies}; rigidly attached merged: "
                 + "; ".join("+".join(g) for g in ev.merged_bodies) + ")" if ev.merged_bodies else ""))
    lines += ["", "Segmentation (all occupied voxels of all frames)"]
    if ev.segmentation_note:
        lines.append(f"  {ev.segmentation_note}")
    if ev.purity is None:
        lines.append(bodies)
    else:
        lines += [
            f"  purity        {_f(ev.purity, '.4f')}",
            f"  coverage      {_f(ev.coverage, '.4f')}",
            f"  F             {_f(ev.f_measure, '.4f')}",
            f"  unassigned    {_f(None if ev.unassigned_fraction is None else 100 * ev.unassigned_fraction, '.2f', ' %')}"
            f" of {ev.n_voxels} voxels",
            bodies,
        ]
    if ev.bodies:
        width = max(14, *(len(c.name) for c in ev.bodies))
        lines += ["", f"  {'body':<{width}}  {'voxels':>9}  true bodies in it (share of its voxels)"]
        for c in ev.bodies:
            parts = ", ".join(f"{n} {100 * s:.0f} %" for n, s in c.parts)
            if c.other >= 0.005:
                parts += f", others {100 * c.other:.0f} %"
            lines.append(f"  {c.name:<{width}}  {c.n_voxels:>9}  {parts}")
    lines += [
        "",
        "Bone lengths (coefficient of variation over frames)",
        f"  result        median {_f(ev.bone_cv_median_pct, '.2f', ' %')}, max {_f(ev.bone_cv_max_pct, '.2f', ' %')}",
        f"  ground truth  median {_f(ev.gt_bone_cv_median_pct, '.2f', ' %')}, max {_f(ev.gt_bone_cv_max_pct, '.2f', ' %')}",
        "",
        "Joint acceleration (found joints, world units / frame²)",
        f"  result {_f(ev.accel_pred, '.4g')}, ground truth {_f(ev.accel_gt, '.4g')}, ratio {_f(ev.accel_ratio, '.2f')}",
        "",
        "Body poses (the true joints each body holds, carried by its motion; median over frames, voxels)",
        f"  mean over bodies {_f(ev.pose_error_voxels, '.2f')}, root {_f(ev.root_pose_error_voxels, '.2f')}",
        "",
        "Turns (a body relative to its parent, from one frame to the next; largest, degrees)",
        f"  result {_f(ev.turn_max_deg, '.1f')}, ground truth {_f(ev.gt_turn_max_deg, '.1f')}; "
        f"turns over twice the truth's largest: {_f(ev.turn_jumps, 'd')}",
    ]
    return "\n".join(lines)
