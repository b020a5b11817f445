"""Camera calibration files other than ``cameras.json``.

Two families are read, each into validated `Camera` objects:

* **OpenCV FileStorage** (``.yml``, ``.yaml``, ``.xml``), as written by
  ``cv::FileStorage`` and OpenCV's calibration tools. One file per camera holds
  ``camera_matrix`` (or ``K``) and ``distortion_coefficients`` (or ``dist`` /
  ``D``), the extrinsics as ``R`` (3×3) or ``rvec`` (Rodrigues vector) and ``T``
  / ``tvec``, and optionally ``image_width`` / ``image_height``. One file with
  several cameras holds either a ``cameras`` sequence of such maps, each with a
  ``name``, or the layout of OpenCV's stereo calibration sample (``M1``, ``D1``,
  ``M2``, ``D2`` and the second camera's pose ``R``, ``T`` relative to the
  first, the first at the world origin).
* **Projection matrices**: a text file of 12 numbers, the 3×4 matrix
  ``P = K [R | t]`` row by row, decomposed by an RQ factorisation into K, R and
  t with the signs fixed so that fx, fy > 0 and det R = +1. These carry no
  distortion and no image size: the size comes from the camera's images.

Distortion vectors of 4, 5, 8, 12 or 14 coefficients are accepted as long as
the coefficients beyond OpenCV's ``k1, k2, p1, p2, k3`` are zero.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import linalg

from ..errors import InputError, reason
from .cameras import Camera

__all__ = [
    "FILESTORAGE_SUFFIXES",
    "camera_from_projection",
    "read_filestorage",
    "read_projection_matrix",
    "write_filestorage",
]

FILESTORAGE_SUFFIXES = (".yml", ".yaml", ".xml")

_K_KEYS = ("camera_matrix", "K", "M", "cameraMatrix")
_DIST_KEYS = ("distortion_coefficients", "dist", "D", "distCoeffs", "dist_coeffs")
_WIDTH_KEYS = ("image_width", "width")
_HEIGHT_KEYS = ("image_height", "height")


def _open(path: Path):
    import cv2

    if not path.is_file():
        raise InputError(path, "no such calibration file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the parser's error comes wrapped in SystemError
        raise InputError(path, f"not a readable OpenCV FileStorage file ({reason(exc)})") from None
    if not fs.isOpened():
        raise InputError(path, "not a readable OpenCV FileStorage file")
    return fs


def _node(parent, keys):
    """The first non-empty child of a FileNode (or FileStorage) among ``keys``."""
    for key in keys:
        node = parent.getNode(key)
        if not node.empty() and not node.isNone():
            return key, node
    return None, None


def _matrix(node, key: str, path: Path, size: int | None = None) -> np.ndarray:
    if node.isMap() and node.getNode("data").empty():
        raise InputError(path, f"'{key}' is not a matrix")
    if node.isSeq() or node.isReal() or node.isInt():
        values = [node.at(i).real() for i in range(node.size())] if node.isSeq() else [node.real()]
        mat = np.asarray(values, dtype=np.float64)
    else:
        mat = node.mat()
        if mat is None:
            raise InputError(path, f"'{key}' is not a matrix")
        mat = np.asarray(mat, dtype=np.float64)
    if size is not None and mat.size != size:
        raise InputError(path, f"'{key}' must hold {size} numbers, not {mat.size}")
    return mat


def _number(node, key: str, path: Path) -> int:
    if not (node.isInt() or node.isReal()):
        raise InputError(path, f"'{key}' must be a number")
    value = node.real()
    if value != int(value):
        raise InputError(path, f"'{key}' must be an integer, not {value:g}")
    return int(value)


def _distortion(node, key: str | None, path: Path) -> np.ndarray:
    if node is None:
        return np.zeros(5)
    d = _matrix(node, key or "dist", path).reshape(-1)
    if d.size not in (4, 5, 8, 12, 14):
        raise InputError(path, f"'{key}' must hold 4, 5, 8, 12 or 14 coefficients, not {d.size}")
    if d.size > 5 and np.any(d[5:] != 0):
        raise InputError(path, f"'{key}': only the k1, k2, p1, p2, k3 model is supported "
                               "(the rational, thin-prism and tilt terms must be zero)")
    return np.concatenate([d, np.zeros(5 - d.size)])[:5] if d.size < 5 else d[:5]


def _camera_from_node(node, name: str, path: Path, size: tuple[int, int] | None) -> Camera:
    """One camera from a FileNode map (or the FileStorage's root)."""
    k_key, k_node = _node(node, _K_KEYS)
    if k_node is None:
        raise InputError(path, f"camera {name!r}: no camera_matrix (or K)")
    K = _matrix(k_node, k_key, path, 9).reshape(3, 3)
    d_key, d_node = _node(node, _DIST_KEYS)
    dist = _distortion(d_node, d_key, path)
    r_key, r_node = _node(node, ("R", "rotation"))
    v_key, v_node = _node(node, ("rvec", "rvecs"))
    if r_node is not None:
        R = _matrix(r_node, r_key, path)
        if R.size == 3:
            R = _rodrigues(R)
        elif R.size == 9:
            R = R.reshape(3, 3)
        else:
            raise InputError(path, f"'{r_key}' must be a 3×3 matrix or a Rodrigues vector")
    elif v_node is not None:
        R = _rodrigues(_matrix(v_node, v_key, path, 3))
    else:
        raise InputError(path, f"camera {name!r}: no extrinsics (R or rvec)")
    t_key, t_node = _node(node, ("T", "t", "tvec", "tvecs", "translation"))
    if t_node is None:
        raise InputError(path, f"camera {name!r}: no translation (T or tvec)")
    t = _matrix(t_node, t_key, path, 3).reshape(3)
    width, height = _image_size(node, path, size, name)
    cam = Camera(name, K, dist, R, t, width, height)
    cam.validate(path)
    return cam


def _image_size(node, path: Path, size, name) -> tuple[int, int]:
    w_key, w_node = _node(node, _WIDTH_KEYS)
    h_key, h_node = _node(node, _HEIGHT_KEYS)
    if w_node is not None and h_node is not None:
        return _number(w_node, w_key, path), _number(h_node, h_key, path)
    s_key, s_node = _node(node, ("image_size", "imageSize"))
    if s_node is not None:
        wh = _matrix(s_node, s_key, path, 2).reshape(2)
        return int(wh[0]), int(wh[1])
    if size is None:
        raise InputError(path, f"camera {name!r}: no image size (image_width, image_height) "
                               "and no images to take it from")
    return int(size[0]), int(size[1])


def _rodrigues(rvec: np.ndarray) -> np.ndarray:
    import cv2

    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return R


def read_filestorage(
    path: str | Path,
    name: str | None = None,
    sizes: dict[str, tuple[int, int]] | None = None,
    stereo_names: tuple[str, str] = ("cam1", "cam2"),
) -> tuple[list[Camera], int | None]:
    """Cameras from an OpenCV FileStorage YAML/XML file.

    Parameters
    ----------
    path : str or Path
    name : str, optional
        The camera's name for a one-camera file (default: the file's stem).
    sizes : dict, optional
        Image size (width, height) per camera name, for files that record none.
    stereo_names : (str, str)
        Names of the two cameras of a stereo-calibration file.

    Returns
    -------
    cameras : list of Camera
        Validated.
    up : int or None
        The file's ``up`` entry, if it has one.
    """
    path = Path(path)
    sizes = sizes or {}
    fs = _open(path)
    try:
        root = fs.root()
        up = None
        up_node = root.getNode("up")
        if not up_node.empty():
            up = _number(up_node, "up", path)
            if up not in (0, 1, 2):
                raise InputError(path, f"'up' must be 0, 1 or 2, not {up}")
        seq = root.getNode("cameras")
        if not seq.empty():
            if not seq.isSeq() or seq.size() == 0:
                raise InputError(path, "'cameras' must be a non-empty sequence of maps")
            cams = []
            for i in range(seq.size()):
                entry = seq.at(i)
                if not entry.isMap():
                    raise InputError(path, f"camera {i} is not a map")
                name_node = entry.getNode("name")
                if name_node.empty() or not name_node.isString():
                    raise InputError(path, f"camera {i} has no 'name'")
                cam_name = name_node.string()
                cams.append(_camera_from_node(entry, cam_name, path, sizes.get(cam_name)))
            _check_names(cams, path)
            return cams, up
        if not root.getNode("M1").empty():
            return _stereo(root, path, sizes, stereo_names), up
        cam_name = name or path.stem
        return [_camera_from_node(root, cam_name, path, sizes.get(cam_name))], up
    finally:
        fs.release()


def _stereo(root, path: Path, sizes, names: tuple[str, str]) -> list[Camera]:
    """OpenCV's stereo_calib layout: camera 1 at the world origin, camera 2 at (R, T)."""
    cams = []
    for i, cam_name in enumerate(names, start=1):
        k_node, d_node = root.getNode(f"M{i}"), root.getNode(f"D{i}")
        if k_node.empty():
            raise InputError(path, f"stereo calibration lacks M{i}")
        K = _matrix(k_node, f"M{i}", path, 9).reshape(3, 3)
        dist = _distortion(None if d_node.empty() else d_node, f"D{i}", path)
        if i == 1:
            R, t = np.eye(3), np.zeros(3)
        else:
            r_node, t_node = root.getNode("R"), root.getNode("T")
            if r_node.empty() or t_node.empty():
                raise InputError(path, "stereo calibration lacks R and T (camera 2 from camera 1)")
            R = _matrix(r_node, "R", path, 9).reshape(3, 3)
            t = _matrix(t_node, "T", path, 3).reshape(3)
        width, height = _image_size(root, path, sizes.get(cam_name), cam_name)
        cam = Camera(cam_name, K, dist, R, t, width, height)
        cam.validate(path)
        cams.append(cam)
    return cams


def _check_names(cams: list[Camera], path: Path) -> None:
    seen = set()
    for cam in cams:
        if not cam.name or cam.name in seen or "/" in cam.name or "\\" in cam.name:
            raise InputError(path, f"camera name {cam.name!r} is empty, repeated or not a folder name")
        seen.add(cam.name)


def write_filestorage(path: str | Path, cameras: list[Camera], up: int | None = None) -> None:
    """Write cameras as an OpenCV FileStorage file (one camera: the flat layout of
    OpenCV's calibration sample; several: a ``cameras`` sequence), atomically."""
    import cv2

    from ..output import atomic_file

    path = Path(path)
    with atomic_file(path) as tmp:
        # FileStorage picks the format from the suffix, so keep it on the temporary name.
        target = tmp.with_name(tmp.name + path.suffix)
        fs = cv2.FileStorage(str(target), cv2.FILE_STORAGE_WRITE)
        try:
            if up is not None:
                fs.write("up", int(up))
            if len(cameras) == 1:
                _write_camera(fs, cameras[0])
            else:
                fs.startWriteStruct("cameras", cv2.FileNode_SEQ)
                for cam in cameras:
                    fs.startWriteStruct("", cv2.FileNode_MAP)
                    fs.write("name", cam.name)
                    _write_camera(fs, cam)
                    fs.endWriteStruct()
                fs.endWriteStruct()
        finally:
            fs.release()
        target.replace(tmp)


def _write_camera(fs, cam: Camera) -> None:
    fs.write("image_width", int(cam.width))
    fs.write("image_height", int(cam.height))
    fs.write("camera_matrix", np.asarray(cam.K))
    fs.write("distortion_coefficients", np.asarray(cam.dist).reshape(5, 1))
    fs.write("R", np.asarray(cam.R))
    fs.write("T", np.asarray(cam.t).reshape(3, 1))


def camera_from_projection(P: np.ndarray, name: str, width: int, height: int,
                           source: str | Path | None = None) -> Camera:
    """Decompose ``P = K [R | t]`` into a validated `Camera` (no distortion).

    The RQ factorisation of P's left 3×3 block gives K (upper triangular) and R;
    signs are fixed so that K's diagonal is positive and det R = +1, and the
    overall scale of P (it is defined up to one) so that K[2, 2] = 1.
    """
    P = np.asarray(P, dtype=np.float64).reshape(3, 4)
    where = source if source is not None else "projection matrix"
    if not np.all(np.isfinite(P)):
        raise InputError(where, "the projection matrix has a NaN or infinite value")
    M = P[:, :3]
    if abs(np.linalg.det(M)) < 1e-12 * max(1.0, np.abs(M).max()) ** 3:
        raise InputError(where, "the projection matrix's left 3×3 block is singular")
    # P is defined up to scale, also its sign: make det M > 0 so that R can be proper.
    if np.linalg.det(M) < 0:
        P = -P
        M = P[:, :3]
    K, R = linalg.rq(M)
    D = np.diag(np.sign(np.diag(K)))  # D² = I moves the signs from K to R
    K, R = K @ D, D @ R
    # det K > 0 (positive diagonal) and det M > 0 give det R > 0.
    scale = K[2, 2]
    t = np.linalg.solve(K, P[:, 3])
    K = K / scale
    K[2] = [0.0, 0.0, 1.0]
    K[1, 0] = K[2, 0] = K[2, 1] = 0.0
    cam = Camera(name, K, np.zeros(5), R, t, int(width), int(height))
    cam.validate(where)
    return cam


def read_projection_matrix(path: str | Path, name: str | None = None,
                           size: tuple[int, int] | None = None) -> Camera:
    """A camera from a text file of the 12 entries of its 3×4 projection matrix.

    Parameters
    ----------
    path : str or Path
    name : str, optional
        Default: the file's stem.
    size : (width, height)
        The image size (from the camera's images).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read ({reason(exc)})") from None
    # Lines starting with '#' are comments; anything else must be numbers.
    words = [w for line in text.splitlines() if not line.lstrip().startswith("#")
             for w in line.replace(",", " ").split()]
    try:
        values = np.array([float(w) for w in words])
    except ValueError:
        raise InputError(path, "a projection-matrix file must hold 12 numbers (3 rows of 4)") from None
    if values.size != 12:
        raise InputError(path, f"a projection-matrix file must hold 12 numbers, not {values.size}")
    if size is None:
        raise InputError(path, "no images to take the camera's image size from")
    return camera_from_projection(values.reshape(3, 4), name or path.stem, size[0], size[1], path)
