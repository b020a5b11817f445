"""Voxel-volume sequences: the input contract of the pipeline.

Two layouts are read (see the README, "Input contract"):

* a single ``.npz`` with ``occupancy`` [T, X, Y, Z] (bool or integer, non-zero =
  occupied), ``origin`` [3] (world position of the centre of voxel (0, 0, 0)),
  ``voxel_size`` and optionally ``fps`` (default 15) and ``up`` (0, 1 or 2,
  default 2);
* a folder of per-frame ``.npy`` volumes [X, Y, Z], taken in sorted file-name
  order, beside a ``grid.json`` holding the same metadata.  Frames are read one
  at a time, so sequences longer than memory can be processed.

Everything is validated from the file headers before any voxel data are read, so
a malformed file fails fast with a one-line `InputError` naming it.
"""

from __future__ import annotations

import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .errors import InputError, reason

DEFAULT_FPS = 15.0
DEFAULT_UP = 2
#: Refuse volumes with more voxels than this per frame before allocating them
#: (2048³ voxels = 8 GiB of bool per frame).
MAX_VOXELS_PER_FRAME = 2048**3


@dataclass(frozen=True)
class Grid:
    """Geometry of a regular voxel grid.

    Attributes
    ----------
    shape : tuple of int
        Number of voxels along x, y, z.
    origin : tuple of float
        World position of the centre of voxel (0, 0, 0).
    voxel_size : float
        Edge length of a voxel in world units.
    fps : float
        Frame rate of the sequence.
    up : int
        Index (0, 1, 2) of the world axis that points up.
    """

    shape: tuple[int, int, int]
    origin: tuple[float, float, float]
    voxel_size: float
    fps: float = DEFAULT_FPS
    up: int = DEFAULT_UP

    def to_world(self, ijk: np.ndarray) -> np.ndarray:
        """World coordinates of (fractional) voxel indices ``ijk`` [..., 3]."""
        return np.asarray(self.origin) + np.asarray(ijk, dtype=float) * self.voxel_size

    def to_voxel(self, xyz: np.ndarray) -> np.ndarray:
        """Fractional voxel indices of world points ``xyz`` [..., 3]."""
        return (np.asarray(xyz, dtype=float) - np.asarray(self.origin)) / self.voxel_size

    def metadata(self) -> dict:
        """The grid as the JSON-able metadata of the input contract."""
        return {
            "shape": list(self.shape),
            "origin": list(self.origin),
            "voxel_size": self.voxel_size,
            "fps": self.fps,
            "up": self.up,
        }


def make_grid(
    shape,
    origin,
    voxel_size,
    fps=None,
    up=None,
    *,
    source: str | Path | None = None,
) -> Grid:
    """Validate grid metadata and build a `Grid`.

    Raises
    ------
    InputError
        If a value is missing its expected shape, is not finite, or is out of range.
    """
    try:
        origin_arr = np.asarray(origin, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(source, "origin must be 3 numbers") from None
    if origin_arr.shape != (3,):
        raise InputError(source, f"origin must be 3 numbers, got {origin_arr.size}")
    if not np.all(np.isfinite(origin_arr)):
        raise InputError(source, f"origin must be finite, got {origin_arr.tolist()}")
    voxel_size = _scalar(voxel_size, "voxel_size", source)
    if not voxel_size > 0:
        raise InputError(source, f"voxel_size must be positive, got {voxel_size}")
    fps = DEFAULT_FPS if fps is None else _scalar(fps, "fps", source)
    if not fps > 0:
        raise InputError(source, f"fps must be positive, got {fps}")
    up = DEFAULT_UP if up is None else _scalar(up, "up", source)
    if up not in (0.0, 1.0, 2.0):
        raise InputError(source, f"up must be 0, 1 or 2, got {up}")
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3 or min(shape) < 1:
        raise InputError(source, f"a volume must have 3 positive dimensions, got {shape}")
    if math.prod(shape) > MAX_VOXELS_PER_FRAME:
        raise InputError(source, f"volume of {shape} voxels is too large (limit 2048³)")
    return Grid(
        shape=shape,  # type: ignore[arg-type]
        origin=tuple(float(v) for v in origin_arr),  # type: ignore[arg-type]
        voxel_size=voxel_size,
        fps=fps,
        up=int(up),
    )


def _scalar(value, name: str, source) -> float:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(source, f"{name} must be a number") from None
    if arr.size != 1:
        raise InputError(source, f"{name} must be a single number, got {arr.size} values")
    v = float(arr.reshape(()))
    if not math.isfinite(v):
        raise InputError(source, f"{name} must be finite, got {v}")
    return v


@dataclass
class VolumeSequence:
    """A validated sequence of occupancy volumes on one grid.

    Frames are produced on demand by `frame`; nothing but the current frame needs
    to be in memory for folder inputs.

    Attributes
    ----------
    grid : Grid
        The voxel grid shared by every frame.
    n_frames : int
        Number of frames T.
    source : Path
        The file or folder the volumes come from (named in error messages).
    """

    grid: Grid
    n_frames: int
    source: Path
    _array: np.ndarray | None = field(default=None, repr=False)
    _files: list[Path] | None = field(default=None, repr=False)
    _reader: Callable[[int], np.ndarray] | None = field(default=None, repr=False)

    @classmethod
    def from_reader(cls, read: Callable[[int], np.ndarray], n_frames: int, grid: Grid,
                    source: str | Path, frame_sources: list[Path] | None = None) -> "VolumeSequence":
        """A sequence whose frame ``t`` is ``read(t)`` (a [X, Y, Z] array on ``grid``),
        produced on demand: for the other input kinds of `mcubed.inputs`.

        Parameters
        ----------
        read : callable
            Frame index to occupancy; it raises `InputError` for unreadable frames.
        n_frames : int
        grid : Grid
        source : str or Path
            Named in error messages.
        frame_sources : list of Path, optional
            The file of each frame, if there is one per frame.
        """
        _check_frame_count(n_frames, source)
        seq = cls(grid=grid, n_frames=n_frames, source=Path(str(source)), _files=frame_sources,
                  _reader=read)
        seq._check_not_all_empty()
        return seq

    @classmethod
    def from_array(cls, occupancy: np.ndarray, grid: Grid, source: str | Path = "<array>"):
        """Wrap an in-memory occupancy array [T, X, Y, Z] (validated like a file)."""
        occupancy = np.asarray(occupancy)
        _check_dtype(occupancy.dtype, source)
        if occupancy.ndim != 4:
            raise InputError(source, f"occupancy must be 4-D [T, X, Y, Z], got {occupancy.ndim}-D")
        _check_frame_count(occupancy.shape[0], source)
        grid = make_grid(occupancy.shape[1:], grid.origin, grid.voxel_size, grid.fps, grid.up,
                         source=source)
        seq = cls(grid=grid, n_frames=occupancy.shape[0], source=Path(str(source)),
                  _array=occupancy)
        seq._check_not_all_empty()
        return seq

    def frame(self, t: int) -> np.ndarray:
        """Occupancy of frame ``t`` as a C-contiguous bool array [X, Y, Z]."""
        if not 0 <= t < self.n_frames:
            raise IndexError(t)
        if self._array is not None:
            vol = self._array[t]
        elif self._reader is not None:
            vol = np.asarray(self._reader(t))
            if vol.shape != self.grid.shape:
                raise InputError(self.frame_source(t),
                                 f"frame {t} has shape {vol.shape}, not the grid's {self.grid.shape}")
        else:
            assert self._files is not None
            path = self._files[t]
            try:
                vol = np.load(path, allow_pickle=False)
            except Exception as exc:  # numpy raises many types for corrupt files
                raise InputError(path, f"cannot read volume ({reason(exc)})") from None
            if vol.shape != self.grid.shape:
                raise InputError(path, f"frame shape {vol.shape} differs from {self.grid.shape}")
        return np.ascontiguousarray(vol if vol.dtype == bool else vol != 0)

    def __len__(self) -> int:
        return self.n_frames

    def __iter__(self) -> Iterator[np.ndarray]:
        for t in range(self.n_frames):
            yield self.frame(t)

    def frame_source(self, t: int) -> Path:
        """The file holding frame ``t`` (for error messages)."""
        return self._files[t] if self._files is not None else self.source

    def _check_not_all_empty(self) -> None:
        # A later frame may be empty (a dropped frame: the pipeline bridges it),
        # but the first frame is the reference every body is found in.
        if self._array is not None and not self._array.any():
            raise InputError(self.source, "every frame is empty (no occupied voxel)")
        if not self.frame(0).any():
            raise InputError(self.frame_source(0), "frame 0 is empty (no occupied voxel); the first "
                                                   "frame is the reference and must hold the subject")


def open_volumes(path: str | Path) -> VolumeSequence:
    """Open and validate a volume sequence (``.npz`` file or folder).

    Parameters
    ----------
    path : str or Path
        An ``.npz`` file with ``occupancy``, ``origin``, ``voxel_size`` (and optional
        ``fps``, ``up``), or a folder of ``.npy`` frames with a ``grid.json``.

    Returns
    -------
    VolumeSequence

    Raises
    ------
    InputError
        With a one-line message naming the file and the problem.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir():
        return _open_folder(path)
    if path.suffix.lower() == ".npy":
        raise InputError(path, "a single .npy is one frame: put the frames in a folder "
                               "beside a grid.json, or write an .npz sequence")
    if path.suffix.lower() != ".npz":
        raise InputError(path, "unknown input kind (expected a .npz file or a folder of .npy frames)")
    return _open_npz(path)


def _open_npz(path: Path) -> VolumeSequence:
    # np.load guesses the format from the first bytes: a truncated archive or an
    # .npy renamed to .npz would otherwise come back as something else (or as a
    # complaint about pickles).
    try:
        is_zip = zipfile.is_zipfile(path)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    if not is_zip:
        raise InputError(path, "not a readable .npz archive (not a zip file, or truncated)")
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as exc:
        raise InputError(path, f"not a readable .npz archive ({reason(exc)})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise InputError(path, "not a readable .npz archive")
    with archive:
        keys = set(archive.files)
        for key in ("occupancy", "origin", "voxel_size"):
            if key not in keys:
                raise InputError(path, f"missing key '{key}' (has: {', '.join(sorted(keys)) or 'none'})")
        shape, dtype = _npz_member_header(path, "occupancy")
        _check_dtype(dtype, path)
        if len(shape) != 4:
            raise InputError(path, f"occupancy must be 4-D [T, X, Y, Z], got shape {shape}")
        _check_frame_count(shape[0], path)
        meta = {}
        for key in ("origin", "voxel_size", "fps", "up"):
            if key in keys:
                try:
                    meta[key] = archive[key]
                except Exception as exc:
                    raise InputError(path, f"cannot read '{key}' ({reason(exc)})") from None
        grid = make_grid(shape[1:], meta["origin"], meta["voxel_size"], meta.get("fps"),
                         meta.get("up"), source=path)
        try:
            occupancy = archive["occupancy"]
        except Exception as exc:
            raise InputError(path, f"cannot read 'occupancy' ({reason(exc)})") from None
    seq = VolumeSequence(grid=grid, n_frames=shape[0], source=path, _array=occupancy)
    seq._check_not_all_empty()
    return seq


def _npz_member_header(path: Path, key: str) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of an array in an npz, read from its header only."""
    try:
        with zipfile.ZipFile(path) as zf, zf.open(key + ".npy") as fh:
            shape, dtype, _ = _read_npy_header(fh)
    except Exception as exc:
        raise InputError(path, f"cannot read the header of '{key}' ({reason(exc)})") from None
    return tuple(shape), dtype


def read_grid_json(meta_path: Path) -> dict:
    """The metadata of a folder input's ``grid.json`` (``origin`` and ``voxel_size``
    checked present; their values are checked by `make_grid`)."""
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(meta_path, f"not valid JSON ({reason(exc)})") from None
    if not isinstance(meta, dict):
        raise InputError(meta_path, "must hold a JSON object")
    for key in ("origin", "voxel_size"):
        if key not in meta:
            raise InputError(meta_path, f"missing key '{key}'")
    return meta


def _open_folder(path: Path) -> VolumeSequence:
    meta_path = path / "grid.json"
    if not meta_path.is_file():
        raise InputError(path, "folder input needs a grid.json beside the .npy frames")
    meta = read_grid_json(meta_path)
    files = sorted(p for p in path.iterdir() if p.suffix.lower() == ".npy" and p.is_file())
    _check_frame_count(len(files), path)
    shape = None
    for f in files:
        try:
            with open(f, "rb") as fh:
                fshape, dtype, header_end = _read_npy_header(fh)
        except Exception as exc:
            raise InputError(f, f"not a readable .npy volume ({reason(exc)})") from None
        _check_dtype(dtype, f)
        if len(fshape) != 3:
            raise InputError(f, f"a frame must be 3-D [X, Y, Z], got shape {tuple(fshape)}")
        if shape is None:
            shape = tuple(fshape)
            make_grid(shape, meta["origin"], meta["voxel_size"], source=meta_path)
        elif tuple(fshape) != shape:
            raise InputError(f, f"frame shape {tuple(fshape)} differs from the first frame's {shape}")
        expected = header_end + math.prod(fshape) * dtype.itemsize
        if f.stat().st_size < expected:
            raise InputError(f, "file is truncated")
    if "shape" in meta:
        declared = meta["shape"]
        if (not isinstance(declared, list) or len(declared) != 3
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in declared)):
            raise InputError(meta_path, f"shape must be a list of 3 integers, got {declared!r}")
        if tuple(declared) != shape:
            raise InputError(meta_path, f"shape {tuple(declared)} differs from the frames' {shape}")
    grid = make_grid(shape, meta["origin"], meta["voxel_size"], meta.get("fps"), meta.get("up"),
                     source=meta_path)
    seq = VolumeSequence(grid=grid, n_frames=len(files), source=path, _files=files)
    seq._check_not_all_empty()
    return seq


def save_volumes(path: str | Path, occupancy: np.ndarray, grid: Grid) -> None:
    """Write an occupancy sequence [T, X, Y, Z] as a contract ``.npz`` (atomically)."""
    from .output import save_npz

    save_npz(
        path,
        compress=True,
        occupancy=np.asarray(occupancy, dtype=bool),
        origin=np.asarray(grid.origin, dtype=float),
        voxel_size=np.float64(grid.voxel_size),
        fps=np.float64(grid.fps),
        up=np.int64(grid.up),
    )


def _read_npy_header(fh) -> tuple[tuple[int, ...], np.dtype, int]:
    """Shape, dtype and data offset of an open ``.npy`` stream, from its header."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
    else:
        shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
    return tuple(shape), dtype, fh.tell()


def _check_dtype(dtype: np.dtype, source) -> None:
    if dtype != bool and dtype.kind not in "ui":
        raise InputError(source, f"occupancy must be bool or integer, got {dtype}")


def _check_frame_count(n: int, source) -> None:
    if n == 0:
        raise InputError(source, "no frames")
    if n == 1:
        raise InputError(source, "only one frame: at least 2 are needed to see motion")

