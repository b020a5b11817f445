"""Peak memory of `mcubed run` on a long folder input.

Writes the built-in human as a folder of per-frame ``.npy`` volumes (the input
layout for sequences too long for one file) plus ``grid.json``, then runs
``mcubed run`` on it in a child process and reports the child's peak resident
memory (from the operating system's accounting) and its wall time.

Usage::

    python benchmarks/bench_memory.py                    # 1000 frames at 128³
    python benchmarks/bench_memory.py --frames 300 --resolution 128 --keep /tmp/seq

The folder takes 2 MB per frame at 128³ (uncompressed bool); it is written to a
temporary directory and removed afterwards unless ``--keep`` names one.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mcubed.synth.subjects import human
from mcubed.synth.voxelize import fit_grid, voxelize_model


def write_folder(folder: Path, frames: int, resolution: int) -> None:
    seq = human(n_frames=frames)
    lo, hi = seq.model.swept_bounds(seq.body_transforms)
    grid = fit_grid(lo, hi, resolution, fps=seq.fps, up=seq.model.up)
    folder.mkdir(parents=True, exist_ok=True)
    for t in range(frames):
        occ, _ = voxelize_model(seq.model, seq.body_transforms[t], grid)
        np.save(folder / f"{t:06d}.npy", occ)
    (folder / "grid.json").write_text(json.dumps(grid.metadata()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--keep", help="write the frames here and keep them")
    args = ap.parse_args(argv)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="mcubed-mem-"))
    try:
        folder = work / "frames"
        if not (folder / "grid.json").exists():
            start = time.perf_counter()
            write_folder(folder, args.frames, args.resolution)
            print(f"wrote {args.frames} frames at {args.resolution}³ in {time.perf_counter() - start:.1f} s")
        cmd = [sys.executable, "-m", "mcubed", "run", str(folder), "--out", str(work / "result"), "--quiet"]
        start = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        seconds = time.perf_counter() - start
        if done.returncode != 0:
            print(done.stderr.strip())
            return done.returncode
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
        print(f"mcubed run on {args.frames} frames at {args.resolution}³ (folder input): "
              f"peak resident memory {peak_mb:.0f} MB, {seconds:.1f} s "
              f"({1000 * seconds / args.frames:.1f} ms/frame including reading and writing)")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
