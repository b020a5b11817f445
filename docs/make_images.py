"""Make the README's images from a demo result's report.

Usage (after `mcubed demo --subjects human`, with web/node_modules and Chromium):

    .venv/bin/python docs/make_images.py out/demo/human/result

writes docs/report_human.png (the viewer at three frames: skeleton over voxels)
and docs/report_figures.png (the report's four figures).
"""

from __future__ import annotations

import base64
import io
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import imageio.v3 as iio
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _crop(image: np.ndarray, pad: int = 8) -> np.ndarray:
    """Cut the uniform background around what is drawn."""
    bg = np.median(image.reshape(-1, 3), axis=0)
    drawn = np.abs(image.astype(int) - bg).sum(axis=-1) > 30
    rows, cols = np.flatnonzero(drawn.any(axis=1)), np.flatnonzero(drawn.any(axis=0))
    r0, r1 = max(rows[0] - pad, 0), min(rows[-1] + pad, image.shape[0])
    c0, c1 = max(cols[0] - pad, 0), min(cols[-1] + pad, image.shape[1])
    return image[r0:r1, c0:c1]


def _row(images: list[np.ndarray], gap: int = 8) -> np.ndarray:
    h = max(i.shape[0] for i in images)
    padded = [np.pad(i, ((0, h - i.shape[0]), (0, gap), (0, 0)), constant_values=255) for i in images]
    return np.concatenate(padded, axis=1)[:, :-gap]


def _half(image: np.ndarray) -> np.ndarray:
    """Halve the size by 2×2 averaging (small files for the README)."""
    h, w = (image.shape[0] // 2) * 2, (image.shape[1] // 2) * 2
    x = image[:h, :w].astype(float)
    return ((x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2]) / 4).round().astype(np.uint8)


def main(result: Path) -> None:
    page = result / "report" / "index.html"
    frames = int(re.search(r'id="frame" type="range" min="0" max="(\d+)"', page.read_text()).group(1)) + 1
    picks = [0, frames // 3, (2 * frames) // 3]
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run(["node", str(ROOT / "web" / "screenshot.mjs"), str(page), f"{tmp}/f", *map(str, picks)],
                       check=True)
        shots = [_crop(iio.imread(f"{tmp}/f{t}.png")[..., :3]) for t in picks]
    iio.imwrite(ROOT / "docs" / "report_human.png", _half(_row(shots)), optimize=True)
    pngs = re.findall(r'<img src="data:image/png;base64,([^"]+)"', page.read_text())
    figs = [iio.imread(io.BytesIO(base64.b64decode(p)))[..., :3] for p in pngs]
    top, bottom = figs[0], _row(figs[1:])
    width = max(top.shape[1], bottom.shape[1])
    grid = np.concatenate([np.pad(top, ((0, 8), (0, width - top.shape[1]), (0, 0)), constant_values=255),
                           np.pad(bottom, ((0, 0), (0, width - bottom.shape[1]), (0, 0)), constant_values=255)])
    iio.imwrite(ROOT / "docs" / "report_figures.png", _half(grid), optimize=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
