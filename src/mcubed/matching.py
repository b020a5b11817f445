"""Step 2 of M³: ellipsoid correspondences between frames, linked into paths.

Two methods, both keeping every frame at the first frame's ellipsoid count:

``"paper"``
    As in M³: every frame is split on its own (step 1); each ellipsoid of frame
    t−1 is mapped to the frame-t ellipsoid that minimises centre distance plus
    difference in voxel-subset size; a frame-t ellipsoid that receives two is split
    and the matching repeated; a frame-t ellipsoid that receives none is merged
    into its closest matched neighbour.

``"track"`` (default)
    The frame-t voxels are partitioned among the frame-(t−1) ellipsoids moved by
    their own velocity (each voxel to the ellipsoid in which it lies relatively
    deepest, i.e. with the smallest normalised radius ``sqrt(Σ (yᵢ/rᵢ)²)``), and
    each ellipsoid is refitted to its voxels, a few times (a hard-assignment EM).
    Independent splits of consecutive frames cut a moving subject in different
    places, so the paper's matched centres jump by a fraction of a shell's size
    from frame to frame; partitioning each frame with the previous frame's shells
    keeps each ellipsoid on the same piece of the subject and its path smooth,
    which is what identification (step 3) measures. It also costs one partition
    per frame instead of a full split tree and repairs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from .ellipsoid import EllipsoidSet
from .fitting import FitParameters, fit_pieces, split_stage

MATCH_DISTANCES = ("euclidean", "mahalanobis")
MATCHING_METHODS = ("track", "paper")


@dataclass(frozen=True)
class MatchParameters:
    """Parameters of the matching stage.

    Attributes
    ----------
    method : str
        ``"track"`` or ``"paper"`` (see module notes).
    iterations : int
        Partition/refit rounds per frame (``"track"``).
    size_weight : float
        Weight of the relative voxel-count difference against the centre distance
        (in units of the mean shell radius) in the ``"paper"`` matching cost.
    velocity_damping : float
        Fraction of the last frame's velocity used to predict the next position.
    distance : str
        Centre distance of the ``"paper"`` matching: ``"euclidean"`` as in the
        paper (over the mean shell radius), or ``"mahalanobis"``, the paper's
        future work: each new centre measured in the shape of the previous
        ellipsoid (its radii along its axes), so a long limb's shell is matched
        along its length more readily than across it.
    predict : bool
        In the ``"paper"`` matching, compare the new ellipsoids with the
        previous ones moved on by their damped velocity, so that fast limbs do
        not swap (the paper compares with the previous positions).
    """

    method: str = "track"
    iterations: int = 3
    size_weight: float = 1.0
    velocity_damping: float = 0.7
    distance: str = "euclidean"
    predict: bool = False


@dataclass
class Paths:
    """The tracked ellipsoids of a sequence: one path per ellipsoid.

    Attributes
    ----------
    centers : ndarray [T, N, 3]
    axes : ndarray [T, N, 3, 3]
    radii : ndarray [T, N, 3]
    counts : ndarray [T, N]
        Voxels assigned to each ellipsoid per frame.
    errors : ndarray [T, N]
        Fitting error D per frame.
    splits, merges : ndarray [T]
        Repairs made per frame (``"paper"`` matching), and for the report the count of
        ellipsoids the split stage produced before repair, ``raw_counts`` [T].
    """

    centers: np.ndarray
    axes: np.ndarray
    radii: np.ndarray
    counts: np.ndarray
    errors: np.ndarray
    splits: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    merges: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    raw_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, int))

    @property
    def n_frames(self) -> int:
        return int(self.centers.shape[0])

    @property
    def n_paths(self) -> int:
        return int(self.centers.shape[1])

    def frame(self, t: int) -> EllipsoidSet:
        return EllipsoidSet(self.centers[t], self.axes[t], self.radii[t], self.counts[t], self.errors[t])

    @staticmethod
    def stack(frames: list[EllipsoidSet], splits=None, merges=None, raw_counts=None) -> "Paths":
        t = len(frames)
        z = np.zeros(t, int)
        return Paths(
            centers=np.stack([f.centers for f in frames]),
            axes=np.stack([f.axes for f in frames]),
            radii=np.stack([f.radii for f in frames]),
            counts=np.stack([f.counts for f in frames]),
            errors=np.stack([f.errors for f in frames]),
            splits=z if splits is None else np.asarray(splits),
            merges=z if merges is None else np.asarray(merges),
            raw_counts=np.full(t, len(frames[0])) if raw_counts is None else np.asarray(raw_counts),
        )


def normalised_radius(points: np.ndarray, ell: EllipsoidSet) -> np.ndarray:
    """``sqrt(Σ (yᵢ/rᵢ)²)`` of every point in every ellipsoid, [N_points, K]."""
    d = points[:, None, :] - ell.centers[None, :, :]
    local = np.einsum("nkj,kji->nki", d, ell.axes)
    local /= ell.radii[None, :, :]
    return np.sqrt(np.einsum("nki,nki->nk", local, local))


#: Added to the depth of a point in an ellipsoid of another group: far beyond any
#: real depth, small enough to leave those depths exact in double precision.
_OTHER_GROUP = 1e12


def assign(points: np.ndarray, ell: EllipsoidSet, point_group: np.ndarray | None = None,
           ell_group: np.ndarray | None = None, origin: np.ndarray | None = None,
           cache: dict | None = None) -> np.ndarray:
    """Index of the ellipsoid in which each point lies relatively deepest.

    The squared normalised radius ``(x − c)ᵀ A (x − c)`` with
    ``A = R diag(1/r²) Rᵀ`` is a linear function of the ten monomials of x of
    degree ≤ 2, so all points against all ellipsoids is one matrix product
    (points are centred first so the monomials stay small and the cancellation
    harmless). With ``point_group`` and ``ell_group``, a point is only given to an
    ellipsoid of its own group.

    ``origin`` (default: the ellipsoids' mean centre) is where the points are
    centred; a caller that assigns the same points again and again (the rounds
    of `track_frame`) fixes it and passes the same ``cache`` dict each time, so
    the monomials are built once.
    """
    n, k = len(points), len(ell)
    label = np.full(n, -1, dtype=np.intp)
    if n == 0 or k == 0:
        return label
    if origin is None:
        origin = ell.centers.mean(axis=0)
    x = None  # the centred points, needed only for monomials not cached
    c = ell.centers - origin
    a = np.einsum("kij,kj,klj->kil", ell.axes, 1.0 / ell.radii**2, ell.axes)
    ac = np.einsum("kij,kj->ki", a, c)
    coef = [
        a[:, [0, 1, 2], [0, 1, 2]],
        2.0 * a[:, [0, 0, 1], [1, 2, 2]],
        -2.0 * ac,
        np.einsum("ki,ki->k", c, ac)[:, None],
    ]
    if point_group is not None:
        # Groups as more monomials: a point's own-group indicator times a huge
        # penalty for the ellipsoids of other groups (exact zeros elsewhere).
        groups = np.unique(ell_group)
        coef.append(np.where(ell_group[:, None] == groups[None, :], 0.0, _OTHER_GROUP))
    coef = np.concatenate(coef, axis=1)  # [K, 10 + groups]
    n_mono = coef.shape[1]
    # Blocks of about 32k depths (256 kB): each is reduced by argmin while still
    # in cache (a fifth faster than one block for all points).
    chunk = max(1, (1 << 15) // k)
    for s in range(0, n, chunk):
        mono = None if cache is None else cache.get(s)
        if mono is None:
            if x is None:
                x = points - origin
            # The monomials are built as rows (contiguous), then used transposed:
            # joining [N, 3] blocks column-wise costs NumPy ten times as much.
            xs = np.ascontiguousarray(x[s : s + chunk].T)
            mono = np.empty((n_mono, xs.shape[1]))
            np.multiply(xs, xs, out=mono[0:3])
            np.multiply(xs[0], xs[1], out=mono[3])
            np.multiply(xs[0], xs[2], out=mono[4])
            np.multiply(xs[1], xs[2], out=mono[5])
            mono[6:9] = xs
            mono[9] = 1.0
            if point_group is not None:
                mono[10:] = point_group[None, s : s + chunk] == groups[:, None]
            if cache is not None:
                cache[s] = mono
        label[s : s + chunk] = np.argmin(mono.T @ coef.T, axis=1)
    return label


def align_axes(reference: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Permute and flip the columns of ``axes`` [K, 3, 3] to best match ``reference``.

    Eigenvectors come in no particular sign and, for nearly equal eigenvalues, in no
    stable order; matching them to the previous frame keeps each ellipsoid's radii
    attached to the same material direction.
    """
    dots = np.einsum("kia,kib->kab", reference, axes)  # [K, ref col, new col]
    perms = np.array([(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)])
    # Score of each permutation: how well new column perm[i] matches reference column i.
    score = np.abs(dots[:, np.arange(3)[None, :], perms]).sum(axis=2)  # [K, 6]
    best = perms[np.argmax(score, axis=1)]  # [K, 3]
    k_idx = np.arange(len(axes))[:, None]
    out = axes[k_idx, :, best].transpose(0, 2, 1)
    sign = np.sign(np.einsum("kia,kia->ka", reference, out))
    sign[sign == 0] = 1
    out = out * sign[:, None, :]
    # Keep proper rotations (a flip of an odd number of columns mirrors the frame).
    det = np.linalg.det(out)
    out[det < 0, :, 2] *= -1
    return out


def track_frame(
    points: np.ndarray,
    surface: np.ndarray,
    predicted: EllipsoidSet,
    fit: FitParameters,
    params: MatchParameters,
    radii: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    point_group: np.ndarray | None = None,
    ell_group: np.ndarray | None = None,
) -> tuple[np.ndarray, EllipsoidSet]:
    """Partition one frame's voxels among predicted ellipsoids and refit them.

    Parameters
    ----------
    points, surface : ndarray
        The frame's occupied voxels and which are on its surface.
    predicted : EllipsoidSet
        The previous frame's ellipsoids moved to where they are expected.
    fit, params : FitParameters, MatchParameters
    radii : ndarray [K, 3], optional
        Fixed radii (default: those of ``predicted``). A rigid piece does not change
        size; refitting radii each frame would let a shell that takes a few voxels
        of a neighbour grow and take more.
    weights : ndarray [N], optional
        Voxels each point stands for.
    point_group, ell_group : ndarray, optional
        Independent sets tracked together: points only go to ellipsoids of their
        own group (see `assign`).

    Returns
    -------
    labels : ndarray [N] int
        Ellipsoid of each voxel.
    ellipsoids : EllipsoidSet
        The refitted ellipsoids, in the order of ``predicted``. An ellipsoid that
        receives too few voxels keeps its predicted pose (it is hidden, e.g. by
        contact with another part, and reappears when the contact ends).
    """
    radii = predicted.radii if radii is None else radii
    ell = predicted
    k = len(ell)
    labels = np.zeros(len(points), dtype=np.intp)
    rounds = max(1, params.iterations)
    before = None
    # The same points every round: their monomials are built once (`assign`).
    origin = predicted.centers.mean(axis=0)
    cache: dict = {}
    for i in range(rounds):
        labels = assign(points, ell, point_group=point_group, ell_group=ell_group, origin=origin, cache=cache)
        # Labels as in the round before give the same fit, and every later
        # round would repeat it (a set tracked with one ellipsoid, always):
        # this round is the last.
        last = i == rounds - 1 or (before is not None and np.array_equal(labels, before))
        fitted = fit_pieces(points, surface, labels, k, fit, weights, with_errors=last)
        axes = align_axes(ell.axes, fitted.axes)
        new = EllipsoidSet(fitted.centers, axes, radii, fitted.counts, fitted.errors)
        lost = fitted.counts < max(4, fit.min_points // 2)
        if lost.any():
            new = _keep(new, ell, lost)
        ell = new
        if last:
            break
        before = labels
    return labels, ell


def _keep(fitted: EllipsoidSet, fallback: EllipsoidSet, mask: np.ndarray) -> EllipsoidSet:
    out = fitted.take(slice(None))
    out.centers = out.centers.copy()
    out.axes = out.axes.copy()
    out.radii = out.radii.copy()
    out.errors = out.errors.copy()
    out.centers[mask] = fallback.centers[mask]
    out.axes[mask] = fallback.axes[mask]
    out.radii[mask] = fallback.radii[mask]
    out.errors[mask] = fallback.errors[mask]
    return out


def predict(prev: EllipsoidSet, before: EllipsoidSet | None, damping: float) -> EllipsoidSet:
    """Move the previous ellipsoids on by their damped last velocity."""
    if before is None:
        return prev
    out = prev.take(slice(None))
    out.centers = prev.centers + damping * (prev.centers - before.centers)
    return out


def match_frame_paper(
    points: np.ndarray,
    surface: np.ndarray,
    prev: EllipsoidSet,
    t_split: float,
    fit: FitParameters,
    params: MatchParameters,
    weights: np.ndarray | None = None,
    before: EllipsoidSet | None = None,
) -> tuple[np.ndarray, EllipsoidSet, int, int, int]:
    """The paper's matching of a freshly split frame to the previous frame.

    ``before`` (the ellipsoids of the frame before ``prev``) gives the velocity
    for ``params.predict``.

    Returns
    -------
    labels : ndarray [N] int
        Ellipsoid of each voxel, numbered as ``prev``.
    ellipsoids : EllipsoidSet
        One per ellipsoid of ``prev``, in its order.
    raw, n_splits, n_merges : int
        Ellipsoids from the split stage, and the repairs made.
    """
    labels, ell = split_stage(points, surface, t_split, fit, weights=weights)
    raw = len(ell)
    n_prev = len(prev)
    scale = float(np.mean(prev.radii)) or 1.0
    n_splits = n_merges = 0
    if params.predict and before is not None:
        prev = predict(prev, before, params.velocity_damping)

    for _ in range(4 * n_prev):
        cost = match_cost(prev, ell, scale, params.size_weight, params.distance)
        target = np.argmin(cost, axis=1)
        hits = np.bincount(target, minlength=len(ell))
        dup = np.flatnonzero(hits > 1)
        splittable = dup[ell.counts[dup] >= 2 * fit.min_points]
        if splittable.size == 0:
            break
        # Split the duplicate target that the most previous ellipsoids claim.
        j = int(splittable[np.argmax(hits[splittable])])
        labels, ell = _split_one(points, surface, labels, ell, j, fit, weights)
        n_splits += 1
    cost = match_cost(prev, ell, scale, params.size_weight, params.distance)
    # One-to-one assignment; any previous ellipsoid still left over (duplicates
    # that could not be split) keeps its last shape.
    rows, cols = linear_sum_assignment(cost)
    mapping = np.full(len(ell), -1, dtype=np.intp)
    mapping[cols] = rows
    unmatched = np.flatnonzero(mapping < 0)
    if unmatched.size:
        # Missing correspondences: merge into the closest matched ellipsoid.
        matched = np.flatnonzero(mapping >= 0)
        d = np.linalg.norm(ell.centers[unmatched, None] - ell.centers[None, matched], axis=2)
        into = matched[np.argmin(d, axis=1)]
        for u, m in zip(unmatched, into):
            mapping[u] = mapping[m]
        n_merges = int(unmatched.size)
    new_labels = mapping[labels]
    out = fit_pieces(points, surface, new_labels, n_prev, fit, weights)
    out.axes = align_axes(prev.axes, out.axes)
    missing = out.counts == 0
    if missing.any():
        out = _keep(out, prev, missing)
    return new_labels, out, raw, n_splits, n_merges


def match_cost(prev: EllipsoidSet, cur: EllipsoidSet, scale: float, size_weight: float,
               distance: str = "euclidean") -> np.ndarray:
    """Cost [P, C] of matching previous ellipsoid p with current c: the centre
    distance (over ``scale``, or in the shape of p for ``"mahalanobis"``) plus
    ``size_weight`` times the relative difference of their voxel counts."""
    offset = cur.centers[None] - prev.centers[:, None]  # [P, C, 3]
    if distance == "mahalanobis":
        # In p's frame, axis by axis over its radii: 1 on its shell.
        local = np.einsum("pci,pij->pcj", offset, prev.axes) / np.maximum(prev.radii, 1e-6)[:, None, :]
        dist = np.linalg.norm(local, axis=2)
    else:
        dist = np.linalg.norm(offset, axis=2) / scale
    a = prev.counts[:, None].astype(float)
    b = cur.counts[None, :].astype(float)
    size = np.abs(a - b) / np.maximum(np.maximum(a, b), 1.0)
    return dist + size_weight * size


def _split_one(points, surface, labels, ell, j, fit, weights):
    """Split ellipsoid ``j`` by the plane through its centre orthogonal to its main axis."""
    k = len(ell)
    sel = labels == j
    side = (points[sel] - ell.centers[j]) @ ell.axes[j][:, 0] > 0
    idx = np.flatnonzero(sel)[side]
    labels = labels.copy()
    labels[idx] = k
    return labels, fit_pieces(points, surface, labels, k + 1, fit, weights)
