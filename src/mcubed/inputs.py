"""Every input kind of ``mcubed run`` and ``mcubed convert``, told apart by the path.

=================  ==========================================================
kind               what it is
=================  ==========================================================
``volumes``        the contract: an ``.npz`` with ``occupancy``, or a folder of
                   ``.npy`` frames with a ``grid.json`` (`mcubed.volumes`)
``nrrd``           ``.nrrd``/``.nhdr``, 3-D or 4-D, or a folder of them
``nifti``          ``.nii``/``.nii.gz``, 3-D or 4-D, or a folder of them
``binvox``         ``.binvox`` (one frame), or a folder of them
``slices``         a folder with a ``grid.json`` and, per frame, a folder of
                   slice images or a multi-page TIFF (`mcubed.slice_files`)
``mesh``           an ``.npz`` with ``vertices`` [T, V, 3] and ``faces`` [F, 3],
                   or a folder of per-frame ``.obj .ply .off .stl .glb`` meshes
``points``         an ``.npz`` with ``points`` [N, 3] and ``point_offsets``
                   [T + 1], or a folder of per-frame point-cloud ``.ply``/``.xyz``
``studio``         a folder of calibrated camera images (a ``cameras.json`` or
                   ``calibration/`` beside ``images/``), carved into visual
                   hulls frame by frame (`mcubed.studio.hull_sequence`)
=================  ==========================================================

Meshes and point clouds are voxelised frame by frame, on demand, on one box grid
around all frames (cubic voxels of ``voxel_size``, by default the longest extent
over ``resolution``). Meshes are voxelised solid (`mcubed.voxelize`); point
clouds mark the voxels their points fall in and fill the interior they enclose,
gaps of the sampling (up to twice the points' own spacing) bridged. A ``.ply`` with faces is a mesh, without faces a point cloud.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .errors import InputError, reason
from .slice_files import is_slice_folder, open_slice_folder
from .volume_files import open_volume_file, open_volume_folder, volume_kind
from .volumes import DEFAULT_FPS, DEFAULT_UP, Grid, VolumeSequence, open_volumes

__all__ = ["INPUT_KINDS", "MESH_SUFFIXES", "POINT_SUFFIXES", "input_kind", "open_input"]

INPUT_KINDS = ("volumes", "nrrd", "nifti", "binvox", "slices", "mesh", "points", "studio")
MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl", ".glb", ".gltf")
POINT_SUFFIXES = (".ply", ".xyz")
#: Default voxels along the longest extent of a mesh or point-cloud sequence.
DEFAULT_RESOLUTION = 128
#: Free space around the swept bounds, as a fraction of the longest extent.
MARGIN = 0.05


@dataclass(frozen=True)
class VoxelOptions:
    """How meshes and point clouds become voxels.

    Attributes
    ----------
    voxel_size : float or None
        Edge of a voxel in world units (None: the longest extent / resolution).
    resolution : int
        Voxels along the longest extent when no voxel size is given.
    fps, up : optional
        Frame rate and up axis where the input records none.
    """

    voxel_size: float | None = None
    resolution: int = DEFAULT_RESOLUTION
    fps: float | None = None
    up: int | None = None


def input_kind(path: str | Path) -> str:
    """The kind of input at ``path`` (see the module notes).

    Raises
    ------
    InputError
        If the path does not exist or holds nothing mcubed reads.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir():
        from .studio.dataset import is_studio

        if is_studio(path):  # calibrated camera images: carved by mcubed.studio
            return "studio"
        if (path / "grid.json").is_file():
            return "slices" if is_slice_folder(path) else "volumes"
        files = [p for p in sorted(path.iterdir()) if p.is_file()]
        kinds = {volume_kind(p) for p in files} - {None}
        if len(kinds) == 1:
            return kinds.pop()
        if len(kinds) > 1:
            raise InputError(path, f"the folder mixes volume formats ({', '.join(sorted(kinds))})")
        shapes = [p for p in files if p.suffix.lower() in MESH_SUFFIXES + POINT_SUFFIXES]
        if not shapes:
            if any(p.suffix.lower() == ".npy" for p in files):
                return "volumes"  # open_volumes names the missing grid.json
            raise InputError(path, "no volumes, meshes or point clouds in the folder")
        return "points" if _is_point_cloud(shapes[0]) else "mesh"
    kind = volume_kind(path)
    if kind is not None:
        return kind
    suffix = path.suffix.lower()
    if suffix == ".npz":
        keys = _npz_keys(path)
        if "occupancy" in keys:
            return "volumes"
        if {"vertices", "faces"} <= keys:
            return "mesh"
        if "points" in keys:
            return "points"
        raise InputError(path, "an .npz input needs 'occupancy' (volumes), 'vertices' and 'faces' "
                               "(a mesh sequence) or 'points' and 'point_offsets' (point clouds)")
    if suffix in MESH_SUFFIXES + POINT_SUFFIXES:
        raise InputError(path, "a single mesh or point cloud is one frame: put the frames in a folder")
    if suffix == ".npy":
        return "volumes"  # open_volumes explains how to make a sequence of it
    raise InputError(path, "unknown input kind (expected an .npz, a folder of .npy frames with a "
                           "grid.json, NRRD, NIfTI or binvox volumes, meshes or point clouds)")


def open_input(path: str | Path, options: VoxelOptions | None = None,
               kind: str | None = None) -> VolumeSequence:
    """Open any input kind as a validated `VolumeSequence`.

    Parameters
    ----------
    path : str or Path
    options : VoxelOptions, optional
        For meshes and point clouds (and the frame rate / up axis of files that
        record none).
    kind : str, optional
        The kind, if the caller has already told it by `input_kind`.

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    options = options or VoxelOptions()
    path = Path(path)
    kind = kind or input_kind(path)
    if kind == "volumes":
        return open_volumes(path)
    if kind == "slices":
        return open_slice_folder(path)
    if kind in ("nrrd", "nifti", "binvox"):
        if path.is_dir():
            return open_volume_folder(path, kind, options.fps, options.up)
        return open_volume_file(path, options.fps, options.up)
    if kind == "mesh":
        return _mesh_sequence(path, options)
    if kind == "points":
        return _point_sequence(path, options)
    if kind == "studio":
        from .studio.hull_sequence import CarveOptions, studio_volumes

        return studio_volumes(path, CarveOptions(resolution=options.resolution, voxel_size=options.voxel_size))
    raise ValueError(f"unknown input kind {kind!r} (one of {', '.join(INPUT_KINDS)})")


# --------------------------------------------------------------------------- meshes


def _mesh_sequence(path: Path, options: VoxelOptions) -> VolumeSequence:
    from .mesh_files import load_mesh_sequence
    from .voxelize import mesh_topology, voxelize_mesh

    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        bounds = [_mesh_bounds(f) for f in files]
        fps = options.fps or DEFAULT_FPS

        def frame_mesh(t: int):
            return _load_mesh(files[t])
    else:
        seq = load_mesh_sequence(path, fps=options.fps)
        files = None
        bounds = [(v.min(axis=0), v.max(axis=0)) for v in seq.vertices]
        fps = seq.fps

        def frame_mesh(t: int):
            return seq.vertices[t], seq.faces

    grid = _fit_grid(bounds, options, fps, path)

    def frame(t: int) -> np.ndarray:
        vertices, faces = frame_mesh(t)
        watertight, oriented = mesh_topology(faces)
        return voxelize_mesh(vertices, faces, grid, axes=(0,) if watertight else (0, 1, 2),
                             rule="winding" if oriented else "parity")

    return VolumeSequence.from_reader(frame, len(bounds), grid, path, frame_sources=files)


def _load_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:
        raise InputError(path, f"not a readable mesh ({reason(exc)})") from None
    vertices = np.asarray(getattr(mesh, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(faces) == 0 or vertices.ndim != 2 or vertices.shape[1] != 3:
        raise InputError(path, "the mesh has no triangles")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.min() < 0 or faces.max() >= len(vertices):
        raise InputError(path, "face indices out of range")
    if not np.all(np.isfinite(vertices)):
        raise InputError(path, "mesh vertices must be finite")
    return vertices, faces


def _mesh_bounds(path: Path) -> tuple[np.ndarray, np.ndarray]:
    vertices, _ = _load_mesh(path)
    return vertices.min(axis=0), vertices.max(axis=0)


# --------------------------------------------------------------------------- point clouds


def _point_sequence(path: Path, options: VoxelOptions) -> VolumeSequence:
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in POINT_SUFFIXES)

        def frame_points(t: int) -> np.ndarray:
            return _load_points(files[t])

        n_frames = len(files)
    else:
        files = None
        clouds = _load_point_npz(path)
        n_frames = len(clouds)

        def frame_points(t: int) -> np.ndarray:
            return clouds[t]

    bounds = []
    for t in range(n_frames):
        pts = frame_points(t)
        bounds.append((pts.min(axis=0), pts.max(axis=0)))
        if t == 0:
            spacing = _spacing(pts)
    grid = _fit_grid(bounds, options, options.fps or DEFAULT_FPS, path)
    # Gaps of the sampling, in voxels, bridged by a ball of that radius.
    radius = int(np.ceil(2.0 * spacing / grid.voxel_size))

    def frame(t: int) -> np.ndarray:
        return voxelize_points(frame_points(t), grid, radius)

    return VolumeSequence.from_reader(frame, n_frames, grid, path, frame_sources=files)


def voxelize_points(points: np.ndarray, grid: Grid, radius: int) -> np.ndarray:
    """Solid occupancy of a sampled surface: the voxels holding points, with the
    interior they enclose once gaps of up to ``radius`` voxels are bridged.

    Parameters
    ----------
    points : ndarray [N, 3]
        World positions.
    grid : Grid
    radius : int
        Gap of the sampling to bridge, in voxels (0: no closing).
    """
    ijk = np.rint(grid.to_voxel(points)).astype(np.int64)
    inside = np.all((ijk >= 0) & (ijk < np.array(grid.shape)), axis=1)
    vol = np.zeros(grid.shape, bool)
    vol[tuple(ijk[inside].T)] = True
    if radius <= 0:
        return ndimage.binary_fill_holes(vol)
    # Thicken the sampled shell until it is tight, fill what it encloses, then
    # take the thickening off again (padded, so that the grid's border does not
    # stop the erosion): a closing by a ball of the radius, done with distance
    # transforms, whose cost does not grow with the radius as morphology with a
    # ball-shaped structure's does (a 55-voxel ball ran out of memory).
    pad = radius + 1
    grown = ndimage.distance_transform_edt(~np.pad(vol, pad)) <= radius
    solid = ndimage.distance_transform_edt(ndimage.binary_fill_holes(grown)) > radius
    return solid[(slice(pad, -pad),) * 3] | vol


def _spacing(points: np.ndarray) -> float:
    """Typical distance between neighbouring points (the sampling's own scale)."""
    if len(points) < 2:
        return 0.0
    sample = points[np.linspace(0, len(points) - 1, min(len(points), 2000)).astype(int)]
    d, _ = cKDTree(points).query(sample, k=2)
    return float(np.quantile(d[:, 1], 0.9))


def _load_points(path: Path) -> np.ndarray:
    if path.suffix.lower() == ".xyz":
        try:
            pts = np.loadtxt(path, ndmin=2, usecols=(0, 1, 2))
        except Exception as exc:
            raise InputError(path, f"not a readable .xyz point list ({reason(exc)})") from None
    else:
        import trimesh

        try:
            cloud = trimesh.load(str(path), process=False)
        except Exception as exc:
            raise InputError(path, f"not a readable point cloud ({reason(exc)})") from None
        pts = np.asarray(getattr(cloud, "vertices", np.zeros((0, 3))), dtype=np.float64)
    return _check_points(pts, path)


def _load_point_npz(path: Path) -> list[np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as f:
            if "point_offsets" not in f.files:
                raise InputError(path, "point clouds need 'point_offsets' [T + 1] beside 'points'")
            pts = np.asarray(f["points"], dtype=np.float64)
            offsets = np.asarray(f["point_offsets"])
    except InputError:
        raise
    except Exception as exc:
        raise InputError(path, f"not a readable point-cloud .npz ({reason(exc)})") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(path, f"points must be [N, 3], got shape {pts.shape}")
    if (offsets.ndim != 1 or offsets.size < 2 or offsets.dtype.kind not in "ui" or offsets[0] != 0
            or offsets[-1] != len(pts) or np.any(np.diff(offsets) < 0)):
        raise InputError(path, f"point_offsets must rise from 0 to {len(pts)} ([T + 1] integers)")
    return [_check_points(pts[a:b], path, t) for t, (a, b) in enumerate(zip(offsets[:-1], offsets[1:]))]


def _check_points(pts: np.ndarray, path: Path, t: int | None = None) -> np.ndarray:
    where = "" if t is None else f" in frame {t}"
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise InputError(path, f"no points{where}")
    if not np.all(np.isfinite(pts)):
        raise InputError(path, f"points must be finite{where}")
    return pts


def _is_point_cloud(path: Path) -> bool:
    if path.suffix.lower() == ".xyz":
        return True
    if path.suffix.lower() != ".ply":
        return False
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise InputError(path, f"cannot read ({reason(exc)})") from None
    header = head.split(b"end_header")[0]
    for line in header.splitlines():
        words = line.split()
        if len(words) >= 3 and words[0] == b"element" and words[1] == b"face":
            if not words[2].isdigit():
                raise InputError(path, "PLY header has a bad face count")
            return int(words[2]) == 0
    return True


# --------------------------------------------------------------------------- shared


def _fit_grid(bounds, options: VoxelOptions, fps: float, path: Path) -> Grid:
    from .voxelize import fit_grid_voxel_size

    if not bounds:
        raise InputError(path, "no frames")
    lo = np.min([b[0] for b in bounds], axis=0)
    hi = np.max([b[1] for b in bounds], axis=0)
    extent = float(np.max(hi - lo))
    if not np.isfinite(extent) or extent <= 0:
        raise InputError(path, "the frames have no extent to voxelise")
    size = options.voxel_size if options.voxel_size is not None else extent / options.resolution
    if not (np.isfinite(size) and size > 0):
        raise InputError(path, f"voxel size must be positive, got {size}")
    try:
        return fit_grid_voxel_size(lo, hi, size, margin=MARGIN, fps=fps,
                                   up=DEFAULT_UP if options.up is None else options.up)
    except InputError as exc:  # too many voxels, a bad frame rate ...
        raise InputError(path, exc.problem) from None


def _npz_keys(path: Path) -> set[str]:
    import zipfile

    try:
        with zipfile.ZipFile(path) as zf:
            return {n[:-4] for n in zf.namelist() if n.endswith(".npy")}
    except Exception:  # zipfile raises many types for damaged archives
        return {"occupancy"}  # open_volumes gives the precise error

