"""Input kinds beyond the npz contract: NRRD, NIfTI, binvox, meshes, point clouds.

Each format is written by its own library (pynrrd, nibabel, trimesh) or, for
binvox, by a minimal encoder of the published format, then read back through
`mcubed.inputs.open_input`; voxelised meshes and point clouds are checked
against the analytic volume of what they sample.
"""

from __future__ import annotations

import numpy as np
import pytest

from mcubed.cli import main
from mcubed.errors import InputError
from mcubed.inputs import VoxelOptions, input_kind, open_input, voxelize_points
from mcubed.volumes import open_volumes

nrrd = pytest.importorskip("nrrd")
nibabel = pytest.importorskip("nibabel")
trimesh = pytest.importorskip("trimesh")


def _frames(t=3, shape=(10, 12, 14)):
    occ = np.zeros((t,) + shape, np.uint8)
    occ[:, 2:5, 3:7, 4:9] = 1
    for i in range(t):
        occ[i, 6 + i % 3, 6, 6] = 1  # something that moves
    return occ


def _stack(seq):
    return np.stack([seq.frame(t) for t in range(seq.n_frames)])


def _write_binvox(path, vol, translate=(0.0, 0.0, 0.0), scale=1.0):
    """The binvox format: a text header, then (value, count) byte pairs of the
    voxels in x-z-y order (y fastest)."""
    flat = np.asarray(vol, bool).transpose(0, 2, 1).ravel().astype(np.uint8)
    runs = []
    i = 0
    while i < flat.size:
        j = i
        while j < flat.size and flat[j] == flat[i] and j - i < 255:
            j += 1
        runs += [flat[i], j - i]
        i = j
    header = (f"#binvox 1\ndim {vol.shape[0]} {vol.shape[1]} {vol.shape[2]}\n"
              f"translate {translate[0]} {translate[1]} {translate[2]}\nscale {scale}\ndata\n")
    path.write_bytes(header.encode() + bytes(runs))


# --------------------------------------------------------------------------- volume files


def test_nrrd_4d_with_a_time_axis(tmp_path):
    occ = _frames()
    nrrd.write(str(tmp_path / "a.nrrd"), occ, {
        "space": "right-anterior-superior",
        "space directions": [[np.nan] * 3, [0.5, 0, 0], [0, 0.5, 0], [0, 0, 0.5]],
        "space origin": [1.0, 2.0, 3.0]})
    assert input_kind(tmp_path / "a.nrrd") == "nrrd"
    seq = open_input(tmp_path / "a.nrrd")
    assert seq.n_frames == 3 and seq.grid.shape == occ.shape[1:]
    assert seq.grid.origin == (1.0, 2.0, 3.0) and seq.grid.voxel_size == 0.5
    assert np.array_equal(_stack(seq), occ != 0)


def test_folder_of_3d_nrrd_files_is_a_sequence(tmp_path):
    occ = _frames(4)
    for t in range(4):
        nrrd.write(str(tmp_path / f"f{t:02d}.nrrd"), occ[t], {"spacings": [0.2, 0.2, 0.2]})
    seq = open_input(tmp_path)
    assert seq.n_frames == 4 and seq.grid.voxel_size == pytest.approx(0.2)
    assert np.array_equal(_stack(seq), occ != 0)


def test_nifti_4d_flipped_axis_and_frame_rate(tmp_path):
    occ = _frames()
    affine = np.diag([-0.5, 0.5, 0.5, 1.0])
    affine[:3, 3] = [10.0, 2.0, 3.0]
    img = nibabel.Nifti1Image(np.moveaxis(occ, 0, 3), affine)
    img.header.set_xyzt_units("mm", "sec")
    img.header["pixdim"][4] = 0.04
    nibabel.save(img, str(tmp_path / "a.nii.gz"))
    seq = open_input(tmp_path / "a.nii.gz")
    # x ran backwards: flipped, and the origin moved to the other end.
    assert seq.grid.origin == pytest.approx((10.0 - 0.5 * 9, 2.0, 3.0))
    assert seq.grid.fps == pytest.approx(25.0)
    assert np.array_equal(_stack(seq), np.flip(occ, axis=1) != 0)


def test_binvox_frames(tmp_path):
    occ = _frames(2, shape=(8, 8, 8))
    for t in range(2):
        _write_binvox(tmp_path / f"f{t}.binvox", occ[t], translate=(1.0, 0.0, -1.0), scale=2.0)
    seq = open_input(tmp_path)
    assert seq.grid.voxel_size == pytest.approx(0.25)
    assert seq.grid.origin == pytest.approx((1.125, 0.125, -0.875))
    assert np.array_equal(_stack(seq), occ != 0)


@pytest.mark.parametrize("case", ["rotated", "anisotropic", "nan", "truncated_binvox", "mixed",
                                  "folder_grids_differ", "bad_binvox_header"])
def test_bad_volume_files_are_one_line_errors(tmp_path, case):
    occ = _frames()
    target = tmp_path / "in"
    target.mkdir()
    if case == "rotated":
        a = np.eye(4)
        a[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]
        nibabel.save(nibabel.Nifti1Image(occ[0], a), str(target / "a.nii"))
        path = target / "a.nii"
    elif case == "anisotropic":
        nrrd.write(str(target / "a.nrrd"), occ[0], {"spacings": [1.0, 1.0, 2.0]})
        path = target / "a.nrrd"
    elif case == "nan":
        data = occ[0].astype(np.float32)
        data[0, 0, 0] = np.nan
        nibabel.save(nibabel.Nifti1Image(data, np.eye(4)), str(target / "a.nii"))
        path = target / "a.nii"
    elif case == "truncated_binvox":
        _write_binvox(target / "a.binvox", occ[0])
        raw = (target / "a.binvox").read_bytes()
        (target / "a.binvox").write_bytes(raw[:-3])
        path = target / "a.binvox"
    elif case == "mixed":
        nrrd.write(str(target / "a.nrrd"), occ[0])
        _write_binvox(target / "b.binvox", occ[0, :8, :8, :8])
        path = target
    elif case == "folder_grids_differ":
        nrrd.write(str(target / "a.nrrd"), occ[0], {"spacings": [1.0, 1.0, 1.0]})
        nrrd.write(str(target / "b.nrrd"), occ[1], {"spacings": [2.0, 2.0, 2.0]})
        path = target
    else:
        (target / "a.binvox").write_bytes(b"#binvox 1\ndim 4 x 4\ndata\n\x00\x40")
        path = target / "a.binvox"
    with pytest.raises(InputError) as info:
        seq = open_input(path)
        for t in range(seq.n_frames):
            seq.frame(t)
    problem = {"rotated": "axis-aligned", "anisotropic": "not cubes", "nan": "NaN",
               "truncated_binvox": "binvox data", "mixed": "mixes volume formats",
               "folder_grids_differ": "differs from the first file", "bad_binvox_header": "binvox header"}
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(target)) and problem[case] in message


# --------------------------------------------------------------------------- slice images


def _write_slices(folder, occ, stacks=False, meta=None):
    """Frames as slice images: [x, y, z] -> slice z, row y, column x."""
    import json

    iio = pytest.importorskip("imageio.v3")
    folder.mkdir()
    (folder / "grid.json").write_text(json.dumps(meta or {"origin": [1.0, 2.0, 3.0], "voxel_size": 0.5,
                                                          "fps": 10}))
    for t, frame in enumerate(occ):
        planes = (np.transpose(frame, (2, 1, 0)) != 0).astype(np.uint8) * 255  # [z, y, x]
        if stacks:
            iio.imwrite(folder / f"frame{t:03d}.tif", planes)
        else:
            (folder / f"{t:04d}").mkdir()
            for k, plane in enumerate(planes):
                iio.imwrite(folder / f"{t:04d}" / f"slice{k:03d}.png", plane)
    return folder


@pytest.mark.parametrize("stacks", [False, True], ids=["png-folders", "multipage-tiff"])
def test_slice_image_folders(tmp_path, stacks):
    occ = _frames()
    path = _write_slices(tmp_path / "slices", occ, stacks)
    assert input_kind(path) == "slices"
    seq = open_input(path)
    assert seq.grid.shape == occ.shape[1:] and seq.grid.voxel_size == 0.5 and seq.grid.fps == 10
    assert seq.grid.origin == (1.0, 2.0, 3.0)
    assert np.array_equal(_stack(seq), occ != 0)


def test_colour_slices_use_their_colour_channels_not_alpha(tmp_path):
    iio = pytest.importorskip("imageio.v3")
    occ = _frames(t=2)
    path = _write_slices(tmp_path / "slices", occ)
    for f in sorted((path / "0000").iterdir()) + sorted((path / "0001").iterdir()):
        grey = iio.imread(f)
        rgba = np.zeros(grey.shape + (4,), np.uint8)
        rgba[..., 1] = grey  # green subject
        rgba[..., 3] = 255  # opaque everywhere
        iio.imwrite(f, rgba)
    assert np.array_equal(_stack(open_input(path)), occ != 0)


@pytest.mark.parametrize("case", ["slice_count", "slice_size", "corrupt", "no_voxel_size", "empty_frame_folder"])
def test_bad_slice_folders_are_one_line_errors(tmp_path, case):
    iio = pytest.importorskip("imageio.v3")
    occ = _frames()
    meta = {"origin": [0, 0, 0]} if case == "no_voxel_size" else None
    path = _write_slices(tmp_path / "slices", occ, meta=meta)
    frame = path / "0001"
    if case == "slice_count":
        sorted(frame.iterdir())[-1].unlink()
    elif case == "slice_size":
        iio.imwrite(sorted(frame.iterdir())[0], np.zeros((5, 5), np.uint8))
    elif case == "corrupt":
        f = sorted(frame.iterdir())[2]
        f.write_bytes(f.read_bytes()[:40])
    elif case == "empty_frame_folder":
        for f in frame.iterdir():
            f.unlink()
    with pytest.raises(InputError) as info:
        seq = open_input(path)
        for t in range(seq.n_frames):
            seq.frame(t)
    problem = {"slice_count": "slices, but the first frame has", "slice_size": "but the first frame's are",
               "corrupt": "not a readable image", "no_voxel_size": "missing key 'voxel_size'",
               "empty_frame_folder": "no slice images"}
    message = str(info.value)
    assert "\n" not in message and message.startswith(str(path)) and problem[case] in message


# --------------------------------------------------------------------------- meshes and points


def test_folder_of_meshes_is_voxelised_solid(tmp_path):
    for t in range(3):
        m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
        m.apply_translation([0.1 * t, 0.0, 0.0])
        m.export(tmp_path / f"f{t:03d}.{'obj' if t % 2 else 'ply'}")
    assert input_kind(tmp_path) == "mesh"
    seq = open_input(tmp_path, VoxelOptions(voxel_size=0.025))
    expected = 4.0 / 3.0 * np.pi * 0.5**3 / 0.025**3
    for t in range(3):
        assert seq.frame(t).sum() == pytest.approx(expected, rel=0.03)
    # The sphere moves by 0.1 = 4 voxels a frame.
    c = [np.argwhere(seq.frame(t)).mean(axis=0)[0] for t in range(3)]
    assert np.diff(c) == pytest.approx([4.0, 4.0], abs=0.2)


def test_mesh_sequence_npz(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    vertices = np.stack([sphere.vertices + [0.0, 0.05 * t, 0.0] for t in range(4)])
    np.savez(tmp_path / "m.npz", vertices=vertices, faces=sphere.faces, fps=30.0)
    seq = open_input(tmp_path / "m.npz", VoxelOptions(resolution=40, up=1))
    assert seq.n_frames == 4 and seq.grid.fps == 30.0 and seq.grid.up == 1
    expected = 4.0 / 3.0 * np.pi * 0.5**3 / seq.grid.voxel_size**3
    assert seq.frame(0).sum() == pytest.approx(expected, rel=0.03)


def test_point_clouds_are_filled(tmp_path):
    rng = np.random.default_rng(0)
    clouds = []
    for t in range(2):
        u = rng.normal(size=(6000, 3))
        clouds.append(0.5 * u / np.linalg.norm(u, axis=1, keepdims=True) + [0.1 * t, 0.0, 0.0])
    np.savez(tmp_path / "p.npz", points=np.concatenate(clouds), point_offsets=np.array([0, 6000, 12000]))
    assert input_kind(tmp_path / "p.npz") == "points"
    seq = open_input(tmp_path / "p.npz", VoxelOptions(voxel_size=0.025))
    expected = 4.0 / 3.0 * np.pi * 0.5**3 / 0.025**3
    assert seq.frame(1).sum() == pytest.approx(expected, rel=0.1)  # solid, not a shell
    folder = tmp_path / "xyz"
    folder.mkdir()
    for t, c in enumerate(clouds):
        np.savetxt(folder / f"{t}.xyz", c)
    again = open_input(folder, VoxelOptions(voxel_size=0.025))
    assert np.array_equal(again.frame(1), seq.frame(1))


def test_voxelize_points_without_gaps_to_bridge():
    from mcubed.volumes import make_grid

    grid = make_grid((8, 8, 8), (0.0, 0.0, 0.0), 1.0)
    vol = voxelize_points(np.array([[1.0, 1.0, 1.0], [6.2, 5.9, 3.0]]), grid, 0)
    assert vol.sum() == 2 and vol[1, 1, 1] and vol[6, 6, 3]


@pytest.mark.parametrize("case", ["no_faces", "bad_index", "offsets", "single_mesh", "unknown"])
def test_bad_shapes_are_one_line_errors(tmp_path, case):
    if case == "no_faces":
        np.savez(tmp_path / "m.npz", vertices=np.zeros((2, 4, 3)))
        path = tmp_path / "m.npz"
    elif case == "bad_index":
        np.savez(tmp_path / "m.npz", vertices=np.zeros((2, 4, 3)), faces=np.array([[0, 1, 9]]))
        path = tmp_path / "m.npz"
    elif case == "offsets":
        np.savez(tmp_path / "p.npz", points=np.zeros((10, 3)), point_offsets=np.array([0, 12]))
        path = tmp_path / "p.npz"
    elif case == "single_mesh":
        trimesh.creation.box().export(tmp_path / "a.obj")
        path = tmp_path / "a.obj"
    else:
        (tmp_path / "a.txt").write_text("hello")
        path = tmp_path / "a.txt"
    with pytest.raises(InputError) as info:
        open_input(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


# --------------------------------------------------------------------------- command line


def test_convert_writes_the_contract(tmp_path, capsys):
    occ = _frames()
    nrrd.write(str(tmp_path / "a.nrrd"), np.moveaxis(occ, 0, 3), {"spacings": [0.5, 0.5, 0.5, np.nan]})
    assert main(["convert", str(tmp_path / "a.nrrd"), "-o", str(tmp_path / "v.npz"), "--fps", "20"]) == 0
    assert "(nrrd)" in capsys.readouterr().out
    seq = open_volumes(tmp_path / "v.npz")
    assert seq.grid.voxel_size == 0.5 and seq.grid.fps == 20.0
    assert np.array_equal(_stack(seq), occ != 0)
    assert main(["convert", str(tmp_path / "a.nrrd"), "-o", str(tmp_path / "v.txt")]) == 2
    assert main(["convert", str(tmp_path / "missing.nii"), "-o", str(tmp_path / "w.npz")]) == 2
    assert not (tmp_path / "w.npz").exists()


def test_run_takes_a_nifti_sequence(tmp_path):
    from mcubed.synth.render import render_sequence
    from mcubed.synth.subjects import robot_arm

    occ, grid, _ = render_sequence(robot_arm(n_frames=16), resolution=48)
    affine = np.diag([grid.voxel_size] * 3 + [1.0])
    affine[:3, 3] = grid.origin
    nibabel.save(nibabel.Nifti1Image(np.moveaxis(occ.astype(np.uint8), 0, 3), affine),
                 str(tmp_path / "arm.nii.gz"))
    assert main(["run", str(tmp_path / "arm.nii.gz"), "--out", str(tmp_path / "out"), "-q"]) == 0
    assert {p.name for p in (tmp_path / "out").iterdir()} == {"motion.npz", "ellipsoids.npz", "skeleton.bvh",
                                                           "subject.glb", "run.json", "report"}


def test_fuzzed_inputs_give_clean_errors():
    """A fixed-seed round of the loaders' fuzzer (benchmarks/fuzz_inputs.py runs
    longer ones): damaged files of every kind are read or refused in one line."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "fuzz_inputs", Path(__file__).resolve().parents[1] / "benchmarks" / "fuzz_inputs.py")
    fuzz_inputs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fuzz_inputs)
    counts = fuzz_inputs.fuzz(cases=160, seed=7, timeout=20.0)
    outcomes = {o for (_, o) in counts}
    assert sum(counts.values()) == 160
    assert outcomes <= {"accepted", "clean error"}, counts
    assert sum(n for (_, o), n in counts.items() if o == "clean error") > 100


def test_sparse_point_clouds_need_no_memory_for_a_wide_closing(tmp_path):
    # Eight corners of a box as a point cloud (a PLY frame that lost its faces):
    # the gaps to bridge span the whole grid. A ball-shaped morphology structure
    # that wide ran out of memory (found by fuzz_inputs.py, seed 1).
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    folder = tmp_path / "clouds"
    folder.mkdir()
    for t in range(2):
        trimesh.PointCloud(corners + [0.2 * t, 0.0, 0.0]).export(folder / f"{t}.ply")
    seq = open_input(folder, VoxelOptions(resolution=16))
    assert input_kind(folder) == "points"
    for t in range(2):
        frame = seq.frame(t)
        assert frame.shape == seq.grid.shape and frame.sum() >= 8
