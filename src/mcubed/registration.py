"""Rigid registration of each body's reference voxels to every frame (ICP).

The poses from the ellipsoid paths (`mcubed.bodies`) are only as precise as the
ellipsoids, whose voxel subsets shift a little from frame to frame. Each body's
surface voxels in the reference frame are a rigid template; registering it to a
frame's surface voxels by iterative closest points, starting from the ellipsoid
pose, gives the body's pose from all of its voxels. Correspondences farther than
a few times the median distance (voxels of a neighbouring body, a touching limb,
a phantom volume) are dropped, and the same weak pull towards the starting
rotation as in `mcubed.bodies` keeps the unobservable spin of a cylindrical limb
where the ellipsoids put it.

Frames are independent (each starts from its own ellipsoid pose), so they can be
registered in any order or in parallel with the same result.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .bodies import BodyMotion
from .parallel import map_ordered
from .progress import progress


@dataclass(frozen=True)
class RegistrationParameters:
    """Parameters of the per-frame ICP.

    Attributes
    ----------
    iterations : int
        ICP iterations per frame from the ellipsoid poses.
    refine_iterations : int
        Iterations of the second registration, after the reference labels were
        corrected (it starts from the first one's result).
    max_template_points : int
        Surface voxels per body template (evenly thinned beyond that).
    trim_factor : float
        Correspondences farther than this many median distances are dropped.
    min_trim_voxels : float
        ... but never those closer than this (voxels).
    damping : float
        Tikhonov damping of the 6×6 point-to-plane system, relative to its mean
        eigenvalue: motions the surface does not constrain (the spin of a
        cylinder, a slide along it) stay where the starting pose put them.
    """

    iterations: int = 3
    refine_iterations: int = 2
    max_template_points: int = 250
    trim_factor: float = 2.5
    min_trim_voxels: float = 1.5
    damping: float = 1e-3


@dataclass
class Templates:
    """Reference surface points of every body, concatenated body by body.

    Attributes
    ----------
    points : ndarray [P, 3]
    normals : ndarray [P, 3]
    body : ndarray [P] int (non-decreasing)
    n_bodies : int
    """

    points: np.ndarray
    normals: np.ndarray
    body: np.ndarray
    n_bodies: int

    @classmethod
    def from_labels(cls, points: np.ndarray, normals: np.ndarray, labels: np.ndarray,
                    n_bodies: int, max_points: int) -> "Templates":
        """Thin each body's surface voxels to at most ``max_points`` (evenly).

        Parameters
        ----------
        points, normals : ndarray [S, 3]
            Surface voxels of the reference frame and their normals.
        labels : ndarray [S] int
            Body of each.
        """
        pts, nrm, body = [], [], []
        for b in range(n_bodies):
            idx = np.flatnonzero(labels == b)
            if idx.size > max_points:
                idx = idx[np.linspace(0, idx.size - 1, max_points).round().astype(int)]
            pts.append(points[idx])
            nrm.append(normals[idx])
            body.append(np.full(idx.size, b))
        return cls(np.concatenate(pts), np.concatenate(nrm), np.concatenate(body), n_bodies)


class FrameSurfaces:
    """Surface voxels of every frame, with a search tree per frame built on first
    use and kept: registration, the search for missed bodies and the merge tests
    all query the same frames many times."""

    def __init__(self, points: list[np.ndarray]):
        self.points = points
        self._trees: dict[int, cKDTree] = {}

    def __len__(self) -> int:
        return len(self.points)

    def tree(self, t: int) -> cKDTree:
        tree = self._trees.get(t)
        if tree is None:
            # Built at most once per frame even when threads ask together: a
            # duplicate build would only cost time, never change a result.
            # Larger leaves than SciPy's default query surface voxels faster.
            tree = self._trees.setdefault(t, cKDTree(self.points[t], leafsize=32))
        return tree


def rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of rotation vectors ``omega`` [..., 3]."""
    from scipy.spatial.transform import Rotation

    flat = omega.reshape(-1, 3)
    return Rotation.from_rotvec(flat).as_matrix().reshape(omega.shape[:-1] + (3, 3))


def register_frame(
    templates: Templates,
    tree: cKDTree,
    rotations: np.ndarray,
    translations: np.ndarray,
    params: RegistrationParameters,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine all bodies' poses in one frame by point-to-plane ICP.

    The planes are the template's own (its normals carried by the current pose),
    so frames need no normals of their own.

    Parameters
    ----------
    templates : Templates
    tree : cKDTree
        Search tree of the frame's surface voxels.
    rotations, translations : ndarray [B, 3, 3], [B, 3]
        Starting poses.
    params : RegistrationParameters

    Returns
    -------
    rotations, translations : ndarray
        Refined poses.
    residual : ndarray [B]
        RMS point-to-plane distance of the kept correspondences (voxels).
    """
    n_b = templates.n_bodies
    p, pn, body = templates.points, templates.normals, templates.body
    counts = np.bincount(body, minlength=n_b)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    present = counts > 0
    rot = rotations.copy()
    trans = translations.copy()
    residual = np.zeros(n_b)
    target = tree.data
    if len(target) == 0 or len(p) == 0:
        return rot, trans, residual
    for _ in range(params.iterations):
        x = np.einsum("nij,nj->ni", rot[body], p) + trans[body]
        xn = np.einsum("nij,nj->ni", rot[body], pn)
        dist, idx = tree.query(x, k=1)
        y = target[idx]
        n = xn
        med = _segment_median(dist, starts, counts)
        keep = dist <= np.maximum(params.trim_factor * med, params.min_trim_voxels)[body]
        w = keep.astype(float)
        wsum = _segment_sum(w, starts, counts)
        centre = _segment_sum(w[:, None] * x, starts, counts) / np.maximum(wsum, 1e-9)[:, None]
        d = x - centre[body]
        a = np.concatenate([np.cross(d, n), n], axis=1)  # [P, 6]
        r = np.einsum("ni,ni->n", n, y - x)
        ata = _segment_sum((w[:, None, None] * a[:, :, None] * a[:, None, :]).reshape(-1, 36),
                           starts, counts).reshape(n_b, 6, 6)
        atb = _segment_sum(w[:, None] * a * r[:, None], starts, counts)
        scale = np.trace(ata, axis1=1, axis2=2) / 6.0
        ata += (params.damping * np.maximum(scale, 1e-9))[:, None, None] * np.eye(6)
        good = present & (wsum >= 6)
        delta = np.zeros((n_b, 6))
        if good.any():
            delta[good] = np.linalg.solve(ata[good], atb[good][..., None])[..., 0]
        rw = rodrigues(delta[:, :3])
        rot = np.einsum("bij,bjk->bik", rw, rot)
        trans = np.einsum("bij,bj->bi", rw, trans - centre) + centre + delta[:, 3:]
        residual = np.sqrt(_segment_sum(w * r**2, starts, counts) / np.maximum(wsum, 1e-9))
    return rot, trans, residual


def _segment_sum(values: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Sums of consecutive segments (empty segments give 0)."""
    out = np.zeros((len(counts),) + values.shape[1:])
    nz = counts > 0
    if nz.any():
        out[nz] = np.add.reduceat(values, starts[nz], axis=0)
    return out


def _segment_median(values: np.ndarray, starts: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Medians of consecutive segments (the upper middle element; 0 if empty)."""
    seg = np.repeat(np.arange(len(counts)), counts)
    order = np.lexsort((values, seg))
    out = np.zeros(len(counts))
    nz = counts > 0
    out[nz] = values[order[starts[nz] + counts[nz] // 2]]
    return out


def register_sequence(
    templates: Templates,
    surfaces: FrameSurfaces,
    initial: BodyMotion,
    params: RegistrationParameters,
    reference: int = 0,
    iterations: int | None = None,
    workers: int | None = None,
    show: bool = False,
) -> tuple[BodyMotion, np.ndarray]:
    """Refine every frame's poses (the reference frame stays the identity).

    Parameters
    ----------
    surfaces : FrameSurfaces
        Surface voxels of every frame.

    Returns
    -------
    motion : BodyMotion
    residuals : ndarray [T, B]
    """
    if iterations is not None:
        params = replace(params, iterations=iterations)
    rot = initial.rotations.copy()
    trans = initial.translations.copy()
    res = np.zeros(rot.shape[:2])
    frames = [t for t in range(len(surfaces)) if t != reference and len(surfaces.points[t])]

    def one(t: int):
        return register_frame(templates, surfaces.tree(t), rot[t], trans[t], params)

    done = progress(map_ordered(one, frames, workers), "registration", show, len(frames))
    for t, (r, tr, rs) in zip(frames, done):
        rot[t], trans[t], res[t] = r, tr, rs
    return BodyMotion(rot, trans), res
