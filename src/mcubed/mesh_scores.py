"""Scoring recovered body motion on a mesh sequence whose vertices correspond
over time (the horse gallop of ``../shared/data``).

Such a sequence has no body labels to compare with, but its vertices say
where every point of the subject goes: moved by the recovered body transforms
(each vertex following the body of the frame-0 voxel nearest to it), they
should land where the mesh has them. The error is 1000 × the RMS vertex
distance over the diagonal of the first frame's bounding box (per mille of
the subject's size), against what one rigid motion of the whole mesh leaves.
Body by body (`BodyMeshError`), the same error set against what the body's
vertices leave under their own best rigid motion tells a body's pose error
from its segmentation error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BodyMeshError", "MeshReconstruction", "correspondence_bodies", "mesh_reconstruction"]


@dataclass
class BodyMeshError:
    """One recovered body's share of `MeshReconstruction.bodies`.

    Tells pose error from segmentation error body by body: ``best`` is what the
    body's vertices leave under their own best rigid motion per frame, so what
    ``recovered`` has above it is the recovered poses' fault, and ``best``
    itself the segmentation's (the vertices given to the body do not move
    rigidly together).

    Attributes
    ----------
    body : int
        Index of the body in the result.
    n_vertices : int
        Mesh vertices that follow it.
    recovered : float
        RMS distance of those vertices over all frames under the recovered
        transforms, per mille of the bounding-box diagonal.
    best : float
        The same under the best rigid motion of those vertices per frame.
    share : float
        Fraction of the whole mesh's squared error (``bodies``²) that is theirs.
    """

    body: int
    n_vertices: int
    recovered: float
    best: float
    share: float


@dataclass
class MeshReconstruction:
    """How well the recovered bodies move a mesh whose vertices correspond over time.

    Errors are 1000 × RMS vertex distance / diagonal of the first frame's bounding
    box (per mille of the subject's size).

    Attributes
    ----------
    bodies : float
        Per mille error of the vertices moved by the recovered body transforms,
        each vertex following the body of the voxel nearest to it in frame 0.
    rigid : float
        The same for the best single rigid motion of the whole mesh per frame
        (what a method without bodies could do at best).
    n_bodies : int
        Bodies the vertices were given to.
    per_body : list of BodyMeshError
        Each of those bodies' part of ``bodies``, in the order of their indices.
    """

    bodies: float
    rigid: float
    n_bodies: int
    per_body: list[BodyMeshError] = field(default_factory=list)


def mesh_reconstruction(vertices: np.ndarray, body_transforms: np.ndarray, occupied0: np.ndarray,
                        labels0: np.ndarray, grid) -> MeshReconstruction:
    """Score recovered body motion on a mesh sequence (see `MeshReconstruction`).

    Parameters
    ----------
    vertices : ndarray [T, V, 3]
        True vertex positions (world units).
    body_transforms : ndarray [T, B, 4, 4]
        World poses of the recovered bodies (``motion.npz``).
    occupied0 : ndarray [M, 3] int
        Occupied voxels of frame 0 of the voxelised mesh.
    labels0 : ndarray [M] int
        Their bodies (−1 unassigned).
    grid : Grid
        The voxel grid.
    """
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=float)
    keep = labels0 >= 0
    _, nearest = cKDTree(occupied0[keep]).query(grid.to_voxel(v[0]), k=1)
    body = labels0[keep][nearest]
    m = np.asarray(body_transforms, dtype=float)
    rel = m @ np.linalg.inv(m[0])[None]  # [T, B, 4, 4]: frame 0 -> frame t
    per_vertex = rel[:, body]  # [T, V, 4, 4]
    moved = np.einsum("tvij,vj->tvi", per_vertex[..., :3, :3], v[0]) + per_vertex[..., :3, 3]
    diag = float(np.linalg.norm(np.ptp(v[0], axis=0)))
    sq = np.sum((moved - v) ** 2, axis=-1).sum(axis=0)  # [V], over frames
    total = float(sq.sum())
    err_bodies = math.sqrt(total / (v.shape[0] * v.shape[1]))
    err_rigid = _rigid_parts_error(v, np.zeros(v.shape[1], dtype=np.intp))  # all vertices as one
    ids, best_sq = _rigid_parts_sq(v, body)
    per_body = []
    for b, b_sq in zip(ids, best_sq):
        mine = body == b
        n = int(mine.sum())
        own = float(sq[mine].sum())
        per_body.append(BodyMeshError(
            body=int(b), n_vertices=n,
            recovered=1000.0 * math.sqrt(own / (n * v.shape[0])) / diag,
            best=1000.0 * math.sqrt(b_sq / (n * v.shape[0])) / diag,
            share=own / total if total > 0 else 0.0))
    return MeshReconstruction(bodies=1000.0 * err_bodies / diag, rigid=1000.0 * err_rigid / diag,
                              n_bodies=len(ids), per_body=per_body)


def _rigid_parts_sq(v: np.ndarray, body: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """The parts of ``body`` and, for each, the squared distances (summed over
    its vertices and all frames) between its vertices and their frame-0
    positions moved by the part's best rigid motion per frame."""
    from .bodies import kabsch

    ids = np.unique(body)
    sq = []
    for b in ids:
        part = v[:, body == b]  # [T, n, 3]
        c = part.mean(axis=1)
        a, cur = part[0] - c[0], part - c[:, None]
        r = kabsch(np.einsum("tvi,vj->tij", cur, a))
        sq.append(float(np.sum((np.einsum("tij,vj->tvi", r, a) + c[:, None] - part) ** 2)))
    return ids, sq


def _rigid_parts_error(v: np.ndarray, body: np.ndarray) -> float:
    """RMS distance (world units) between the vertices and their frame-0
    positions moved by the best rigid motion of each part per frame."""
    return math.sqrt(sum(_rigid_parts_sq(v, body)[1]) / (v.shape[0] * v.shape[1]))


def correspondence_bodies(vertices: np.ndarray, body_transforms: np.ndarray | None = None,
                          occupied0: np.ndarray | None = None, labels0: np.ndarray | None = None,
                          grid=None, samples: int = 1500) -> dict:
    """What a mesh's vertex correspondence allows, against what the voxels gave.

    With corresponding vertices the paths of step 3 need no ellipsoids: the same
    rigidity integrals and statistical T_sp (`mcubed.identification`) group a
    sample of vertex paths into bodies directly, and each body's best rigid
    motion per frame (Kabsch on its true vertices) moves the mesh. Both that and
    the best rigid motion of each *recovered* body's vertices (the recovered
    segmentation with ideal poses) are reported, to tell segmentation error
    from pose error.

    Parameters
    ----------
    vertices : ndarray [T, V, 3]
    body_transforms, occupied0, labels0, grid : optional
        The recovered result, as for `mesh_reconstruction`; without them only the
        correspondence bodies are reported.
    samples : int
        Vertex paths given to identification (evenly spread over the vertices).

    Returns
    -------
    dict
        ``correspondence_bodies``, ``correspondence_error`` (‰ of the bounding-box
        diagonal), and with a result ``recovered_bodies``,
        ``recovered_segmentation_error`` (‰, ideal poses of the recovered parts)
        and ``correspondence_error_same_count`` (‰, the vertex paths grouped
        into as many bodies as were recovered).
    """
    from scipy.spatial import cKDTree

    from .identification import IdentifyParameters, identify_bodies, linkage_groups

    v = np.asarray(vertices, dtype=float)
    diag = float(np.linalg.norm(np.ptp(v[0], axis=0)))
    pick = np.unique(np.linspace(0, v.shape[1] - 1, min(samples, v.shape[1])).round().astype(np.int64))
    # Identification's thresholds are relative, but its paths are in voxels:
    # scale so the subject spans about 128 of them.
    scale = 128.0 / max(float(np.ptp(v[0], axis=0).max()), 1e-12)
    ident = identify_bodies(v[:, pick] * scale, np.ones(len(pick)), IdentifyParameters())
    _, sample_of = cKDTree(v[0, pick]).query(v[0], k=1)  # nearest sampled vertex
    body = ident.body_of_path[sample_of]
    out = {"correspondence_bodies": int(np.unique(body).size),
           "correspondence_error": 1000.0 * _rigid_parts_error(v, body) / diag}
    if body_transforms is not None:
        keep = labels0 >= 0
        _, nearest = cKDTree(occupied0[keep]).query(grid.to_voxel(v[0]), k=1)
        recovered = labels0[keep][nearest]
        k = int(np.unique(recovered).size)
        out["recovered_bodies"] = k
        out["recovered_segmentation_error"] = 1000.0 * _rigid_parts_error(v, recovered) / diag
        # As many bodies from the vertex paths: the same average linkage of the
        # integrals, cut into k groups instead of at T_sp.
        groups = linkage_groups(ident.integrals, n_groups=k)
        out["correspondence_error_same_count"] = 1000.0 * _rigid_parts_error(v, groups[sample_of]) / diag
    return out
