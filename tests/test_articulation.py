"""Poses registered again with the joints held together (`mcubed.articulation`)."""

from __future__ import annotations

import numpy as np
from analytic import pivot_scene_motion, pivot_scene_surfaces

from mcubed.articulation import (
    ArticulationParameters,
    register_articulated,
    tree_levels,
)
from mcubed.bodies import BodyMotion
from mcubed.parallel import Threads
from mcubed.registration import RegistrationParameters

SHAPE = (80, 80, 40)
PIVOT = np.array([40.0, 40.0, 20.0])
ANGLES = [0.0, 10.0, 20.0, 30.0, 20.0, 10.0]


def _turn(angle_deg: float) -> np.ndarray:
    a = np.radians(angle_deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def _scene(angle_deg: float) -> np.ndarray:
    """A fixed block and a rod (with a fin, so it cannot spin unseen) turning
    about the z axis through PIVOT."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    block = np.all(np.abs(ijk - PIVOT - [-8.0, 0.0, 0.0]) <= [7.0, 7.0, 7.0], axis=1)
    local = (ijk - PIVOT) @ _turn(angle_deg)  # R^T (x - pivot)
    rod = (local[:, 0] >= 0) & (local[:, 0] <= 24) & (np.hypot(local[:, 1], local[:, 2]) <= 2.0)
    fin = (local[:, 0] >= 10) & (local[:, 0] <= 20) & (np.abs(local[:, 1]) <= 0.6) & (local[:, 2] >= 0) & (
        local[:, 2] <= 5)
    return (block | rod | fin).reshape(SHAPE)


def _setup():
    templates, surfaces = pivot_scene_surfaces([_scene(a) for a in ANGLES], PIVOT[0])  # block 0, rod 1
    truth = np.array([_turn(a) for a in ANGLES])
    return templates, surfaces, truth


def test_tree_levels():
    parents = np.array([-1, 0, 1, 0, 3, 4])
    levels = tree_levels(parents)
    assert [lv.tolist() for lv in levels] == [[1, 3], [2, 4], [5]]
    assert tree_levels(np.array([-1])) == []


def test_a_pose_that_slid_off_its_joint_is_brought_back():
    templates, surfaces, truth = _setup()
    motion = pivot_scene_motion(truth, PIVOT)
    # The rod's registered poses slid 2.5 voxels along it and turned 6° off
    # the truth (what a thin limb's registration does beside phantom volume).
    rot, trans = motion.rotations.copy(), motion.translations.copy()
    for t in range(1, len(truth)):
        off = _turn(6.0)
        rot[t, 1] = truth[t] @ off
        trans[t, 1] = PIVOT + truth[t] @ [2.5, 0.0, 0.0] - rot[t, 1] @ PIVOT
    slid = BodyMotion(rot, trans)
    parents = np.array([-1, 0])
    joints = np.array([PIVOT, PIVOT])
    out = register_articulated(templates, surfaces, slid, parents, joints, RegistrationParameters(),
                               ArticulationParameters(), engine=Threads(1))
    tip = PIVOT + [24.0, 0.0, 0.0]
    for t in range(1, len(truth)):
        joint = out.rotations[t, 1] @ PIVOT + out.translations[t, 1]
        assert np.linalg.norm(joint - PIVOT) < 0.5, t
        # Its direction, that is (a thin rod's spin about itself is another matter).
        along = out.rotations[t, 1] @ [1.0, 0.0, 0.0]
        assert np.degrees(np.arccos(min(1.0, along @ truth[t][:, 0]))) < 2.0, t
        true_tip = truth[t] @ (tip - PIVOT) + PIVOT
        assert np.linalg.norm(out.rotations[t, 1] @ tip + out.translations[t, 1] - true_tip) < 1.0, t
    # The root and the reference frame are not touched.
    assert np.array_equal(out.rotations[:, 0], slid.rotations[:, 0])
    assert np.array_equal(out.rotations[0], slid.rotations[0])


def test_poses_that_agree_at_their_joints_are_kept():
    templates, surfaces, truth = _setup()
    motion = pivot_scene_motion(truth, PIVOT)
    parents = np.array([-1, 0])
    joints = np.array([PIVOT, PIVOT])
    out = register_articulated(templates, surfaces, motion, parents, joints, RegistrationParameters(),
                               ArticulationParameters(), engine=Threads(2))
    assert np.array_equal(out.rotations, motion.rotations)
    assert np.array_equal(out.translations, motion.translations)
    off = register_articulated(templates, surfaces, motion, parents, joints, RegistrationParameters(),
                               ArticulationParameters(enabled=False))
    assert off is motion


def test_kept_bodies_are_not_registered():
    templates, surfaces, truth = _setup()
    motion = pivot_scene_motion(truth, PIVOT)
    rot = motion.rotations.copy()
    rot[1:, 1] = np.einsum("tij,jk->tik", truth[1:], _turn(8.0))  # 8° off: would be registered
    start = BodyMotion(rot, motion.translations)
    kept = register_articulated(templates, surfaces, start, np.array([-1, 0]), np.array([PIVOT, PIVOT]),
                                RegistrationParameters(), ArticulationParameters(), keep=np.array([False, True]))
    assert kept is start


def test_the_same_poses_on_any_number_of_workers():
    templates, surfaces, truth = _setup()
    motion = pivot_scene_motion(truth, PIVOT)
    rot = motion.rotations.copy()
    rot[1:, 1] = np.einsum("tij,jk->tik", truth[1:], _turn(8.0))
    start = BodyMotion(rot, motion.translations)
    args = (templates, surfaces, start, np.array([-1, 0]), np.array([PIVOT, PIVOT]), RegistrationParameters(),
            ArticulationParameters())
    one = register_articulated(*args, engine=Threads(1))
    two = register_articulated(*args, engine=Threads(2))
    assert np.array_equal(one.rotations, two.rotations)
    assert np.array_equal(one.translations, two.translations)
