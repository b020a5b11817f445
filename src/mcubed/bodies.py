"""Rigid motion of the identified bodies.

A body's pose in frame t relative to the reference frame is the rotation and
translation that best carry its tracked ellipsoids from the reference frame to
frame t: a weighted Kabsch (orthogonal Procrustes) fit on

* the ellipsoid centres about the body's centroid (weight: voxel count), and
* the ellipsoid axes, each weighted by how well its direction is defined: an axis
  whose radius differs little from another's can turn freely in their plane
  (the two minor axes of a limb), so it gets a weight near zero;
* plus a small pull towards the previous frame's rotation, which fixes the one
  rotation the data cannot see (the spin of a cylindrical limb about its axis)
  to "no spin" instead of noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .matching import Paths


@dataclass
class BodyMotion:
    """Rigid poses of B bodies over T frames.

    Attributes
    ----------
    rotations : ndarray [T, B, 3, 3]
        Rotation of each body from the reference frame.
    translations : ndarray [T, B, 3]
        So that a point x of body b in the reference frame is at
        ``rotations[t, b] @ x + translations[t, b]`` in frame t (voxel units).
    """

    rotations: np.ndarray
    translations: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.rotations.shape[0])

    def apply(self, t: int, b: int, x: np.ndarray) -> np.ndarray:
        """Move reference-frame points ``x`` [..., 3] of body ``b`` to frame ``t``."""
        return x @ self.rotations[t, b].T + self.translations[t, b]

    def matrices(self) -> np.ndarray:
        """The poses as 4×4 homogeneous matrices [T, B, 4, 4]."""
        t, b = self.rotations.shape[:2]
        m = np.zeros((t, b, 4, 4))
        m[..., :3, :3] = self.rotations
        m[..., :3, 3] = self.translations
        m[..., 3, 3] = 1.0
        return m


def kabsch(h: np.ndarray) -> np.ndarray:
    """The rotations R minimising Σ w |R a − b|² given ``h = Σ w b aᵀ`` [..., 3, 3].

    (a: reference vectors, b: current vectors; the maximiser of trace(Rᵀ h).)
    """
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    d[d == 0] = 1.0
    fix = np.ones(h.shape[:-2] + (3,))
    fix[..., 2] = d
    return (u * fix[..., None, :]) @ vt


def frame_turns(rotations: np.ndarray, parents: np.ndarray, bodies: np.ndarray | None = None) -> np.ndarray:
    """Angles [T-1, n] (radians) by which ``bodies`` (default: all) turn relative
    to their parents (the world for a root) between consecutive frames, from
    rotations [T, B, 3, 3]."""
    parents = np.asarray(parents)
    b = np.arange(len(parents)) if bodies is None else np.asarray(bodies)
    rel = rotations[:, b].copy()
    child = parents[b] >= 0
    rel[:, child] = np.einsum("tbji,tbjk->tbik", rotations[:, parents[b[child]]], rotations[:, b[child]])
    step = np.einsum("tbji,tbjk->tbik", rel[:-1], rel[1:])
    return np.arccos(np.clip((np.trace(step, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))


def axis_weights(radii: np.ndarray) -> np.ndarray:
    """How well each principal axis direction is defined, from the radii [..., 3].

    An axis is defined by how different its radius is from both others.
    """
    r = np.maximum(radii, 1e-9)
    w = np.empty_like(r)
    for i in range(3):
        j, k = [a for a in range(3) if a != i]
        w[..., i] = np.minimum(np.abs(r[..., i] - r[..., j]), np.abs(r[..., i] - r[..., k])) / r.max(-1)
    return w


def body_motion(
    paths: Paths,
    body_of_path: np.ndarray,
    n_bodies: int,
    reference: int = 0,
    prior_weight: float = 0.05,
) -> BodyMotion:
    """Rigid pose of every body in every frame from its ellipsoid paths.

    Parameters
    ----------
    paths : Paths
        Tracked ellipsoids (voxel units).
    body_of_path : ndarray [N] int
        Body of each path (-1: none).
    n_bodies : int
    reference : int
        The frame in which every pose is the identity.
    prior_weight : float
        Weight of the previous frame's rotation relative to the body's total
        data weight.

    Returns
    -------
    BodyMotion
    """
    t_count = paths.n_frames
    rot = np.tile(np.eye(3), (t_count, n_bodies, 1, 1))
    trans = np.zeros((t_count, n_bodies, 3))
    # The data term of every body in every frame first; only the pull towards
    # the previous frame's rotation is sequential, and it is taken for all
    # bodies at once, frame after frame.
    bodies, data, lams, cbars, cbar0s = [], [], [], [], []
    for b in range(n_bodies):
        ids = np.flatnonzero(body_of_path == b)
        if ids.size == 0:
            continue
        w_c = paths.counts[reference, ids].astype(float)
        w_c = w_c / max(w_c.sum(), 1e-9)
        c0 = paths.centers[reference, ids]
        cbar0 = w_c @ c0
        a0 = paths.axes[reference, ids]  # [n, 3, 3], columns are axes
        w_ax = axis_weights(paths.radii[reference, ids]) * w_c[:, None]  # [n, 3]
        arm0 = c0 - cbar0
        # Scale the axis terms like the centre terms: an axis is a unit vector,
        # a centre offset is as long as the body.
        length = float(np.sqrt(w_c @ (arm0**2).sum(1))) if ids.size > 1 else 0.0
        ax_scale = max(float(paths.radii[reference, ids].max()), length, 1.0)
        data_weight = float(w_c @ (arm0**2).sum(1) + (w_ax.sum() * ax_scale**2))
        # Contiguous, so the sums over the paths run as they do frame by frame.
        ct = np.ascontiguousarray(paths.centers[:, ids])  # [T, n, 3]
        cbar = w_c @ ct  # [T, 3]
        h = np.einsum("n,tni,nj->tij", w_c, ct - cbar[:, None], arm0)
        h += ax_scale**2 * np.einsum("nk,tnik,njk->tij", w_ax, np.ascontiguousarray(paths.axes[:, ids]), a0)
        bodies.append(b)
        data.append(h)
        lams.append(prior_weight * max(data_weight, 1e-9))
        cbars.append(cbar)
        cbar0s.append(cbar0)
    if not bodies:
        return BodyMotion(rotations=rot, translations=trans)
    bodies = np.array(bodies)
    data = np.stack(data, axis=1)  # [T, B', 3, 3]
    lams = np.array(lams)[:, None, None]
    cbars = np.stack(cbars, axis=1)  # [T, B', 3]
    cbar0s = np.stack(cbar0s)  # [B', 3]
    prev = np.tile(np.eye(3), (len(bodies), 1, 1))
    order = list(range(reference, t_count)) + list(range(reference - 1, -1, -1))
    for t in order:
        if t == reference - 1:
            prev = np.tile(np.eye(3), (len(bodies), 1, 1))
        r = kabsch(data[t] + lams * prev)
        rot[t, bodies] = r
        # One product per body, as a batched product would round differently.
        trans[t, bodies] = cbars[t] - np.stack([ri @ ci for ri, ci in zip(r, cbar0s)])
        prev = r
    return BodyMotion(rotations=rot, translations=trans)
