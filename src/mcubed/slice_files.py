"""Volume sequences stored as images of slices.

Microscopy, CT and many voxel tools write a volume as a stack of 2-D images, one
per slice. A sequence of them is a folder holding a ``grid.json`` (the same
metadata as a folder of ``.npy`` frames: ``origin``, ``voxel_size``, optional
``fps`` and ``up``) and, one per frame in sorted name order, either

* a sub-folder of single-slice images (``.png``, ``.tif``/``.tiff``, ``.bmp``),
  one per slice in sorted name order, or
* a multi-page TIFF file, one page per slice.

Slice ``k`` is the plane ``z = k``; as in ImageJ and most image stacks, the
pixel in row ``y`` and column ``x`` of a slice is voxel ``(x, y, k)``. A voxel is
occupied where any colour channel of its pixel is non-zero (alpha is ignored).
Slice images are read with imageio (Pillow underneath), multi-page TIFF files
with tifffile.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .errors import InputError, quiet_logger, reason
from .volumes import MAX_VOXELS_PER_FRAME, VolumeSequence, make_grid, read_grid_json

__all__ = ["IMAGE_SUFFIXES", "STACK_SUFFIXES", "is_slice_folder", "open_slice_folder"]

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp")
STACK_SUFFIXES = (".tif", ".tiff")


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)


def _frames(path: Path) -> list[Path]:
    """Frame folders, or else multi-page TIFF files, of a slice-folder input."""
    entries = sorted(path.iterdir())
    folders = [p for p in entries if p.is_dir() and not p.name.startswith(".")]
    if folders:
        return folders
    return [p for p in entries if p.is_file() and p.suffix.lower() in STACK_SUFFIXES]


def is_slice_folder(path: Path) -> bool:
    """True for a folder with a ``grid.json`` and frames of slice images (and no
    ``.npy`` frames, which make it the contract's folder input)."""
    if not (path / "grid.json").is_file():
        return False
    if any(p.suffix.lower() == ".npy" for p in path.iterdir()):
        return False
    return bool(_frames(path))


def _read_image(path: Path, iio) -> np.ndarray:
    try:
        image = np.asarray(iio.imread(path))
    except Exception as exc:  # imageio raises many kinds for bad files
        raise InputError(path, f"not a readable image ({reason(exc)})") from None
    return image


def _mask(image: np.ndarray, path: Path, pages: bool) -> np.ndarray:
    """Occupancy [pages, rows, cols] of an image (any colour channel non-zero)."""
    planes = 3 if pages else 2
    if image.ndim == planes + 1 and image.shape[-1] in (2, 3, 4):
        colour = image[..., : 3 if image.shape[-1] >= 3 else 1]  # drop alpha
        image = np.any(colour != 0, axis=-1)
    if image.ndim != planes:
        kind = "a multi-page TIFF of 2-D pages" if pages else "a 2-D image"
        raise InputError(path, f"expected {kind}, got an array of shape {image.shape}")
    if image.dtype.kind == "f" and not np.all(np.isfinite(image)):
        raise InputError(path, "image holds NaN or infinite values")
    out = image != 0
    return out if pages else out[None]


def open_slice_folder(path: str | Path) -> VolumeSequence:
    """Open a folder of per-frame slice images (see the module notes).

    Frames are read on demand. The slice count and image size of every frame are
    checked when it is read against the first frame's; a frame that differs, or
    an unreadable image, is an `InputError` naming the file.

    Raises
    ------
    InputError
        One line naming the file and the problem.
    """
    import imageio.v3 as iio
    import tifffile

    path = Path(path)
    meta_path = path / "grid.json"
    meta = read_grid_json(meta_path)
    frames = _frames(path)
    if not frames:
        raise InputError(path, "no frame folders of slice images or multi-page TIFF files")
    stacks = frames[0].is_file()
    if not stacks:
        counts = {f: len(_images(f)) for f in frames}
        for f, n in counts.items():
            if n == 0:
                raise InputError(f, f"no slice images ({', '.join(IMAGE_SUFFIXES)}) in the frame folder")
        first_count = counts[frames[0]]
        for f, n in counts.items():
            if n != first_count:
                raise InputError(f, f"{n} slices, but the first frame has {first_count}")

    def shape_of(frame: Path) -> tuple[int, int, int]:
        if stacks:
            try:
                with quiet_logger("tifffile"), tifffile.TiffFile(frame) as tif:
                    dims = tuple(tif.series[0].shape)
            except Exception as exc:
                raise InputError(frame, f"not a readable TIFF ({reason(exc)})") from None
            if len(dims) == 2:
                dims = (1,) + dims
            if len(dims) == 4 and dims[-1] in (3, 4):
                dims = dims[:3]
            if len(dims) != 3:
                raise InputError(frame, f"expected a stack of 2-D pages, got shape {dims}")
            n, rows, cols = dims
        else:
            first = _images(frame)[0]
            try:
                props = iio.improps(first)
            except Exception as exc:
                raise InputError(first, f"not a readable image ({reason(exc)})") from None
            n = first_count
            rows, cols = props.shape[:2]
        return int(cols), int(rows), int(n)  # (x, y, z)

    shape = shape_of(frames[0])
    if math.prod(shape) > MAX_VOXELS_PER_FRAME:  # before any pixel is read
        raise InputError(frames[0], f"volume of {shape} voxels is too large (limit 2048³)")
    grid = make_grid(shape, meta["origin"], meta["voxel_size"], meta.get("fps"), meta.get("up"),
                     source=meta_path)

    def read(t: int) -> np.ndarray:
        frame = frames[t]
        if stacks:
            try:
                with quiet_logger("tifffile"):
                    image = np.asarray(tifffile.imread(frame))
            except Exception as exc:
                raise InputError(frame, f"not a readable TIFF ({reason(exc)})") from None
            if image.ndim == 2 or (image.ndim == 3 and image.shape[-1] in (3, 4) and shape[2] == 1):
                image = image[None]
            planes = _mask(image, frame, pages=True)
        else:
            slices = []
            for f in _images(frame):
                m = _mask(_read_image(f, iio), f, pages=False)[0]
                if m.shape != (shape[1], shape[0]):
                    raise InputError(f, f"slice of {m.shape[1]}×{m.shape[0]} pixels, but the first "
                                        f"frame's are {shape[0]}×{shape[1]}")
                slices.append(m)
            planes = np.stack(slices)
        if planes.shape != (shape[2], shape[1], shape[0]):
            raise InputError(frame, f"{planes.shape[0]} slices of {planes.shape[2]}×{planes.shape[1]} "
                                    f"pixels, but the first frame has {shape[2]} of {shape[0]}×{shape[1]}")
        # [z, y, x] -> [x, y, z]
        return np.ascontiguousarray(planes.transpose(2, 1, 0))

    return VolumeSequence.from_reader(read, len(frames), grid, source=path, frame_sources=frames)
