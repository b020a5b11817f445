"""Analytic shapes and motions shared by the per-stage unit tests."""

from __future__ import annotations

import numpy as np

from mcubed.bodies import BodyMotion
from mcubed.registration import FrameSurfaces, Templates
from mcubed.surface import frame_voxels


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random proper rotation matrix."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def axis_angle(axis, degrees: float) -> np.ndarray:
    """Rotation matrix of ``degrees`` about ``axis``."""
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, dtype=float)
    return Rotation.from_rotvec(np.deg2rad(degrees) * axis / np.linalg.norm(axis)).as_matrix()


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


def ellipsoid_surface_points(radii, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform by area on an axis-aligned ellipsoid's surface.

    Directions uniform on the sphere are mapped to the ellipsoid and accepted
    with probability proportional to the local area stretch of that map
    (rejection sampling), which makes them uniform by area.
    """
    a, b, c = (float(r) for r in radii)
    out = []
    g_max = max(b * c, a * c, a * b)
    while sum(len(o) for o in out) < n:
        u = rng.normal(size=(4 * n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        g = np.sqrt((b * c * u[:, 0]) ** 2 + (a * c * u[:, 1]) ** 2 + (a * b * u[:, 2]) ** 2)
        keep = rng.random(len(u)) < g / g_max
        out.append(u[keep] * np.array([a, b, c]))
    return np.concatenate(out)[:n]


def box_surface_points(size, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform by area on the surface of an axis-aligned box centred at 0."""
    size = np.asarray(size, dtype=float)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]]) * 2
    face_axis = rng.choice(3, size=n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * size
    sign = np.where(rng.random(n) < 0.5, -0.5, 0.5)
    p[np.arange(n), face_axis] = sign * size[face_axis]
    return p


def voxelize_ellipsoids(shape, ellipsoids) -> tuple[np.ndarray, np.ndarray]:
    """Solid voxelisation of posed ellipsoids on a grid of unit voxels.

    Parameters
    ----------
    shape : tuple of int
    ellipsoids : list of (centre [3], rotation [3, 3] (columns = axes), radii [3])

    Returns
    -------
    occupancy : ndarray bool [X, Y, Z]
        Voxel centres inside any ellipsoid.
    label : ndarray int [X, Y, Z]
        The ellipsoid each voxel lies relatively deepest in (-1 outside all).
    """
    ijk = np.indices(shape).reshape(3, -1).T.astype(float)
    best = np.full(len(ijk), np.inf)
    label = np.full(len(ijk), -1)
    for k, (c, rot, radii) in enumerate(ellipsoids):
        local = (ijk - np.asarray(c, float)) @ np.asarray(rot, float) / np.asarray(radii, float)
        q = np.einsum("ni,ni->n", local, local)
        better = (q <= 1.0) & (q < best)
        best[better] = q[better]
        label[better] = k
    return (label >= 0).reshape(shape), label.reshape(shape)


def voxel_points(occupancy: np.ndarray, label: np.ndarray | None = None):
    """Occupied voxels of a volume as the fitting stages take them.

    Returns points [N, 3] float (flatnonzero order), surface [N] bool and, when
    ``label`` is given, the label of each point.
    """
    fv = frame_voxels(occupancy)
    points = fv.occupied.astype(float)
    if label is None:
        return points, fv.surface
    return points, fv.surface, label[tuple(fv.occupied.astype(np.int64).T)]


def purity(pred: np.ndarray, true: np.ndarray) -> float:
    """Fraction of points whose predicted group's majority true label is theirs."""
    good = 0
    for g in np.unique(pred):
        good += np.bincount(true[pred == g]).max()
    return good / len(pred)


def pivot_scene_surfaces(volumes: list[np.ndarray], pivot_x: float):
    """Templates (body 0 below ``pivot_x`` in x, body 1 from it on) and every
    frame's surface voxels, for scenes of a fixed block and a limb turning about
    a pivot (tests of `mcubed.tracking` and `mcubed.articulation`)."""
    fv0 = frame_voxels(volumes[0])
    surf = fv0.occupied[fv0.surface].astype(float)
    labels = (surf[:, 0] >= pivot_x - 0.5).astype(int)
    templates = Templates.from_labels(surf, fv0.surface_normals(), labels, 2, 400)
    surfaces = FrameSurfaces([fv.occupied[fv.surface].astype(float) for fv in map(frame_voxels, volumes)])
    return templates, surfaces


def pivot_scene_motion(limb: np.ndarray, pivot: np.ndarray) -> BodyMotion:
    """Poses of a `pivot_scene_surfaces` scene: the block still, the limb turned
    by ``limb`` [T, 3, 3] about ``pivot``."""
    frames = len(limb)
    rot = np.tile(np.eye(3), (frames, 2, 1, 1))
    trans = np.zeros((frames, 2, 3))
    rot[:, 1] = limb
    trans[:, 1] = pivot - np.einsum("tij,j->ti", limb, pivot)
    return BodyMotion(rot, trans)
