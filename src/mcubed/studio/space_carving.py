"""Space carving: remove the visual hull's phantom volume by colour consistency.

A visual hull holds every voxel whose projection lies inside all silhouettes,
which includes *phantom* volume that no camera can tell apart from the subject
by its silhouette alone (concavities, the space between limbs). Space carving
(Kutulakos & Seitz, "A Theory of Shape by Space Carving", 2000) removes surface
voxels whose colours disagree across the views that see them: a voxel on the
real surface shows the same (Lambertian) surface point to every camera, while
a phantom voxel shows each camera whatever real surface lies behind it.

Visibility is exact for the current voxel set: each sweep renders the exposed
faces of the surface voxels into a per-view item buffer with
`mcubed.studio.raster.rasterize`, so a voxel is judged only on the pixels where
it is the front-most surface. Inconsistent voxels of a sweep are removed
together (the shape only shrinks, so the visibility of the rest only grows),
and sweeps repeat until none is removed.

Consistency test: the variance between a voxel's per-view mean colours is
compared with ``k²`` times the colour variance expected anyway, the variance
of its pixels within each view (texture inside its footprint), never taken
below the sensor noise variance (estimated from the images against the empty
background, `estimate_noise`): the F ratio of a one-way analysis of variance
with the views as groups. For a voxel seen by three views or more, the
smallest ratio over the view sets that leave one view out decides, so that one
view whose pixels see past an occluding edge cannot carve a true surface voxel:
such a wrong carve exposes voxels inside the subject, which see the real
surface in front of them from different angles, look inconsistent in turn, and
the hole deepens sweep after sweep. Nothing is tuned per data set.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..volumes import Grid
from .cameras import Camera
from .raster import rasterize

__all__ = ["CarvingResult", "estimate_noise", "mask_hull", "space_carve"]

#: Default ``k``: carve when the (leave-one-view-out) F ratio exceeds k². Above
#: an F test's critical value because the pixels of a footprint are not
#: independent samples (texture, and pixels that see past the edge of the real
#: surface inside the voxel); `benchmarks/bench_carving.py` measures the trade-off.
CONSISTENCY_K = 3.0
#: A view judges a voxel only if the voxel owns at least this many of its pixels.
MIN_PIXELS = 2

# The six face directions of a voxel and the corner offsets of each face (in
# units of voxels from the voxel's lower corner), ordered around the face.
_DIRS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1]])
_FACE_CORNERS = np.array([
    [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]],
    [[1, 0, 0], [1, 1, 0], [1, 1, 1], [1, 0, 1]],
    [[0, 0, 0], [1, 0, 0], [1, 0, 1], [0, 0, 1]],
    [[0, 1, 0], [1, 1, 0], [1, 1, 1], [0, 1, 1]],
    [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]],
    [[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]],
])


@dataclass
class CarvingResult:
    """The carved voxel set and what it took.

    Attributes
    ----------
    occupancy : ndarray [X, Y, Z] bool
        The photo-consistent voxels (a subset of the start).
    removed : int
        Voxels carved away.
    sweeps : int
        Sweeps run (the last one removed nothing unless ``max_sweeps`` stopped it).
    noise_std : float
        The sensor noise level used (intensity range 0..1).
    seconds : float
    """

    occupancy: np.ndarray
    removed: int
    sweeps: int
    noise_std: float
    seconds: float


def estimate_noise(images: list[np.ndarray], backgrounds: list[np.ndarray],
                   masks: list[np.ndarray]) -> float:
    """Sensor noise std (intensity range 0..1) from images and empty backgrounds.

    Outside the (dilated) silhouettes an image and its background differ only by
    two independent noise draws, so the spread of their difference is √2 times
    the noise; the median absolute deviation keeps it robust to anything that
    does move there (shadows, a mask a pixel too tight).
    """
    diffs = []
    for img, bg, m in zip(images, backgrounds, masks):
        outside = ~ndimage.binary_dilation(np.asarray(m) > 0, iterations=2)
        d = _unit(img)[outside] - _unit(bg)[outside]
        diffs.append(d.ravel())
    d = np.concatenate(diffs)
    dev = np.abs(d - np.median(d))
    # The MAD of 8-bit data is a whole number of levels, too coarse for a noise
    # of a few levels: it only sets the cut-off of outliers, then the spread is
    # measured on what is left.
    mad = max(float(np.median(dev)), 1.0 / 255.0)
    return float(np.std(d[dev <= 5.0 * 1.4826 * mad]) / np.sqrt(2.0))


def _unit(image: np.ndarray) -> np.ndarray:
    """An image as float colours in 0..1 (uint8 or uint16 scaled by their range)."""
    a = np.asarray(image)
    if a.dtype.kind in "ui":
        return a.astype(np.float64) / float(np.iinfo(a.dtype).max)
    return a.astype(np.float64)


def mask_hull(grid: Grid, cameras: list[Camera], masks: list[np.ndarray], dilate: int = 1) -> np.ndarray:
    """A conservative visual hull by testing voxel centres against silhouettes.

    A voxel is kept when its centre projects, in every camera, inside the image
    and onto the silhouette dilated by ``dilate`` pixels (so that a centre just
    inside the subject but rounding to a pixel outside its mask is kept: the
    hull contains the subject's voxels). For tests and benchmarks of carving; the
    studio reader's exact hull does the real work.
    """
    sil = []
    for m in masks:
        mm = np.asarray(m) > 0
        sil.append(ndimage.binary_dilation(mm, iterations=dilate) if dilate > 0 else mm)
    out = np.zeros(grid.shape, dtype=bool)
    ny, nz = grid.shape[1:]
    jk = np.indices((ny, nz)).reshape(2, -1).T
    for i in range(grid.shape[0]):  # one slab at a time: memory stays O(Y × Z)
        idx = np.column_stack([np.full(len(jk), i), jk])
        keep = np.ones(len(idx), dtype=bool)
        for cam, mm in zip(cameras, sil):
            live = np.flatnonzero(keep)
            if live.size == 0:
                break
            uv, z = cam.project(grid.to_world(idx[live]))
            ij = np.round(uv).astype(np.int64)
            inside = ((z > 0) & (ij[:, 0] >= 0) & (ij[:, 0] < cam.width)
                      & (ij[:, 1] >= 0) & (ij[:, 1] < cam.height))
            ok = np.zeros(live.size, dtype=bool)
            ok[inside] = mm[ij[inside, 1], ij[inside, 0]]
            keep[live[~ok]] = False
        out[i] = keep.reshape(ny, nz)
    return out


def _surface_faces(occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exposed faces of the voxel set: their voxel (flat index) and direction."""
    pad = np.pad(occ, 1)
    vox, dirs = [], []
    for d, (dx, dy, dz) in enumerate(_DIRS):
        nb = pad[1 + dx: pad.shape[0] - 1 + dx, 1 + dy: pad.shape[1] - 1 + dy, 1 + dz: pad.shape[2] - 1 + dz]
        exposed = np.flatnonzero(occ & ~nb)
        vox.append(exposed)
        dirs.append(np.full(exposed.size, d))
    return np.concatenate(vox), np.concatenate(dirs)


def _face_mesh(vox: np.ndarray, dirs: np.ndarray, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """World vertices and triangles (two per face, face ``i`` → triangles 2i, 2i+1)
    of the given voxel faces, sharing the corners of the voxel lattice so that
    adjacent faces leave no gap in the item buffer."""
    shape = np.asarray(grid.shape)
    ijk = np.stack(np.unravel_index(vox, grid.shape), axis=1)
    corners = ijk[:, None, :] + _FACE_CORNERS[dirs]  # [F, 4, 3] lattice points
    lattice = shape + 1
    ids = (corners[..., 0] * lattice[1] + corners[..., 1]) * lattice[2] + corners[..., 2]
    uniq, inv = np.unique(ids.ravel(), return_inverse=True)
    inv = inv.reshape(-1, 4)
    lat = np.stack(np.unravel_index(uniq, tuple(lattice)), axis=1)
    verts = grid.to_world(lat - 0.5)  # voxel centres are at integer indices
    tris = np.empty((2 * len(vox), 3), dtype=np.int64)
    tris[0::2] = inv[:, [0, 1, 2]]
    tris[1::2] = inv[:, [0, 2, 3]]
    return verts, tris


def _view_stats(cam: Camera, image: np.ndarray, mask: np.ndarray | None, verts: np.ndarray,
                tris: np.ndarray, face_centre: np.ndarray, face_normal: np.ndarray,
                owner_of_face: np.ndarray, n_vox: int):
    """Per-voxel pixel count, colour sum and sum of squares in one view."""
    # Back faces can never be the front-most surface of a closed voxel set.
    front = np.flatnonzero(np.einsum("ij,ij->i", face_centre - cam.center, face_normal) < 0)
    sub = tris.reshape(-1, 2, 3)[front].reshape(-1, 3)
    r = rasterize(cam, verts, sub)
    m = r.mask if mask is None else r.mask & mask
    owner = owner_of_face[front[r.triangle[m] // 2]]
    col = image[m]
    count = np.bincount(owner, minlength=n_vox)
    s1 = np.stack([np.bincount(owner, col[:, c], n_vox) for c in range(3)], axis=1)
    s2 = np.stack([np.bincount(owner, col[:, c] ** 2, n_vox) for c in range(3)], axis=1)
    return count, s1, s2


def _f_ratio(views, pixels, total, weighted_sq, within, noise_std) -> np.ndarray:
    """F ratio of a one-way analysis of variance of pixel colours, views as
    groups, from per-voxel sums over the views (inf where undefined: < 2 views)."""
    nv = np.asarray(views, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        between = (weighted_sq - total ** 2 / np.maximum(pixels, 1.0)[:, None]).mean(axis=1) / (nv - 1.0)
        within_var = within.mean(axis=1) / np.maximum(pixels - nv, 1.0)
        ratio = np.maximum(between, 0.0) / (within_var + noise_std ** 2)
    return np.where(nv >= 2, ratio, np.inf)


def space_carve(
    occupancy: np.ndarray, grid: Grid, cameras: list[Camera], images: list[np.ndarray],
    noise_std: float, masks: list[np.ndarray] | None = None, k: float = CONSISTENCY_K,
    min_pixels: int = MIN_PIXELS, max_sweeps: int | None = None, robust: bool = True,
) -> CarvingResult:
    """Carve photo-inconsistent voxels from a voxel set (e.g. a visual hull).

    Parameters
    ----------
    occupancy : ndarray [X, Y, Z] bool
        The start (a superset of the subject, such as its visual hull).
    grid : Grid
        Where the voxels are.
    cameras : list of Camera
    images : list of ndarray [H, W, 3]
        One colour image per camera (uint8/uint16, or floats in 0..1).
    noise_std : float
        Sensor noise std in 0..1 units (`estimate_noise`).
    masks : list of ndarray [H, W], optional
        Silhouettes (non-zero = subject): only pixels inside them count, since
        the rest show the background, not the voxel.
    k : float
        A voxel seen by at least two views is carved when the variance of its
        per-view mean colours (weighted by pixel counts, as in a one-way
        analysis of variance with the views as groups) exceeds ``k²`` times the
        variance within the views, which is at least the sensor noise variance:
        the F ratio of the ANOVA, in "standard deviations" ``k``.
    min_pixels : int
        A view counts for a voxel when the voxel owns at least this many pixels.
    max_sweeps : int, optional
        Stop after this many sweeps (default: the grid's largest dimension,
        more than the deepest layer carving could reach).
    robust : bool
        For a voxel seen by three views or more, use the smallest F ratio of
        the view sets that leave one view out, so that a single view whose
        pixels mix the voxel's surface with one behind an occluding edge cannot
        carve it (and start a hole that deepens sweep after sweep).

    Returns
    -------
    CarvingResult
    """
    start = time.perf_counter()
    occ = np.array(occupancy, dtype=bool, copy=True)
    imgs = [_unit(im)[..., :3] for im in images]
    sil = [None] * len(imgs) if masks is None else [np.asarray(m) > 0 for m in masks]
    if max_sweeps is None:
        max_sweeps = int(max(grid.shape))
    removed = 0
    sweeps = 0
    while sweeps < max_sweeps:
        sweeps += 1
        vox, dirs = _surface_faces(occ)
        if vox.size == 0:
            break
        surface = np.unique(vox)
        slot = np.full(occ.size, -1, dtype=np.int64)
        slot[surface] = np.arange(surface.size)
        n = surface.size
        verts, tris = _face_mesh(vox, dirs, grid)
        normal = _DIRS[dirs].astype(float)
        centre = grid.to_world(np.stack(np.unravel_index(vox, grid.shape), axis=1) + 0.5 * normal)
        owner_of_face = slot[vox]
        # Per view: whether it judges the voxel, its pixels, colour sum, pixels ×
        # squared mean, and squared deviations from its mean.
        n_v = len(cameras)
        ok = np.zeros((n_v, n), dtype=bool)
        cnt = np.zeros((n_v, n))
        s1 = np.zeros((n_v, n, 3))
        wsq = np.zeros((n_v, n, 3))
        win = np.zeros((n_v, n, 3))
        for i, (cam, img, m) in enumerate(zip(cameras, imgs, sil)):
            count, sums, squares = _view_stats(cam, img, m, verts, tris, centre, normal, owner_of_face, n)
            good = count >= min_pixels
            c = count[good][:, None].astype(float)
            ok[i] = good
            cnt[i, good] = c[:, 0]
            s1[i, good] = sums[good]
            wsq[i, good] = sums[good] ** 2 / c
            win[i, good] = np.maximum(squares[good] - sums[good] ** 2 / c, 0.0)
        sums = [ok.sum(0), cnt.sum(0), s1.sum(0), wsq.sum(0), win.sum(0)]
        ratio = _f_ratio(*sums, noise_std)
        if robust:
            # Leave each view out in turn and keep the most consistent verdict:
            # one view that sees past an occluding edge does not carve a voxel.
            for i in range(n_v):
                sel = ok[i] & (sums[0] >= 3)
                left = _f_ratio(sums[0][sel] - 1, sums[1][sel] - cnt[i, sel], sums[2][sel] - s1[i, sel],
                                sums[3][sel] - wsq[i, sel], sums[4][sel] - win[i, sel], noise_std)
                ratio[sel] = np.minimum(ratio[sel], left)
        judged = sums[0] >= 2
        bad = judged & (ratio > k * k)
        carve = surface[bad]
        if carve.size == 0:
            break
        occ.ravel()[carve] = False
        removed += int(carve.size)
    return CarvingResult(occ, removed, sweeps, float(noise_std), time.perf_counter() - start)
