"""``mcubed run`` and ``mcubed convert``: the pipeline from any input, and its summary."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ..errors import McubedError
from .options import (
    _print_json,
    _same_or_inside,
    _voxel_options,
    check_output_folder,
    parameters_from_args,
)

#: Stages of `mcubed.pipeline.run` in the order they happen (for the summary).
STAGE_ORDER = ("surface", "split", "merge", "matching", "identification", "registration",
               "skeleton", "labelling")
#: What a result folder written by `mcubed.export.write_result` holds.
RESULT_FILES = frozenset({"motion.npz", "ellipsoids.npz", "skeleton.bvh", "subject.glb", "run.json", "report"})


_RUN_EXAMPLES = """\
examples:
  mcubed run volumes.npz --out result/
  mcubed run frames/ --out result/                # folder of .npy frames + grid.json
  mcubed run volumes.npz --out result/ --matching paper --grouping seed --curve paper
  mcubed run volumes.npz --out result/ --split-fraction 0.02 --no-iterative --json

  mcubed run scan.nii.gz --out result/            # 4-D NIfTI (or NRRD, binvox frames)
  mcubed run horse.npz --out result/ --voxel-size 0.02   # mesh sequence, voxelised
  mcubed run stacks/ --out result/                # grid.json + per-frame slice images
  mcubed run frames/ --out result/ --dask tcp://head:8786  # per-frame stages on a cluster
  mcubed run studio/ --out result/ --resolution 128  # camera images, carved (mcubed carve --help)

INPUT is an .npz with occupancy [T, X, Y, Z] (bool or integer), origin [3],
voxel_size and optional fps and up, or a folder of per-frame .npy volumes with a
grid.json holding the same metadata (see the README, "Input contract"). Other
kinds are detected from the path: NRRD, NIfTI and binvox files (or folders of
them), a grid.json beside per-frame folders of slice images (PNG/TIFF) or
multi-page TIFFs, mesh sequences (.npz of vertices and faces, or a folder of per-frame
.obj/.ply/.off/.stl/.glb) and point clouds (.npz of points and point_offsets, or
a folder of per-frame .ply/.xyz), the last two voxelised (--voxel-size).
DIR receives motion.npz, ellipsoids.npz, skeleton.bvh, subject.glb (skinned,
animated glTF 2.0), run.json and report/index.html (see 'mcubed view DIR'); it
is written atomically (complete or not at all) and replaces an earlier result.
"""

def _stage_rows(timings: dict[str, float]) -> list[str]:
    known = [s for s in STAGE_ORDER if s in timings]
    return known + sorted(s for s in timings if s not in STAGE_ORDER)


def run_summary(result, input_path: Path, out_dir: Path, read_seconds: float,
                run_seconds: float, write_seconds: float) -> dict:
    """The figures ``mcubed run`` prints, as a JSON-able dict."""
    n = result.n_frames
    grid = result.grid
    parents = [int(p) for p in result.joint_parents]
    names = list(result.joint_names)
    stages = {s: {"seconds": float(result.timings[s]),
                  "ms_per_frame": 1000.0 * float(result.timings[s]) / n}
              for s in _stage_rows(result.timings)}
    total = read_seconds + run_seconds + write_seconds
    return {
        "input": str(input_path),
        "output": str(out_dir),
        "files": sorted(p.name for p in out_dir.iterdir()) if out_dir.is_dir() else [],
        "frames": n,
        "grid_shape": list(grid.shape),
        "voxel_size": grid.voxel_size,
        "fps": grid.fps,
        "n_bodies": result.n_bodies,
        "bodies": list(result.body_names),
        "n_joints": len(names),
        "joints": [{"name": names[j], "body": result.body_names[j],
                    "parent": names[parents[j]] if parents[j] >= 0 else None}
                   for j in range(len(names))],
        "stages": stages,
        "pipeline_seconds": run_seconds,
        "read_seconds": read_seconds,
        "write_seconds": write_seconds,
        "total_seconds": total,
        "total_ms_per_frame": 1000.0 * total / n,
    }


def format_run_summary(s: dict) -> str:
    """Human-readable form of `run_summary`."""
    shape = "×".join(str(v) for v in s["grid_shape"])
    lines = [
        f"{s['input']}: {s['frames']} frames of {shape} voxels "
        f"(voxel size {s['voxel_size']:g}, {s['fps']:g} fps)",
        f"wrote {s['output']}/ ({', '.join(s['files'])})",
        "",
        f"bodies  {s['n_bodies']}",
        f"joints  {s['n_joints']} (joint <- parent joint)",
    ]
    width = max(len(j["name"]) for j in s["joints"]) if s["joints"] else 4
    for j in s["joints"]:
        lines.append(f"  {j['name']:<{width}}  " + (f"<- {j['parent']}" if j["parent"] else "(root)"))
    lines += ["", f"{'time per stage':<16}{'s':>9}{'ms/frame':>11}"]
    n = s["frames"]

    def row(label: str, seconds: float) -> str:
        return f"  {label:<14}{seconds:9.2f}{1000.0 * seconds / n:11.1f}"

    lines.append(row("reading", s["read_seconds"]))
    for stage, v in s["stages"].items():
        lines.append(row(stage, v["seconds"]))
    lines.append(row("writing", s["write_seconds"]))
    lines.append(row("total", s["total_seconds"]))
    return "\n".join(lines)


def cmd_run(args: argparse.Namespace) -> int:
    from ..export import write_result
    from ..inputs import open_input
    from ..pipeline import run

    params = parameters_from_args(args)
    input_path = Path(args.input)
    out_dir = Path(args.out)
    # Everything is checked before the (long) run and before anything is created.
    check_output_folder(out_dir, RESULT_FILES, "an mcubed result")
    if input_path.exists() and _same_or_inside(input_path, out_dir):
        raise McubedError(f"{out_dir}: the output folder would replace the input {input_path}")
    start = time.perf_counter()
    volumes = open_input(input_path, _voxel_options(args))
    read_seconds = time.perf_counter() - start
    start = time.perf_counter()
    if getattr(args, "dask", None):
        from ..parallel import DaskEngine

        with DaskEngine(args.dask) as engine:
            result = run(volumes, params, show_progress=not args.quiet, engine=engine)
    else:
        result = run(volumes, params, show_progress=not args.quiet)
    run_seconds = time.perf_counter() - start
    start = time.perf_counter()
    write_result(result, out_dir, volumes=volumes, report=not args.no_report, show_progress=not args.quiet)
    write_seconds = time.perf_counter() - start
    summary = run_summary(result, input_path, out_dir, read_seconds, run_seconds, write_seconds)
    if args.json:
        _print_json(summary)
    elif not args.quiet:
        print(format_run_summary(summary))
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    import numpy as np

    from ..inputs import input_kind, open_input
    from ..volumes import save_volumes

    input_path, out = Path(args.input), Path(args.out)
    if out.suffix.lower() != ".npz":
        raise McubedError(f"{out}: the output must be an .npz file")
    if out.is_dir():
        raise McubedError(f"{out}: is a folder")
    if input_path.exists() and out.resolve() == input_path.resolve():
        raise McubedError(f"{out}: would overwrite the input")
    kind = input_kind(input_path)
    volumes = open_input(input_path, _voxel_options(args), kind)
    occupancy = np.empty((volumes.n_frames,) + volumes.grid.shape, dtype=bool)
    for t in range(volumes.n_frames):
        occupancy[t] = volumes.frame(t)
    save_volumes(out, occupancy, volumes.grid)
    if not args.quiet:
        g = volumes.grid
        print(f"{input_path} ({kind}) -> {out}: {volumes.n_frames} frames of "
              f"{'×'.join(map(str, g.shape))} voxels of {g.voxel_size:g}, origin {list(g.origin)}, "
              f"fps {g.fps:g}, up {g.up}")
    return 0


# --------------------------------------------------------------------------- carve (step 0)
