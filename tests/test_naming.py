"""Body names from the skeleton's geometry (mcubed.naming) on hand-built subjects."""

from __future__ import annotations

import numpy as np
import pytest

from mcubed.bvh import bvh_axes
from mcubed.naming import body_axes, body_names


def _box(lo, hi, label):
    axes = [np.arange(a, b + 1) for a, b in zip(lo, hi)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(float)
    return pts, np.full(len(pts), label)


def _subject(boxes):
    pts, labs = zip(*[_box(lo, hi, k) for k, (lo, hi) in enumerate(boxes)])
    return np.concatenate(pts), np.concatenate(labs)


def _human():
    """Z up, facing +y (so the subject's left is -x): torso, head, two two-part
    arms hanging beside the torso, two two-part legs."""
    boxes = [
        ((-6, -3, 20), (6, 3, 40)),     # 0 torso (root)
        ((-2, -2, 41), (2, 2, 47)),     # 1 head
        ((-10, -1, 28), (-8, 1, 40)),   # 2 left upper arm (x < 0)
        ((-10, -1, 18), (-8, 1, 27)),   # 3 left forearm
        ((8, -1, 28), (10, 1, 40)),     # 4 right upper arm
        ((8, -1, 18), (10, 1, 27)),     # 5 right forearm
        ((-5, -2, 10), (-1, 2, 19)),    # 6 left thigh
        ((-5, -2, 0), (-1, 2, 9)),      # 7 left shin
        ((1, -2, 10), (5, 2, 19)),      # 8 right thigh
        ((1, -2, 0), (5, 2, 9)),        # 9 right shin
    ]
    parents = np.array([-1, 0, 0, 2, 0, 4, 0, 6, 0, 8])
    joints = np.array([[0, 0, 30], [0, 0, 41], [-8, 0, 40], [-9, 0, 27], [8, 0, 40], [9, 0, 27],
                       [-3, 0, 19], [-3, 0, 9], [3, 0, 19], [3, 0, 9]], float)
    return parents, joints, *_subject(boxes)


def test_human_names_by_chain_side_and_depth():
    parents, joints, pts, labs = _human()
    names = body_names(parents, joints, pts, labs, up=2, travel=np.array([0.0, 10.0, 0.0]))
    assert names == ["root", "spine1", "leftArm1", "leftArm2", "rightArm1", "rightArm2",
                     "leftLeg1", "leftLeg2", "rightLeg1", "rightLeg2"]


def test_facing_without_travel_follows_the_file_convention():
    """Standing still, the subject faces +Z of the BVH axes, i.e. world -y for Z up:
    left and right swap relative to the walking case above."""
    parents, joints, pts, labs = _human()
    names = body_names(parents, joints, pts, labs, up=2)
    assert names[2:6] == ["rightArm1", "rightArm2", "leftArm1", "leftArm2"]
    axes = body_axes(pts[labs == 0], up=2)
    np.testing.assert_allclose(bvh_axes(2) @ axes.forward, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(np.cross(axes.up, axes.forward), axes.left)


def test_names_do_not_depend_on_body_order_or_units():
    parents, joints, pts, labs = _human()
    base = body_names(parents, joints, pts, labs, up=2, travel=np.array([0.0, 10.0, 0.0]))
    scaled = body_names(parents, 0.01 * joints + 3, 0.01 * pts + 3, labs, up=2,
                        travel=np.array([0.0, 0.1, 0.0]))
    assert scaled == base


def test_quadruped_legs_front_back_head_and_tail():
    """Y up here, lying torso along x, facing +x (walking that way): the left is
    up × forward = +y × +x = -z."""
    boxes = [
        ((0, 20, -5), (40, 30, 5)),     # 0 torso
        ((41, 26, -3), (50, 34, 3)),    # 1 head, in front and a little up
        ((-8, 27, -1), (-1, 29, 1)),    # 2 tail, behind
        ((32, 0, -5), (36, 19, -3)),    # 3 front left leg (z < 0)
        ((32, 0, 3), (36, 19, 5)),      # 4 front right leg
        ((3, 0, -5), (7, 19, -3)),      # 5 back left leg
        ((3, 0, 3), (7, 19, 5)),        # 6 back right leg
    ]
    pts, labs = _subject(boxes)
    parents = np.array([-1, 0, 0, 0, 0, 0, 0])
    joints = np.array([[20, 25, 0], [41, 28, 0], [-1, 28, 0], [34, 20, -4], [34, 20, 4],
                       [5, 20, -4], [5, 20, 4]], float)
    names = body_names(parents, joints, pts, labs, up=1, travel=np.array([20.0, 0, 0]))
    assert names == ["root", "neck1", "tail1", "frontLeftLeg1", "frontRightLeg1",
                     "backLeftLeg1", "backRightLeg1"]


def test_a_leg_whose_joint_was_solved_wrong_is_still_a_leg():
    """A galloping leg lost by the tracking gets its joint from wrong poses (here
    half-way down the leg and beside it): it still hangs down from where it
    touches the torso, to the ground."""
    boxes = [
        ((0, 20, -5), (40, 30, 5)),     # 0 torso
        ((41, 26, -3), (50, 34, 3)),    # 1 head
        ((32, 0, -5), (36, 19, -3)),    # 2 front left leg
        ((32, 0, 3), (36, 19, 5)),      # 3 front right leg
        ((3, 0, -5), (7, 19, -3)),      # 4 back left leg
        ((3, 0, 3), (7, 19, 5)),        # 5 back right leg
    ]
    pts, labs = _subject(boxes)
    parents = np.array([-1, 0, 0, 0, 0, 0])
    joints = np.array([[20, 25, 0], [41, 28, 0], [34, 20, -4], [30, 8, 10],
                       [5, 20, -4], [5, 20, 4]], float)
    names = body_names(parents, joints, pts, labs, up=1, travel=np.array([20.0, 0, 0]))
    assert names[3] == "frontRightLeg1"


def test_branches_get_letters_and_names_are_unique():
    """An upright machine: base, one column, and a gripper with two fingers."""
    boxes = [((-5, -5, 0), (5, 5, 4)), ((-1, -1, 5), (1, 1, 30)), ((-3, -1, 31), (3, 1, 33)),
             ((-3, -1, 34), (-2, 1, 40)), ((2, -1, 34), (3, 1, 40))]
    pts, labs = _subject(boxes)
    parents = np.array([-1, 0, 1, 2, 2])
    joints = np.array([[0, 0, 2], [0, 0, 5], [0, 0, 31], [-2, 0, 34], [2, 0, 34]], float)
    names = body_names(parents, joints, pts, labs, up=2)
    assert names == ["root", "spine1", "spine2", "spine3a", "spine3b"]


@pytest.mark.parametrize("up", [0, 1, 2])
def test_bvh_axes_is_a_rotation_that_puts_up_on_y(up):
    a = bvh_axes(up)
    np.testing.assert_allclose(a @ a.T, np.eye(3))
    assert np.linalg.det(a) == pytest.approx(1.0)
    u = np.zeros(3)
    u[up] = 1
    np.testing.assert_allclose(a @ u, [0, 1, 0])


def test_three_legs_a_side_get_letters_front_to_back():
    """An insect: Y up, facing +x; three legs on each side (left is -z)."""
    boxes = [((0, 20, -5), (40, 30, 5))]
    joints = [[20, 25, 0]]
    for x in (34, 18, 3):
        for z in (-5, 3):
            boxes.append(((x, 0, z), (x + 3, 19, z + 2)))
            joints.append([x + 1, 20, z + 1])
    pts, labs = _subject(boxes)
    names = body_names(np.array([-1] + [0] * 6), np.array(joints, float), pts, labs, up=1,
                       travel=np.array([20.0, 0, 0]))
    assert names == ["root", "leftLegA1", "rightLegA1", "leftLegB1", "rightLegB1", "leftLegC1", "rightLegC1"]
