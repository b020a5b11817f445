"""Degradations (`mcubed.synth.degrade`, ``human(arm_rest=True)``) and what the
pipeline does with them: specks ignored (`mcubed.denoise`), empty
frames bridged (`mcubed.bridging`), the human's key joints found through 2 %
of flipped voxels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mcubed.bodies import BodyMotion
from mcubed.bridging import (
    FrameSubset,
    bridge_motion,
    expand_motion,
    expand_offsets,
    expand_positions,
    missing_frames,
)
from mcubed.denoise import remove_specks
from mcubed.errors import InputError
from mcubed.evaluate import evaluate
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.synth.degrade import (
    degraded_ground_truth,
    drop_frames,
    empty_frames,
    flip_frame,
    flip_voxels,
    noise_box,
    pick_frames,
)
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import _Waves, arm_rest_weight, human, robot_arm
from mcubed.volumes import VolumeSequence


def _blob(shape=(40, 30, 50)) -> np.ndarray:
    """A solid ellipsoid and a thinner capsule-like bar touching it."""
    x, y, z = np.indices(shape)
    body = ((x - 20) / 9.0) ** 2 + ((y - 15) / 7.0) ** 2 + ((z - 20) / 12.0) ** 2 <= 1.0
    bar = (np.abs(x - 20) <= 2) & (np.abs(y - 15) <= 2) & (z >= 20) & (z <= 44)
    return body | bar


# --------------------------------------------------------------------------- voxel flips


def test_flip_count_is_the_fraction_of_occupied_voxels_inside_the_grown_box():
    frame = _blob()
    out = flip_frame(frame, 0.02, np.random.default_rng(3))
    flipped = out ^ frame
    assert flipped.sum() == round(0.02 * frame.sum())
    box = noise_box(frame)
    inside = np.zeros_like(frame)
    inside[box] = True
    assert not (flipped & ~inside).any()
    # The box is grown by 10 % of its longest side (and clipped to the grid).
    occ = np.argwhere(frame)
    lo, hi = occ.min(0), occ.max(0) + 1
    grow = int(np.ceil(0.1 * (hi - lo).max()))
    assert [s.start for s in box] == list(np.maximum(lo - grow, 0))
    assert [s.stop for s in box] == list(np.minimum(hi + grow, frame.shape))
    # Both kinds of fault appear: holes in the subject, specks around it.
    assert (flipped & frame).any() and (flipped & ~frame).any()


def test_flips_are_seeded_per_frame_and_leave_the_input_alone():
    occ = np.stack([_blob(), np.roll(_blob(), 3, axis=0)])
    before = occ.copy()
    a = flip_voxels(occ, 0.05, seed=7)
    assert np.array_equal(occ, before)
    assert np.array_equal(a, flip_voxels(occ, 0.05, seed=7))
    assert not np.array_equal(a, flip_voxels(occ, 0.05, seed=8))
    # Frame t's noise depends on (seed, t) only: the sequence can be degraded frame by frame.
    assert np.array_equal(a[1], flip_frame(occ[1], 0.05, np.random.default_rng([7, 1])))
    assert np.array_equal(flip_voxels(occ, 0.0), occ)
    empty = np.zeros((2, 5, 5, 5), bool)
    assert not flip_voxels(empty, 0.5).any()
    with pytest.raises(ValueError):
        flip_frame(occ[0], -0.1, np.random.default_rng(0))


def test_pick_frames_are_inner_distinct_and_seeded():
    for seed in range(20):
        f = pick_frames(30, 4, seed=seed)
        assert f.size == 4 and np.unique(f).size == 4
        assert f.min() >= 1 and f.max() <= 28
    assert np.array_equal(pick_frames(30, 4, seed=5), pick_frames(30, 4, seed=5))
    with pytest.raises(ValueError):
        pick_frames(4, 3)


def test_degraded_ground_truth_labels_the_degraded_voxels():
    seq = robot_arm(n_frames=4)
    clean, grid, gt = render_sequence(seq, resolution=32)
    noisy = empty_frames(flip_voxels(clean, 0.05, seed=1), [2])
    dgt = degraded_ground_truth(gt, clean, noisy)
    counts = noisy.reshape(4, -1).sum(1)
    assert np.array_equal(np.diff(dgt.voxel_label_offsets), counts)
    assert counts[2] == 0
    for t in (0, 1, 3):
        labels = dgt.frame_labels(t)
        kept = clean[t][noisy[t]]  # degraded voxels that belong to the subject
        assert np.all(labels[~kept] == -1) and np.all(labels[kept] >= 0)
        full = np.full(grid.shape, -1)
        full[clean[t]] = gt.frame_labels(t)
        assert np.array_equal(labels, full[noisy[t]])
    assert np.array_equal(dgt.joint_positions, gt.joint_positions)


# --------------------------------------------------------------------------- arm held against the torso


def test_arm_rest_weight_holds_the_middle_third_and_eases_in_and_out():
    w = arm_rest_weight(_Waves(90, 25.0, 0))
    assert np.allclose(w[30:60], 1.0)
    assert w[0] == 0.0 and w[-1] == 0.0
    assert np.all((w >= 0) & (w <= 1))
    assert np.abs(np.diff(w)).max() < 0.15  # no jump in or out
    assert np.all(np.diff(w[:30]) >= 0) and np.all(np.diff(w[60:]) <= 0)


def test_arm_rest_human_holds_its_left_arm_against_the_torso():
    plain, rest = human(seed=2), human(seed=2, arm_rest=True)
    assert np.array_equal(plain.body_transforms, human(seed=2, arm_rest=False).body_transforms)
    model = rest.model
    torso = model.body_names.index("torso")
    arm = {s: model.body_names.index(f"forearm_{s}") for s in "lr"}

    def elbow_in_torso(seq, side):
        m = np.linalg.inv(seq.body_transforms[:, torso])
        p = seq.joint_positions[:, arm[side]]
        return np.einsum("tij,tj->ti", m[:, :3, :3], p) + m[:, :3, 3]

    rest_elbow = model.rest_joints[arm["l"]]
    held = np.linalg.norm(elbow_in_torso(rest, "l")[30:60] - rest_elbow, axis=1)
    assert held.max() < 0.03  # within 3 cm of hanging straight down beside the chest
    free = np.linalg.norm(elbow_in_torso(plain, "l")[30:60] - rest_elbow, axis=1)
    assert free.min() > 0.05  # the plain human's arm stays abducted
    # The other arm still moves about.
    right = np.linalg.norm(elbow_in_torso(rest, "r")[30:60] - model.rest_joints[arm["r"]], axis=1)
    assert right.max() > 0.1
    assert rest.point_speeds().max() <= 1.45 + 1e-9


# --------------------------------------------------------------------------- specks and pinholes


def test_remove_specks_removes_small_groups_only():
    frame = _blob((40, 30, 60))
    assert remove_specks(frame) is frame  # one piece: untouched
    noisy = frame.copy()
    noisy[2, 2, 2] = noisy[35, 25, 55] = noisy[36, 26, 56] = True  # specks (two touch diagonally)
    noisy[20, 15, 20] = False  # a pinhole stays
    out = remove_specks(noisy)
    expected = frame.copy()
    expected[20, 15, 20] = False
    assert np.array_equal(out, expected)
    assert noisy[2, 2, 2]  # the input is left alone
    # The threshold is relative: a second piece well above 0.1 % of the
    # occupied voxels is kept, at any scale.
    two = np.zeros((40, 30, 60), bool)
    two[2:12, 2:12, 2:12] = True
    two[20:30, 15:25, 40:50] = True
    two[35, 5, 5] = True  # 1 voxel of 2 001
    expected = two.copy()
    expected[35, 5, 5] = False
    assert np.array_equal(remove_specks(two), expected)
    assert np.array_equal(remove_specks(two, fraction=0.0004), two)  # 1 ≥ 0.0004 × 2 001
    assert remove_specks(noisy, fraction=0.0) is noisy
    assert not remove_specks(np.zeros((4, 4, 4), bool)).any()
    # (A speck in a 2×2×2 block next to the subject's passes the first look at
    # the blocks and stays: it is a bump on the surface, so the lone voxel is far.)
    lone = np.zeros((10, 10, 10), bool)
    lone[0, 0, 0] = True
    lone[7, 7, 4:7] = True  # with a floor above every group, the largest still stays
    assert np.array_equal(remove_specks(lone, fraction=0.9), lone & (np.arange(10) == 7)[:, None, None])
    near = np.zeros((10, 10, 10), bool)
    near[1, 1, 1] = True
    near[2, 2, 2:5] = True  # touching diagonally: one group, kept whole
    assert remove_specks(near, fraction=0.9) is near


# --------------------------------------------------------------------------- empty frames


def _uniform_motion(t_count: int, center: np.ndarray) -> BodyMotion:
    """One body turning at constant rate about a fixed axis through ``center``
    while ``center`` moves at constant velocity."""
    t = np.arange(t_count)
    rot = Rotation.from_rotvec(np.outer(0.1 * t, [0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]))
    r = rot.as_matrix()
    path = center + np.outer(t, [0.5, 0.2, -0.1])
    trans = path - r @ center
    return BodyMotion(r[:, None], trans[:, None])


def test_bridge_motion_is_exact_for_a_uniform_motion_and_holds_the_tail():
    center = np.array([10.0, 4.0, -2.0])
    truth = _uniform_motion(12, center)
    noisy = BodyMotion(truth.rotations.copy(), truth.translations.copy())
    gaps = [3, 4, 5, 8, 11]
    noisy.rotations[gaps] = np.eye(3)
    noisy.translations[gaps] = 99.0
    out = bridge_motion(noisy, gaps, center[None])
    inner = [3, 4, 5, 8]
    assert np.allclose(out.rotations[inner], truth.rotations[inner], atol=1e-9)
    assert np.allclose(out.translations[inner], truth.translations[inner], atol=1e-9)
    assert np.allclose(out.rotations[11], truth.rotations[10])  # after the last frame: held
    assert np.allclose(out.translations[11], truth.translations[10])
    assert bridge_motion(truth, []) is truth
    with pytest.raises(ValueError):
        bridge_motion(truth, [0])
    assert np.array_equal(missing_frames([5, 0, 3, 0]), [1, 3])
    present = np.array([0, 1, 2, 6, 7, 9, 10])
    compact = BodyMotion(truth.rotations[present], truth.translations[present])
    full = expand_motion(compact, present, 12, center[None])
    assert np.allclose(full.rotations[:11], truth.rotations[:11], atol=1e-9)
    assert np.allclose(full.translations[:11], truth.translations[:11], atol=1e-9)
    pos = np.arange(7.0)[:, None] * [1.0, 2.0]
    assert np.allclose(expand_positions(pos, present, 12)[[3, 4, 8, 11]], [[2.25, 4.5], [2.5, 5], [4.5, 9], [6, 12]])
    assert np.array_equal(expand_offsets(np.array([0, 5, 9, 12]), np.array([0, 2, 3]), 5), [0, 5, 5, 9, 12, 12])


def test_pipeline_analyses_the_occupied_frames_and_bridges_the_empty_one():
    occ, grid, gt = render_sequence(robot_arm(n_frames=12), resolution=48)
    k = 6
    holed = empty_frames(occ, [k])
    result = run(VolumeSequence.from_array(holed, grid), Parameters(workers=1))
    assert result.missing_frames == [k] and result.n_frames == 12
    assert result.voxel_label_offsets[k + 1] == result.voxel_label_offsets[k]  # nothing to label
    assert result.paths.n_frames == 12 and not result.paths.counts[k].any()
    assert all(len(pr.labels) == 12 and len(pr.labels[k]) == 0 for pr in result.passes)
    # The analysis is the one of the sequence without that frame...
    dropped, _ = drop_frames(occ, gt, [k])
    alone = run(VolumeSequence.from_array(dropped, grid), Parameters(workers=1))
    present = np.setdiff1d(np.arange(12), [k])
    np.testing.assert_array_equal(result.skeleton.joints, alone.skeleton.joints)
    np.testing.assert_allclose(result.body_transforms[present], alone.body_transforms)
    np.testing.assert_array_equal(result.voxel_labels, alone.voxel_labels)
    # ...with the frame bridged: poses halfway (in rotation angle) between its neighbours.
    r = result.body_transforms[..., :3, :3]
    for b in range(r.shape[1]):
        before = Rotation.from_matrix(r[k - 1, b])
        half = (before.inv() * Rotation.from_matrix(r[k, b])).magnitude()
        whole = (before.inv() * Rotation.from_matrix(r[k + 1, b])).magnitude()
        assert abs(half - 0.5 * whole) < 1e-6
    assert np.isfinite(result.joint_positions).all()
    ev = evaluate(motion_arrays(result), degraded_ground_truth(gt, occ, holed))
    assert ev.n_voxels == int(holed.sum())  # every voxel labelled and scored
    # The reference frame must hold the subject, and some other frame too.
    with pytest.raises(InputError, match="frame 0"):
        VolumeSequence.from_array(empty_frames(occ, [0]), grid)
    with pytest.raises(InputError, match="two frames"):
        run(VolumeSequence.from_array(empty_frames(occ, np.arange(1, 12)), grid), Parameters(workers=1))


def test_frame_subset_reads_the_chosen_frames_at_both_resolutions():
    from mcubed.resolution import working_volumes

    occ, grid, _ = render_sequence(robot_arm(n_frames=5), resolution=24)
    vols = VolumeSequence.from_array(occ, grid)
    sub = FrameSubset(working_volumes(vols, None), np.array([0, 3, 4]))
    assert sub.n_frames == 3 and sub.factor == 1 and sub.grid == vols.grid
    assert np.array_equal(sub.frame(1), occ[3]) and np.array_equal(sub.source.frame(2), occ[4])


# --------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_human_with_two_percent_flipped_voxels_keeps_its_key_joints():
    """The issue's bar: 2 % of voxels flipped, the joints still found."""
    clean, grid, gt = render_sequence(human(n_frames=60), resolution=128)
    noisy = flip_voxels(clean, 0.02, seed=0)
    result = run(VolumeSequence.from_array(noisy, grid), Parameters())
    ev = evaluate(motion_arrays(result), degraded_ground_truth(gt, clean, noisy))
    assert ev.n_key_joints == 8
    assert ev.n_key_found == 8, ev.key_missed
    assert ev.n_found >= 10, ev.missed
    assert ev.mean_error_voxels < 1.5
    assert ev.f_measure > 0.9


def test_cli_runs_a_sequence_with_an_empty_frame(tmp_path, capsys):
    from mcubed.cli import main
    from mcubed.volumes import save_volumes

    occ, grid, _ = render_sequence(robot_arm(n_frames=8), resolution=32)
    path = tmp_path / "holed.npz"
    save_volumes(path, empty_frames(occ, [4]), grid)
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--workers", "1", "--speck-fraction", "0.01"]) == 0
    with np.load(out / "motion.npz") as m:
        offsets = m["voxel_label_offsets"]
        assert offsets.shape == (9,) and offsets[5] == offsets[4]
        assert np.isfinite(m["joint_positions"]).all() and m["joint_positions"].shape[0] == 8
    assert main(["run", str(path), "--out", str(tmp_path / "bad"), "--speck-fraction", "1"]) == 2
    assert "speck fraction" in capsys.readouterr().err


def test_drop_frames_removes_them_from_volumes_and_ground_truth():
    occ, _, gt = render_sequence(robot_arm(n_frames=6), resolution=24)
    out, dgt = drop_frames(occ, gt, [2, 4])
    keep = [0, 1, 3, 5]
    assert np.array_equal(out, occ[keep]) and dgt.n_frames == 4
    assert np.array_equal(dgt.joint_positions, gt.joint_positions[keep])
    for i, t in enumerate(keep):
        assert np.array_equal(dgt.frame_labels(i), gt.frame_labels(t))
