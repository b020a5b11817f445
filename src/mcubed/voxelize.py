"""Solid voxelisation of closed triangle meshes, and grids around moving subjects.

A voxel is occupied when its *centre* lies inside the solid, so results are exact
point-membership tests on the grid's voxel centres, without any anti-aliasing.
Mesh and point-cloud inputs (`mcubed.inputs`) and the synthetic studio
(`mcubed.synth`) share these.
"""

from __future__ import annotations

import numpy as np

from .volumes import DEFAULT_FPS, DEFAULT_UP, Grid, make_grid

__all__ = ["fit_grid", "fit_grid_voxel_size", "mesh_topology", "voxelize_mesh"]


def fit_grid(
    points_min,
    points_max,
    resolution: int,
    margin: float = 0.08,
    fps: float = DEFAULT_FPS,
    up: int = DEFAULT_UP,
) -> Grid:
    """A cubic grid of ``resolution``³ cubic voxels around a world box.

    The grid is centred on the box ``[points_min, points_max]`` and its edge is
    the box's largest extent plus ``margin`` times that extent on each side, so a
    free band of at least ``margin × extent`` surrounds the box on every side.

    Parameters
    ----------
    points_min, points_max : array_like [3]
        Corners of the box to hold (world units).
    resolution : int
        Voxels along each axis.
    margin : float
        Free space on every side, as a fraction of the largest box extent.
    fps : float
        Frame rate recorded on the grid.
    up : int
        Up axis recorded on the grid.

    Returns
    -------
    Grid
    """
    resolution = int(resolution)
    if resolution < 1:
        raise ValueError(f"resolution must be positive, got {resolution}")
    lo, hi, extent = _box(points_min, points_max, margin)
    if extent == 0.0:  # a single point still gets a usable grid
        extent = 1.0
    edge = extent * (1.0 + 2.0 * margin)
    voxel_size = edge / resolution
    centre = 0.5 * (lo + hi)
    origin = centre - 0.5 * edge + 0.5 * voxel_size  # centre of voxel (0, 0, 0)
    return make_grid((resolution,) * 3, origin, voxel_size, fps, up)


def fit_grid_voxel_size(
    points_min,
    points_max,
    voxel_size: float,
    margin: float = 0.08,
    fps: float = DEFAULT_FPS,
    up: int = DEFAULT_UP,
) -> Grid:
    """A box grid of cubic voxels of a given size around a world box (as a
    studio's capture volume: a walk is long, not cubic).

    Every side gets ``margin`` times the box's largest extent of free space.

    Parameters
    ----------
    points_min, points_max : array_like [3]
    voxel_size : float
        Edge of a voxel (world units).
    margin, fps, up
        As in `fit_grid`.
    """
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise ValueError(f"voxel size must be positive, got {voxel_size}")
    lo, hi, extent = _box(points_min, points_max, margin)
    pad = margin * extent
    shape = np.maximum(np.ceil((hi - lo + 2 * pad) / voxel_size).astype(int), 1)
    centre = 0.5 * (lo + hi)
    origin = centre - 0.5 * (shape - 1) * voxel_size  # centre of voxel (0, 0, 0)
    return make_grid(tuple(int(n) for n in shape), origin, voxel_size, fps, up)


def _box(points_min, points_max, margin: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Validated corners of a world box and its largest extent."""
    lo = np.asarray(points_min, dtype=float).reshape(3)
    hi = np.asarray(points_max, dtype=float).reshape(3)
    if margin < 0:
        raise ValueError(f"margin must be non-negative, got {margin}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
        raise ValueError("points_max must not be below points_min")
    return lo, hi, float(np.max(hi - lo))


# --------------------------------------------------------------------------- meshes
def voxelize_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    grid: Grid,
    axes: tuple[int, ...] | None = None,
    rule: str = "auto",
) -> np.ndarray:
    """Exact solid voxelisation of a closed triangle mesh by ray casting.

    One ray per row of voxel centres (along the grid's x axis by default) is
    crossed with every triangle whose projected bounding box covers it. Rays that
    meet an edge or a vertex exactly are resolved by a symbolic perturbation of
    the ray (one consistent half-open rule per edge), so on a watertight mesh no
    crossing is counted twice or missed; along the ray a centre exactly on a
    crossing counts as beyond it.

    Two inside rules: *parity* (an odd number of crossings before the centre)
    and *winding* (crossings signed by the triangle's facing, inside where the
    running sum is non-zero). They agree on a closed mesh without
    self-intersections; the winding rule also fills the overlap of
    self-intersecting parts, as animated meshes have where limbs fold into the
    body, which parity would leave hollow.

    Meshes with boundary edges (holes) are voxelised along all three axes and
    each centre is decided by the majority of the rays whose row closes (even
    crossing count, or zero net winding); a row through a hole is ignored, or,
    when no axis closes, its last crossing is dropped.

    Parameters
    ----------
    vertices : ndarray [V, 3]
        World coordinates.
    faces : ndarray [F, 3] int
        Vertex indices of each triangle.
    grid : Grid
    axes : tuple of int, optional
        Ray directions; default ``(0,)`` for a watertight mesh, else ``(0, 1, 2)``.
    rule : {"auto", "parity", "winding"}
        ``"auto"`` uses winding when the faces are consistently oriented (every
        directed edge used once), else parity.

    Returns
    -------
    ndarray [X, Y, Z] bool
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError("vertices must be [V, 3] and faces [F, 3]")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError("face indices out of range")
    if rule not in ("auto", "parity", "winding"):
        raise ValueError(f"unknown rule {rule!r}")
    if axes is None or rule == "auto":
        watertight, oriented = mesh_topology(f)
        if axes is None:
            axes = (0,) if watertight else (0, 1, 2)
        if rule == "auto":
            rule = "winding" if oriented else "parity"
    winding = rule == "winding"
    if len(axes) == 1:
        occ, _ = _cast_rows(v, f, grid, axes[0], winding)
        return occ
    votes = np.zeros(grid.shape, dtype=np.int8)
    valid = np.zeros(grid.shape, dtype=np.int8)
    fallback = None
    for ax in axes:
        occ, ok = _cast_rows(v, f, grid, ax, winding)
        votes += occ & ok
        valid += ok
        if fallback is None:
            fallback = occ
    # Majority of the trustworthy rays; where none is, keep the first axis' guess.
    return np.where(valid > 0, 2 * votes > valid, fallback)


def mesh_topology(faces: np.ndarray) -> tuple[bool, bool]:
    """Whether a triangle mesh is watertight and consistently oriented.

    Returns
    -------
    watertight : bool
        Every undirected edge is shared by exactly two triangles.
    oriented : bool
        No directed edge is used twice (neighbours traverse shared edges in
        opposite directions).
    """
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return True, True
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    n = int(e.max()) + 1
    directed = np.unique(e[:, 0] * n + e[:, 1]).size == len(e)
    es = np.sort(e, axis=1)
    _, counts = np.unique(es[:, 0] * n + es[:, 1], return_counts=True)
    return bool(np.all(counts == 2)), bool(directed)


def _cast_rows(v: np.ndarray, f: np.ndarray, grid: Grid, axis: int, winding: bool) -> tuple[np.ndarray, np.ndarray]:
    """Inside test of every voxel centre with rays along ``axis``.

    Returns the occupancy and a mask that is False on rows that do not close
    (odd crossing count, or non-zero net winding): there the parity of the row
    without its last crossing is used.
    """
    a, b = [d for d in range(3) if d != axis]  # the two projected axes
    org = np.asarray(grid.origin)
    vs = grid.voxel_size
    n_ray = grid.shape[axis]
    na, nb = grid.shape[a], grid.shape[b]

    pa = v[:, a]
    pb = v[:, b]
    # Each triangle's projected bounding box gives the rows it may cross; padded by
    # one row because rounding may put a row exactly on the box outside it (the
    # exact edge test below decides).
    ta, tb = pa[f], pb[f]  # [F, 3]
    ja0 = np.clip(np.ceil((ta.min(1) - org[a]) / vs) - 1, 0, na).astype(np.int64)
    ja1 = np.clip(np.floor((ta.max(1) - org[a]) / vs) + 2, 0, na).astype(np.int64)
    jb0 = np.clip(np.ceil((tb.min(1) - org[b]) / vs) - 1, 0, nb).astype(np.int64)
    jb1 = np.clip(np.floor((tb.max(1) - org[b]) / vs) + 2, 0, nb).astype(np.int64)
    wa = np.maximum(ja1 - ja0, 0)
    wb = np.maximum(jb1 - jb0, 0)
    n_cand = wa * wb
    total = int(n_cand.sum())
    if total == 0:
        return np.zeros(grid.shape, dtype=bool), np.ones(grid.shape, dtype=bool)

    # Expand (triangle, row) candidates without a Python loop.
    tri = np.repeat(np.arange(len(f)), n_cand)
    local = np.arange(total) - np.repeat(np.cumsum(n_cand) - n_cand, n_cand)
    ia = ja0[tri] + local // wb[tri]
    ib = jb0[tri] + local % wb[tri]
    qa = org[a] + vs * ia
    qb = org[b] + vs * ib

    inside = np.ones(total, dtype=bool)
    flat = np.zeros(total, dtype=bool)
    weights = []
    tri_f = f[tri]
    for k in range(3):
        # Edge k is opposite corner k; evaluate it with its end points in a canonical
        # (sorted index) order so both triangles sharing it compute identical bits.
        i_u, i_w, i_o = tri_f[:, (k + 1) % 3], tri_f[:, (k + 2) % 3], tri_f[:, k]
        lo_i = np.minimum(i_u, i_w)
        hi_i = np.maximum(i_u, i_w)
        ua, ub = pa[lo_i], pb[lo_i]
        da, db = pa[hi_i] - ua, pb[hi_i] - ub
        e = da * (qb - ub) - db * (qa - ua)  # 2-D edge function of the ray
        side = np.sign(da * (pb[i_o] - ub) - db * (pa[i_o] - ua))  # where the triangle lies
        # Ray perturbed by (ε, ε²) along (a, b): a point exactly on the edge moves to
        # the side given by the edge normal's dot product with that direction.
        tie = np.where(db != 0, -np.sign(db), np.sign(da))
        inside &= (e * side > 0) | ((e == 0) & (tie * side > 0))
        flat |= side == 0
        # Corner k's barycentric weight is this edge function over twice the area.
        weights.append(e * side)
    inside &= ~flat  # triangles seen edge-on are missed by the perturbed ray
    sel = np.flatnonzero(inside)
    tri_s = tri[sel]
    w = np.stack([wk[sel] for wk in weights], axis=1)
    w /= w.sum(axis=1, keepdims=True)
    # Ray coordinate of the crossing, relative to corner 0 so that a face at
    # constant depth gets exactly that depth.
    td = v[f[tri_s], axis]
    depth = td[:, 0] + w[:, 1] * (td[:, 1] - td[:, 0]) + w[:, 2] * (td[:, 2] - td[:, 0])
    row = ia[sel] * nb + ib[sel]
    if winding:
        # A ray along +axis enters an outward-facing surface where the face normal
        # points against it; orientation-agnostic since "inside" is "non-zero".
        c0 = v[f[tri_s, 0]]
        e1 = v[f[tri_s, 1]] - c0
        e2 = v[f[tri_s, 2]] - c0
        normal = e1[:, a] * e2[:, b] - e1[:, b] * e2[:, a]  # ±(normal · ray axis)
        step = -np.sign(normal).astype(np.int16) if (a, b) != (0, 2) else np.sign(normal).astype(np.int16)
    else:
        step = np.ones(len(sel), dtype=np.int16)

    # Number of voxel centres strictly before each crossing (centres at or beyond
    # it are toggled), settled by comparing with the centres themselves.
    kx = np.clip(np.ceil((depth - org[axis]) / vs), 0, n_ray).astype(np.int64)
    kx -= (kx > 0) & (org[axis] + vs * (kx - 1) >= depth)
    kx += (kx < n_ray) & (org[axis] + vs * kx < depth)
    order = np.lexsort((kx, row))
    row, kx, step = row[order], kx[order], step[order]

    n_rows = na * nb
    counts = np.bincount(row, minlength=n_rows)
    net = np.bincount(row, weights=step, minlength=n_rows) if winding else counts % 2
    bad = net != 0
    if bad.any():
        # Rows that do not close (a ray through a hole): parity without the last crossing.
        last = np.cumsum(counts) - 1
        keep = np.ones(len(row), dtype=bool)
        keep[last[bad & (counts > 0)]] = False
        in_bad = bad[row]
        step = np.where(in_bad, np.int16(1), step)
        row, kx, step = row[keep], kx[keep], step[keep]
    # Only rows that some triangle crosses need a running sum.
    active, slot = np.unique(row, return_inverse=True)
    toggles = np.zeros((len(active), n_ray + 1), dtype=np.int16)
    np.add.at(toggles, (slot, kx), step)
    run = np.cumsum(toggles[:, :n_ray], axis=1, dtype=np.int16)
    if winding:
        hit = np.where(bad[active][:, None], (run & 1).astype(bool), run != 0)
    else:
        hit = (run & 1).astype(bool)
    filled = np.zeros((n_rows, n_ray), dtype=bool)
    filled[active] = hit
    filled = filled.reshape(na, nb, n_ray)
    valid = np.broadcast_to(~bad.reshape(na, nb, 1), filled.shape)
    # Back to [X, Y, Z]: the layout is (a, b, axis) with a < b.
    perm = np.argsort([a, b, axis])
    occ = np.ascontiguousarray(np.transpose(filled, perm))
    ok = np.ascontiguousarray(np.transpose(valid, perm))
    return occ, ok
