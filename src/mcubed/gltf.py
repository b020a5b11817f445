"""``subject.glb``: the subject as a skinned, animated glTF 2.0 mesh.

* **Mesh** — marching cubes (`skimage.measure.marching_cubes`) of the reference
  frame's occupancy, Taubin-smoothed (`trimesh.smoothing.filter_taubin`, which
  does not shrink the surface the way plain Laplacian smoothing does) and
  decimated by quadric error (`trimesh.Trimesh.simplify_quadric_decimation`,
  which calls the ``fast-simplification`` library) to at most ``max_faces``
  triangles.
* **Skin** — one glTF joint node per body, in the skeleton's hierarchy, placed at
  the body's joint in the reference frame (the bind pose; rotations identity).
  Each vertex is weighted to the bodies of the labelled voxels near it: its
  ``k`` nearest labelled voxels, each weighing ``exp(-(d / σ)²)`` with σ a
  multiple of the voxel size, summed per body, the four largest kept and
  normalised. The weights blend over a couple of voxels across a joint instead
  of jumping.
* **Animation** — one, "motion": the root joint's translation and every joint's
  rotation (unit quaternions, same hemisphere frame to frame, so linear
  interpolation does not flip) at ``t / fps`` seconds; with the paper's
  per-frame joints (bones that change length) every joint also gets a
  translation channel.

Axes are glTF's (Y up, the same map as the BVH's, `mcubed.bvh.bvh_axes`) and
lengths are in world units.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .output import atomic_file

__all__ = ["SkinnedMesh", "gltf_document", "skin_weights", "subject_mesh", "write_glb"]

#: Triangle budget: enough for the shape of a body at a few voxels per limb
#: width, small enough for a browser (about 1 MB of glb).
MAX_FACES = 20_000
#: Skin falloff σ and neighbourhood, in voxels and voxel counts.
SKIN_SIGMA_VOXELS = 1.5
SKIN_NEIGHBOURS = 16
#: Influences per vertex (glTF's JOINTS_0 / WEIGHTS_0 hold four).
MAX_INFLUENCES = 4

_FLOAT, _UBYTE, _USHORT, _UINT = 5126, 5121, 5123, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963


@dataclass
class SkinnedMesh:
    """A triangle mesh with skin weights.

    Attributes
    ----------
    vertices : ndarray [V, 3] float
        World positions in the reference frame.
    faces : ndarray [F, 3] int
    normals : ndarray [V, 3] float
        Unit vertex normals.
    joints : ndarray [V, 4] int
        Body (= joint node) indices of each vertex's influences (0 for unused slots).
    weights : ndarray [V, 4] float
        Their weights, non-negative, summing to 1.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    joints: np.ndarray
    weights: np.ndarray


def subject_mesh(occupancy: np.ndarray, origin, voxel_size: float, max_faces: int = MAX_FACES):
    """The smoothed, decimated surface of one occupancy volume.

    Parameters
    ----------
    occupancy : ndarray [X, Y, Z] bool
    origin : array_like [3]
        World position of the centre of voxel (0, 0, 0).
    voxel_size : float
    max_faces : int
        Triangle budget of the decimation.

    Returns
    -------
    trimesh.Trimesh
        In world units, outward-facing, watertight where the voxels are.
    """
    import trimesh
    from skimage.measure import marching_cubes

    occ = np.asarray(occupancy, dtype=bool)
    idx = np.argwhere(occ)
    if len(idx) == 0:
        raise ValueError("the occupancy is empty")
    lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
    # One empty voxel of padding on every side closes the surface at the crop.
    crop = np.pad(occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1).astype(np.float32)
    verts, faces, _, _ = marching_cubes(crop, level=0.5, allow_degenerate=False)
    verts = np.asarray(origin, dtype=float) + voxel_size * (verts + lo - 1)
    mesh = trimesh.Trimesh(verts, faces, process=True)
    # Normals out of the subject: a closed surface wound outwards has positive volume.
    if mesh.volume < 0:
        mesh.invert()
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.53, iterations=10)
    if len(mesh.faces) > max_faces:
        mesh = mesh.simplify_quadric_decimation(face_count=int(max_faces))
    mesh.remove_unreferenced_vertices()
    return mesh


def skin_weights(vertices: np.ndarray, voxel_points: np.ndarray, voxel_labels: np.ndarray,
                 voxel_size: float, k: int = SKIN_NEIGHBOURS,
                 sigma_voxels: float = SKIN_SIGMA_VOXELS) -> tuple[np.ndarray, np.ndarray]:
    """Skin weights of vertices from the bodies of the labelled voxels near them.

    Parameters
    ----------
    vertices : ndarray [V, 3]
    voxel_points : ndarray [N, 3]
        World centres of the reference frame's occupied voxels.
    voxel_labels : ndarray [N] int
        Body of each voxel, -1 for none (ignored).
    voxel_size : float
    k : int
        Labelled voxels consulted per vertex.
    sigma_voxels : float
        Falloff of a voxel's vote with its distance, in voxels.

    Returns
    -------
    joints : ndarray [V, 4] int
        Body indices, strongest first, distinct where their weight is not zero
        (0 where it is).
    weights : ndarray [V, 4] float32
        Non-negative, summing to 1 in float32 (what glTF validators check).
    """
    from scipy.spatial import cKDTree

    labels = np.asarray(voxel_labels)
    keep = labels >= 0
    if not keep.any():
        raise ValueError("no labelled voxel to skin the mesh to")
    pts, labels = np.asarray(voxel_points, dtype=float)[keep], labels[keep].astype(np.int64)
    n_bodies = int(labels.max()) + 1
    k = int(min(k, len(pts)))
    dist, near = cKDTree(pts).query(vertices, k=k)
    dist, near = dist.reshape(len(vertices), k), near.reshape(len(vertices), k)
    # Distances relative to the nearest voxel, so a vertex half a voxel off the
    # surface weighs its neighbours as one on it does.
    rel = (dist - dist[:, :1]) / (sigma_voxels * voxel_size)
    vote = np.exp(-rel**2)
    per_body = np.zeros((len(vertices), n_bodies))
    np.add.at(per_body, (np.repeat(np.arange(len(vertices)), k), labels[near].ravel()), vote.ravel())
    m = min(MAX_INFLUENCES, n_bodies)
    # Strongest first; ties by body index, for determinism.
    order = np.argsort(-per_body, axis=1, kind="stable")[:, :m]
    w = np.take_along_axis(per_body, order, axis=1)
    w /= w.sum(axis=1, keepdims=True)
    joints = np.zeros((len(vertices), MAX_INFLUENCES), dtype=np.int64)
    weights = np.zeros((len(vertices), MAX_INFLUENCES), dtype=np.float32)
    joints[:, :m] = order
    weights[:, :m] = w.astype(np.float32)
    weights[weights < 1e-4] = 0.0  # below what a float32 sum can tell
    weights /= weights.sum(axis=1, keepdims=True, dtype=np.float32)
    # Put float32 rounding on the strongest weight, so each row sums to 1 exactly.
    weights[:, 0] = np.float32(1.0) - weights[:, 1:].sum(axis=1, dtype=np.float32)
    # An unused slot points at joint 0 (what glTF validators expect of zero weights).
    joints[weights == 0] = 0
    return joints, weights


def reference_skin(mesh, occupancy: np.ndarray, labels: np.ndarray, origin, voxel_size: float) -> SkinnedMesh:
    """`SkinnedMesh` of ``mesh`` skinned to the labels of ``occupancy``'s voxels
    (``labels`` in `numpy.flatnonzero` order)."""
    points = np.asarray(origin, dtype=float) + voxel_size * np.argwhere(occupancy)
    joints, weights = skin_weights(np.asarray(mesh.vertices), points, labels, voxel_size)
    normals = np.array(mesh.vertex_normals, dtype=float)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return SkinnedMesh(np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces), normals, joints, weights)


def _quaternions(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) [T, 4] of rotations [T, 3, 3], each in the
    hemisphere of the previous frame's."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(r).as_quat()
    flip = np.ones(len(q))
    if len(q) > 1:
        same = np.sign(np.einsum("ti,ti->t", q[1:], q[:-1]))
        same[same == 0] = 1.0
        flip[1:] = np.cumprod(same)
    return q * flip[:, None]


class _Blob:
    """The binary chunk of a glb and its accessors."""

    def __init__(self, gltf):
        self.gltf = gltf
        self.data = bytearray()

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None,
            bounds: bool = False) -> int:
        import pygltflib

        arr = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        view = pygltflib.BufferView(buffer=0, byteOffset=len(self.data), byteLength=arr.nbytes, target=target)
        self.data.extend(arr.tobytes())
        self.gltf.bufferViews.append(view)
        acc = pygltflib.Accessor(bufferView=len(self.gltf.bufferViews) - 1, componentType=component,
                                 count=int(arr.shape[0]), type=kind)
        if bounds:
            flat = arr.reshape(arr.shape[0], -1)
            acc.min = [float(v) for v in flat.min(axis=0)]
            acc.max = [float(v) for v in flat.max(axis=0)]
        self.gltf.accessors.append(acc)
        return len(self.gltf.accessors) - 1


def gltf_document(skinned: SkinnedMesh, names: list[str], parents: np.ndarray, positions: np.ndarray,
                  rotations: np.ndarray, fps: float, axes: np.ndarray, rigid: bool = True):
    """A glTF 2.0 document (`pygltflib.GLTF2`, binary blob set) of a skinned subject.

    Parameters
    ----------
    skinned : SkinnedMesh
        In world coordinates of the reference frame (frame 0).
    names : list of str [J]
    parents : ndarray [J]
        Parents before children, -1 for the root (joint 0).
    positions : ndarray [T, J, 3]
        World joint positions per frame; frame 0 is the bind pose.
    rotations : ndarray [T, J, 3, 3]
        World rotation of each joint's body from frame 0.
    fps : float
    axes : ndarray [3, 3]
        World → file axes (`mcubed.bvh.bvh_axes`).
    rigid : bool
        Bones keep their length (motion-derived joints); otherwise every joint
        gets a translation channel.
    """
    import pygltflib

    a = np.asarray(axes, dtype=float)
    pos = np.asarray(positions, dtype=float) @ a.T
    rots = a @ np.asarray(rotations, dtype=float) @ a.T
    parents = np.asarray(parents)
    t_count, n = pos.shape[:2]
    rest = pos[0]

    gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="mcubed"))
    gltf.scene = 0
    gltf.buffers = [pygltflib.Buffer()]
    blob = _Blob(gltf)

    verts = (skinned.vertices @ a.T).astype(np.float32)
    normals = (skinned.normals @ a.T).astype(np.float32)
    index_type = _USHORT if len(verts) < 65535 else _UINT
    faces = skinned.faces.astype(np.uint16 if index_type == _USHORT else np.uint32).reshape(-1)
    joint_type = _UBYTE if n <= 256 else _USHORT
    joints = skinned.joints.astype(np.uint8 if joint_type == _UBYTE else np.uint16)
    attributes = pygltflib.Attributes(
        POSITION=blob.add(verts, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True),
        NORMAL=blob.add(normals, _FLOAT, "VEC3", _ARRAY_BUFFER),
        JOINTS_0=blob.add(joints, joint_type, "VEC4", _ARRAY_BUFFER),
        WEIGHTS_0=blob.add(skinned.weights.astype(np.float32), _FLOAT, "VEC4", _ARRAY_BUFFER),
    )
    indices = blob.add(faces, index_type, "SCALAR", _ELEMENT_ARRAY_BUFFER)
    gltf.materials = [pygltflib.Material(
        name="subject", doubleSided=False,
        pbrMetallicRoughness=pygltflib.PbrMetallicRoughness(baseColorFactor=[0.8, 0.75, 0.7, 1.0],
                                                             metallicFactor=0.0, roughnessFactor=0.8))]
    gltf.meshes = [pygltflib.Mesh(name="subject", primitives=[
        pygltflib.Primitive(attributes=attributes, indices=indices, material=0)])]

    # Nodes: 0 the skinned mesh (untransformed, at the scene root, as glTF asks),
    # 1 + j the joint of body j.
    local = np.zeros_like(rest)
    local[0] = rest[0]
    local[1:] = rest[1:] - rest[parents[1:]]
    nodes = [pygltflib.Node(name="subject", mesh=0, skin=0)]
    for j in range(n):
        kids = [1 + int(c) for c in np.flatnonzero(parents == j)]
        nodes.append(pygltflib.Node(name=str(names[j]), translation=[float(v) for v in local[j]],
                                    children=kids or []))
    gltf.nodes = nodes
    roots = [1 + int(j) for j in np.flatnonzero(parents < 0)]
    gltf.scenes = [pygltflib.Scene(name="subject", nodes=[0, *roots])]
    inverse_bind = np.repeat(np.eye(4, dtype=np.float32)[None], n, axis=0)
    inverse_bind[:, :3, 3] = -rest
    # glTF matrices are column-major: the transpose in row-major memory.
    ibm = blob.add(np.ascontiguousarray(np.swapaxes(inverse_bind, 1, 2)), _FLOAT, "MAT4")
    gltf.skins = [pygltflib.Skin(name="skeleton", joints=[1 + j for j in range(n)], skeleton=roots[0],
                                 inverseBindMatrices=ibm)]

    times = blob.add((np.arange(t_count) / float(fps)).astype(np.float32), _FLOAT, "SCALAR", bounds=True)
    samplers, channels = [], []

    def channel(node: int, path: str, values: np.ndarray, kind: str) -> None:
        samplers.append(pygltflib.AnimationSampler(input=times, interpolation="LINEAR",
                                                   output=blob.add(values.astype(np.float32), _FLOAT, kind)))
        channels.append(pygltflib.AnimationChannel(sampler=len(samplers) - 1,
                                                   target=pygltflib.AnimationChannelTarget(node=node, path=path)))

    channel(1, "translation", pos[:, 0], "VEC3")
    for j in range(n):
        p = parents[j]
        loc = rots[:, j] if p < 0 else np.swapaxes(rots[:, p], -1, -2) @ rots[:, j]
        channel(1 + j, "rotation", _quaternions(loc), "VEC4")
        if not rigid and p >= 0:
            bone = np.einsum("tji,tj->ti", rots[:, p], pos[:, j] - pos[:, p])
            channel(1 + j, "translation", bone, "VEC3")
    gltf.animations = [pygltflib.Animation(name="motion", samplers=samplers, channels=channels)]
    gltf.buffers[0].byteLength = len(blob.data)
    gltf.set_binary_blob(bytes(blob.data))
    return gltf


def write_glb(path: str | Path, gltf) -> None:
    """Write a document with a binary blob as one ``.glb`` file, atomically."""
    with atomic_file(path) as tmp:
        gltf.save_binary(str(tmp))


def result_glb(result, occupancy0: np.ndarray, path: str | Path, max_faces: int = MAX_FACES) -> None:
    """Write ``subject.glb`` of a pipeline `Result` whose reference frame's
    occupancy (the input's frame 0) is ``occupancy0``."""
    grid = result.grid
    from .bvh import bvh_axes

    labels0 = result.voxel_labels[result.voxel_label_offsets[0]:result.voxel_label_offsets[1]]
    mesh = subject_mesh(occupancy0, grid.origin, grid.voxel_size, max_faces=max_faces)
    skinned = reference_skin(mesh, occupancy0, labels0, grid.origin, grid.voxel_size)
    doc = gltf_document(skinned, result.joint_names, result.joint_parents, result.joint_positions,
                        result.motion.rotations, grid.fps, bvh_axes(grid.up),
                        rigid=result.parameters.joints != "paper")
    write_glb(path, doc)
