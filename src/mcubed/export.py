"""Writing a pipeline `Result` in the output contract (see the README).

``DIR/motion.npz``
    ``joint_names`` [J], ``joint_parents`` [J] (-1 for the root),
    ``joint_positions`` [T, J, 3] (world units), ``body_names`` [B],
    ``body_transforms`` [T, B, 4, 4] (a point x0 of body b in frame 0 is at
    ``M[t, b] @ inv(M[0, b]) @ x0`` in frame t), ``voxel_labels`` (body of every
    occupied input voxel, frames concatenated, each frame in `numpy.flatnonzero`
    order, -1 unassigned) and ``voxel_label_offsets`` [T + 1]; plus the grid
    (``origin``, ``voxel_size``, ``grid_shape``, ``fps``, ``up``),
    ``root_translation`` [T, 3] and ``joint_rotations`` [T, J, 3, 3] (each body's
    rotation from the reference frame, in world axes).
    Joint j is where body j hangs from its parent body, so J = B.
``DIR/ellipsoids.npz``
    The tracked ellipsoids that define the final bodies: ``parameters``
    [T, N, 10] (centre xyz, radii abc, orientation quaternion wxyz, world units),
    ``path`` [N] (the path index of each, 0..N-1), ``body`` [N], ``voxel_counts``
    [T, N], ``fitting_error`` [T, N] (world units); and every pass of steps 1–3
    under ``pass{k}_parameters``, ``pass{k}_body``, ``pass{k}_depth``,
    ``pass{k}_t_split``, ``pass{k}_t_sp``, ``pass{k}_integrals``, plus the
    per-frame repairs of the first pass (``splits``, ``merges``, ``raw_counts``).
``DIR/subject.glb``
    The subject's surface in the reference frame, skinned to the skeleton and
    animated with its motion (glTF 2.0, `mcubed.gltf`); written when the input
    volumes are passed to `write_result` (as ``mcubed run`` and ``demo`` do).
``DIR/run.json``
    Frames, body and joint names, the parameters used and the seconds per stage.
``DIR/report/index.html``
    A self-contained page about the result (`mcubed.report`); written with the
    input volumes, like ``subject.glb``.
``DIR/skeleton.bvh``
    Hierarchy from the skeleton, joints named by `mcubed.naming`, rest offsets
    from the reference frame (frame 0), in BVH's Y-up axes (`mcubed.bvh.bvh_axes`),
    root translation + ZXY joint rotations per frame, frame time 1 / fps. Its
    forward kinematics, mapped back by ``bvh_axes(up).T``, reproduce
    ``joint_positions``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .bvh import (
    BvhMotion,
    BvhSkeleton,
    bvh_axes,
    matrix_to_euler,
    motion_from_transforms,
    unwrap_euler,
    write_bvh,
)
from .ellipsoid import rotation_to_quaternion
from .matching import Paths
from .output import atomic_directory, atomic_file, save_npz
from .pipeline import Result

ROTATION_ORDER = "ZXY"


def motion_arrays(result: Result) -> dict[str, np.ndarray]:
    """The arrays of ``motion.npz``."""
    grid = result.grid
    return {
        "joint_names": np.array(result.joint_names, dtype=str),
        "joint_parents": np.asarray(result.joint_parents, dtype=np.int64),
        "joint_positions": result.joint_positions,
        "body_names": np.array(result.body_names, dtype=str),
        "body_transforms": result.body_transforms,
        "voxel_labels": result.voxel_labels.astype(np.int16),
        "voxel_label_offsets": result.voxel_label_offsets.astype(np.int64),
        "root_translation": result.joint_positions[:, 0] - result.joint_positions[0, 0],
        "joint_rotations": result.motion.rotations,
        "origin": np.asarray(grid.origin, dtype=float),
        "voxel_size": np.float64(grid.voxel_size),
        "grid_shape": np.asarray(grid.shape, dtype=np.int64),
        "fps": np.float64(grid.fps),
        "up": np.int64(grid.up),
    }


def _world_parameters(paths: Paths, result: Result) -> np.ndarray:
    grid = result.working_grid
    centers = grid.to_world(paths.centers)
    radii = paths.radii * grid.voxel_size
    quats = rotation_to_quaternion(paths.axes)
    return np.concatenate([centers, radii, quats], axis=-1)


def ellipsoid_arrays(result: Result) -> dict[str, np.ndarray]:
    """The arrays of ``ellipsoids.npz``."""
    vs = result.working_grid.voxel_size
    out = {
        "parameters": _world_parameters(result.paths, result),
        "path": np.arange(result.paths.n_paths, dtype=np.int64),
        "body": np.asarray(result.body_of_path, dtype=np.int64),
        "voxel_counts": result.paths.counts.astype(np.int64),
        "fitting_error": result.paths.errors * vs,
        "n_passes": np.int64(len(result.passes)),
    }
    for k, p in enumerate(result.passes):
        out[f"pass{k}_parameters"] = _world_parameters(p.paths, result)
        out[f"pass{k}_body"] = np.asarray(p.body_of_path, dtype=np.int64)
        out[f"pass{k}_depth"] = np.int64(p.depth)
        out[f"pass{k}_t_split"] = np.float64(p.thresholds.t_split * vs)
        out[f"pass{k}_t_sp"] = np.float64(p.t_sp * vs)
        out[f"pass{k}_integrals"] = p.integrals * vs
    first = result.passes[0].paths
    out["splits"] = first.splits.astype(np.int64)
    out["merges"] = first.merges.astype(np.int64)
    out["raw_counts"] = first.raw_counts.astype(np.int64)
    return out


def bvh_frame(result: Result) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Joint positions [T, J, 3] and body rotations [T, J, 3, 3] of the result in
    the Y-up axes of BVH and glTF (`mcubed.bvh.bvh_axes`), and that map [3, 3].

    A file position ``q`` is the world position ``A.T @ q``.
    """
    a = bvh_axes(result.grid.up)
    pos = result.joint_positions @ a.T
    rots = a @ result.motion.rotations @ a.T
    return pos, rots, a


def bvh_motion(result: Result) -> BvhMotion:
    """The BVH of the result.

    Rest pose: the reference frame (frame 0), whose voxels define the bodies, the
    labels and the mesh of ``subject.glb``; so the BVH's rest offsets, the glTF
    bind pose and the mesh agree. Axes: BVH's Y up (`mcubed.bvh.bvh_axes`), so
    the subject stands upright in the importers; positions stay in world units
    (the voxel size times voxels). Root: OFFSET 0 and absolute position
    channels, which three.js and Blender read alike. Rotation channels ``ZXY``
    on every joint, frame time 1 / fps.

    With motion-derived joints the skeleton is rigid, so root translation plus
    the bodies' rotations reproduce every joint. The paper's per-frame joints move
    within their bodies; for them every joint also gets position channels that
    carry its frame-by-frame offset, so the file still reproduces them exactly.
    """
    names = result.joint_names
    parents = result.joint_parents
    pos, rots, _ = bvh_frame(result)
    rest = pos[0]
    frame_time = 1.0 / result.grid.fps
    motion = motion_from_transforms(names, parents, rest, pos[:, 0], rots, frame_time, order=ROTATION_ORDER)
    if result.parameters.joints != "paper":
        return motion
    # Offsets that move with the paper's joints: the position channels hold, in
    # the parent's rotated frame, how far each joint is from its rest offset.
    sk = motion.skeleton
    blocks = [pos[:, 0]]
    channels = [sk.channels[0]]
    for j in range(len(names)):
        local = rots[:, j] if j == 0 else np.swapaxes(rots[:, parents[j]], -1, -2) @ rots[:, j]
        angles = unwrap_euler(matrix_to_euler(local, ROTATION_ORDER), flip_branches=True)
        if j > 0:
            p = parents[j]
            bone = np.einsum("tji,tj->ti", rots[:, p], pos[:, j] - pos[:, p])
            blocks.append(bone - sk.offsets[j])
            channels.append(["Xposition", "Yposition", "Zposition", *sk.channels[j]])
        blocks.append(angles)
    skeleton = BvhSkeleton(names=sk.names, parents=sk.parents, offsets=sk.offsets,
                           channels=channels, end_sites=sk.end_sites)
    return BvhMotion(skeleton=skeleton, frame_time=frame_time, values=np.concatenate(blocks, axis=1))


def run_info(result: Result, volumes=None, out_dir: Path | None = None) -> dict:
    """The contents of ``run.json``: what the run used and how long it took, and
    where its input was (absolute, and relative to ``out_dir``), for the report."""
    import os
    from dataclasses import asdict

    source = getattr(volumes, "source", None)
    where = {}
    if source is not None:
        where["input"] = str(Path(source).resolve())
        if out_dir is not None:
            where["input_relative"] = os.path.relpath(Path(source).resolve(), Path(out_dir).resolve())
    return {
        **where,
        "frames": int(result.n_frames),
        "bodies": list(result.body_names),
        "joints": list(result.joint_names),
        "parameters": asdict(result.parameters),
        "timings": {k: float(v) for k, v in result.timings.items()},
    }


def write_result(result: Result, out_dir: str | Path, volumes=None, report: bool = True,
                 show_progress: bool = False, title: str | None = None) -> Path:
    """Write a result folder, atomically: it appears complete or not at all.

    Parameters
    ----------
    result : Result
    out_dir : path
    volumes : VolumeSequence, optional
        The run's input. Its frame 0 (the reference frame) gives the mesh of
        ``subject.glb`` and its voxels the viewer of ``report/``; without it
        those two are not written.
    report : bool
        Write ``report/index.html`` (needs ``volumes``).
    show_progress : bool
        A progress bar for the report's pass over the frames (stderr, a terminal).
    title : str, optional
        The report's title (default: from ``out_dir``'s name).

    Returns
    -------
    Path
        ``out_dir``, holding ``motion.npz``, ``ellipsoids.npz``, ``skeleton.bvh``,
        ``run.json`` and, with ``volumes``, ``subject.glb`` and ``report/``.
    """
    from .gltf import result_glb

    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as tmp:
        save_npz(tmp / "motion.npz", **motion_arrays(result))
        save_npz(tmp / "ellipsoids.npz", **ellipsoid_arrays(result))
        write_bvh(tmp / "skeleton.bvh", bvh_motion(result))
        with atomic_file(tmp / "run.json") as f:
            f.write_text(json.dumps(run_info(result, volumes, out_dir), indent=1) + "\n")
        if volumes is not None:
            result_glb(result, np.asarray(volumes.frame(0), dtype=bool), tmp / "subject.glb")
            if report:
                from .report import report_title, write_report

                write_report(tmp, volumes, tmp / "report", show_progress=show_progress,
                             title=title or report_title(out_dir))
    return out_dir
