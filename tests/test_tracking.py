"""Tracking of fast bodies down the skeleton (`mcubed.tracking`)."""

from __future__ import annotations

import numpy as np
from analytic import pivot_scene_surfaces, rotation_angle_deg

from mcubed.bodies import BodyMotion
from mcubed.registration import FrameSurfaces, RegistrationParameters, Templates
from mcubed.tracking import TrackingParameters, fast_bodies, track_fast_bodies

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
    truth = np.array([[[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
                      for a in np.radians(angles)])
    # Registration one frame behind: every pose is the previous frame's.
    rot = np.tile(np.eye(3), (frames, 2, 1, 1))
    trans = np.zeros((frames, 2, 3))
    rot[1:, 1] = truth[:-1]
    trans[:, 1] = PIVOT - np.einsum("tij,j->ti", rot[:, 1], PIVOT)
    lagging = BodyMotion(rot, trans)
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
