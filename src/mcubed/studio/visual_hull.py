"""The visual hull of silhouettes on a voxel grid, carved coarse to fine.

Definition (what `brute_force_hull` computes): a voxel is occupied when its
centre projects, in every camera, in front of the camera into a silhouette
pixel; the pixel of an image point (u, v) is the one whose centre is nearest,
(floor(u + ½), floor(v + ½)), and points outside the image are outside.

`VisualHull` gives the same voxels at a cost that follows the surface rather
than the volume. The grid is cut into cubic cells of 2^L voxels; a cell is
projected into each camera by its corners, and the rectangle of pixels that
all its voxel centres can round to is looked up in the silhouette's
summed-area table: no silhouette pixel there means the whole cell is outside
(it is dropped), only silhouette pixels means the whole cell is inside for that
camera (the camera is not asked again for its sub-cells), anything else means
the cell is split into 8. Cells inside for every camera are filled whole;
single voxels are decided by their centres. Without distortion the projection
of a cell is the convex hull of its projected corners, so every decision is the
brute-force one; the only differences come from rounding a centre that
projects within a hair of a pixel border, i.e. on a silhouette edge. With
distortion the rectangle is taken over a 3×3×3 lattice of points of the cell
and widened by the bulge the distortion shows between the corners and that
lattice (exact to second order of the distortion across a cell).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..volumes import Grid
from .cameras import Camera

__all__ = ["VisualHull", "brute_force_hull", "carve", "near_silhouette_edge"]

#: Margin in pixels added to every cell rectangle against floating-point rounding
#: (single precision: about 1e-4 pixel on a 4000-pixel image).
_EPS_PX = 1e-2
#: Depth, relative to the voxel size, below which a point counts as behind a camera.
_MIN_DEPTH = 1e-9

_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)
_LATTICE = np.array([[i, j, k] for i in (0, 1, 2) for j in (0, 1, 2) for k in (0, 1, 2)],
                    dtype=np.float64) / 2.0


class _View:
    """One camera's projection of the grid's voxel centres.

    Without distortion the homogeneous image point of voxel (i, j, k) is
    ``h0 + i a + j b + k c``; its three components are kept as per-axis
    tables, so that the 8 corners of a batch of cells cost 6 gathers per
    component and a broadcast sum.
    """

    def __init__(self, camera: Camera, grid: Grid):
        self.camera = camera
        self.width, self.height = int(camera.width), int(camera.height)
        self.grid = grid
        self.distorted = camera.distorted
        P = camera.projection_matrix()
        vs = grid.voxel_size
        origin = np.asarray(grid.origin, dtype=np.float64)
        h0 = P[:, :3] @ origin + P[:, 3]
        # tables[c][axis][i]: component c of the homogeneous point, axis's share.
        # Single precision halves the memory traffic; its rounding (well under
        # _EPS_PX) only matters for centres on a pixel border.
        self.tables = [[np.ascontiguousarray(vs * P[c, axis] * np.arange(n) + (h0[c] if axis == 0 else 0.0),
                                             dtype=np.float32)
                        for axis, n in enumerate(grid.shape)] for c in range(3)]
        # Depth is the third homogeneous coordinate (K's last row is 0 0 1).
        self.min_depth = _MIN_DEPTH * vs
        # Depth is affine in the voxel indices, so if the grid's 8 corners are in
        # front of the camera, every voxel is, and no point needs the test.
        corners = np.where(_CORNERS == 1, np.array(grid.shape) - 1, 0)
        self.all_front = bool(np.all(camera.to_camera(grid.to_world(corners))[:, 2] > self.min_depth))

    def corners(self, ends: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Image points (u [8, n], v [8, n]) and depths [8, n] of the corners of
        cells whose first and last voxel indices are ``ends`` [3 axes, 2, n];
        corner ``4 a + 2 b + c`` takes the last index on the axes where a, b, c are 1."""
        n = ends.shape[2]
        if self.distorted:
            pts = np.stack([ends[0][_CORNERS[:, 0]], ends[1][_CORNERS[:, 1]], ends[2][_CORNERS[:, 2]]],
                           axis=-1)  # [8, n, 3]
            uv, z = self.camera.project(self.grid.to_world(pts))
            return uv[..., 0], uv[..., 1], z
        h = []
        for tx, ty, tz in self.tables:
            a, b, c = tx[ends[0]], ty[ends[1]], tz[ends[2]]  # [2, n] each
            h.append((a[:, None, None, :] + b[None, :, None, :] + c[None, None, :, :]).reshape(8, n))
        z = h[2]
        inv = np.float32(1.0) / (z if self.all_front else np.where(z > self.min_depth, z, np.float32(1.0)))
        h[0] *= inv
        h[1] *= inv
        return h[0], h[1], z

    def lookup(self, u: np.ndarray, v: np.ndarray, z: np.ndarray, padded: np.ndarray) -> np.ndarray:
        """Whether image points fall in front of the camera on a silhouette pixel;
        ``padded`` is the mask with a border of one False pixel all round, so
        that points off the image need no test of their own. Overwrites u, v."""
        w, h = self.width, self.height
        # Clipped just past the image, then shifted by the border and rounded to the
        # nearest pixel centre (truncation is floor: the values are >= 0 by then).
        np.clip(u, -1.5, w + 0.25, out=u)
        np.clip(v, -1.5, h + 0.25, out=v)
        u += 1.5
        v += 1.5
        flat = v.astype(np.intp)
        flat *= w + 2
        flat += u.astype(np.intp)
        if not self.all_front:
            flat[z <= self.min_depth] = 0  # behind the camera: the border pixel
        return padded.ravel()[flat]

    def rectangles(self, ends: np.ndarray):
        """Pixel rectangles (col0, col1, row0, row1, inclusive) that the voxel
        centres of cells with ``ends`` can round to, whether each cell lies
        wholly in front of the camera, and whether wholly behind it."""
        if not self.distorted:
            u, v, z = self.corners(ends)
            umin, umax, vmin, vmax = u.min(axis=0), u.max(axis=0), v.min(axis=0), v.max(axis=0)
        else:
            lo = ends[:, 0, :].T.astype(np.float64)
            span = (ends[:, 1, :] - ends[:, 0, :]).T.astype(np.float64)
            pts = lo[None, :, :] + _LATTICE[:, None, :] * span[None, :, :]
            uv, z = self.camera.project(self.grid.to_world(pts))
            corner = np.isin(np.arange(27), [0, 2, 6, 8, 18, 20, 24, 26])
            lat_min, lat_max = uv.min(axis=0), uv.max(axis=0)
            cor_min, cor_max = uv[corner].min(axis=0), uv[corner].max(axis=0)
            bulge = np.maximum(cor_min - lat_min, lat_max - cor_max).max(axis=1)
            umin, vmin = (lat_min - bulge[:, None]).T
            umax, vmax = (lat_max + bulge[:, None]).T
        if self.all_front:
            front, behind = True, False
        else:
            front = (z > self.min_depth).all(axis=0)
            behind = (z <= self.min_depth).all(axis=0)
        return (np.floor(umin - _EPS_PX + 0.5), np.floor(umax + _EPS_PX + 0.5),
                np.floor(vmin - _EPS_PX + 0.5), np.floor(vmax + _EPS_PX + 0.5), front, behind)


class VisualHull:
    """Carves silhouettes of fixed cameras on a fixed grid, frame after frame.

    Parameters
    ----------
    cameras : list of Camera
        At most 64 (the undecided cameras of a cell are bits of an integer).
    grid : Grid
    top_cell : int, optional
        Edge of the coarsest cells in voxels, a power of two (default: the one
        that cuts the longest axis into 8 to 16 cells).
    workers : int
        Threads sharing the top cells (default 1: on this project's shared
        2-core machine 2 threads measured no faster); the result does not
        depend on it.
    """

    def __init__(self, cameras: list[Camera], grid: Grid, top_cell: int | None = None,
                 workers: int = 1):
        if not cameras or len(cameras) > 64:
            raise ValueError(f"1 to 64 cameras, not {len(cameras)}")
        self.cameras = list(cameras)
        self.grid = grid
        self.shape = tuple(int(n) for n in grid.shape)
        if top_cell is None:
            top_cell = 1 << max(1, int(math.floor(math.log2(max(self.shape) / 8))))
        if top_cell < 2 or top_cell & (top_cell - 1):
            raise ValueError(f"top_cell must be a power of two of at least 2, not {top_cell}")
        self.top_cell = top_cell
        self.views = [_View(c, grid) for c in self.cameras]
        self.workers = max(1, int(workers))
        self.last_stats: dict[str, int] = {}

    def _ends(self, cells: np.ndarray, s: int) -> np.ndarray:
        """First and last voxel index of cells of size ``s``: [3 axes, 2, n]."""
        lo = cells.T * s
        hi = np.minimum(lo + (s - 1), np.array(self.shape, dtype=lo.dtype)[:, None] - 1)
        return np.stack([lo, hi], axis=1)

    def carve(self, masks: list[np.ndarray]) -> np.ndarray:
        """The visual hull of one frame's silhouettes (bool [H, W] per camera, in
        the cameras' order) as a bool volume of the grid's shape."""
        import cv2

        if len(masks) != len(self.views):
            raise ValueError(f"{len(masks)} masks for {len(self.views)} cameras")
        masks = [np.ascontiguousarray(m, dtype=bool) for m in masks]
        for m, v in zip(masks, self.views):
            if m.shape != (v.height, v.width):
                raise ValueError(f"mask of camera {v.camera.name!r} is {m.shape[::-1]}, "
                                 f"not {v.width}×{v.height}")
        # Summed-area tables, one row and column of zeros in front: (H + 1, W + 1);
        # and the masks with a border of one outside pixel, for the voxel tests.
        sats = [cv2.integral(m.view(np.uint8)) for m in masks]
        padded = [np.pad(m, 1) for m in masks]
        top = np.indices(-(-np.array(self.shape) // self.top_cell)).reshape(3, -1).T.astype(np.intp)
        # The top cells are independent: dealt round the workers (NumPy releases
        # the GIL in its loops), the union does not depend on how they are dealt.
        n = min(self.workers, len(top))
        if n > 1:
            with ThreadPoolExecutor(n) as pool:
                parts = list(pool.map(lambda i: self._descend(top[i::n], sats, padded), range(n)))
        else:
            parts = [self._descend(top, sats, padded)]
        self.last_stats = {k: sum(p[2][k] for p in parts) for k in parts[0][2]}
        full_levels = [lv for p in parts for lv in p[0]]
        voxels = np.concatenate([p[1] for p in parts])
        return self._assemble(full_levels, voxels)

    def _descend(self, cells: np.ndarray, sats, padded):
        """Coarse to fine from top cells: (cells wholly inside per level, inside
        voxels [n, 3], counts)."""
        shape = np.array(self.shape)
        s = self.top_cell
        # Bit v set: camera v has not yet seen the whole cell inside its silhouette.
        pending = np.full(len(cells), (1 << len(self.views)) - 1, dtype=np.uint64)
        full_levels: list[tuple[int, np.ndarray]] = []
        stats = {"cells_tested": 0, "voxels_tested": 0}
        while s > 2 and len(cells):
            ends = self._ends(cells, s)
            alive = np.ones(len(cells), dtype=bool)
            for v, (view, sat) in enumerate(zip(self.views, sats)):
                bit = np.uint64(1 << v)
                idx = np.flatnonzero(((pending & bit) != 0) & alive)
                if not len(idx):
                    continue
                stats["cells_tested"] += len(idx)
                inside, outside = self._classify(view, sat, ends[:, :, idx])
                alive[idx[outside]] = False
                pending[idx[inside]] &= ~bit
            full = alive & (pending == 0)
            if full.any():
                full_levels.append((s, cells[full]))
            split = alive & (pending != 0)
            cells, pending = cells[split], pending[split]
            s //= 2
            # Children: 8 per cell, those starting beyond the grid dropped.
            cells = (cells[:, None, :] * 2 + _CORNERS[None, :, :]).reshape(-1, 3)
            pending = np.repeat(pending, 8)
            if np.any(shape % (2 * s)):
                keep = (cells[:, 0] * s < shape[0]) & (cells[:, 1] * s < shape[1]) \
                    & (cells[:, 2] * s < shape[2])
                cells, pending = cells[keep], pending[keep]
        # Cells of 2³ voxels: their voxel centres are their corners, tested directly
        # in the cameras still undecided (a corner past the grid's end repeats the
        # last voxel and is dropped).
        ends = self._ends(cells, 2)
        voxel_ijk = np.stack([(ends[a, 0] + _CORNERS[:, a, None]) for a in range(3)], axis=-1)
        voxel_alive = np.all(voxel_ijk < shape, axis=2)  # [8, n]
        for v, (view, mask) in enumerate(zip(self.views, padded)):
            bit = np.uint64(1 << v)
            idx = np.flatnonzero(((pending & bit) != 0) & voxel_alive.any(axis=0))
            if not len(idx):
                continue
            stats["voxels_tested"] += 8 * len(idx)
            u, w, z = view.corners(ends[:, :, idx])
            voxel_alive[:, idx] &= view.lookup(u, w, z, mask)
        return full_levels, voxel_ijk[voxel_alive], stats

    def _classify(self, view: _View, sat: np.ndarray, ends: np.ndarray):
        """(inside, outside) for cells in one camera, from its summed-area table."""
        col0, col1, row0, row1, front, behind = view.rectangles(ends)
        c0 = np.clip(col0, 0, view.width).astype(np.intp)
        c1 = np.clip(col1 + 1, 0, view.width).astype(np.intp)
        r0 = np.clip(row0, 0, view.height).astype(np.intp)
        r1 = np.clip(row1 + 1, 0, view.height).astype(np.intp)
        count = (sat[r1, c1].astype(np.int64) - sat[r0, c1] - sat[r1, c0] + sat[r0, c0])
        # The rectangle's whole area, pixels outside the image included (they are outside).
        area = (col1 - col0 + 1) * (row1 - row0 + 1)
        inside = front & (count == area)
        outside = behind | (front & (count == 0))
        return inside, outside

    def _assemble(self, full_levels, voxels: np.ndarray) -> np.ndarray:
        """The volume from the cells found wholly inside at each level and the
        single voxels found inside: each filled once, so the cost follows the
        occupied voxels, not the grid."""
        top = self.top_cell
        padded = tuple(int(d) for d in -(-np.array(self.shape) // top) * top)
        vol = np.zeros(padded, dtype=bool)
        for s, c in full_levels:
            blocks = vol.reshape(padded[0] // s, s, padded[1] // s, s, padded[2] // s, s)
            blocks[c[:, 0], :, c[:, 1], :, c[:, 2], :] = True
        if len(voxels):
            vol[voxels[:, 0], voxels[:, 1], voxels[:, 2]] = True
        if padded == self.shape:
            return vol
        return np.ascontiguousarray(vol[: self.shape[0], : self.shape[1], : self.shape[2]])


def carve(cameras: list[Camera], masks: list[np.ndarray], grid: Grid) -> np.ndarray:
    """The visual hull of one frame's silhouettes on ``grid`` (see `VisualHull`)."""
    return VisualHull(cameras, grid).carve(masks)


def brute_force_hull(cameras: list[Camera], masks: list[np.ndarray], grid: Grid) -> np.ndarray:
    """The visual hull by testing every voxel centre against every mask (the
    definition `VisualHull` reproduces; for tests and benchmarks)."""
    shape = tuple(grid.shape)
    out = np.ones(shape, dtype=bool)
    ij = np.indices(shape[:2]).reshape(2, -1).T
    for k in range(shape[2]):  # slice by slice: bounded memory
        ijk = np.c_[ij, np.full(len(ij), k)]
        world = grid.to_world(ijk)
        keep = np.ones(len(ijk), dtype=bool)
        for cam, mask in zip(cameras, masks):
            uv, z = cam.project(world)
            col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
            ok = (z > _MIN_DEPTH * grid.voxel_size) & (col >= 0) & (col < cam.width) \
                & (row >= 0) & (row < cam.height)
            hit = np.zeros(len(ijk), dtype=bool)
            hit[ok] = mask[row[ok].astype(np.intp), col[ok].astype(np.intp)]
            keep &= hit
        out[:, :, k] = keep.reshape(shape[:2])
    return out


def near_silhouette_edge(cameras: list[Camera], masks: list[np.ndarray], grid: Grid,
                         ijk: np.ndarray, tolerance: float = 0.5) -> np.ndarray:
    """Whether each voxel centre (indices [n, 3]) projects, in some camera,
    within ``tolerance`` pixels (max-norm) of a border between a silhouette
    pixel and a non-silhouette pixel (or the image border)."""
    world = grid.to_world(ijk)
    near = np.zeros(len(ijk), dtype=bool)
    for cam, mask in zip(cameras, masks):
        padded = np.pad(np.asarray(mask, dtype=bool), 1)
        uv, _ = cam.project(world)
        # The pixels a square of half-size `tolerance` around the point overlaps.
        c0 = np.floor(uv[:, 0] - tolerance + 0.5).astype(np.int64)
        c1 = np.floor(uv[:, 0] + tolerance + 0.5).astype(np.int64)
        r0 = np.floor(uv[:, 1] - tolerance + 0.5).astype(np.int64)
        r1 = np.floor(uv[:, 1] + tolerance + 0.5).astype(np.int64)
        values = []
        for c in (c0, c1):
            for r in (r0, r1):
                cc = np.clip(c + 1, 0, padded.shape[1] - 1)
                rr = np.clip(r + 1, 0, padded.shape[0] - 1)
                values.append(padded[rr, cc])
        values = np.stack(values)
        near |= values.any(axis=0) & ~values.all(axis=0)
    return near
