"""Ground truth of a synthetic sequence, as written by the generators and read by
`mcubed evaluate`.

The layout mirrors ``motion.npz`` so that a result and its ground truth compare
key by key:

``joint_names`` [J] str, ``joint_parents`` [J] int (-1 for the root),
``joint_positions`` [T, J, 3] world; joint ``j`` is where body ``j`` turns about
its parent body (the root joint is a reference point of the root body), so joints
and bodies correspond one to one.
``body_names`` [B] str, ``body_transforms`` [T, B, 4, 4]: a point x0 of body b in
frame 0 is at ``M[t, b] @ inv(M[0, b]) @ x0`` in frame t.
``voxel_labels`` int32: body index of every occupied voxel, frames concatenated,
each frame in `numpy.flatnonzero` order (-1 where no body claims it);
``voxel_label_offsets`` [T + 1].
``origin`` [3], ``voxel_size``, ``grid_shape`` [3], ``fps``, ``up``, ``subject`` str.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .output import save_npz

_KEYS = (
    "joint_names",
    "joint_parents",
    "joint_positions",
    "body_names",
    "body_transforms",
    "voxel_labels",
    "voxel_label_offsets",
    "origin",
    "voxel_size",
    "grid_shape",
)


@dataclass
class GroundTruth:
    """True skeleton, motion and segmentation of a synthetic sequence."""

    subject: str
    joint_names: list[str]
    joint_parents: np.ndarray  # [J] int
    joint_positions: np.ndarray  # [T, J, 3]
    body_names: list[str]
    body_transforms: np.ndarray  # [T, B, 4, 4]
    voxel_labels: np.ndarray  # [N] int32
    voxel_label_offsets: np.ndarray  # [T + 1] int64
    origin: np.ndarray  # [3]
    voxel_size: float
    grid_shape: tuple[int, int, int]
    fps: float
    up: int

    @property
    def n_frames(self) -> int:
        return int(self.joint_positions.shape[0])

    def frame_labels(self, t: int) -> np.ndarray:
        """Body index of the occupied voxels of frame ``t`` in flatnonzero order."""
        return self.voxel_labels[self.voxel_label_offsets[t] : self.voxel_label_offsets[t + 1]]

    def save(self, path: str | Path) -> None:
        """Write the ground truth as an ``.npz`` (atomically)."""
        save_npz(
            path,
            compress=True,
            subject=np.str_(self.subject),
            joint_names=np.array(self.joint_names, dtype=str),
            joint_parents=np.asarray(self.joint_parents, dtype=np.int64),
            joint_positions=np.asarray(self.joint_positions, dtype=float),
            body_names=np.array(self.body_names, dtype=str),
            body_transforms=np.asarray(self.body_transforms, dtype=float),
            voxel_labels=np.asarray(self.voxel_labels, dtype=np.int32),
            voxel_label_offsets=np.asarray(self.voxel_label_offsets, dtype=np.int64),
            origin=np.asarray(self.origin, dtype=float),
            voxel_size=np.float64(self.voxel_size),
            grid_shape=np.asarray(self.grid_shape, dtype=np.int64),
            fps=np.float64(self.fps),
            up=np.int64(self.up),
        )

    @classmethod
    def load(cls, path: str | Path) -> "GroundTruth":
        """Read and validate a ground-truth ``.npz``."""
        path = Path(path)
        if not path.is_file():
            raise InputError(path, "no such ground-truth file")
        try:
            with np.load(path, allow_pickle=False) as f:
                missing = [k for k in _KEYS if k not in f.files]
                if missing:
                    raise InputError(path, f"missing key '{missing[0]}' in ground truth")
                data = {k: f[k] for k in f.files}
        except InputError:
            raise
        except Exception as exc:
            raise InputError(path, f"not a readable ground-truth .npz ({type(exc).__name__})") from None
        gt = cls(
            subject=str(data.get("subject", path.stem)),
            joint_names=[str(n) for n in data["joint_names"]],
            joint_parents=data["joint_parents"].astype(np.int64),
            joint_positions=data["joint_positions"].astype(float),
            body_names=[str(n) for n in data["body_names"]],
            body_transforms=data["body_transforms"].astype(float),
            voxel_labels=data["voxel_labels"].astype(np.int32),
            voxel_label_offsets=data["voxel_label_offsets"].astype(np.int64),
            origin=data["origin"].astype(float),
            voxel_size=float(data["voxel_size"]),
            grid_shape=tuple(int(s) for s in data["grid_shape"]),  # type: ignore[arg-type]
            fps=float(data.get("fps", 15.0)),
            up=int(data.get("up", 2)),
        )
        t, j = gt.joint_positions.shape[:2]
        if gt.joint_positions.shape != (t, j, 3) or len(gt.joint_names) != j:
            raise InputError(path, "joint_positions must be [T, J, 3] with J joint names")
        if gt.voxel_label_offsets.shape != (t + 1,) or gt.voxel_label_offsets[-1] != gt.voxel_labels.size:
            raise InputError(path, "voxel_label_offsets must be [T + 1] and end at len(voxel_labels)")
        return gt
