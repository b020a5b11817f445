"""Step 0: calibration files, the studio data set, silhouettes, the visual hull, `mcubed carve`."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from mcubed.cli import main
from mcubed.errors import InputError
from mcubed.inputs import input_kind, open_input
from mcubed.studio.calibration_files import (
    camera_from_projection,
    read_filestorage,
    read_projection_matrix,
    write_filestorage,
)
from mcubed.studio.cameras import (
    Camera,
    cameras_to_json,
    ring_cameras,
    write_cameras_json,
)
from mcubed.studio.dataset import open_studio
from mcubed.studio.ellipsoid_masks import (
    Ellipsoid,
    ellipsoid_masks,
    inside_ellipsoids,
    random_ellipsoids,
)
from mcubed.studio.hull_sequence import (
    CarveOptions,
    common_view_box,
    parse_grid,
    studio_volumes,
)
from mcubed.studio.silhouettes import BackgroundModel, silhouette, subtract_background
from mcubed.studio.visual_hull import VisualHull, brute_force_hull, near_silhouette_edge
from mcubed.volumes import Grid, open_volumes


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _camera(rng, name="c", dist=(0, 0, 0, 0, 0)) -> Camera:
    K = np.array([[rng.uniform(300, 900), rng.uniform(-2, 2), rng.uniform(300, 340)],
                  [0, rng.uniform(300, 900), rng.uniform(220, 260)], [0, 0, 1]])
    return Camera(name, K, dist, _rotation(rng), rng.normal(size=3), 640, 480)


def _same_camera(a: Camera, b: Camera, atol=1e-9):
    for key in ("K", "dist", "R", "t"):
        np.testing.assert_allclose(getattr(a, key), getattr(b, key), atol=atol, err_msg=key)
    assert (a.width, a.height) == (b.width, b.height)


# --------------------------------------------------------------------------- calibration files


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_filestorage_written_by_opencv_reads_back(tmp_path, suffix):
    """The flat layout of OpenCV's calibration sample, with rvec/tvec extrinsics,
    written by cv2.FileStorage itself."""
    rng = np.random.default_rng(1)
    cam = _camera(rng, "side", dist=(0.1, -0.05, 0.001, 0.002, 0.01))
    path = tmp_path / f"side{suffix}"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", np.r_[cam.dist, 0, 0, 0].reshape(1, 8))  # 8-term, rational 0
    fs.write("rvec", cv2.Rodrigues(cam.R)[0])
    fs.write("tvec", cam.t.reshape(3, 1))
    fs.release()
    (got,), up = read_filestorage(path)
    assert got.name == "side" and up is None
    _same_camera(got, cam)


@pytest.mark.parametrize("suffix", [".yaml", ".xml"])
def test_filestorage_several_cameras_round_trip(tmp_path, suffix):
    cams = ring_cameras(4, [0, 0, 1], 3.0, tilt_heights=(0.2, -0.3))
    write_filestorage(tmp_path / f"all{suffix}", cams, up=1)
    got, up = read_filestorage(tmp_path / f"all{suffix}")
    assert up == 1 and [c.name for c in got] == [c.name for c in cams]
    for a, b in zip(got, cams):
        _same_camera(a, b)


def test_stereo_calibration_layout(tmp_path):
    """M1, D1, M2, D2 and the second camera's R, T, as stereo_calib writes them."""
    rng = np.random.default_rng(2)
    c1, c2 = _camera(rng), _camera(rng)
    path = tmp_path / "calibration.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for i, c in ((1, c1), (2, c2)):
        fs.write(f"M{i}", c.K)
        fs.write(f"D{i}", np.zeros((1, 5)))
    fs.write("R", c2.R)
    fs.write("T", c2.t.reshape(3, 1))
    fs.release()
    got, _ = read_filestorage(path, sizes={"left": (640, 480), "right": (640, 480)},
                              stereo_names=("left", "right"))
    assert [c.name for c in got] == ["left", "right"]
    np.testing.assert_allclose(got[0].R, np.eye(3))
    np.testing.assert_allclose(got[0].t, 0)
    np.testing.assert_allclose(got[1].R, c2.R)
    np.testing.assert_allclose(got[1].K, c2.K)


def test_filestorage_errors_name_the_file(tmp_path):
    rng = np.random.default_rng(3)
    cam = _camera(rng)
    path = tmp_path / "bad.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", cam.K)
    fs.write("distortion_coefficients", np.array([[0.1, 0, 0, 0, 0, 0.3, 0, 0]]))
    fs.write("R", cam.R)
    fs.write("T", cam.t.reshape(3, 1))
    fs.release()
    with pytest.raises(InputError, match="rational") as exc:
        read_filestorage(path, sizes={"bad": (640, 480)})
    assert str(path) in str(exc.value)
    # Not a rotation.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", cam.K)
    fs.write("R", 1.1 * cam.R)
    fs.write("T", cam.t.reshape(3, 1))
    fs.release()
    with pytest.raises(InputError, match="not a rotation") as exc:
        read_filestorage(path)
    assert str(exc.value).startswith(str(path))
    # No size and no images.
    (tmp_path / "junk.yml").write_text("not: [a, calibration\n")
    with pytest.raises(InputError, match="junk.yml"):
        read_filestorage(tmp_path / "junk.yml")


def test_projection_matrix_decomposition_recovers_the_camera(tmp_path):
    rng = np.random.default_rng(4)
    for scale in (1.0, -3.7, 0.01):
        cam = _camera(rng)
        P = scale * cam.projection_matrix()
        got = camera_from_projection(P, "p", 640, 480)
        assert got.K[0, 0] > 0 and got.K[1, 1] > 0
        assert np.linalg.det(got.R) == pytest.approx(1.0)
        np.testing.assert_allclose(got.K, cam.K, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(got.R, cam.R, atol=1e-9)
        np.testing.assert_allclose(got.t, cam.t, atol=1e-9)
        # The decomposed camera projects as P does.
        pts = rng.normal(size=(20, 3)) + cam.center + 3 * cam.R[2]
        h = np.c_[pts, np.ones(20)] @ P.T
        np.testing.assert_allclose(got.project(pts)[0], h[:, :2] / h[:, 2:], rtol=1e-9)
    path = tmp_path / "cam7.txt"
    path.write_text("# P of cam7\n" + "\n".join(" ".join(f"{v:.17g}" for v in row)
                                                for row in cam.projection_matrix()))
    got = read_projection_matrix(path, size=(640, 480))
    assert got.name == "cam7"
    _same_camera(got, cam, atol=1e-8)
    path.write_text("1 2 3\n4 5 6\n7 8 9 10 11\n")
    with pytest.raises(InputError, match="12 numbers, not 11") as exc:
        read_projection_matrix(path, size=(640, 480))
    assert str(path) in str(exc.value)
    with pytest.raises(InputError, match="singular"):
        camera_from_projection(np.zeros((3, 4)), "z", 640, 480)


# --------------------------------------------------------------------------- a tiny studio


def make_studio(root: Path, n_frames=3, width=160, height=120, n_cams=6, seed=0,
                background=True, noise=2.0):
    """A studio of ring cameras watching two moving ellipsoids in front of a
    textured background; returns the cameras and each frame's ellipsoids."""
    cams = ring_cameras(n_cams, [0, 0, 1], 3.0, width=width, image_height=height,
                        tilt_heights=(0.4, -0.1))
    write_cameras_json(root / "cameras.json", cams, 2)
    rng = np.random.default_rng(seed)
    bgs = []
    for c in cams:
        bg = cv2.GaussianBlur(rng.uniform(30, 220, (height, width, 3)).astype(np.float32), (0, 0), 6)
        bg = np.clip((bg - bg.mean()) * 3 + 120, 20, 230)
        bgs.append(bg)
        if background:
            (root / "background").mkdir(parents=True, exist_ok=True)
            img = np.clip(bg + rng.normal(0, noise, bg.shape), 0, 255).astype(np.uint8)
            cv2.imwrite(str(root / "background" / f"{c.name}.png"), img[:, :, ::-1])
    truth = []
    for t in range(n_frames):
        x = 0.1 * t - 0.1
        ells = [Ellipsoid(np.array([x, 0, 1.0]), np.eye(3), np.array([0.2, 0.15, 0.45])),
                Ellipsoid(np.array([x, 0.2, 1.2]), np.eye(3), np.array([0.08, 0.35, 0.08]))]
        truth.append(ells)
        for c, bg, m in zip(cams, bgs, ellipsoid_masks(cams, ells)):
            img = bg.copy()
            img[m] = [200, 50, 60]
            img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
            folder = root / "images" / c.name
            folder.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(folder / f"{t:06d}.png"), img[:, :, ::-1])
    return cams, truth


@pytest.fixture(scope="module")
def studio_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("studio")
    cams, truth = make_studio(root)
    return root, cams, truth


def _copy(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def test_open_studio_reads_frames_lazily(studio_dir):
    root, cams, _ = studio_dir
    st = open_studio(root)
    assert st.names == [c.name for c in cams] and st.n_frames == 3 and st.up == 2
    img = st.image(2, 1)
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8
    assert st.background(0).shape == (120, 160, 3)
    assert st.mask(0, 0) is None
    assert input_kind(root) == "studio"


def test_studio_errors(studio_dir, tmp_path):
    root = studio_dir[0]
    # A camera without frames.
    bad = _copy(root, tmp_path / "a")
    import shutil

    shutil.rmtree(bad / "images" / "cam03")
    with pytest.raises(InputError, match="no frames for camera 'cam03'") as exc:
        open_studio(bad)
    assert str(exc.value).startswith(str(bad / "images"))
    # Frame counts differ.
    bad = _copy(root, tmp_path / "b")
    (bad / "images" / "cam01" / "000002.png").unlink()
    with pytest.raises(InputError, match=r"different frame counts.*images/cam01 2"):
        open_studio(bad)
    # A truncated image: found when the frame is read.
    bad = _copy(root, tmp_path / "c")
    frame = bad / "images" / "cam02" / "000001.png"
    frame.write_bytes(frame.read_bytes()[:300])
    st = open_studio(bad)
    with pytest.raises(InputError, match="truncated") as exc:
        st.image(2, 1)
    assert str(frame) in str(exc.value)
    # Image size differs from the calibration.
    bad = _copy(root, tmp_path / "d")
    cv2.imwrite(str(bad / "images" / "cam00" / "000000.png"), np.zeros((100, 160, 3), np.uint8))
    with pytest.raises(InputError, match=r"160×100 but camera 'cam00' is calibrated for 160×120"):
        open_studio(bad)
    # A calibration that is not valid: the CLI prints one line naming the file.
    bad = _copy(root, tmp_path / "e")
    doc = cameras_to_json(ring_cameras(6, [0, 0, 1], 3.0, width=160, image_height=120), 2)
    doc["cameras"][1]["K"][0][0] = -5.0
    import json

    (bad / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="focal lengths must be positive"):
        open_studio(bad)


def test_cli_error_is_one_line(studio_dir, tmp_path, capsys):
    bad = _copy(studio_dir[0], tmp_path / "s")
    (bad / "images" / "cam04" / "000000.png").write_bytes(b"garbage")
    code = main(["carve", str(bad), "-o", str(tmp_path / "v.npz")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err
    assert str(bad / "images" / "cam04" / "000000.png") in err
    assert not (tmp_path / "v.npz").exists()


def test_video_frames_and_calibration_folder(studio_dir, tmp_path):
    """Frames from a video file per camera, calibration as one OpenCV file and one
    projection matrix per camera."""
    root, cams, _ = studio_dir
    st0 = open_studio(root)
    new = tmp_path / "video"
    (new / "images").mkdir(parents=True)
    (new / "calibration").mkdir()
    for i, cam in enumerate(cams):
        writer = cv2.VideoWriter(str(new / "images" / f"{cam.name}.avi"),
                                 cv2.VideoWriter_fourcc(*"MJPG"), 10, (cam.width, cam.height))
        assert writer.isOpened()
        for t in range(st0.n_frames):
            writer.write(np.ascontiguousarray(st0.image(i, t)[:, :, ::-1]))
        writer.release()
        if i % 2:
            write_filestorage(new / "calibration" / f"{cam.name}.yml", [cam])
        else:
            (new / "calibration" / f"{cam.name}.txt").write_text(
                "\n".join(" ".join(f"{v:.17g}" for v in row) for row in cam.projection_matrix()))
    st = open_studio(new)
    assert st.n_frames == 3 and st.fps == pytest.approx(10.0)
    for i, cam in enumerate(cams):
        _same_camera(st.cameras[i], cam, atol=1e-7)
    # Read out of order (a seek), then in order: JPEG-compressed but the same picture.
    for t in (2, 0, 1):
        diff = np.abs(st.image(3, t).astype(int) - st0.image(3, t).astype(int))
        assert diff.mean() < 4
    # A truncated video: its header still counts 3 frames, the last cannot be read.
    video = new / "images" / f"{cams[4].name}.avi"
    data = video.read_bytes()
    video.write_bytes(data[: int(0.8 * len(data))])
    st = open_studio(new)
    with pytest.raises(InputError, match="cannot read frame 2 of 3") as exc:
        st.image(4, 2)
    assert str(exc.value).startswith(str(video))


# --------------------------------------------------------------------------- silhouettes


def _shadow_scene(cx, seed, bg, shadow_depth=0.45):
    """An image of a subject (ellipse and bar, varying colour) over ``bg`` with a
    soft shadow beside it and sensor noise; with the true mask, the shadow region
    and the brightness factor of the shadow per pixel."""
    h, w = bg.shape[:2]
    yy, xx = np.mgrid[:h, :w]
    rng = np.random.default_rng(seed)
    truth = ((xx - cx) / 30.0) ** 2 + ((yy - 120) / 70.0) ** 2 <= 1
    truth |= (np.abs(xx - cx) < 50) & (np.abs(yy - 90) < 6)
    shade = np.zeros((h, w), np.float32)
    shade[195:232, max(cx - 20, 0):cx + 90] = 1
    shade = cv2.GaussianBlur(shade, (0, 0), 4)  # soft edge
    img = bg * (1 - shadow_depth * shade)[..., None]
    colour = np.array([190, 70, 90], np.float32) * (0.8 + 0.2 * np.sin(xx / 9.0))[..., None]
    img[truth] = colour[truth]
    img = np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    return img, truth, (shade > 0.05) & ~truth, 1 - shadow_depth * shade


def _background(h=240, w=320, seed=1):
    rng = np.random.default_rng(seed)
    bg = cv2.GaussianBlur(rng.uniform(40, 220, (h, w, 3)).astype(np.float32), (0, 0), 12)
    return np.clip((bg - bg.mean()) * 3 + 130, 20, 235)


def test_silhouette_with_background_image_ignores_soft_shadow_and_noise():
    bg = _background()
    bg_image = np.clip(bg + np.random.default_rng(9).normal(0, 3, bg.shape), 0, 255).astype(np.uint8)
    frames = [_shadow_scene(60 + 20 * i, i, bg) for i in range(6)]
    model = BackgroundModel.fit([f[0] for f in frames], bg_image)
    assert not model.learnt and np.all(model.sigma > 2)  # the noise, measured
    img, truth, shadow, _ = frames[3]
    raw, shadow_found = subtract_background(img, model)
    # The shadow is seen as a shadow (its faint fringe as noise), not as the subject.
    assert shadow_found[shadow].mean() > 0.6
    assert raw[shadow].mean() < 0.02
    mask = silhouette(img, model)
    iou = (mask & truth).sum() / (mask | truth).sum()
    assert iou >= 0.95
    assert not (mask & shadow).any()
    # A darker shadow than shadow_min_brightness allows is foreground.
    dark, truth, _, factor = _shadow_scene(120, 99, bg, shadow_depth=0.85)
    too_dark = (factor < 0.3) & ~truth
    assert too_dark.sum() > 1000
    assert silhouette(dark, model)[too_dark].mean() > 0.95


def test_silhouette_with_learnt_background():
    bg = _background()
    # The subject moves over the whole image, so the median sees the background.
    frames = [_shadow_scene(cx, i, bg) for i, cx in enumerate(range(40, 300, 26))]
    model = BackgroundModel.fit([f[0] for f in frames])
    assert model.learnt
    for img, truth, shadow, _ in frames[2:5]:
        mask = silhouette(img, model)
        assert (mask & truth).sum() / (mask | truth).sum() >= 0.9
        assert (mask & shadow).sum() <= 0.02 * shadow.sum()


# --------------------------------------------------------------------------- visual hull


def _assert_matches_brute_force(cams, masks, grid):
    hull = VisualHull(cams, grid)
    fast = hull.carve(masks)
    np.testing.assert_array_equal(VisualHull(cams, grid, workers=3).carve(masks), fast)
    slow = brute_force_hull(cams, masks, grid)
    assert slow.sum() > 100  # a real subject, not an empty grid
    diff = np.argwhere(fast != slow)
    assert len(diff) <= 5 + 1e-3 * slow.sum()
    assert near_silhouette_edge(cams, masks, grid, diff).all()
    # The coarse levels decided most of the grid: far fewer voxel tests than
    # voxels times cameras.
    assert hull.last_stats["voxels_tested"] < 0.5 * fast.size * len(cams)
    return fast


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_visual_hull_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    cams = ring_cameras(int(rng.integers(3, 8)), [0, 0, 1], rng.uniform(2.5, 4), width=200,
                        image_height=150, tilt_heights=tuple(rng.uniform(-0.5, 0.8, 3)))
    # Perturb the ring: not all cameras look at the same point.
    cams = [Camera(c.name, c.K, c.dist, cv2.Rodrigues(rng.normal(0, 0.03, 3))[0] @ c.R,
                   c.t + rng.normal(0, 0.05, 3), c.width, c.height) for c in cams]
    masks = ellipsoid_masks(cams, random_ellipsoids(4, [0, 0, 1], 1.2, seed=seed))
    n = rng.integers(29, 47, 3)  # not powers of two
    vs = 1.5 / n.max()
    grid = Grid(tuple(int(v) for v in n), tuple(np.array([0, 0, 1.0]) - 0.5 * (n - 1) * vs), vs)
    _assert_matches_brute_force(cams, masks, grid)


def test_visual_hull_with_distortion_and_partial_view():
    """Distorted cameras, and a grid larger than what some cameras see (voxels
    projecting off the image are outside)."""
    cams = ring_cameras(5, [0, 0, 1], 3.0, width=200, image_height=150, tilt_heights=(0.3, -0.2))
    dist = np.array([-0.28, 0.09, 0.0015, -0.002, -0.01])
    cams = [Camera(c.name, c.K, dist * (1 + 0.2 * i), c.R, c.t, c.width, c.height)
            for i, c in enumerate(cams)]
    masks = ellipsoid_masks(cams, random_ellipsoids(4, [0, 0, 1], 1.4, seed=5))
    grid = Grid((40, 44, 36), (-1.6, -1.6, -0.4), 3.2 / 40)
    hull = _assert_matches_brute_force(cams, masks, grid)
    assert hull.any()


def test_visual_hull_contains_the_solid():
    cams = ring_cameras(8, [0, 0, 1], 3.0, width=320, image_height=240, tilt_heights=(0.5, -0.2))
    ells = random_ellipsoids(3, [0, 0, 1], 1.4, seed=7)
    grid = Grid((48, 48, 48), (-0.7, -0.7, 0.3), 1.4 / 47)
    masks = ellipsoid_masks(cams, ells)
    hull = VisualHull(cams, grid).carve(masks)
    ijk = np.indices(grid.shape).reshape(3, -1).T
    solid = inside_ellipsoids(grid.to_world(ijk), ells).reshape(grid.shape)
    assert solid.sum() > 2000
    # The hull holds the solid, but for centres within half a pixel of a
    # silhouette edge (whose nearest pixel's ray may miss the solid).
    missing = np.argwhere(solid & ~hull)
    assert len(missing) < 0.03 * solid.sum()
    assert near_silhouette_edge(cams, masks, grid, missing).all()
    assert hull.sum() <= 1.6 * solid.sum()  # 8 views: a tight hull


def test_common_view_box_holds_the_ring_centre():
    cams = ring_cameras(6, [1.0, 2.0, 0.8], 4.0, height=1.0)
    lo, hi = common_view_box(cams)
    np.testing.assert_allclose(0.5 * (lo + hi), [1.0, 2.0, 0.8], atol=0.3)
    assert np.all(hi - lo >= 8.0)


def test_parse_grid():
    g = parse_grid("-1,-1,0,0.02,100,80,60", fps=25, up=1)
    assert g.shape == (100, 80, 60) and g.origin == (-1.0, -1.0, 0.0)
    assert g.voxel_size == 0.02 and g.fps == 25 and g.up == 1
    from mcubed.errors import ParameterError

    with pytest.raises(ParameterError, match="7 numbers"):
        parse_grid("0,0,0,0.1,10,10")
    with pytest.raises(ParameterError, match="voxel_size must be positive"):
        parse_grid("0,0,0,-0.1,10,10,10")


# --------------------------------------------------------------------------- carve end to end


def test_cli_carve_npz_covers_the_subject(studio_dir, tmp_path, capsys):
    root, cams, truth = studio_dir
    out = tmp_path / "volumes.npz"
    masks_out = tmp_path / "masks"
    assert main(["carve", str(root), "-o", str(out), "--resolution", "48",
                 "--masks-out", str(masks_out)]) == 0
    assert "3 frames" in capsys.readouterr().out
    vols = open_volumes(out)
    g = vols.grid
    assert vols.n_frames == 3 and max(g.shape) == 48 and g.up == 2
    ijk = np.indices(g.shape).reshape(3, -1).T
    for t in range(3):
        solid = inside_ellipsoids(g.to_world(ijk), truth[t]).reshape(g.shape)
        vol = vols.frame(t)
        assert (vol & solid).sum() >= 0.95 * solid.sum()
        assert vol.sum() <= 1.5 * solid.sum()
        # The fitted grid leaves a margin all round.
        occupied = np.argwhere(vol)
        assert occupied.min() >= 1 and np.all(occupied.max(axis=0) <= np.array(g.shape) - 2)
    saved = sorted((masks_out / "cam00").iterdir())
    assert [p.name for p in saved] == ["000000.png", "000001.png", "000002.png"]
    mask = cv2.imread(str(saved[1]), cv2.IMREAD_GRAYSCALE) > 0
    true_mask = ellipsoid_masks(cams[:1], truth[1])[0]
    assert (mask & true_mask).sum() / (mask | true_mask).sum() > 0.9


def test_cli_carve_fixed_grid_to_folder_and_user_masks(studio_dir, tmp_path):
    root, cams, truth = studio_dir
    masks = tmp_path / "m"
    assert main(["carve", str(root), "-o", str(tmp_path / "v.npz"), "--resolution", "32",
                 "--masks-out", str(masks), "-q"]) == 0
    # A studio of user masks only (no images): the masks are used as they are.
    user = tmp_path / "user"
    user.mkdir()
    (user / "cameras.json").write_bytes((root / "cameras.json").read_bytes())
    (masks).rename(user / "masks")
    out = tmp_path / "frames"
    grid = "-0.5,-0.4,0.4,0.025,41,41,45"
    assert main(["carve", str(user), "-o", str(out), f"--grid={grid}", "-q"]) == 0
    vols = open_volumes(out)
    assert vols.grid.shape == (41, 41, 45) and vols.grid.voxel_size == 0.025
    assert sorted(p.name for p in out.iterdir())[:2] == ["frame000000.npy", "frame000001.npy"]
    st = open_studio(user)
    expected = VisualHull(st.cameras, vols.grid).carve([st.mask(i, 2) for i in range(len(cams))])
    np.testing.assert_array_equal(vols.frame(2), expected)
    # open_input carves lazily, as mcubed run does.
    seq = open_input(user)
    assert seq.n_frames == 3 and max(seq.grid.shape) == 128
    assert seq.frame(0).any()


def test_studio_volumes_are_deterministic_and_carved_once(studio_dir, monkeypatch):
    import pickle

    from mcubed.studio.hull_sequence import StudioCarver

    root = studio_dir[0]
    a = studio_volumes(root, CarveOptions(resolution=32))
    b = studio_volumes(root, CarveOptions(resolution=32))
    assert a.grid == b.grid
    np.testing.assert_array_equal(a.frame(1), b.frame(1))
    calls = []
    carve = StudioCarver.carve
    monkeypatch.setattr(StudioCarver, "carve", lambda self, t, masks=None: calls.append(t)
                        or carve(self, t, masks))
    first = a.frame(2)
    again = a.frame(2)  # from the bit-packed copy on disk
    assert calls == [2] and again.dtype == bool
    np.testing.assert_array_equal(first, again)
    # A copy in another process carves for itself, the same voxels.
    copy = pickle.loads(pickle.dumps(a._reader))
    np.testing.assert_array_equal(copy(2), first)


def test_cli_carve_rejects_bad_options(studio_dir, tmp_path, capsys):
    root = studio_dir[0]
    assert main(["carve", str(root), "-o", str(tmp_path / "v.npz"), "--grid", "1,2,3"]) == 2
    assert "--grid" in capsys.readouterr().err
    assert main(["carve", str(root), "-o", str(root / "inside")]) == 2
    assert "overwrite the studio" in capsys.readouterr().err
    assert main(["carve", str(tmp_path / "nothing"), "-o", str(tmp_path / "v.npz")]) == 2
    assert "nothing" in capsys.readouterr().err


def test_visual_hull_with_cameras_inside_the_grid():
    """A grid reaching behind the cameras: cells straddling a camera's plane are
    split, voxels behind it are outside, as brute force has it."""
    cams = ring_cameras(4, [0, 0, 1], 1.5, width=120, image_height=90, fov_deg=70)
    masks = ellipsoid_masks(cams, random_ellipsoids(3, [0, 0, 1], 1.2, seed=11))
    grid = Grid((66, 70, 40), (-2.01, -1.98, 0.0), 4.0 / 66)
    assert not all(v.all_front for v in VisualHull(cams, grid).views)
    _assert_matches_brute_force(cams, masks, grid)


def test_cli_run_goes_from_images_to_bvh(studio_dir, tmp_path):
    out = tmp_path / "result"
    assert main(["run", str(studio_dir[0]), "--out", str(out), "--resolution", "40", "-q",
                 "--no-report"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["ellipsoids.npz", "motion.npz", "run.json",
                                                     "skeleton.bvh", "subject.glb"]
    assert (out / "skeleton.bvh").read_text().startswith("HIERARCHY")


def test_stereo_studio_with_jpeg_frames(studio_dir, tmp_path):
    """calibration.yml in the stereo_calib layout: the two cameras take the names of
    the two image folders, and their image size from the JPEG frames."""
    root, cams, _ = studio_dir
    st0 = open_studio(root)
    new = tmp_path / "stereo"
    left, right = cams[0], cams[1]
    # World frame of camera 1: pose of camera 2 relative to camera 1.
    R = right.R @ left.R.T
    T = right.t - R @ left.t
    new.mkdir()
    fs = cv2.FileStorage(str(new / "calibration.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", left.K)
    fs.write("D1", np.zeros((1, 5)))
    fs.write("M2", right.K)
    fs.write("D2", np.zeros((1, 5)))
    fs.write("R", R)
    fs.write("T", T.reshape(3, 1))
    fs.release()
    for i, name in enumerate(("a_left", "b_right")):
        folder = new / "images" / name
        folder.mkdir(parents=True)
        for t in range(st0.n_frames):
            cv2.imwrite(str(folder / f"{t:06d}.jpg"), np.ascontiguousarray(st0.image(i, t)[:, :, ::-1]))
    st = open_studio(new)
    assert st.names == ["a_left", "b_right"] and st.n_frames == 3
    assert (st.cameras[1].width, st.cameras[1].height) == (160, 120)
    np.testing.assert_allclose(st.cameras[0].R, np.eye(3))
    np.testing.assert_allclose(st.cameras[1].R, R, atol=1e-12)
    # Camera 2 sees a world point as in the original studio, once the point is
    # written in camera 1's frame.
    p = np.array([0.1, 0.2, 1.0])
    np.testing.assert_allclose(st.cameras[1].project(left.to_camera(p))[0], right.project(p)[0])
    assert np.abs(st.image(1, 2).astype(int) - st0.image(1, 2).astype(int)).mean() < 4


def test_damaged_studios_fail_cleanly(studio_dir, tmp_path):
    """Random damage to the calibration, a frame or a background: opening and
    carving the studio either works or raises InputError, nothing else."""
    import shutil

    root = studio_dir[0]
    rng = np.random.default_rng(0)
    files = [root / "cameras.json", root / "images" / "cam01" / "000001.png",
             root / "background" / "cam02.png"]
    outcomes = set()
    for case in range(18):
        work = tmp_path / f"case{case}"
        shutil.copytree(root, work)
        target = work / files[case % len(files)].relative_to(root)
        data = bytearray(target.read_bytes())
        kind = rng.integers(3)
        if kind == 0:  # truncated
            data = data[: int(rng.integers(0, len(data)))]
        elif kind == 1:  # bytes overwritten
            at = rng.integers(0, len(data), 4)
            data[at[0]:at[0] + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
        else:  # bytes inserted
            at = int(rng.integers(0, len(data)))
            data[at:at] = rng.integers(0, 256, 5, dtype=np.uint8).tobytes()
        target.write_bytes(bytes(data))
        try:
            seq = studio_volumes(work, CarveOptions(resolution=16))
            for t in range(seq.n_frames):
                seq.frame(t)
            outcomes.add("read")
        except InputError as exc:
            assert str(exc).startswith(str(work)), exc
            outcomes.add("refused")
        shutil.rmtree(work)
    assert "refused" in outcomes


def test_a_brighter_subject_of_the_walls_hue_is_not_a_highlight():
    """A lighter subject before a dark wall of a similar hue (the synthetic
    studio's dark wall behind a teal shirt) brightens it by more than a studio's
    fixed lights ever do: foreground, not a highlight."""
    rng = np.random.default_rng(3)
    h, w = 120, 160
    wall = np.empty((h, w, 3), np.float32)
    wall[:] = (31, 34, 46)
    truth = np.zeros((h, w), bool)
    truth[30:90, 60:100] = True
    def shot(seed):
        img = wall.copy()
        img[truth] = wall[truth] * 1.6  # same chromaticity, 60 % brighter
        return np.clip(img + np.random.default_rng(seed).normal(0, 3, img.shape), 0, 255).astype(np.uint8)
    bg = np.clip(wall + rng.normal(0, 3, wall.shape), 0, 255).astype(np.uint8)
    model = BackgroundModel.fit([shot(s) for s in range(4)], bg)
    mask = silhouette(shot(9), model)
    assert (mask & truth).sum() / (mask | truth).sum() > 0.97
