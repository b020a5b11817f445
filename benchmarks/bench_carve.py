"""Per-frame time of the visual hull (mcubed.studio.visual_hull) from 8 views of
640×480 on 128³ and 256³ grids, against testing every voxel centre in every view.

The subject is a standing figure of 14 ellipsoids (torso, head, limbs) whose
exact silhouettes come from an analytic ray test (mcubed.studio.ellipsoid_masks);
each frame turns the figure about the vertical and swings its limbs. Bars: 30 ms
per frame at 128³, 150 ms at 256³ (the median over frames and repeats).

    .venv/bin/python benchmarks/bench_carve.py [--repeats 9] [--frames 4] [--brute-force 128]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mcubed.studio.cameras import ring_cameras
from mcubed.studio.ellipsoid_masks import Ellipsoid, ellipsoid_masks
from mcubed.studio.silhouettes import BackgroundModel, silhouette
from mcubed.studio.visual_hull import VisualHull, brute_force_hull, near_silhouette_edge
from mcubed.volumes import Grid

BARS_MS = {128: 30.0, 256: 150.0}


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def figure(t: int) -> list[Ellipsoid]:
    """A 1.8 m standing figure at the origin, turned and with limbs swung by frame."""
    swing = 0.5 * np.sin(0.9 * t)
    turn = _rot_z(0.4 * t)
    parts = []

    def add(centre, radii, tilt=0.0, pivot=None):
        centre = np.asarray(centre, float)
        R = _rot_x(tilt)
        if pivot is not None:  # limbs swing about their hip or shoulder
            centre = pivot + R @ (centre - pivot)
        parts.append(Ellipsoid(turn @ centre, turn @ R, np.asarray(radii, float)))

    add([0, 0, 1.25], [0.17, 0.11, 0.3])          # torso
    add([0, 0, 0.92], [0.16, 0.10, 0.12])         # pelvis
    add([0, 0, 1.68], [0.09, 0.10, 0.12])         # head
    add([0, 0, 1.53], [0.05, 0.05, 0.06])         # neck
    for side in (-1, 1):
        shoulder = np.array([0.22 * side, 0, 1.48])
        hip = np.array([0.09 * side, 0, 0.88])
        add([0.22 * side, 0, 1.33], [0.05, 0.05, 0.16], side * swing, shoulder)  # upper arm
        add([0.22 * side, 0, 1.03], [0.04, 0.04, 0.15], side * swing, shoulder)  # forearm
        add([0.09 * side, 0, 0.68], [0.08, 0.08, 0.22], -side * swing, hip)     # thigh
        add([0.09 * side, 0, 0.27], [0.06, 0.06, 0.21], -side * swing, hip)     # shin
        add([0.09 * side, 0.06, 0.04], [0.05, 0.11, 0.04], -side * swing, hip)  # foot
    return parts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9, help="carvings of each frame (median taken)")
    ap.add_argument("--frames", type=int, default=4, help="poses")
    ap.add_argument("--brute-force", type=int, nargs="*", default=[128],
                    help="resolutions also carved by brute force (slow at 256)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    cams = ring_cameras(8, [0, 0, 0.95], 3.5, width=640, image_height=480, fov_deg=45,
                        tilt_heights=(0.6, 0.1, 1.0))
    frames = [ellipsoid_masks(cams, figure(t)) for t in range(args.frames)]
    # The cube of the figure's reach (arms swing out, the figure turns).
    lo, hi = np.array([-0.75, -0.75, -0.05]), np.array([0.75, 0.75, 1.85])
    results = []
    for n in (128, 256):
        size = float(np.max(hi - lo)) / (n - 1)
        grid = Grid((n, n, n), tuple(0.5 * (lo + hi) - 0.5 * (n - 1) * size), size)
        hull = VisualHull(cams, grid)
        hull.carve(frames[0])  # warm-up (first call imports OpenCV)
        times, occupied, tested = [], [], []
        for masks in frames:
            per = []
            for _ in range(args.repeats):
                start = time.perf_counter()
                vol = hull.carve(masks)
                per.append(time.perf_counter() - start)
            times.extend(per)
            occupied.append(int(vol.sum()))
            tested.append(hull.last_stats["voxels_tested"] + 8 * hull.last_stats["cells_tested"])
        row = {
            "resolution": n,
            "views": len(cams),
            "image": [640, 480],
            "median_ms": 1000 * float(np.median(times)),
            "min_ms": 1000 * float(np.min(times)),
            "bar_ms": BARS_MS[n],
            "occupied_voxels": int(np.median(occupied)),
            "points_projected": int(np.median(tested)),
            "brute_force_points": n ** 3 * len(cams),
        }
        if n in args.brute_force:
            start = time.perf_counter()
            slow = brute_force_hull(cams, frames[-1], grid)
            row["brute_force_ms"] = 1000 * (time.perf_counter() - start)
            diff = np.argwhere(slow != vol)
            row["voxels_differing"] = int(len(diff))
            row["differing_all_on_silhouette_edges"] = bool(
                near_silhouette_edge(cams, frames[-1], grid, diff).all())
        results.append(row)
    sil = _silhouette_timing(frames, args.repeats)
    if args.json:
        print(json.dumps({"hull": results, "silhouettes": sil}, indent=2))
        return
    for r in results:
        line = (f"{r['resolution']}³, {r['views']} views of 640×480: median {r['median_ms']:.1f} ms/frame "
                f"(min {r['min_ms']:.1f}; bar {r['bar_ms']:.0f}) "
                f"{'OK' if r['median_ms'] <= r['bar_ms'] else 'OVER THE BAR'}; "
                f"{r['occupied_voxels']} occupied voxels; {r['points_projected']} points projected "
                f"(brute force: {r['brute_force_points']})")
        if "brute_force_ms" in r:
            line += (f"; brute force {r['brute_force_ms']:.0f} ms, {r['voxels_differing']} voxels differ"
                     f"{', all on silhouette edges' if r['differing_all_on_silhouette_edges'] else ' (NOT all on edges)'}")
        print(line)
    print(f"silhouettes, 8 images of 640×480 with noise against background images: median "
          f"{sil['median_ms']:.1f} ms per frame (all 8 cameras); IoU with the exact silhouettes "
          f"{sil['min_iou']:.4f} at worst")


def _silhouette_timing(frames, repeats: int) -> dict:
    """Background subtraction of images made from the exact masks: a textured
    background per camera, the subject in a shaded colour, sensor noise (σ = 3)."""
    import cv2

    rng = np.random.default_rng(0)
    h, w = frames[0][0].shape
    backgrounds = []
    for _ in frames[0]:
        bg = cv2.GaussianBlur(rng.uniform(40, 220, (h, w, 3)).astype(np.float32), (0, 0), 15)
        backgrounds.append(np.clip((bg - bg.mean()) * 3 + 130, 20, 235))
    xx = np.arange(w, dtype=np.float32)[None, :, None]

    def image(bg, mask):
        img = bg.copy()
        shade = np.array([180, 80, 70], np.float32) * (0.8 + 0.2 * np.sin(xx / 11.0))
        img[mask] = np.broadcast_to(shade, img.shape)[mask]
        return np.clip(img + rng.normal(0, 3, img.shape), 0, 255).astype(np.uint8)

    def noisy(bg):
        return np.clip(bg + rng.normal(0, 3, bg.shape), 0, 255).astype(np.uint8)

    images = [[image(bg, m) for bg, m in zip(backgrounds, masks)] for masks in frames]
    models = [BackgroundModel.fit([images[t][i] for t in range(len(frames))], noisy(bg))
              for i, bg in enumerate(backgrounds)]
    times, ious = [], []
    for t, masks in enumerate(frames):
        for _ in range(max(1, repeats // 3)):
            start = time.perf_counter()
            found = [silhouette(img, m) for img, m in zip(images[t], models)]
            times.append(time.perf_counter() - start)
        ious += [float((f & m).sum() / (f | m).sum()) for f, m in zip(found, masks)]
    return {"median_ms": 1000 * float(np.median(times)), "min_iou": float(min(ious))}


if __name__ == "__main__":
    main()
