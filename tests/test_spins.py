"""A limb's turn about its own bone held steady where its voxels do not show it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from analytic import pivot_scene_motion, pivot_scene_surfaces, rotation_angle_deg

from mcubed.errors import ParameterError
from mcubed.parallel import Threads
from mcubed.pipeline import Parameters
from mcubed.registration import outlier_fraction
from mcubed.spins import SpinParameters, bone_axes, steady_spins
from mcubed.synth.model import axis_rotation

SHAPE = (80, 80, 40)
PIVOT = np.array([40.0, 40.0, 20.0])
TOL = 1.5  # `RegistrationParameters.min_trim_voxels`
SWINGS = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]


def _scene(swing_deg: float, twist_deg: float, flat: bool) -> np.ndarray:
    """A fixed block and a limb hanging from it at `PIVOT` along x, swung about
    z and twisted about its own axis: a round rod (a twist its voxels cannot
    show) or a flat paddle (one they do)."""
    ijk = np.indices(SHAPE).reshape(3, -1).T.astype(float)
    block = np.all(np.abs(ijk - PIVOT - [-8.0, 0.0, 0.0]) <= [7.0, 7.0, 7.0], axis=1)
    turn = axis_rotation(2, np.radians(swing_deg)) @ axis_rotation(0, np.radians(twist_deg))
    local = (ijk - PIVOT) @ turn  # into the limb's own frame
    along = (local[:, 0] >= 0.0) & (local[:, 0] <= 24.0)
    if flat:
        across = (np.abs(local[:, 1]) <= 4.0) & (np.abs(local[:, 2]) <= 1.0)
    else:
        across = local[:, 1] ** 2 + local[:, 2] ** 2 <= 2.6**2
    return (block | (along & across)).reshape(SHAPE)


def _limb_motion(twists_deg) -> np.ndarray:
    return np.stack([axis_rotation(2, np.radians(s)) @ axis_rotation(0, np.radians(w))
                     for s, w in zip(SWINGS, twists_deg)])


def _twist_steps_deg(rot: np.ndarray) -> np.ndarray:
    return np.array([rotation_angle_deg(a.T @ b) for a, b in zip(rot[:-1], rot[1:])])


PARENTS = np.array([-1, 0])
JOINTS = np.stack([PIVOT, PIVOT])


def test_a_round_limb_spun_at_random_by_its_registration_is_held_steady():
    # The rod only swings; its registered poses also turn it about its own
    # axis at random, which its voxels do not show.
    templates, surfaces = pivot_scene_surfaces([_scene(s, 0.0, flat=False) for s in SWINGS], PIVOT[0])
    spun = [0.0, 130.0, -70.0, 160.0, 40.0, -150.0, 90.0, 10.0]
    registered = pivot_scene_motion(_limb_motion(spun), PIVOT)
    steady = steady_spins(templates, surfaces, registered, PARENTS, JOINTS, TOL)

    # The steps between frames are the swing's 10°, give or take less than one
    # candidate step (30°), not the registration's spins of up to 310°.
    assert _twist_steps_deg(registered.rotations[:, 1]).max() > 150.0
    assert _twist_steps_deg(steady.rotations[:, 1]).max() < 10.0 + 30.0
    for t in range(len(SWINGS)):
        tree = surfaces.tree(t)
        before = outlier_fraction(templates, tree, registered.rotations[t], registered.translations[t], TOL)
        after = outlier_fraction(templates, tree, steady.rotations[t], steady.translations[t], TOL)
        assert after[1] <= before[1] + SpinParameters().margin, t
        # Every turn is about the joint, which stays where it was.
        np.testing.assert_allclose(steady.rotations[t, 1] @ PIVOT + steady.translations[t, 1],
                                   registered.rotations[t, 1] @ PIVOT + registered.translations[t, 1], atol=1e-9)
    # The frames are scored on forked workers; in one thread, the same result.
    serial = steady_spins(templates, surfaces, registered, PARENTS, JOINTS, TOL, engine=Threads(workers=1))
    np.testing.assert_array_equal(serial.rotations, steady.rotations)
    np.testing.assert_array_equal(serial.translations, steady.translations)
    # The block, the root, is never turned; the reference frame keeps its identity.
    assert np.array_equal(steady.rotations[:, 0], registered.rotations[:, 0])
    assert np.array_equal(steady.rotations[0], registered.rotations[0])


def test_a_twist_that_the_voxels_show_is_kept():
    twists = [0.0, 8.0, 16.0, 24.0, 32.0, 40.0, 48.0, 56.0]
    templates, surfaces = pivot_scene_surfaces([_scene(s, w, flat=True) for s, w in zip(SWINGS, twists)],
                                               PIVOT[0])
    registered = pivot_scene_motion(_limb_motion(twists), PIVOT)
    steady = steady_spins(templates, surfaces, registered, PARENTS, JOINTS, TOL)
    np.testing.assert_array_equal(steady.rotations, registered.rotations)
    np.testing.assert_array_equal(steady.translations, registered.translations)


def test_spins_disabled_or_without_a_long_bone_leave_the_motion_alone():
    templates, surfaces = pivot_scene_surfaces([_scene(s, 0.0, flat=False) for s in SWINGS], PIVOT[0])
    registered = pivot_scene_motion(_limb_motion([0.0, 90.0] * 4), PIVOT)
    off = SpinParameters(enabled=False)
    assert steady_spins(templates, surfaces, registered, PARENTS, JOINTS, TOL, off) is registered
    # A joint at the rod's centre leaves no bone to turn about.
    axes, length = bone_axes(templates, PARENTS, JOINTS)
    np.testing.assert_allclose(axes[1], [1.0, 0.0, 0.0], atol=0.05)
    centre = JOINTS.copy()
    centre[1] = PIVOT + length[1] * axes[1]
    assert steady_spins(templates, surfaces, registered, PARENTS, centre, TOL) is registered
    with pytest.raises(ParameterError, match="spin turns"):
        Parameters(spins=replace(SpinParameters(), turns=0)).validate()


def test_a_bone_runs_to_the_one_child_joint():
    templates, _ = pivot_scene_surfaces([_scene(0.0, 0.0, flat=False)], PIVOT[0])
    # A chain block -> rod -> a third body hanging off the rod's far end: the
    # rod's bone runs to that body's joint, wherever its template's centre is.
    parents = np.array([-1, 0, 1])
    joints = np.stack([PIVOT, PIVOT, PIVOT + [20.0, 5.0, 0.0]])
    axes, length = bone_axes(templates, parents, joints)
    np.testing.assert_allclose(axes[1], np.array([20.0, 5.0, 0.0]) / np.hypot(20.0, 5.0))
    assert length[1] == pytest.approx(np.hypot(20.0, 5.0))
