"""Voxel volumes in the file formats of other tools: NRRD, NIfTI and binvox.

Each reader gives a `VolumeSequence` on an axis-aligned grid of cubic voxels, the
only kind the pipeline takes:

* NRRD (``.nrrd``, ``.nhdr``; read with pynrrd): 3-D, or 4-D with one
  non-spatial axis (its ``space directions`` entry ``none``) taken as time. The
  grid comes from ``space directions`` and ``space origin`` (the centre of the
  first sample, as NRRD defines it); without them, from ``spacings``, else unit
  voxels at the origin.
* NIfTI-1/2 (``.nii``, ``.nii.gz``; read with nibabel): 3-D, or 4-D with time
  last. The grid comes from the image's affine; axes that run backwards in world
  space (as in the common LAS orientation) are flipped so that every axis runs
  forwards. The frame rate comes from the time step of ``pixdim`` when the time
  unit is known.
* binvox (``.binvox``, as written by binvox and trimesh): one frame, decoded here
  (the format is a short text header and run-length encoded bytes); voxel size
  ``scale / dim`` and the grid's corner at ``translate``.

A folder of 3-D files of one format is a sequence, one frame per file in sorted
name order; all of them must share one grid. Grids that are rotated or whose
voxels are not cubes are refused with a clear error rather than resampled.
Occupancy is every non-zero sample.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import InputError, quiet_logger, reason
from .volumes import MAX_VOXELS_PER_FRAME, Grid, VolumeSequence, make_grid

__all__ = ["VOLUME_SUFFIXES", "open_volume_file", "open_volume_folder", "volume_kind"]

#: File suffixes of each format (lower case; ``.nii.gz`` is matched whole).
VOLUME_SUFFIXES = {"nrrd": (".nrrd", ".nhdr"), "nifti": (".nii", ".nii.gz"), "binvox": (".binvox",)}
#: A 4-D file is read whole; beyond this many voxels, per-frame files are needed.
MAX_VOXELS_PER_FILE = 4 * 1024**3
#: Spacings that differ by less than this fraction count as equal (cubic voxels).
_ISOTROPY_TOLERANCE = 1e-4


def volume_kind(path: Path) -> str | None:
    """``"nrrd"``, ``"nifti"`` or ``"binvox"`` by file name, or None."""
    name = path.name.lower()
    for kind, suffixes in VOLUME_SUFFIXES.items():
        if any(name.endswith(s) for s in suffixes):
            return kind
    return None


def open_volume_file(path: str | Path, fps: float | None = None, up: int | None = None) -> VolumeSequence:
    """One NRRD, NIfTI or binvox file as a sequence (4-D files hold several frames).

    Parameters
    ----------
    path : str or Path
    fps, up : optional
        Frame rate and up axis where the file records none.

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    path = Path(path)
    kind = volume_kind(path)
    if kind is None:
        raise InputError(path, "not an NRRD, NIfTI or binvox file")
    if not path.is_file():
        raise InputError(path, "no such file")
    frames, axes, file_fps = _READERS[kind](path)
    grid = _grid(axes, frames.shape[1:], file_fps or fps, up, path)
    return VolumeSequence.from_array(_occupancy(frames, path), grid, source=path)


def open_volume_folder(path: str | Path, kind: str, fps: float | None = None,
                       up: int | None = None) -> VolumeSequence:
    """A folder of 3-D files of one format, one frame per file (read on demand)."""
    path = Path(path)
    files = sorted(p for p in path.iterdir() if p.is_file() and volume_kind(p) == kind)
    if not files:
        raise InputError(path, f"no {kind} files in the folder")
    read = _READERS[kind]
    first, axes, file_fps = read(files[0])
    if first.shape[0] != 1:
        raise InputError(files[0], "a folder of volumes needs one 3-D volume per file, this one is 4-D")
    grid = _grid(axes, first.shape[1:], file_fps or fps, up, files[0])

    def frame(t: int) -> np.ndarray:
        vol, ax, _ = read(files[t])
        if vol.shape[0] != 1:
            raise InputError(files[t], "a folder of volumes needs one 3-D volume per file, this one is 4-D")
        other = _grid(ax, vol.shape[1:], grid.fps, grid.up, files[t])
        if other != grid:
            raise InputError(files[t], f"grid {_describe(other)} differs from the first file's {_describe(grid)}")
        return _occupancy(vol[0], files[t])

    return VolumeSequence.from_reader(frame, len(files), grid, path, frame_sources=files)


# --------------------------------------------------------------------------- grids


def _grid(axes: np.ndarray, shape, fps, up, path: Path) -> Grid:
    """Grid of an axis-aligned sampling: ``axes`` [4, 3] is the world position of
    sample (0, 0, 0) and the step along each array axis (rows 1-3)."""
    origin, steps = axes[0], axes[1:]
    if not np.all(np.isfinite(axes)):
        raise InputError(path, "the grid's origin or spacing is not finite")
    spacing = np.abs(np.diag(steps))
    off = steps - np.diag(np.diag(steps))
    if np.any(spacing <= 0) or np.any(np.abs(off) > _ISOTROPY_TOLERANCE * spacing.max()):
        raise InputError(path, "the grid is rotated or degenerate; mcubed needs axis-aligned voxels")
    if np.ptp(spacing) > _ISOTROPY_TOLERANCE * spacing.max():
        raise InputError(path, f"voxels are not cubes (spacing {np.round(spacing, 6).tolist()}); "
                               "resample to cubic voxels first")
    return make_grid(shape, origin, float(spacing.mean()), fps, up, source=path)


def _describe(grid: Grid) -> str:
    return f"{'×'.join(map(str, grid.shape))} at {list(grid.origin)} step {grid.voxel_size:g}"


def _check_size(shape, path: Path) -> None:
    if len(shape) < 3 or math.prod(shape[-3:]) > MAX_VOXELS_PER_FRAME:
        raise InputError(path, f"volume of {tuple(shape)} samples is too large (limit 2048³ per frame)")
    if math.prod(shape) > MAX_VOXELS_PER_FILE:
        raise InputError(path, f"{tuple(shape)} samples are too many for one file; "
                               "write one file per frame into a folder")


# --------------------------------------------------------------------------- NRRD


def _read_nrrd(path: Path):
    import nrrd

    try:
        header = nrrd.read_header(str(path))
    except Exception as exc:
        raise InputError(path, f"not a readable NRRD header ({reason(exc)})") from None
    sizes = [int(s) for s in header.get("sizes", [])]
    if len(sizes) not in (3, 4):
        raise InputError(path, f"NRRD must be 3-D or 4-D, got {len(sizes)}-D")
    directions = header.get("space directions")
    time_axis = None
    steps = []
    if directions is not None:
        rows = [None if d is None or (np.ndim(d) == 0) or not np.all(np.isfinite(d)) else np.asarray(d, float)
                for d in directions]
        spatial = [i for i, d in enumerate(rows) if d is not None]
        if len(spatial) != 3 or len(rows) != len(sizes):
            raise InputError(path, "NRRD needs three spatial axes (and at most one 'none' axis for time)")
        time_axis = next((i for i, d in enumerate(rows) if d is None), None)
        steps = [rows[i] for i in spatial]
        if any(len(s) != 3 for s in steps):
            raise InputError(path, "NRRD space directions must be 3-D vectors")
    else:
        spacings = header.get("spacings")
        if spacings is not None and len(spacings) != len(sizes):
            raise InputError(path, f"NRRD has {len(spacings)} spacings for {len(sizes)} axes")
        if len(sizes) == 4:
            time_axis = 3
        spatial = [i for i in range(len(sizes)) if i != time_axis]
        values = [1.0] * 3 if spacings is None else [float(spacings[i]) for i in spatial]
        steps = [np.eye(3)[k] * values[k] for k in range(3)]
    origin = np.asarray(header.get("space origin", np.zeros(3)), float).reshape(-1)
    if origin.shape != (3,):
        raise InputError(path, "NRRD space origin must be 3 numbers")
    _check_size(sizes if time_axis is None else [sizes[time_axis]] + [sizes[i] for i in spatial], path)
    try:
        data, _ = nrrd.read(str(path))
    except Exception as exc:
        raise InputError(path, f"cannot read the NRRD data ({reason(exc)})") from None
    if data.shape != tuple(sizes):
        raise InputError(path, f"NRRD data of shape {data.shape} differ from its sizes {tuple(sizes)}")
    frames = data[None] if time_axis is None else np.moveaxis(data, time_axis, 0)
    return _forwards(frames, origin, np.stack(steps), path)


# --------------------------------------------------------------------------- NIfTI


def _read_nifti(path: Path):
    with quiet_logger("nibabel"):
        return _read_nifti_quietly(path)


def _read_nifti_quietly(path: Path):
    import nibabel

    try:
        img = nibabel.load(str(path))
    except Exception as exc:
        raise InputError(path, f"not a readable NIfTI file ({reason(exc)})") from None
    shape = tuple(int(s) for s in img.shape)
    if len(shape) == 5 and shape[4] == 1:
        shape = shape[:4]
    if len(shape) not in (3, 4):
        raise InputError(path, f"NIfTI must be 3-D or 4-D, got shape {shape}")
    _check_size((shape[3],) + shape[:3] if len(shape) == 4 else shape, path)
    affine = np.asarray(img.affine, float)
    try:
        data = np.asanyarray(img.dataobj).reshape(shape)
    except Exception as exc:
        raise InputError(path, f"cannot read the NIfTI data ({reason(exc)})") from None
    frames = data[None] if data.ndim == 3 else np.moveaxis(data, 3, 0)
    fps = None
    if len(shape) == 4:
        zooms = img.header.get_zooms()
        unit = img.header.get_xyzt_units()[1]
        scale = {"sec": 1.0, "msec": 1e-3, "usec": 1e-6}.get(unit)
        if len(zooms) > 3 and scale and zooms[3] > 0:
            fps = round(1.0 / (float(zooms[3]) * scale), 6)  # pixdim is float32
    frames, axes, _ = _forwards(frames, affine[:3, 3], affine[:3, :3].T, path)
    return frames, axes, fps


# --------------------------------------------------------------------------- binvox


def _read_binvox(path: Path):
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read ({reason(exc)})") from None
    header, dims, translate, scale = {}, None, None, None
    pos = 0
    for _ in range(16):  # the header is a few short lines, ending with 'data'
        end = raw.find(b"\n", pos)
        if end < 0:
            raise InputError(path, "not a binvox file (header without 'data')")
        line = raw[pos:end].decode("ascii", "replace").strip()
        pos = end + 1
        if line == "data":
            break
        key, _, rest = line.partition(" ")
        header[key] = rest
    else:
        raise InputError(path, "not a binvox file (header without 'data')")
    if "#binvox" not in header:
        raise InputError(path, "not a binvox file (no '#binvox' line)")
    try:
        dims = [int(v) for v in header["dim"].split()]
        translate = np.array([float(v) for v in header.get("translate", "0 0 0").split()])
        scale = float(header.get("scale", "1"))
    except (KeyError, ValueError):
        raise InputError(path, "binvox header needs 'dim', 'translate' and 'scale' numbers") from None
    if len(dims) != 3 or min(dims) < 1 or translate.shape != (3,) or not scale > 0:
        raise InputError(path, f"binvox header has a bad dim/translate/scale ({header})")
    _check_size(dims, path)
    rle = np.frombuffer(raw, dtype=np.uint8, offset=pos)
    if rle.size % 2:
        raise InputError(path, "binvox data is truncated (odd number of run bytes)")
    values, counts = rle[0::2], rle[1::2].astype(np.int64)
    n = math.prod(dims)
    if counts.sum() != n:
        raise InputError(path, f"binvox data hold {int(counts.sum())} voxels, the header {n}")
    flat = np.repeat(values != 0, counts)
    # binvox stores x slowest, then z, then y fastest.
    vol = flat.reshape(dims[0], dims[2], dims[1]).transpose(0, 2, 1)
    step = scale / max(dims)
    axes = np.vstack([translate + 0.5 * step, np.eye(3) * step])
    return vol[None], axes, None


def _occupancy(data: np.ndarray, path: Path) -> np.ndarray:
    """Non-zero samples; samples that are not numbers are an error, not voxels."""
    if data.dtype.kind == "f" and not np.all(np.isfinite(data)):
        raise InputError(path, "the volume holds NaN or infinite samples")
    if data.dtype.kind not in "biuf":
        raise InputError(path, f"samples of type {data.dtype} are not numbers")
    return data != 0


def _forwards(frames: np.ndarray, origin: np.ndarray, steps: np.ndarray, path: Path):
    """Flip array axes that run backwards in world space; returns (frames, axes, None)
    with axes = [origin of sample 0; step of each array axis]."""
    steps = np.asarray(steps, float).copy()
    origin = np.asarray(origin, float).copy()
    for a in range(3):
        major = int(np.argmax(np.abs(steps[a])))
        if major != a:
            raise InputError(path, "the grid's axes are permuted or rotated; mcubed needs axis-aligned voxels")
        if steps[a, a] < 0:
            origin = origin + (frames.shape[1 + a] - 1) * steps[a]
            steps[a] = -steps[a]
            frames = np.flip(frames, axis=1 + a)
    return np.ascontiguousarray(frames), np.vstack([origin, steps]), None


_READERS = {"nrrd": _read_nrrd, "nifti": _read_nifti, "binvox": _read_binvox}
