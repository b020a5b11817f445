"""From a studio folder to a voxel-volume sequence: silhouettes, grid, visual hulls.

`studio_volumes` opens a studio (`mcubed.studio.dataset`), learns each camera's
background model once, chooses one grid for the whole sequence (or takes the
caller's) and returns a `VolumeSequence` whose frames are carved on demand,
frame by frame, so that long sequences stream in bounded memory; `write_carved`
writes them all.

The grid, when not given, is found by two coarse carvings of a sample of
frames: a 64³ cube around the point nearest to every camera's optical axis (as
big as the camera ring, so it holds the common view), then a 64³ grid around
what the first found; the grid of ``resolution`` voxels along the longest axis
is laid around what the second found, with a margin. Voxels outside any camera's
image are carved, so the box never leaves the cameras' common view.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, McubedError, ParameterError
from ..volumes import DEFAULT_FPS, MAX_VOXELS_PER_FRAME, Grid, VolumeSequence, make_grid
from ..voxelize import fit_grid_voxel_size
from .cameras import Camera
from .dataset import Studio, open_studio
from .silhouettes import (
    STATS_FRAMES,
    BackgroundModel,
    SilhouetteOptions,
    sample_indices,
    silhouette,
)
from .visual_hull import VisualHull

__all__ = ["CarveOptions", "CarvedFrames", "StudioCarver", "common_view_box", "parse_grid",
           "studio_volumes", "write_carved"]

#: Voxels along the longest axis of the two coarse carvings that find the subject.
_SEARCH_RESOLUTION = 64
#: Free space around the subject's box, as a fraction of its longest extent.
MARGIN = 0.05
DEFAULT_RESOLUTION = 128


@dataclass(frozen=True)
class CarveOptions:
    """How a studio becomes volumes.

    Attributes
    ----------
    grid : Grid or None
        The grid to carve on (None: fitted to the subject).
    resolution : int
        Voxels along the longest axis of a fitted grid.
    voxel_size : float or None
        Instead: the voxel edge of a fitted grid, in world units.
    bounds_frames : int
        Frames sampled to fit the grid.
    silhouettes : SilhouetteOptions
    space_carving : bool
        Carve each visual hull further by colour consistency
        (`mcubed.studio.space_carving`), which removes phantom volume the
        silhouettes cannot, at a few seconds per frame.
    """

    grid: Grid | None = None
    resolution: int = DEFAULT_RESOLUTION
    voxel_size: float | None = None
    bounds_frames: int = 10
    silhouettes: SilhouetteOptions = field(default_factory=SilhouetteOptions)
    space_carving: bool = False


def parse_grid(text: str, fps: float = DEFAULT_FPS, up: int = 2) -> Grid:
    """A grid from ``ORIGIN,VOXEL_SIZE,NX,NY,NZ`` = ``x,y,z,size,nx,ny,nz``
    (origin: the centre of voxel (0, 0, 0))."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 7:
        raise ParameterError(f"--grid takes X,Y,Z,VOXEL_SIZE,NX,NY,NZ (7 numbers), got {len(parts)}: {text!r}")
    try:
        origin = [float(p) for p in parts[:3]]
        size = float(parts[3])
        shape = [int(p) for p in parts[4:]]
    except ValueError:
        raise ParameterError(f"--grid takes numbers (origin and voxel size) and integers "
                             f"(NX, NY, NZ), got {text!r}") from None
    try:
        return make_grid(shape, origin, size, fps, up, source="--grid")
    except InputError as exc:
        raise ParameterError(str(exc)) from None


def common_view_box(cameras: list[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """A cube that holds what the cameras see together: centred on the point
    nearest (least squares) to every optical axis, with the cameras' largest
    distance from it as half its edge."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam in cameras:
        d = cam.R[2]  # optical axis in world coordinates
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ cam.center
    centres = np.array([c.center for c in cameras])
    if np.linalg.cond(A) < 1e8:
        point = np.linalg.solve(A, b)
    else:  # parallel axes (or one camera): in front of the cameras
        depth = max(1e-6, float(np.ptp(centres, axis=0).max()))
        point = np.mean([c.center + depth * c.R[2] for c in cameras], axis=0)
    half = float(np.max(np.linalg.norm(centres - point, axis=1)))
    return point - half, point + half


def _box_grid(lo, hi, resolution: int, fps: float, up: int, voxel_size: float | None = None) -> Grid:
    """The grid of cubic voxels around a world box: of ``voxel_size``, or
    ``resolution`` voxels along its longest side."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    size = voxel_size if voxel_size is not None else float(np.max(hi - lo)) / resolution
    return fit_grid_voxel_size(lo, hi, size, margin=0.0, fps=fps, up=up)


@dataclass
class StudioCarver:
    """Silhouettes and hulls of a studio's frames, one frame at a time.

    Attributes
    ----------
    studio : Studio
    options : CarveOptions
    models : list of BackgroundModel or None
        Per camera (None when the studio supplies masks).
    grid : Grid
    """

    studio: Studio
    options: CarveOptions = field(default_factory=CarveOptions)
    models: list[BackgroundModel] | None = None
    grid: Grid | None = None
    _hull: VisualHull | None = field(default=None, repr=False)
    _noise: float | None = field(default=None, repr=False)

    def __post_init__(self):
        self.options.silhouettes.validate()
        if self.studio.masks is None and self.models is None:
            self.models = self._fit_models()
        if self.grid is None:
            self.grid = self.options.grid or self._fit_grid()
        self.grid = make_grid(self.grid.shape, self.grid.origin, self.grid.voxel_size,
                              self.studio.fps, self.studio.up)
        self._hull = VisualHull(self.studio.cameras, self.grid)

    def _fit_models(self) -> list[BackgroundModel]:
        st = self.studio
        models = []
        for i in range(len(st.cameras)):
            background = st.background(i)
            # A background image needs frames only for the noise statistics.
            count = self.options.silhouettes.sample_frames if background is None else STATS_FRAMES
            sample = [st.image(i, int(t)) for t in sample_indices(st.n_frames, count)]
            models.append(BackgroundModel.fit(sample, background))
        return models

    def masks(self, t: int) -> list[np.ndarray]:
        """Silhouettes (bool [H, W]) of frame ``t`` in every camera."""
        st = self.studio
        if st.masks is not None:  # the user's own silhouettes, used as they are
            return [st.mask(i, t) for i in range(len(st.cameras))]
        assert self.models is not None
        return [silhouette(st.image(i, t), m, self.options.silhouettes) for i, m in enumerate(self.models)]

    def carve(self, t: int, masks: list[np.ndarray] | None = None) -> np.ndarray:
        """The visual hull of frame ``t`` on the grid (space-carved if asked)."""
        assert self._hull is not None
        masks = self.masks(t) if masks is None else masks
        hull = self._hull.carve(masks)
        if not self.options.space_carving or not hull.any():
            return hull
        from .space_carving import space_carve

        st = self.studio
        if st.images is None:
            raise InputError(st.root, "space carving needs colour images, and the studio has only masks")
        images = [st.image(i, t) for i in range(len(st.cameras))]
        return space_carve(hull, self.grid, st.cameras, images, self._noise_std(), masks).occupancy

    def _noise_std(self) -> float:
        """The cameras' sensor noise (0..1 intensity units) for space carving:
        from the background models' noise where subtraction gave the masks,
        else measured against the empty-studio images."""
        if self._noise is None:
            if self.models is not None:
                # σ of image minus background: two noise draws against an
                # empty-studio image, about one against a learnt median.
                self._noise = float(np.mean([np.mean(m.sigma) / (1.0 if m.learnt else np.sqrt(2.0))
                                             for m in self.models])) / 255.0
            else:
                from .space_carving import estimate_noise

                st = self.studio
                frames = [int(t) for t in sample_indices(st.n_frames, STATS_FRAMES)]
                cams = [i for i in range(len(st.cameras)) if st.backgrounds[i] is not None]
                if not cams or st.images is None:
                    raise InputError(st.root, "space carving with the studio's own masks needs "
                                              "background/<camera>.png to measure the sensor noise")
                self._noise = estimate_noise(
                    [st.image(i, t) for t in frames for i in cams],
                    [st.background(i) for _ in frames for i in cams],
                    [st.mask(i, t) for t in frames for i in cams])
        return self._noise

    def _fit_grid(self) -> Grid:
        st = self.studio
        frames = [int(t) for t in sample_indices(st.n_frames, self.options.bounds_frames)]
        masks = [self.masks(t) for t in frames]
        lo, hi = common_view_box(st.cameras)
        for _ in range(2):  # the common view, then around what it found
            grid = _box_grid(lo, hi, _SEARCH_RESOLUTION, st.fps, st.up)
            hull = VisualHull(st.cameras, grid)
            occupied = np.zeros(grid.shape, dtype=bool)
            for m in masks:
                occupied |= hull.carve(m)
            if not occupied.any():
                raise InputError(st.root, "the silhouettes have nothing in common: the visual "
                                          "hull is empty in the cameras' common view")
            ijk = np.argwhere(occupied)
            # One voxel more on each side: thin parts between voxel centres.
            lo = grid.to_world(ijk.min(axis=0) - 1.0)
            hi = grid.to_world(ijk.max(axis=0) + 1.0)
        pad = MARGIN * float(np.max(hi - lo))
        grid = _box_grid(lo - pad, hi + pad, self.options.resolution, st.fps, st.up, self.options.voxel_size)
        if int(np.prod(grid.shape)) > MAX_VOXELS_PER_FRAME:
            raise ParameterError(f"a {'×'.join(map(str, grid.shape))} grid is too large; "
                                 f"choose a larger voxel size")
        return grid


class CarvedFrames:
    """The frame reader of a studio's `VolumeSequence`: frame ``t`` is carved the
    first time it is asked for and kept, bit-packed (an eighth of a byte per
    voxel), in a temporary folder on disk for the pipeline's later passes, so
    that memory stays bounded and no frame is carved twice. The folder goes
    when the reader does (or at exit); a copy sent to another process (dask)
    carves for itself.
    """

    def __init__(self, carver: StudioCarver):
        self.carver = carver
        self._tmp: tempfile.TemporaryDirectory | None = None

    def __call__(self, t: int) -> np.ndarray:
        grid = self.carver.grid
        assert grid is not None
        if self._tmp is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="mcubed-carved-")
        path = Path(self._tmp.name) / f"{t:06d}.npy"
        if path.is_file():
            bits = np.load(path, allow_pickle=False)
            return np.unpackbits(bits, count=math.prod(grid.shape)).reshape(grid.shape).view(bool)
        vol = self.carver.carve(t)
        partial = path.with_suffix(".partial")
        with open(partial, "wb") as fh:  # renamed when complete: an interrupt leaves no half frame
            np.save(fh, np.packbits(vol))
        os.replace(partial, path)
        return vol

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_tmp"] = None
        return state


def studio_volumes(path: str | Path | Studio, options: CarveOptions | None = None) -> VolumeSequence:
    """A studio's visual hulls as a `VolumeSequence`, each frame carved once, when
    first asked for (see `CarvedFrames`).

    Raises
    ------
    InputError
        For a bad studio (named file or folder and the problem).
    """
    studio = path if isinstance(path, Studio) else open_studio(path)
    carver = StudioCarver(studio, options or CarveOptions())
    assert carver.grid is not None
    return VolumeSequence.from_reader(CarvedFrames(carver), studio.n_frames, carver.grid, studio.root)


def write_carved(studio: Studio, out: str | Path, options: CarveOptions | None = None,
                 masks_out: str | Path | None = None, show_progress: bool = False) -> dict:
    """Carve every frame of a studio and write the volumes, streaming.

    Parameters
    ----------
    studio : Studio
    out : str or Path
        ``*.npz``: one contract archive (all frames are held until it is
        written); anything else: a folder of ``frame%06d.npy`` volumes beside a
        ``grid.json``, written one frame at a time (bounded memory).
    options : CarveOptions, optional
    masks_out : str or Path, optional
        Folder that receives the silhouettes as ``<camera>/<frame:06d>.png``.
    show_progress : bool

    Returns
    -------
    dict
        ``grid``, ``frames``, ``occupied_mean`` (voxels per frame),
        ``empty_frames`` and ``carve_seconds`` (visual hulls only).
    """
    import contextlib
    import json
    import time

    from ..output import atomic_directory
    from ..progress import progress
    from ..volumes import save_volumes

    out = Path(out)
    carver = StudioCarver(studio, options or CarveOptions())
    grid = carver.grid
    assert grid is not None
    as_npz = out.suffix.lower() == ".npz"
    occupancy = np.empty((studio.n_frames,) + grid.shape, dtype=bool) if as_npz else None
    counts = []
    carve_seconds = 0.0
    with contextlib.ExitStack() as stack:
        frames_dir = None if as_npz else stack.enter_context(atomic_directory(out))
        masks_dir = None if masks_out is None else stack.enter_context(atomic_directory(masks_out))
        if masks_dir is not None:
            for name in studio.names:
                (masks_dir / name).mkdir()
        for t in progress(range(studio.n_frames), "carving", show_progress):
            masks = carver.masks(t)
            start = time.perf_counter()
            vol = carver.carve(t, masks)
            carve_seconds += time.perf_counter() - start
            counts.append(int(np.count_nonzero(vol)))
            if occupancy is not None:
                occupancy[t] = vol
            else:
                assert frames_dir is not None
                np.save(frames_dir / f"frame{t:06d}.npy", vol)
            if masks_dir is not None:
                _write_masks(masks_dir, studio.names, masks, t)
        if not any(counts):
            raise InputError(studio.root, "every visual hull is empty (the silhouettes have "
                                          "nothing in common on the grid)")
        if frames_dir is not None:
            meta = grid.metadata()
            (frames_dir / "grid.json").write_text(json.dumps(meta, indent=2) + "\n")
        if occupancy is not None:
            save_volumes(out, occupancy, grid)
    return {"grid": grid, "frames": studio.n_frames, "occupied_mean": float(np.mean(counts)),
            "empty_frames": [t for t, c in enumerate(counts) if c == 0],
            "carve_seconds": carve_seconds}


def _write_masks(folder: Path, names: list[str], masks: list[np.ndarray], t: int) -> None:
    import cv2

    for name, mask in zip(names, masks):
        path = folder / name / f"{t:06d}.png"
        if not cv2.imwrite(str(path), np.where(mask, 255, 0).astype(np.uint8)):
            raise McubedError(f"{path}: cannot write the silhouette image")
