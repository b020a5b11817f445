"""``mcubed carve`` and ``mcubed synth``: step 0, from camera images to volumes, and the synthetic studio."""

from __future__ import annotations

import argparse
import sys
import textwrap
import time
from pathlib import Path

from ..errors import McubedError
from .options import (
    PROG,
    _add_output_flags,
    _int_at_least,
    _positive,
    _print_json,
    _same_or_inside,
    check_output_folder,
)

_CARVE_EXAMPLES = """\
examples:
  mcubed carve studio/ -o volumes.npz
  mcubed carve studio/ -o frames/ --resolution 256         # folder of .npy frames + grid.json
  mcubed carve studio/ -o volumes.npz --grid=-1,-1,0,0.02,100,100,100 --masks-out masks/
  mcubed run studio/ --out result/                         # images to BVH in one go

STUDIO is a folder with the calibration (cameras.json, calibration/<camera>.yml
|.xml|.txt or calibration.yml), images/<camera>/<frame>.png (or images/<camera>.mp4),
optional masks/<camera>/<frame>.png and background/<camera>.png (see the README,
"Studio data set"). OUT ending in .npz is one archive (the input contract); any
other OUT is a folder of per-frame .npy volumes beside a grid.json, written frame
by frame (for long sequences). --grid fixes the grid: the centre of voxel
(0, 0, 0), the voxel size and the voxel counts; without it the grid is fitted
around the subject with --resolution voxels along its longest axis (write
--grid=X,... with '=' when X is negative).
"""


def _add_carve_parser(sub, common) -> None:
    from ..studio.hull_sequence import DEFAULT_RESOLUTION

    carve = sub.add_parser(
        "carve", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="carve a studio's camera images into a volume sequence (visual hulls)",
        description=textwrap.fill(
            "Step 0: take silhouettes from a studio's calibrated, synchronised camera "
            "images (background subtraction, or the studio's own masks) and carve their "
            "visual hull on a voxel grid, frame by frame; write the volumes as the "
            "pipeline's input."),
        epilog=_CARVE_EXAMPLES,
    )
    carve.add_argument("studio", metavar="STUDIO", help="studio folder")
    carve.add_argument("--out", "-o", metavar="OUT", required=True,
                       help="volumes.npz, or a folder for per-frame .npy volumes")
    carve.add_argument("--grid", metavar="X,Y,Z,VOXEL_SIZE,NX,NY,NZ",
                       help="the grid: centre of voxel (0, 0, 0), voxel size, voxels per axis")
    carve.add_argument("--resolution", type=_int_at_least(8, 2048), metavar="N",
                       default=DEFAULT_RESOLUTION,
                       help=f"voxels along the longest axis of a fitted grid (default {DEFAULT_RESOLUTION})")
    carve.add_argument("--voxel-size", type=_positive, metavar="S",
                       help="instead: the voxel edge of a fitted grid, in the cameras' world units")
    carve.add_argument("--space-carving", action="store_true",
                       help="carve each visual hull further by colour consistency across the views "
                            "that see a voxel (removes phantom volume; a few seconds per frame)")
    carve.add_argument("--masks-out", metavar="DIR",
                       help="also write the silhouettes as DIR/<camera>/<frame>.png")
    carve.add_argument("--quiet", "-q", action="store_true", help="print nothing")
    carve.set_defaults(func=cmd_carve)


def cmd_carve(args: argparse.Namespace) -> int:
    from ..studio.dataset import open_studio
    from ..studio.hull_sequence import CarveOptions, parse_grid, write_carved

    out = Path(args.out)
    studio_path = Path(args.studio)
    if studio_path.exists() and (_same_or_inside(out, studio_path) or _same_or_inside(studio_path, out)):
        raise McubedError(f"{out}: the output would overwrite the studio {studio_path}")
    if out.suffix.lower() == ".npz":
        if out.is_dir():
            raise McubedError(f"{out}: is a folder")
    else:
        _check_frames_folder(out)
    masks_out = Path(args.masks_out) if args.masks_out else None
    if masks_out is not None and studio_path.exists() and (
            _same_or_inside(masks_out, studio_path) or _same_or_inside(masks_out, out)):
        raise McubedError(f"{masks_out}: the masks would be written inside the studio or the volumes")
    grid = parse_grid(args.grid) if args.grid else None  # checked before any work
    studio = open_studio(studio_path)
    if masks_out is not None:
        check_output_folder(masks_out, frozenset(studio.names), "silhouettes of this studio")
    if grid is not None:
        grid = parse_grid(args.grid, studio.fps, studio.up)
    start = time.perf_counter()
    summary = write_carved(studio, out, CarveOptions(grid=grid, resolution=args.resolution,
                                                        voxel_size=args.voxel_size,
                                                        space_carving=args.space_carving),
                           masks_out=masks_out, show_progress=not args.quiet)
    seconds = time.perf_counter() - start
    if not args.quiet:
        g = summary["grid"]
        print(f"{studio_path} ({len(studio.cameras)} cameras) -> {out}: {summary['frames']} frames of "
              f"{'×'.join(map(str, g.shape))} voxels of {g.voxel_size:g}, origin "
              f"{[round(v, 6) for v in g.origin]}, fps {g.fps:g}, up {g.up}; "
              f"{summary['occupied_mean']:.0f} occupied voxels per frame; {seconds:.1f} s "
              f"({1000 * summary['carve_seconds'] / summary['frames']:.0f} ms/frame carving)"
              + (f"; silhouettes in {masks_out}/" if masks_out else ""))
    if summary["empty_frames"]:
        empty = summary["empty_frames"]
        print(f"{PROG}: warning: {len(empty)} frame(s) have an empty visual hull (first: frame "
              f"{empty[0]}); 'mcubed run' refuses empty frames", file=sys.stderr)
    return 0


def _check_frames_folder(out: Path) -> None:
    """A folder output of `mcubed carve` may replace only an earlier one (.npy frames
    and grid.json)."""
    if out.exists() and out.is_dir():
        others = sorted(p.name for p in out.iterdir() if not p.name.startswith(".")
                        and p.name != "grid.json" and p.suffix.lower() != ".npy")
        if others:
            raise McubedError(f"{out}: folder holds files that are not per-frame volumes "
                              f"({', '.join(others[:3])}); choose an empty or new folder")
    check_output_folder(out, frozenset(p.name for p in out.iterdir()) if out.is_dir() else frozenset(),
                        "per-frame volumes")


#: What a studio folder written by `mcubed.studio.render.render_studio` holds.
STUDIO_FILES = frozenset({"cameras.json", "images", "masks", "background", "ground_truth.npz", "solid"})
SYNTH_DEFAULT_FRAMES = 30

_SYNTH_EXAMPLES = """\
examples:
  mcubed synth out/studio_human --subject human               # 8 cameras, 640x480, 30 frames
  mcubed synth out/studio_arm --subject robot_arm --cameras 12 --size 320x240 --frames 10
  mcubed synth out/studio_walk --bvh ../shared/data/cmu_131_01_walk.bvh --frames 60
  mcubed synth out/studio_horse --mesh ../shared/data/horse_gallop_mesh_sequence.npz --up 1
  mcubed synth out/studio_again --subject quadruped --calibration out/studio_human/cameras.json
  mcubed synth out/studio_shadow --subject human --shadow     # soft shadow on the floor

OUT_DIR receives cameras.json, images/<cam>/<frame:06d>.png (colour),
masks/<cam>/<frame:06d>.png (exact silhouettes), background/<cam>.png (the
empty studio), ground_truth.npz (joints, body transforms, body label per voxel)
and solid/ (the exact solid volume per frame, a volume folder 'mcubed run'
reads). The folder is written atomically and replaces an earlier studio there.
"""


def _image_size(text: str) -> tuple[int, int]:
    parts = text.lower().replace("×", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 640x480, not {text!r}") from None
    if not (8 <= w <= 16384 and 8 <= h <= 16384):
        raise argparse.ArgumentTypeError(f"image size {w}x{h} out of range (8 to 16384 pixels a side)")
    return w, h


def _add_synth_parser(sub, common) -> None:
    from ..synth.subjects import SUBJECTS

    syn = sub.add_parser(
        "synth", parents=[common], formatter_class=argparse.RawDescriptionHelpFormatter,
        help="render a synthetic multi-camera studio data set with ground truth",
        description=textwrap.fill(
            "Render a studio data set: colour images of a textured moving subject in a "
            "textured studio seen by calibrated cameras, exact silhouettes, the empty "
            "background, and the ground truth (joints, body label per voxel, the exact "
            "solid volume). The subject is a BVH motion dressed in capsules, an "
            "animated mesh, or a built-in procedural subject."),
        epilog=_SYNTH_EXAMPLES,
    )
    syn.add_argument("out", metavar="OUT_DIR", help="studio folder to write")
    src = syn.add_mutually_exclusive_group(required=True)
    src.add_argument("--bvh", metavar="FILE", help="a BVH motion, dressed in capsules sized from its bones")
    src.add_argument("--mesh", metavar="FILE.npz", help="a mesh sequence: vertices [T, V, 3] + faces [F, 3]")
    src.add_argument("--subject", choices=tuple(SUBJECTS), help="a built-in procedural subject")
    cams = syn.add_mutually_exclusive_group()
    cams.add_argument("--cameras", type=_int_at_least(1, 256), metavar="N", default=8,
                      help="cameras in a ring around the motion (default 8)")
    cams.add_argument("--calibration", metavar="cameras.json", help="use these cameras instead of a ring")
    syn.add_argument("--size", type=_image_size, metavar="WxH",
                     help="image size (default 640x480; with --calibration: rescale its cameras)")
    syn.add_argument("--frames", type=_int_at_least(1, 1000000), metavar="N",
                     help=f"frames to render (default: all of a BVH or mesh, "
                          f"{SYNTH_DEFAULT_FRAMES} of a procedural subject)")
    syn.add_argument("--every", type=_int_at_least(1, 10000), metavar="K",
                     help="keep every K-th frame of the source (default 4 for a BVH, i.e. 120 -> 30 fps; else 1)")
    syn.add_argument("--voxel-size", type=_positive, metavar="V",
                     help="ground-truth voxel edge, world units (default: the subject's extent / 96)")
    syn.add_argument("--up", type=int, choices=(0, 1, 2),
                     help="world up axis of a BVH (default 1) or mesh (default 2)")
    syn.add_argument("--seed", type=_int_at_least(0), metavar="N", default=0,
                     help="seeds the sensor noise and a procedural subject's motion (default 0)")
    syn.add_argument("--shadow", action="store_true",
                     help="cast the subject's soft shadow on the floor (background/ stays unshadowed)")
    _add_output_flags(syn)
    syn.set_defaults(func=cmd_synth)


def synth_subject(args: argparse.Namespace):
    """The `StudioSubject` the options of ``mcubed synth`` describe."""
    from ..errors import InputError
    from ..studio.render import mesh_subject, model_subject
    from ..synth.model import SyntheticSequence

    if args.subject is not None:
        from ..synth.subjects import SUBJECTS

        every = args.every or 1
        n = (args.frames or SYNTH_DEFAULT_FRAMES) * every
        seq = SUBJECTS[args.subject](n_frames=n, seed=args.seed)
        seq = SyntheticSequence(seq.model, seq.body_transforms[::every], seq.fps / every)
        return model_subject(seq)
    if args.bvh is not None:
        from ..bvh import read_bvh
        from ..synth.bvh_body import bvh_model

        motion = read_bvh(args.bvh)
        try:
            seq = bvh_model(motion, frame_step=args.every or 4, up=1 if args.up is None else args.up,
                            name=Path(args.bvh).stem)
        except ValueError as exc:
            raise InputError(args.bvh, str(exc)) from None
        seq = SyntheticSequence(seq.model, seq.body_transforms[: args.frames], seq.fps)
        return model_subject(seq)
    from ..mesh_files import MeshSequence, load_mesh_sequence

    ms = load_mesh_sequence(args.mesh)
    every = args.every or 1
    v = ms.vertices[::every][: args.frames]
    ms = MeshSequence(vertices=v, faces=ms.faces, fps=ms.fps / every)
    return mesh_subject(ms, up=2 if args.up is None else args.up, name=Path(args.mesh).stem)


def cmd_synth(args: argparse.Namespace) -> int:
    from ..studio.cameras import read_cameras_json
    from ..studio.render import render_studio

    out = Path(args.out)
    check_output_folder(out, STUDIO_FILES, "an mcubed studio")
    cameras = None
    if args.calibration is not None:
        cameras, _ = read_cameras_json(args.calibration)
        if args.size is not None:
            cameras = [c.with_size(*args.size) for c in cameras]
    subject = synth_subject(args)
    start = time.perf_counter()
    s = render_studio(subject, out, cameras=cameras, n_cameras=args.cameras,
                      size=args.size or (640, 480), voxel_size=args.voxel_size, seed=args.seed,
                      shadow=args.shadow, show_progress=not args.quiet)
    total = time.perf_counter() - start
    summary = {"output": str(out), "subject": subject.name, "cameras": s.cameras,
               "width": s.width, "height": s.height, "frames": s.frames,
               "grid_shape": list(s.grid_shape), "voxel_size": s.voxel_size,
               "seconds": total, "seconds_per_frame": total / max(s.frames, 1)}
    if args.json:
        _print_json(summary)
    elif not args.quiet:
        print(f"mcubed synth: {subject.name}, {s.cameras} cameras {s.width}×{s.height}, "
              f"{s.frames} frames -> {out}/ (ground truth on {'×'.join(map(str, s.grid_shape))} "
              f"voxels of {s.voxel_size:.4g}) in {total:.1f} s ({total / max(s.frames, 1):.2f} s/frame)")
    return 0


# --------------------------------------------------------------------------- entry point
