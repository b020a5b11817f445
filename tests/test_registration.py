"""Rigid registration of body templates to voxel surfaces by ICP (mcubed.registration)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from analytic import axis_angle, rotation_angle_deg

from mcubed.bodies import BodyMotion
from mcubed.neighbours import SurfaceTree
from mcubed.registration import (
    FrameSurfaces,
    RegistrationParameters,
    Templates,
    register_frame,
    register_sequence,
    rodrigues,
)
from mcubed.surface import frame_voxels


SHAPE = (72, 72, 72)
CENTRE = np.array([36.0, 36.0, 36.0])


def _object(x: np.ndarray, offset) -> np.ndarray:
    """An asymmetric solid (a box, an ellipsoid bump and a rod) at reference points ``x``."""
    d = x - CENTRE - np.asarray(offset, float)
    box = np.all(np.abs(d) <= [11.0, 7.0, 5.0], axis=-1)
    bump = (((d - [4.0, 7.0, 2.0]) / [6.0, 5.0, 4.0]) ** 2).sum(-1) <= 1.0
    rod = (np.abs(d[..., 0] + 8.0) <= 2.5) & (np.abs(d[..., 1] + 3.0) <= 2.5) & (d[..., 2] >= 0) & (d[..., 2] <= 14)
    return box | bump | rod


def _voxelise(poses) -> np.ndarray:
    """Occupancy of objects moved by ``poses`` [(R, t, offset)]: x = R x0 + t."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    occ = np.zeros(len(ijk), bool)
    for rot, trans, offset in poses:
        ref = (ijk - trans) @ rot  # R^T (x - t), row-wise
        occ |= _object(ref, offset)
    return occ.reshape(SHAPE)


def _templates(reference: np.ndarray, labels_of) -> tuple[Templates, np.ndarray]:
    fv = frame_voxels(reference)
    pts = fv.occupied[fv.surface].astype(float)
    labels = labels_of(pts)
    return Templates.from_labels(pts, fv.surface_normals(), labels, int(labels.max()) + 1, 400), pts


def _about_centre(rot: np.ndarray, shift) -> np.ndarray:
    """Translation of the rigid motion that turns by ``rot`` about CENTRE and then shifts."""
    return CENTRE - rot @ CENTRE + np.asarray(shift, float)


def _point_error(r1, t1, r2, t2, pts) -> float:
    return float(np.linalg.norm(pts @ r1.T + t1 - (pts @ r2.T + t2), axis=1).max())


@pytest.fixture(scope="module")
def one_body():
    reference = _voxelise([(np.eye(3), np.zeros(3), (0, 0, 0))])
    return _templates(reference, lambda p: np.zeros(len(p), int))


def _register(tpl, rot, trans, r0, t0, iterations=25):
    moved = frame_voxels(_voxelise([(rot, trans, (0, 0, 0))]))
    target = moved.occupied[moved.surface].astype(float)
    r, t, residual = register_frame(tpl, SurfaceTree(target), r0[None], t0[None],
                                    RegistrationParameters(iterations=iterations))
    return r[0], t[0], residual[0]


@pytest.mark.parametrize("axis, degrees, shift", [
    ([0.0, 0.0, 1.0], 8.0, [1.5, -1.0, 0.7]),
    ([1.0, 1.0, 0.3], 6.0, [-2.0, 0.5, 1.2]),
    ([0.2, 1.0, -0.4], 10.0, [0.3, 0.3, -1.8]),
])
@pytest.mark.parametrize("start_degrees, start_shift", [(3.0, [1.0, 1.0, -0.5]), (6.0, [2.0, -2.0, 1.0])])
def test_icp_recovers_a_known_rigid_transform(one_body, axis, degrees, shift, start_degrees, start_shift):
    tpl, pts = one_body
    rot = axis_angle(axis, degrees)
    trans = _about_centre(rot, shift)
    # Start from a pose a few degrees and voxels off (the ellipsoid pose in the pipeline).
    r0 = axis_angle([1.0, -0.5, 0.2], start_degrees) @ rot
    t0 = _about_centre(r0, np.asarray(shift) + start_shift)
    assert _point_error(r0, t0, rot, trans, pts) > 1.9
    r, t, residual = _register(tpl, rot, trans, r0, t0)
    assert rotation_angle_deg(r @ rot.T) < 1.5
    assert _point_error(r, t, rot, trans, pts) < 0.5  # every template voxel within half a voxel
    assert residual < 0.6
    # The same pose as from the true one: the start does not matter.
    r_true, t_true, _ = _register(tpl, rot, trans, rot, trans)
    assert _point_error(r, t, r_true, t_true, pts) < 0.1


def test_icp_recovers_a_whole_voxel_translation_exactly(one_body):
    tpl, pts = one_body
    trans = np.array([2.0, -1.0, 3.0])
    r0 = axis_angle([0.3, 1.0, 0.0], 4.0)
    r, t, residual = _register(tpl, np.eye(3), trans, r0, _about_centre(r0, trans + [1.0, -0.5, 0.5]))
    assert _point_error(r, t, np.eye(3), trans, pts) < 0.01
    assert residual < 0.01


def test_sub_voxel_motion_stays_within_a_voxel(one_body):
    """A 3° turn moves this object's voxels by less than one voxel: its voxel surface
    barely changes, so the motion is only determined to within about a voxel."""
    tpl, pts = one_body
    rot = axis_angle([0.0, 1.0, 0.5], 3.0)
    trans = _about_centre(rot, [0.8, 0.0, 0.4])
    r, t, _ = _register(tpl, rot, trans, np.eye(3), np.zeros(3))
    assert _point_error(r, t, rot, trans, pts) < 1.0


def test_identity_is_kept_on_the_reference_frame():
    reference = _voxelise([(np.eye(3), np.zeros(3), (0, 0, 0))])
    tpl, pts = _templates(reference, lambda p: np.zeros(len(p), int))
    fv = frame_voxels(reference)
    r, t, residual = register_frame(tpl, SurfaceTree(fv.occupied[fv.surface].astype(float)), np.eye(3)[None],
                                    np.zeros((1, 3)), RegistrationParameters(iterations=10))
    assert _point_error(r[0], t[0], np.eye(3), np.zeros(3), pts) < 0.05
    assert residual[0] < 0.05


def test_two_bodies_in_one_frame_and_a_sequence():
    """Two separate objects, each with its own motion, registered together over frames."""
    offsets = ([-16.0, -14.0, -12.0], [14.0, 16.0, 14.0])

    def labels_of(p):
        return (p[:, 0] > CENTRE[0]).astype(int)

    reference = _voxelise([(np.eye(3), np.zeros(3), o) for o in offsets])
    tpl, pts = _templates(reference, labels_of)
    assert tpl.n_bodies == 2 and np.all(np.diff(tpl.body) >= 0)
    truth_r = np.tile(np.eye(3), (4, 2, 1, 1))
    truth_t = np.zeros((4, 2, 3))
    targets = []
    for k in range(4):
        poses = []
        for b, o in enumerate(offsets):
            rot = axis_angle([b, 1.0, 0.5], (6.0 + 3 * b) * k)
            c = CENTRE + np.asarray(o)
            trans = c - rot @ c + np.array([0.8, -0.5 * b, 0.4]) * k
            truth_r[k, b], truth_t[k, b] = rot, trans
            poses.append((rot, trans, o))
        fv = frame_voxels(_voxelise(poses))
        targets.append(fv.occupied[fv.surface].astype(float))
    # Start every frame from the previous frame's true pose (a lagging prediction).
    start = BodyMotion(np.concatenate([truth_r[:1], truth_r[:-1]]), np.concatenate([truth_t[:1], truth_t[:-1]]))
    motion, residuals = register_sequence(tpl, FrameSurfaces(targets), start, RegistrationParameters(iterations=20))
    assert motion.rotations[0] == pytest.approx(truth_r[0])  # the reference frame is untouched
    lab = labels_of(pts)
    for k in range(1, 4):
        for b in range(2):
            mine = pts[lab == b]
            err = _point_error(motion.rotations[k, b], motion.translations[k, b],
                               truth_r[k, b], truth_t[k, b], mine)
            assert err < 0.5, (k, b, err)
    assert residuals.shape == (4, 2) and np.all(residuals[1:] < 0.6)


def test_rodrigues_matches_axis_angle():
    rng = np.random.default_rng(0)
    for _ in range(5):
        axis = rng.normal(size=3)
        angle = rng.uniform(0, 170)
        omega = np.deg2rad(angle) * axis / np.linalg.norm(axis)
        assert rodrigues(omega) == pytest.approx(axis_angle(axis, angle))
    assert rodrigues(np.zeros((2, 3))) == pytest.approx(np.stack([np.eye(3)] * 2))


def test_batches_cover_the_bodies_with_points_and_keep_results():
    # One large body beside many small ones: batched by size, each body's
    # registration the same as when all are padded together.
    rng = np.random.default_rng(4)
    sizes = [250, 240, 12, 10, 9, 8, 8, 7, 6, 5, 5, 0]
    body = np.repeat(np.arange(len(sizes)), sizes)
    pts = rng.normal(0, 5, (len(body), 3)) + 20 * body[:, None]
    nrm = rng.normal(size=(len(body), 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    tpl = Templates(pts, nrm, body, len(sizes))
    batches = tpl.batches()
    assert len(batches) > 1
    covered = np.sort(np.concatenate([ids for ids, _ in batches]))
    np.testing.assert_array_equal(covered, np.flatnonzero(np.array(sizes) > 0))
    target = pts + np.array([0.4, -0.3, 0.2])
    tree = SurfaceTree(target)
    r0, t0 = np.tile(np.eye(3), (len(sizes), 1, 1)), np.zeros((len(sizes), 3))
    params = RegistrationParameters()
    rot, trans, res = register_frame(tpl, tree, r0, t0, params)
    from mcubed.registration import _register_padded

    rot_all, trans_all, res_all = _register_padded(tpl, tree, r0, t0, params, None, 0.2)
    np.testing.assert_allclose(rot, rot_all, atol=1e-12)
    np.testing.assert_allclose(trans, trans_all, atol=1e-9)
    np.testing.assert_allclose(res, res_all, atol=1e-12)
    # The empty body keeps its pose.
    np.testing.assert_array_equal(rot[-1], np.eye(3))


def test_repeated_templates_register_each_copy_as_on_its_own(one_body):
    """`Templates.repeat`: copies of the bodies, numbered copy after copy, each
    registered from its own start as it would be alone."""
    tpl, _ = one_body
    copies = tpl.repeat(3)
    assert copies.n_bodies == 3 and np.array_equal(np.bincount(copies.body), [len(tpl.body)] * 3)
    assert np.all(np.diff(copies.body) >= 0)
    moved = frame_voxels(_voxelise([(axis_angle([0, 0, 1], 6.0), [1.0, -0.5, 0.5], (0, 0, 0))]))
    tree = SurfaceTree(moved.occupied[moved.surface].astype(float))
    starts = np.stack([np.eye(3), axis_angle([1, 0, 0], 4.0), axis_angle([0, 1, 0], -5.0)])
    shifts = np.array([[0.0, 0.0, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.0, 0.5]])
    params = RegistrationParameters(iterations=5)
    rot, trans, res = register_frame(copies, tree, starts, shifts, params)
    for k in range(3):
        r1, t1, s1 = register_frame(tpl, tree, starts[k:k + 1], shifts[k:k + 1], params)
        np.testing.assert_allclose(rot[k], r1[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(trans[k], t1[0], rtol=0, atol=1e-9)
        np.testing.assert_allclose(res[k], s1[0], rtol=1e-9)


def test_trees_built_ahead_are_kept_and_answer_as_built_on_demand():
    """`FrameSurfaces.build_trees` builds the missing trees only, and each
    answers as the tree `tree(t)` would build on its own."""
    rng = np.random.default_rng(3)
    points = [np.unique(rng.integers(0, 30, (400, 3)), axis=0).astype(float) for _ in range(5)]
    ahead, on_demand = FrameSurfaces(points), FrameSurfaces(points)
    kept = ahead.tree(2)
    ahead.build_trees()
    assert ahead.tree(2) is kept and sorted(ahead._trees) == list(range(5))
    queries = rng.uniform(-2, 32, (50, 3))
    for t in range(5):
        d1, i1 = ahead.tree(t).query(queries)
        d2, i2 = on_demand.tree(t).query(queries)
        assert np.array_equal(d1, d2) and np.array_equal(i1, i2)


@pytest.fixture(scope="module")
def three_bodies():
    """The object cut across its long axis into three bodies (labels by x)."""
    reference = _voxelise([(np.eye(3), np.zeros(3), (0, 0, 0))])
    return _templates(reference, lambda p: np.digitize(p[:, 0], [CENTRE[0] - 4.0, CENTRE[0] + 4.0]))


@pytest.mark.parametrize("bad_runs", [
    {0: range(4, 9)},  # one body: one chain
    {0: range(3, 8), 1: range(6, 11), 2: range(10, 13)},  # overlapping runs, split between groups
])
def test_repair_bridges_runs_of_bad_starts_the_same_in_groups(one_body, three_bodies, bad_runs, monkeypatch):
    """Frames whose starting poses are far off are registered again from their
    neighbours' poses. Cut into groups that run side by side, the sweeps give
    the same poses on any engine, and those of one group (the whole sweep as
    one chain) up to the rounding of the bodies' batched sums."""
    from mcubed import registration
    from mcubed.parallel import Processes, Threads

    tpl, pts = one_body if len(bad_runs) == 1 else three_bodies
    n, n_b = 16, tpl.n_bodies
    truth_t = np.array([[0.6 * k, -0.4 * k, 0.3 * k] for k in range(n)])
    targets = []
    for shift in truth_t:
        fv = frame_voxels(_voxelise([(np.eye(3), shift, (0, 0, 0))]))
        targets.append(fv.occupied[fv.surface].astype(float))
    surfaces = FrameSurfaces(targets)
    eye = np.tile(np.eye(3), (n, n_b, 1, 1))
    true_t = np.repeat(truth_t[:, None], n_b, axis=1)
    params = RegistrationParameters(iterations=4)
    # What each frame gives from its true poses, and from far-off starts in runs.
    good, good_res = register_sequence(tpl, surfaces, BodyMotion(eye, true_t), params)
    start_r, start_t = eye.copy(), true_t.copy()
    bad = np.zeros((n, n_b), bool)
    for body, frames in bad_runs.items():
        bad[list(frames), body] = True
    start_r[bad] = axis_angle([0.3, 0.2, 1.0], 50.0)
    start_t[bad] += [6.0, -5.0, 4.0]
    start = BodyMotion(start_r, start_t)

    def error(motion):
        return np.array([[_point_error(motion.rotations[k, b], motion.translations[k, b],
                                       good.rotations[k, b], good.translations[k, b], pts)
                          for b in range(n_b)] for k in range(n)])

    unrepaired, res0 = register_sequence(tpl, surfaces, start, replace(params, repair_factor=0))
    # Far off, and far enough above each body's usual residual to be repaired.
    usual = np.median(good_res[1:], axis=0)
    assert np.all(error(unrepaired)[bad] > 5.0)
    assert np.all(res0[bad] > params.repair_factor * usual[np.nonzero(bad)[1]])
    results = []
    for length, engine in ((10**6, Threads(1)), (3, Threads(1)), (3, Processes(2))):
        monkeypatch.setattr(registration, "_REPAIR_GROUP_FRAMES", length)
        monkeypatch.setattr(registration, "_REPAIR_IN_PROCESS", 0)  # on the engine, however few
        results.append(register_sequence(tpl, surfaces, start, params, engine=engine))
    for motion, residuals in results:
        assert error(motion).max() < 0.5
        assert np.all(residuals[bad] < 1.2 * good_res[bad] + 0.05)
    (one, one_res), (split, split_res), (forked, forked_res) = results
    assert np.array_equal(forked.rotations, split.rotations)
    assert np.array_equal(forked.translations, split.translations)
    assert np.array_equal(forked_res, split_res)
    np.testing.assert_allclose(split.rotations, one.rotations, rtol=0, atol=1e-9)
    np.testing.assert_allclose(split.translations, one.translations, rtol=0, atol=1e-9)
    np.testing.assert_allclose(split_res, one_res, rtol=1e-9)


def _group_of(groups, shape):
    """Which group holds each pose (-1: none)."""
    owner = np.full(shape, -1)
    for g, (positions, mask) in enumerate(groups):
        rows, cols = np.nonzero(mask)
        assert np.all(owner[positions[rows], cols] == -1)  # in one group only
        owner[positions[rows], cols] = g
    return owner


@pytest.mark.parametrize("seed", range(4))
def test_repair_groups_keep_every_chain_whole(seed):
    """Every bad pose after the sweep's first frame is in exactly one group, and
    the poses that depend on each other are in the same one: a body bad in two
    frames in a row, and all of a frame's bad bodies when they were all bad
    in the frame before."""
    from mcubed.registration import _repair_groups

    rng = np.random.default_rng(seed)
    n, n_b = 120, 6
    bad = np.zeros((n, n_b), bool)
    for b in range(n_b):  # runs of 1 to 12 bad frames
        k = 0
        while k < n:
            k += int(rng.integers(1, 15))
            length = int(rng.integers(1, 13))
            bad[k:k + length, b] = True
            k += length
    groups = _repair_groups(bad, 16)
    owner = _group_of(groups, bad.shape)
    assert np.array_equal(owner[1:] >= 0, bad[1:]) and np.all(owner[0] == -1)
    both = bad[1:] & bad[:-1]
    both[0] = False  # the sweep's first frame is never repaired
    assert np.array_equal(owner[1:][both], owner[:-1][both])
    for i in range(1, n):
        if bad[i].any() and not (bad[i] & ~bad[i - 1]).any():
            assert len(set(owner[i][bad[i]])) == 1
    for positions, mask in groups:
        assert np.all(np.diff(positions) > 0) and mask.any(axis=1).all()
    assert len(groups) > n // 32  # cut into groups of about 16 frames
    assert len(_repair_groups(bad, 10**6)) == 1
    assert _repair_groups(np.zeros((10, 2), bool), 4) == []
    first_only = np.zeros((10, 2), bool)
    first_only[0] = True
    assert _repair_groups(first_only, 4) == []
