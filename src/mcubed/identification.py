"""Step 3 of M³: which ellipsoid paths belong to one rigid body.

Points on one rigid body keep their mutual distances. For a seed path s and
every other path k the distance curve ``d_sk(t) = |p_s(t) − p_k(t)|`` is made
relative by subtracting its mean, and its integral
``I(s, k) = mean_t |d_sk(t) − mean(d_sk)|`` (voxels) measures how far the pair is
from moving rigidly. Paths with ``I(s, k) < T_sp`` join the seed's body. The first
seed is the path nearest the subject's centre of gravity; each later seed is the
unassigned path nearest the centre of the body found last.

The paper leaves open how T_sp follows from "the statistics of the I values".
Here it is derived from the noise of the paths themselves, which is what a rigid
pair's I consists of: every path's smallest I to any other path (its most rigid
partner) is, for most paths, a rigid pair's noise level, so the median of these
minima estimates the noise, and ``T_sp = noise_factor × noise`` (bounded below by a
fraction of a voxel). A threshold from the spread of all I values would depend on
how much the subject moves, not on how noisy the paths are.

Grouping (``grouping``)
    ``"seed"`` is the paper's procedure above. Its test compares every path with
    the seed alone, so a path on a joint, which moves almost rigidly with both
    neighbours, chains two bodies together whenever it is the seed's partner, and
    a big body's far paths, whose pairwise noise is largest, may miss the seed's
    threshold. ``"linkage"`` (default) keeps the paper's I values and its
    noise-derived T_sp but groups by average linkage (UPGMA): two groups join
    while the mean I over all their cross pairs is below T_sp. A path that
    straddles a joint is then outvoted by the many pairs between the two bodies
    it touches, and one noisy pair cannot split a body. Bodies are still numbered
    as the seed strategy would find them (nearest the centre of gravity first,
    then nearest the last found body).

``curve="paper"`` reproduces the other reading of the paper, distance curves
between the mean-subtracted paths themselves (``|r_s(t) − r_k(t)|`` with
``r = p − mean(p)``), which is small for parts that translate together but not for
parts that rotate together; the default ``"distance"`` curve is invariant to any
rigid motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IDENTIFICATION_CURVES = ("distance", "paper")
GROUPINGS = ("linkage", "seed")


@dataclass(frozen=True)
class IdentifyParameters:
    """Parameters of body-part identification.

    Attributes
    ----------
    grouping : str
        ``"linkage"`` (default) or ``"seed"`` (the paper's; see module notes).
    curve : str
        ``"distance"`` (default) or ``"paper"`` (see module notes).
    noise_factor : float
        T_sp as a multiple of the estimated path noise.
    min_threshold_voxels : float
        Lower bound on T_sp in voxels.
    t_sp : float or None
        A fixed T_sp in voxels, overriding the statistics.
    """

    grouping: str = "linkage"
    curve: str = "distance"
    noise_factor: float = 3.0
    min_threshold_voxels: float = 0.25
    t_sp: float | None = None


@dataclass
class Identification:
    """Bodies found among N paths.

    Attributes
    ----------
    body_of_path : ndarray [N] int
        Body of each path, numbered in the order the bodies were found.
    seeds : list of int
        The seed path of each body.
    integrals : ndarray [N, N]
        I(j, k) for every pair (symmetric), voxels.
    t_sp : float
        The threshold used.
    """

    body_of_path: np.ndarray
    seeds: list[int]
    integrals: np.ndarray
    t_sp: float

    @property
    def n_bodies(self) -> int:
        return len(self.seeds)


def rigidity_integrals(centers: np.ndarray, curve: str = "distance") -> np.ndarray:
    """I(j, k) for all pairs of paths.

    Parameters
    ----------
    centers : ndarray [T, N, 3]
        Paths in voxel units.
    curve : str
        ``"distance"`` or ``"paper"``.

    Returns
    -------
    ndarray [N, N]
    """
    if curve == "paper":
        rel = centers - centers.mean(axis=0, keepdims=True)
        d = np.linalg.norm(rel[:, :, None] - rel[:, None, :], axis=3)
        return d.mean(axis=0)
    d = np.linalg.norm(centers[:, :, None] - centers[:, None, :], axis=3)
    return np.abs(d - d.mean(axis=0, keepdims=True)).mean(axis=0)


def threshold_from_statistics(integrals: np.ndarray, params: IdentifyParameters) -> float:
    """T_sp from the paths' own noise (see module notes)."""
    if params.t_sp is not None:
        return float(params.t_sp)
    n = integrals.shape[0]
    if n < 2:
        return params.min_threshold_voxels
    off = integrals + np.diag(np.full(n, np.inf))
    noise = float(np.median(off.min(axis=1)))
    return max(params.noise_factor * noise, params.min_threshold_voxels)


def identify_bodies(
    centers: np.ndarray,
    weights: np.ndarray,
    params: IdentifyParameters = IdentifyParameters(),
    gravity_center: np.ndarray | None = None,
) -> Identification:
    """Group paths into rigid bodies by the seed strategy of M³.

    Parameters
    ----------
    centers : ndarray [T, N, 3]
        Paths (voxel units).
    weights : ndarray [N]
        Voxel count of each ellipsoid (for the centres of gravity).
    params : IdentifyParameters
    gravity_center : ndarray [3], optional
        The subject's centre of gravity in the first frame (default: the weighted
        mean of the first-frame centres).

    Returns
    -------
    Identification
    """
    t, n, _ = centers.shape
    integrals = rigidity_integrals(centers, params.curve)
    t_sp = threshold_from_statistics(integrals, params)
    w = np.maximum(np.asarray(weights, dtype=float), 1e-9)
    first = centers[0]
    target = (w[:, None] * first).sum(0) / w.sum() if gravity_center is None else gravity_center
    groups = linkage_groups(integrals, t_sp) if params.grouping == "linkage" else None
    body = np.full(n, -1, dtype=np.intp)
    seeds: list[int] = []
    while (body < 0).any():
        free = np.flatnonzero(body < 0)
        seed = int(free[np.argmin(np.linalg.norm(first[free] - target, axis=1))])
        if groups is None:
            members = free[integrals[seed, free] < t_sp]
            members = np.union1d(members, [seed])
        else:
            members = np.flatnonzero(groups == groups[seed])
        body[members] = len(seeds)
        seeds.append(seed)
        target = (w[members, None] * first[members]).sum(0) / w[members].sum()
    return Identification(body_of_path=body, seeds=seeds, integrals=integrals, t_sp=t_sp)


def linkage_groups(integrals: np.ndarray, t_sp: float | None = None,
                   n_groups: int | None = None) -> np.ndarray:
    """Average-linkage groups of paths: those whose mean cross-pair I stays below
    ``t_sp``, or, given ``n_groups`` instead, the tree cut into that many."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    n = integrals.shape[0]
    if n < 2:
        return np.zeros(n, dtype=np.intp)
    sym = 0.5 * (integrals + integrals.T)
    np.fill_diagonal(sym, 0.0)
    tree = linkage(squareform(sym, checks=False), method="average")
    if n_groups is not None:
        return fcluster(tree, n_groups, criterion="maxclust").astype(np.intp)
    return fcluster(tree, t_sp, criterion="distance").astype(np.intp)
