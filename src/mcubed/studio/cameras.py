"""Calibrated pinhole cameras with OpenCV's distortion model.

A camera maps a world point x to pixel (u, v) as OpenCV does:
``x_cam = R @ x + t``, normalised ``(x', y') = x_cam[:2] / x_cam[2]``, the
radial-tangential distortion ``dist = (k1, k2, p1, p2, k3)`` applied to
``(x', y')``, then ``(u, v, 1) = K @ (x'', y'', 1)``. The pixel in column i,
row j is centred at (u, v) = (i, j).

`ring_cameras` places cameras on a circle around a subject, as a studio does;
`read_cameras_json` / `write_cameras_json` hold the documented ``cameras.json``
layout (see the README, "Studio data set").
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..output import atomic_file

__all__ = [
    "Camera",
    "cameras_from_json",
    "cameras_to_json",
    "look_at",
    "read_cameras_json",
    "ring_cameras",
    "write_cameras_json",
]

#: Tolerance of the orthonormality test on R (|R Rᵀ − I| and |det R − 1|).
_ORTHONORMAL_TOL = 1e-4


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera.

    Attributes
    ----------
    name : str
        Identifier, also the name of its image folder.
    K : ndarray [3, 3]
        Intrinsic matrix (fx, skew, cx; 0, fy, cy; 0, 0, 1), pixels.
    dist : ndarray [5]
        OpenCV distortion coefficients k1, k2, p1, p2, k3.
    R : ndarray [3, 3]
        World-to-camera rotation.
    t : ndarray [3]
        World-to-camera translation: ``x_cam = R @ x_world + t``.
    width, height : int
        Image size in pixels.
    """

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        for key, shape in (("K", (3, 3)), ("dist", (5,)), ("R", (3, 3)), ("t", (3,))):
            value = np.array(getattr(self, key), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"camera {self.name!r}: {key} has shape {value.shape}, not {shape}")
            value.setflags(write=False)
            object.__setattr__(self, key, value)

    @property
    def center(self) -> np.ndarray:
        """Optical centre in world coordinates, ``-Rᵀ t``."""
        return -self.R.T @ self.t

    @property
    def distorted(self) -> bool:
        """Whether any distortion coefficient is non-zero."""
        return bool(np.any(self.dist != 0))

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] in camera coordinates [..., 3]."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates of world points.

        Parameters
        ----------
        points : ndarray [..., 3]

        Returns
        -------
        uv : ndarray [..., 2]
            Column and row coordinates (pixel centres at integers).
        depth : ndarray [...]
            Camera-frame z; points with depth <= 0 are behind the camera and
            their ``uv`` is meaningless.
        """
        xc = self.to_camera(points)
        z = xc[..., 2]
        safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
        x = xc[..., 0] / safe
        y = xc[..., 1] / safe
        if self.distorted:
            k1, k2, p1, p2, k3 = self.dist
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            x, y = (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
                    y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)
        K = self.K
        u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
        v = K[1, 1] * y + K[1, 2]
        return np.stack([u, v], axis=-1), z

    def projection_matrix(self) -> np.ndarray:
        """The 3×4 matrix ``K [R | t]`` (exact only without distortion)."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def validate(self, source: str | Path | None = None) -> None:
        """Raise `InputError` unless R is a rotation, the focal lengths are
        positive, the image size is positive and every value is finite."""
        where = source if source is not None else "cameras"
        what = f"camera {self.name!r}"
        for key in ("K", "dist", "R", "t"):
            if not np.all(np.isfinite(getattr(self, key))):
                raise InputError(where, f"{what}: {key} has a NaN or infinite value")
        if not (isinstance(self.width, (int, np.integer)) and isinstance(self.height, (int, np.integer))
                and self.width > 0 and self.height > 0):
            raise InputError(where, f"{what}: width and height must be positive integers, "
                                    f"not {self.width!r} × {self.height!r}")
        if self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise InputError(where, f"{what}: focal lengths must be positive "
                                    f"(fx={self.K[0, 0]:g}, fy={self.K[1, 1]:g})")
        if not np.allclose(self.K[2], [0.0, 0.0, 1.0]) or abs(self.K[1, 0]) > 0:
            raise InputError(where, f"{what}: K must be upper triangular with last row 0 0 1")
        off = np.abs(self.R @ self.R.T - np.eye(3)).max()
        if off > _ORTHONORMAL_TOL or abs(np.linalg.det(self.R) - 1.0) > _ORTHONORMAL_TOL:
            raise InputError(where, f"{what}: R is not a rotation (|R Rᵀ − I| = {off:.2g}, "
                                    f"det R = {np.linalg.det(self.R):.4g})")

    def with_size(self, width: int, height: int) -> Camera:
        """The same camera with another image size and K scaled to it."""
        sx, sy = width / self.width, height / self.height
        # Pixel centres at integers: the image edge is at -0.5, so scale about it.
        S = np.array([[sx, 0, 0.5 * (sx - 1)], [0, sy, 0.5 * (sy - 1)], [0, 0, 1]])
        return Camera(self.name, S @ self.K, self.dist, self.R, self.t, int(width), int(height))


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-camera rotation of a camera at ``center`` looking at ``target``
    with world direction ``up`` at the top of the image (OpenCV axes: x right,
    y down, z forward)."""
    forward = np.asarray(target, float) - np.asarray(center, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along up
        right = np.cross(forward, np.roll(up, 1))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def ring_cameras(
    n: int, target, radius: float, *, up: int = 2, height: float = 0.0,
    width: int = 640, image_height: int = 480, fov_deg: float = 50.0,
    tilt_heights: tuple[float, ...] | None = None,
) -> list[Camera]:
    """``n`` cameras evenly spaced on a horizontal circle around ``target``.

    Parameters
    ----------
    n : int
        Number of cameras.
    target : array_like [3]
        World point every camera looks at (the subject's centre).
    radius : float
        Horizontal distance of each camera from ``target``.
    up : int
        World up-axis index.
    height : float
        Height of the cameras above ``target`` along ``up``.
    width, image_height : int
        Image size in pixels.
    fov_deg : float
        Horizontal field of view.
    tilt_heights : tuple of float, optional
        Instead of one ``height``: cycle through these heights camera by
        camera, so that the views are not all coplanar.
    """
    if n < 1:
        raise ValueError("at least one camera")
    target = np.asarray(target, dtype=np.float64)
    up_vec = np.zeros(3)
    up_vec[up] = 1.0
    a, b = [i for i in range(3) if i != up]
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2.0)
    K = np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (image_height - 1) / 2.0], [0.0, 0.0, 1.0]])
    cams = []
    for i in range(n):
        angle = 2.0 * math.pi * i / n
        c = target.copy()
        c[a] += radius * math.cos(angle)
        c[b] += radius * math.sin(angle)
        c[up] += tilt_heights[i % len(tilt_heights)] if tilt_heights else height
        R = look_at(c, target, up_vec)
        cams.append(Camera(f"cam{i:02d}", K, np.zeros(5), R, -R @ c, int(width), int(image_height)))
    return cams


def cameras_to_json(cameras: list[Camera], up: int) -> dict:
    """The ``cameras.json`` document of a list of cameras."""
    return {
        "cameras": [
            {"name": c.name, "K": c.K.tolist(), "dist": c.dist.tolist(), "R": c.R.tolist(),
             "t": c.t.tolist(), "width": int(c.width), "height": int(c.height)}
            for c in cameras
        ],
        "up": int(up),
    }


def cameras_from_json(doc, source: str | Path = "cameras.json") -> tuple[list[Camera], int]:
    """Cameras and up axis from a parsed ``cameras.json`` document, validated."""
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), list) or not doc["cameras"]:
        raise InputError(source, "expected an object with a non-empty 'cameras' list")
    up = doc.get("up", 2)
    if up not in (0, 1, 2) or isinstance(up, bool):
        raise InputError(source, f"'up' must be 0, 1 or 2, not {up!r}")
    cams, names = [], set()
    for i, entry in enumerate(doc["cameras"]):
        if not isinstance(entry, dict):
            raise InputError(source, f"camera {i} is not an object")
        missing = [k for k in ("name", "K", "R", "t", "width", "height") if k not in entry]
        if missing:
            raise InputError(source, f"camera {i} lacks {', '.join(missing)}")
        name = str(entry["name"])
        if name in names or not name or "/" in name or "\\" in name:
            raise InputError(source, f"camera {i}: name {name!r} is empty, repeated or not a folder name")
        names.add(name)
        try:
            cam = Camera(name, entry["K"], entry.get("dist", [0.0] * 5), entry["R"], entry["t"],
                         entry["width"], entry["height"])
        except (ValueError, TypeError) as exc:
            raise InputError(source, str(exc).split("\n")[0]) from None
        cam.validate(source)
        cams.append(cam)
    return cams, int(up)


def read_cameras_json(path: str | Path) -> tuple[list[Camera], int]:
    """Read and validate a ``cameras.json``; returns the cameras and the up axis."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    return cameras_from_json(doc, path)


def write_cameras_json(path: str | Path, cameras: list[Camera], up: int) -> None:
    """Write ``cameras.json`` atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(json.dumps(cameras_to_json(cameras, up), indent=2) + "\n")
