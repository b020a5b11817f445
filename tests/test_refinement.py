"""Search for missed bodies and the joining of bodies that move as one."""

from __future__ import annotations

import numpy as np
import pytest

from mcubed.bodies import BodyMotion
from mcubed.refinement import (
    RefineParameters,
    _join_contact,
    hidden_parts,
    inconsistency,
    merge_and_prune,
)
from mcubed.labelling import nearest_labels
from mcubed.registration import FrameSurfaces, RegistrationParameters, Templates, register_frame
from mcubed.skeleton import contact_counts
from mcubed.surface import frame_voxels

SHAPE = (80, 80, 40)
PIVOT = np.array([40.0, 40.0, 20.0])


def test_joined_contact_counts_equal_counting_again():
    """Updating the touching-pair counts as bodies join gives what counting the
    relabelled voxels again gives."""
    rng = np.random.default_rng(1)
    points = np.argwhere(rng.random((16, 16, 16)) < 0.5)
    labels = rng.integers(0, 6, len(points))
    contact = contact_counts(points, labels, 6)
    for gone, into in [(2, 4), (0, 4), (5, 1), (4, 1)]:
        _join_contact(contact, gone, into)
        labels = np.where(labels == gone, into, labels)
        assert np.array_equal(contact, contact_counts(points, labels, 6))
    assert contact.sum() == 2 * contact[1, 3]  # two bodies left: only their pairs


def _rod_scene(angle_deg: float) -> np.ndarray:
    """A fixed block and a rod with a fin turning about the z axis through PIVOT."""
    a = np.radians(angle_deg)
    turn = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    block = np.all(np.abs(ijk - PIVOT - [-8.0, 0.0, 0.0]) <= 7.0, axis=1)
    local = (ijk - PIVOT) @ turn
    rod = (local[:, 0] >= 0) & (local[:, 0] <= 24) & (np.hypot(local[:, 1], local[:, 2]) <= 2.5)
    fin = (local[:, 0] >= 4) & (local[:, 0] <= 20) & (np.abs(local[:, 1]) <= 0.6) & (local[:, 2] >= 0) & (
        local[:, 2] <= 6)
    return (block | rod | fin).reshape(SHAPE), turn


def test_merge_joins_a_body_cut_in_two_and_keeps_its_moving_neighbour():
    angles = [0.0, 12.0, 24.0, 36.0, 24.0, 12.0]
    scenes = [_rod_scene(a) for a in angles]
    fv0 = frame_voxels(scenes[0][0])
    occupied, surface = fv0.occupied, fv0.surface
    x = occupied[:, 0]
    # The block, and the rod cut across in the middle: three bodies, two moving as one.
    labels = np.where(x < PIVOT[0] - 0.5, 0, np.where(x < PIVOT[0] + 12, 1, 2))
    rot = np.tile(np.eye(3), (len(angles), 3, 1, 1))
    trans = np.zeros((len(angles), 3, 3))
    for t, (_, turn) in enumerate(scenes):
        rot[t, 1:] = turn
        trans[t, 1:] = PIVOT - turn @ PIVOT
    motion = BodyMotion(rot, trans)
    surfaces = FrameSurfaces([fv.occupied[fv.surface].astype(float) for fv in (frame_voxels(s) for s, _ in scenes)])
    probe = list(range(1, len(angles)))
    reg, params = RegistrationParameters(), RefineParameters()
    args = (occupied, surface, fv0.surface_normals(), labels, motion, surfaces, probe, reg, params)
    new_labels, new_motion, mapping = merge_and_prune(*args)
    assert mapping.tolist() in ([0, 1, 1], [1, 0, 0])
    assert np.array_equal(new_labels == mapping[0], labels == 0)
    # Starting from the inconsistency already measured changes nothing.
    known = inconsistency(occupied[surface].astype(float), labels[surface], motion, surfaces, probe,
                          params.quantile)
    again = merge_and_prune(*args, known=known)
    assert np.array_equal(again[0], new_labels) and np.array_equal(again[2], mapping)
    assert np.array_equal(again[1].rotations, new_motion.rotations)


def test_a_moving_body_whose_own_registration_was_lost_is_not_joined():
    """A rod turning against the block, whose own poses were lost (registered
    off into empty space): the block's pose explains the rod no worse than those
    lost poses, but a pose registered to the rod alone does, so the two stay
    apart."""
    angles = [0.0, 10.0, 20.0, 30.0, 20.0, 10.0]
    scenes = [_rod_scene(a) for a in angles]
    fv0 = frame_voxels(scenes[0][0])
    occupied, surface = fv0.occupied, fv0.surface
    labels = np.where(occupied[:, 0] < PIVOT[0] - 0.5, 0, 1)
    rot = np.tile(np.eye(3), (len(angles), 2, 1, 1))
    trans = np.zeros((len(angles), 2, 3))
    trans[1:, 1] = [0.0, 0.0, 30.0]  # the rod's lost poses
    motion = BodyMotion(rot, trans)
    surfaces = FrameSurfaces([fv.occupied[fv.surface].astype(float) for fv in (frame_voxels(s) for s, _ in scenes)])
    probe = list(range(1, len(angles)))
    reg, params = RegistrationParameters(), RefineParameters()
    u = inconsistency(occupied[surface].astype(float), labels[surface], motion, surfaces, probe, params.quantile)
    assert (u[labels[surface] == 1] > params.min_voxels).mean() > 0.9  # lost indeed
    new_labels, _, mapping = merge_and_prune(occupied, surface, fv0.surface_normals(), labels, motion, surfaces,
                                             probe, reg, params)
    assert mapping.tolist() == [0, 1]
    assert np.array_equal(new_labels, labels)


JUNCTION = np.array([30.0, 30.0, 40.0])


def _trunk_and_limb(angle_deg: float) -> np.ndarray:
    """A fixed upright cylinder and a thinner one hanging from its bottom,
    swinging about the x axis through their junction."""
    a = np.radians(angle_deg)
    turn = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    ijk = np.indices((60, 60, 80)).reshape(3, -1).T.astype(float) - JUNCTION
    trunk = (ijk[:, 2] >= 0) & (ijk[:, 2] <= 24) & (np.hypot(ijk[:, 0], ijk[:, 1]) <= 5)
    local = ijk @ turn
    limb = (local[:, 2] <= 0) & (local[:, 2] >= -22) & (np.hypot(local[:, 0], local[:, 1]) <= 4)
    return (trunk | limb).reshape(60, 60, 80)


def _as_one_body(volumes):
    """Surface voxels of the first volume as one body whose poses are registered
    to all of them frame after frame (a compromise when the volumes articulate)."""
    fvs = [frame_voxels(v) for v in volumes]
    surfaces = FrameSurfaces([fv.occupied[fv.surface].astype(float) for fv in fvs])
    points = fvs[0].occupied[fvs[0].surface].astype(float)
    normals = fvs[0].surface_normals()
    reg = RegistrationParameters()
    tpl = Templates(points, normals, np.zeros(len(points), np.int64), 1)
    rot = np.tile(np.eye(3), (len(volumes), 1, 1, 1))
    trans = np.zeros((len(volumes), 1, 3))
    for t in range(1, len(volumes)):
        rot[t], trans[t], _ = register_frame(tpl, surfaces.tree(t), rot[t - 1], trans[t - 1], reg)
    return points, normals, BodyMotion(rot, trans), surfaces, reg


def test_a_part_that_pulls_its_hosts_pose_is_found_and_the_rest_stays_one_body():
    """The limb pulls the one body's pose: part of it stays on the surface under
    that pose, and leaves it under the pose of the trunk's half. Whatever else
    the halves cut off, the merge joins again: the trunk ends as one body and
    the limb's far end as another."""
    angles = [0.0, 10.0, 20.0, 30.0, 20.0, 10.0, 0.0, -10.0, -20.0, -10.0]
    volumes = [_trunk_and_limb(a) for a in angles]
    points, normals, motion, surfaces, reg = _as_one_body(volumes)
    params = RefineParameters()
    probe = list(range(1, len(angles)))
    labels = np.zeros(len(points), np.int64)
    tol = params.min_voxels
    u = inconsistency(points, labels, motion, surfaces, probe, params.quantile)
    limb = points[:, 2] < JUNCTION[2] - 1
    hidden = limb & (u <= tol)
    assert hidden.sum() > 150  # what the host's own pose keeps on the surface
    new_labels, new_motion, added = hidden_parts(points, normals, labels, motion, surfaces, probe, reg, params,
                                                 tol, min_size=12)
    assert added >= 1 and new_motion.rotations.shape[1] == 1 + added
    assert (new_labels[hidden] > 0).sum() > 60
    fv0 = frame_voxels(volumes[0])
    all_labels = nearest_labels(fv0.occupied.astype(float), points, new_labels)
    merged, _, _ = merge_and_prune(fv0.occupied, fv0.surface, normals, all_labels, new_motion, surfaces, probe, reg,
                                   params)
    z = fv0.occupied[:, 2]
    assert merged.max() == 1
    trunk_body = np.bincount(merged[z > JUNCTION[2] + 1]).argmax()
    assert (merged[z > JUNCTION[2] + 1] == trunk_body).all()  # the trunk whole
    assert (merged[z < JUNCTION[2] - 12] != trunk_body).mean() > 0.9  # the limb's far half apart


def test_a_rigid_body_gives_no_hidden_part():
    angles = [0.0, 10.0, 20.0, 30.0, 20.0, 10.0]
    scenes = [_rod_scene(a) for a in angles]
    fv0 = frame_voxels(scenes[0][0])
    points = fv0.occupied[fv0.surface].astype(float)
    # Every frame is the first one turned as a whole: one rigid body.
    turns = [turn for _, turn in scenes]
    frames = [(points - PIVOT) @ turn.T + PIVOT for turn in turns]
    surfaces = FrameSurfaces([np.unique(np.rint(f), axis=0) for f in frames])
    motion = BodyMotion(np.stack(turns)[:, None], np.stack([PIVOT - turn @ PIVOT for turn in turns])[:, None])
    params, reg = RefineParameters(), RegistrationParameters()
    labels = np.zeros(len(points), np.int64)
    _, _, added = hidden_parts(points, fv0.surface_normals(), labels, motion, surfaces, list(range(1, len(angles))),
                               reg, params, tol=params.min_voxels, min_size=12)
    assert added == 0


def _block_and_slider(shift: float, height: int) -> np.ndarray:
    """A fixed block with a smaller one on its top, slid along it by ``shift`` voxels."""
    volume = np.zeros((70, 30, 40), bool)
    volume[5:65, 8:22, 5:15] = True
    start = int(30 + shift)
    volume[start:start + 14, 10:20, 15:15 + height] = True
    return volume


@pytest.mark.parametrize("height", [7, 12])
def test_a_piece_that_slides_along_its_host_is_no_hidden_part(height):
    """The slider's own pose explains it, but it does not turn about a point
    fixed in its host: so drifts a piece registered alone on a surface that
    deforms, and a skeleton's joints only turn. The taller slider's slide
    passes for a turn about a point far off (within the joint tolerance),
    which is not where the two touch."""
    volumes = [_block_and_slider(s, height) for s in [0, 2, 4, 6, 4, 2, 0, -2, -4, -2]]
    points, normals, motion, surfaces, reg = _as_one_body(volumes)
    params = RefineParameters()
    labels = np.zeros(len(points), np.int64)
    new_labels, new_motion, added = hidden_parts(points, normals, labels, motion, surfaces,
                                                 list(range(1, len(volumes))), reg, params,
                                                 tol=params.min_voxels, min_size=12)
    assert added == 0 and new_motion.rotations.shape[1] == 1
    assert (new_labels == 0).all()
