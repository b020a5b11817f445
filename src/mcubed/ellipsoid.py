"""Ellipsoidal shells fitted to voxel point sets by moment analysis.

The fit of M³: the centroid and the eigenvectors of the covariance of a set of
surface points give an ellipsoid's centre and rotation, its eigenvalues the radii;
the fitting error D is the mean radial distance of the points to the shell.

mcubed fits the same moments to the *solid* voxels of each piece by default and
measures D on the piece's surface voxels. Once the split stage has cut a subject,
the surface voxels of a piece are an open patch (the cut has no surface), and a
closed shell fitted to a patch degenerates into a flat disc; the solid piece keeps
an ellipsoidal shape, and its moments give the radii exactly (``sqrt(5 λ)`` for a
solid ellipsoid). The paper's surface fit stays available (``solid=False``).

Radii from moments alone are only exact for a sphere: for points spread over an
ellipsoid's surface the variance along an axis lies between r²/3 (sphere) and
r²/4 (needle), so ``sqrt(3 λ)`` underestimates elongated shapes by up to 13 %.
The radii are therefore refined by a linear least-squares fit of the shell
equation Σ (yᵢ / rᵢ)² = 1 in the principal frame, which is exact for points on an
ellipsoid and keeps the moment radii when the points are too far from an ellipsoid
for the refined fit to be one.

Everything works on many point sets at once: ``labels`` assigns each point to a
set and all sums are segment sums (`numpy.bincount`), so one call costs a fixed
number of vectorised passes whatever the number of sets.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Smallest radius (in the points' units) a fitted shell may have: a flat or
#: linear point set still gives a valid ellipsoid.
MIN_RADIUS = 0.5


@dataclass
class EllipsoidSet:
    """K ellipsoids fitted to K point sets.

    Attributes
    ----------
    centers : ndarray [K, 3]
        Centroids of the point sets.
    axes : ndarray [K, 3, 3]
        Rotation matrices whose columns are the principal axes, by decreasing
        variance (column 0 is the main inertia axis). Each is a proper rotation.
    radii : ndarray [K, 3]
        Shell radii along the columns of ``axes``.
    counts : ndarray [K]
        Number of points in each set.
    errors : ndarray [K]
        Fitting error D: mean radial distance of the points to the shell.
    """

    centers: np.ndarray
    axes: np.ndarray
    radii: np.ndarray
    counts: np.ndarray
    errors: np.ndarray

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    def take(self, index) -> "EllipsoidSet":
        """The ellipsoids at ``index`` (an index array or a boolean mask)."""
        return EllipsoidSet(
            self.centers[index], self.axes[index], self.radii[index],
            self.counts[index], self.errors[index],
        )

    @staticmethod
    def concatenate(sets: list["EllipsoidSet"]) -> "EllipsoidSet":
        """Join several sets into one, in order."""
        return EllipsoidSet(
            np.concatenate([s.centers for s in sets]).reshape(-1, 3),
            np.concatenate([s.axes for s in sets]).reshape(-1, 3, 3),
            np.concatenate([s.radii for s in sets]).reshape(-1, 3),
            np.concatenate([s.counts for s in sets]).astype(np.int64),
            np.concatenate([s.errors for s in sets]).astype(float),
        )

    @staticmethod
    def empty() -> "EllipsoidSet":
        return EllipsoidSet(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 3)),
                            np.zeros(0, np.int64), np.zeros(0))

    def quaternions(self) -> np.ndarray:
        """Orientation of each ellipsoid as a unit quaternion (w, x, y, z), w ≥ 0."""
        return rotation_to_quaternion(self.axes)

    def parameters(self) -> np.ndarray:
        """The 10 values describing each ellipsoid: centre (3), radii (3) and the
        orientation quaternion w, x, y, z (4), as [K, 10]."""
        return np.concatenate([self.centers, self.radii, self.quaternions()], axis=1)


def segment_moments(points: np.ndarray, labels: np.ndarray, k: int, weights: np.ndarray | None = None):
    """Counts, centroids and covariances of ``k`` point sets.

    Parameters
    ----------
    points : ndarray [N, 3]
    labels : ndarray [N] int
        Set of each point, in ``[0, k)``.
    k : int
    weights : ndarray [N], optional
        How many voxels each point stands for (subsampled interiors).

    Returns
    -------
    counts : ndarray [k]
        Total weight of each set.
    centers : ndarray [k, 3]
    cov : ndarray [k, 3, 3]
    """
    counts = np.bincount(labels, weights, minlength=k).astype(float)
    safe = np.maximum(counts, 1e-12)
    # Coordinates as contiguous rows [3, N]: every sum below reads one.
    rows = np.ascontiguousarray(np.asarray(points).T)
    pw = rows if weights is None else rows * weights
    centers = np.stack([np.bincount(labels, pw[i], k) for i in range(3)], axis=1) / safe[:, None]
    # Second moments about the centroid (subtracting the centroid first keeps the
    # sums well conditioned for far-off grids).
    d = rows - centers.T[:, labels]
    dw = d if weights is None else d * weights
    cov = np.empty((k, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            s = np.bincount(labels, d[i] * dw[j], k) / safe
            cov[:, i, j] = s
            cov[:, j, i] = s
    return np.rint(counts).astype(np.int64), centers, cov


def fit_ellipsoids(
    points: np.ndarray,
    labels: np.ndarray,
    k: int,
    solid: bool = False,
    error_points: np.ndarray | None = None,
    error_labels: np.ndarray | None = None,
    refine: bool = True,
    weights: np.ndarray | None = None,
    with_errors: bool = True,
) -> EllipsoidSet:
    """Fit one ellipsoidal shell to each of ``k`` point sets by moment analysis.

    Parameters
    ----------
    points : ndarray [N, 3]
        Voxel centres, in any consistent unit.
    labels : ndarray [N] int
        Set of each point, in ``[0, k)``; empty sets give zero-count ellipsoids.
    k : int
        Number of sets.
    solid : bool
        ``points`` fill the sets' volumes (radii ``sqrt(5 λ)``, exact for a solid
        ellipsoid, and exact for a piece cut off a solid too) rather than cover
        their surfaces (radii ``sqrt(3 λ)``, refined as in the module notes).
    error_points, error_labels : ndarray, optional
        The points on which the fitting error D is measured (default: ``points``).
        For solid sets these are the surface voxels: D is the distance of the
        surface to the shell.
    refine : bool
        Refine surface-fit radii by the least-squares shell fit.
    weights : ndarray [N], optional
        How many voxels each point stands for.
    with_errors : bool
        Measure D (else the errors are 0; for intermediate fits whose errors
        nobody reads).

    Returns
    -------
    EllipsoidSet
        ``counts`` are the numbers of ``points`` per set.
    """
    labels = np.asarray(labels, dtype=np.intp)
    counts, centers, cov = segment_moments(points, labels, k, weights)
    evals, evecs = np.linalg.eigh(cov)  # ascending
    evals = evals[:, ::-1].clip(min=0.0)
    axes = evecs[:, :, ::-1].copy()
    # A right-handed frame, so that axes is a rotation.
    flip = np.linalg.det(axes) < 0
    axes[flip, :, 2] *= -1
    radii = np.sqrt((5.0 if solid else 3.0) * evals)
    if not solid and refine:
        local = np.einsum("nij,ni->nj", axes[labels], points - centers[labels])
        radii = _refine_radii(local, labels, k, radii)
    radii = np.maximum(radii, MIN_RADIUS)
    if not with_errors:
        return EllipsoidSet(centers, axes, radii, counts, np.zeros(k))
    if error_points is None:
        error_points, error_labels = points, labels
    else:
        error_labels = np.asarray(error_labels, dtype=np.intp)
    errors = fitting_error(centers, axes, radii, error_points, error_labels)
    return EllipsoidSet(centers, axes, radii, counts, errors)


def fitting_error(centers, axes, radii, points, labels) -> np.ndarray:
    """Fitting error D of each shell: mean radial distance of its points to it.

    Sets without points get an error of 0.
    """
    k = centers.shape[0]
    local = np.einsum("nij,ni->nj", axes[labels], points - centers[labels])
    dist = radial_distance(local, radii[labels])
    return np.bincount(labels, dist, k) / np.maximum(np.bincount(labels, minlength=k), 1)


def _refine_radii(local: np.ndarray, labels: np.ndarray, k: int, radii: np.ndarray) -> np.ndarray:
    """Least-squares solution of Σ wᵢ yᵢ² = 1 for w = 1 / r², per set."""
    sq = local * local
    ata = np.empty((k, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            s = np.bincount(labels, sq[:, i] * sq[:, j], k)
            ata[:, i, j] = s
            ata[:, j, i] = s
    atb = np.stack([np.bincount(labels, sq[:, i], k) for i in range(3)], axis=1)
    ok = np.linalg.cond(ata) < 1e10
    w = np.zeros((k, 3))
    if ok.any():
        w[ok] = np.linalg.solve(ata[ok], atb[ok][..., None])[..., 0]
    valid = ok & np.all(w > 0, axis=1)
    refined = radii.copy()
    refined[valid] = 1.0 / np.sqrt(w[valid])
    # The refined fit is trusted only where it stays near the moment estimate;
    # far from it the set is not ellipsoidal and the moments are more robust.
    ratio = refined / np.maximum(radii, 1e-9)
    bad = ~np.all((ratio > 0.7) & (ratio < 1.5), axis=1)
    refined[bad] = radii[bad]
    return refined


def radial_distance(local: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Distance from points to a shell along the ray from its centre.

    Parameters
    ----------
    local : ndarray [N, 3]
        Points in the ellipsoid's principal frame.
    radii : ndarray [N, 3] or [3]
        Shell radii for each point.
    """
    norm = np.sqrt(np.einsum("ni,ni->n", local, local))
    scaled = np.sqrt(np.einsum("ni,ni->n", local / radii, local / radii))
    # Point at |y|, shell at |y| / scaled along the same ray.
    return np.abs(norm - norm / np.maximum(scaled, 1e-12))


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), w ≥ 0, of rotation matrices [..., 3, 3]."""
    from scipy.spatial.transform import Rotation

    shape = rot.shape[:-2]
    if rot.size == 0:
        return np.zeros(shape + (4,))
    xyzw = Rotation.from_matrix(rot.reshape(-1, 3, 3)).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    wxyz[wxyz[:, 0] < 0] *= -1
    return wxyz.reshape(shape + (4,))
