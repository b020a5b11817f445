"""Step 2: tracking and the paper's matching with its repairs (mcubed.matching)."""

from __future__ import annotations

import numpy as np
import pytest
from analytic import axis_angle, random_rotation, voxel_points, voxelize_ellipsoids

from mcubed.ellipsoid import EllipsoidSet
from mcubed.fitting import FitParameters, fit_pieces, split_stage
from mcubed.matching import (
    MatchParameters,
    Paths,
    align_axes,
    assign,
    match_cost,
    match_frame_paper,
    normalised_radius,
    predict,
    track_frame,
)

SHAPE = (64, 64, 64)
CENTRE = np.array([32.0, 32.0, 32.0])
#: Three solid ellipsoids (centre relative to the scene centre, rotation, radii).
BLOBS = [
    (np.array([-12.0, 0.0, 0.0]), np.eye(3), np.array([9.0, 6.0, 5.0])),
    (np.array([3.0, 2.0, 0.0]), axis_angle([0, 0, 1], 30), np.array([8.0, 5.0, 5.0])),
    (np.array([2.0, -3.0, 13.0]), axis_angle([1, 0, 0], 70), np.array([7.0, 4.0, 3.0])),
]


def _pose(t: int):
    """Rigid motion of the whole scene in frame t: a drift plus a turn about its centre."""
    rot = axis_angle([0.3, 0.5, 1.0], 4.0 * t)
    shift = np.array([1.3, -0.7, 0.5]) * t
    return rot, shift


def _scene(t: int):
    rot, shift = _pose(t)
    blobs = [(CENTRE + shift + rot @ c, rot @ r, radii) for c, r, radii in BLOBS]
    occ, lab = voxelize_ellipsoids(SHAPE, blobs)
    pts, surf, truth = voxel_points(occ, lab)
    centres = np.array([b[0] for b in blobs])
    return pts, surf, truth, centres


@pytest.fixture(scope="module")
def scenes():
    return [_scene(t) for t in range(8)]


def test_tracking_follows_moving_sets_and_keeps_the_count(scenes):
    fit, match = FitParameters(), MatchParameters()
    pts, surf, truth, _ = scenes[0]
    first = fit_pieces(pts, surf, truth, 3, fit)
    frames = [first]
    for t in range(1, len(scenes)):
        pts, surf, truth, centres = scenes[t]
        pred = predict(frames[-1], frames[-2] if t > 1 else None, match.velocity_damping)
        labels, ell = track_frame(pts, surf, pred, fit, match, radii=first.radii)
        assert len(ell) == 3
        assert np.mean(labels == truth) > 0.97
        assert np.linalg.norm(ell.centers - centres, axis=1).max() < 0.5
        # Radii are kept; axes stay attached to the same material directions.
        assert np.array_equal(ell.radii, first.radii)
        rot, _ = _pose(t)
        for k in range(3):
            assert abs(ell.axes[k][:, 0] @ (rot @ first.axes[k][:, 0])) > 0.98
        frames.append(ell)
    paths = Paths.stack(frames)
    assert paths.centers.shape == (len(scenes), 3, 3)
    assert paths.n_paths == 3 and paths.n_frames == len(scenes)


def test_tracking_keeps_split_pieces_on_the_same_material():
    """Pieces of one body (no boundary between them in the data) follow the material."""
    rot0 = random_rotation(np.random.default_rng(3))
    radii = np.array([22.0, 11.0, 8.0])
    fit, match = FitParameters(), MatchParameters()

    def frame(t):
        rot, shift = _pose(t)
        occ, _ = voxelize_ellipsoids(SHAPE, [(CENTRE + shift, rot @ rot0, radii)])
        return voxel_points(occ)

    pts0, surf0 = frame(0)
    labels0, ell0 = split_stage(pts0, surf0, 0.0, FitParameters(max_levels=2))
    prev2, prev = None, ell0
    for t in range(1, 6):
        pts, surf = frame(t)
        rot, shift = _pose(t)
        # Where each voxel was in frame 0, and which piece it belonged to there.
        back = (pts - CENTRE - shift) @ rot + CENTRE
        nearest = np.rint(back).astype(int)
        lookup = {tuple(p): lab for p, lab in zip(pts0.astype(int), labels0)}
        truth = np.array([lookup.get(tuple(p), -1) for p in nearest])
        labels, ell = track_frame(pts, surf, predict(prev, prev2, match.velocity_damping), fit, match,
                                  radii=ell0.radii)
        assert len(ell) == 4
        known = truth >= 0
        assert np.mean(labels[known] == truth[known]) > 0.9
        expected = (ell0.centers - CENTRE) @ rot.T + CENTRE + shift
        assert np.linalg.norm(ell.centers - expected, axis=1).max() < 1.0
        prev2, prev = prev, ell


def test_tracking_stops_when_the_labels_repeat(scenes):
    """Rounds after the labels repeat would only repeat the fit: one ellipsoid
    (whose labels never change) gives the same result in one round as in five,
    fitting errors included."""
    fit = FitParameters()
    pts, surf, _, _ = scenes[1]
    one = fit_pieces(pts, surf, np.zeros(len(pts), int), 1, fit)
    results = [track_frame(pts, surf, one, fit, MatchParameters(iterations=n)) for n in (1, 5)]
    (lab1, ell1), (lab5, ell5) = results
    assert np.array_equal(lab1, lab5) and not lab1.any()
    for name in ("centers", "axes", "radii", "counts", "errors"):
        assert np.array_equal(getattr(ell1, name), getattr(ell5, name)), name
    assert ell5.errors[0] > 0


def test_paper_matching_follows_moving_sets_and_keeps_the_count(scenes):
    fit, match = FitParameters(), MatchParameters(method="paper")
    pts, surf, _, _ = scenes[0]
    labels0, prev = split_stage(pts, surf, 1.0, fit)
    n0 = len(prev)
    assert n0 >= 3
    rot0, shift0 = _pose(0)
    for t in range(1, len(scenes)):
        pts, surf, truth, centres = scenes[t]
        labels, ell, raw, n_splits, n_merges = match_frame_paper(pts, surf, prev, 1.0, fit, match)
        assert len(ell) == n0  # the first frame's count, whatever the split gave
        assert labels.min() >= 0 and labels.max() < n0
        # Repairs account for the difference between the split's count and n0.
        assert raw + n_splits - n_merges == n0 or (n_merges == 0 and raw + n_splits < n0)
        # Each shell stays within one blob.
        for k in range(n0):
            if np.any(labels == k):
                assert np.bincount(truth[labels == k]).max() / np.count_nonzero(labels == k) > 0.9
        prev = ell


def test_paper_matching_splits_duplicates():
    """Frame t−1 has four shells; the split of frame t gives one: it is split and re-matched."""
    rot0 = random_rotation(np.random.default_rng(5))
    radii = np.array([22.0, 11.0, 8.0])
    occ0, _ = voxelize_ellipsoids(SHAPE, [(CENTRE, rot0, radii)])
    pts0, surf0 = voxel_points(occ0)
    fit = FitParameters()
    _, prev = split_stage(pts0, surf0, 0.0, FitParameters(max_levels=2))
    occ1, _ = voxelize_ellipsoids(SHAPE, [(CENTRE + [1.0, 0.5, 0.0], rot0, radii)])
    pts1, surf1 = voxel_points(occ1)
    labels, ell, raw, n_splits, n_merges = match_frame_paper(
        pts1, surf1, prev, 100.0, fit, MatchParameters(method="paper"))
    assert raw == 1
    assert n_splits >= 3
    assert len(ell) == 4 and np.all(ell.counts > 0)
    assert set(np.unique(labels)) == {0, 1, 2, 3}
    # Each shell is matched to the piece that moved with it.
    assert np.linalg.norm(ell.centers - (prev.centers + [1.0, 0.5, 0.0]), axis=1).max() < 3.0


def test_paper_matching_merges_missing_correspondences():
    """Frame t−1 has one shell; the split of frame t gives four: they merge into one."""
    rot0 = random_rotation(np.random.default_rng(6))
    radii = np.array([22.0, 11.0, 8.0])
    occ0, _ = voxelize_ellipsoids(SHAPE, [(CENTRE, rot0, radii)])
    pts0, surf0 = voxel_points(occ0)
    prev = fit_pieces(pts0, surf0, np.zeros(len(pts0), int), 1, FitParameters())
    occ1, _ = voxelize_ellipsoids(SHAPE, [(CENTRE + [0.0, 1.0, 1.0], rot0, radii)])
    pts1, surf1 = voxel_points(occ1)
    labels, ell, raw, n_splits, n_merges = match_frame_paper(
        pts1, surf1, prev, 0.0, FitParameters(max_levels=2), MatchParameters(method="paper"))
    assert raw == 4 and n_merges == 3 and n_splits == 0
    assert len(ell) == 1 and np.all(labels == 0)
    assert np.linalg.norm(ell.centers[0] - (CENTRE + [0.0, 1.0, 1.0])) < 0.2


def test_assign_takes_the_relatively_deepest_ellipsoid():
    ell = EllipsoidSet(
        centers=np.array([[0.0, 0, 0], [10.0, 0, 0]]),
        axes=np.stack([np.eye(3)] * 2),
        radii=np.array([[8.0, 2.0, 2.0], [2.0, 2.0, 2.0]]),
        counts=np.ones(2, int), errors=np.zeros(2),
    )
    pts = np.array([[7.0, 0, 0],    # 7/8 deep in 0, 3/2 out of 1
                    [8.5, 0, 0],    # 1.06 for 0, 0.75 for 1
                    [10.0, 1.0, 0], [-3.0, 0.0, 0.5], [50.0, 0, 0]])
    assert assign(pts, ell).tolist() == [0, 1, 1, 0, 0]  # far points: smallest normalised radius


def test_assign_equals_the_brute_force_depths_within_groups():
    """The monomial product gives each point the ellipsoid of its own group with
    the smallest normalised radius, as computing every radius would."""
    rng = np.random.default_rng(3)
    k = 9
    ell = EllipsoidSet(rng.uniform(0, 40, (k, 3)), np.stack([random_rotation(rng) for _ in range(k)]),
                       rng.uniform(2, 9, (k, 3)), np.ones(k, int), np.zeros(k))
    pts = rng.uniform(-5, 45, (500, 3))
    ell_group = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])
    point_group = rng.integers(0, 3, len(pts))
    depth = normalised_radius(pts, ell)
    assert np.array_equal(assign(pts, ell), np.argmin(depth, axis=1))
    depth[point_group[:, None] != ell_group[None, :]] = np.inf
    assert np.array_equal(assign(pts, ell, point_group, ell_group), np.argmin(depth, axis=1))


def test_assign_with_cached_monomials_matches_fresh_calls():
    """Monomials built once for a fixed origin serve every later set of
    ellipsoids (the rounds of tracking) as if built anew."""
    rng = np.random.default_rng(4)
    k = 7
    pts = rng.uniform(-5, 45, (20000, 3))  # several blocks of points
    cache: dict = {}
    origin = np.array([20.0, 20.0, 20.0])
    for _ in range(3):
        ell = EllipsoidSet(rng.uniform(0, 40, (k, 3)), np.stack([random_rotation(rng) for _ in range(k)]),
                           rng.uniform(2, 9, (k, 3)), np.ones(k, int), np.zeros(k))
        expected = np.argmin(normalised_radius(pts, ell), axis=1)
        assert np.array_equal(assign(pts, ell, origin=origin, cache=cache), expected)
    assert len(cache) > 1


def test_align_axes_undoes_permutations_and_flips():
    rng = np.random.default_rng(7)
    ref = np.stack([random_rotation(rng) for _ in range(6)])
    perms = [(0, 1, 2), (1, 0, 2), (2, 1, 0), (1, 2, 0), (0, 2, 1), (2, 0, 1)]
    shuffled = np.stack([r[:, p] * s for r, p, s in zip(ref, perms, rng.choice([-1, 1], (6, 3)))])
    out = align_axes(ref, shuffled)
    assert out == pytest.approx(ref)
    assert np.allclose(np.linalg.det(out), 1.0)


def test_predict_moves_on_by_the_damped_velocity():
    a = EllipsoidSet(np.zeros((2, 3)), np.stack([np.eye(3)] * 2), np.ones((2, 3)), np.ones(2, int),
                     np.zeros(2))
    b = a.take(slice(None))
    b.centers = np.array([[1.0, 0, 0], [0, 2.0, 0]])
    assert predict(b, None, 0.7).centers == pytest.approx(b.centers)
    assert predict(b, a, 0.5).centers == pytest.approx(np.array([[1.5, 0, 0], [0, 3.0, 0]]))


def test_mahalanobis_cost_measures_in_the_previous_shells_shape():
    """A long shell along x: a centre 6 voxels along its length is nearer, in its
    shape, than one 3 voxels across it (the Euclidean cost says the opposite)."""
    prev = EllipsoidSet(np.zeros((1, 3)), np.eye(3)[None], np.array([[10.0, 2.0, 2.0]]),
                        np.array([100]), np.zeros(1))
    cur = EllipsoidSet(np.array([[6.0, 0, 0], [0, 3.0, 0]]), np.tile(np.eye(3), (2, 1, 1)),
                       np.array([[10.0, 2, 2], [10.0, 2, 2]]), np.array([100, 100]), np.zeros(2))
    euclid = match_cost(prev, cur, 1.0, 0.0)
    maha = match_cost(prev, cur, 1.0, 0.0, "mahalanobis")
    assert np.argmin(euclid[0]) == 1 and np.argmin(maha[0]) == 0
    np.testing.assert_allclose(maha[0], [0.6, 1.5])


def test_paper_matching_with_shape_distance_and_prediction_follows_the_sets(scenes):
    fit = FitParameters()
    match = MatchParameters(method="paper", distance="mahalanobis", predict=True)
    pts, surf, _, _ = scenes[0]
    _, prev = split_stage(pts, surf, 1.0, fit)
    before = None
    for t in range(1, len(scenes)):
        pts, surf, truth, _ = scenes[t]
        labels, ell, *_ = match_frame_paper(pts, surf, prev, 1.0, fit, match, before=before)
        assert len(ell) == len(prev)
        for k in range(len(ell)):
            if np.any(labels == k):
                assert np.bincount(truth[labels == k]).max() / np.count_nonzero(labels == k) > 0.9
        before, prev = prev, ell
