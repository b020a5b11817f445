"""The camera model: OpenCV's projection, ring placement, cameras.json."""

import json

import numpy as np
import pytest

from mcubed.errors import InputError
from mcubed.studio.cameras import (
    Camera,
    read_cameras_json,
    ring_cameras,
    write_cameras_json,
)


def test_ring_cameras_see_the_target_at_the_image_centre():
    cams = ring_cameras(8, [1.0, 2.0, 0.9], 4.0, up=2, height=0.5)
    for c in cams:
        uv, z = c.project(np.array([1.0, 2.0, 0.9]))
        assert z > 0
        np.testing.assert_allclose(uv, [(c.width - 1) / 2, (c.height - 1) / 2], atol=1e-9)
        # World up is image up (rows decrease).
        above, _ = c.project(np.array([1.0, 2.0, 1.4]))
        assert above[1] < uv[1]
        np.testing.assert_allclose(c.center[2], 1.4)
        c.validate()


def test_projection_matches_the_matrix_without_distortion():
    cam = ring_cameras(3, [0, 0, 0], 3.0)[1]
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3))
    uv, z = cam.project(pts)
    h = np.c_[pts, np.ones(50)] @ cam.projection_matrix().T
    np.testing.assert_allclose(uv, h[:, :2] / h[:, 2:], atol=1e-9)
    np.testing.assert_allclose(z, h[:, 2], atol=1e-12)


def test_distortion_follows_opencv_formula():
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    dist = np.array([0.1, -0.05, 0.001, 0.002, 0.01])
    cam = Camera("c", K, dist, np.eye(3), np.zeros(3), 640, 480)
    x, y = 0.2, -0.1
    r2 = x * x + y * y
    rad = 1 + 0.1 * r2 - 0.05 * r2**2 + 0.01 * r2**3
    xd = x * rad + 2 * 0.001 * x * y + 0.002 * (r2 + 2 * x * x)
    yd = y * rad + 0.001 * (r2 + 2 * y * y) + 2 * 0.002 * x * y
    uv, _ = cam.project(np.array([x, y, 1.0]) * 3.0)
    np.testing.assert_allclose(uv, [500 * xd + 320, 510 * yd + 240], atol=1e-9)


def test_cameras_json_round_trip(tmp_path):
    cams = ring_cameras(4, [0, 0, 1], 3.0, up=1)
    write_cameras_json(tmp_path / "cameras.json", cams, up=1)
    back, up = read_cameras_json(tmp_path / "cameras.json")
    assert up == 1 and [c.name for c in back] == [c.name for c in cams]
    for a, b in zip(cams, back):
        np.testing.assert_allclose(a.projection_matrix(), b.projection_matrix())


@pytest.mark.parametrize("edit, problem", [
    (lambda c: c.update(R=[[1, 0, 0], [0, 1, 0], [0, 0, 2]]), "not a rotation"),
    (lambda c: c.update(K=[[-5, 0, 1], [0, 5, 1], [0, 0, 1]]), "focal lengths"),
    (lambda c: c.update(width=0), "width and height"),
    (lambda c: c.pop("t"), "lacks t"),
    (lambda c: c.update(t=[0, float("nan"), 0]), "NaN"),
    (lambda c: c.update(K=[[1, 0], [0, 1]]), "shape"),
])
def test_bad_cameras_json_is_a_one_line_error(tmp_path, edit, problem):
    doc = {"cameras": [{"name": "a", "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
                        "dist": [0] * 5, "R": np.eye(3).tolist(), "t": [0, 0, 3],
                        "width": 640, "height": 480}], "up": 2}
    edit(doc["cameras"][0])
    path = tmp_path / "cameras.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match=problem) as info:
        read_cameras_json(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
