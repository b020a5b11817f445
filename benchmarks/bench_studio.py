"""From camera images to skeleton: the synthetic studio end to end.

A subject is rendered by `mcubed synth`'s renderer into a studio of
``--cameras`` views of ``--size`` pixels (colour images on a textured studio,
sensor noise, empty-studio backgrounds), its silhouettes are taken by
background subtraction (`mcubed.studio.silhouettes`, not the renderer's exact
masks) and its visual hull carved at ``--voxel-size`` (`mcubed carve`), and
the pipeline runs on the hulls with its defaults and with ``--joints paper``.
Printed: the time per frame of rendering, silhouettes + carving and the
pipeline, and, as `mcubed evaluate` computes them against the studio's
ground truth, the key joints (shoulders, elbows, hips, knees) found and their
mean error, all joints, the bone lengths' variation and the joints'
acceleration over the truth's.

Subjects: the CMU 131_01 walk from ``../shared/data`` (default when present;
every ``--every``-th frame of the 120 fps take) or a built-in subject.

Usage::

    python benchmarks/bench_studio.py [--subject cmu|human|robot_arm|quadruped]
        [--cameras 8] [--size 640x480] [--voxel-size 0.02] [--frames N] [--studio DIR]

``--studio DIR`` keeps the rendered studio there and reuses it when it exists.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from mcubed.bvh import read_bvh
from mcubed.evaluate import evaluate
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.studio.dataset import open_studio
from mcubed.studio.hull_sequence import CarveOptions, write_carved
from mcubed.studio.render import model_subject, render_studio
from mcubed.synth.bvh_body import bvh_model
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import open_volumes

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _f(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _subject(args):
    if args.subject == "cmu":
        seq = bvh_model(read_bvh(args.data / "cmu_131_01_walk.bvh"), frame_step=args.every)
        if args.frames:
            seq = replace(seq, body_transforms=seq.body_transforms[: args.frames])
        return seq
    return SUBJECTS[args.subject](n_frames=args.frames or 60, seed=args.seed)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", default=None, help="cmu (default with ../shared/data) or a built-in subject")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--voxel-size", type=float, default=0.02)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--studio", type=Path, default=None, help="keep (or reuse) the rendered studio here")
    args = ap.parse_args(argv)
    if args.subject is None:
        args.subject = "cmu" if (args.data / "cmu_131_01_walk.bvh").exists() else "human"
    width, height = (int(v) for v in args.size.lower().split("x"))

    with tempfile.TemporaryDirectory() as tmp:
        studio_dir = args.studio or Path(tmp) / "studio"
        if not (studio_dir / "cameras.json").exists():
            seq = _subject(args)
            start = time.perf_counter()
            render_studio(model_subject(seq), studio_dir, n_cameras=args.cameras, size=(width, height),
                          voxel_size=args.voxel_size, seed=args.seed)
            print(f"rendered {seq.n_frames} frames in {args.cameras} views of {width}×{height}: "
                  f"{1000 * (time.perf_counter() - start) / seq.n_frames:.0f} ms/frame")
        studio = open_studio(studio_dir)
        # The renderer's exact masks stay out of it: silhouettes come from the images.
        studio = replace(studio, masks=None)
        start = time.perf_counter()
        summary = write_carved(studio, Path(tmp) / "hulls", CarveOptions(voxel_size=args.voxel_size))
        carve_ms = 1000 * (time.perf_counter() - start) / summary["frames"]
        volumes = open_volumes(Path(tmp) / "hulls")
        g = summary["grid"]
        print(f"{args.subject}: {summary['frames']} frames, silhouettes and visual hull on "
              f"{'×'.join(map(str, g.shape))} voxels of {g.voxel_size:g}: {carve_ms:.0f} ms/frame, "
              f"{summary['occupied_mean']:.0f} voxels per frame")
        print(f"  {'joints':13s} {'key found':>9s} {'key err':>8s} {'all found':>9s} {'err':>7s} "
              f"{'bone CV med/max %':>17s} {'accel x':>7s} {'ms/frame':>8s}")
        for mode, params in {"default": Parameters(), "paper joints": replace(Parameters(), joints="paper")}.items():
            start = time.perf_counter()
            result = run(volumes, params)
            ms = 1000 * (time.perf_counter() - start) / summary["frames"]
            ev = evaluate(motion_arrays(result), studio_dir / "ground_truth.npz")
            print(f"  {mode:13s} {ev.n_key_found:>4d}/{ev.n_key_joints:<4d} {_f(ev.key_mean_error_world, '.4f'):>8s} "
                  f"{ev.n_found:>4d}/{ev.n_gt_joints:<4d} {_f(ev.mean_error_world, '.4f'):>7s} "
                  f"{_f(ev.bone_cv_median_pct, '.2f'):>8s}/{_f(ev.bone_cv_max_pct, '.2f'):<8s} "
                  f"{_f(ev.accel_ratio, '.2f'):>7s} {ms:8.0f}", flush=True)
            if mode == "default":
                print(f"  {'':13s} key joints missed: {', '.join(ev.key_missed) or 'none'}; "
                      f"{result.n_bodies} bodies")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
