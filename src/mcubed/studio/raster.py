"""A vectorised triangle rasteriser with a z-buffer, in NumPy.

`rasterize` renders a triangle mesh given in world coordinates through one
`Camera` and returns, per pixel, the depth of the nearest triangle, its index
and the perspective-correct barycentric coordinates of the pixel centre in it,
so that any per-vertex quantity (colour, normal, body id, texture coordinates)
can be interpolated with `Raster.interpolate`.

Coverage is exact: a pixel belongs to a triangle when its centre does, tested
with edge functions evaluated at the pixel centre. Every edge's function is
computed once from its two end points in a canonical order (lower vertex index
first), so the two triangles sharing an edge see exactly opposite values, and a
centre lying exactly on an edge (or on a vertex) is given to one side only by a
symbolic perturbation of the centre (a top-left rule). A closed mesh therefore
renders without pinholes or doubly covered pixels along its edges.

Work is vectorised over triangles: they are bucketed by the size of their pixel
bounding box (powers of two), and every candidate pixel of a chunk of a bucket
is tested at once; fragments are resolved against the z-buffer chunk by chunk,
so memory stays bounded by the chunk size, not by the mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import Camera

__all__ = ["Raster", "rasterize"]

#: Upper bound on the candidate pixel tests held in memory at once.
_CHUNK_TESTS = 1 << 21


@dataclass
class Raster:
    """What a camera sees of a triangle mesh.

    Attributes
    ----------
    depth : ndarray [H, W] float64
        Camera-frame z of the nearest surface at each pixel centre, ``inf`` where
        no triangle covers the pixel.
    triangle : ndarray [H, W] int64
        Index of that triangle, -1 where none.
    barycentric : ndarray [H, W, 3] float64
        Perspective-correct barycentric coordinates of the pixel centre in the
        triangle (weights of its three vertices, in face order); zero where none.
    """

    depth: np.ndarray
    triangle: np.ndarray
    barycentric: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        """Pixels covered by some triangle [H, W] bool."""
        return self.triangle >= 0

    def interpolate(self, faces: np.ndarray, values: np.ndarray, fill=0.0) -> np.ndarray:
        """Per-pixel interpolation of per-vertex ``values`` [V, ...].

        Parameters
        ----------
        faces : ndarray [F, 3]
            The faces that were rasterised.
        values : ndarray [V, ...]
            One value (or vector) per vertex.
        fill : scalar
            Value of uncovered pixels.

        Returns
        -------
        ndarray [H, W, ...]
        """
        values = np.asarray(values)
        out = np.full(self.triangle.shape + values.shape[1:], fill, dtype=np.result_type(values, float))
        m = self.mask
        corners = values[np.asarray(faces)[self.triangle[m]]]  # [N, 3, ...]
        w = self.barycentric[m].reshape((-1, 3) + (1,) * (values.ndim - 1))
        out[m] = np.sum(corners * w, axis=1)
        return out


def rasterize(
    camera: Camera, vertices: np.ndarray, faces: np.ndarray, near: float | None = None,
) -> Raster:
    """Render a triangle mesh through a camera with a z-buffer.

    Both sides of every triangle are drawn. Triangles with a vertex nearer than
    ``near`` (or behind the camera) are culled whole, as are triangles of zero
    projected area.

    Lens distortion is applied to the vertices only (`Camera.project`) and the
    edges are drawn straight in the distorted image; that is exact without
    distortion and a good approximation for triangles a few pixels across, where
    the curvature of a distorted edge is far below a pixel. Tessellate large
    planes when the lens is strongly distorted.

    Parameters
    ----------
    camera : Camera
    vertices : ndarray [V, 3]
        World coordinates.
    faces : ndarray [F, 3] int
        Vertex indices of each triangle.
    near : float, optional
        Near-plane depth; default 1e-6 times the largest vertex depth (only what
        lies at or behind the optical centre is culled).

    Returns
    -------
    Raster
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    h, w = int(camera.height), int(camera.width)
    depth = np.full(h * w, np.inf)
    tri = np.full(h * w, -1, dtype=np.int64)
    bary = np.zeros((h * w, 3))
    if len(f) == 0 or len(v) == 0:
        return Raster(depth.reshape(h, w), tri.reshape(h, w), bary.reshape(h, w, 3))
    uv, z = camera.project(v)
    if near is None:
        near = 1e-6 * max(float(z.max()), 0.0)
    near = max(float(near), 1e-12)

    zf = z[f]
    uvf = uv[f]  # [F, 3, 2]
    keep = np.all(zf > near, axis=1) & np.all(np.isfinite(uvf), axis=(1, 2))
    # The pixel centres inside each bounding box, clipped to the image: a small
    # triangle between pixel centres has none and is dropped here (non-finite
    # uv: culled above).
    uvf = np.where(np.isfinite(uvf), uvf, 0.0)
    lo = np.maximum(np.ceil(uvf.min(axis=1)).astype(np.int64), 0)
    hi = np.minimum(np.floor(uvf.max(axis=1)).astype(np.int64), [w - 1, h - 1])
    keep &= np.all(hi >= lo, axis=1)
    # Signed double area: orient every triangle counter-clockwise in (u, v).
    e1 = uvf[:, 1] - uvf[:, 0]
    e2 = uvf[:, 2] - uvf[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    keep &= np.isfinite(area) & (area != 0)
    ids = np.flatnonzero(keep)
    if ids.size == 0:
        return Raster(depth.reshape(h, w), tri.reshape(h, w), bary.reshape(h, w, 3))

    size = np.max(hi[ids] - lo[ids] + 1, axis=1)
    bucket = np.ceil(np.log2(size)).astype(np.int64)
    for b in np.unique(bucket):
        members = ids[bucket == b]
        side = 1 << int(b)
        per_chunk = max(1, _CHUNK_TESTS // (side * side))
        for start in range(0, members.size, per_chunk):
            chunk = members[start:start + per_chunk]
            _raster_chunk(chunk, side, f, uv, z, lo, hi, area, w, depth, tri, bary)
    return Raster(depth.reshape(h, w), tri.reshape(h, w), bary.reshape(h, w, 3))


def _raster_chunk(ids, side, f, uv, z, lo, hi, area, width, depth, tri, bary) -> None:
    """Test every candidate pixel of triangles ``ids`` (bounding boxes up to
    ``side`` pixels) and merge the covered fragments into the buffers."""
    off = np.arange(side)
    px = lo[ids, 0][:, None, None] + off[None, None, :]  # [n, 1, side]
    py = lo[ids, 1][:, None, None] + off[None, :, None]  # [n, side, 1]
    inside_box = (px <= hi[ids, 0][:, None, None]) & (py <= hi[ids, 1][:, None, None])
    fi = f[ids]  # [n, 3]
    sign = np.sign(area[ids])[:, None, None]
    lam = []
    covered = inside_box
    for k in range(3):
        # Edge k is opposite vertex k: from vertex k+1 to vertex k+2.
        ia, ib = fi[:, (k + 1) % 3], fi[:, (k + 2) % 3]
        flip = ia > ib
        a = np.where(flip, ib, ia)
        bb = np.where(flip, ia, ib)
        ax, ay = uv[a, 0][:, None, None], uv[a, 1][:, None, None]
        dx, dy = (uv[bb, 0] - uv[a, 0])[:, None, None], (uv[bb, 1] - uv[a, 1])[:, None, None]
        canon = dx * (py - ay) - dy * (px - ax)  # identical for both triangles of the edge
        s = np.where(flip, -1.0, 1.0)[:, None, None] * sign
        e = s * canon
        # A centre exactly on the edge is nudged by (+eps, +eps²): the edge
        # function then changes by eps·(-dy) (or eps²·dx when dy == 0).
        tie = s * np.where(dy != 0, -dy, dx)
        covered = covered & ((e > 0) | ((e == 0) & (tie > 0)))
        lam.append(e)
    if not covered.any():
        return
    t_idx, jy, ix = np.nonzero(covered)
    l = np.stack([lam[k][t_idx, jy, ix] for k in range(3)], axis=1)  # screen barycentrics × |area|
    l /= np.abs(area[ids][t_idx])[:, None]
    inv_z = l / z[fi[t_idx]]
    denom = inv_z.sum(axis=1)
    frag_z = 1.0 / denom
    frag_b = inv_z / denom[:, None]
    pix = (lo[ids, 1][t_idx] + jy) * width + lo[ids, 0][t_idx] + ix
    frag_t = ids[t_idx]
    # Nearest fragment per pixel (ties: lowest triangle index), then the z-test.
    order = np.lexsort((frag_t, frag_z, pix))
    pix, frag_z, frag_t, frag_b = pix[order], frag_z[order], frag_t[order], frag_b[order]
    first = np.ones(pix.size, dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    pix, frag_z, frag_t, frag_b = pix[first], frag_z[first], frag_t[first], frag_b[first]
    cur_z, cur_t = depth[pix], tri[pix]
    win = (frag_z < cur_z) | ((frag_z == cur_z) & ((cur_t < 0) | (frag_t < cur_t)))
    pix = pix[win]
    depth[pix] = frag_z[win]
    tri[pix] = frag_t[win]
    bary[pix] = frag_b[win]
