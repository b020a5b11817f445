"""Step 4: joints from body motion, the contact tree, forward kinematics (mcubed.skeleton)."""

from __future__ import annotations

import numpy as np
import pytest
from analytic import axis_angle, random_rotation

from mcubed.bodies import BodyMotion
from mcubed.skeleton import (
    Skeleton,
    body_extent,
    build_skeleton,
    contact_counts,
    forward_joint_positions,
    solve_joint,
    spanning_tree,
)

T = 50


def _parent_motion(t: int):
    """The parent's own pose (reference frame → frame t): a turn and a drift."""
    rot = axis_angle([0.2, 0.3, 1.0], 25 * np.sin(0.1 * t))
    return rot, np.array([0.4 * t, -0.2 * t, 0.1 * t])


def _child_about(joint: np.ndarray, local_rotations) -> BodyMotion:
    """Parent (body 0) and child (body 1) poses for a child turning about ``joint``
    (reference-frame point) by ``local_rotations[t]`` relative to its parent."""
    rot = np.empty((T, 2, 3, 3))
    trans = np.empty((T, 2, 3))
    for t in range(T):
        rp, tp = _parent_motion(t)
        rc = rp @ local_rotations[t]
        # The joint is carried to the same place by both bodies.
        tc = rp @ joint + tp - rc @ joint
        rot[t] = rp, rc
        trans[t] = tp, tc
    return BodyMotion(rot, trans)


def _ball(t: int) -> np.ndarray:
    return (axis_angle([1, 0, 0], 35 * np.sin(0.13 * t)) @ axis_angle([0, 1, 0], 30 * np.sin(0.29 * t + 1))
            @ axis_angle([0, 0, 1], 20 * np.sin(0.07 * t + 2)))


def test_ball_joint_is_recovered():
    joint = np.array([31.3, 17.8, 42.6])
    motion = _child_about(joint, [_ball(t) for t in range(T)])
    prior = joint + np.array([4.0, -3.0, 5.0])  # the contact centre is only roughly there
    found, residual = solve_joint(motion, 0, 1, prior)
    assert np.linalg.norm(found - joint) < 0.1
    assert residual < 1e-6


def test_ball_joint_with_pose_noise():
    rng = np.random.default_rng(0)
    joint = np.array([20.0, 25.0, 30.0])
    motion = _child_about(joint, [_ball(t) for t in range(T)])
    noisy = BodyMotion(motion.rotations, motion.translations + rng.normal(scale=0.05, size=(T, 2, 3)))
    noisy.translations[0] = motion.translations[0]
    found, residual = solve_joint(noisy, 0, 1, joint + 3.0)
    assert np.linalg.norm(found - joint) < 0.1
    assert 0 < residual < 0.2


def test_hinge_joint_axis_position_comes_from_the_prior():
    joint = np.array([10.0, 12.0, 14.0])
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    motion = _child_about(joint, [axis_angle(axis, 60 * np.sin(0.17 * t)) for t in range(T)])
    prior = joint + 2.5 * axis + np.array([2.0, -1.0, 0.0]) - (np.array([2.0, -1.0, 0.0]) @ axis) * axis
    found, _ = solve_joint(motion, 0, 1, prior)
    off = found - joint
    # On the hinge axis (within 0.1 voxel), where the prior's projection puts it.
    assert np.linalg.norm(off - (off @ axis) * axis) < 0.1
    assert off @ axis == pytest.approx(2.5, abs=0.1)


def test_bodies_that_never_move_apart_keep_the_prior():
    joint = np.array([5.0, 5.0, 5.0])
    motion = _child_about(joint, [np.eye(3)] * T)
    prior = np.array([7.0, 3.0, 6.0])
    found, residual = solve_joint(motion, 0, 1, prior)
    assert found == pytest.approx(prior)
    assert residual == pytest.approx(0.0, abs=1e-9)


def test_spanning_tree_from_contacts():
    contact = np.zeros((5, 5), int)
    for a, b, n in [(0, 1, 50), (1, 2, 30), (0, 2, 5), (2, 3, 20), (0, 3, 1)]:
        contact[a, b] = contact[b, a] = n
    parents, order = spanning_tree(contact, root=0)
    # Body 4 touches nothing: it hangs from the root.
    assert parents.tolist() == [-1, 0, 1, 2, 0]
    assert order[0] == 0 and sorted(order) == list(range(5))
    for b in order[1:]:
        assert order.index(parents[b]) < order.index(b)  # parents before children
    # Another root gives the same tree, re-rooted.
    parents, order = spanning_tree(contact, root=2)
    assert parents.tolist() == [1, 2, -1, 2, 2]


def test_contact_counts_between_touching_blocks():
    cube = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pts = np.concatenate([cube, cube + [3, 0, 0], cube + [10, 0, 0], cube + [0, 0, 3]])
    lab = np.repeat([0, 1, 2, -1], 27)  # -1: a voxel of no body
    c = contact_counts(pts, lab, 3)
    assert np.array_equal(c, c.T)
    assert c[0, 1] > 0 and c[0, 2] == 0 and c[1, 2] == 0 and np.all(np.diag(c) == 0)
    # Two 3×3 faces in contact: 9 face pairs, 24 edge pairs and 16 corner pairs.
    assert c[0, 1] == 9 + 24 + 16


def test_forward_joint_positions_keep_bone_lengths():
    rng = np.random.default_rng(1)
    n = 5
    parents = np.array([-1, 0, 1, 0, 3])
    joints = rng.uniform(0, 40, (n, 3))
    rot = np.stack([[random_rotation(rng) for _ in range(n)] for _ in range(T)])
    trans = rng.normal(scale=5, size=(T, n, 3))
    sk = Skeleton(parents=parents, order=list(range(n)), joints=joints, contact=np.zeros((n, n)),
                  joint_residuals=np.zeros(n))
    pos = forward_joint_positions(sk, BodyMotion(rot, trans))
    assert pos.shape == (T, n, 3)
    for b in range(1, n):
        lengths = np.linalg.norm(pos[:, b] - pos[:, parents[b]], axis=1)
        assert lengths == pytest.approx(np.full(T, np.linalg.norm(joints[b] - joints[parents[b]])))
    # The root joint follows the root body.
    assert pos[:, 0] == pytest.approx(np.einsum("tij,j->ti", rot[:, 0], joints[0]) + trans[:, 0])


def test_forward_joint_positions_match_both_bodies_for_consistent_motion():
    joint = np.array([30.0, 10.0, 20.0])
    motion = _child_about(joint, [_ball(t) for t in range(T)])
    sk = Skeleton(parents=np.array([-1, 0]), order=[0, 1], joints=np.array([[25.0, 10.0, 20.0], joint]),
                  contact=np.zeros((2, 2)), joint_residuals=np.zeros(2))
    pos = forward_joint_positions(sk, motion)
    by_child = np.einsum("tij,j->ti", motion.rotations[:, 1], joint) + motion.translations[:, 1]
    assert pos[:, 1] == pytest.approx(by_child)


def _block(lo, hi) -> np.ndarray:
    """Integer voxel coordinates of the box [lo, hi) [N, 3]."""
    g = np.stack(np.meshgrid(*[np.arange(a, b) for a, b in zip(lo, hi)], indexing="ij"), -1)
    return g.reshape(-1, 3)


def test_build_skeleton_of_a_three_block_chain():
    """Blocks 0–1–2 in a row (1 is the largest), ball joints between them."""
    parts = [_block((0, 0, 0), (10, 8, 8)), _block((10, 0, 0), (26, 8, 8)), _block((26, 0, 0), (34, 8, 8))]
    points = np.concatenate(parts)
    labels = np.repeat([0, 1, 2], [len(p) for p in parts])
    j01, j12 = np.array([9.5, 3.5, 3.5]), np.array([25.5, 3.5, 3.5])
    rot = np.empty((T, 3, 3, 3))
    trans = np.empty((T, 3, 3))
    for t in range(T):
        r1, t1 = _parent_motion(t)
        for b, joint, local in ((0, j01, _ball(t)), (2, j12, _ball(T - t).T)):
            rc = r1 @ local
            rot[t, b], trans[t, b] = rc, r1 @ joint + t1 - rc @ joint
        rot[t, 1], trans[t, 1] = r1, t1
    motion = BodyMotion(rot, trans)
    sizes = np.bincount(labels)
    sk = build_skeleton(motion, [points], [labels], points, labels, sizes)
    assert sk.parents.tolist() == [1, -1, 1]
    assert sk.order[0] == 1
    assert np.linalg.norm(sk.joints[0] - j01) < 0.1
    assert np.linalg.norm(sk.joints[2] - j12) < 0.1
    assert sk.joints[1] == pytest.approx(points[labels == 1].mean(axis=0))
    assert sk.joint_residuals[1] == 0.0 and np.all(sk.joint_residuals < 1e-6)


def test_parents_touch_in_the_reference_frame():
    """A body hangs from a neighbour it touches in the reference frame, even when
    its voxels, labelled by wrong poses in the other frames, touch another body
    far more (a mistracked leg lying against the wrong leg)."""
    # Torso 0, leg 1 below its one end, leg 2 below its other end.
    parts = [_block((0, 0, 8), (30, 8, 16)), _block((0, 0, 0), (4, 4, 8)), _block((26, 0, 0), (30, 4, 8))]
    points = np.concatenate(parts)
    labels = np.repeat([0, 1, 2], [len(p) for p in parts])
    # Another frame where leg 2's voxels landed beside leg 1 (and off the torso).
    moved = [parts[0], parts[1], _block((4, 0, 0), (8, 4, 8))]
    frame = np.concatenate(moved)
    motion = BodyMotion(np.tile(np.eye(3), (T, 3, 1, 1)), np.zeros((T, 3, 3)))
    sizes = np.bincount(labels)
    frames = [points] + [frame] * 4
    frame_labels = [labels] + [labels] * 4
    sk = build_skeleton(motion, frames, frame_labels, points, labels, sizes)
    assert sk.contact[2, 1] > sk.contact[2, 0]
    assert sk.parents.tolist() == [-1, 0, 0]


def _hanging_child():
    """Reference voxels of a parent block and of a 16-voxel child block below
    it (4 × 4 in section), and where they touch."""
    parts = [_block((0, 0, 16), (24, 8, 24)), _block((8, 2, 0), (12, 6, 16))]
    points = np.concatenate(parts)
    labels = np.repeat([0, 1], [len(p) for p in parts])
    return points, labels, np.array([9.5, 3.5, 15.5])


def _skeleton(points, labels, motion, **kw):
    return build_skeleton(motion, [points], [labels], points, labels, np.bincount(labels), **kw)


def test_a_joint_the_motion_holds_is_kept_where_it_is():
    """Near the contact, or far from it: where the motion holds a joint, the
    motion says where it is."""
    points, labels, contact = _hanging_child()
    for joint in (contact + [1.5, 0.0, -3.0], contact + [0.5, 0.0, -12.0]):
        sk = _skeleton(points, labels, _child_about(joint, [_ball(t) for t in range(T)]))
        assert sk.parents.tolist() == [-1, 0]
        assert np.linalg.norm(sk.joints[1] - joint) < 0.1
        assert sk.joint_residuals[1] < 1e-6


def test_a_joint_the_motion_does_not_hold_falls_back_to_the_contact():
    """A lost limb's poses (turning about a point 12 voxels down the child, and
    thrown about by 20 voxels from frame to frame) hold no joint: it stays where
    the bodies meet, with the residual of that point."""
    points, labels, contact = _hanging_child()
    far = contact + np.array([0.5, 0.0, -12.0])
    motion = _child_about(far, [_ball(t) for t in range(T)])
    rng = np.random.default_rng(0)
    motion.translations[1:, 1] += rng.normal(0.0, 20.0, (T - 1, 3))
    sk = _skeleton(points, labels, motion)
    assert np.linalg.norm(sk.joints[1] - contact) < 1e-9
    held = _skeleton(points, labels, motion, unheld_residual=np.inf)
    assert np.linalg.norm(held.joints[1] - contact) > 16 / 3  # what the motion alone gives
    assert sk.joint_residuals[1] > 5 * 2.2  # five times the child's thickness


def test_body_extent_of_a_block():
    length, thickness = body_extent(_block((0, 0, 0), (16, 4, 4)).astype(float))
    assert length == pytest.approx(15.0)
    assert thickness == pytest.approx(2.0 * np.sqrt(1.25))  # twice the std of 0, 1, 2, 3
    assert body_extent(np.zeros((1, 3))) == (0.0, 0.0)
