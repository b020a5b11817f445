"""subject.glb (mcubed.gltf): mesh, skin weights, document structure, and the
skinned mesh following the bodies' motion when the file is read back."""

from __future__ import annotations

import numpy as np
import pygltflib
import pytest
from scipy.spatial.transform import Rotation

from mcubed.bvh import bvh_axes
from mcubed.gltf import (
    MAX_INFLUENCES,
    gltf_document,
    reference_skin,
    skin_weights,
    subject_mesh,
    write_glb,
)

VOXEL = 0.02
ORIGIN = np.array([1.0, -2.0, 0.5])
FPS = 20.0


def _two_bars():
    """Z up: a vertical bar (body 0) with a horizontal bar (body 1) on its top
    that hinges about the y axis at their contact."""
    occ = np.zeros((30, 12, 34), bool)
    labels = np.full(occ.shape, -1)
    occ[4:10, 3:9, 2:24] = True
    labels[4:10, 3:9, 2:24] = 0
    occ[4:28, 3:9, 24:30] = True
    labels[4:28, 3:9, 24:30] = 1
    joint = ORIGIN + VOXEL * np.array([7.0, 6.0, 24.0])
    return occ, labels[occ], joint


def _motion(joint, n_frames=9):
    """Body 0 translates along x; body 1 also turns about y at the joint."""
    t = np.arange(n_frames)
    rot = np.repeat(np.eye(3)[None, None], n_frames, axis=0).repeat(2, axis=1)
    rot[:, 1] = Rotation.from_euler("y", -np.linspace(0, 60, n_frames)[:, None], degrees=True).as_matrix()
    shift = np.stack([0.01 * t, np.zeros(n_frames), np.zeros(n_frames)], axis=1)
    root0 = ORIGIN + VOXEL * np.array([7.0, 6.0, 13.0])
    positions = np.stack([root0 + shift, joint + shift], axis=1)
    return positions, rot, shift


@pytest.fixture(scope="module")
def bars():
    occ, labels, joint = _two_bars()
    mesh = subject_mesh(occ, ORIGIN, VOXEL)
    skinned = reference_skin(mesh, occ, labels, ORIGIN, VOXEL)
    return occ, labels, joint, mesh, skinned


def test_mesh_is_the_closed_outward_surface_of_the_voxels(bars):
    occ, _, _, mesh, _ = bars
    assert mesh.is_watertight
    assert mesh.volume > 0  # wound outwards
    voxel_volume = occ.sum() * VOXEL**3
    assert mesh.volume == pytest.approx(voxel_volume, rel=0.15)
    lo = ORIGIN + VOXEL * np.argwhere(occ).min(axis=0)
    hi = ORIGIN + VOXEL * np.argwhere(occ).max(axis=0)
    assert np.all(mesh.bounds[0] >= lo - VOXEL) and np.all(mesh.bounds[1] <= hi + VOXEL)


def test_mesh_is_decimated_to_the_budget():
    occ = np.zeros((40, 40, 40), bool)
    x, y, z = np.indices(occ.shape)
    occ[(x - 20) ** 2 + (y - 20) ** 2 + (z - 20) ** 2 < 17**2] = True
    full = subject_mesh(occ, ORIGIN, VOXEL, max_faces=10**9)
    small = subject_mesh(occ, ORIGIN, VOXEL, max_faces=2000)
    assert len(full.faces) > 2000 >= len(small.faces) > 1000
    assert small.volume == pytest.approx(full.volume, rel=0.05)
    with pytest.raises(ValueError):
        subject_mesh(np.zeros((3, 3, 3), bool), ORIGIN, VOXEL)


def test_skin_weights_sum_to_one_and_blend_across_the_joint(bars):
    occ, labels, joint, mesh, skinned = bars
    w, j = skinned.weights, skinned.joints
    assert w.dtype == np.float32 and w.shape == (len(mesh.vertices), MAX_INFLUENCES)
    assert np.all(w >= 0) and np.all(w.sum(axis=1, dtype=np.float32) == np.float32(1.0))
    assert np.all(j[w == 0] == 0) and j.max() <= 1
    # Weight of body 1 per vertex; far from the joint a vertex is all one body.
    w1 = np.where(j == 1, w, 0).sum(axis=1)
    height = (mesh.vertices[:, 2] - joint[2]) / VOXEL
    on_stem = mesh.vertices[:, 0] < ORIGIN[0] + VOXEL * 9.5  # above the vertical bar
    beyond = mesh.vertices[:, 0] > ORIGIN[0] + VOXEL * 13  # along the horizontal bar
    assert np.all(w1[height < -4] < 1e-3) and np.all(w1[(height > 4) | beyond] > 0.999)
    # Smooth: across the joint the weight passes through intermediate values.
    band = on_stem & (np.abs(height) < 1.5)
    assert np.any((w1[band] > 0.2) & (w1[band] < 0.8))


def test_skin_weights_ignore_unlabelled_voxels_and_need_some():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]])
    j, w = skin_weights(np.array([[0.1, 0, 0]]), pts, np.array([-1, 2, 2]), 1.0, k=3)
    assert j[0, 0] == 2 and w[0, 0] == 1.0
    with pytest.raises(ValueError):
        skin_weights(pts, pts, np.full(3, -1), 1.0)


def _read(path):
    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()

    def array(index):
        acc = gltf.accessors[index]
        view = gltf.bufferViews[acc.bufferView]
        dtype = {5126: np.float32, 5121: np.uint8, 5123: np.uint16, 5125: np.uint32}[acc.componentType]
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
        start = view.byteOffset + (acc.byteOffset or 0)
        data = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
        return data.reshape(acc.count, width) if width > 1 else data

    return gltf, array


def test_document_structure_and_skinning_follow_the_motion(bars, tmp_path):
    occ, labels, joint, mesh, skinned = bars
    positions, rotations, shift = _motion(joint)
    up = 2
    doc = gltf_document(skinned, ["root", "spine1"], np.array([-1, 0]), positions, rotations, FPS,
                        bvh_axes(up))
    write_glb(tmp_path / "subject.glb", doc)
    gltf, array = _read(tmp_path / "subject.glb")
    prim = gltf.meshes[0].primitives[0]
    n_vertices = len(mesh.vertices)
    for name in ("POSITION", "NORMAL", "JOINTS_0", "WEIGHTS_0"):
        assert gltf.accessors[getattr(prim.attributes, name)].count == n_vertices
    assert gltf.accessors[prim.indices].count == 3 * len(mesh.faces)
    skin = gltf.skins[0]
    assert [gltf.nodes[k].name for k in skin.joints] == ["root", "spine1"]
    assert gltf.nodes[skin.joints[0]].children == [skin.joints[1]]
    assert len(gltf.animations) == 1
    anim = gltf.animations[0]
    times = array(anim.samplers[0].input)
    np.testing.assert_allclose(times, np.arange(len(positions)) / FPS, rtol=1e-6)
    assert gltf.accessors[anim.samplers[0].input].max == [pytest.approx((len(positions) - 1) / FPS)]

    # Linear blend skinning of the file's own data at the last frame, in world axes.
    a = bvh_axes(up)
    verts = array(prim.attributes.POSITION).astype(float)
    joints = array(prim.attributes.JOINTS_0).astype(int)
    weights = array(prim.attributes.WEIGHTS_0).astype(float)
    ibm = array(skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)
    t = len(positions) - 1
    local = {}
    for ch in anim.channels:
        local.setdefault(ch.target.node, {})[ch.target.path] = array(anim.samplers[ch.sampler].output)[t]
    world = []
    for k, node in enumerate(skin.joints):
        m = np.eye(4)
        m[:3, 3] = local[node].get("translation", gltf.nodes[node].translation)
        m[:3, :3] = Rotation.from_quat(local[node]["rotation"]).as_matrix()
        world.append(m if k == 0 else world[0] @ m)
    skin_m = np.einsum("vk,vkij->vij", weights, np.stack(world)[joints] @ ibm[joints])
    moved = np.einsum("vij,vj->vi", skin_m[:, :3, :3], verts) + skin_m[:, :3, 3]
    moved = moved @ a  # back to world axes
    original = skinned.vertices
    w1 = np.where(skinned.joints == 1, skinned.weights, 0).sum(axis=1)
    for body, mask in ((0, w1 < 1e-3), (1, w1 > 0.999)):
        pivot = positions[0, body]
        expected = (original[mask] - pivot) @ rotations[t, body].T + positions[t, body]
        np.testing.assert_allclose(moved[mask], expected, atol=1e-4)
    assert np.abs(moved[w1 > 0.999] - original[w1 > 0.999]).max() > 5 * VOXEL  # it really moved


def test_bones_that_change_length_get_translation_channels(bars):
    """The paper's per-frame joints move within their bodies: every joint then
    carries its offset per frame, so the file still poses it where it is."""
    _, _, joint, _, skinned = bars
    positions, rotations, _ = _motion(joint)
    positions[:, 1] += np.linspace(0, 3 * VOXEL, len(positions))[:, None] * np.array([0, 0, 1.0])
    doc = gltf_document(skinned, ["root", "spine1"], np.array([-1, 0]), positions, rotations, FPS,
                        bvh_axes(2), rigid=False)
    paths = sorted((c.target.node, c.target.path) for c in doc.animations[0].channels)
    assert paths == [(1, "rotation"), (1, "translation"), (2, "rotation"), (2, "translation")]
    rigid = gltf_document(skinned, ["root", "spine1"], np.array([-1, 0]), positions, rotations, FPS, bvh_axes(2))
    assert len(rigid.animations[0].channels) == 3
