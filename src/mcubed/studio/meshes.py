"""Triangle meshes of the synthetic subjects, for rendering camera images.

An articulated model gets one closed rest-pose mesh per body: marching cubes
(scikit-image) of the union of the body's primitive SDFs on a grid whose
spacing is a fraction of the body's thinnest primitive. Posing moves each
vertex by its body's rigid transform, so every body stays exactly rigid and
each vertex carries its body id. A mesh sequence (e.g. the horse gallop) is
used as given, frame by frame.

Every mesh also carries *material coordinates*: the rest-pose (or first-frame)
position of each vertex, which move with the surface and drive a procedural
texture, so a surface point has the same colour in every view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage.measure import marching_cubes

from ..synth.model import ArticulatedModel, Primitive

__all__ = ["SubjectMesh", "model_mesh", "pose_mesh", "vertex_normals"]

#: Grid spacing of a body's marching cubes, as a fraction of its thinnest primitive.
_SPACING_FRACTION = 0.25
#: At most this many SDF samples per body (the spacing grows for large bodies).
_MAX_SAMPLES = 96**3


@dataclass
class SubjectMesh:
    """A rest-pose triangle mesh of a subject.

    Attributes
    ----------
    vertices : ndarray [V, 3]
        Rest-pose world coordinates (also the material coordinates).
    faces : ndarray [F, 3] int64
    normals : ndarray [V, 3]
        Outward unit normals in the rest pose.
    body : ndarray [V] int64
        Body of each vertex (-1 for a mesh without bodies).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    body: np.ndarray


def _thickness(p: Primitive) -> float:
    return min(p.radius, p.radius1) if p.kind == "capsule" else float(np.min(p.radii))


def _body_sdf(prims: list[Primitive], pts: np.ndarray) -> np.ndarray:
    d = np.full(len(pts), np.inf)
    for p in prims:
        d = np.minimum(d, p.signed_distance(pts[:, 0], pts[:, 1], pts[:, 2]))
    return d


def model_mesh(model: ArticulatedModel, spacing_fraction: float = _SPACING_FRACTION) -> SubjectMesh:
    """Closed rest-pose meshes of every body of a model, concatenated.

    Parameters
    ----------
    model : ArticulatedModel
    spacing_fraction : float
        Marching-cubes spacing per body as a fraction of the thickness (smallest
        radius) of its thinnest primitive.

    Returns
    -------
    SubjectMesh
    """
    verts, faces, normals, bodies = [], [], [], []
    n_v = 0
    for b in range(model.n_bodies):
        prims = [p for p in model.primitives if p.body == b]
        if not prims:
            continue
        lo = np.min([p.bounds()[0] for p in prims], axis=0)
        hi = np.max([p.bounds()[1] for p in prims], axis=0)
        h = spacing_fraction * min(_thickness(p) for p in prims)
        h = max(h, float(np.prod(hi - lo) / _MAX_SAMPLES) ** (1.0 / 3.0))
        # Two samples of free space on every side keep the surface closed.
        origin = lo - 2.0 * h
        shape = np.ceil((hi - lo) / h).astype(int) + 5
        axes = [origin[i] + h * np.arange(shape[i]) for i in range(3)]
        d = np.full(tuple(shape), np.inf)
        for p in prims:
            d = np.minimum(d, p.signed_distance(axes[0][:, None, None], axes[1][None, :, None],
                                                axes[2][None, None, :]))
        v, f, _, _ = marching_cubes(d, level=0.0, spacing=(h, h, h))
        v = v + origin
        # Outward normals from the SDF's gradient (central differences at h / 4).
        eps = 0.25 * h
        grad = np.stack([_body_sdf(prims, v + eps * e) - _body_sdf(prims, v - eps * e)
                         for e in np.eye(3)], axis=1)
        n = grad / np.maximum(np.linalg.norm(grad, axis=1, keepdims=True), 1e-12)
        verts.append(v)
        faces.append(f.astype(np.int64) + n_v)
        normals.append(n)
        bodies.append(np.full(len(v), b, dtype=np.int64))
        n_v += len(v)
    return SubjectMesh(np.concatenate(verts), np.concatenate(faces), np.concatenate(normals),
                       np.concatenate(bodies))


def pose_mesh(mesh: SubjectMesh, transforms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World vertices and normals of a body mesh in one frame.

    Parameters
    ----------
    mesh : SubjectMesh
    transforms : ndarray [B, 4, 4]
        Body transforms of the frame (rest-pose world → frame world).

    Returns
    -------
    vertices, normals : ndarray [V, 3]
    """
    m = np.asarray(transforms, dtype=float)[mesh.body]
    rot = m[:, :3, :3]
    v = np.einsum("vij,vj->vi", rot, mesh.vertices) + m[:, :3, 3]
    n = np.einsum("vij,vj->vi", rot, mesh.normals)
    return v, n


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh, pointing outwards
    when the mesh's signed volume shows which way its faces turn."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = np.cross(b - a, c - a)  # length = 2 × area: area weighting for free
    if np.einsum("ij,ij->", a, np.cross(b, c)) < 0:  # faces wound inwards
        fn = -fn
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
