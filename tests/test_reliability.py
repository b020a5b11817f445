"""How far each body's pose can be trusted (`mcubed.reliability`), and joints
solved from the frames where it can (`mcubed.skeleton.build_skeleton`)."""

from __future__ import annotations

import numpy as np
from analytic import axis_angle

from mcubed.bodies import BodyMotion
from mcubed.labelling import ReferenceLabels
from mcubed.parallel import Processes, Threads
from mcubed.registration import FrameSurfaces, Templates
from mcubed.reliability import pose_reliability, reliable_frames
from mcubed.skeleton import build_skeleton
from mcubed.surface import frame_voxels

SHAPE = (72, 72, 24)
PIVOT = np.array([36.0, 36.0, 12.0])
STILL = 60.0  # degrees: the second paddle, which never moves


def _rot_z(angle_deg: float) -> np.ndarray:
    return axis_angle([0.0, 0.0, 1.0], angle_deg)


def _paddle(ijk: np.ndarray, angle_deg: float) -> np.ndarray:
    local = (ijk - PIVOT) @ _rot_z(angle_deg)  # R^T (x - pivot)
    return (local[:, 0] >= 3) & (local[:, 0] <= 26) & (np.abs(local[:, 1]) <= 1.0) & (np.abs(local[:, 2]) <= 3)


def _scene(angle_deg: float) -> np.ndarray:
    """A block, a paddle swinging about z through PIVOT, and a still paddle."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    block = np.all(np.abs(ijk - PIVOT - [-8.0, 0.0, 0.0]) <= [6.0, 6.0, 6.0], axis=1)
    return (block | _paddle(ijk, angle_deg) | _paddle(ijk, STILL)).reshape(SHAPE)


def _setup(angles):
    volumes = [_scene(a) for a in angles]
    fv0 = frame_voxels(volumes[0])
    occupied = fv0.occupied
    ijk = occupied.astype(float)
    labels = np.where(_paddle(ijk, STILL), 2, np.where(_paddle(ijk, angles[0]), 1, 0))
    surf = fv0.surface
    templates = Templates.from_labels(ijk[surf], fv0.surface_normals(), labels[surf], 3, 400)
    surfaces = FrameSurfaces([fv.occupied[fv.surface].astype(float) for fv in map(frame_voxels, volumes)])
    return occupied, labels, templates, surfaces


def _about_pivot(angles_of_body_1) -> BodyMotion:
    frames = len(angles_of_body_1)
    rot = np.tile(np.eye(3), (frames, 3, 1, 1))
    trans = np.zeros((frames, 3, 3))
    for t, a in enumerate(angles_of_body_1):
        rot[t, 1] = _rot_z(a)
        trans[t, 1] = PIVOT - rot[t, 1] @ PIVOT
    return BodyMotion(rot, trans)


def test_a_pose_lost_on_another_body_s_surface_is_not_reliable():
    # The swinging paddle goes from 0 to 90°, past the still one at 60°. In
    # frames 3 and 4 its pose is "lost" on the still paddle: its template lies
    # on a surface there as closely as on its own, but on one the still
    # paddle explains.
    angles = [0.0, 15.0, 30.0, 45.0, 75.0, 90.0]
    occupied, labels, templates, surfaces = _setup(angles)
    reference = ReferenceLabels.from_points(occupied, labels, 3)
    truth = _about_pivot(angles)
    lost = _about_pivot([0.0, 15.0, 30.0, STILL, STILL, 90.0])
    w_true = pose_reliability(templates, surfaces, reference, truth, radius=1.0, tolerance=1.5)
    w_lost = pose_reliability(templates, surfaces, reference, lost, radius=1.0, tolerance=1.5)
    assert w_true.shape == (6, 3)
    # Frame by frame in this thread or on forked processes: the same shares.
    assert np.array_equal(w_true, pose_reliability(templates, surfaces, reference, truth, radius=1.0,
                                                   tolerance=1.5, engine=Threads(1)))
    if Processes.available():
        assert np.array_equal(w_true, pose_reliability(templates, surfaces, reference, truth, radius=1.0,
                                                       tolerance=1.5, engine=Processes(2)))
    assert np.all(w_true[:, 1] > 0.6)
    assert np.all(w_lost[3:5, 1] < 0.15)
    assert np.allclose(w_lost[[0, 1, 2, 5], 1], w_true[[0, 1, 2, 5], 1])
    # On the whole surface the lost pose looks as good as the true one: the
    # distances alone cannot tell.
    sel = templates.body == 1
    for t in (3, 4):
        moved = templates.points[sel] @ lost.rotations[t, 1].T + lost.translations[t, 1]
        assert np.mean(surfaces.tree(t).query(moved)[0] <= 1.5) > 0.9
    # The block, which does not move, is reliable throughout; so is the still
    # paddle, except where the lost pose lies on it and claims its surface.
    assert np.all(w_lost[:, 0] > 0.6)
    assert np.all(w_lost[[0, 1, 2, 5], 2] > 0.6) and np.all(w_lost[3:5, 2] < 0.15)


def test_frames_without_voxels_have_no_reliable_pose():
    occupied, labels, templates, surfaces = _setup([0.0, 10.0])
    reference = ReferenceLabels.from_points(occupied, labels, 3)
    empty = FrameSurfaces([surfaces.points[0], np.zeros((0, 3))])
    w = pose_reliability(templates, empty, reference, _about_pivot([0.0, 10.0]), radius=1.0, tolerance=1.5)
    assert np.all(w[1] == 0.0) and np.all(w[0] > 0.6)


def test_reliable_frames_are_judged_against_each_body_s_own_best():
    rng = np.random.default_rng(0)
    steady = 0.55 + 0.05 * rng.random(40)  # a thin part: never high, never lost
    lost = np.where(np.arange(40) % 4 == 0, 0.05, 0.9)
    assert reliable_frames(steady, steady, 0.8, 10) is None  # every frame kept
    kept = reliable_frames(steady, lost, 0.8, 10)
    assert kept.tolist() == [t for t in range(40) if t % 4]
    # Too few frames left: the caller falls back to all of them.
    assert reliable_frames(steady, lost, 0.8, 31) is None


def _block(lo, hi) -> np.ndarray:
    return np.indices(np.subtract(hi, lo)).reshape(3, -1).T + np.asarray(lo)


def test_a_joint_is_solved_from_the_frames_where_both_poses_hold():
    """A child block turning about a joint below its parent; in a third of the
    frames its pose is lost (turned about another point). The joint solved
    over all frames is pulled off; from the reliable frames it is exact."""
    parts = [_block((0, 0, 16), (24, 8, 24)), _block((8, 2, 0), (12, 6, 16))]
    points = np.concatenate(parts)
    labels = np.repeat([0, 1], [len(p) for p in parts])
    joint, wrong = np.array([9.5, 3.5, 15.5]), np.array([30.0, -6.0, 2.0])
    frames = 60
    rot = np.tile(np.eye(3), (frames, 2, 1, 1))
    trans = np.zeros((frames, 2, 3))
    bad = np.arange(frames) % 3 == 1
    for t in range(frames):
        r = axis_angle([1.0, 0.4, 0.2], 40 * np.sin(0.17 * t)) @ axis_angle([0.0, 1.0, 0.0], 25 * np.sin(0.31 * t))
        centre = wrong if bad[t] else joint
        rot[t, 1], trans[t, 1] = r, centre - r @ centre
    motion = BodyMotion(rot, trans)
    reliability = np.where(bad, 0.1, 0.9)[:, None].repeat(2, axis=1)
    reliability[:, 0] = 0.95

    def skeleton(**kw):
        return build_skeleton(motion, [points], [labels], points, labels, np.bincount(labels), **kw)

    assert np.linalg.norm(skeleton().joints[1] - joint) > 3.0
    held = skeleton(reliability=reliability)
    assert np.linalg.norm(held.joints[1] - joint) < 1e-6
    # The residual still speaks for every frame, lost ones included.
    assert held.joint_residuals[1] > 1.0
