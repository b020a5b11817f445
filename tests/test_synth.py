"""Synthetic studio: primitives, forward kinematics, subjects, voxelisers, ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from mcubed.groundtruth import GroundTruth
from mcubed.mesh_files import load_mesh_sequence, mesh_sequence_volumes
from mcubed.synth.model import (
    ArticulatedModel,
    Primitive,
    SyntheticSequence,
    axis_rotation,
    rotation_angle,
)
from mcubed.synth.render import render_sequence, write_sequence
from mcubed.synth.subjects import SUBJECTS, human, quadruped, robot_arm
from mcubed.synth.voxelize import (
    fit_grid,
    voxelize_mesh,
    voxelize_model,
    voxelize_primitives,
)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
HORSE = SHARED / "horse_gallop_mesh_sequence.npz"


def _centres(grid):
    ijk = np.indices(grid.shape).reshape(3, -1).T
    return grid.to_world(ijk).reshape(grid.shape + (3,))


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _segment_distance(p, a, b):
    ab = b - a
    s = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[..., None] * ab), axis=-1)


# --------------------------------------------------------------------------- primitives
def test_capsule_voxels_match_analytic_inside_test_and_volume():
    a, b, r = np.array([0.1, -0.2, 0.3]), np.array([0.6, 0.3, 0.1]), 0.12
    cap = Primitive.capsule(0, a, b, r)
    grid = fit_grid(*cap.bounds(), 160)
    occ, lab = voxelize_primitives([cap], grid)
    d = _segment_distance(_centres(grid), a, b)
    exact = d <= r
    band = np.abs(d - r) < 1e-9  # rounding may go either way only on the surface itself
    assert np.array_equal(occ[~band], exact[~band])
    vol = np.pi * r * r * np.linalg.norm(b - a) + 4.0 / 3.0 * np.pi * r**3
    assert cap.volume() == pytest.approx(vol, rel=1e-12)
    assert occ.sum() * grid.voxel_size**3 == pytest.approx(vol, rel=0.01)
    assert np.array_equal(lab >= 0, occ)


def test_round_cone_distance_and_volume():
    a, b = np.array([0.0, 0.0, 0.0]), np.array([0.3, 0.4, 0.0])
    cone = Primitive.capsule(3, a, b, 0.15, 0.05)
    rng = np.random.default_rng(0)
    p = rng.uniform(*cone.bounds(), size=(2000, 3))
    # Brute force: distance to the union of the swept spheres along the axis.
    s = np.linspace(0.0, 1.0, 2001)
    centres = a + s[:, None] * (b - a)
    radii = 0.15 + s * (0.05 - 0.15)
    brute = (np.linalg.norm(p[:, None] - centres[None], axis=2) - radii).min(axis=1)
    sdf = cone.signed_distance(p[:, 0], p[:, 1], p[:, 2])
    inside = sdf <= 0
    assert np.abs(sdf[inside] - brute[inside]).max() < 1e-4  # exact inside (up to the sampling)
    assert np.array_equal(inside, brute <= 0)
    grid = fit_grid(*cone.bounds(), 160)
    occ, lab = voxelize_primitives([cone], grid)
    assert occ.sum() * grid.voxel_size**3 == pytest.approx(cone.volume(), rel=0.01)
    assert set(np.unique(lab)) == {-1, 3}


def test_ellipsoid_voxels_match_analytic_inside_test_and_volume():
    rng = np.random.default_rng(1)
    axes = _random_rotation(rng)
    c, radii = np.array([0.2, -0.1, 0.5]), np.array([0.3, 0.15, 0.08])
    ell = Primitive.ellipsoid(2, c, radii, axes)
    grid = fit_grid(*ell.bounds(), 160)
    occ, lab = voxelize_primitives([ell], grid)
    q = (_centres(grid) - c) @ axes / radii
    k = (q * q).sum(-1)
    band = np.abs(k - 1.0) < 1e-9
    assert np.array_equal(occ[~band], (k <= 1.0)[~band])
    assert occ.sum() * grid.voxel_size**3 == pytest.approx(4 / 3 * np.pi * radii.prod(), rel=0.01)
    # The bounds are tight: the extreme voxels touch them within a voxel.
    idx = np.argwhere(occ)
    lo, hi = ell.bounds()
    assert np.all(np.abs(grid.to_world(idx.min(0)) - lo) < 1.01 * grid.voxel_size)
    assert np.all(np.abs(grid.to_world(idx.max(0)) - hi) < 1.01 * grid.voxel_size)
    assert np.array_equal(lab == 2, occ) and np.array_equal(lab == -1, ~occ)


def test_label_is_the_primitive_in_which_the_centre_lies_deepest():
    # Two overlapping spheres of different bodies (round cones of zero length).
    s0 = Primitive.capsule(4, [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.3)
    s1 = Primitive.capsule(7, [0.35, 0.0, 0.0], [0.35, 0.0, 0.0], 0.2)
    grid = fit_grid([-0.3, -0.3, -0.3], [0.55, 0.3, 0.3], 64)
    occ, lab = voxelize_primitives([s0, s1], grid)
    p = _centres(grid)
    d0 = np.linalg.norm(p, axis=-1) - 0.3
    d1 = np.linalg.norm(p - [0.35, 0.0, 0.0], axis=-1) - 0.2
    assert np.array_equal(occ, np.minimum(d0, d1) <= 0)
    expected = np.where(~occ, -1, np.where(d1 < d0, 7, 4))
    clear = np.abs(d0 - d1) > 1e-9
    assert np.array_equal(lab[clear], expected[clear])
    assert lab.dtype == np.int16


def test_primitive_outside_the_grid_is_ignored():
    grid = fit_grid([0, 0, 0], [1, 1, 1], 16)
    far = Primitive.ellipsoid(0, [10.0, 10.0, 10.0], [0.1, 0.1, 0.1])
    occ, lab = voxelize_primitives([far], grid)
    assert not occ.any() and np.all(lab == -1)


# --------------------------------------------------------------------------- grid
@pytest.mark.parametrize("margin", [0.0, 0.08, 0.25])
def test_fit_grid_holds_the_box_with_margin(margin):
    lo, hi = np.array([-0.4, 0.2, 0.0]), np.array([0.5, 0.9, 1.8])
    grid = fit_grid(lo, hi, 64, margin=margin, fps=30.0, up=1)
    assert grid.shape == (64, 64, 64) and grid.fps == 30.0 and grid.up == 1
    extent = (hi - lo).max()
    g_lo = np.asarray(grid.origin) - 0.5 * grid.voxel_size
    g_hi = g_lo + 64 * grid.voxel_size
    assert np.all(g_lo <= lo - margin * extent + 1e-12)
    assert np.all(g_hi >= hi + margin * extent - 1e-12)
    assert np.allclose(0.5 * (g_lo + g_hi), 0.5 * (lo + hi))  # centred
    assert grid.voxel_size == pytest.approx(extent * (1 + 2 * margin) / 64)


# --------------------------------------------------------------------------- kinematics
def _chain_model():
    prims = [
        Primitive.capsule(0, [0, 0, 0], [0, 0, 1], 0.1),
        Primitive.capsule(1, [0, 0, 1], [0, 0, 2], 0.1),
        Primitive.ellipsoid(2, [0, 0.5, 2], [0.1, 0.5, 0.1]),
    ]
    return ArticulatedModel(
        name="chain",
        body_names=["a", "b", "c"],
        joint_names=["root", "j1", "j2"],
        parents=np.array([-1, 0, 1]),
        rest_joints=np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]),
        primitives=prims,
        up=2,
    )


def test_pose_with_identity_rotations_is_the_rest_pose():
    model = _chain_model()
    rots = np.broadcast_to(np.eye(3), (4, 3, 3, 3))
    shift = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.0, -1.0, 0.5], [0.2, 0.0, 0.0]])
    m = model.pose(rots, shift)
    assert np.allclose(m[..., :3, :3], np.eye(3))
    assert np.allclose(m[..., :3, 3], shift[:, None, :])
    seq = SyntheticSequence(model, m, fps=10.0)
    assert np.allclose(seq.joint_positions, model.rest_joints + shift[:, None, :])


def test_pose_rotates_children_about_their_joints():
    model = _chain_model()
    n = 20
    ang = np.linspace(0, 2.0, n)
    rots = np.broadcast_to(np.eye(3), (n, 3, 3, 3)).copy()
    rots[:, 0] = axis_rotation(2, ang)
    rots[:, 1] = axis_rotation(0, 0.7 * ang)
    rots[:, 2] = axis_rotation([1.0, 1.0, 0.0], -ang)
    trans = np.stack([ang, 0 * ang, 0.1 * ang], axis=1)
    m = model.pose(rots, trans)
    seq = SyntheticSequence(model, m, fps=10.0)
    j = seq.joint_positions
    # A child's joint moves with its parent (it is fixed on the parent body).
    for b in (1, 2):
        p = model.parents[b]
        on_parent = np.einsum("tij,j->ti", m[:, p, :3, :3], model.rest_joints[b]) + m[:, p, :3, 3]
        assert np.allclose(j[:, b], on_parent)
    assert np.allclose(j[:, 0], model.rest_joints[0] + trans)
    # Bone lengths are constant and the relative rotations are the local ones.
    assert np.allclose(np.linalg.norm(j[:, 1] - j[:, 0], axis=1), 1.0)
    assert np.allclose(np.linalg.norm(j[:, 2] - j[:, 1], axis=1), 1.0)
    assert np.allclose(seq.relative_rotations(), rots)
    # x0 in frame 0 maps to frame t by M[t] inv(M[0]).
    x0 = np.array([0.05, 0.6, 2.0, 1.0])
    xt = m[:, 2] @ np.linalg.inv(m[0, 2]) @ x0
    assert np.allclose(xt[:, :3], m[:, 2, :3, :3] @ np.linalg.inv(m[0, 2, :3, :3]) @ (x0[:3] - m[0, 2, :3, 3]) + m[:, 2, :3, 3])
    assert np.allclose(np.linalg.norm(xt[:, :3] - j[:, 2], axis=1), np.linalg.norm(x0[:3] - j[0, 2]))


def test_model_rejects_children_before_parents():
    with pytest.raises(ValueError):
        ArticulatedModel("bad", ["a", "b"], ["r", "j"], np.array([-1, 1]), np.zeros((2, 3)), [], 2)


# --------------------------------------------------------------------------- subjects
HUMAN_BODIES = ["torso", "head", "upper_arm_l", "forearm_l", "upper_arm_r", "forearm_r",
                "thigh_l", "shin_l", "foot_l", "thigh_r", "shin_r", "foot_r"]
HUMAN_JOINTS = ["root", "neck", "shoulder_l", "elbow_l", "shoulder_r", "elbow_r",
                "hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r"]


@pytest.fixture(scope="module")
def human_seq():
    return human()


def test_human_names_and_structure(human_seq):
    m = human_seq.model
    assert m.body_names == HUMAN_BODIES and m.joint_names == HUMAN_JOINTS and m.up == 2
    par = {m.body_names[b]: (m.body_names[p] if p >= 0 else None) for b, p in enumerate(m.parents)}
    assert par["forearm_l"] == "upper_arm_l" and par["foot_r"] == "shin_r" and par["head"] == "torso"
    assert human_seq.n_frames == 90 and human_seq.fps == 25.0
    rest_lo, rest_hi = m.swept_bounds(np.broadcast_to(np.eye(4), (1, m.n_bodies, 4, 4)))
    assert rest_hi[2] - rest_lo[2] == pytest.approx(1.75, abs=0.03)


def test_every_human_joint_turns_at_least_35_degrees(human_seq):
    rel = human_seq.relative_rotations()
    turned = np.degrees(rotation_angle(rel @ np.swapaxes(rel[:1], -1, -2))).max(axis=0)
    assert turned.min() >= 35.0, dict(zip(HUMAN_JOINTS, turned.round(1)))


def test_human_hinges_stay_in_range_and_arms_clear_the_torso(human_seq):
    m = human_seq.model
    rel = human_seq.relative_rotations()
    for name in ("forearm_l", "forearm_r", "shin_l", "shin_r"):
        r = rel[:, m.body_names.index(name)]
        assert np.allclose(r[:, :, 0], [1.0, 0.0, 0.0])  # one axis: the lateral x axis
        assert np.degrees(rotation_angle(r)).max() <= 130.0 + 1e-9
    # Upper arm pointing at least 15° away from the torso's downward axis sideways.
    for name, sx in (("upper_arm_l", -1.0), ("upper_arm_r", 1.0)):
        down = rel[:, m.body_names.index(name)] @ np.array([0.0, 0.0, -1.0])
        assert np.all(sx * down[:, 0] >= np.sin(np.radians(15.0)) * np.hypot(down[:, 0], down[:, 2]) - 1e-9)


def test_no_two_human_joints_move_in_lockstep(human_seq):
    rel = human_seq.relative_rotations()
    ang = rotation_angle(rel @ np.swapaxes(rel[:1], -1, -2))  # [T, B]
    c = np.corrcoef(ang.T)
    off = c[~np.eye(len(c), dtype=bool)]
    assert np.abs(off).max() < 0.995


@pytest.mark.parametrize("name", sorted(SUBJECTS))
def test_subjects_are_smooth_bounded_and_deterministic(name):
    seq = SUBJECTS[name]()
    assert seq.point_speeds().max() <= 1.5  # m/s, the fastest extreme surface point
    again = SUBJECTS[name]()
    assert np.array_equal(seq.body_transforms, again.body_transforms)
    other = SUBJECTS[name](seed=1)
    assert not np.allclose(seq.body_transforms, other.body_transforms)
    # Bone lengths are constant over time.
    j = seq.joint_positions
    par = seq.model.parents
    kids = np.flatnonzero(par >= 0)
    bones = np.linalg.norm(j[:, kids] - j[:, par[kids]], axis=-1)
    assert np.allclose(bones, bones[0])
    # Rotations stay orthonormal.
    r = seq.body_transforms[..., :3, :3]
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-9)
    # Nothing goes below the floor.
    lo, _ = seq.model.swept_bounds(seq.body_transforms)
    assert lo[seq.model.up] > -0.01


def test_subject_frame_count_and_rate():
    seq = human(n_frames=12, fps=50.0, seed=3)
    assert seq.body_transforms.shape == (12, 12, 4, 4) and seq.fps == 50.0
    with pytest.raises(ValueError):
        human(n_frames=0)


def test_quadruped_and_robot_names():
    q = quadruped(n_frames=10).model
    for word in ("hip", "knee", "shoulder", "elbow"):
        assert sum(word in n for n in q.joint_names) == 2
    assert {"neck", "tail_base", "root"} <= set(q.joint_names) and q.n_bodies == 11
    r = robot_arm()
    assert r.model.joint_names == ["base", "waist", "shoulder", "elbow", "wrist", "flange"]
    assert np.allclose(r.body_transforms[:, 0], np.eye(4))  # the base never moves
    rel = r.relative_rotations()
    turned = np.degrees(rotation_angle(rel @ np.swapaxes(rel[:1], -1, -2))).max(axis=0)
    assert turned[1:].min() >= 35.0


@pytest.mark.parametrize("name", sorted(SUBJECTS))
def test_subject_voxels_are_one_solid_with_every_body(name):
    seq = SUBJECTS[name](n_frames=30)
    lo, hi = seq.model.swept_bounds(seq.body_transforms)
    grid = fit_grid(lo, hi, 96)
    for t in (0, 14, 29):
        occ, lab = voxelize_model(seq.model, seq.body_transforms[t], grid)
        assert ndimage.label(occ)[1] == 1
        assert np.array_equal(np.unique(lab[occ]), np.arange(seq.model.n_bodies))
        assert np.all(lab[~occ] == -1)


# --------------------------------------------------------------------------- rendering
def test_render_sequence_ground_truth_round_trips(tmp_path):
    seq = human(n_frames=5)
    occ, grid, gt = render_sequence(seq, resolution=40)
    assert occ.shape == (5, 40, 40, 40) and occ.dtype == bool
    lo, hi = seq.model.swept_bounds(seq.body_transforms)
    assert np.all(grid.to_world(np.zeros(3)) - 0.5 * grid.voxel_size < lo)
    assert np.all(grid.to_world(np.full(3, 39)) + 0.5 * grid.voxel_size > hi)
    assert not occ[:, [0, -1]].any() and not occ[:, :, [0, -1]].any() and not occ[:, :, :, [0, -1]].any()
    counts = occ.reshape(5, -1).sum(axis=1)
    assert np.array_equal(np.diff(gt.voxel_label_offsets), counts)
    for t in range(5):
        _, lab = voxelize_model(seq.model, seq.body_transforms[t], grid)
        assert np.array_equal(gt.frame_labels(t), lab.ravel()[np.flatnonzero(occ[t])])
    assert gt.voxel_labels.min() >= 0  # every occupied voxel belongs to a body
    assert gt.joint_names == HUMAN_JOINTS and gt.body_names == HUMAN_BODIES
    assert np.allclose(gt.joint_positions, seq.joint_positions)

    vol_path, gt_path = write_sequence(seq, tmp_path / "out", resolution=40)
    back = GroundTruth.load(gt_path)
    for key in ("joint_parents", "joint_positions", "body_transforms", "voxel_labels",
                "voxel_label_offsets", "origin"):
        assert np.array_equal(getattr(back, key), getattr(gt, key)), key
    assert back.joint_names == gt.joint_names and back.body_names == gt.body_names
    assert (back.subject, back.grid_shape, back.up, back.fps) == ("human", (40, 40, 40), 2, 25.0)
    assert back.voxel_size == gt.voxel_size
    with np.load(vol_path) as vols:  # the input contract's keys
        assert np.array_equal(vols["occupancy"], occ)
        assert np.array_equal(vols["origin"], grid.origin)
        assert (float(vols["voxel_size"]), float(vols["fps"]), int(vols["up"])) == (grid.voxel_size, 25.0, 2)


# --------------------------------------------------------------------------- meshes
def _box_mesh(lo, hi):
    v = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return v, f


def _sphere_mesh(centre, radius, n=300):
    """A closed, outward-oriented convex polyhedron inscribed in a sphere.

    Returns the vertices, faces and the face planes (unit normals, offsets).
    """
    from scipy.spatial import ConvexHull

    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    u = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)
    v = centre + radius * u
    hull = ConvexHull(v)
    f = hull.simplices.copy()
    nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    flip = np.einsum("fi,fi->f", nrm, hull.equations[:, :3]) < 0
    f[flip] = f[flip][:, ::-1]
    return v, f, hull.equations


def test_voxelize_mesh_box_through_voxel_centres_is_half_open():
    # Faces, edges and vertices lie exactly on voxel centres: the worst case.
    grid = fit_grid([0, 0, 0], [1, 1, 1], 32, margin=0.1)
    lo = grid.to_world(np.array([5, 7, 4]))
    hi = grid.to_world(np.array([20, 18, 25]))
    v, f = _box_mesh(lo, hi)
    expected = np.zeros(grid.shape, bool)
    expected[5:20, 7:18, 4:25] = True
    for axes in [(0,), (1,), (2,), (0, 1, 2)]:
        for rule in ("parity", "winding"):
            assert np.array_equal(voxelize_mesh(v, f, grid, axes=axes, rule=rule), expected), (axes, rule)


def test_voxelize_mesh_sphere_matches_its_polyhedron():
    v, f, planes = _sphere_mesh(np.array([0.1, -0.2, 0.3]), 0.5)
    grid = fit_grid(v.min(0), v.max(0), 48)
    p = _centres(grid).reshape(-1, 3)
    # A convex polyhedron: inside iff behind every face plane.
    s = (p @ planes[:, :3].T + planes[:, 3]).max(axis=1).reshape(grid.shape)
    band = np.abs(s) < 1e-9
    for axes in [(0,), (1,), (2,)]:
        occ = voxelize_mesh(v, f, grid, axes=axes)
        assert np.array_equal(occ[~band], (s <= 0)[~band])


def test_voxelize_mesh_self_intersection_and_holes():
    grid = fit_grid([0, 0, 0], [1, 1, 1], 40)
    v0, f0 = _box_mesh([0.1, 0.1, 0.1], [0.6, 0.6, 0.6])
    v1, f1 = _box_mesh([0.4, 0.3, 0.2], [0.9, 0.8, 0.7])
    v, f = np.concatenate([v0, v1]), np.concatenate([f0, f1 + len(v0)])
    a = voxelize_mesh(v0, f0, grid)
    b = voxelize_mesh(v1, f1, grid)
    assert np.array_equal(voxelize_mesh(v, f, grid, rule="winding"), a | b)  # union
    assert np.array_equal(voxelize_mesh(v, f, grid, rule="parity"), a ^ b)
    assert np.array_equal(voxelize_mesh(v, f, grid), a | b)  # auto: consistently oriented
    # A mesh with a hole is still voxelised sensibly (majority over three axes).
    vs, fs, _ = _sphere_mesh(np.array([0.5, 0.5, 0.5]), 0.4)
    closed = voxelize_mesh(vs, fs, grid)
    holed = voxelize_mesh(vs, fs[4:], grid)
    assert (closed != holed).sum() <= 0.01 * closed.sum()


def test_voxelize_mesh_matches_trimesh_contains():
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("rtree")  # trimesh's contains needs it
    rng = np.random.default_rng(4)
    meshes = [
        trimesh.creation.icosphere(subdivisions=3, radius=0.5),
        trimesh.creation.torus(major_radius=0.5, minor_radius=0.2),
        trimesh.creation.box(extents=[0.7, 0.5, 0.3]),
        trimesh.creation.cylinder(radius=0.3, height=0.8, sections=17),
    ]
    for mesh in meshes:
        rot = np.eye(4)
        rot[:3, :3] = _random_rotation(rng)
        mesh.apply_transform(rot)
        grid = fit_grid(*mesh.bounds, 40)
        occ = voxelize_mesh(mesh.vertices, mesh.faces, grid)
        assert occ.sum() > 1000
        # trimesh's contains is slow without embree: check every voxel of the
        # one-voxel band around the surface (where mistakes would be) and a
        # random sample of the rest.
        band = np.flatnonzero((ndimage.binary_dilation(occ) & ~ndimage.binary_erosion(occ)).ravel())
        rest = np.setdiff1d(np.arange(occ.size), band)
        pick = np.concatenate([rng.choice(band, min(3000, band.size), replace=False),
                               rng.choice(rest, 1000, replace=False)])
        p = _centres(grid).reshape(-1, 3)[pick]
        diff = np.flatnonzero(occ.ravel()[pick] != mesh.contains(p))
        if diff.size:  # only points on the surface itself may disagree
            _, dist, _ = trimesh.proximity.closest_point(mesh, p[diff])
            assert dist.max() < 1e-6 * grid.voxel_size


def test_load_mesh_sequence_rejects_bad_files(tmp_path):
    from mcubed.errors import InputError

    bad = tmp_path / "bad.npz"
    np.savez(bad, vertices=np.zeros((2, 4, 3)))
    with pytest.raises(InputError, match="missing key 'faces'"):
        load_mesh_sequence(bad)
    np.savez(bad, vertices=np.zeros((2, 4, 3)), faces=np.array([[0, 1, 9]]))
    with pytest.raises(InputError, match="out of range"):
        load_mesh_sequence(bad)


@pytest.mark.shared
@pytest.mark.skipif(not HORSE.is_file(), reason="needs ../shared/data/horse_gallop_mesh_sequence.npz")
def test_horse_voxelises_into_one_clean_solid_per_frame():
    horse = load_mesh_sequence(HORSE)
    assert horse.vertices.shape == (48, 8431, 3) and horse.fps == 30.0
    frames = horse.vertices[::8]
    occ, grid = mesh_sequence_volumes(frames, horse.faces, resolution=96, up=1)
    assert grid.up == 1 and occ.shape == (6, 96, 96, 96)
    for t in range(len(frames)):
        solid = occ[t]
        lab, n = ndimage.label(solid, structure=np.ones((3, 3, 3)))
        assert n == 1  # one solid (thin ear tips may touch only along voxel edges)
        lab6, n6 = ndimage.label(solid)
        assert np.bincount(lab6.ravel())[1:].max() >= 0.999 * solid.sum()
        cavities = ndimage.binary_fill_holes(solid) & ~solid
        assert cavities.sum() <= 1e-3 * solid.sum()
        assert 5000 < solid.sum() < 20000


# --------------------------------------------------------------------------- BVH bodies
CMU = SHARED / "cmu_131_01_walk.bvh"


def _toy_bvh():
    from mcubed.bvh import BvhMotion, BvhSkeleton

    names = ["Hips", "LHipJoint", "LeftHip", "LeftKnee", "LeftAnkle", "LeftToe", "Spine", "Head"]
    parents = np.array([-1, 0, 1, 2, 3, 4, 0, 6])
    offsets = np.array([[0, 0, 0], [0, 0, 0], [0.1, -0.1, 0.0], [0, -0.4, 0], [0, -0.4, 0],
                        [0, -0.05, 0.12], [0, 0.1, 0], [0, 0.45, 0]], dtype=float)
    rot = ["Zrotation", "Xrotation", "Yrotation"]
    channels = [["Xposition", "Yposition", "Zposition", *rot]] + [list(rot) for _ in range(7)]
    skel = BvhSkeleton(names, parents, offsets, channels, {5: np.array([0, 0, 0.06]), 7: np.array([0, 0.2, 0])})
    t = np.arange(40)[:, None] / 40.0
    rng = np.random.default_rng(5)
    values = 30.0 * np.sin(2 * np.pi * (0.3 + rng.uniform(0.2, 1.0, 27)) * t + rng.uniform(0, 6, 27))
    values = np.concatenate([np.hstack([0.5 * t, 0.9 + 0 * t, 0 * t]), values[:, :24]], axis=1)
    values[:, 6:9] = 0.0  # LHipJoint never turns: a helper
    return BvhMotion(skel, 1.0 / 120.0, values)


def test_bvh_model_bodies_joints_and_transforms():
    from mcubed.bvh import forward_kinematics
    from mcubed.synth.bvh_body import bvh_model

    motion = _toy_bvh()
    seq = bvh_model(motion, frame_step=4)
    m = seq.model
    # The helper and the toe fold into their parents; every other joint drives a body.
    assert m.body_names == ["Hips", "LeftHip", "LeftKnee", "LeftAnkle", "Spine", "Head"]
    assert m.joint_names == m.body_names and m.up == 1
    assert m.parents.tolist() == [-1, 0, 1, 2, 0, 4]
    assert seq.n_frames == 10 and seq.fps == pytest.approx(30.0)
    pos, _ = forward_kinematics(motion)
    idx = [motion.skeleton.names.index(n) for n in m.joint_names]
    assert np.allclose(seq.joint_positions, pos[::4][:, idx])
    # Each joint is fixed on its parent body, and a rest point of a bone follows it.
    mt = seq.body_transforms
    for b in range(1, m.n_bodies):
        p = m.parents[b]
        on_parent = np.einsum("tij,j->ti", mt[:, p, :3, :3], m.rest_joints[b]) + mt[:, p, :3, 3]
        assert np.allclose(on_parent, seq.joint_positions[:, b], atol=1e-9)
    knee, ankle = m.body_names.index("LeftKnee"), m.body_names.index("LeftAnkle")
    mid = 0.5 * (m.rest_joints[knee] + m.rest_joints[ankle])
    moved = np.einsum("tij,j->ti", mt[:, knee, :3, :3], mid) + mt[:, knee, :3, 3]
    assert np.allclose(moved, 0.5 * (pos[::4, 3] + pos[::4, 4]))
    # Solids: one piece, every body visible.
    lo, hi = m.swept_bounds(mt)
    grid = fit_grid(lo, hi, 96, up=1)
    for t in (0, 9):
        occ, lab = voxelize_model(m, mt[t], grid)
        assert ndimage.label(occ)[1] == 1
        assert np.array_equal(np.unique(lab[occ]), np.arange(m.n_bodies))


@pytest.mark.shared
@pytest.mark.skipif(not CMU.is_file(), reason="needs ../shared/data/cmu_131_01_walk.bvh")
def test_bvh_model_of_the_cmu_walk():
    from mcubed.bvh import forward_kinematics, read_bvh
    from mcubed.synth.bvh_body import bvh_model

    motion = read_bvh(CMU)
    seq = bvh_model(motion)
    m = seq.model
    assert m.body_names[0] == "Hips" and m.n_bodies == 19
    assert {"LeftHip", "LeftKnee", "LeftAnkle", "LeftShoulder", "LeftElbow", "LeftWrist", "Head"} <= set(m.joint_names)
    for helper in ("LHipJoint", "LeftCollar", "lhand", "LFingers", "LThumb", "LeftToe"):
        assert helper not in m.joint_names
    assert seq.fps == pytest.approx(30.0, rel=1e-3) and seq.n_frames == (motion.n_frames + 3) // 4
    pos, _ = forward_kinematics(motion)
    idx = [motion.skeleton.names.index(n) for n in m.joint_names]
    assert np.allclose(seq.joint_positions, pos[::4][:, idx])
    mt = seq.body_transforms
    for b in range(1, m.n_bodies):
        p = m.parents[b]
        on_parent = np.einsum("tij,j->ti", mt[:, p, :3, :3], m.rest_joints[b]) + mt[:, p, :3, 3]
        assert np.abs(on_parent - seq.joint_positions[:, b]).max() < 1e-6  # helpers wobble ~1e-5°
    lo, hi = m.swept_bounds(mt)
    grid = fit_grid(lo, hi, 256, up=1)
    for t in (0, 120, 240):
        occ, lab = voxelize_model(m, mt[t], grid)
        assert ndimage.label(occ, structure=np.ones((3, 3, 3)))[1] == 1
        assert len(np.unique(lab[occ])) >= m.n_bodies - 1


def test_fit_grid_voxel_size_holds_the_box_with_margin():
    from mcubed.synth.voxelize import fit_grid_voxel_size

    lo, hi = np.array([-0.5, 0.0, -2.0]), np.array([1.5, 1.5, 1.4])
    grid = fit_grid_voxel_size(lo, hi, 0.02, margin=0.05, fps=30.0, up=1)
    assert grid.voxel_size == 0.02 and grid.up == 1 and grid.fps == 30.0
    first = np.asarray(grid.origin)
    last = first + (np.asarray(grid.shape) - 1) * grid.voxel_size
    pad = 0.05 * 3.4
    assert np.all(first <= lo - pad + grid.voxel_size) and np.all(last >= hi + pad - grid.voxel_size)
    assert grid.shape[2] > grid.shape[0] > grid.shape[1] / 2  # a box, not a cube
    with pytest.raises(ValueError):
        fit_grid_voxel_size(lo, hi, 0.0)
