"""BVH reading, writing, Euler conversions and forward kinematics."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from mcubed.bvh import (
    BvhMotion,
    BvhSkeleton,
    end_site_positions,
    euler_to_matrix,
    forward_kinematics,
    matrix_to_euler,
    motion_from_transforms,
    read_bvh,
    unwrap_euler,
    write_bvh,
)
from mcubed.errors import InputError

ORDERS = ["".join(p) for p in itertools.permutations("XYZ")]
SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
CMU = SHARED / "cmu_131_01_walk.bvh"


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def _random_rotations(rng, n):
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


# --------------------------------------------------------------------------- rotations


@pytest.mark.parametrize("order", ORDERS)
def test_euler_to_matrix_is_listed_order_product(order):
    angles = np.array([30.0, -50.0, 110.0])
    expected = _rot(order[0], angles[0]) @ _rot(order[1], angles[1]) @ _rot(order[2], angles[2])
    np.testing.assert_allclose(euler_to_matrix(angles, order), expected, atol=1e-14)


@pytest.mark.parametrize("order", ORDERS)
def test_matrix_euler_round_trip(order):
    rng = np.random.default_rng(1)
    R = _random_rotations(rng, 2000)
    angles = matrix_to_euler(R, order)
    assert angles.shape == (2000, 3)
    assert np.all(np.abs(angles[:, 1]) <= 90 + 1e-9)
    np.testing.assert_allclose(euler_to_matrix(angles, order), R, atol=1e-12)

    # Angles inside the principal ranges come back unchanged.
    a = np.column_stack([rng.uniform(-179, 179, 500), rng.uniform(-89, 89, 500), rng.uniform(-179, 179, 500)])
    np.testing.assert_allclose(matrix_to_euler(euler_to_matrix(a, order), order), a, atol=1e-9)


@pytest.mark.parametrize("order", ORDERS)
def test_matrix_to_euler_near_gimbal_lock(order):
    rng = np.random.default_rng(2)
    mid = np.array([90.0, -90.0, 90 - 1e-7, -90 + 1e-7, 90 - 1e-4, 89.99, -89.999999])
    a = np.column_stack([rng.uniform(-180, 180, mid.size), mid, rng.uniform(-180, 180, mid.size)])
    R = euler_to_matrix(a, order)
    back = matrix_to_euler(R, order)
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(euler_to_matrix(back, order), R, atol=1e-12)
    np.testing.assert_allclose(back[:, 1], mid, atol=1e-5)


def test_unwrap_euler_removes_jumps_and_keeps_rotations():
    t = np.linspace(0, 4 * np.pi, 200)
    smooth = np.column_stack([400 * np.sin(t), 10 * t, 300 * t])
    wrapped = (smooth + 180) % 360 - 180
    np.testing.assert_allclose(unwrap_euler(wrapped), smooth - (smooth[0] - wrapped[0]), atol=1e-9)

    # Passing the middle angle through 90° flips matrix_to_euler's branch; with
    # flip_branches the curves stay continuous and describe the same rotations.
    order = "ZXY"
    path = np.column_stack([np.full(100, 20.0), np.linspace(60, 120, 100), np.linspace(-30, 30, 100)])
    R = euler_to_matrix(path, order)
    raw = matrix_to_euler(R, order)
    assert np.max(np.abs(np.diff(raw, axis=0))) > 90
    fixed = unwrap_euler(raw, flip_branches=True)
    assert np.max(np.abs(np.diff(fixed, axis=0))) < 5
    np.testing.assert_allclose(euler_to_matrix(fixed, order), R, atol=1e-10)


# --------------------------------------------------------------------------- FK


def _chain() -> BvhMotion:
    sk = BvhSkeleton(
        names=["root", "mid", "tip"],
        parents=np.array([-1, 0, 1]),
        offsets=np.array([[1.0, 2.0, 3.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0]]),
        channels=[
            ["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"],
            ["Zrotation", "Yrotation", "Xrotation"],
            ["Xposition", "Yposition", "Zposition", "Yrotation", "Xrotation", "Zrotation"],
        ],
        end_sites={2: np.array([0.0, 0.0, 1.0])},
    )
    values = np.array(
        [
            [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
            [10, 0, 0, 90, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
            [0, 0, 0, 0, 0, 0, 0, 90, 0, 0.5, 0, 0, 0, 90, 0],
        ],
        dtype=float,
    )
    return BvhMotion(sk, 1 / 30, values)


def test_forward_kinematics_hand_computed_chain():
    pos, rot = forward_kinematics(_chain())
    ends = end_site_positions(_chain())
    # Frame 0: rest pose, offsets accumulate; root position = OFFSET + channels.
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, 3, 3], [3, 3, 3]], atol=1e-12)
    np.testing.assert_allclose(ends[2][0], [3, 3, 4], atol=1e-12)
    # Frame 1: root moved +10 in x and turned 90° about Z: (0,1,0) -> (-1,0,0), (2,0,0) -> (0,2,0).
    np.testing.assert_allclose(pos[1], [[11, 2, 3], [10, 2, 3], [10, 4, 3]], atol=1e-12)
    # Frame 2: mid turns 90° about Y: the tip's (2 + 0.5, 0, 0) becomes (0, 0, -2.5);
    # the tip's own 90° about X turns its End Site (0, 0, 1) to (0, -1, 0), which Ry keeps.
    np.testing.assert_allclose(pos[2], [[1, 2, 3], [1, 3, 3], [1, 3, 0.5]], atol=1e-12)
    np.testing.assert_allclose(rot[2, 1], _rot("Y", 90), atol=1e-12)
    np.testing.assert_allclose(ends[2][2], [1, 2, 0.5], atol=1e-12)


def test_forward_kinematics_vectorised_over_frames_matches_per_frame():
    rng = np.random.default_rng(3)
    m = _chain()
    m.values = rng.uniform(-180, 180, (7, 15))
    pos, rot = forward_kinematics(m)
    for t in range(7):
        single = BvhMotion(m.skeleton, m.frame_time, m.values[t : t + 1])
        p1, r1 = forward_kinematics(single)
        np.testing.assert_allclose(pos[t], p1[0], atol=1e-12)
        np.testing.assert_allclose(rot[t], r1[0], atol=1e-12)


# --------------------------------------------------------------------------- writing


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(4)
    m = _chain()
    m.values = rng.uniform(-180, 180, (5, 15))
    out = tmp_path / "chain.bvh"
    write_bvh(out, m, precision=4)
    text = out.read_text()
    assert text.startswith("HIERARCHY\nROOT root\n{\n\tOFFSET 1.0000 2.0000 3.0000\n")
    assert "\t\tJOINT tip\n" in text and "End Site" in text and "\nMOTION\nFrames: 5\n" in text
    back = read_bvh(out)
    assert back.skeleton.names == m.skeleton.names
    assert back.skeleton.channels == m.skeleton.channels
    np.testing.assert_array_equal(back.skeleton.parents, m.skeleton.parents)
    np.testing.assert_allclose(back.skeleton.offsets, m.skeleton.offsets)
    np.testing.assert_allclose(back.skeleton.end_sites[2], [0, 0, 1])
    assert abs(back.frame_time - 1 / 30) < 1e-10
    assert np.max(np.abs(back.values - m.values)) <= 0.5e-4 + 1e-12
    np.testing.assert_allclose(back.values, np.round(m.values, 4), atol=1e-12)
    # Writing what was read gives the same file.
    write_bvh(tmp_path / "again.bvh", back, precision=4)
    assert (tmp_path / "again.bvh").read_text() == text


def test_write_rejects_nan_and_leaves_no_file(tmp_path):
    m = _chain()
    m.values[1, 4] = np.nan
    with pytest.raises(ValueError, match="finite"):
        write_bvh(tmp_path / "bad.bvh", m)
    assert list(tmp_path.iterdir()) == []


def test_write_adds_end_sites_to_leaves(tmp_path):
    m = _chain()
    m.skeleton.end_sites = {}
    write_bvh(tmp_path / "c.bvh", m)
    back = read_bvh(tmp_path / "c.bvh")
    # Half the incoming bone (2, 0, 0), along it.
    np.testing.assert_allclose(back.skeleton.end_sites[2], [1, 0, 0])


# --------------------------------------------------------------------------- from transforms


def _tree():
    names = ["pelvis", "spine", "head", "l_hip", "l_knee", "r_hip", "r_knee"]
    parents = np.array([-1, 0, 1, 0, 3, 0, 5])
    rest = np.array(
        [[0, 0, 1.0], [0, 0, 1.3], [0, 0, 1.7], [0.1, 0, 0.95], [0.1, 0, 0.5], [-0.1, 0, 0.95], [-0.1, 0, 0.5]]
    )
    return names, parents, rest


def _chain_positions(parents, rest, root_positions, rotations):
    t_count, n = rotations.shape[:2]
    pos = np.zeros((t_count, n, 3))
    pos[:, 0] = root_positions
    for j in range(1, n):
        p = parents[j]
        pos[:, j] = pos[:, p] + np.einsum("tab,b->ta", rotations[:, p], rest[j] - rest[p])
    return pos


@pytest.mark.parametrize("order", ["ZXY", "XYZ", "YZX"])
def test_motion_from_transforms_reproduces_positions(order, tmp_path):
    rng = np.random.default_rng(5)
    names, parents, rest = _tree()
    t_count = 40
    rots = _random_rotations(rng, t_count * len(names)).reshape(t_count, len(names), 3, 3)
    root = rng.normal(size=(t_count, 3))
    m = motion_from_transforms(names, parents, rest, root, rots, 1 / 25, order=order)
    sk = m.skeleton
    np.testing.assert_allclose(sk.offsets[0], 0)
    assert sk.channels[0] == ["Xposition", "Yposition", "Zposition"] + [f"{c}rotation" for c in order]
    assert all(c == [f"{a}rotation" for a in order] for c in sk.channels[1:])
    np.testing.assert_allclose(sk.offsets[4], rest[4] - rest[3])
    pos, grot = forward_kinematics(m)
    np.testing.assert_allclose(pos, _chain_positions(parents, rest, root, rots), atol=1e-6)
    np.testing.assert_allclose(grot, rots, atol=1e-9)
    # Leaves get End Sites; the written file reproduces the motion to its precision.
    assert set(sk.end_sites) == {2, 4, 6}
    write_bvh(tmp_path / "m.bvh", m)
    pos2, _ = forward_kinematics(read_bvh(tmp_path / "m.bvh"))
    np.testing.assert_allclose(pos2, pos, atol=1e-4)


def test_motion_from_transforms_curves_are_smooth():
    names, parents, rest = _tree()
    t_count = 120
    angle = np.linspace(0, 3 * 2 * np.pi, t_count)  # three full turns about the vertical
    rots = np.tile(np.eye(3), (t_count, len(names), 1, 1))
    c, s = np.cos(angle), np.sin(angle)
    rots[:, :, 0, 0], rots[:, :, 0, 1], rots[:, :, 1, 0], rots[:, :, 1, 1] = (
        c[:, None], -s[:, None], s[:, None], c[:, None]
    )
    m = motion_from_transforms(names, parents, rest, np.zeros((t_count, 3)), rots, 1 / 30)
    root_z = m.values[:, 3]  # ZXY: first rotation channel is Z
    assert np.max(np.abs(np.diff(root_z))) < 10
    assert root_z[-1] - root_z[0] == pytest.approx(3 * 360, abs=1e-6)
    np.testing.assert_allclose(m.values[:, 6:], 0, atol=1e-9)  # children do not turn relative to the root


def test_motion_from_transforms_rejects_bad_input():
    names, parents, rest = _tree()
    rots = np.tile(np.eye(3), (2, len(names), 1, 1))
    with pytest.raises(ValueError):
        motion_from_transforms(names, parents, rest, np.zeros((3, 3)), rots, 0.1)
    with pytest.raises(ValueError):
        motion_from_transforms(names, [-1, 2, 0, 0, 3, 0, 5], rest, np.zeros((2, 3)), rots, 0.1)
    rots[1, 2, 0, 0] = np.nan
    with pytest.raises(ValueError):
        motion_from_transforms(names, parents, rest, np.zeros((2, 3)), rots, 0.1)


# --------------------------------------------------------------------------- real data


@pytest.mark.shared
@pytest.mark.skipif(not CMU.is_file(), reason="needs ../shared/data/cmu_131_01_walk.bvh")
def test_reads_cmu_walk():
    m = read_bvh(CMU)
    sk = m.skeleton
    assert sk.n_joints == 31
    assert m.values.shape == (995, 96)
    assert m.frame_time == pytest.approx(1 / 120, abs=1e-5)
    assert sk.names[0] == "Hips" and sk.parents[0] == -1
    assert sk.channels[0] == ["Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"]
    assert all(len(c) == 3 for c in sk.channels[1:])
    pos, rot = forward_kinematics(m)
    y = pos[..., 1]  # metres, +Y up
    idx = {n: i for i, n in enumerate(sk.names)}
    head, hips = y[:, idx["Head"]], y[:, idx["Hips"]]
    assert np.all(head > hips)
    assert 1.2 < np.median(head) < 1.9
    assert 0.7 < np.median(hips) < 1.1
    ends = end_site_positions(m, pos, rot)
    toes = np.minimum(ends[idx["LeftToe"]][:, 1], ends[idx["RightToe"]][:, 1])
    assert -0.05 < np.median(toes) < 0.12  # a foot near the floor (toe tips sit a few cm up)
    # Bone lengths are rigid under FK.
    bone = np.linalg.norm(pos[:, idx["LeftKnee"]] - pos[:, idx["LeftHip"]], axis=1)
    np.testing.assert_allclose(bone, np.linalg.norm(sk.offsets[idx["LeftKnee"]]), rtol=1e-9)


@pytest.mark.shared
@pytest.mark.skipif(not CMU.is_file(), reason="needs ../shared/data/cmu_131_01_walk.bvh")
def test_cmu_write_read_round_trip(tmp_path):
    m = read_bvh(CMU)
    write_bvh(tmp_path / "walk.bvh", m)
    back = read_bvh(tmp_path / "walk.bvh")
    assert back.skeleton.names == m.skeleton.names
    np.testing.assert_allclose(back.values, m.values, atol=0.5e-6 + 1e-9)
    np.testing.assert_allclose(forward_kinematics(back)[0], forward_kinematics(m)[0], atol=1e-5)


# --------------------------------------------------------------------------- malformed files

GOOD = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT knee
  {
    OFFSET 0 -1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
0 1 0 0 0 0 10 20 30
0 1 0 0 0 0 15 25 35
"""


def test_good_small_file_reads(tmp_path):
    f = tmp_path / "good.bvh"
    f.write_text(GOOD)
    m = read_bvh(f)
    assert m.skeleton.names == ["hips", "knee"]
    assert m.values.shape == (2, 9)
    np.testing.assert_allclose(m.skeleton.end_sites[1], [0, -1, 0])


MALFORMED = {
    "empty": ("", "empty"),
    "blank": ("  \n\n", "empty"),
    "truncated_hierarchy": (GOOD[: GOOD.index("End Site")], "truncated"),
    "truncated_motion": (GOOD[: GOOD.rindex("15 25")], "truncated"),
    "missing_frame": (GOOD.replace("0 1 0 0 0 0 15 25 35\n", ""), "truncated"),
    "extra_frame": (GOOD + "0 1 0 0 0 0 15 25 35\n", "frame lines"),
    "wrong_value_count": (GOOD.replace("10 20 30", "10 20"), "frame 1 has 8 values, expected 9"),
    "missing_motion": (GOOD[: GOOD.index("MOTION")], "no MOTION"),
    "non_numeric_value": (GOOD.replace("20 30", "2O 30"), "'2O' is not a number"),
    "nan_value": (GOOD.replace("20 30", "nan 30"), "not finite"),
    "non_numeric_offset": (GOOD.replace("OFFSET 0 -1 0\n    CH", "OFFSET 0 x 0\n    CH"), "not a number"),
    "missing_brace": (GOOD.replace("ROOT hips\n{", "ROOT hips\n"), "expected '{'"),
    "unknown_channel": (GOOD.replace("Zrotation Xrotation Yrotation", "Zrotation Xrot Yrotation"), "unknown channel"),
    "bad_channel_count": (GOOD.replace("CHANNELS 3", "CHANNELS three"), "channel count"),
    "not_bvh": ("hello world\n", "HIERARCHY"),
    "bad_frames": (GOOD.replace("Frames: 2", "Frames: two"), "frame count"),
    "no_frame_time": (GOOD.replace("Frame Time: 0.04\n", ""), "Frame Time"),
    "zero_frame_time": (GOOD.replace("Frame Time: 0.04", "Frame Time: 0"), "positive"),
    "unclosed_before_motion": (GOOD.replace("}\nMOTION", "MOTION"), "before MOTION"),
    "junk_in_joint": (GOOD.replace("JOINT knee", "JIONT knee"), "expected 'JOINT'"),
    "binary": ("\x00\x01\x02\xff garbage", "HIERARCHY"),
}


@pytest.mark.parametrize("case", sorted(MALFORMED))
def test_malformed_files_give_one_line_input_errors(tmp_path, case):
    text, expected = MALFORMED[case]
    f = tmp_path / f"{case}.bvh"
    f.write_bytes(text.encode("latin-1"))
    with pytest.raises(InputError) as info:
        read_bvh(f)
    msg = str(info.value)
    assert msg.startswith(str(f) + ": ")
    assert "\n" not in msg
    assert expected in msg


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_bvh(tmp_path / "nope.bvh")
    with pytest.raises(InputError, match="folder"):
        read_bvh(tmp_path)


def test_random_corruptions_never_raise_other_exceptions(tmp_path):
    rng = np.random.default_rng(6)
    f = tmp_path / "fuzz.bvh"
    chars = list("{} \n0123456789.-eAZxyzOFFSET")
    for _ in range(300):
        b = list(GOOD)
        for _ in range(rng.integers(1, 4)):
            op = rng.integers(3)
            i = int(rng.integers(len(b)))
            if op == 0:
                del b[i]
            elif op == 1:
                b.insert(i, chars[rng.integers(len(chars))])
            else:
                b = b[:i]
        f.write_text("".join(b))
        try:
            read_bvh(f)
        except InputError as exc:
            assert "\n" not in str(exc)
