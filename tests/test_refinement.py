"""Search for missed bodies and the joining of bodies that move as one."""

from __future__ import annotations

import numpy as np

from mcubed.bodies import BodyMotion
from mcubed.refinement import (
    RefineParameters,
    _join_contact,
    inconsistency,
    merge_and_prune,
)
from mcubed.registration import FrameSurfaces, RegistrationParameters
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
