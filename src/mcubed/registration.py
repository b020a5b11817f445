"""Rigid registration of each body's reference voxels to every frame (ICP).

The poses from the ellipsoid paths (`mcubed.bodies`) are only as precise as the
ellipsoids, whose voxel subsets shift a little from frame to frame. Each body's
surface voxels in the reference frame are a rigid template; registering it to a
frame's surface voxels by iterative closest points, starting from the ellipsoid
pose, gives the body's pose from all of its voxels. Correspondences farther than
a few times the median distance (voxels of a neighbouring body, a touching limb,
a phantom volume) are dropped, and the same weak pull towards the starting
rotation as in `mcubed.bodies` keeps the unobservable spin of a cylindrical limb
where the ellipsoids put it.

Frames are independent (each starts from its own ellipsoid pose), so they can be
registered in any order or in parallel with the same result.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from .bodies import BodyMotion
from .neighbours import SurfaceTree
from .parallel import Threads, map_ordered, stage_task
from .progress import progress


#: Fixed cost of one more batch of bodies in `register_frame`, in padded points.
_BATCH_COST = 1000


@dataclass(frozen=True)
class RegistrationParameters:
    """Parameters of the per-frame ICP.

    Attributes
    ----------
    iterations : int
        ICP iterations per frame from the ellipsoid poses.
    refine_iterations : int
        Iterations of the second registration, after the reference labels were
        corrected (it starts from the first one's result).
    max_template_points : int
        Surface voxels per body template (evenly thinned beyond that).
    trim_factor : float
        Correspondences farther than this many median distances are dropped.
    min_trim_voxels : float
        ... but never those closer than this (voxels).
    damping : float
        Tikhonov damping of the 6×6 point-to-plane system, relative to its mean
        eigenvalue: motions the surface does not constrain (the spin of a
        cylinder, a slide along it) stay where the starting pose put them.
    repair_factor : float
        A body whose residual in a frame exceeds this many times its median
        residual is registered again from the neighbouring frames' poses (0: off).
    """

    iterations: int = 3
    refine_iterations: int = 2
    max_template_points: int = 250
    trim_factor: float = 2.5
    min_trim_voxels: float = 1.5
    damping: float = 1e-3
    repair_factor: float = 1.5


@dataclass
class Templates:
    """Reference surface points of every body, concatenated body by body.

    Attributes
    ----------
    points : ndarray [P, 3]
    normals : ndarray [P, 3]
    body : ndarray [P] int (non-decreasing)
    n_bodies : int
    """

    points: np.ndarray
    normals: np.ndarray
    body: np.ndarray
    n_bodies: int
    _padded: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _batches: list | None = field(default=None, init=False, repr=False, compare=False)

    def take(self, bodies: np.ndarray) -> "Templates":
        """The templates of some bodies, renumbered 0, 1, ... in the given order."""
        bodies = np.asarray(bodies, dtype=np.int64)
        rank = np.full(self.n_bodies, -1, dtype=np.int64)
        rank[bodies] = np.arange(len(bodies))
        new = rank[self.body]
        order = np.flatnonzero(new >= 0)
        order = order[np.argsort(new[order], kind="stable")]
        return Templates(self.points[order], self.normals[order], new[order], len(bodies))

    def repeat(self, copies: int) -> "Templates":
        """``copies`` copies of all the bodies, one after the other: body b of
        copy i is body i·B + b (to register several starting poses at once)."""
        offsets = np.repeat(np.arange(copies) * self.n_bodies, len(self.body))
        return Templates(np.tile(self.points, (copies, 1)), np.tile(self.normals, (copies, 1)),
                         np.tile(self.body, copies) + offsets, copies * self.n_bodies)

    def padded(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points and normals as [B, M, 3] arrays, one row per body padded to the
        largest body's M points, and the [B, M] mask of real points: per-body
        sums become batched matrix products."""
        if self._padded is None:
            counts = np.bincount(self.body, minlength=self.n_bodies)
            m = max(int(counts.max()) if counts.size else 0, 1)
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
            col = np.arange(len(self.body)) - starts[self.body]
            pts = np.zeros((self.n_bodies, m, 3))
            nrm = np.zeros((self.n_bodies, m, 3))
            valid = np.zeros((self.n_bodies, m), bool)
            pts[self.body, col] = self.points
            nrm[self.body, col] = self.normals
            valid[self.body, col] = True
            self._padded = (pts, nrm, valid)
        return self._padded

    def batches(self) -> list[tuple[np.ndarray, "Templates"]]:
        """The bodies with points in batches of similar size, each with its own
        templates: (body indices, `take` of them).

        Padding every body to the largest one's points costs as much as the
        padded points; with many small bodies beside a few large ones (the
        candidate bodies before merging: 62 on the built-in quadruped, 3156
        points padded to 15500) most of the work is padding. Bodies sorted by
        size are cut into the runs that minimise the padded points plus a
        fixed cost per batch (``_BATCH_COST`` points, about what one more pass
        of the ICP's NumPy calls costs). Bodies without points are left out:
        they keep their poses.
        """
        if self._batches is None:
            counts = np.bincount(self.body, minlength=self.n_bodies)
            order = np.argsort(-counts, kind="stable")
            order = order[counts[order] > 0]
            c = counts[order]
            n = len(c)
            runs = [order]
            if n and n * c[0] > c.sum() + _BATCH_COST:  # (else one batch is best)
                # best[j]: least cost of the n largest bodies' first j; cut[j]:
                # where the last batch of that best split starts.
                best = np.zeros(n + 1)
                cut = np.zeros(n + 1, dtype=np.int64)
                for j in range(1, n + 1):
                    costs = best[:j] + (j - np.arange(j)) * c[:j] + _BATCH_COST
                    cut[j] = int(np.argmin(costs))
                    best[j] = costs[cut[j]]
                runs, j = [], n
                while j > 0:
                    runs.append(order[cut[j]:j])
                    j = cut[j]
            if len(runs) == 1 and n == self.n_bodies:
                self._batches = [(np.arange(n), self)]
            else:
                self._batches = [(np.sort(r), self.take(np.sort(r))) for r in runs[::-1] if len(r)]
        return self._batches

    @classmethod
    def from_labels(cls, points: np.ndarray, normals: np.ndarray, labels: np.ndarray,
                    n_bodies: int, max_points: int) -> "Templates":
        """Thin each body's surface voxels to at most ``max_points`` (evenly).

        Parameters
        ----------
        points, normals : ndarray [S, 3]
            Surface voxels of the reference frame and their normals.
        labels : ndarray [S] int
            Body of each.
        """
        pts, nrm, body = [], [], []
        for b in range(n_bodies):
            idx = np.flatnonzero(labels == b)
            if idx.size > max_points:
                idx = idx[np.linspace(0, idx.size - 1, max_points).round().astype(int)]
            pts.append(points[idx])
            nrm.append(normals[idx])
            body.append(np.full(idx.size, b))
        return cls(np.concatenate(pts), np.concatenate(nrm), np.concatenate(body), n_bodies)


class FrameSurfaces:
    """Surface voxels of every frame, with a search tree per frame built on first
    use and kept: registration, the search for missed bodies and the merge tests
    all query the same frames many times."""

    def __init__(self, points: list[np.ndarray]):
        self.points = points
        self._trees: dict[int, SurfaceTree] = {}

    def __len__(self) -> int:
        return len(self.points)

    def __getstate__(self) -> dict:
        # Trees are rebuilt where they are needed (a worker process): cheaper
        # than sending them.
        return {"points": self.points, "_trees": {}}

    def build_trees(self) -> None:
        """Build every frame's tree not built yet, on threads (the builds run
        outside the GIL). Before a stage forks its workers (`mcubed.parallel.
        Processes`): they inherit the trees, and the calling process, which
        uses them again later, keeps them."""
        missing = [t for t in range(len(self.points)) if t not in self._trees]
        # All at once: the threads are gone before any fork that follows.
        trees = list(map_ordered(lambda t: SurfaceTree(self.points[t]), missing))
        for t, tree in zip(missing, trees):
            self._trees.setdefault(t, tree)

    def tree(self, t: int) -> SurfaceTree:
        tree = self._trees.get(t)
        if tree is None:
            # Built at most once per frame even when threads ask together: a
            # duplicate build would only cost time, never change a result.
            tree = self._trees.setdefault(t, SurfaceTree(self.points[t]))
        return tree


def rodrigues(omega: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of rotation vectors ``omega`` [..., 3]
    (Rodrigues' formula; written out because SciPy's Rotation costs more to
    set up than the few small rotations of an ICP step)."""
    omega = np.asarray(omega, dtype=float)
    theta = np.linalg.norm(omega, axis=-1)
    small = theta < 1e-12
    k = omega / np.where(small, 1.0, theta)[..., None]
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    cross = np.zeros(k.shape[:-1] + (3, 3))
    cross[..., 0, 1], cross[..., 0, 2] = -kz, ky
    cross[..., 1, 0], cross[..., 1, 2] = kz, -kx
    cross[..., 2, 0], cross[..., 2, 1] = -ky, kx
    s, c = np.sin(theta)[..., None, None], np.cos(theta)[..., None, None]
    out = np.eye(3) + s * cross + (1.0 - c) * (cross @ cross)
    out[small] = np.eye(3)
    return out


def register_frame(
    templates: Templates,
    tree: SurfaceTree,
    rotations: np.ndarray,
    translations: np.ndarray,
    params: RegistrationParameters,
    anchors: tuple[np.ndarray, np.ndarray] | None = None,
    anchor_weight: float = 0.2,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine all bodies' poses in one frame by point-to-plane ICP.

    The planes are the template's own (its normals carried by the current pose),
    so frames need no normals of their own. Bodies are independent: they are
    solved together, in batches of similar size (`Templates.batches`).

    Parameters
    ----------
    templates : Templates
    tree : SurfaceTree
        Search tree of the frame's surface voxels.
    rotations, translations : ndarray [B, 3, 3], [B, 3]
        Starting poses.
    params : RegistrationParameters
    anchors : (ndarray [B, 3], ndarray [B, 3]), optional
        A reference-frame point of each body (its joint) and where it should land
        (the joint as the parent carries it).
    anchor_weight : float
        Weight of the anchor as a fraction of the body's kept surface points.

    Returns
    -------
    rotations, translations : ndarray
        Refined poses.
    residual : ndarray [B]
        RMS point-to-plane distance of the kept correspondences (voxels).
    """
    batches = templates.batches()
    if len(batches) == 1 and batches[0][1] is templates:
        return _register_padded(templates, tree, rotations, translations, params, anchors, anchor_weight)
    rot = rotations.copy()
    trans = translations.copy()
    residual = np.zeros(templates.n_bodies)
    for ids, sub in batches:
        sub_anchors = None if anchors is None else (anchors[0][ids], anchors[1][ids])
        rot[ids], trans[ids], residual[ids] = _register_padded(sub, tree, rotations[ids], translations[ids],
                                                               params, sub_anchors, anchor_weight)
    return rot, trans, residual


def _register_padded(templates: Templates, tree: SurfaceTree, rotations: np.ndarray, translations: np.ndarray,
                     params: RegistrationParameters, anchors, anchor_weight: float):
    """`register_frame` on one batch: every body padded to the largest's points."""
    n_b = templates.n_bodies
    rot = rotations.copy()
    trans = translations.copy()
    residual = np.zeros(n_b)
    target = tree.data
    if len(target) == 0 or len(templates.points) == 0:
        return rot, trans, residual
    p, pn, valid = templates.padded()
    counts = valid.sum(axis=1)
    present = counts > 0
    rows = np.arange(n_b)
    for _ in range(params.iterations):
        rt = rot.transpose(0, 2, 1)
        x = p @ rt + trans[:, None, :]  # [B, M, 3]
        n = pn @ rt
        found, idx = tree.query(x[valid])
        dist = np.full(valid.shape, np.inf)
        dist[valid] = found
        y = x.copy()
        y[valid] = target[idx]
        # Median per body (the upper middle element; padding sorts last).
        mid = counts // 2
        med = np.partition(dist, np.unique(mid), axis=1)[rows, mid]
        med[~present] = 0.0
        keep = dist <= np.maximum(params.trim_factor * med, params.min_trim_voxels)[:, None]
        w = keep.astype(float)
        wsum = w.sum(axis=1)
        centre = np.einsum("bm,bmi->bi", w, x) / np.maximum(wsum, 1e-9)[:, None]
        d = x - centre[:, None, :]
        a = np.empty(d.shape[:2] + (6,))  # [B, M, 6]: (d × n, n), the cross product written out
        a[..., 0] = d[..., 1] * n[..., 2] - d[..., 2] * n[..., 1]
        a[..., 1] = d[..., 2] * n[..., 0] - d[..., 0] * n[..., 2]
        a[..., 2] = d[..., 0] * n[..., 1] - d[..., 1] * n[..., 0]
        a[..., 3:] = n
        r = np.einsum("bmi,bmi->bm", n, y - x)
        aw = a * w[..., None]
        ata = aw.transpose(0, 2, 1) @ a
        atb = np.einsum("bmi,bm->bi", aw, r)
        if anchors is not None:
            _add_anchor(ata, atb, anchors, rot, trans, centre, anchor_weight * wsum)
        scale = np.trace(ata, axis1=1, axis2=2) / 6.0
        ata += (params.damping * np.maximum(scale, 1e-9))[:, None, None] * np.eye(6)
        good = present & (wsum >= 6)
        delta = np.zeros((n_b, 6))
        if good.any():
            delta[good] = np.linalg.solve(ata[good], atb[good][..., None])[..., 0]
        rw = rodrigues(delta[:, :3])
        rot = np.einsum("bij,bjk->bik", rw, rot)
        trans = np.einsum("bij,bj->bi", rw, trans - centre) + centre + delta[:, 3:]
        residual = np.sqrt(np.einsum("bm,bm->b", w, r**2) / np.maximum(wsum, 1e-9))
    return rot, trans, residual


def _add_anchor(ata: np.ndarray, atb: np.ndarray, anchors, rot: np.ndarray, trans: np.ndarray,
                centre: np.ndarray, weight: np.ndarray) -> None:
    """Add the point-to-point rows of each body's anchor to its 6×6 system (in place)."""
    points, targets = anchors
    x = np.einsum("bij,bj->bi", rot, points) + trans
    d = x - centre
    r = targets - x  # [B, 3]
    a = np.zeros(d.shape[:1] + (3, 6))  # one row per axis e: (d × e, e)
    a[:, 0, 1], a[:, 0, 2] = d[:, 2], -d[:, 1]
    a[:, 1, 0], a[:, 1, 2] = -d[:, 2], d[:, 0]
    a[:, 2, 0], a[:, 2, 1] = d[:, 1], -d[:, 0]
    a[:, :, 3:] = np.eye(3)
    ata += weight[:, None, None] * np.einsum("bei,bej->bij", a, a)
    atb += weight[:, None] * np.einsum("bei,be->bi", a, r)


def outlier_fraction(templates: Templates, tree: SurfaceTree, rot: np.ndarray, trans: np.ndarray,
                     tol: float) -> np.ndarray:
    """Fraction of each body's template points farther than ``tol`` from the frame's
    surface under the poses (a fit score that trimming cannot hide)."""
    p, _, valid = templates.padded()
    x = p @ rot.transpose(0, 2, 1) + trans[:, None, :]
    far = np.zeros(valid.shape)
    far[valid] = tree.query(x[valid])[0] > tol
    return far.sum(axis=1) / np.maximum(valid.sum(axis=1), 1)


def register_sequence(
    templates: Templates,
    surfaces: FrameSurfaces,
    initial: BodyMotion,
    params: RegistrationParameters,
    reference: int = 0,
    iterations: int | None = None,
    engine=None,
    show: bool = False,
) -> tuple[BodyMotion, np.ndarray]:
    """Refine every frame's poses (the reference frame stays the identity).

    Parameters
    ----------
    surfaces : FrameSurfaces
        Surface voxels of every frame.
    engine : Threads or DaskEngine, optional
        Where the frames are registered (default: `Threads`, which forks
        processes for them, on all cores).

    Returns
    -------
    motion : BodyMotion
    residuals : ndarray [T, B]
    """
    if iterations is not None:
        params = replace(params, iterations=iterations)
    rot = initial.rotations.copy()
    trans = initial.translations.copy()
    res = np.zeros(rot.shape[:2])
    frames = [t for t in range(len(surfaces)) if t != reference and len(surfaces.points[t])]

    engine = engine or Threads()
    surfaces.build_trees()
    done = engine.map(_register_one, frames, gil_bound=True, templates=templates, surfaces=surfaces,
                      rotations=rot, translations=trans, params=params)
    done = progress(done, "registration", show, len(frames))
    for t, (r, tr, rs) in zip(frames, done):
        rot[t], trans[t], res[t] = r, tr, rs
    if params.repair_factor > 0:
        _repair(templates, surfaces, rot, trans, res, frames, params, engine)
    return BodyMotion(rot, trans), res


@stage_task("registration")
def _register_one(t: int, templates: Templates, surfaces: FrameSurfaces, rotations: np.ndarray,
                  translations: np.ndarray, params: RegistrationParameters):
    """Task of the registration stage: frame ``t``'s poses from the starting ones."""
    return register_frame(templates, surfaces.tree(t), rotations[t], translations[t], params)


def _repair(templates: Templates, surfaces: FrameSurfaces, rot: np.ndarray, trans: np.ndarray,
            res: np.ndarray, frames: list[int], params: RegistrationParameters, engine=None) -> None:
    """Re-register, from the neighbouring frames' poses, the bodies whose fit in a
    frame is far worse than in most frames (in place).

    Each frame starts from its own ellipsoid pose, which is wrong where the
    ellipsoids were (two legs in contact, a limb against the torso); ICP then
    settles on a wrong pose with a residual well above the body's usual one.
    Sweeping forward and then backward, such a pose is replaced by the one
    registered from the previous (next) frame's pose, when that fits better, so
    a run of bad frames is bridged from either end.

    A sweep runs from frame to frame, but a frame depends on the one before
    only through the bodies bad in both (`_repair_groups`): the bad poses fall
    into independent chains, which run side by side in groups. The groups
    follow from the bad poses alone, so every engine and number of workers
    gives the same poses; and as a body's ICP does not depend on the bodies
    batched with it (but for the rounding of its sums), they are the one
    chain's (bit for bit on the built-in subjects and the recordings in
    ``../shared``, docs/results.md).
    """
    if len(frames) < 3:
        return
    typical = np.median(res[frames], axis=0)
    limit = params.repair_factor * np.maximum(typical, 1e-6)
    for sweep in (np.asarray(frames), np.asarray(frames[::-1])):
        bad = res[sweep] > limit
        groups = _repair_groups(bad, _REPAIR_GROUP_FRAMES)
        # The largest groups first: no worker is left with a long one at the end.
        groups.sort(key=lambda g: -np.count_nonzero(g[1]))
        # Where few bodies are bad the sweep costs less than starting workers.
        few = np.count_nonzero(bad) < _REPAIR_IN_PROCESS
        run = Threads(1) if few else (engine or Threads())
        done = run.map(_repair_group, groups, gil_bound=True, batch=1, sweep=sweep, templates=templates,
                       surfaces=surfaces, rotations=rot, translations=trans, residuals=res, bad=bad,
                       limit=limit, params=params)
        for (positions, mask), (r, tr, rs) in zip(groups, list(done)):
            rows, bodies = np.nonzero(mask)
            times = sweep[positions[rows]]
            rot[times, bodies], trans[times, bodies], res[times, bodies] = r, tr, rs


def _repair_groups(bad: np.ndarray, length: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """The bad poses of a sweep in independent groups of about ``length``
    frames each.

    ``bad`` [N, B] marks the bodies that are bad before the sweep, in sweep
    order; the sweep's first frame is never repaired. A bad pose is registered
    again from the same body's pose in the frame before, and only when one of
    the frame's bad bodies is good there; good poses never change. So frame i
    depends on frame i − 1 only through the bodies bad in both: body b's pose
    through b's, if b is bad in both, and all of frame i's bad poses through
    those of frame i − 1 when every body bad in i is bad in i − 1 too (then
    whether frame i is repaired depends on them). These links make the bad
    poses into chains (connected components). A chain belongs to the group in
    which it starts; the groups are cut, near every ``length`` frames, where
    the fewest poses of chains started before run on past the cut.

    Returns
    -------
    list of (positions, mask)
        Per group, the sweep positions [K] it repairs poses in, in order, and
        which poses [K, B].
    """
    n, n_b = bad.shape
    rows, cols = np.nonzero(bad)
    keep = rows >= 1
    rows, cols = rows[keep], cols[keep]
    if rows.size == 0:
        return []
    node = np.full(bad.shape, -1, np.int64)
    node[rows, cols] = np.arange(rows.size)
    both = bad[2:] & bad[1:-1]
    # Frames whose bad bodies were all bad in the frame before: their bad
    # poses hang together (and on the frame before's, through `both`), each
    # linked to the next in the frame (nodes are numbered in C order).
    tied = np.zeros(n, bool)
    tied[1:] = ~(bad[1:] & ~bad[:-1]).any(axis=1)
    next_in_tied = np.flatnonzero((rows[1:] == rows[:-1]) & tied[rows[1:]]) + 1
    heads = np.concatenate([node[2:][both], next_in_tied])
    tails = np.concatenate([node[1:-1][both], next_in_tied - 1])
    graph = coo_matrix((np.ones(heads.size), (heads, tails)), shape=(rows.size, rows.size))
    _, chain = connected_components(graph, directed=False)
    first = np.full(chain.max() + 1, n, np.int64)
    np.minimum.at(first, chain, rows)
    start = first[chain]  # where each pose's chain starts
    # carried[c]: poses at c or later of chains that start before c.
    carried = np.zeros(n + 2, np.int64)
    np.add.at(carried, start + 1, 1)
    np.add.at(carried, rows + 1, -1)
    carried = np.cumsum(carried)
    cuts = [1]
    for c in range(1 + length, n, length):
        window = np.arange(max(cuts[-1] + 1, c - length // 2), min(n, c + length // 2 + 1))
        if window.size:
            # Fewest carried poses first, then nearest to c.
            cuts.append(int(window[np.argmin(carried[window] * (length + 1) + np.abs(window - c))]))
    group = np.searchsorted(np.asarray(cuts), start, side="right") - 1
    out = []
    for g in np.unique(group):
        mine = group == g
        positions = np.unique(rows[mine])
        mask = np.zeros((positions.size, n_b), bool)
        mask[np.searchsorted(positions, rows[mine]), cols[mine]] = True
        out.append((positions, mask))
    return out


#: Frames of a sweep per group of its repairs.
_REPAIR_GROUP_FRAMES = 16
#: Bad (frame, body) pairs below which a sweep runs in this process.
_REPAIR_IN_PROCESS = 64


@stage_task("registration")
def _repair_group(group: tuple[np.ndarray, np.ndarray], sweep: np.ndarray, templates: Templates,
                  surfaces: FrameSurfaces, rotations: np.ndarray, translations: np.ndarray,
                  residuals: np.ndarray, bad: np.ndarray, limit: np.ndarray, params: RegistrationParameters):
    """One group of a `_repair` sweep (see `_repair_groups`): its poses, frame
    after frame in sweep order, each from the same body's in the frame before
    (``rotations``, ``translations`` and ``residuals`` [T, B] as the sweep
    found them, ``bad`` [N, B] in sweep order). Their new poses and residuals,
    in the C order of the group's mask."""
    positions, mask = group
    times = sweep[positions]
    rot, trans, res = rotations[times].copy(), translations[times].copy(), residuals[times].copy()
    for k, p in enumerate(positions):
        if k and positions[k - 1] == p - 1:  # the group's own poses, as repaired
            r0, t0, s0 = rot[k - 1], trans[k - 1], res[k - 1]
        else:  # none of the group's bodies is bad there: the poses of before the sweep
            q = sweep[p - 1]
            r0, t0, s0 = rotations[q], translations[q], residuals[q]
        # Repaired when a bad body of the frame is good in the one before: when
        # they were all bad there, they are all in this group.
        if np.all(s0[bad[p]] > limit[bad[p]]):
            continue
        ids = np.flatnonzero(mask[k])
        r, tr, rs = register_frame(templates.take(ids), surfaces.tree(times[k]), r0[ids], t0[ids], params)
        better = rs < res[k][ids]
        ids = ids[better]
        rot[k][ids], trans[k][ids], res[k][ids] = r[better], tr[better], rs[better]
    return rot[mask], trans[mask], res[mask]
