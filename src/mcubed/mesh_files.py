"""Voxel volumes from animated triangle meshes (e.g. the horse gallop sequence)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .volumes import DEFAULT_FPS, DEFAULT_UP, Grid
from .voxelize import fit_grid, mesh_topology, voxelize_mesh

__all__ = ["MeshSequence", "load_mesh_sequence", "mesh_sequence_volumes"]


@dataclass
class MeshSequence:
    """An animated mesh: fixed connectivity, per-frame vertex positions.

    Attributes
    ----------
    vertices : ndarray [T, V, 3]
    faces : ndarray [F, 3] int
    fps : float
    """

    vertices: np.ndarray
    faces: np.ndarray
    fps: float


def load_mesh_sequence(path: str | Path, fps: float | None = None) -> MeshSequence:
    """Read an ``.npz`` with ``vertices`` [T, V, 3], ``faces`` [F, 3] and optional ``fps``.

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such mesh-sequence file")
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
            for key in ("vertices", "faces"):
                if key not in keys:
                    raise InputError(path, f"missing key '{key}' in mesh sequence")
            vertices = np.asarray(f["vertices"], dtype=np.float64)
            faces = np.asarray(f["faces"])
            file_fps = float(f["fps"]) if "fps" in keys else None
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, f"not a readable mesh-sequence .npz ({type(exc).__name__})") from None
    if vertices.ndim != 3 or vertices.shape[2] != 3 or vertices.shape[0] < 1:
        raise InputError(path, f"vertices must be [T, V, 3], got shape {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "ui":
        raise InputError(path, f"faces must be integer [F, 3], got {faces.dtype} {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[1]):
        raise InputError(path, "face indices out of range")
    if not np.all(np.isfinite(vertices)):
        raise InputError(path, "vertices must be finite")
    rate = fps if fps is not None else (file_fps if file_fps is not None else DEFAULT_FPS)
    if not rate > 0:
        raise InputError(path, f"fps must be positive, got {rate}")
    return MeshSequence(vertices=vertices, faces=faces.astype(np.int64), fps=float(rate))


def mesh_sequence_volumes(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int = 128,
    margin: float = 0.08,
    fps: float = DEFAULT_FPS,
    up: int = DEFAULT_UP,
) -> tuple[np.ndarray, Grid]:
    """Voxelise every frame of an animated mesh on one grid.

    Parameters
    ----------
    vertices : ndarray [T, V, 3]
    faces : ndarray [F, 3] int
    resolution : int
        Voxels along each axis of the cubic grid fitted to all frames.
    margin : float
        Free space on every side, as a fraction of the largest extent.
    fps, up : float, int
        Recorded on the grid.

    Returns
    -------
    occupancy : ndarray [T, X, Y, Z] bool
    grid : Grid
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 3 or v.shape[2] != 3:
        raise ValueError(f"vertices must be [T, V, 3], got {v.shape}")
    grid = fit_grid(v.min(axis=(0, 1)), v.max(axis=(0, 1)), resolution, margin=margin, fps=fps, up=up)
    # Connectivity is shared by all frames: decide the ray axes and rule once.
    watertight, oriented = mesh_topology(f)
    axes = (0,) if watertight else (0, 1, 2)
    rule = "winding" if oriented else "parity"
    occupancy = np.empty((v.shape[0],) + grid.shape, dtype=bool)
    for t in range(v.shape[0]):
        occupancy[t] = voxelize_mesh(v[t], f, grid, axes=axes, rule=rule)
    return occupancy, grid
