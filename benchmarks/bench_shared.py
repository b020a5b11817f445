"""The pipeline on the real recordings in ``../shared/data`` (not part of the repo).

* horse gallop mesh sequence (Sumner & Popović): voxelised solid, run with the
  defaults; prints the bodies, the skeleton tree and the bone lengths, and how
  well the recovered body motion moves the mesh's own vertices, beside the best
  single rigid motion of the whole mesh (`mcubed.mesh_scores.mesh_reconstruction`).
* CMU 131_01 walk: a capsule body driven by the BVH, voxelised on a studio-like
  box grid of 2 cm voxels around the whole walk (``--cmu-voxel``), run with the
  defaults and scored against the BVH's own joints. ``--cmu-starts 0,1,2,3``
  runs the walk once per first frame of the 120 fps take (the same walk sampled
  a 120th of a second apart) and adds the key joints over all of them.

``--no-hidden-parts`` runs both without the search for parts that pull their
host's pose (``mcubed run --no-hidden-parts``).

Usage::

    python benchmarks/bench_shared.py [--resolution 128] [--cmu-voxel 0.02] [--cmu-step 4]
                                      [--cmu-starts 0] [--only horse|cmu] [--no-hidden-parts]
                                      [--data ../shared/data]
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from mcubed.bvh import read_bvh
from mcubed.evaluate import evaluate, format_evaluation
from mcubed.export import motion_arrays
from mcubed.mesh_files import load_mesh_sequence, mesh_sequence_volumes
from mcubed.mesh_scores import correspondence_bodies, mesh_reconstruction
from mcubed.pipeline import Parameters, run
from mcubed.synth.bvh_body import bvh_model
from mcubed.synth.render import render_sequence
from mcubed.volumes import VolumeSequence

DEFAULT_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def describe(result) -> str:
    jp = result.joint_positions
    lines = []
    for j, (name, p) in enumerate(zip(result.joint_names, result.joint_parents)):
        if p < 0:
            lines.append(f"  {name} (root)")
            continue
        length = np.linalg.norm(jp[:, j] - jp[:, p], axis=-1)
        lines.append(f"  {name} <- {result.joint_names[p]}: bone {np.mean(length):.3f} "
                     f"(CV {100 * np.std(length) / max(np.mean(length), 1e-12):.2f} %)")
    return "\n".join(lines)


def horse(data: Path, resolution: int, params: Parameters) -> None:
    mesh = load_mesh_sequence(data / "horse_gallop_mesh_sequence.npz")
    start = time.perf_counter()
    occ, grid = mesh_sequence_volumes(mesh.vertices, mesh.faces, resolution=resolution, fps=mesh.fps, up=1)
    vox = time.perf_counter() - start
    start = time.perf_counter()
    result = run(VolumeSequence.from_array(occ, grid, source="horse"), params)
    seconds = time.perf_counter() - start
    print(f"horse gallop, {occ.shape[0]} frames at {resolution}³ (voxelised in {vox:.1f} s): "
          f"{result.n_bodies} bodies, {seconds:.1f} s ({1000 * seconds / occ.shape[0]:.0f} ms/frame)")
    print(describe(result))
    rec = mesh_reconstruction(mesh.vertices, result.body_transforms, np.argwhere(occ[0]),
                              result.voxel_labels[: result.voxel_label_offsets[1]], grid)
    print(f"  mesh vertices moved by the bodies: RMS {rec.bodies:.1f} ‰ of the bounding-box diagonal "
          f"({rec.n_bodies} bodies), one rigid motion of the whole mesh: {rec.rigid:.1f} ‰")
    # Body by body: what the recovered poses leave against the best rigid
    # motion of the same vertices (pose error), and that best (segmentation).
    print(f"    {'body':16s} {'vertices':>8s} {'recovered ‰':>12s} {'best rigid ‰':>13s} {'share of error²':>16s}")
    for b in rec.per_body:
        print(f"    {result.body_names[b.body]:16s} {b.n_vertices:8d} {b.recovered:12.1f} {b.best:13.1f} "
              f"{100 * b.share:15.1f}%")
    cmp = correspondence_bodies(mesh.vertices, result.body_transforms, np.argwhere(occ[0]),
                                result.voxel_labels[: result.voxel_label_offsets[1]], grid)
    print(f"  with the vertex correspondence: identification on vertex paths gives "
          f"{cmp['correspondence_bodies']} bodies, {cmp['correspondence_error']:.1f} ‰ with their best "
          f"rigid motions, {cmp['correspondence_error_same_count']:.1f} ‰ grouped into "
          f"{cmp['recovered_bodies']}; the {cmp['recovered_bodies']} recovered bodies with their best "
          f"rigid motions: {cmp['recovered_segmentation_error']:.1f} ‰")


def cmu(data: Path, voxel_size: float, params: Parameters, frame_step: int = 4, start_frame: int = 0):
    """The walk from frame ``start_frame`` of the take; returns its evaluation."""
    take = read_bvh(data / "cmu_131_01_walk.bvh")
    take = replace(take, values=take.values[start_frame:])
    seq = bvh_model(take, frame_step=frame_step)
    occ, grid, gt = render_sequence(seq, voxel_size=voxel_size)
    start = time.perf_counter()
    result = run(VolumeSequence.from_array(occ, grid, source="cmu"), params)
    seconds = time.perf_counter() - start
    shape = "×".join(str(n) for n in grid.shape)
    print(f"\nCMU 131_01 walk from frame {start_frame}, {occ.shape[0]} frames at {seq.fps:.0f} fps, {shape} grid "
          f"({grid.voxel_size * 100:.1f} cm voxels): {result.n_bodies} bodies, {seconds:.1f} s "
          f"({1000 * seconds / occ.shape[0]:.0f} ms/frame)")
    print(describe(result))
    ev = evaluate(motion_arrays(result), gt)
    print(format_evaluation(ev))
    return ev


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--resolution", type=int, default=128, help="grid size for the horse")
    ap.add_argument("--cmu-voxel", type=float, default=0.02, help="voxel size for the CMU walk (m)")
    ap.add_argument("--cmu-step", type=int, default=4,
                    help="keep every n-th frame of the 120 fps walk (4: 30 fps, 1: all)")
    ap.add_argument("--cmu-starts", default="0",
                    help="comma-separated first frames of the 120 fps take, one run each")
    ap.add_argument("--only", choices=("horse", "cmu"), help="run one of the two recordings")
    ap.add_argument("--no-hidden-parts", action="store_true",
                    help="run without refine.hidden (mcubed run --no-hidden-parts)")
    ap.add_argument("--data", default=os.environ.get("MCUBED_SHARED_DATA", str(DEFAULT_DATA)))
    args = ap.parse_args(argv)
    data = Path(args.data)
    if not data.is_dir():
        print(f"{data}: no shared data folder; nothing to do")
        return 0
    params = Parameters()
    if args.no_hidden_parts:
        params = replace(params, refine=replace(params.refine, hidden=False))
    if args.only != "cmu":
        horse(data, args.resolution, params)
    if args.only != "horse":
        starts = [int(v) for v in args.cmu_starts.split(",")]
        evs = [cmu(data, args.cmu_voxel, params, args.cmu_step, k) for k in starts]
        if len(evs) > 1:
            errors = [j.error_voxels * ev.voxel_size for ev in evs for j in ev.joints if j.key and j.found]
            print(f"\nCMU walk from frames {args.cmu_starts}: key joints {sum(e.n_key_found for e in evs)}/"
                  f"{sum(e.n_key_joints for e in evs)}, mean key error "
                  f"{100 * np.mean(errors) if errors else float('nan'):.2f} cm over the found ones")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
