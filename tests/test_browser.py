"""The outputs in real clients: the Khronos glTF validator, and three.js's
BVHLoader and GLTFLoader in headless Chromium (web/validate.mjs, web/browser.mjs).

Skipped, with the reason, when node, Chromium or web/node_modules are missing;
`.ci/run` installs them (`apt-get install chromium`, `npm ci --prefix web`), so
in CI they run.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mcubed.bvh import bvh_axes, forward_kinematics, read_bvh

WEB = Path(__file__).resolve().parents[1] / "web"
CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")


def _missing() -> str | None:
    if shutil.which("node") is None:
        return "node is not installed"
    if not (WEB / "node_modules" / "three").is_dir() or not (WEB / "node_modules" / "gltf-validator").is_dir():
        return "web/node_modules is missing (run: npm ci --prefix web)"
    return None


def _missing_browser() -> str | None:
    if not Path(CHROMIUM).exists():
        return f"Chromium is not installed at {CHROMIUM} (apt-get install chromium)"
    return _missing()


def _node(script: str, *args, timeout: float = 120.0) -> dict | list:
    done = subprocess.run(["node", str(WEB / script), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
    assert done.stdout.strip(), f"{script} printed nothing; stderr: {done.stderr[-2000:]}"
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def demo(small_demo):
    """The demo's outputs for a short, small human (conftest.py)."""
    result = small_demo / "result"
    with np.load(result / "motion.npz") as m:
        arrays = {k: m[k] for k in ("joint_names", "joint_positions", "fps", "up", "voxel_size")}
    return result, arrays


def test_gltf_validator_reports_no_errors(demo):
    if reason := _missing():
        pytest.skip(reason)
    result, _ = demo
    (report,) = _node("validate.mjs", result / "subject.glb")
    assert report["errors"] == 0, report["messages"]
    assert report["warnings"] == 0, report["messages"]
    assert report["info"]["hasSkins"] and report["info"]["animationCount"] == 1
    assert report["info"]["totalTriangleCount"] <= 20_000


def _frames(arrays):
    fps = float(arrays["fps"])
    t = len(arrays["joint_positions"])
    frames = [0, t // 2, t - 1]
    return frames, [f / fps for f in frames]


def test_three_bvh_loader_parses_the_bvh_with_the_same_joints_and_motion(demo):
    if reason := _missing_browser():
        pytest.skip(reason)
    result, arrays = demo
    frames, times = _frames(arrays)
    out = _node("browser.mjs", "bvh", result / "skeleton.bvh", *times)
    assert out["ok"], out
    names = [str(n) for n in arrays["joint_names"]]
    assert sorted(out["names"]) == sorted(names)  # same joints, none lost or added
    motion = read_bvh(result / "skeleton.bvh")
    assert out["duration"] == pytest.approx((motion.n_frames - 1) * motion.frame_time, rel=1e-4)
    # three.js's forward kinematics agrees with ours and, mapped back to world
    # axes, with the result's joints (within 0.1 voxel).
    order = [out["names"].index(n) for n in names]
    theirs = np.asarray(out["positions"])[:, order]
    ours, _ = forward_kinematics(motion)
    ours = ours[frames][:, [motion.skeleton.names.index(n) for n in names]]
    vs = float(arrays["voxel_size"])
    assert np.abs(theirs - ours).max() < 0.1 * vs
    world = theirs @ bvh_axes(int(arrays["up"]))
    assert np.linalg.norm(world - arrays["joint_positions"][frames], axis=-1).max() < 0.1 * vs


def test_three_gltf_loader_loads_and_plays_the_animation(demo):
    if reason := _missing_browser():
        pytest.skip(reason)
    result, arrays = demo
    frames, times = _frames(arrays)
    out = _node("browser.mjs", "gltf", result / "subject.glb", *times)
    assert out["ok"], out
    names = [str(n) for n in arrays["joint_names"]]
    assert out["animations"] == 1 and out["names"] == names and out["vertices"] > 100
    assert out["duration"] == pytest.approx(times[-1], rel=1e-5)
    pos = np.asarray(out["positions"]) @ bvh_axes(int(arrays["up"]))
    vs = float(arrays["voxel_size"])
    # The mixer poses the joints where the result has them ...
    assert np.linalg.norm(pos - arrays["joint_positions"][frames], axis=-1).max() < 0.1 * vs
    # ... and they move: some bone travels several voxels between two times.
    assert np.linalg.norm(pos[-1] - pos[0], axis=-1).max() > 3 * vs
    # three.js's skinning carries each vertex held by one body with that body's motion.
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(result / "subject.glb"))
    blob, attrs = gltf.binary_blob(), gltf.meshes[0].primitives[0].attributes

    def accessor(index, dtype, width):
        acc = gltf.accessors[index]
        start = gltf.bufferViews[acc.bufferView].byteOffset + (acc.byteOffset or 0)
        return np.frombuffer(blob, dtype, acc.count * width, start).reshape(acc.count, width)

    sample = np.asarray(out["sample"])
    bind = accessor(attrs.POSITION, np.float32, 3)[sample].astype(float) @ bvh_axes(int(arrays["up"]))
    weights = accessor(attrs.WEIGHTS_0, np.float32, 4)[sample]
    body = accessor(attrs.JOINTS_0, np.uint8, 4)[sample, 0]
    held = weights[:, 0] > 0.999
    assert held.sum() >= 16
    with np.load(result / "motion.npz") as m:
        rotations = m["joint_rotations"]
    skinned = np.asarray(out["skinnedVertices"]) @ bvh_axes(int(arrays["up"]))
    for k, frame in enumerate(frames):
        b = body[held]
        expected = (np.einsum("vij,vj->vi", rotations[frame, b], bind[held] - arrays["joint_positions"][0, b])
                    + arrays["joint_positions"][frame, b])
        assert np.linalg.norm(skinned[k, held] - expected, axis=-1).max() < 0.1 * vs


def test_report_page_renders_offline_and_its_timeline_moves_the_skeleton(demo, tmp_path):
    import imageio.v3 as iio

    if reason := _missing_browser():
        pytest.skip(reason)
    result, arrays = demo
    shot = tmp_path / "viewer.png"
    out = _node("browser.mjs", "page", result / "report" / "index.html", shot)
    assert out["ok"], out  # no console error, no network request, no failed load
    assert out["consoleErrors"] == []
    t, j = arrays["joint_positions"].shape[:2]
    assert out["frames"] == t and out["joints"] == j and out["images"] == 4
    assert out["playing"] is False  # the Pause button paused it
    assert out["first"]["frame"] == 0 and out["last"]["frame"] == t - 1
    # The drawn joint follows the timeline, to where the result has it.
    a = bvh_axes(int(arrays["up"]))
    k = int(np.argmax(np.linalg.norm(arrays["joint_positions"] - arrays["joint_positions"][:1], axis=-1).max(0)))
    vs = float(arrays["voxel_size"])
    for key, frame in (("first", 0), ("last", t - 1)):
        np.testing.assert_allclose(np.asarray(out[key]["joint"]) @ a, arrays["joint_positions"][frame, k],
                                   atol=0.01 * vs)
    assert np.linalg.norm(np.subtract(out["last"]["joint"], out["first"]["joint"])) > 2 * vs
    # The canvas is not blank: many pixels differ from the background, in several colours.
    image = iio.imread(shot)[..., :3].astype(int)
    background = np.median(image.reshape(-1, 3), axis=0)
    drawn = np.abs(image - background).sum(axis=-1) > 30
    assert drawn.mean() > 0.02, drawn.mean()
    assert image.std() > 10
    assert len(np.unique(image[drawn] // 32, axis=0)) >= 4  # bodies in distinct colours
