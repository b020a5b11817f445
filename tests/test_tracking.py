"""Tracking of fast bodies down the skeleton (`mcubed.tracking`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from analytic import pivot_scene_motion, pivot_scene_surfaces, rotation_angle_deg

from mcubed.bodies import BodyMotion
from mcubed.errors import ParameterError
from mcubed.labelling import ReferenceLabels
from mcubed.parallel import Processes, Threads
from mcubed.pipeline import Parameters, _track_fast
from mcubed.registration import FrameSurfaces, RegistrationParameters, Templates
from mcubed.skeleton import Skeleton
from mcubed.tracking import (
    TargetTrees,
    TrackingParameters,
    fast_bodies,
    lost_bodies,
    track_fast_bodies,
    tracking_fit,
)
from mcubed.surface import frame_voxels

SHAPE = (80, 80, 40)
PIVOT = np.array([40.0, 40.0, 20.0])


def _scene(angle_deg: float) -> np.ndarray:
    """A fixed block and a flat paddle (with a notch, so no turn hides) swinging
    about the z axis through PIVOT."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    block = np.all(np.abs(ijk - PIVOT - [-8.0, 0.0, 0.0]) <= [7.0, 7.0, 7.0], axis=1)
    a = np.radians(angle_deg)
    r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    local = (ijk - PIVOT) @ r  # R^T (x - pivot)
    paddle = (local[:, 0] >= 0) & (local[:, 0] <= 30) & (np.abs(local[:, 1]) <= 1.0) & (np.abs(local[:, 2]) <= 3)
    paddle &= ~((local[:, 0] > 20) & (local[:, 2] > 1))  # the notch
    return (block | paddle).reshape(SHAPE)


def test_a_paddle_swinging_faster_than_registration_follows_is_tracked():
    # Out and back, 35° a frame: its centre moves over twice its thickness.
    angles = [0.0, 35.0, 70.0, 105.0, 70.0, 35.0, 0.0, -35.0]
    frames = len(angles)
    templates, surfaces = pivot_scene_surfaces([_scene(a) for a in angles], PIVOT[0])  # block 0, paddle 1
    truth = np.array([_rot_z(a) for a in angles])
    # Registration one frame behind: every pose is the previous frame's.
    lagging = pivot_scene_motion(np.concatenate([np.eye(3)[None], truth[:-1]]), PIVOT)
    params = TrackingParameters()
    assert list(fast_bodies(templates, lagging, params)) == [False, True]
    parents = np.array([-1, 0])
    joints = np.array([PIVOT, PIVOT])
    tracked = track_fast_bodies(templates, surfaces, lagging, parents, joints, RegistrationParameters(), params)
    for t in range(1, frames):
        assert rotation_angle_deg(tracked.rotations[t, 1] @ truth[t].T) < 3.0, t
        tip = tracked.rotations[t, 1] @ (PIVOT + [30.0, 0.0, 0.0]) + tracked.translations[t, 1]
        true_tip = truth[t] @ [30.0, 0.0, 0.0] + PIVOT
        assert np.linalg.norm(tip - true_tip) < 1.5, t
    assert np.array_equal(tracked.rotations[:, 0], lagging.rotations[:, 0])  # the root is not touched
    # The tracking's own score: the tracked poses leave less of the paddle off
    # the surface than the lagging ones; a motion without moving bodies scores 0.
    moving = np.array([False, True])
    fit = tracking_fit(templates, surfaces, tracked, moving, RegistrationParameters(), params)
    assert fit < 0.05 < tracking_fit(templates, surfaces, lagging, moving, RegistrationParameters(), params)
    assert tracking_fit(templates, surfaces, tracked, np.zeros(2, bool), RegistrationParameters(), params) == 0.0



@pytest.mark.skipif(not Processes.available(), reason="needs the fork start method")
def test_the_free_tracking_run_beside_the_anchored_one_gives_the_serial_result():
    # `pipeline._track_fast` runs the tracking without the joint anchor on
    # another core while the anchored one runs; forced down its whole path
    # (the refit, then a tracking from the moved joints), it must give what it
    # gives serially.
    angles = [0.0, 35.0, 70.0, 105.0, 70.0, 35.0, 0.0, -35.0]
    templates, surfaces = pivot_scene_surfaces([_scene(a) for a in angles], PIVOT[0])
    truth = np.array([_rot_z(a) for a in angles])
    lagging = pivot_scene_motion(np.concatenate([np.eye(3)[None], truth[:-1]]), PIVOT)
    skeleton = Skeleton(parents=np.array([-1, 0]), order=[0, 1], joints=np.array([PIVOT, PIVOT]),
                        contact=np.zeros((2, 2), np.int64), joint_residuals=np.zeros(2))
    reference = ReferenceLabels.from_points(np.rint(templates.points).astype(np.int64), templates.body, 2)
    params = Parameters(tracking=TrackingParameters(refit_above=-1.0, joint_move=0.5))
    solved = []

    def skeleton_of(motion):
        solved.append(motion)
        return replace(skeleton, joints=skeleton.joints + [0.0, 2.0, 0.0])

    fast = np.array([False, True])
    serial = _track_fast(templates, surfaces, lagging, skeleton, skeleton_of, fast, reference, params, Threads(1))
    assert len(solved) == 1 and solved[0] is not lagging  # the free tracking's joints were solved
    beside = _track_fast(templates, surfaces, lagging, skeleton, skeleton_of, fast, reference, params,
                         Processes(2))
    assert np.array_equal(beside.rotations, serial.rotations)
    assert np.array_equal(beside.translations, serial.translations)
    assert np.array_equal(solved[1].rotations, solved[0].rotations)
    assert rotation_angle_deg(serial.rotations[3, 1] @ truth[3].T) < 3.0
    # Without the refit the anchored tracking is kept, the free one never used.
    solved.clear()
    plain = replace(params, tracking=TrackingParameters())
    kept = _track_fast(templates, surfaces, lagging, skeleton, skeleton_of, fast, reference, plain, Processes(2))
    assert not solved
    anchored = track_fast_bodies(templates, surfaces, lagging, skeleton.parents, skeleton.joints,
                                 RegistrationParameters(), TrackingParameters(), tracked=fast, reference_labels=reference)
    assert np.array_equal(kept.rotations, anchored.rotations)


def test_slow_bodies_are_left_alone():
    pts = np.random.default_rng(0).normal(size=(200, 3)) * [10.0, 3.0, 3.0]
    templates = Templates(pts, np.zeros_like(pts), np.zeros(200, np.int64), 1)
    rot = np.tile(np.eye(3), (6, 1, 1, 1))
    trans = np.zeros((6, 1, 3))
    trans[:, 0, 0] = np.arange(6) * 0.5  # half a voxel per frame
    motion = BodyMotion(rot, trans)
    assert not fast_bodies(templates, motion, TrackingParameters()).any()
    tracked = track_fast_bodies(templates, FrameSurfaces([pts] * 6), motion, np.array([-1]), np.zeros((1, 3)),
                                RegistrationParameters(), TrackingParameters())
    assert tracked is motion



STILL = 52.0  # degrees: the still paddle, between the swinging one's poses


def test_a_slow_body_whose_registration_was_lost_is_tracked():
    # 5° a frame, slow enough for registration, which lost the paddle at frame
    # 2 all the same: from there on it is held 60° off, where it fits nothing.
    angles = [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0]
    frames = len(angles)
    templates, surfaces = pivot_scene_surfaces([_scene(a) for a in angles], PIVOT[0])  # block 0, paddle 1
    truth = np.array([_rot_z(a) for a in angles])
    registered = pivot_scene_motion(np.concatenate([truth[:2], np.tile(_rot_z(60.0), (frames - 2, 1, 1))]), PIVOT)
    params = TrackingParameters()
    reg = RegistrationParameters()
    assert not fast_bodies(templates, registered, params).any()  # it hardly moves
    lost = lost_bodies(templates, surfaces, registered, reg.min_trim_voxels, params)
    assert list(lost) == [False, True]
    assert not lost_bodies(templates, surfaces, pivot_scene_motion(truth, PIVOT), reg.min_trim_voxels, params).any()
    assert not lost_bodies(templates, surfaces, registered, reg.min_trim_voxels,
                           TrackingParameters(lost_above=1.0)).any()
    tracked = track_fast_bodies(templates, surfaces, registered, np.array([-1, 0]), np.array([PIVOT, PIVOT]), reg,
                                params, tracked=lost)
    for t in range(1, frames):
        assert rotation_angle_deg(tracked.rotations[t, 1] @ truth[t].T) < 3.0, t


def _two_paddle_scene(angle_deg: float) -> np.ndarray:
    """The block with the swinging paddle of `_scene`, and a second paddle held
    still at STILL degrees from the same pivot."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    local = (ijk - PIVOT) @ _rot_z(STILL)
    still = (local[:, 0] >= 3) & (local[:, 0] <= 30) & (np.abs(local[:, 1]) <= 1.0) & (np.abs(local[:, 2]) <= 3)
    return _scene(angle_deg) | still.reshape(SHAPE)


def test_a_fast_body_swinging_past_another_is_tracked_on_its_own_surface():
    # From 35°, the still paddle at 52° is nearer than the swinging paddle's own
    # 70°: ICP on the whole surface settles on the still paddle, which it fits
    # as well as its own. Only the surface the other bodies do not explain is
    # left to the swinging paddle.
    angles = [0.0, 35.0, 70.0, 105.0, 70.0, 35.0]
    frames = len(angles)
    volumes = [_two_paddle_scene(a) for a in angles]
    fv0 = frame_voxels(volumes[0])
    occupied = fv0.occupied
    rel = (occupied - PIVOT) @ _rot_z(STILL)
    labels = np.where((rel[:, 0] >= 2.5) & (np.abs(rel[:, 1]) <= 1.5), 2,
                      np.where(occupied[:, 0] >= PIVOT[0] - 0.5, 1, 0))  # block 0, swinging 1, still 2
    surface = fv0.surface
    templates = Templates.from_labels(occupied[surface].astype(float), fv0.surface_normals(), labels[surface], 3, 400)
    surfaces = FrameSurfaces([fv.occupied[fv.surface].astype(float) for fv in map(frame_voxels, volumes)])
    truth = np.array([_rot_z(a) for a in angles])
    # Registration one frame behind, as in the test above.
    rot = np.tile(np.eye(3), (frames, 3, 1, 1))
    rot[1:, 1] = truth[:-1]
    trans = np.zeros((frames, 3, 3))
    trans[:, 1] = PIVOT - np.einsum("tij,j->ti", rot[:, 1], PIVOT)
    lagging = BodyMotion(rot, trans)
    parents = np.array([-1, 0, 0])
    joints = np.array([PIVOT, PIVOT, PIVOT])
    fast = np.array([False, True, False])
    reference = ReferenceLabels.from_points(occupied, labels, 3)

    def worst(params: TrackingParameters, ref: ReferenceLabels | None) -> float:
        tracked = track_fast_bodies(templates, surfaces, lagging, parents, joints, RegistrationParameters(), params,
                                    tracked=fast, reference_labels=ref)
        return max(rotation_angle_deg(tracked.rotations[t, 1] @ truth[t].T) for t in range(1, frames))

    assert worst(TrackingParameters(), reference) < 3.0
    # Without the reference labels, or with the radius at 0, it is caught.
    assert worst(TrackingParameters(), None) > 10.0
    assert worst(TrackingParameters(exclusive_radius=0.0), reference) > 10.0
    # The targets one tracking built serve the next from the same slow poses,
    # with the same result; a slow body that moved gets its frame a new one.
    params, radius, slow = TrackingParameters(), TrackingParameters().exclusive_radius, np.array([0, 2])
    targets = TargetTrees()
    first = track_fast_bodies(templates, surfaces, lagging, parents, joints, RegistrationParameters(), params,
                              tracked=fast, reference_labels=reference, targets=targets)
    kept = targets.get(surfaces, 2, reference, lagging.rotations[2], lagging.translations[2], slow, radius)
    again = track_fast_bodies(templates, surfaces, lagging, parents, joints, RegistrationParameters(), params,
                              tracked=fast, reference_labels=reference, targets=targets)
    alone = track_fast_bodies(templates, surfaces, lagging, parents, joints, RegistrationParameters(), params,
                              tracked=fast, reference_labels=reference)
    assert np.array_equal(first.rotations, again.rotations) and np.array_equal(first.rotations, alone.rotations)
    assert targets.get(surfaces, 2, reference, lagging.rotations[2], lagging.translations[2], slow, radius) is kept
    moved = lagging.rotations[2].copy()
    moved[2] = _rot_z(STILL + 20.0)
    assert targets.get(surfaces, 2, reference, moved, lagging.translations[2], slow, radius) is not kept


def _rot_z(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_all_starts_are_registered_at_once_and_the_best_kept_per_body():
    """`_best_start` registers every start in one batch of copies of the bodies;
    per body it keeps the start whose result leaves the fewest points off the
    surface, the earliest on a tie, as registering the starts one by one."""
    from mcubed.registration import outlier_fraction, register_frame
    from mcubed.tracking import _best_start

    angle = np.radians(35.0)
    turned = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0, 0, 1.0]])
    templates, surfaces = pivot_scene_surfaces([_scene(0.0), _scene(35.0)], PIVOT[0])  # block 0, paddle 1
    tree = surfaces.tree(1)
    eye = np.eye(3)
    # The paddle right only from the second start (the third repeats it: a
    # tie), the block right from all three.
    starts = [np.stack([eye, eye]), np.stack([eye, turned]), np.stack([eye, turned])]
    joints, targets = np.array([PIVOT, PIVOT]), np.array([PIVOT, PIVOT])
    icp, params = RegistrationParameters(iterations=3), TrackingParameters()
    tol = RegistrationParameters().min_trim_voxels
    rot, trans, score = _best_start(templates, tree, starts, joints, targets, icp, params, tol)
    one_by_one = []
    for r0 in starts:
        r, t, _ = register_frame(templates, tree, r0, targets - np.einsum("bij,bj->bi", r0, joints), icp,
                                 anchors=(joints, targets), anchor_weight=params.anchor_weight)
        one_by_one.append((r, t, outlier_fraction(templates, tree, r, t, tol)))
    scores = np.array([s for _, _, s in one_by_one])
    chosen = np.argmin(scores, axis=0)
    assert list(chosen) == [0, 1]  # the earliest of equal scores
    assert np.array_equal(score, scores.min(axis=0))
    for b, k in enumerate(chosen):
        np.testing.assert_allclose(rot[b], one_by_one[k][0][b], rtol=0, atol=1e-9)
        np.testing.assert_allclose(trans[b], one_by_one[k][1][b], rtol=0, atol=1e-9)
    assert rotation_angle_deg(rot[1] @ turned.T) < 3.0


def test_a_paddle_lost_by_the_search_is_found_again_at_a_pose_it_held_before():
    # Out by 20° a frame, then back in one frame: 100° is beyond the turned
    # starts, but the tracking fitted the paddle at 20° before.
    angles = [0.0, 20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 20.0]
    frames = len(angles)
    templates, surfaces = pivot_scene_surfaces([_scene(a) for a in angles], PIVOT[0])
    truth = np.array([_rot_z(a) for a in angles])
    lagging = pivot_scene_motion(np.concatenate([np.eye(3)[None], truth[:-1]]), PIVOT)  # registration one frame behind
    args = (templates, surfaces, lagging, np.array([-1, 0]), np.array([PIVOT, PIVOT]), RegistrationParameters())
    fast = np.array([False, True])
    tracked = track_fast_bodies(*args, TrackingParameters(), tracked=fast)
    for t in range(1, frames):
        assert rotation_angle_deg(tracked.rotations[t, 1] @ truth[t].T) < 3.0, t
    # Without the remembered poses, the last frame is lost.
    forgetful = track_fast_bodies(*args, TrackingParameters(memory_starts=0), tracked=fast)
    assert rotation_angle_deg(forgetful.rotations[-1, 1] @ truth[-1].T) > 30.0
    # Nor is it found when it is tracked but not searched for (a slow lost body).
    unsearched = track_fast_bodies(*args, TrackingParameters(), tracked=fast, searched=np.zeros(2, bool))
    assert rotation_angle_deg(unsearched.rotations[-1, 1] @ truth[-1].T) > 30.0
    assert rotation_angle_deg(unsearched.rotations[1, 1] @ truth[1].T) < 3.0  # tracked all the same


def _sliding_scene(slide: float, length: float = 30.0) -> np.ndarray:
    """The block of `_scene` and a rod along x from the pivot, pulled out along
    its own axis by ``slide`` voxels (a limb whose attachment glides, as a
    horse's foreleg does on its trunk)."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    block = np.all(np.abs(ijk - PIVOT - [-8.0, 0.0, 0.0]) <= [7.0, 7.0, 7.0], axis=1)
    local = ijk - PIVOT - [slide, 0.0, 0.0]
    rod = (local[:, 0] >= 0) & (local[:, 0] <= length) & (np.abs(local[:, 1]) <= 1.5) & (np.abs(local[:, 2]) <= 1.5)
    return (block | rod).reshape(SHAPE)


def test_a_tracked_limb_that_slid_along_its_axis_is_found_without_the_anchor():
    from mcubed.tracking import slide_tracked

    slides = [0.0, 4.0, 6.0, 8.0, 8.0, 0.0]
    templates, surfaces = pivot_scene_surfaces([_sliding_scene(s) for s in slides], PIVOT[0])  # block 0, rod 1
    # The tracking held the rod at its joint: where it was in frame 0.
    anchored = pivot_scene_motion(np.tile(np.eye(3), (len(slides), 1, 1)), PIVOT)
    reg, params = RegistrationParameters(), TrackingParameters()
    rod = np.array([False, True])
    found = slide_tracked(templates, surfaces, anchored, rod, reg, params)
    for t, s in enumerate(slides):
        assert rotation_angle_deg(found.rotations[t, 1]) < 3.0, t
        # To the score's precision: a slide of less than its 1.5-voxel
        # tolerance leaves no point off the surface.
        np.testing.assert_allclose(found.translations[t, 1], [s, 0.0, 0.0], atol=1.5, err_msg=str(t))
    # Where the anchored pose fits, it is kept as it is; the block is not searched.
    for t in (0, 5):
        assert np.array_equal(found.rotations[t], anchored.rotations[t])
        assert np.array_equal(found.translations[t], anchored.translations[t])
    assert np.array_equal(found.translations[:, 0], anchored.translations[:, 0])
    # Only the slid starts reach the far poses: ICP from the anchored pose alone
    # leaves the rod's ends a few voxels off, where trimming drops them.
    near = slide_tracked(templates, surfaces, anchored, rod, reg, replace(params, slides=(0.2,)))
    assert abs(near.translations[3, 1, 0] - 8.0) > 4.0
    assert slide_tracked(templates, surfaces, anchored, rod, reg, replace(params, slides=())) is anchored

    # A rod too short for its smallest slide to exceed the score's tolerance
    # (a tenth of a voxel per spread here) is not slid at all.
    short, _ = pivot_scene_surfaces([_sliding_scene(s, length=5.0) for s in slides], PIVOT[0])
    assert slide_tracked(short, surfaces, anchored, rod, reg, params) is anchored
    with pytest.raises(ParameterError, match="slides must be positive"):
        Parameters(tracking=TrackingParameters(slides=(0.0, 0.4))).validate()


def test_slides_are_chosen_over_the_sequence_not_frame_by_frame():
    from mcubed.steady import steady_path

    # Two choices per frame for one body: 0 stays put, 1 is slid by one spread.
    # Frame by frame the slid one fits a hair better every other frame; over
    # the sequence that is not worth jumping for, while a long stretch where it
    # fits much better is.
    frames = 12
    cost = np.zeros((frames, 2, 1))
    cost[::2, 1, 0] = -0.01
    cost[1::2, 1, 0] = 0.05
    cost[6:, 1, 0] = -0.2
    offset = np.zeros((frames, 2, 1))
    offset[:, 1, 0] = 1.0
    assert list(steady_path(cost, offset, 0.0)[:, 0]) == [1, 0, 1, 0, 1, 0, 1, 1, 1, 1, 1, 1]
    assert list(steady_path(cost, offset, 0.1)[:, 0]) == [0] * 6 + [1] * 6
    # On a tie the lower choice (the tracked pose) is kept.
    assert not steady_path(np.zeros((4, 3, 2)), np.zeros((4, 3, 2)), 0.1).any()
