"""Timing of the studio's triangle rasteriser on the synthetic subjects' meshes.

Usage: ``.venv/bin/python benchmarks/bench_raster.py [--size 640x480] [--repeat 5]``

For each built-in subject: its body meshes (`mcubed.studio.meshes.model_mesh`)
posed in frame 0 and rendered by each of the 8 ring cameras of `studio_cameras`
with `rasterize`; prints the triangle count, the covered pixels and the median
time per view over ``--repeat`` rounds. Figures depend on the machine and its
load: quote them with the command.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mcubed.studio.raster import rasterize
from mcubed.studio.render import model_subject, studio_cameras
from mcubed.synth.subjects import SUBJECTS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", default="640x480")
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    for name, make in SUBJECTS.items():
        subject = model_subject(make(n_frames=1))
        verts, _ = subject.frame(0)
        cams = studio_cameras(subject, 8, w, h)
        times, covered = [], []
        for _ in range(args.repeat):
            for cam in cams:
                t0 = time.perf_counter()
                r = rasterize(cam, verts, subject.faces)
                times.append(time.perf_counter() - t0)
                covered.append(int(r.mask.sum()))
        print(f"{name:10s} {len(subject.faces):6d} triangles, {w}×{h}: "
              f"{1000 * np.median(times):6.1f} ms/view (median of {len(times)}), "
              f"{int(np.median(covered))} pixels covered")


if __name__ == "__main__":
    main()
