"""What the report shows, gathered from a result folder (and optionally its input).

Everything the viewer draws is given in the Y-up axes of BVH and glTF
(`mcubed.bvh.bvh_axes`), so three.js needs no axis conversion; large arrays are
base64 of little-endian typed arrays (Float32, Int16), which the page turns
into JavaScript typed arrays without parsing numbers.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..bvh import bvh_axes
from ..errors import InputError
from ..progress import progress

__all__ = ["ReportData", "load_report_data", "recorded_input", "viewer_data", "voxel_samples"]

#: Surface voxels per frame the viewer draws at most: enough to see the shape,
#: small enough that 100 frames stay a few MB.
MAX_VOXELS_PER_FRAME = 2500


@dataclass
class ReportData:
    """The arrays of one result folder that the report needs.

    Attributes
    ----------
    motion : dict of str to ndarray
        ``motion.npz``.
    ellipsoids : dict of str to ndarray
        ``ellipsoids.npz``.
    run : dict
        ``run.json`` (parameters, timings), empty for results written before it existed.
    """

    folder: Path
    motion: dict
    ellipsoids: dict
    run: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.motion["joint_positions"].shape[0])

    @property
    def axes(self) -> np.ndarray:
        return bvh_axes(int(self.motion["up"]))


def _load_npz(path: Path, keys: tuple[str, ...]) -> dict:
    try:
        with np.load(path) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise InputError(path, f"missing {', '.join(missing)} (not an mcubed result?)")
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise InputError(path, "no such file (not an mcubed result folder?)") from None
    except (OSError, ValueError) as exc:
        raise InputError(path, f"unreadable ({exc})") from None


def load_report_data(folder: str | Path) -> ReportData:
    """Read a result folder written by `mcubed.export.write_result`.

    Raises
    ------
    InputError
        When a file is missing or unreadable.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder (expected an mcubed result folder)")
    motion = _load_npz(folder / "motion.npz", ("joint_names", "joint_parents", "joint_positions", "fps", "up",
                                                "voxel_size", "origin", "voxel_labels", "voxel_label_offsets"))
    ellipsoids = _load_npz(folder / "ellipsoids.npz", ("parameters", "body", "n_passes"))
    run = {}
    if (folder / "run.json").is_file():
        try:
            run = json.loads((folder / "run.json").read_text())
        except (OSError, ValueError) as exc:
            raise InputError(folder / "run.json", f"unreadable ({exc})") from None
    return ReportData(folder=folder, motion=motion, ellipsoids=ellipsoids, run=run)


def recorded_input(folder: str | Path) -> Path | None:
    """The input a result folder's ``run.json`` records, if it still exists
    (relative to the folder first, then absolute)."""
    folder = Path(folder)
    try:
        run = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError):
        return None
    for path in (folder / run["input_relative"] if "input_relative" in run else None,
                 Path(run["input"]) if "input" in run else None):
        if path is not None and path.exists():
            return path
    return None


def b64(array: np.ndarray, dtype) -> str:
    """Base64 of an array as a little-endian typed array."""
    return base64.b64encode(np.ascontiguousarray(array, dtype=np.dtype(dtype).newbyteorder("<")).tobytes()).decode()


def voxel_samples(volumes, labels: np.ndarray, offsets: np.ndarray, max_per_frame: int = MAX_VOXELS_PER_FRAME,
                  show: bool = False):
    """Evenly spaced surface voxels of every frame with their bodies, frame by frame.

    Parameters
    ----------
    volumes : VolumeSequence
        The result's input.
    labels, offsets : ndarray
        ``voxel_labels`` and ``voxel_label_offsets`` of ``motion.npz``.
    max_per_frame : int
    show : bool
        A progress bar on stderr (when it is a terminal).

    Returns
    -------
    ijk : ndarray [S, 3] int16
        Voxel indices, frames concatenated.
    body : ndarray [S] int16
    counts : ndarray [T] int
        Samples per frame.
    """
    from scipy import ndimage

    ijk, body, counts = [], [], []
    for t in progress(range(volumes.n_frames), "report", show):
        occ = np.asarray(volumes.frame(t), dtype=bool)
        idx = np.argwhere(occ)  # flatnonzero order, as the labels
        lab = labels[offsets[t]:offsets[t + 1]]
        if len(lab) != len(idx):
            raise InputError(volumes.frame_source(t), f"frame {t} has {len(idx)} occupied voxels but the result "
                                                       f"labels {len(lab)}: not this result's input")
        if len(idx) == 0:  # an empty frame (bridged by the pipeline): nothing to show
            counts.append(0)
            continue
        # Erode only the occupied box (padded by one empty voxel), not the grid.
        lo, hi = idx.min(axis=0), idx.max(axis=0) + 1
        crop = np.pad(occ[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]], 1)
        surface = ~ndimage.binary_erosion(crop)[crop]  # same C order as idx
        pick = np.flatnonzero(surface)
        if len(pick) > max_per_frame:
            pick = pick[np.linspace(0, len(pick) - 1, max_per_frame).round().astype(int)]
        ijk.append(idx[pick].astype(np.int16))
        body.append(lab[pick].astype(np.int16))
        counts.append(len(pick))
    return np.concatenate(ijk), np.concatenate(body), np.array(counts)


def _file_quaternions(params: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) in file axes of ellipsoid orientations given as
    (w, x, y, z) in world axes."""
    from scipy.spatial.transform import Rotation

    q = params[..., 6:10].reshape(-1, 4)
    r = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    return Rotation.from_matrix(axes @ r @ axes.T).as_quat().reshape(params.shape[:-1] + (4,))


def viewer_data(data: ReportData, volumes=None, palette: list[str] | None = None, show: bool = False) -> dict:
    """The JSON the viewer reads (see ``viewer.js``)."""
    m, e, a = data.motion, data.ellipsoids, data.axes
    joints = m["joint_positions"] @ a.T
    parents = [int(p) for p in m["joint_parents"]]
    travel = np.linalg.norm(joints - joints[:1], axis=-1).max(axis=0)
    stages = [{"name": "final", "params": e["parameters"], "body": e["body"]}]
    for k in range(int(e["n_passes"])):
        depth = int(e.get(f"pass{k}_depth", 0))
        stages.append({"name": f"pass {k} (depth {depth})", "params": e[f"pass{k}_parameters"],
                       "body": e[f"pass{k}_body"]})
    out_stages = []
    for s in stages:
        p = s["params"]
        centre = p[..., :3] @ a.T
        quat = _file_quaternions(p, a)
        packed = np.concatenate([centre, p[..., 3:6], quat], axis=-1)  # [T, N, 10]
        out_stages.append({"name": s["name"], "count": int(p.shape[1]), "body": [int(b) for b in s["body"]],
                           "data": b64(packed, np.float32)})
    out = {
        "frames": data.n_frames,
        "fps": float(m["fps"]),
        "voxelSize": float(m["voxel_size"]),
        "names": [str(n) for n in m["joint_names"]],
        "parents": parents,
        "joints": b64(joints, np.float32),
        "movingJoint": int(np.argmax(travel)),
        "stages": out_stages,
        "palette": palette or [],
        "voxels": None,
        # Where the subject faces (file axes), for the camera: +Z without voxels.
        "forward": [0.0, 0.0, 1.0],
    }
    if volumes is not None:
        from ..naming import body_axes

        ijk, body, counts = voxel_samples(volumes, m["voxel_labels"], m["voxel_label_offsets"], show=show)
        first = np.asarray(m["origin"], dtype=float) + float(m["voxel_size"]) * ijk[: counts[0]]
        root = first[body[: counts[0]] == 0]
        if len(root) >= 3:
            axes = body_axes(root, int(m["up"]), m["joint_positions"][-1, 0] - m["joint_positions"][0, 0],
                             float(np.ptp(first, axis=0).max()))
            out["forward"] = (a @ axes.forward).tolist()
        # File position of voxel ijk: A (origin + s ijk) = (s A) ijk + A origin.
        linear = float(m["voxel_size"]) * a
        offset = a @ np.asarray(m["origin"], dtype=float)
        out["voxels"] = {"ijk": b64(ijk, np.int16), "body": b64(body, np.int16),
                         "counts": [int(c) for c in counts], "linear": linear.tolist(),
                         "offset": offset.tolist()}
    return out
