"""From camera images to skeleton: the synthetic studio end to end.

A subject is rendered by `mcubed synth`'s renderer into a studio of
``--cameras`` views of ``--size`` pixels (colour images on a textured studio,
sensor noise, empty-studio backgrounds), its silhouettes are taken by
background subtraction (`mcubed.studio.silhouettes`, not the renderer's exact
masks) and its visual hull carved at ``--voxel-size`` (`mcubed carve`), and
the pipeline runs on the hulls with its defaults and with ``--joints paper``.
Printed: how well the silhouettes agree with the renderer's exact masks (IoU
per view, five frames), the time per frame of rendering, silhouettes + carving
and the pipeline, and, as `mcubed evaluate` computes them against the studio's
ground truth, the key joints (shoulders, elbows, hips, knees) found and their
mean error, all joints, the bone lengths' variation, the joints'
acceleration over the truth's, the segmentation's F, the body poses' error
at the true joints (voxels), the largest turn of a body relative to its
parent between two frames (degrees; the truth's is printed below it), the truth's labels carried onto the hull's voxels
(its phantom volume unscored; `mcubed.evaluate.carried_labels`).

Subjects: the CMU 131_01 walk from ``../shared/data`` (default when present;
every ``--every``-th frame of the 120 fps take from frame ``--start``) or a
built-in subject.

Usage::

    python benchmarks/bench_studio.py [--subject cmu|human|robot_arm|quadruped]
        [--cameras 8] [--size 640x480] [--voxel-size 0.02] [--frames N] [--studio DIR]
    python benchmarks/bench_studio.py --robustness [...]
    python benchmarks/bench_studio.py --subject human --frames 90 --seeds 0,1,2
    python benchmarks/bench_studio.py --starts 0,1,2,3
    python benchmarks/bench_studio.py --subject human --frames 90 --seeds 0,1,2 --no-hidden-parts

``--studio DIR`` keeps the rendered studio there and reuses it when it exists
(``DIR_s<seed>`` for each of several ``--seeds``). A single seed's figures move
a long way with small changes to the silhouettes; ``--seeds`` renders a studio
per seed (the built-in subject's motion phases and the sensor noise) and adds a
line of the key joints over all of them. ``--starts`` does the same for the
CMU walk: one studio per first frame of the take (``DIR_o<start>``), the same
walk sampled a 120th of a second apart.

``--robustness`` runs the default pipeline on the same grid through degraded
acquisitions instead, one row each: the clean studio; silhouette noise, a
random 1 % and 5 % of each image's pixels flipped in the background
subtraction's raw foreground before the usual morphological cleaning
(`mcubed.studio.silhouettes.clean_mask`); one camera dropped (the first); and a
1-pixel calibration error (each camera's principal point moved by one pixel in
a random direction, the images left as they are).

``--no-hidden-parts`` runs everything without the search for parts that pull
their host's pose (``mcubed run --no-hidden-parts``).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mcubed.bvh import read_bvh
from mcubed.evaluate import evaluate
from mcubed.export import motion_arrays
from mcubed.pipeline import Parameters, run
from mcubed.studio.dataset import open_studio
from mcubed.studio.hull_sequence import CarveOptions, StudioCarver, write_carved
from mcubed.studio.render import model_subject, render_studio
from mcubed.studio.silhouettes import clean_mask, sample_indices, subtract_background
from mcubed.synth.bvh_body import bvh_model
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence, open_volumes

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _f(v, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _subject(args):
    if args.subject == "cmu":
        motion = read_bvh(args.data / "cmu_131_01_walk.bvh")
        motion = replace(motion, values=motion.values[args.start:])
        seq = bvh_model(motion, frame_step=args.every)
        if args.frames:
            seq = replace(seq, body_transforms=seq.body_transforms[: args.frames])
        return seq
    return SUBJECTS[args.subject](n_frames=args.frames or 60, seed=args.seed)


def _carved(carver: StudioCarver, masks_of) -> np.ndarray:
    """Every frame's visual hull [T, X, Y, Z] from ``masks_of(t)``."""
    grid = carver.grid
    out = np.empty((carver.studio.n_frames,) + grid.shape, dtype=bool)
    for t in range(carver.studio.n_frames):
        out[t] = carver.carve(t, masks_of(t))
    return out


def _flipped(carver: StudioCarver, fraction: float, seed: int):
    """Silhouettes of frame t with ``fraction`` of the raw foreground's pixels flipped."""
    st, opts = carver.studio, carver.options.silhouettes

    def masks_of(t: int) -> list[np.ndarray]:
        out = []
        for i, model in enumerate(carver.models):
            raw, _ = subtract_background(st.image(i, t), model, opts)
            rng = np.random.default_rng([seed, t, i])
            flip = rng.choice(raw.size, int(round(fraction * raw.size)), replace=False)
            flat = raw.reshape(-1).copy()
            flat[flip] = ~flat[flip]
            out.append(clean_mask(flat.reshape(raw.shape), opts))
        return out

    return masks_of


def silhouette_agreement(carver: StudioCarver, studio_dir: Path, count: int = 5) -> np.ndarray:
    """IoU of the background subtraction's silhouettes with the renderer's exact
    masks, every view of ``count`` frames spread over the sequence."""
    import imageio.v3 as iio

    ious = []
    for t in sample_indices(carver.studio.n_frames, count):
        for name, sil in zip(carver.studio.names, carver.masks(int(t))):
            exact = iio.imread(studio_dir / "masks" / name / f"{int(t):06d}.png") > 0
            ious.append((sil & exact).sum() / max((sil | exact).sum(), 1))
    return np.array(ious)


def _parameters(args) -> Parameters:
    """The defaults, with ``--no-hidden-parts`` without the search for parts
    that pull their host's pose (`mcubed.refinement.hidden_parts`)."""
    params = Parameters()
    return replace(params, refine=replace(params.refine, hidden=False)) if args.no_hidden_parts else params


def robustness(studio, studio_dir: Path, voxel_size: float, seed: int, params: Parameters) -> None:
    """The pipeline through degraded acquisitions (see the module notes)."""
    clean = StudioCarver(studio, CarveOptions(voxel_size=voxel_size))
    grid, models = clean.grid, clean.models
    rng = np.random.default_rng(seed)
    shifted = []
    for cam in studio.cameras:
        k = cam.K.copy()
        angle = rng.uniform(0.0, 2.0 * np.pi)
        k[0, 2] += np.cos(angle)
        k[1, 2] += np.sin(angle)
        shifted.append(replace(cam, K=k))
    dropped = StudioCarver(replace(studio, cameras=studio.cameras[1:], images=studio.images[1:],
                                   backgrounds=studio.backgrounds[1:]),
                           clean.options, models=models[1:], grid=grid)
    miscalibrated = StudioCarver(replace(studio, cameras=shifted), clean.options, models=models, grid=grid)
    cases = [
        ("clean", clean, clean.masks),
        ("1 % pixels flipped", clean, _flipped(clean, 0.01, seed)),
        ("5 % pixels flipped", clean, _flipped(clean, 0.05, seed)),
        ("one camera dropped", dropped, dropped.masks),
        ("1-pixel calibration", miscalibrated, miscalibrated.masks),
    ]
    print(f"  {'acquisition':21s} {'voxels':>7s} {'key found':>9s} {'key err':>8s} {'all found':>9s} "
          f"{'err':>7s} {'F':>6s} {'bodies':>6s}")
    for name, carver, masks_of in cases:
        occupancy = _carved(carver, masks_of)
        volumes = VolumeSequence.from_array(occupancy, carver.grid, source=name)
        result = run(volumes, params)
        ev = evaluate(motion_arrays(result), studio_dir / "ground_truth.npz", volumes=volumes)
        print(f"  {name:21s} {occupancy.sum() / len(occupancy):7.0f} {ev.n_key_found:>4d}/{ev.n_key_joints:<4d} "
              f"{_f(ev.key_mean_error_world, '.4f'):>8s} {ev.n_found:>4d}/{ev.n_gt_joints:<4d} "
              f"{_f(ev.mean_error_world, '.4f'):>7s} {_f(ev.f_measure, '.3f'):>6s} {result.n_bodies:>6d}",
              flush=True)


def run_studio(args, studio_arg: Path | None):
    """Render (or reuse) one studio, carve it and run the pipeline on it; returns
    the default joints' evaluation (None for ``--robustness``)."""
    width, height = (int(v) for v in args.size.lower().split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        studio_dir = studio_arg or Path(tmp) / "studio"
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
        if args.robustness:
            print(f"{args.subject}: {studio.n_frames} frames, {len(studio.cameras)} views, "
                  f"visual hulls at {args.voxel_size:g}")
            robustness(studio, studio_dir, args.voxel_size, args.seed, _parameters(args))
            return None
        ious = silhouette_agreement(StudioCarver(studio, CarveOptions(voxel_size=args.voxel_size)), studio_dir)
        print(f"silhouettes by background subtraction against the exact masks ({len(ious)} views): "
              f"IoU mean {ious.mean():.3f}, min {ious.min():.3f}")
        start = time.perf_counter()
        summary = write_carved(studio, Path(tmp) / "hulls", CarveOptions(voxel_size=args.voxel_size))
        carve_ms = 1000 * (time.perf_counter() - start) / summary["frames"]
        volumes = open_volumes(Path(tmp) / "hulls")
        g = summary["grid"]
        print(f"{args.subject}: {summary['frames']} frames, silhouettes and visual hull on "
              f"{'×'.join(map(str, g.shape))} voxels of {g.voxel_size:g}: {carve_ms:.0f} ms/frame, "
              f"{summary['occupied_mean']:.0f} voxels per frame")
        print(f"  {'joints':13s} {'key found':>9s} {'key err':>8s} {'all found':>9s} {'err':>7s} "
              f"{'bone CV med/max %':>17s} {'accel x':>7s} {'F':>6s} {'poses':>5s} {'turn°':>5s} {'ms/frame':>8s}")
        default_ev = None
        chosen = _parameters(args)
        for mode, params in {"default": chosen, "paper joints": replace(chosen, joints="paper")}.items():
            start = time.perf_counter()
            result = run(volumes, params)
            ms = 1000 * (time.perf_counter() - start) / summary["frames"]
            ev = evaluate(motion_arrays(result), studio_dir / "ground_truth.npz", volumes=volumes)
            print(f"  {mode:13s} {ev.n_key_found:>4d}/{ev.n_key_joints:<4d} {_f(ev.key_mean_error_world, '.4f'):>8s} "
                  f"{ev.n_found:>4d}/{ev.n_gt_joints:<4d} {_f(ev.mean_error_world, '.4f'):>7s} "
                  f"{_f(ev.bone_cv_median_pct, '.2f'):>8s}/{_f(ev.bone_cv_max_pct, '.2f'):<8s} "
                  f"{_f(ev.accel_ratio, '.2f'):>7s} {_f(ev.f_measure, '.3f'):>6s} "
                  f"{_f(ev.pose_error_voxels, '.2f'):>5s} {_f(ev.turn_max_deg, '.0f'):>5s} {ms:8.0f}", flush=True)
            if mode == "default":
                print(f"  {'':13s} key joints missed: {', '.join(ev.key_missed) or 'none'}; "
                      f"{result.n_bodies} bodies; the truth's largest turn {_f(ev.gt_turn_max_deg, '.0f')}°")
                default_ev = ev
    return default_ev


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subject", default=None, choices=["cmu", *SUBJECTS],
                    help="cmu (default with ../shared/data) or a built-in subject")
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--cameras", type=int, default=8)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--voxel-size", type=float, default=0.02)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="first frame of the CMU take (120 fps)")
    ap.add_argument("--starts", default=None,
                    help="comma-separated first frames of the CMU take, one studio each, then the "
                         "key joints over all of them")
    ap.add_argument("--seeds", default=None,
                    help="comma-separated seeds of a built-in subject's motion (and of the sensor "
                         "noise), one studio each, then the key joints over all of them")
    ap.add_argument("--studio", type=Path, default=None, help="keep (or reuse) the rendered studio here")
    ap.add_argument("--robustness", action="store_true",
                    help="the default pipeline through degraded silhouettes, cameras and calibration")
    ap.add_argument("--no-hidden-parts", action="store_true",
                    help="run without refine.hidden (mcubed run --no-hidden-parts)")
    args = ap.parse_args(argv)
    if args.subject is None:
        args.subject = "cmu" if (args.data / "cmu_131_01_walk.bvh").exists() else "human"
    if args.starts and args.subject != "cmu":
        ap.error("--starts is for the CMU walk; a built-in subject takes --seeds")
    # One studio per variant: a seed of the built-in subject, or a first frame of the take.
    if args.starts:
        key, values = "start", [int(v) for v in args.starts.split(",")]
    else:
        key, values = "seed", [int(v) for v in args.seeds.split(",")] if args.seeds else [args.seed]
    if args.robustness:
        values = values[:1]
    found = total = 0
    errors = []  # every found key joint's error over the variants (world units)
    f_values, poses = [], []
    for value in values:
        studio_arg = args.studio
        if studio_arg is not None and len(values) > 1:
            studio_arg = studio_arg.with_name(f"{studio_arg.name}_{'s' if key == 'seed' else 'o'}{value}")
        if len(values) > 1:
            print(f"{key} {value}:")
        ev = run_studio(argparse.Namespace(**{**vars(args), key: value}), studio_arg)
        if ev is not None:
            found += ev.n_key_found
            total += ev.n_key_joints
            errors += [j.error_voxels * ev.voxel_size for j in ev.joints if j.key and j.found]
            f_values += [ev.f_measure] if ev.f_measure is not None else []
            poses += [ev.pose_error_voxels] if ev.pose_error_voxels is not None else []
    if len(values) > 1:
        print(f"{key}s {','.join(map(str, values))}: key joints {found}/{total}, mean key error "
              f"{_f(100 * float(np.mean(errors)) if errors else None, '.2f')} cm over the found ones, mean F "
              f"{_f(float(np.mean(f_values)) if f_values else None, '.3f')}, body poses "
              f"{_f(float(np.mean(poses)) if poses else None, '.2f')} voxels (default joints)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
