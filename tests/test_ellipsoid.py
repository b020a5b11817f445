"""Moment-based ellipsoid fit and its radial fitting error D (mcubed.ellipsoid)."""

from __future__ import annotations

import numpy as np
import pytest
from analytic import (
    box_surface_points,
    ellipsoid_surface_points,
    random_rotation,
    voxel_points,
    voxelize_ellipsoids,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from mcubed.ellipsoid import (
    EllipsoidSet,
    fit_ellipsoids,
    fitting_error,
    radial_distance,
    rotation_to_quaternion,
    segment_moments,
)


def _one(points):
    return np.zeros(len(points), dtype=np.intp)


@pytest.mark.parametrize("seed, radii", [(0, (30.0, 15.0, 8.0)), (1, (20.0, 19.0, 5.0)),
                                         (2, (12.0, 10.0, 9.0)), (3, (40.0, 6.0, 5.0))])
def test_surface_fit_recovers_radii_centre_and_axes(seed, radii):
    rng = np.random.default_rng(seed)
    rot = random_rotation(rng)
    centre = rng.uniform(-50, 50, 3)
    pts = ellipsoid_surface_points(radii, 20000, rng) @ rot.T + centre
    ell = fit_ellipsoids(pts, _one(pts), 1)
    assert ell.radii[0] == pytest.approx(np.array(radii), rel=0.02)
    assert np.linalg.norm(ell.centers[0] - centre) < 0.02 * min(radii)
    # Axes that are well separated in length come out along the true axes.
    r = np.array(radii)
    for i in range(3):
        gap = min(abs(r[i] - r[j]) for j in range(3) if j != i) / r.max()
        if gap > 0.1:
            assert abs(ell.axes[0][:, i] @ rot[:, i]) > 0.999
    assert np.linalg.det(ell.axes[0]) == pytest.approx(1.0)
    assert np.all(np.diff(ell.radii[0]) <= 1e-9)  # column 0 is the main inertia axis
    # D ≈ 0 on an exact surface (only the sampling noise of the fitted radii).
    assert ell.errors[0] < 0.01 * max(radii)


def test_moment_radii_alone_are_biased_and_the_shell_refinement_fixes_them():
    """sqrt(3 λ) is exact only for a sphere: the least-squares shell fit matters."""
    rng = np.random.default_rng(4)
    radii = np.array([30.0, 10.0, 6.0])
    pts = ellipsoid_surface_points(radii, 20000, rng)
    raw = fit_ellipsoids(pts, _one(pts), 1, refine=False).radii[0]
    refined = fit_ellipsoids(pts, _one(pts), 1).radii[0]
    assert abs(raw[0] / radii[0] - 1) > 0.05
    assert refined == pytest.approx(radii, rel=0.01)


def test_exact_parameters_have_zero_fitting_error():
    rng = np.random.default_rng(5)
    rot = random_rotation(rng)
    radii = np.array([[25.0, 12.0, 7.0]])
    pts = ellipsoid_surface_points(radii[0], 5000, rng) @ rot.T + 3.0
    d = fitting_error(np.full((1, 3), 3.0), rot[None], radii, pts, _one(pts))
    assert d[0] == pytest.approx(0.0, abs=1e-9)
    # Scaling the shell by s puts it |s - 1| times each point's distance from the centre away.
    local = (pts - 3.0) @ rot
    assert radial_distance(local, radii[0] * 1.5) == pytest.approx(0.5 * np.linalg.norm(local, axis=1))
    assert radial_distance(local, radii[0] * 0.8) == pytest.approx(0.2 * np.linalg.norm(local, axis=1))


@pytest.mark.parametrize("seed, radii", [(0, (32.0, 24.0, 16.0)), (1, (30.0, 30.0, 18.0)),
                                         (2, (34.0, 20.0, 20.0))])
def test_solid_voxelised_ellipsoid_radii(seed, radii):
    rng = np.random.default_rng(seed)
    rot = random_rotation(rng)
    centre = np.array([40.0, 40.0, 40.0]) + rng.uniform(-0.5, 0.5, 3)
    occ, _ = voxelize_ellipsoids((81, 81, 81), [(centre, rot, radii)])
    pts, surf = voxel_points(occ)
    ell = fit_ellipsoids(pts, _one(pts), 1, solid=True,
                         error_points=pts[surf], error_labels=_one(pts[surf]))
    assert ell.radii[0] == pytest.approx(np.array(radii), rel=0.02)
    assert np.linalg.norm(ell.centers[0] - centre) < 0.05
    # The voxel staircase is at most about half a voxel from the true surface.
    assert ell.errors[0] < 0.7
    # A surface fit of the same object gives the same shell.
    surface_fit = fit_ellipsoids(pts[surf], _one(pts[surf]), 1)
    assert surface_fit.radii[0] == pytest.approx(np.array(radii), rel=0.03)


def test_a_box_fits_worse_than_an_ellipsoid():
    rng = np.random.default_rng(6)
    box = box_surface_points([40.0, 20.0, 10.0], 20000, rng)
    ellipsoid = ellipsoid_surface_points([20.0, 10.0, 5.0], 20000, rng)
    d_box = fit_ellipsoids(box, _one(box), 1).errors[0]
    d_ell = fit_ellipsoids(ellipsoid, _one(ellipsoid), 1).errors[0]
    assert d_box > 0.05 * 10.0  # clearly not an ellipsoid: > 5 % of its smallest half-size
    assert d_box > 10 * d_ell


def test_many_sets_at_once_match_one_at_a_time():
    rng = np.random.default_rng(7)
    sets, labels = [], []
    for k in range(5):
        rot = random_rotation(rng)
        r = np.sort(rng.uniform(3, 20, 3))[::-1]
        p = ellipsoid_surface_points(r, 800 + 300 * k, rng) @ rot.T + rng.uniform(-100, 100, 3)
        sets.append(p)
        labels.append(np.full(len(p), k))
    pts, lab = np.concatenate(sets), np.concatenate(labels)
    weights = rng.uniform(0.5, 2.0, len(pts))
    together = fit_ellipsoids(pts, lab, 6, weights=weights)  # set 5 is empty
    assert together.counts[5] == 0 and together.errors[5] == 0.0
    for k, p in enumerate(sets):
        alone = fit_ellipsoids(p, _one(p), 1, weights=weights[lab == k])
        assert together.centers[k] == pytest.approx(alone.centers[0])
        assert together.radii[k] == pytest.approx(alone.radii[0])
        assert together.errors[k] == pytest.approx(alone.errors[0])


def test_weights_stand_for_repeated_points():
    rng = np.random.default_rng(8)
    p = rng.normal(size=(300, 3)) * [5.0, 2.0, 1.0]
    w = rng.integers(1, 4, len(p)).astype(float)
    counts, centres, cov = segment_moments(p, _one(p), 1, w)
    rep = np.repeat(p, w.astype(int), axis=0)
    assert counts[0] == len(rep)
    assert centres[0] == pytest.approx(rep.mean(axis=0))
    assert cov[0] == pytest.approx(np.cov(rep.T, bias=True))


def test_degenerate_sets_still_give_valid_ellipsoids():
    line = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    point = np.zeros((1, 3))
    pts = np.concatenate([line, point + 50])
    ell = fit_ellipsoids(pts, np.r_[np.zeros(10, int), 1], 2)
    assert np.all(np.isfinite(ell.radii)) and np.all(ell.radii >= 0.5)
    assert np.allclose(np.linalg.det(ell.axes), 1.0)


def test_parameters_and_quaternions():
    rng = np.random.default_rng(9)
    rots = np.stack([random_rotation(rng) for _ in range(4)])
    ell = EllipsoidSet(rng.normal(size=(4, 3)), rots, np.ones((4, 3)), np.ones(4, int), np.zeros(4))
    params = ell.parameters()
    assert params.shape == (4, 10)
    q = rotation_to_quaternion(rots)
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0) and np.all(q[:, 0] >= 0)
    from scipy.spatial.transform import Rotation

    back = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], axis=1)).as_matrix()
    assert back == pytest.approx(rots)
    assert params[:, 6:] == pytest.approx(q)


@settings(max_examples=40, deadline=None)
@given(radii=st.lists(st.floats(3.0, 40.0), min_size=3, max_size=3),
       seed=st.integers(0, 2**32 - 1))
def test_surface_fit_recovers_any_ellipsoid(radii, seed):
    """Property: for any radii in [3, 40] and any pose, radii within 2 %, D ≈ 0."""
    rng = np.random.default_rng(seed)
    rot = random_rotation(rng)
    centre = rng.uniform(-100, 100, 3)
    pts = ellipsoid_surface_points(radii, 20000, rng) @ rot.T + centre
    ell = fit_ellipsoids(pts, _one(pts), 1)
    assert ell.radii[0] == pytest.approx(np.sort(radii)[::-1], rel=0.02)
    assert ell.errors[0] < 0.01 * max(radii)
