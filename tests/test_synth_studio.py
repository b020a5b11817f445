"""The synthetic studio: rasteriser, rendered studio data sets, space carving."""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import replace

import imageio.v3 as iio
import numpy as np
import pytest
import trimesh
from scipy import ndimage

from mcubed.cli import main
from mcubed.groundtruth import GroundTruth
from mcubed.mesh_files import MeshSequence
from mcubed.studio.cameras import Camera, read_cameras_json, ring_cameras
from mcubed.studio.dataset import open_studio
from mcubed.studio.hull_sequence import CarveOptions, StudioCarver
from mcubed.studio.raster import rasterize
from mcubed.studio.render import (
    NOISE_STD,
    StudioRenderer,
    mesh_subject,
    model_subject,
    render_studio,
    studio_cameras,
)
from mcubed.studio.space_carving import estimate_noise, mask_hull, space_carve
from mcubed.synth.model import ArticulatedModel, Primitive, SyntheticSequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.synth.voxelize import voxelize_model
from mcubed.volumes import open_volumes
from mcubed.voxelize import fit_grid_voxel_size, voxelize_mesh

CENTRE = np.array([0.1, 0.2, 0.3])


def _sphere_cameras(width=160, height=120, distorted=False):
    cams = ring_cameras(4, CENTRE, 4.0, height=1.0, width=width, image_height=height)
    if distorted:
        c = cams[0]
        cams.append(Camera("dist", c.K, [-0.15, 0.02, 0.001, -0.001, 0.0], c.R, c.t, width, height))
    return cams


def _ray_sphere(cam: Camera, radius: float):
    """Analytic coverage and camera depth of a sphere at CENTRE (no distortion)."""
    jj, ii = np.mgrid[0:cam.height, 0:cam.width]
    K = cam.K
    d_cam = np.stack([(ii - K[0, 2]) / K[0, 0], (jj - K[1, 2]) / K[1, 1], np.ones(ii.shape)], -1)
    d = d_cam @ cam.R  # world direction whose camera z is 1
    oc = cam.center - CENTRE
    a = (d * d).sum(-1)
    b = 2.0 * (d * oc).sum(-1)
    disc = b * b - 4.0 * a * (oc @ oc - radius**2)
    depth = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    return disc >= 0, depth


# --------------------------------------------------------------------------- rasteriser
@pytest.mark.parametrize("distorted", [False, True])
def test_closed_mesh_has_no_pinholes(distorted):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    for cam in _sphere_cameras(distorted=distorted):
        r = rasterize(cam, sphere.vertices + CENTRE, sphere.faces)
        assert r.mask.sum() > 1000
        assert np.array_equal(r.mask, ndimage.binary_fill_holes(r.mask))


def test_sphere_coverage_and_depth_match_ray_casting():
    radius = 1.0
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    for cam in _sphere_cameras():
        r = rasterize(cam, sphere.vertices + CENTRE, sphere.faces)
        hit, depth = _ray_sphere(cam, radius)
        # Coverage differs from the analytic disc only within a pixel of its rim.
        rim = ndimage.binary_dilation(hit) & ~ndimage.binary_erosion(hit)
        assert not np.any((r.mask ^ hit) & ~rim)
        # Depth: the inscribed polyhedron lies within ~1e-3 of the sphere; away
        # from the rim (rays at < 60° to the normal) the depth is within twice that.
        inner = ndimage.binary_erosion(hit, iterations=6)
        assert inner.sum() > 1000
        assert np.abs(r.depth[inner] - depth[inner]).max() < 4e-3
        assert np.all(r.depth[inner] >= depth[inner] - 1e-9)  # flat facets lie inside the sphere
        assert np.all(np.isinf(r.depth[~r.mask])) and np.all(r.triangle[~r.mask] == -1)


def test_shared_edges_through_pixel_centres_are_covered_exactly_once():
    # A 8×8 grid of quads whose vertices sit on pixel centres: every edge passes
    # through pixel centres, so only the tie rule decides their owners (unit
    # focal length at depth 1: u = x exactly).
    cam = Camera("c", np.eye(3), np.zeros(5), np.eye(3), np.zeros(3), 24, 24)
    n = 8
    g = np.arange(n + 1) * 2.0 + 3.0  # pixel coordinates 3, 5, ..., 19
    u, v = np.meshgrid(g, g, indexing="ij")
    verts = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a = (i * (n + 1) + j).ravel()
    faces = np.concatenate([np.stack([a, a + n + 1, a + n + 2], 1), np.stack([a, a + n + 2, a + 1], 1)])
    cover = np.zeros((24, 24), dtype=int)
    for f in faces:
        cover += rasterize(cam, verts, f[None]).mask
    interior = np.zeros((24, 24), dtype=bool)
    interior[4:19, 4:19] = True  # strictly inside the grid's outline (3..19)
    assert np.all(cover[interior] == 1)
    assert cover.max() == 1
    whole = rasterize(cam, verts, faces)
    assert np.array_equal(whole.mask, cover > 0)


def test_barycentrics_are_perspective_correct():
    # A tilted quad: interpolated world positions must project back onto the pixel centres.
    cam = ring_cameras(1, [0, 0, 0], 3.0, width=96, image_height=72)[0]
    verts = np.array([[-1.0, -0.8, -0.5], [1.0, -0.8, 0.5], [1.0, 0.8, 0.7], [-1.0, 0.8, -0.3]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    r = rasterize(cam, verts, faces)
    pts = r.interpolate(faces, verts)
    uv, z = cam.project(pts[r.mask])
    jj, ii = np.nonzero(r.mask)
    assert r.mask.sum() > 500
    assert np.abs(uv[:, 0] - ii).max() < 1e-6 and np.abs(uv[:, 1] - jj).max() < 1e-6
    assert np.allclose(z, r.depth[r.mask])
    assert np.allclose(r.barycentric[r.mask].sum(axis=1), 1.0)


def test_near_plane_culling_and_z_order():
    cam = Camera("c", [[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]], np.zeros(5), np.eye(3), np.zeros(3), 64, 48)
    tri = np.array([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0]])
    behind = tri + [0, 0, -2.0]
    straddling = np.array([[-1.0, -1.0, -1.0], [1.0, -1.0, 3.0], [0.0, 1.0, 3.0]])
    far, near = tri + [0, 0, 4.0], tri * 0.25 + [0, 0, 2.0]  # near one is smaller on screen
    for v in (behind, straddling):
        assert not rasterize(cam, v, [[0, 1, 2]]).mask.any()
    both = np.concatenate([far, near])
    r = rasterize(cam, both, [[0, 1, 2], [3, 4, 5]])
    centre = r.triangle[23, 31]
    assert centre == 1 and np.isclose(r.depth[23, 31], 2.0)
    assert set(np.unique(r.triangle)) == {-1, 0, 1}


# --------------------------------------------------------------------------- studio
@pytest.fixture(scope="module")
def arm_studio(tmp_path_factory):
    seq = SUBJECTS["robot_arm"](n_frames=2)
    subject = model_subject(seq)
    root = tmp_path_factory.mktemp("studio") / "arm"
    summary = render_studio(subject, root, n_cameras=3, size=(96, 72))
    return seq, subject, root, summary


def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_studio_layout_is_written_and_readable(arm_studio):
    seq, subject, root, summary = arm_studio
    cams, up = read_cameras_json(root / "cameras.json")
    assert [c.name for c in cams] == ["cam00", "cam01", "cam02"] and up == seq.model.up
    assert summary.frames == 2 and summary.cameras == 3
    for c in cams:
        assert (c.width, c.height) == (96, 72)
        bg = iio.imread(root / "background" / f"{c.name}.png")
        assert bg.shape == (72, 96, 3) and bg.dtype == np.uint8
        for t in range(2):
            img = iio.imread(root / "images" / c.name / f"{t:06d}.png")
            mask = iio.imread(root / "masks" / c.name / f"{t:06d}.png")
            assert img.shape == (72, 96, 3) and mask.shape == (72, 96)
            assert set(np.unique(mask)) <= {0, 255} and 0.01 < (mask > 0).mean() < 0.6
            # Outside the silhouette an image is the background up to noise.
            out = mask == 0
            diff = img[out].astype(float) - bg[out].astype(float)
            assert abs(diff.mean()) < 1.0 and 0.5 * NOISE_STD * 255 < diff.std() < 2.5 * NOISE_STD * 255
            # Inside it the subject's colours differ from the studio's.
            inside = mask > 0
            assert np.abs(img[inside].astype(float) - bg[inside]).mean() > 10.0
    # The whole motion is in view of every camera: no silhouette touches the border.
    for c in cams:
        for t in range(2):
            m = iio.imread(root / "masks" / c.name / f"{t:06d}.png") > 0
            assert not (m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any())


def test_ground_truth_is_consistent_with_the_solid(arm_studio):
    seq, subject, root, summary = arm_studio
    gt = GroundTruth.load(root / "ground_truth.npz")
    vol = open_volumes(root / "solid")
    assert vol.n_frames == 2 and vol.grid.shape == gt.grid_shape == summary.grid_shape
    assert np.allclose(gt.joint_positions, seq.joint_positions)
    assert gt.body_names == seq.model.body_names
    for t in range(2):
        occ = vol.frame(t).astype(bool)
        labels = gt.frame_labels(t)
        assert labels.size == occ.sum() > 100 and labels.min() >= 0
        # The solid is the exact voxelisation of the posed model.
        want, lab = voxelize_model(seq.model, seq.body_transforms[t], vol.grid)
        assert np.array_equal(occ, want) and np.array_equal(labels, lab[want])
    # The default voxel size is relative to the subject: its extent / 96.
    assert np.isclose(gt.voxel_size, subject.extent / 96)


def test_masks_are_the_projection_of_the_solid(arm_studio):
    seq, subject, root, summary = arm_studio
    cams, _ = read_cameras_json(root / "cameras.json")
    vol = open_volumes(root / "solid")
    occ = vol.frame(1).astype(bool)
    pts = vol.grid.to_world(np.argwhere(occ))
    for c in cams:
        mask = iio.imread(root / "masks" / c.name / "000001.png") > 0
        uv, z = c.project(pts)
        ij = np.round(uv).astype(int)
        # Every solid voxel centre lands on the silhouette, within one pixel
        # (a part thinner than a pixel may miss every pixel centre) ...
        near_mask = ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool))
        assert near_mask[ij[:, 1], ij[:, 0]].all()
        # ... and the voxel centres' footprint covers the silhouette up to the
        # projected voxel size (plus a pixel).
        radius = int(np.ceil(c.K[0, 0] * vol.grid.voxel_size / z.min())) + 1
        hit = np.zeros_like(mask)
        hit[ij[:, 1], ij[:, 0]] = True
        assert not np.any(mask & ~ndimage.binary_dilation(hit, iterations=radius))


def test_rendering_is_deterministic_and_seeded(arm_studio, tmp_path):
    seq, subject, root, summary = arm_studio
    again = tmp_path / "again"
    render_studio(subject, again, n_cameras=3, size=(96, 72))
    assert _digest(root) == _digest(again)
    # One frame rendered alone is that frame of the sequence.
    cams, _ = read_cameras_json(root / "cameras.json")
    images, masks = StudioRenderer(subject, cams).frame(1)
    for c, img, m in zip(cams, images, masks):
        assert np.array_equal(img, iio.imread(root / "images" / c.name / "000001.png"))
        assert np.array_equal(m, iio.imread(root / "masks" / c.name / "000001.png") > 0)
    other = tmp_path / "other"
    render_studio(subject, other, n_cameras=3, size=(96, 72), seed=1)
    a, b = _digest(root), _digest(other)
    assert a["masks/cam00/000000.png"] == b["masks/cam00/000000.png"]
    assert a["images/cam00/000000.png"] != b["images/cam00/000000.png"]


def test_soft_shadow_darkens_only_the_floor_near_the_subject(arm_studio, tmp_path):
    seq, subject, root, summary = arm_studio
    shaded = tmp_path / "shaded"
    render_studio(subject, shaded, n_cameras=3, size=(96, 72), shadow=True)
    a, b = _digest(root), _digest(shaded)
    for name in a:
        if not name.startswith("images/"):
            assert a[name] == b[name], name  # masks, backgrounds, ground truth unchanged
    cams, _ = read_cameras_json(root / "cameras.json")
    darker = 0
    for c in cams:
        for t in range(2):
            plain = iio.imread(root / "images" / c.name / f"{t:06d}.png").astype(float)
            dark = iio.imread(shaded / "images" / c.name / f"{t:06d}.png").astype(float)
            mask = iio.imread(root / "masks" / c.name / f"{t:06d}.png") > 0
            # Same noise draws: the subject is untouched, the rest only darkens.
            assert np.array_equal(plain[mask], dark[mask])
            diff = (plain - dark).mean(axis=2)
            assert diff.min() >= -1.0
            shadowed = diff > 8.0
            darker += shadowed.sum()
            # The shadow lies on the floor below the subject: under its silhouette's lowest rows.
            if shadowed.any():
                assert np.argwhere(shadowed)[:, 0].max() > np.argwhere(mask)[:, 0].min()
    assert darker > 20


def test_background_subtraction_keeps_every_part_of_the_human(tmp_path):
    """Silhouettes taken from the rendered images (not the exact masks) hold the
    whole subject: off a one-pixel rim, at most a few percent of any view's
    silhouette is missing (a body the wall's own hue, or shaded within the
    noise of a dark wall, went missing whole: 3 to 6 % of every view)."""
    root = tmp_path / "human"
    render_studio(model_subject(SUBJECTS["human"](n_frames=2)), root, n_cameras=4, size=(320, 240))
    studio = open_studio(root)
    carver = StudioCarver(replace(studio, masks=None), CarveOptions(resolution=32))
    missing = []
    for t in range(2):
        for name, sil in zip(studio.names, carver.masks(t)):
            exact = iio.imread(root / "masks" / name / f"{t:06d}.png") > 0
            inner = ndimage.binary_erosion(exact, iterations=2)
            missing.append((inner & ~sil).sum() / exact.sum())
    assert max(missing) < 0.03
    assert np.mean(missing) < 0.015


def test_mesh_sequence_studio(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    shift = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.05]])
    verts = sphere.vertices[None] + shift[:, None] + [0.0, 0.0, 0.3]
    seq = MeshSequence(vertices=verts, faces=np.asarray(sphere.faces, dtype=np.int64), fps=10.0)
    subject = mesh_subject(seq, up=2, name="ball")
    render_studio(subject, tmp_path / "ball", n_cameras=2, size=(64, 48))
    gt = GroundTruth.load(tmp_path / "ball" / "ground_truth.npz")
    vol = open_volumes(tmp_path / "ball" / "solid")
    assert gt.joint_positions.shape == (2, 0, 3) and gt.body_names == []
    for t in range(2):
        occ = vol.frame(t).astype(bool)
        assert np.array_equal(occ, voxelize_mesh(verts[t], seq.faces, vol.grid))
        assert np.all(gt.frame_labels(t) == -1) and gt.frame_labels(t).size == occ.sum()
    # The solid's volume matches the mesh's within the voxelisation error.
    assert abs(occ.sum() * vol.grid.voxel_size**3 / sphere.volume - 1.0) < 0.05


def test_synth_command(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["synth", str(out), "--subject", "quadruped", "--frames", "2", "--cameras", "2",
                 "--size", "64x48", "--quiet"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["background", "cameras.json", "ground_truth.npz",
                                                     "images", "masks", "solid"]
    assert len(list((out / "images" / "cam01").glob("*.png"))) == 2
    # The same calibration again, rescaled.
    out2 = tmp_path / "s2"
    assert main(["synth", str(out2), "--subject", "robot_arm", "--frames", "2", "--size", "32x24",
                 "--calibration", str(out / "cameras.json"), "--quiet"]) == 0
    cams, _ = read_cameras_json(out2 / "cameras.json")
    assert [(c.width, c.height) for c in cams] == [(32, 24)] * 2
    capsys.readouterr()
    assert main(["synth", str(tmp_path / "x"), "--mesh", str(tmp_path / "missing.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.npz" in err[0] and "Traceback" not in err[0]
    assert main(["synth", str(tmp_path / "x"), "--subject", "human", "--size", "64"]) == 2
    assert not (tmp_path / "x").exists()


# --------------------------------------------------------------------------- space carving
@pytest.fixture(scope="module")
def carving_scene():
    """One frame of the quadruped (legs, neck and tail make concavities) in five views."""
    seq = SUBJECTS["quadruped"](n_frames=6)
    seq = SyntheticSequence(seq.model, seq.body_transforms[3:4], seq.fps)
    subject = model_subject(seq)
    cams = studio_cameras(subject, 5, 320, 240)
    renderer = StudioRenderer(subject, cams)
    images, masks = renderer.frame(0)
    backgrounds = renderer.backgrounds()
    grid = fit_grid_voxel_size(*subject.bounds, subject.extent / 48, margin=0.05)
    true, _ = voxelize_model(seq.model, seq.body_transforms[0], grid)
    return cams, images, masks, backgrounds, grid, true


def test_noise_estimate(carving_scene):
    cams, images, masks, backgrounds, grid, true = carving_scene
    assert abs(estimate_noise(images, backgrounds, masks) / NOISE_STD - 1.0) < 0.1


def test_space_carving_removes_phantom_volume_and_keeps_the_solid(carving_scene):
    cams, images, masks, backgrounds, grid, true = carving_scene
    hull = mask_hull(grid, cams, masks)
    assert np.all(hull[true])  # the conservative hull holds the whole solid
    phantom = hull & ~true
    assert phantom.sum() > 0.2 * true.sum()
    sigma = estimate_noise(images, backgrounds, masks)
    result = space_carve(hull, grid, cams, images, sigma, masks=masks)
    carved = result.occupancy
    assert not np.any(carved & ~hull) and result.removed == hull.sum() - carved.sum()
    # Phantom farther than 1.5 voxels from the solid: the concavities' fill.
    deep = phantom & (ndimage.distance_transform_edt(~true) > 1.5)
    assert deep.sum() > 0.05 * true.sum()
    assert (phantom & ~carved).sum() > 0.3 * phantom.sum()  # measured: 0.43
    assert (deep & ~carved).sum() > 0.4 * deep.sum()  # measured: 0.56
    # The true solid loses a little of its outer voxel layer (centres within a
    # voxel of the surface: colour cannot place the surface closer) and
    # next to nothing deeper.
    eaten = true & ~carved
    assert eaten.sum() < 0.07 * true.sum()  # measured: 0.045
    assert (eaten & (ndimage.distance_transform_edt(true) > 1.5)).sum() < 0.01 * true.sum()
    # A stricter test carves less; judging on all views (no view left out) at
    # this low threshold runs away into the solid.
    strict = space_carve(hull, grid, cams, images, sigma, masks=masks, k=8.0).occupancy
    assert strict.sum() > carved.sum()
    naive = space_carve(hull, grid, cams, images, sigma, masks=masks, robust=False).occupancy
    assert (true & ~naive).sum() > 0.5 * true.sum()


def test_space_carving_keeps_a_consistent_convex_solid():
    # A textured sphere: its hull has phantom corners, but no true voxel is
    # inconsistent, so carving must keep the solid intact.
    model = ArticulatedModel("ball", ["b"], ["b"], [-1], [[0.0, 0.0, 0.5]],
                             [Primitive.ellipsoid(0, [0.0, 0.0, 0.5], [0.3, 0.3, 0.3])])
    ball = SyntheticSequence(model, np.eye(4)[None, None], 25.0)
    subject = model_subject(ball)
    cams = studio_cameras(subject, 4, 160, 120)
    images, masks = StudioRenderer(subject, cams, seed=1).frame(0)
    grid = fit_grid_voxel_size(*subject.bounds, subject.extent / 24, margin=0.05)
    true, _ = voxelize_model(model, np.eye(4)[None], grid)
    hull = mask_hull(grid, cams, masks)
    carved = space_carve(hull, grid, cams, images, NOISE_STD, masks=masks).occupancy
    assert (true & ~carved).sum() <= 0.02 * true.sum()


# --------------------------------------------------------------------------- real data
def _shared():
    import os
    from pathlib import Path

    default = Path(__file__).resolve().parents[1].parent / "shared" / "data"
    return Path(os.environ.get("MCUBED_SHARED_DATA", default))


@pytest.mark.shared
@pytest.mark.parametrize("kind", ["--mesh", "--bvh"])
def test_synth_real_recordings(kind, tmp_path):
    path = _shared() / ("horse_gallop_mesh_sequence.npz" if kind == "--mesh" else "cmu_131_01_walk.bvh")
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    out = tmp_path / "real"
    assert main(["synth", str(out), kind, str(path), "--up", "1", "--frames", "2", "--cameras", "2",
                 "--size", "80x60", "--quiet"]) == 0
    vol = open_volumes(out / "solid")
    gt = GroundTruth.load(out / "ground_truth.npz")
    assert vol.n_frames == gt.n_frames == 2
    for t in range(2):
        occ = vol.frame(t).astype(bool)
        assert occ.sum() > 1000 and gt.frame_labels(t).size == occ.sum()
        for cam in ("cam00", "cam01"):
            m = iio.imread(out / "masks" / cam / f"{t:06d}.png") > 0
            assert 0.01 < m.mean() < 0.5
    if kind == "--bvh":
        assert gt.joint_positions.shape[1] > 10 and gt.frame_labels(0).min() >= 0


def test_carve_command_space_carving(tmp_path):
    """`mcubed carve --space-carving`: silhouettes from the images, the exact hull,
    then colour consistency; the carved volume lies within the hull."""
    from mcubed.cli import main
    from mcubed.volumes import open_volumes

    seq = SUBJECTS["quadruped"](n_frames=4)
    seq = SyntheticSequence(seq.model, seq.body_transforms[2:4], seq.fps)
    studio = tmp_path / "studio"
    render_studio(model_subject(seq), studio, n_cameras=5, size=(240, 180))
    shutil.rmtree(studio / "masks")  # silhouettes by background subtraction
    args = ["carve", str(studio), "--resolution", "48", "-q"]
    assert main(args + ["-o", str(tmp_path / "hull.npz")]) == 0
    assert main(args + ["-o", str(tmp_path / "carved.npz"), "--space-carving"]) == 0
    for t in range(2):
        hull = open_volumes(tmp_path / "hull.npz").frame(t)
        carved = open_volumes(tmp_path / "carved.npz").frame(t)
        assert not (carved & ~hull).any()
        assert 0.5 * hull.sum() < carved.sum() < hull.sum()
