"""Articulated models built from capsules, round cones and ellipsoids.

A model is a tree of rigid bodies. Every body owns a few solid primitives given in
world coordinates of the model's rest pose, and turns about its *rest joint*
relative to its parent. Forward kinematics (`ArticulatedModel.pose`) turns local
joint rotations and a root translation into one rigid transform per body and
frame, ``M[t, b]``, which maps rest-pose world coordinates of body ``b`` to world
coordinates of frame ``t``. That is the convention of `mcubed.groundtruth`: joint
``b`` in frame ``t`` is ``M[t, b] @ rest_joints[b]`` and a point ``x0`` of body
``b`` in frame 0 is at ``M[t, b] @ inv(M[0, b]) @ x0`` in frame ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

__all__ = [
    "ArticulatedModel",
    "Primitive",
    "SyntheticSequence",
    "axis_rotation",
    "rotation_angle",
]


# --------------------------------------------------------------------------- rotations
def axis_rotation(axis: int | np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation matrices about an axis by the given angles (radians, right-handed).

    Parameters
    ----------
    axis : int or array_like [3]
        World axis index (0, 1, 2) or an axis direction (normalised here).
    angle : float or ndarray [...]
        Rotation angles in radians.

    Returns
    -------
    ndarray [..., 3, 3]
    """
    if np.isscalar(axis) or np.ndim(axis) == 0:
        u = np.zeros(3)
        u[int(axis)] = 1.0
    else:
        u = np.asarray(axis, dtype=float)
        u = u / np.linalg.norm(u)
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle)[..., None, None], np.sin(angle)[..., None, None]
    k = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    # Rodrigues: R = I + sin(a) K + (1 - cos(a)) K².
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Angle (radians, in [0, π]) of rotation matrices ``r`` [..., 3, 3]."""
    tr = np.trace(r, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def _fibonacci_directions(n: int) -> np.ndarray:
    """``n`` nearly uniform unit vectors [n, 3] (deterministic, no randomness)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def _apply(m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply rigid transforms ``m`` [..., 4, 4] to one point ``p`` [3]."""
    return m[..., :3, :3] @ p + m[..., :3, 3]


# --------------------------------------------------------------------------- primitives
@dataclass
class Primitive:
    """One solid of a body, in world coordinates of the rest pose.

    Attributes
    ----------
    body : int
        Index of the body the primitive belongs to.
    kind : str
        ``"capsule"`` or ``"ellipsoid"``.
    p0, p1 : ndarray [3] or None
        Capsule: end points of the axis segment.
    radius : float
        Capsule: radius at ``p0``.
    radius1 : float or None
        Capsule: radius at ``p1`` (a round cone, the convex hull of the two end
        spheres); None means ``radius``.
    center : ndarray [3] or None
        Ellipsoid: centre.
    axes : ndarray [3, 3] or None
        Ellipsoid: rotation whose columns are the axis directions.
    radii : ndarray [3] or None
        Ellipsoid: semi-axis lengths along the columns of ``axes``.
    """

    body: int
    kind: str
    p0: np.ndarray | None = None
    p1: np.ndarray | None = None
    radius: float = 0.0
    radius1: float | None = None
    center: np.ndarray | None = None
    axes: np.ndarray | None = None
    radii: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.kind == "capsule":
            if self.p0 is None or self.p1 is None:
                raise ValueError("a capsule needs p0 and p1")
            self.p0 = np.asarray(self.p0, dtype=float).reshape(3)
            self.p1 = np.asarray(self.p1, dtype=float).reshape(3)
            self.radius = float(self.radius)
            self.radius1 = self.radius if self.radius1 is None else float(self.radius1)
            if not (self.radius > 0 and self.radius1 > 0):
                raise ValueError("capsule radii must be positive")
        elif self.kind == "ellipsoid":
            if self.center is None or self.radii is None:
                raise ValueError("an ellipsoid needs center and radii")
            self.center = np.asarray(self.center, dtype=float).reshape(3)
            self.radii = np.asarray(self.radii, dtype=float).reshape(3)
            self.axes = np.eye(3) if self.axes is None else np.asarray(self.axes, dtype=float)
            if not np.all(self.radii > 0):
                raise ValueError("ellipsoid radii must be positive")
        else:
            raise ValueError(f"unknown primitive kind {self.kind!r}")

    # Convenience constructors keep the subject definitions short.
    @classmethod
    def capsule(cls, body: int, p0, p1, radius: float, radius1: float | None = None) -> "Primitive":
        """A capsule (or a round cone when ``radius1`` differs from ``radius``)."""
        return cls(body=body, kind="capsule", p0=p0, p1=p1, radius=radius, radius1=radius1)

    @classmethod
    def ellipsoid(cls, body: int, center, radii, axes=None) -> "Primitive":
        """An ellipsoid; ``axes`` columns are its axis directions (identity if None)."""
        return cls(body=body, kind="ellipsoid", center=center, radii=radii, axes=axes)

    def transformed(self, m: np.ndarray) -> "Primitive":
        """The primitive moved by one rigid transform ``m`` [4, 4]."""
        if self.kind == "capsule":
            return replace(self, p0=_apply(m, self.p0), p1=_apply(m, self.p1))
        return replace(self, center=_apply(m, self.center), axes=m[:3, :3] @ self.axes)

    def bounds(self, transforms: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounds, optionally after rigid transforms.

        Parameters
        ----------
        transforms : ndarray [..., 4, 4] or None
            Rigid transforms applied to the primitive (None: the rest pose).

        Returns
        -------
        lo, hi : ndarray [..., 3]
        """
        m = np.eye(4) if transforms is None else np.asarray(transforms, dtype=float)
        if self.kind == "capsule":
            # A round cone is the convex hull of its two end spheres.
            a, b = _apply(m, self.p0), _apply(m, self.p1)
            lo = np.minimum(a - self.radius, b - self.radius1)
            hi = np.maximum(a + self.radius, b + self.radius1)
            return lo, hi
        c = _apply(m, self.center)
        # Half extent along world axis i is the norm of row i of R · axes · diag(radii).
        half = np.linalg.norm((m[..., :3, :3] @ self.axes) * self.radii, axis=-1)
        return c - half, c + half

    def volume(self) -> float:
        """Exact volume of the solid."""
        if self.kind == "ellipsoid":
            return float(4.0 / 3.0 * np.pi * np.prod(self.radii))
        r0, r1 = self.radius, self.radius1
        length = float(np.linalg.norm(self.p1 - self.p0))
        if length <= abs(r0 - r1):  # one end sphere swallows the other
            return float(4.0 / 3.0 * np.pi * max(r0, r1) ** 3)
        # Frustum between the two tangent circles plus the spherical caps beyond
        # them; the cone narrows towards the smaller sphere, so the tangent circles
        # sit at r·sin(a) beyond each centre along p0 → p1.
        sin_a = (r0 - r1) / length
        cos_a = np.sqrt(1.0 - sin_a * sin_a)
        rc0, rc1 = r0 * cos_a, r1 * cos_a
        h = length + (r1 - r0) * sin_a
        frustum = np.pi * h / 3.0 * (rc0 * rc0 + rc0 * rc1 + rc1 * rc1)

        def cap(r: float, height: float) -> float:
            return np.pi * height * height * (3.0 * r - height) / 3.0

        return float(frustum + cap(r0, r0 * (1.0 + sin_a)) + cap(r1, r1 * (1.0 - sin_a)))

    def signed_distance(self, x, y, z) -> np.ndarray:
        """Signed distance (negative inside) at points given by broadcastable coordinates.

        Capsules and round cones are exact; ellipsoids use the first-order
        approximation ``k0 (k0 - 1) / k1`` (exact sign and zero set, close to the
        Euclidean distance near the surface), which is all labelling needs.

        Parameters
        ----------
        x, y, z : ndarray
            World coordinates, mutually broadcastable (e.g. [nx,1,1], [1,ny,1],
            [1,1,nz] for a box of voxel centres, which keeps the work separable).

        Returns
        -------
        ndarray
            Broadcast shape of ``x``, ``y``, ``z``.
        """
        if self.kind == "capsule":
            return _round_cone_sdf(x, y, z, self.p0, self.p1, self.radius, self.radius1)
        return _ellipsoid_sdf(x, y, z, self.center, self.axes, self.radii)

    def support_points(self, directions: np.ndarray) -> np.ndarray:
        """Surface points extreme in each of the unit ``directions`` [N, 3] (rest pose).

        The fastest point of a moving rigid solid is always one of its extreme
        points, so these are the samples that speed checks need.
        """
        u = np.asarray(directions, dtype=float)
        if self.kind == "capsule":
            s0 = u @ self.p0 + self.radius
            s1 = u @ self.p1 + self.radius1
            return np.where((s0 >= s1)[:, None], self.p0 + self.radius * u, self.p1 + self.radius1 * u)
        a = self.axes * self.radii  # columns: scaled axes
        w = u @ a  # [N, 3] = A^T u
        return self.center + (w @ a.T) / np.linalg.norm(w, axis=1, keepdims=True)


def _round_cone_sdf(x, y, z, a, b, r1, r2) -> np.ndarray:
    """Exact signed distance to the convex hull of spheres (a, r1) and (b, r2).

    After Inigo Quilez's round-cone formula, rewritten with |pa|² so that the
    per-axis terms stay separable.
    """
    ba = b - a
    l2 = float(ba @ ba)
    rr = r1 - r2
    a2 = l2 - rr * rr
    if l2 <= 0.0 or a2 <= 0.0:  # degenerate: the larger end sphere contains the other
        c, r = (a, r1) if r1 >= r2 else (b, r2)
        return np.sqrt((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) - r
    il2 = 1.0 / l2
    pax, pay, paz = x - a[0], y - a[1], z - a[2]
    yv = pax * ba[0] + pay * ba[1] + paz * ba[2]  # axial coordinate times |ba|
    pa2 = pax * pax + pay * pay + paz * paz
    x2 = np.maximum(l2 * (l2 * pa2 - yv * yv), 0.0)  # |pa × ba|² · l2, clipped for rounding
    zv = yv - l2
    y2 = yv * yv * l2
    z2 = zv * zv * l2
    k = np.sign(rr) * rr * rr * x2
    d_body = (np.sqrt(x2 * a2 * il2) + yv * rr) * il2 - r1
    d = np.where(np.sign(yv) * a2 * y2 < k, np.sqrt(x2 + y2) * il2 - r1, d_body)
    return np.where(np.sign(zv) * a2 * z2 > k, np.sqrt(x2 + z2) * il2 - r2, d)


def _ellipsoid_sdf(x, y, z, c, axes, radii) -> np.ndarray:
    dx, dy, dz = x - c[0], y - c[1], z - c[2]
    k0 = 0.0
    k1 = 0.0
    for m in range(3):
        q = dx * axes[0, m] + dy * axes[1, m] + dz * axes[2, m]  # local coordinate m
        k0 = k0 + (q / radii[m]) ** 2
        k1 = k1 + (q / (radii[m] * radii[m])) ** 2
    k0 = np.sqrt(k0)
    k1 = np.sqrt(k1)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = k0 * (k0 - 1.0) / k1
    # At the exact centre the formula is 0/0; the depth there is the smallest radius.
    return np.where(k1 > 0.0, d, -float(np.min(radii)))


# --------------------------------------------------------------------------- models
@dataclass
class ArticulatedModel:
    """A tree of rigid bodies made of primitives, in its rest pose.

    Attributes
    ----------
    name : str
        Subject name (e.g. ``"human"``).
    body_names : list of str
        One name per body.
    joint_names : list of str
        Name of the joint about which each body turns relative to its parent
        (the root's is a reference point of the root body), one per body.
    parents : ndarray [B] int
        Parent body index, -1 for the root; parents come before their children.
    rest_joints : ndarray [B, 3]
        World position of each body's joint in the rest pose.
    primitives : list of Primitive
        The solids, in rest-pose world coordinates.
    up : int
        Index of the world up axis.
    """

    name: str
    body_names: list[str]
    joint_names: list[str]
    parents: np.ndarray
    rest_joints: np.ndarray
    primitives: list[Primitive]
    up: int = 2

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.rest_joints = np.asarray(self.rest_joints, dtype=float)
        b = len(self.body_names)
        if len(self.joint_names) != b or self.parents.shape != (b,) or self.rest_joints.shape != (b, 3):
            raise ValueError("body_names, joint_names, parents and rest_joints must agree in length")
        if b == 0 or self.parents[0] != -1 or np.any(self.parents[1:] < 0):
            raise ValueError("body 0 must be the only root")
        if np.any(self.parents[1:] >= np.arange(1, b)):
            raise ValueError("parents must come before their children")
        for p in self.primitives:
            if not 0 <= p.body < b:
                raise ValueError(f"primitive of unknown body {p.body}")

    @property
    def n_bodies(self) -> int:
        return len(self.body_names)

    def pose(self, local_rotations: np.ndarray, root_translation: np.ndarray) -> np.ndarray:
        """Forward kinematics.

        Parameters
        ----------
        local_rotations : ndarray [T, B, 3, 3]
            Rotation of each body relative to its parent, about its rest joint, in
            the parent's rest axes (the root's is relative to the world).
        root_translation : ndarray [T, 3]
            Displacement of the root joint from its rest position.

        Returns
        -------
        ndarray [T, B, 4, 4]
            ``M[t, b]`` maps rest-pose world coordinates of body ``b`` to frame ``t``.
        """
        r = np.asarray(local_rotations, dtype=float)
        trans = np.asarray(root_translation, dtype=float)
        n_t, n_b = r.shape[:2]
        if r.shape != (n_t, n_b, 3, 3) or n_b != self.n_bodies:
            raise ValueError(f"local_rotations must be [T, {self.n_bodies}, 3, 3], got {r.shape}")
        if trans.shape != (n_t, 3):
            raise ValueError(f"root_translation must be [{n_t}, 3], got {trans.shape}")
        g = np.empty((n_t, n_b, 3, 3))
        t = np.empty((n_t, n_b, 3))
        for b in range(n_b):  # B is small; every step is vectorised over frames
            j = self.rest_joints[b]
            p = self.parents[b]
            turned = j - r[:, b] @ j  # translation of "turn about j"
            if p < 0:
                g[:, b] = r[:, b]
                t[:, b] = turned + trans
            else:
                g[:, b] = g[:, p] @ r[:, b]
                t[:, b] = np.einsum("tij,tj->ti", g[:, p], turned) + t[:, p]
        m = np.zeros((n_t, n_b, 4, 4))
        m[..., :3, :3] = g
        m[..., :3, 3] = t
        m[..., 3, 3] = 1.0
        return m

    def sample_points(self, n_directions: int = 64) -> tuple[np.ndarray, np.ndarray]:
        """Extreme surface points of every primitive in the rest pose.

        Returns
        -------
        points : ndarray [N, 3]
        bodies : ndarray [N] int
        """
        u = _fibonacci_directions(n_directions)
        pts = [p.support_points(u) for p in self.primitives]
        bodies = np.repeat([p.body for p in self.primitives], n_directions)
        return np.concatenate(pts), bodies

    def swept_bounds(self, transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World bounds of all primitives over all frames of ``transforms`` [T, B, 4, 4]."""
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for p in self.primitives:
            plo, phi = p.bounds(transforms[:, p.body])
            lo = np.minimum(lo, plo.min(axis=0))
            hi = np.maximum(hi, phi.max(axis=0))
        return lo, hi


@dataclass
class SyntheticSequence:
    """A model moving through ``T`` frames.

    Attributes
    ----------
    model : ArticulatedModel
    body_transforms : ndarray [T, B, 4, 4]
        ``M[t, b]`` maps rest-pose world coordinates of body ``b`` to frame ``t``.
    fps : float
        Frame rate.
    local_rotations : ndarray [T, B, 3, 3] or None
        The joint rotations that produced the transforms, when known.
    root_translation : ndarray [T, 3] or None
        The root displacement that produced the transforms, when known.
    """

    model: ArticulatedModel
    body_transforms: np.ndarray
    fps: float
    local_rotations: np.ndarray | None = field(default=None, repr=False)
    root_translation: np.ndarray | None = field(default=None, repr=False)

    @property
    def n_frames(self) -> int:
        return int(self.body_transforms.shape[0])

    @property
    def joint_positions(self) -> np.ndarray:
        """World joint positions [T, B, 3]: ``M[t, b] @ rest_joints[b]``."""
        m = self.body_transforms
        return np.einsum("tbij,bj->tbi", m[..., :3, :3], self.model.rest_joints) + m[..., :3, 3]

    def relative_rotations(self) -> np.ndarray:
        """Rotation of each body relative to its parent in every frame [T, B, 3, 3].

        For the root it is the rotation relative to the world.
        """
        g = self.body_transforms[..., :3, :3]
        par = self.model.parents
        out = g.copy()
        kids = par >= 0
        out[:, kids] = np.swapaxes(g[:, par[kids]], -1, -2) @ g[:, kids]
        return out

    def point_speeds(self, n_directions: int = 64) -> np.ndarray:
        """Speed (world units per second) of every extreme surface point [T - 1, N]."""
        pts, bodies = self.model.sample_points(n_directions)
        m = self.body_transforms[:, bodies]  # [T, N, 4, 4]
        world = np.einsum("tnij,nj->tni", m[..., :3, :3], pts) + m[..., :3, 3]
        return np.linalg.norm(np.diff(world, axis=0), axis=-1) * self.fps
