"""Temporal smoothing of body poses, with its strength chosen by the data.

Frame-by-frame registration leaves each pose with a little independent noise
(a fraction of a voxel, a fraction of a degree), which forward kinematics turns
into joints that jitter: their acceleration is several times the true motion's.
The seed's per-frame joints "may jump" for the same reason.

Each body's rotation-matrix entries and translation are smoothed over time by
the Whittaker smoother (penalised least squares on second differences), whose
one parameter λ is chosen by generalised cross-validation (GCV) for every body
and quantity on its own. GCV takes too little off when the errors are correlated
over time, and registration errors are (each frame's ICP starts from the last
frame's pose): on the built-in human through the synthetic studio's visual hull,
plain GCV leaves the joints accelerating 1.8 times as much as the true joints.
The degrees of freedom in the GCV score are therefore counted ``GCV_GAMMA`` = 1.4
times, the usual correction for GCV's undersmoothing (Kim & Gu, "Smoothing spline
Gaussian regression", JRSS B 2004; the ``gamma`` of R's mgcv), which brings that
to 1.3 (`benchmarks/bench_studio.py --subject human --frames 90`).
With the discrete cosine transform the smoother is
diagonal, so both the fit and the GCV score cost O(T log T) per λ (Garcia,
"Robust smoothing of gridded data in one and higher dimensions with missing
values", CSDA 2010). GCV needs no noise level, frame rate or window length: a
galloping leg keeps its fast turns, a resting one loses its jitter. The smoothed
rotations are projected back onto SO(3), so poses stay rigid.

A body's bone to its one child's joint is smoothed on its own, as the joint
paths are, and the body's smoothed rotation turned to carry it there: where a
limb's registration spun it about its bone (a turn its voxels do not show), the
rotation's entries are noisy where the bone is not, and their projection
would swing the child's joint.
"""

from __future__ import annotations

import numpy as np
from scipy.fft import dct, idct
from scipy.optimize import minimize_scalar

from .bodies import BodyMotion

__all__ = ["GCV_GAMMA", "smooth_motion", "whittaker_gcv"]

#: Search range of log10 λ. Below 1e-3 the smoother returns its input; above
#: 1e8 it returns the linear trend for any sequence of up to 10⁴ frames.
_LOG_LAMBDA = (-3.0, 8.0)
#: Tukey's biweight cut-off, in multiples of the median residual norm: the
#: median norm of Gaussian noise in 3 components is about 1.5 σ, so frames
#: beyond about 5 σ get no weight and those beyond about 3 σ less than half.
_BIWEIGHT = 3.5
_ROBUST_ROUNDS = 3
#: Weight of the fit's degrees of freedom in the GCV score (1 is plain GCV).
GCV_GAMMA = 1.4
_IMPUTE_ROUNDS = 5


def _smoother(n: int):
    """The DCT eigenvalues of the second-difference penalty for ``n`` frames."""
    return (2.0 - 2.0 * np.cos(np.pi * np.arange(n) / n)) ** 2


def _fit(y: np.ndarray, eig: np.ndarray, lam: float | None = None,
         gamma: float = GCV_GAMMA) -> tuple[np.ndarray, float]:
    """Whittaker smooth of the columns of ``y`` with λ, or the λ that minimises the
    GCV score with the degrees of freedom weighted by ``gamma``."""
    n = y.shape[0]
    spectrum = dct(y, type=2, norm="ortho", axis=0)
    if lam is not None:
        keep = 1.0 / (1.0 + lam * eig)
        return idct(keep[:, None] * spectrum, type=2, norm="ortho", axis=0), lam
    power = np.sum(spectrum**2, axis=1)

    def gcv(log_lam: float) -> float:
        keep = 1.0 / (1.0 + 10.0**log_lam * eig)
        rss = float(np.sum((1.0 - keep) ** 2 * power))
        dof = n - gamma * float(keep.sum())
        return n * rss / dof**2 if dof > 0 else np.inf

    best = minimize_scalar(gcv, bounds=_LOG_LAMBDA, method="bounded", options={"xatol": 1e-3})
    lam = 10.0 ** float(best.x)
    keep = 1.0 / (1.0 + lam * eig)
    return idct(keep[:, None] * spectrum, type=2, norm="ortho", axis=0), lam


def whittaker_gcv(y: np.ndarray, robust: bool = True, pin_first: bool = False,
                  gamma: float = GCV_GAMMA) -> tuple[np.ndarray, float]:
    """Smooth the columns of ``y`` [T, K] with one GCV-chosen λ.

    The least-squares line of each column is taken out first and put back
    after: the cosine transform mirrors the series at its ends, which would
    bend a trend (a subject walking off) there.

    With ``robust``, frames whose residual is an outlier among all frames'
    (Tukey's biweight on the residual norm, scaled by its median) are given
    less weight, so that a registration that slipped for a frame or two is
    bridged instead of smeared over its neighbours. Weights enter by
    imputation: a down-weighted frame is replaced by the blend of its value and
    the current fit, and the blend smoothed again, which converges to the
    weighted smoother and keeps every step diagonal in the cosine basis.

    With ``pin_first``, the fit is constrained to pass through the first
    frame: the exact solution of the constrained problem adds to the free fit
    the smoother's response to an impulse at frame 0, scaled to close the gap.

    Parameters
    ----------
    y : ndarray [T, K]
    robust : bool
    pin_first : bool
    gamma : float
        Weight of the degrees of freedom in the GCV score (1: plain GCV).

    Returns
    -------
    smoothed : ndarray [T, K]
    lam : float
        The chosen λ (0 when ``T`` is too short to smooth).
    """
    y = np.asarray(y, dtype=np.float64)
    n = y.shape[0]
    if n < 5:
        return y.copy(), 0.0
    t = np.arange(n, dtype=np.float64)
    design = np.stack([np.ones(n), t - t.mean()], axis=1)
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    trend = design @ coef
    data = y - trend
    eig = _smoother(n)
    fit, lam = _fit(data, eig, gamma=gamma)
    if robust:
        for _ in range(_ROBUST_ROUNDS):
            residual = np.linalg.norm(data - fit, axis=1)
            scale = float(np.median(residual))
            if scale <= 0.0:
                break
            u = residual / (_BIWEIGHT * scale)
            weight = np.where(u < 1.0, (1.0 - u**2) ** 2, 0.0)
            if weight.min() > 0.5:  # no outliers: the plain fit stands
                break
            for _ in range(_IMPUTE_ROUNDS):
                fit, _ = _fit(weight[:, None] * data + (1.0 - weight[:, None]) * fit, eig, lam)
    if pin_first:
        impulse = np.zeros((n, 1))
        impulse[0] = 1.0
        response, _ = _fit(impulse, eig, lam)
        fit = fit + response * ((data[0] - fit[0]) / response[0, 0])
    return trend + fit, lam


def _nearest_rotations(m: np.ndarray) -> np.ndarray:
    """The rotations nearest (Frobenius) to matrices [..., 3, 3]."""
    u, _, vt = np.linalg.svd(m)
    flip = np.linalg.det(u @ vt) < 0
    u[flip, :, -1] *= -1.0
    return u @ vt


def _carrying(rotations: np.ndarray, bone: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``rotations`` [T, 3, 3] each turned the least way that makes it carry
    ``bone`` [3] along ``direction`` [T, 3] (left as they are where the two
    are nearly opposite)."""
    v = rotations @ bone
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    w = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    k, c = np.cross(v, w), np.einsum("ti,ti->t", v, w)
    cross = np.zeros((len(v), 3, 3))  # [k]×, the turn from v to w is I + [k]× + [k]×² / (1 + c)
    cross[:, 0, 1], cross[:, 0, 2], cross[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    cross -= cross.transpose(0, 2, 1)
    apart = c > -0.99
    turn = np.eye(3) + cross + cross @ cross / np.where(apart, 1.0 + c, 1.0)[:, None, None]
    turn[~apart] = np.eye(3)
    return turn @ rotations


def smooth_motion(motion: BodyMotion, centers: np.ndarray, bones: np.ndarray | None = None) -> BodyMotion:
    """Every body's poses smoothed over time (see the module docstring).

    Parameters
    ----------
    motion : BodyMotion
    centers : ndarray [B, 3]
        A point of each body in the reference frame (its joint): its path is
        what is smoothed, rather than the translation, which is the path of the
        grid origin, a long lever away, that every rotation error swings.
    bones : ndarray [B, 3], optional
        Each body's bone in the reference frame, to its one child's joint
        (`mcubed.skeleton.Skeleton.bones`; zeros for none). The bone's
        direction is smoothed on its own, with its own λ, and the smoothed
        rotation of the body turned the least way that makes it carry the bone
        along it. The rotation's entries average poses turned far apart about
        the bone where its registration spun it (a spin the voxels do not show,
        `mcubed.spins`): their λ is chosen for that noise, and their projection
        onto the rotations swings the bone, and with it the child's joint.

    Rotations and paths get a λ each, as their noise differs in kind and
    units. Frame 0 keeps the identity poses of the reference frame: both
    smooths are pinned there.
    """
    t_count, n_bodies = motion.rotations.shape[:2]
    rotations = np.empty_like(motion.rotations)
    paths = np.empty_like(motion.translations)
    for b in range(n_bodies):
        r, _ = whittaker_gcv(motion.rotations[:, b].reshape(t_count, 9), pin_first=True)
        rotations[:, b] = r.reshape(t_count, 3, 3)
        path = motion.rotations[:, b] @ centers[b] + motion.translations[:, b]
        paths[:, b], _ = whittaker_gcv(path, pin_first=True)
    rotations = _nearest_rotations(rotations)
    if bones is not None:
        for b in np.flatnonzero(np.any(bones != 0, axis=1)):
            direction, _ = whittaker_gcv(motion.rotations[:, b] @ bones[b], pin_first=True)
            rotations[:, b] = _carrying(rotations[:, b], bones[b], direction)
    return BodyMotion(rotations, paths - np.einsum("tbij,bj->tbi", rotations, centers))
