"""Step 1 of M³: fill a volume with ellipsoidal shells (split stage, merge stage).

Split stage (every frame in the paper): starting from one shell fitted to all
surface voxels, a shell whose fitting error D exceeds ``T_split`` is cut by the
plane through its centroid orthogonal to its main inertia axis, and both halves
are refitted, for at most ``max_levels`` levels.

Merge stage (first frame only): neighbouring shells (whose voxels touch) are merged
pairwise, the pair with the smallest merged error first, while that error stays
below ``T_merge``.

Thresholds are relative, so that the same defaults hold for any subject, scale and
voxel size: ``T_split = split_fraction × R`` where R is the largest radius of the
shell fitted to the whole subject in the first frame (about half its length),
bounded below by ``min_error_voxels`` because voxelisation alone leaves an error
of a few tenths of a voxel.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np

from .ellipsoid import EllipsoidSet, fit_ellipsoids

# Offsets to the 13 "forward" neighbours of the 26-neighbourhood: comparing every
# voxel with these finds each touching pair once.
_FORWARD_26 = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)
     if (dx, dy, dz) > (0, 0, 0)]
)


@dataclass(frozen=True)
class FitParameters:
    """Parameters of the split and merge stages.

    Attributes
    ----------
    split_fraction : float
        ``T_split`` as a fraction of the subject's largest radius in frame 1.
    merge_fraction : float
        ``T_merge`` as the same fraction (defaults to the split threshold, so that
        merged shells fit as well as the split stage demands of its leaves).
    min_error_voxels : float
        Lower bound on both thresholds, in voxels.
    max_levels : int
        Maximum depth of the split tree (the paper: about 7).
    min_points : int
        A shell with fewer than twice this many voxels is not split.
    solid : bool
        Fit the moments to each piece's solid voxels and measure D on its surface
        voxels (default), or fit to the surface voxels as the paper does (see
        `mcubed.ellipsoid`).
    """

    split_fraction: float = 0.015
    merge_fraction: float | None = None
    min_error_voxels: float = 0.6
    max_levels: int = 7
    min_points: int = 12
    solid: bool = True


@dataclass(frozen=True)
class Thresholds:
    """Absolute thresholds (voxels) derived once per sequence from `FitParameters`."""

    t_split: float
    t_merge: float

    @classmethod
    def from_subject(cls, points: np.ndarray, surface: np.ndarray, params: FitParameters) -> "Thresholds":
        """Thresholds for a subject whose first-frame voxels are ``points``."""
        whole = fit_pieces(points, surface, np.zeros(len(points), np.intp), 1, params)
        scale = float(whole.radii.max())
        t_split = max(params.split_fraction * scale, params.min_error_voxels)
        merge_fraction = params.split_fraction if params.merge_fraction is None else params.merge_fraction
        t_merge = max(merge_fraction * scale, params.min_error_voxels)
        return cls(t_split=t_split, t_merge=t_merge)


def fit_pieces(
    points: np.ndarray,
    surface: np.ndarray,
    labels: np.ndarray,
    k: int,
    params: FitParameters,
    weights: np.ndarray | None = None,
    with_errors: bool = True,
) -> EllipsoidSet:
    """Fit a shell to each of ``k`` pieces of a frame's voxels.

    Parameters
    ----------
    points : ndarray [N, 3]
        Occupied voxel coordinates.
    surface : ndarray [N] bool
        Which of them are surface voxels (D is measured on these).
    labels : ndarray [N] int
        Piece of each voxel.
    k : int
    params : FitParameters
    weights : ndarray [N], optional
        Voxels each point stands for (see `FrameVoxels.sample`).
    with_errors : bool
        Measure the fitting errors (see `fit_ellipsoids`).
    """
    if params.solid:
        if not with_errors:
            return fit_ellipsoids(points, labels, k, solid=True, weights=weights, with_errors=False)
        return fit_ellipsoids(points, labels, k, solid=True, weights=weights, error_points=points[surface],
                              error_labels=labels[surface])
    return fit_ellipsoids(points[surface], labels[surface], k,
                          weights=None if weights is None else weights[surface], with_errors=with_errors)


def split_stage(
    points: np.ndarray,
    surface: np.ndarray,
    t_split: float,
    params: FitParameters,
    labels: np.ndarray | None = None,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, EllipsoidSet]:
    """Recursively split shells whose fitting error exceeds ``t_split``.

    Parameters
    ----------
    points : ndarray [N, 3]
        Occupied voxel coordinates (voxel units).
    surface : ndarray [N] bool
        Which of them are surface voxels.
    t_split : float
        Split threshold on the fitting error D, in voxels.
    params : FitParameters
    labels : ndarray [N] int, optional
        Initial partition (default: one set). Each initial set is split on its own.
    weights : ndarray [N], optional
        Voxels each point stands for.

    Returns
    -------
    labels : ndarray [N] int
        Leaf of each voxel, in ``[0, K)``.
    ellipsoids : EllipsoidSet
        The K leaf shells.
    """
    n = len(points)
    if labels is None:
        labels = np.zeros(n, dtype=np.intp)
        k = 1
    else:
        labels = np.asarray(labels, dtype=np.intp).copy()
        k = int(labels.max()) + 1 if n else 0
    level = np.zeros(k, dtype=int)
    ell = fit_pieces(points, surface, labels, k, params, weights)
    while True:
        split = (ell.errors > t_split) & (ell.counts >= 2 * params.min_points) & (level < params.max_levels)
        if not split.any():
            break
        main_axis = ell.axes[:, :, 0]
        side = np.einsum("ni,ni->n", points - ell.centers[labels], main_axis[labels]) > 0
        new_id = np.full(k, -1, dtype=np.intp)
        n_new = int(split.sum())
        new_id[split] = np.arange(k, k + n_new)
        move = side & split[labels]
        labels = np.where(move, new_id[labels], labels)
        level = np.concatenate([level + split, level[split] + 1])
        k += n_new
        ell = fit_pieces(points, surface, labels, k, params, weights)
    return labels, ell


def adjacency(points: np.ndarray, labels: np.ndarray) -> set[tuple[int, int]]:
    """Pairs of sets whose voxels touch (26-connectivity), as (a, b) with a < b.

    Parameters
    ----------
    points : ndarray [N, 3] int-valued
        Voxel indices.
    labels : ndarray [N] int
    """
    if len(points) == 0:
        return set()
    ijk = np.asarray(points, dtype=np.int64)
    lo = ijk.min(axis=0) - 1
    ijk = ijk - lo
    shape = ijk.max(axis=0) + 2
    grid = np.full(tuple(shape), -1, dtype=np.int64)
    grid[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = labels
    pairs = []
    for off in _FORWARD_26:
        nb = ijk + off
        other = grid[nb[:, 0], nb[:, 1], nb[:, 2]]
        keep = (other >= 0) & (other != labels)
        if keep.any():
            a = labels[keep]
            b = other[keep]
            pairs.append(np.stack([np.minimum(a, b), np.maximum(a, b)], axis=1))
    if not pairs:
        return set()
    uniq = np.unique(np.concatenate(pairs), axis=0)
    return {(int(a), int(b)) for a, b in uniq}


def merge_stage(
    points: np.ndarray,
    surface: np.ndarray,
    labels: np.ndarray,
    t_merge: float,
    params: FitParameters,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, EllipsoidSet]:
    """Greedily merge touching shells while the merged fitting error stays below
    ``t_merge``, the best pair first.

    Parameters
    ----------
    points : ndarray [N, 3]
        Occupied voxel coordinates.
    surface : ndarray [N] bool
        Which of them are surface voxels.
    labels : ndarray [N] int
        Leaf of each voxel (from `split_stage`).
    t_merge : float
        Merge threshold on the merged fitting error D, in voxels.
    params : FitParameters
    weights : ndarray [N], optional
        Voxels each point stands for.

    Returns
    -------
    labels : ndarray [N] int
        Merged set of each point, renumbered to ``[0, K')`` in order of first leaf.
    ellipsoids : EllipsoidSet
    """
    labels = np.asarray(labels, dtype=np.intp)
    k = int(labels.max()) + 1 if len(labels) else 0
    order = np.argsort(labels, kind="stable")
    bounds = np.searchsorted(labels[order], np.arange(k + 1))
    members: dict[int, np.ndarray] = {i: order[bounds[i] : bounds[i + 1]] for i in range(k)}
    neighbours: dict[int, set[int]] = {i: set() for i in range(k)}
    for a, b in adjacency(points, labels):
        neighbours[a].add(b)
        neighbours[b].add(a)

    heap: list[tuple[float, int, int]] = []

    def push(pairs: list[tuple[int, int]]) -> None:
        if not pairs:
            return
        idx = [np.concatenate([members[a], members[b]]) for a, b in pairs]
        lab = np.repeat(np.arange(len(pairs)), [len(i) for i in idx])
        cat = np.concatenate(idx)
        errs = fit_pieces(points[cat], surface[cat], lab, len(pairs), params,
                          None if weights is None else weights[cat]).errors
        for (a, b), e in zip(pairs, errs):
            if e < t_merge:
                heapq.heappush(heap, (float(e), a, b))

    push(sorted((a, b) for a in neighbours for b in neighbours[a] if a < b))
    next_id = k
    while heap:
        _, a, b = heapq.heappop(heap)
        if a not in members or b not in members:
            continue  # one side was merged since this pair was scored
        c = next_id
        next_id += 1
        members[c] = np.concatenate([members.pop(a), members.pop(b)])
        nb = (neighbours.pop(a) | neighbours.pop(b)) - {a, b}
        neighbours[c] = nb
        for n in nb:
            neighbours[n] -= {a, b}
            neighbours[n].add(c)
        push([(min(n, c), max(n, c)) for n in sorted(nb)])

    # Renumber by smallest point index for a deterministic, stable order.
    groups = sorted(members.values(), key=lambda m: int(m.min()))
    new_labels = np.empty(len(labels), dtype=np.intp)
    for i, m in enumerate(groups):
        new_labels[m] = i
    return new_labels, fit_pieces(points, surface, new_labels, len(groups), params, weights)
