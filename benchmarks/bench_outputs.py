"""Timings and sizes of the outputs people open: subject.glb and the HTML report.

Usage: ``.venv/bin/python benchmarks/bench_outputs.py [SUBJECT_FOLDER]``

SUBJECT_FOLDER is a folder written by ``mcubed demo`` (volumes.npz + result/);
without it the human is rendered and run at the demo's defaults (128³, 90
frames) into a temporary folder first. Reports the median of 3 runs of each
step (marching cubes + smoothing + decimation, skin weights, glTF document and
file, report data, figures, page) and the sizes of subject.glb and
report/index.html. Figures depend on the machine: quote them with this command.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from mcubed.bvh import bvh_axes
from mcubed.gltf import gltf_document, reference_skin, subject_mesh, write_glb
from mcubed.report import render_report
from mcubed.report.data import load_report_data, viewer_data
from mcubed.volumes import open_volumes


def _median(fn, repeats: int = 3):
    times, value = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), value


def main(folder: Path) -> None:
    volumes = open_volumes(folder / "volumes.npz")
    result = folder / "result"
    data = load_report_data(result)
    m = data.motion
    occ0 = np.asarray(volumes.frame(0), dtype=bool)
    labels0 = m["voxel_labels"][: m["voxel_label_offsets"][1]]
    origin, vs = m["origin"], float(m["voxel_size"])
    print(f"{folder}: {data.n_frames} frames, grid {tuple(int(s) for s in m['grid_shape'])}, "
          f"{int(occ0.sum())} voxels in frame 0, {len(m['joint_names'])} joints")
    t, mesh = _median(lambda: subject_mesh(occ0, origin, vs))
    print(f"  mesh (marching cubes, Taubin, decimation): {t:.3f} s, {len(mesh.faces)} triangles")
    t, skinned = _median(lambda: reference_skin(mesh, occ0, labels0, origin, vs))
    print(f"  skin weights: {t:.3f} s")
    with np.load(result / "motion.npz") as z:
        rotations = z["joint_rotations"]
    with tempfile.TemporaryDirectory() as tmp:
        def glb():
            doc = gltf_document(skinned, [str(n) for n in m["joint_names"]], m["joint_parents"],
                                m["joint_positions"], rotations, float(m["fps"]), bvh_axes(int(m["up"])))
            write_glb(Path(tmp) / "subject.glb", doc)
        t, _ = _median(glb)
        size = (Path(tmp) / "subject.glb").stat().st_size
    print(f"  glTF document + file: {t:.3f} s, subject.glb {size / 1e6:.2f} MB")
    t, _ = _median(lambda: viewer_data(data, volumes))
    print(f"  report viewer data (voxel samples of every frame): {t:.3f} s")
    t, page = _median(lambda: render_report(data, volumes))
    print(f"  report page (data + figures + page): {t:.3f} s, index.html {len(page.encode()) / 1e6:.2f} MB")


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(Path(sys.argv[1]))
    else:
        from mcubed.cli import main as cli

        with tempfile.TemporaryDirectory() as tmp:
            cli(["demo", "--out", tmp, "--subjects", "human", "--quiet"])
            main(Path(tmp) / "human")
