"""A studio data set: calibrated, synchronised cameras and their frames.

Layout of a studio folder (see the README, "Studio data set")::

    cameras.json                  calibration (or calibration/ or calibration.yml, below)
    images/<name>/<frame>.png     frames of camera <name>: PNG or JPEG files in sorted
                                  name order (e.g. 000000.png), or
    images/<name>.mp4             one video file per camera (.mp4 .avi .mov .mkv ...)
    masks/<name>/<frame>.png      optional silhouettes, non-zero = subject
    background/<name>.png         optional empty-studio image per camera

The calibration is, in this order of preference, ``cameras.json``; one file per
camera in ``calibration/`` (``<name>.yml``/``.yaml``/``.xml`` OpenCV FileStorage,
or ``<name>.txt`` holding a 3×4 projection matrix); or one FileStorage file
``calibration.yml``/``.yaml``/``.xml`` holding several cameras (see
`mcubed.studio.calibration_files`). Cameras are in sync by frame index: every
camera must have the same number of frames. Frames are read one at a time, on
demand, so sequences longer than memory can be processed.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, reason
from .calibration_files import (
    FILESTORAGE_SUFFIXES,
    read_filestorage,
    read_projection_matrix,
)
from .cameras import Camera, read_cameras_json

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "FrameSource",
    "ImageSequence",
    "Studio",
    "VideoFile",
    "is_studio",
    "open_studio",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
DEFAULT_FPS = 15.0


def read_image(path: Path, grey: bool = False) -> np.ndarray:
    """An image file as uint8 RGB [H, W, 3] (or grey [H, W]), or `InputError`."""
    import cv2

    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    if data.size == 0:
        raise InputError(path, "empty image file")
    if not _complete(path, data):
        raise InputError(path, "truncated image file")
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "not a readable image (unknown format or damaged)")
    return img if grey else img[:, :, ::-1]


def _complete(path: Path, data: np.ndarray) -> bool:
    """Whether a PNG or JPEG file ends with its format's end marker (decoders
    return the decoded part of a truncated file with only a warning)."""
    suffix = path.suffix.lower()
    tail = data[-4096:].tobytes()  # some writers pad after the end marker
    if suffix == ".png" or data[:8].tobytes() == b"\x89PNG\r\n\x1a\n":
        return b"IEND" in tail
    if suffix in (".jpg", ".jpeg") or data[:2].tobytes() == b"\xff\xd8":
        return b"\xff\xd9" in tail
    return True


class FrameSource:
    """The frames of one camera, read on demand.

    Attributes
    ----------
    source : Path
        The folder or video file (named in error messages).
    n_frames : int
    """

    source: Path
    n_frames: int

    def read(self, t: int) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def frame_path(self, t: int) -> Path:
        """The file holding frame ``t`` (for error messages)."""
        return self.source


@dataclass
class ImageSequence(FrameSource):
    """Image files, one per frame, in sorted name order."""

    source: Path
    files: list[Path]
    grey: bool = False

    @property
    def n_frames(self) -> int:  # type: ignore[override]
        return len(self.files)

    def read(self, t: int) -> np.ndarray:
        return read_image(self.files[t], grey=self.grey)

    def frame_path(self, t: int) -> Path:
        return self.files[t]


@dataclass
class VideoFile(FrameSource):
    """A video file read with OpenCV; sequential access is cheap, a jump seeks."""

    source: Path
    n_frames: int = 0
    fps: float | None = None
    _cap: object = field(default=None, repr=False)
    _next: int = field(default=0, repr=False)

    def __post_init__(self):
        import cv2

        # FFmpeg logs damaged streams itself; mcubed reports them in its own one line
        # (read when the first capture opens; a value set by the user is kept).
        os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
        cap = cv2.VideoCapture(str(self.source))
        if not cap.isOpened():
            raise InputError(self.source, "not a readable video file")
        self.n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        fps = cap.get(cv2.CAP_PROP_FPS)
        self.fps = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
        if self.n_frames <= 0:
            cap.release()
            raise InputError(self.source, "the video has no frames")
        self._cap = cap

    def read(self, t: int) -> np.ndarray:
        import cv2

        if not 0 <= t < self.n_frames:
            raise IndexError(t)
        if t != self._next:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, t)
        ok, img = self._cap.read()
        if not ok or img is None:
            self._next = -1
            raise InputError(self.source, f"cannot read frame {t} of {self.n_frames} "
                                          "(damaged or shorter than its header says)")
        self._next = t + 1
        return img[:, :, ::-1] if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2)

    def __getstate__(self):  # a capture cannot be pickled: reopen where it is used
        state = self.__dict__.copy()
        state["_cap"], state["_next"] = None, 0
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        import cv2

        self._cap = cv2.VideoCapture(str(self.source))


@dataclass
class Studio:
    """A studio data set opened from a folder (frames are read on demand).

    Attributes
    ----------
    root : Path
    cameras : list of Camera
        Validated, with image sizes checked against the frames.
    up : int
        World up axis.
    n_frames : int
        Frames per camera (the same for all).
    fps : float
    images : list of FrameSource or None
        Colour frames per camera (None when only masks are given).
    masks : list of FrameSource or None
        User silhouettes per camera, grey, non-zero = subject.
    backgrounds : list of Path or None
        Per camera, its empty-studio image (or None for that camera).
    """

    root: Path
    cameras: list[Camera]
    up: int
    n_frames: int
    fps: float
    images: list[FrameSource] | None
    masks: list[FrameSource] | None
    backgrounds: list[Path | None]

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def image(self, camera: int, t: int) -> np.ndarray:
        """Frame ``t`` of camera ``camera`` (index) as uint8 RGB [H, W, 3]."""
        if self.images is None:
            raise InputError(self.root / "images", "the studio has no images, only masks")
        return self._checked(self.images[camera], camera, t)

    def mask(self, camera: int, t: int) -> np.ndarray | None:
        """The user's silhouette of frame ``t`` as bool [H, W], or None."""
        if self.masks is None:
            return None
        return self._checked(self.masks[camera], camera, t) != 0

    def background(self, camera: int) -> np.ndarray | None:
        """The empty-studio image of a camera as uint8 RGB [H, W, 3], or None."""
        path = self.backgrounds[camera]
        if path is None:
            return None
        img = read_image(path)
        _check_size(img, self.cameras[camera], path)
        return img

    def _checked(self, src: FrameSource, camera: int, t: int) -> np.ndarray:
        if not 0 <= t < self.n_frames:
            raise IndexError(t)
        img = src.read(t)
        _check_size(img, self.cameras[camera], src.frame_path(t))
        return img


def _check_size(img: np.ndarray, cam: Camera, path: Path) -> None:
    h, w = img.shape[:2]
    if (w, h) != (cam.width, cam.height):
        raise InputError(path, f"image is {w}×{h} but camera {cam.name!r} is calibrated "
                               f"for {cam.width}×{cam.height}")


def is_studio(path: str | Path) -> bool:
    """Whether ``path`` is a folder laid out as a studio data set."""
    path = Path(path)
    if not path.is_dir():
        return False
    has_calibration = ((path / "cameras.json").is_file() or (path / "calibration").is_dir()
                       or any((path / f"calibration{s}").is_file() for s in FILESTORAGE_SUFFIXES))
    return has_calibration and ((path / "images").is_dir() or (path / "masks").is_dir())


def _frame_source(folder: Path, name: str, grey: bool) -> FrameSource | None:
    """The frames of camera ``name`` under ``folder`` (images/ or masks/), or None."""
    sub = folder / name
    if sub.is_dir():
        files = sorted(p for p in sub.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise InputError(sub, "no PNG or JPEG frames in the camera's folder")
        return ImageSequence(sub, files, grey=grey)
    videos = sorted(p for p in folder.glob(f"{name}.*") if p.suffix.lower() in VIDEO_SUFFIXES)
    if videos:
        if grey:
            raise InputError(videos[0], "masks must be image files, not a video")
        return VideoFile(videos[0])
    return None


def _sources(folder: Path, names: list[str], grey: bool) -> list[FrameSource] | None:
    if not folder.is_dir():
        return None
    out = []
    for name in names:
        src = _frame_source(folder, name, grey)
        if src is None:
            raise InputError(folder, f"no frames for camera {name!r} ({name}/ or {name}.mp4 ...)")
        out.append(src)
    return out


def _camera_names_on_disk(folder: Path) -> list[str]:
    if not folder.is_dir():
        return []
    names = {p.name for p in folder.iterdir() if p.is_dir()}
    names |= {p.stem for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES}
    return sorted(names)


def _first_frame_size(root: Path, name: str) -> tuple[int, int] | None:
    for folder, grey in ((root / "images", False), (root / "masks", True)):
        if folder.is_dir():
            src = _frame_source(folder, name, grey)
            if src is not None:
                img = src.read(0)
                return img.shape[1], img.shape[0]
    return None


def read_calibration(root: Path) -> tuple[list[Camera], int, Path]:
    """The studio's cameras and up axis, and the file or folder they came from."""
    cameras_json = root / "cameras.json"
    if cameras_json.is_file():
        cams, up = read_cameras_json(cameras_json)
        return cams, up, cameras_json
    calib = root / "calibration"
    if calib.is_dir():
        files = sorted(p for p in calib.iterdir() if p.is_file()
                       and p.suffix.lower() in FILESTORAGE_SUFFIXES + (".txt",))
        if not files:
            raise InputError(calib, "no calibration files (<camera>.yml, .yaml, .xml or .txt)")
        stems = [p.stem for p in files]
        if len(set(stems)) != len(stems):
            raise InputError(calib, "two calibration files for the same camera")
        cams, up = [], None
        for f in files:
            if f.suffix.lower() == ".txt":
                cams.append(read_projection_matrix(f, f.stem, _first_frame_size(root, f.stem)))
            else:
                size = _first_frame_size(root, f.stem)
                (cam,), file_up = read_filestorage(f, f.stem, {f.stem: size} if size else None)
                cams.append(cam)
                up = file_up if file_up is not None else up
        return cams, 2 if up is None else up, calib
    for suffix in FILESTORAGE_SUFFIXES:
        f = root / f"calibration{suffix}"
        if f.is_file():
            on_disk = _camera_names_on_disk(root / "images") or _camera_names_on_disk(root / "masks")
            stereo = tuple(on_disk) if len(on_disk) == 2 else ("cam1", "cam2")
            sizes = {n: s for n in on_disk if (s := _first_frame_size(root, n)) is not None}
            cams, up = read_filestorage(f, sizes=sizes, stereo_names=stereo)  # type: ignore[arg-type]
            return cams, 2 if up is None else up, f
    raise InputError(root, "no calibration (cameras.json, calibration/ or calibration.yml)")


def open_studio(path: str | Path) -> Studio:
    """Open and validate a studio folder (calibration, frame counts, image sizes).

    Only the first frame of each camera (and the backgrounds) is read here;
    every other frame is read when it is asked for.

    Raises
    ------
    InputError
        One line naming the file or folder at fault and the problem.
    """
    root = Path(path)
    if not root.is_dir():
        raise InputError(root, "a studio must be a folder")
    cams, up, _ = read_calibration(root)
    names = [c.name for c in cams]
    images = _sources(root / "images", names, grey=False)
    masks = _sources(root / "masks", names, grey=True)
    if images is None and masks is None:
        raise InputError(root, "no images/ or masks/ folder")
    counts: dict[str, int] = {}
    for kind, sources in (("images", images), ("masks", masks)):
        if sources is None:
            continue
        for name, src in zip(names, sources):
            counts[f"{kind}/{name}"] = src.n_frames
    if len(set(counts.values())) != 1:
        shown = ", ".join(f"{k} {v}" for k, v in counts.items())
        raise InputError(root, f"the cameras have different frame counts ({shown})")
    n_frames = next(iter(counts.values()))
    fps = _studio_fps(root, images)
    backgrounds: list[Path | None] = []
    bg_folder = root / "background"
    for name in names:
        found = [bg_folder / f"{name}{s}" for s in IMAGE_SUFFIXES if (bg_folder / f"{name}{s}").is_file()]
        backgrounds.append(found[0] if found else None)
    studio = Studio(root, cams, up, n_frames, fps, images, masks, backgrounds)
    # Sizes: the first frame of every source and each background, against the calibration.
    for i, cam in enumerate(cams):
        for sources in (images, masks):
            if sources is not None:
                studio._checked(sources[i], i, 0)
        studio.background(i)
    return studio


def _studio_fps(root: Path, images) -> float:
    """The frame rate: cameras.json's optional ``fps``, else the videos', else 15."""
    cameras_json = root / "cameras.json"
    if cameras_json.is_file():
        try:
            doc = json.loads(cameras_json.read_text())
        except (OSError, ValueError) as exc:  # read_cameras_json has reported worse already
            raise InputError(cameras_json, f"not valid JSON ({reason(exc)})") from None
        fps = doc.get("fps") if isinstance(doc, dict) else None
        if fps is not None:
            if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
                raise InputError(cameras_json, f"'fps' must be a positive number, not {fps!r}")
            return float(fps)
    for src in images or []:
        if isinstance(src, VideoFile) and src.fps:
            return src.fps
    return DEFAULT_FPS
