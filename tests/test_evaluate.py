"""Scoring a result against ground truth, on small synthetic arrays."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mcubed.errors import InputError
from mcubed.evaluate import (
    KEY_JOINT_WORDS,
    evaluate,
    evaluation_dict,
    format_evaluation,
)
from mcubed.groundtruth import GroundTruth
from mcubed.output import save_npz

NAMES = ["pelvis", "spine", "head", "l_hip", "l_knee", "r_shoulder"]
PARENTS = np.array([-1, 0, 1, 0, 3, 1])
REST = np.array(
    [[0.0, 0.0, 1.0], [0.0, 0.0, 1.3], [0.0, 0.0, 1.7], [0.15, 0.0, 0.95], [0.15, 0.0, 0.5], [-0.25, 0.0, 1.55]]
)


def make_gt(n_frames: int = 12, voxel_size: float = 0.02, rigid_head: bool = False, seed: int = 0) -> GroundTruth:
    """A 6-body articulated figure moved by random joint rotations.

    Joint j is where body j turns about its parent, so bodies and joints
    correspond one to one, as in the ground-truth format.  With ``rigid_head``
    the head never turns relative to the spine.
    """
    rng = np.random.default_rng(seed)
    n = len(NAMES)
    local = Rotation.from_rotvec(rng.normal(scale=0.5, size=(n_frames * n, 3))).as_matrix().reshape(n_frames, n, 3, 3)
    if rigid_head:
        local[:, 2] = np.eye(3)
    rot = np.empty_like(local)
    pos = np.empty((n_frames, n, 3))
    rot[:, 0] = local[:, 0]
    pos[:, 0] = REST[0] + np.linspace(0, 0.5, n_frames)[:, None] * [1, 0, 0]
    for j in range(1, n):
        p = PARENTS[j]
        rot[:, j] = rot[:, p] @ local[:, j]
        pos[:, j] = pos[:, p] + rot[:, p] @ (REST[j] - REST[p])
    transforms = np.tile(np.eye(4), (n_frames, n, 1, 1))
    transforms[:, :, :3, :3] = rot
    transforms[:, :, :3, 3] = pos - np.einsum("tjab,jb->tja", rot, REST)
    counts = 40 + np.arange(n_frames)
    labels = np.concatenate([rng.integers(0, n, size=c) for c in counts]).astype(np.int32)
    labels[::17] = -1  # a few voxels no body claims
    return GroundTruth(
        subject="test",
        joint_names=list(NAMES),
        joint_parents=PARENTS.copy(),
        joint_positions=pos,
        body_names=[f"{nm}_body" for nm in NAMES],
        body_transforms=transforms,
        voxel_labels=labels,
        voxel_label_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        origin=np.zeros(3),
        voxel_size=voxel_size,
        grid_shape=(64, 64, 64),
        fps=15.0,
        up=2,
    )


def as_result(gt: GroundTruth) -> dict:
    return {
        "joint_names": np.array(gt.joint_names),
        "joint_parents": gt.joint_parents.copy(),
        "joint_positions": gt.joint_positions.copy(),
        "body_names": np.array(gt.body_names),
        "body_transforms": gt.body_transforms.copy(),
        "voxel_labels": gt.voxel_labels.copy(),
        "voxel_label_offsets": gt.voxel_label_offsets.copy(),
    }


def test_perfect_result():
    gt = make_gt()
    ev = evaluate(gt, gt)
    assert ev.n_gt_joints == 5  # the root is a reference point, not a joint
    assert ev.n_found == 5 and ev.missed == []
    key = [n for n in NAMES[1:] if any(w in n for w in KEY_JOINT_WORDS)]
    assert ev.n_key_joints == len(key) == 3 and ev.n_key_found == 3 and ev.key_missed == []
    assert ev.mean_error_voxels == pytest.approx(0, abs=1e-12)
    assert ev.rms_error_world == pytest.approx(0, abs=1e-12)
    assert [r.pred_name for r in ev.joints] == [r.gt_name for r in ev.joints]
    assert ev.purity == ev.coverage == ev.f_measure == pytest.approx(1.0)
    assert ev.n_true_bodies == ev.n_pred_bodies == 6 and ev.merged_bodies == []
    assert ev.n_voxels == np.count_nonzero(gt.voxel_labels >= 0)
    assert ev.bone_cv_median_pct == pytest.approx(ev.gt_bone_cv_median_pct)
    assert ev.bone_cv_max_pct == pytest.approx(ev.gt_bone_cv_max_pct)
    assert ev.gt_bone_cv_max_pct < 1e-6  # rigid bones
    assert ev.accel_ratio == pytest.approx(1.0)
    # A dict of arrays gives the same figures.
    assert evaluation_dict(evaluate(as_result(gt), gt))["f_measure"] == pytest.approx(1.0)


def test_shifted_joints_give_their_shift():
    gt = make_gt(voxel_size=0.03)
    res = as_result(gt)
    res["joint_positions"] = res["joint_positions"] + [2 * 0.03, 0, 0]
    ev = evaluate(res, gt)
    assert ev.n_found == 5
    assert ev.mean_error_voxels == pytest.approx(2.0)
    assert ev.mean_error_world == pytest.approx(0.06)
    assert ev.key_mean_error_voxels == pytest.approx(2.0)
    assert ev.rms_error_voxels == pytest.approx(2.0)
    assert all(r.error_voxels == pytest.approx(2.0) for r in ev.joints)
    # Beyond the radius, joints are matched but not found.
    res["joint_positions"] = gt.joint_positions + [6 * 0.03, 0, 0]
    ev = evaluate(res, gt)
    assert ev.n_found == 0 and ev.mean_error_voxels is None
    assert ev.n_key_found == 0 and len(ev.key_missed) == 3
    assert evaluate(res, gt, found_radius_voxels=6.5).n_found == 5


def test_body_poses_are_scored_at_the_true_joints_they_hold():
    gt = make_gt(voxel_size=0.02)
    assert evaluate(gt, gt).pose_error_voxels == pytest.approx(0, abs=1e-9)
    res = as_result(gt)
    # The root turned by 10° about the vertical through the pelvis joint in
    # every frame after the first: the pelvis stays, its children (the spine
    # and the hip) move by their distances from that axis.
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.radians(10.0)]).as_matrix()
    pivot = np.eye(4)
    pivot[:3, 3] = REST[0]
    shift = pivot @ turn @ np.linalg.inv(pivot)
    tr = res["body_transforms"].copy()
    tr[1:, 0] = tr[1:, 0] @ np.linalg.inv(tr[0, 0]) @ shift @ tr[0, 0]
    res["body_transforms"] = tr
    ev = evaluate(res, gt)
    # RMS over the pelvis, spine and hip (2 sin 5° times the distance from the
    # axis each), in 2 cm voxels.
    held = gt.joint_positions[0][[0, 1, 3]]
    moved = 2 * np.sin(np.radians(5.0)) * np.linalg.norm(held[:, :2] - REST[0, :2], axis=1)
    assert ev.root_pose_error_voxels == pytest.approx(np.sqrt(np.mean(moved**2)) / 0.02)
    assert ev.pose_error_voxels == pytest.approx(ev.root_pose_error_voxels / 6)
    assert "Body poses" in format_evaluation(ev)
    # Without body transforms, no figure.
    del res["body_transforms"]
    assert evaluate(res, gt).pose_error_voxels is None
    res["body_transforms"] = tr[:, :, :3]
    with pytest.raises(InputError, match="body_transforms"):
        evaluate(res, gt)
    res["body_transforms"] = np.zeros_like(tr)
    with pytest.raises(InputError, match="not invertible"):
        evaluate(res, gt)


def test_a_limb_spun_about_its_bone_shows_in_the_turns_not_the_joints():
    gt = make_gt(n_frames=12, voxel_size=0.02)
    truth = evaluate(gt, gt)
    # The truth's own largest turn: a body relative to its parent between frames.
    rot = gt.body_transforms[..., :3, :3]
    rel = np.einsum("tji,tjk->tik", rot[:, 3], rot[:, 4])  # the knee's body relative to the hip's
    step = np.degrees(Rotation.from_matrix(np.einsum("tji,tjk->tik", rel[:-1], rel[1:])).magnitude())
    assert truth.turn_max_deg == pytest.approx(truth.gt_turn_max_deg)
    assert truth.gt_turn_max_deg >= step.max() - 1e-9
    assert truth.turn_jumps == 0
    # A steady figure, turning as one by 1° a frame, whose result spins the
    # lower leg (body 4, from which no joint hangs) by 170° about its bone, the
    # line through its joint, in frame 6 alone: no joint moves.
    steady = np.tile(np.eye(4), (12, len(NAMES), 1, 1))
    steady[:, :, :3, :3] = Rotation.from_rotvec(np.outer(np.radians(np.arange(12.0)), [1.0, 0.0, 0.0])
                                                ).as_matrix()[:, None]
    gt = replace(gt, body_transforms=steady)
    res = as_result(gt)
    pivot, spin = np.eye(4), np.eye(4)
    pivot[:3, 3] = REST[4]
    spin[:3, :3] = Rotation.from_rotvec(np.radians(170.0) * np.array([0.0, 0.0, 1.0])).as_matrix()
    res["body_transforms"][6, 4] = res["body_transforms"][6, 4] @ pivot @ spin @ np.linalg.inv(pivot)
    ev = evaluate(res, gt)
    assert ev.mean_error_voxels == pytest.approx(0, abs=1e-12) and ev.n_found == 5
    assert ev.gt_turn_max_deg == pytest.approx(1.0)
    assert ev.turn_max_deg == pytest.approx(170.0, abs=1.0)
    assert ev.turn_jumps == 2  # into frame 6 and out of it
    assert "Turns" in format_evaluation(ev)
    del res["body_transforms"]
    assert evaluate(res, gt).turn_max_deg is None


def test_missing_joint_is_reported():
    gt = make_gt()
    res = as_result(gt)
    keep = [0, 1, 2, 3, 5]  # drop l_knee
    res["joint_names"] = res["joint_names"][keep]
    res["joint_parents"] = np.array([-1, 0, 1, 0, 1])
    res["joint_positions"] = res["joint_positions"][:, keep]
    ev = evaluate(res, gt)
    assert ev.n_found == 4 and ev.missed == ["l_knee"]
    assert ev.key_missed == ["l_knee"] and ev.n_key_found == 2
    row = next(r for r in ev.joints if r.gt_name == "l_knee")
    assert not row.found and row.pred_name is None
    assert "l_knee" in format_evaluation(ev)


def test_root_joints_are_not_matched():
    gt = make_gt()
    res = as_result(gt)
    # Predicting the root joint as a joint does not count; predicting a non-root
    # joint at the GT root's position does not find anything either.
    res["joint_parents"] = np.array([-1, 0, 1, 0, 3, 1])
    ev = evaluate(res, gt)
    assert {r.gt_name for r in ev.joints} == set(NAMES[1:])
    assert all(r.pred_name != "pelvis" for r in ev.joints)


def test_matching_maximises_found_joints():
    # p1 sits on g1 and is 4.9 voxels from g2; p2 is 4.9 from g1 and 5.1 from g2.
    # A minimum-total-distance pairing takes (p1-g1, p2-g2) = 5.1 with one joint
    # found; the right answer pairs (p1-g2, p2-g1), both within 5 voxels.
    gt = make_gt(n_frames=3, voxel_size=1.0)
    gt.joint_names = ["root", "g1", "g2"]
    gt.joint_parents = np.array([-1, 0, 0])
    g = np.array([[0.0, 0, -10], [0, 0, 0], [4.9, 0, 0]])
    gt.joint_positions = np.repeat(g[None], 3, axis=0)
    x = (24.01 - 2.0) / 9.8
    p = np.array([[0.0, 0, -10], [0, 0, 0], [x, np.sqrt(24.01 - x * x), 0]])
    res = {"joint_names": np.array(["r", "p1", "p2"]), "joint_parents": np.array([-1, 0, 0]),
           "joint_positions": np.repeat(p[None], 3, axis=0)}
    ev = evaluate(res, gt)
    assert ev.n_found == 2
    assert {r.gt_name: r.pred_name for r in ev.joints} == {"g1": "p2", "g2": "p1"}
    assert ev.mean_error_voxels == pytest.approx(4.9)
    assert ev.purity is None  # no labels in the result: segmentation not scored


def test_permuted_body_labels_still_score_one():
    gt = make_gt()
    res = as_result(gt)
    perm = np.array([4, 0, 5, 1, 3, 2]) + 10  # any non-negative ids
    lab = res["voxel_labels"]
    res["voxel_labels"] = np.where(lab >= 0, perm[np.maximum(lab, 0)], -1)
    ev = evaluate(res, gt)
    assert ev.purity == ev.coverage == ev.f_measure == pytest.approx(1.0)
    # Huge sparse label values are renumbered, not allocated.
    res["voxel_labels"] = np.where(lab >= 0, perm[np.maximum(lab, 0)] * 10**9, -1).astype(np.int64)
    assert evaluate(res, gt).f_measure == pytest.approx(1.0)


def test_rigidly_attached_bodies_are_merged():
    gt = make_gt(rigid_head=True)
    ev_gt = evaluate(gt, gt)
    assert ev_gt.n_true_bodies == 5 and ev_gt.n_gt_bodies == 6
    assert ev_gt.merged_bodies == [["spine_body", "head_body"]]
    # Labelling head and spine separately splits one true body ...
    assert ev_gt.purity == pytest.approx(1.0) and ev_gt.coverage < 1.0
    # ... labelling them as one body is perfect.
    res = as_result(gt)
    res["voxel_labels"] = np.where(res["voxel_labels"] == 2, 1, res["voxel_labels"])
    ev = evaluate(res, gt)
    assert ev.purity == ev.coverage == ev.f_measure == pytest.approx(1.0)
    assert "spine_body+head_body" in format_evaluation(ev)


def test_small_relative_motion_is_not_merged():
    gt = make_gt(rigid_head=True)
    # Turn the head by 1° (beyond the 0.5° tolerance) in one frame.
    gt.body_transforms = gt.body_transforms.copy()
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_rotvec([0, 0, np.radians(1.0)]).as_matrix()
    gt.body_transforms[5, 2] = gt.body_transforms[5, 2] @ turn
    assert evaluate(gt, gt).n_true_bodies == 6


def test_everything_in_one_body():
    gt = make_gt()
    res = as_result(gt)
    res["voxel_labels"] = np.zeros_like(res["voxel_labels"])
    ev = evaluate(res, gt)
    lab = gt.voxel_labels[gt.voxel_labels >= 0]
    assert ev.coverage == pytest.approx(1.0)
    assert ev.purity == pytest.approx(np.bincount(lab).max() / lab.size)
    assert ev.purity < 0.3
    assert ev.f_measure == pytest.approx(2 * ev.purity / (1 + ev.purity))
    assert ev.n_pred_bodies == 6  # body_names of the result; clusters only without them


def test_body_composition_names_the_true_parts_of_each_body():
    gt = make_gt(rigid_head=True)
    res = as_result(gt)
    lab = res["voxel_labels"]
    # The knee's voxels go to the hip's body: one predicted body, two true parts.
    res["voxel_labels"] = np.where(lab == 4, 3, lab)
    ev = evaluate(res, gt)
    comp = {c.name: c for c in ev.bodies}
    assert "l_knee_body" not in comp  # no voxels left
    hip = comp["l_hip_body"]
    true = gt.voxel_labels
    n_hip, n_knee = int(np.sum(true == 3)), int(np.sum(true == 4))
    assert hip.n_voxels == n_hip + n_knee
    assert [n for n, _ in hip.parts] == sorted(["l_hip_body", "l_knee_body"],
                                               key=lambda n: -(n_hip if n == "l_hip_body" else n_knee))
    assert dict(hip.parts)["l_knee_body"] == pytest.approx(n_knee / (n_hip + n_knee))
    assert hip.other == pytest.approx(0.0)
    # Rigidly attached true bodies are one part; a pure body is all one part.
    assert comp["spine_body"].parts == [("spine_body+head_body", pytest.approx(1.0))]
    assert comp["head_body"].parts == [("spine_body+head_body", pytest.approx(1.0))]
    text = format_evaluation(ev)
    assert "l_hip_body" in text and "l_knee_body" in text and "true bodies in it" in text
    # Small shares are summed as others.
    gt = make_gt()
    res = as_result(gt)
    lab = res["voxel_labels"]
    res["voxel_labels"] = np.where((np.arange(lab.size) % 50 == 1) & (lab >= 0), 0, lab)
    pelvis = {c.name: c for c in evaluate(res, gt).bodies}["pelvis_body"]
    # (about 2 % from each of the five other true parts)
    assert [n for n, _ in pelvis.parts] == ["pelvis_body"]
    assert pelvis.other == pytest.approx(1.0 - pelvis.parts[0][1]) and pelvis.other > 0.05
    assert "others" in format_evaluation(evaluate(res, gt))
    assert json.loads(json.dumps(evaluation_dict(ev)))["bodies"][0]["name"]
    # Huge label values are renumbered for the table; names still follow the labels.
    res["voxel_labels"] = np.where(lab >= 0, lab.astype(np.int64) * 10**9, -1)
    res["body_names"] = np.array([f"p{i}" for i in range(6)])
    names = [c.name for c in evaluate(res, gt).bodies]
    assert names == ["p0"] + [f"body {i * 10**9}" for i in range(1, 6)]


def test_unassigned_voxels_never_count():
    gt = make_gt()
    res = as_result(gt)
    lab = res["voxel_labels"].copy()
    valid = np.flatnonzero(lab >= 0)
    lab[valid[: valid.size // 4]] = -1
    res["voxel_labels"] = lab
    del res["body_names"]
    ev = evaluate(res, gt)
    frac = (valid.size // 4) / valid.size
    assert ev.unassigned_fraction == pytest.approx(frac)
    assert ev.purity == pytest.approx(1 - frac) and ev.coverage == pytest.approx(1 - frac)
    assert ev.n_pred_bodies == 6


def test_stretching_bones_and_jitter_show():
    gt = make_gt(n_frames=30)
    res = as_result(gt)
    rng = np.random.default_rng(1)
    res["joint_positions"] = gt.joint_positions + rng.normal(scale=0.5 * gt.voxel_size, size=gt.joint_positions.shape)
    ev = evaluate(res, gt)
    assert ev.n_found == 5
    assert ev.bone_cv_median_pct > 0.5 > ev.gt_bone_cv_max_pct
    assert ev.accel_ratio > 1.0
    assert ev.accel_pred > ev.accel_gt > 0


def test_files_folder_and_json(tmp_path):
    gt = make_gt()
    gt_path = tmp_path / "gt.npz"
    gt.save(gt_path)
    out = tmp_path / "OUT"
    save_npz(out / "motion.npz", **as_result(gt))
    ev = evaluate(out, gt_path)
    assert ev.f_measure == pytest.approx(1.0) and ev.n_found == 5
    assert ev.result == str(out / "motion.npz")
    d = evaluation_dict(ev)
    back = json.loads(json.dumps(d, allow_nan=False))
    assert back["n_found"] == 5 and back["joints"][0]["gt_name"] == "spine"
    text = format_evaluation(ev)
    assert "5 / 5" in text and "purity" in text
    assert evaluate(out / "motion.npz", gt_path).n_found == 5


def test_mismatched_frames_and_voxels_are_input_errors(tmp_path):
    gt = make_gt(n_frames=12)
    other = make_gt(n_frames=10)
    out = tmp_path / "OUT"
    save_npz(out / "motion.npz", **as_result(other))
    with pytest.raises(InputError, match="10 frames, ground truth 12") as info:
        evaluate(out, gt)
    assert str(info.value).startswith(str(out / "motion.npz"))

    res = as_result(gt)
    res["voxel_labels"] = res["voxel_labels"][:-3]
    res["voxel_label_offsets"] = res["voxel_label_offsets"].copy()
    res["voxel_label_offsets"][-1] -= 3
    with pytest.raises(InputError, match="voxels"):
        evaluate(res, gt)

    res = as_result(gt)
    res["voxel_label_offsets"] = res["voxel_label_offsets"].copy()
    res["voxel_label_offsets"][3] += 1
    with pytest.raises(InputError, match="frame 2 has"):
        evaluate(res, gt)


def test_bad_result_files(tmp_path):
    gt = make_gt()
    with pytest.raises(InputError, match="no such result"):
        evaluate(tmp_path / "nothing", gt)
    bad = tmp_path / "motion.npz"
    bad.write_text("not a zip")
    with pytest.raises(InputError, match="not a readable"):
        evaluate(bad, gt)
    save_npz(bad, joint_names=np.array(["a"]))
    with pytest.raises(InputError, match="missing key 'joint_parents'"):
        evaluate(bad, gt)
    res = as_result(gt)
    res["joint_positions"] = res["joint_positions"][:, :, :2]
    with pytest.raises(InputError, match="joint_positions"):
        evaluate(res, gt)


def _turning_halves(frames: int = 5):
    """Two rigid halves of a point set: the left one still, the right one
    turning about the origin by 10° per frame. Returns the grid, its voxels,
    the vertices [T, V, 3] and which vertices turn."""
    from mcubed.volumes import make_grid

    grid = make_grid((20, 10, 10), (-10.0, -5.0, -5.0), 1.0)
    occupied = np.argwhere(np.ones(grid.shape, bool))
    rng = np.random.default_rng(3)
    v0 = rng.uniform([-9.5, -4.5, -4.5], [9.5, 4.5, 4.5], size=(400, 3))
    right = v0[:, 0] >= -0.5  # vertex x >= voxel 10's lower face
    vertices = np.repeat(v0[None], frames, axis=0)
    for t in range(frames):
        vertices[t, right] = v0[right] @ _turn_z(10.0 * t).T
    return grid, occupied, vertices, right


def _turn_z(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def test_mesh_reconstruction_against_one_rigid_motion():
    from mcubed.mesh_scores import mesh_reconstruction

    # Bodies given by which half a voxel lies in, moved by the halves' motions.
    grid, occupied, vertices, right = _turning_halves()
    labels = (occupied[:, 0] >= 10).astype(np.int64)
    transforms = np.tile(np.eye(4), (5, 2, 1, 1))
    for t in range(5):
        transforms[t, 1, :3, :3] = _turn_z(10.0 * t)
    rec = mesh_reconstruction(vertices, transforms, occupied, labels, grid)
    assert rec.n_bodies == 2
    assert rec.bodies == pytest.approx(0.0, abs=1e-9)
    assert rec.rigid > 10.0  # one rigid motion cannot follow both halves
    assert [b.body for b in rec.per_body] == [0, 1]
    assert [b.n_vertices for b in rec.per_body] == [int((~right).sum()), int(right.sum())]
    assert all(b.recovered == pytest.approx(0.0, abs=1e-9) for b in rec.per_body)


def test_mesh_reconstruction_tells_each_body_s_pose_error_from_its_segmentation_error():
    from mcubed.mesh_scores import mesh_reconstruction

    # The turning half's recovered transform is left still (a pose error), and
    # the still half's labels take a slab of the turning one (a segmentation
    # error no rigid motion can undo).
    grid, occupied, vertices, right = _turning_halves()
    labels = (occupied[:, 0] >= 13).astype(np.int64)
    rec = mesh_reconstruction(vertices, np.tile(np.eye(4), (5, 2, 1, 1)), occupied, labels, grid)
    still, turning = rec.per_body
    assert turning.best == pytest.approx(0.0, abs=1e-9)  # rigid, only its pose is wrong
    assert turning.recovered > 10.0
    assert still.best > 0.5  # holds a slab of the turning half
    assert still.recovered >= still.best
    assert still.share + turning.share == pytest.approx(1.0)
    # The per-body RMS values make up the whole mesh's.
    total = sum(b.recovered ** 2 * b.n_vertices for b in rec.per_body) / vertices.shape[1]
    assert np.sqrt(total) == pytest.approx(rec.bodies)


def test_correspondence_bodies_find_the_rigid_parts_of_vertex_paths():
    from mcubed.mesh_scores import correspondence_bodies
    from mcubed.volumes import make_grid

    # The two halves of test_mesh_reconstruction_against_one_rigid_motion, with
    # more frames, and recovered labels that give a slab of the turning half to
    # the still one.
    grid = make_grid((20, 10, 10), (-10.0, -5.0, -5.0), 1.0)
    occupied = np.argwhere(np.ones(grid.shape, bool))
    rng = np.random.default_rng(3)
    v0 = rng.uniform([-9.5, -4.5, -4.5], [9.5, 4.5, 4.5], size=(600, 3))
    right = v0[:, 0] >= -0.5
    frames = 12
    vertices = np.repeat(v0[None], frames, axis=0)
    for t in range(frames):
        a = np.radians(40.0 * np.sin(0.5 * t))
        r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        vertices[t, right] = v0[right] @ r.T
    transforms = np.tile(np.eye(4), (frames, 2, 1, 1))
    exact = correspondence_bodies(vertices, transforms, occupied, (occupied[:, 0] >= 10).astype(int), grid)
    assert exact["correspondence_bodies"] == 2
    assert exact["correspondence_error"] == pytest.approx(0.0, abs=1e-6)
    assert exact["correspondence_error_same_count"] == pytest.approx(0.0, abs=1e-6)
    assert exact["recovered_bodies"] == 2
    assert exact["recovered_segmentation_error"] == pytest.approx(0.0, abs=1e-6)
    shifted = correspondence_bodies(vertices, transforms, occupied, (occupied[:, 0] >= 13).astype(int), grid)
    assert shifted["recovered_segmentation_error"] > 1.0  # wrong parts cannot be made rigid
    assert shifted["correspondence_error"] == pytest.approx(0.0, abs=1e-6)


def test_a_result_on_another_grid_compares_joints_not_labels():
    """A studio run labels the voxels of its visual hull, on a grid of its own."""
    gt = make_gt()
    res = as_result(gt)
    res.update(origin=np.asarray(gt.origin) + 0.013, voxel_size=np.float64(gt.voxel_size),
               grid_shape=np.array([70, 60, 64]),
               voxel_labels=np.zeros(7, np.int16), voxel_label_offsets=np.r_[0, np.full(gt.n_frames, 7)])
    ev = evaluate(res, gt)
    assert ev.n_found == 5 and ev.mean_error_voxels == pytest.approx(0, abs=1e-12)
    assert ev.f_measure is None and "70×60×64" in ev.segmentation_note
    text = format_evaluation(ev)
    assert "not compared" in text and "purity" not in text
    # On the same grid, labels are compared (and must then match the voxels).
    res.update(origin=np.asarray(gt.origin), grid_shape=np.asarray(gt.grid_shape))
    with pytest.raises(InputError, match="voxels"):
        evaluate(res, gt)


def _hull_case(n_frames: int = 3):
    """A truth whose labels follow a solid box (two bodies along x) on its grid,
    and a result on another grid, 0.3 of a voxel off and one voxel larger
    each way, whose input is the box plus a phantom slab on top (a visual hull
    adds volume)."""
    from mcubed.volumes import VolumeSequence, make_grid

    gt = make_gt(n_frames=n_frames)
    size = float(gt.voxel_size)
    solid = np.zeros((n_frames, 8, 6, 6), bool)
    solid[:, 1:7, 1:5, 1:5] = True
    box_labels = np.where(np.argwhere(solid[0])[:, 0] < 4, 0, 3).astype(np.int32)
    gt.voxel_labels = np.tile(box_labels, n_frames)
    gt.voxel_label_offsets = np.arange(n_frames + 1, dtype=np.int64) * box_labels.size
    gt.grid_shape = (8, 6, 6)
    truth = VolumeSequence.from_array(solid, make_grid((8, 6, 6), (0.0, 0.0, 0.0), size), source="solid")
    # Result voxel i has its centre in truth cell i - 1.
    hull = np.zeros((n_frames, 10, 8, 8), bool)
    hull[:, 2:8, 2:6, 2:7] = True  # z = 6 is the phantom slab above the box
    grid = make_grid((10, 8, 8), (-size + 0.3 * size,) * 3, size)
    volumes = VolumeSequence.from_array(hull, grid, source="hull")
    ijk = np.argwhere(hull[0])
    phantom = ijk[:, 2] == 6
    truth_of = np.where(phantom, -1, np.where(ijk[:, 0] - 1 < 4, 0, 3))
    res = as_result(gt)
    res.update(origin=np.asarray(grid.origin), voxel_size=np.float64(size), grid_shape=np.array(grid.shape),
               voxel_labels=np.tile(np.where(phantom, 0, truth_of), n_frames).astype(np.int16),
               voxel_label_offsets=np.arange(n_frames + 1, dtype=np.int64) * len(ijk))
    return gt, truth, volumes, res, truth_of


def test_a_result_on_another_grid_is_scored_on_the_truth_carried_onto_its_voxels():
    from mcubed.evaluate import carried_labels

    gt, truth, volumes, res, truth_of = _hull_case()
    carried = carried_labels(res, gt, volumes, truth)
    assert np.array_equal(carried, np.tile(truth_of, gt.n_frames))
    ev = evaluate(res, gt, volumes=volumes, truth_volumes=truth)
    # The phantom slab (a fifth of the hull) is given to a body but scored on
    # neither side; every other voxel has its true body.
    assert ev.purity == ev.coverage == ev.f_measure == pytest.approx(1.0)
    assert ev.n_voxels == np.count_nonzero(truth_of >= 0) * gt.n_frames
    assert "20.0 % lie outside the truth" in ev.segmentation_note
    assert ev.pose_error_voxels == pytest.approx(0, abs=1e-9)
    text = format_evaluation(ev)
    assert "outside the truth" in text and "purity" in text
    # Half of the first body's voxels given to the second: scored as such.
    res["voxel_labels"] = np.where(np.tile(truth_of, gt.n_frames) == 0, 3, res["voxel_labels"]).astype(np.int16)
    assert evaluate(res, gt, volumes=volumes, truth_volumes=truth).purity == pytest.approx(0.5)


def test_carrying_the_truth_needs_the_volumes_both_sides_follow():
    from mcubed.volumes import VolumeSequence

    gt, truth, volumes, res, _ = _hull_case()
    # Without the truth's own volumes the labels are not compared, and the note says why.
    ev = evaluate(res, gt, volumes=volumes)
    assert ev.f_measure is None and "truth's own volumes" in ev.segmentation_note
    hull = np.stack([volumes.frame(t) for t in range(volumes.n_frames)])
    hull[1, 2, 2, 2] = False
    with pytest.raises(InputError, match="frame 1 has .* not the volumes it was computed from"):
        evaluate(res, gt, volumes=VolumeSequence.from_array(hull, volumes.grid, source="hull"), truth_volumes=truth)
    solid = np.stack([truth.frame(t) for t in range(truth.n_frames)])
    solid[2, 0, 0, 0] = True
    with pytest.raises(InputError, match="frame 2 has .* the ground truth labels"):
        evaluate(res, gt, volumes=volumes, truth_volumes=VolumeSequence.from_array(solid, truth.grid, "solid"))
    with pytest.raises(InputError, match="not on the result's grid"):
        evaluate(res, gt, volumes=truth, truth_volumes=truth)


def test_evaluate_command_carries_the_truth_of_a_folder_with_solid_volumes(tmp_path, capsys):
    import json as json_module

    from mcubed.cli import main
    from mcubed.volumes import save_volumes

    gt, truth, volumes, res, _ = _hull_case()
    gt.save(tmp_path / "ground_truth.npz")
    (tmp_path / "solid").mkdir()
    for t in range(truth.n_frames):
        np.save(tmp_path / "solid" / f"{t:06d}.npy", truth.frame(t))
    (tmp_path / "solid" / "grid.json").write_text(json_module.dumps(truth.grid.metadata()))
    save_volumes(tmp_path / "hull.npz", np.stack([volumes.frame(t) for t in range(volumes.n_frames)]),
                 volumes.grid)
    save_npz(tmp_path / "motion.npz", **res)
    args = ["evaluate", str(tmp_path / "motion.npz"), str(tmp_path / "ground_truth.npz")]
    assert main(args + ["--volumes", str(tmp_path / "hull.npz"), "--json"]) == 0
    assert json_module.loads(capsys.readouterr().out)["f_measure"] == pytest.approx(1.0)
    assert main(args) == 0
    assert "not compared" in capsys.readouterr().out
    assert main(args + ["--volumes", str(tmp_path / "ground_truth.npz")]) == 2
    assert "ground_truth.npz" in capsys.readouterr().err
