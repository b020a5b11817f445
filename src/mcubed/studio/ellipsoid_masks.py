"""Exact silhouettes of a union of ellipsoids, by an analytic ray test per pixel.

A test and benchmark subject for the visual hull that needs no renderer: the
ray through each pixel centre (undistorted with OpenCV for distorted cameras)
is intersected with each ellipsoid in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import Camera

__all__ = ["Ellipsoid", "ellipsoid_masks", "inside_ellipsoids", "random_ellipsoids"]


@dataclass(frozen=True)
class Ellipsoid:
    """The solid ``(x − centre)ᵀ A (x − centre) ≤ 1`` with ``A = Q diag(1/r²) Qᵀ``."""

    centre: np.ndarray
    axes: np.ndarray  # [3, 3], columns are the principal directions
    radii: np.ndarray  # [3]

    @property
    def matrix(self) -> np.ndarray:
        return self.axes @ np.diag(1.0 / np.asarray(self.radii) ** 2) @ self.axes.T


def random_ellipsoids(n: int, centre, extent: float, seed: int = 0) -> list[Ellipsoid]:
    """``n`` randomly oriented ellipsoids in a cube of edge ``extent`` about ``centre``
    (radii between 5 % and 25 % of the extent)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        radii = rng.uniform(0.05, 0.25, 3) * extent
        c = np.asarray(centre, float) + rng.uniform(-0.25, 0.25, 3) * extent
        out.append(Ellipsoid(c, q, radii))
    return out


def _pixel_rays(camera: Camera) -> np.ndarray:
    """World directions [H, W, 3] of the rays through the pixel centres."""
    import cv2

    cols, rows = np.meshgrid(np.arange(camera.width, dtype=np.float64),
                             np.arange(camera.height, dtype=np.float64))
    uv = np.stack([cols, rows], axis=-1).reshape(-1, 1, 2)
    if camera.distorted:
        # Iterative undistortion: more iterations than the default for accuracy.
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        xy = cv2.undistortPoints(uv, camera.K, camera.dist, None, None, None, criteria).reshape(-1, 2)
    else:
        xy = (uv.reshape(-1, 2) - camera.K[:2, 2]) @ np.linalg.inv(camera.K[:2, :2]).T
    d = np.c_[xy, np.ones(len(xy))] @ camera.R  # Rᵀ applied to each row
    return d.reshape(camera.height, camera.width, 3)


def ellipsoid_masks(cameras: list[Camera], ellipsoids: list[Ellipsoid]) -> list[np.ndarray]:
    """The exact silhouette (bool [H, W]) of the union of ``ellipsoids`` in each camera."""
    masks = []
    for cam in cameras:
        d = _pixel_rays(cam).reshape(-1, 3)
        hit = np.zeros(len(d), dtype=bool)
        for e in ellipsoids:
            A = e.matrix
            o = cam.center - e.centre
            # (o + s d)ᵀ A (o + s d) = 1 for some s > 0.
            a = np.einsum("ni,ij,nj->n", d, A, d)
            b = 2.0 * d @ (A @ o)
            c = o @ A @ o - 1.0
            disc = b * b - 4.0 * a * c
            far = (-b + np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
            hit |= (disc >= 0) & (far > 0)
        masks.append(hit.reshape(cam.height, cam.width))
    return masks


def inside_ellipsoids(points: np.ndarray, ellipsoids: list[Ellipsoid]) -> np.ndarray:
    """Whether world points [..., 3] lie in the union of the ellipsoids."""
    points = np.asarray(points, float)
    inside = np.zeros(points.shape[:-1], dtype=bool)
    for e in ellipsoids:
        x = points - e.centre
        inside |= np.einsum("...i,ij,...j->...", x, e.matrix, x) <= 1.0
    return inside
