"""A body for every occupied voxel of every frame.

Reference labels
    In the reference frame every occupied voxel first takes the body of its
    nearest tracked sample (whose body comes from identification). Where that
    is wrong, the body's motion says so: a voxel of body b, carried to frame t by
    b's pose, lands inside the subject in every frame, while carried by a
    neighbour's pose it leaves the subject whenever the joint between them bends.
    Each reference voxel therefore takes, among the bodies near it, the one whose
    motion keeps it inside the subject most often over a set of frames (its
    first label when no neighbour does better).

Frame labels
    A voxel of frame t belongs to body b when b's inverse pose carries it onto a
    reference voxel of b. Where several bodies claim a voxel (they overlap in
    frame t, e.g. behind a bent knee), the one it lies deepest in wins; a voxel no
    body claims (the subject's shape changed, or a phantom volume) goes to the
    body whose reference voxels its inverse pose brings it nearest to. Both are
    one rule: the largest signed depth, looked up in a distance field per body.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from .bodies import BodyMotion
from .parallel import map_ordered


@dataclass
class BodyField:
    """Signed depth of one body's reference voxels on its bounding box.

    ``values`` is the distance (voxels) to the nearest voxel outside the body
    for voxels of the body, and minus the distance to the nearest voxel of the
    body for the others, on the body's bounding box grown by a margin.
    """

    lo: np.ndarray
    values: np.ndarray


@dataclass
class ReferenceLabels:
    """Body labels of the reference frame, as a signed depth field per body.

    Attributes
    ----------
    fields : list of BodyField
    n_bodies : int
    """

    fields: list[BodyField]
    n_bodies: int

    @classmethod
    def from_points(cls, occupied: np.ndarray, labels: np.ndarray, n_bodies: int,
                    margin: int = 6) -> "ReferenceLabels":
        """Fields of the bodies whose reference voxels ``occupied`` carry ``labels``."""
        occupied = np.asarray(occupied, dtype=np.int64)

        def field_of(b: int) -> BodyField:
            pts = occupied[labels == b]
            if len(pts) == 0:
                return BodyField(np.zeros(3, np.int64), np.full((1, 1, 1), -np.inf, np.float32))
            lo = pts.min(axis=0) - margin
            shape = tuple(pts.max(axis=0) - lo + margin + 1)
            mask = np.zeros(shape, bool)
            rel = pts - lo
            mask[rel[:, 0], rel[:, 1], rel[:, 2]] = True
            inside = ndimage.distance_transform_edt(mask)
            outside = ndimage.distance_transform_edt(~mask)
            return BodyField(lo, np.where(mask, inside, -outside).astype(np.float32))

        # One distance transform pair per body, on threads (outside the GIL).
        return cls(fields=list(map_ordered(field_of, range(n_bodies))), n_bodies=n_bodies)

    def depth(self, b: int, points: np.ndarray) -> np.ndarray:
        """Signed depth of (fractional) voxel positions in body ``b``'s reference
        voxels; ``-inf`` outside its field."""
        f = self.fields[b]
        return lookup(f.values, f.lo, points, -np.inf)


def lookup(values: np.ndarray, lo: np.ndarray, points: np.ndarray, fill) -> np.ndarray:
    """Values of a 3D array whose voxel (0, 0, 0) sits at ``lo``, at the voxels
    nearest to ``points`` [N, 3]; ``fill`` outside the array."""
    idx = np.rint(points).astype(np.int64) - lo
    # Column by column: reductions along a length-3 axis are slow in NumPy.
    flat = np.zeros(len(points), dtype=np.int64)
    inside = np.ones(len(points), dtype=bool)
    for axis, size in enumerate(values.shape):
        i = idx[:, axis]
        inside &= (i >= 0) & (i < size)
        flat = flat * size + i
    out = np.full(len(points), fill, dtype=values.dtype)
    out[inside] = values.ravel()[flat[inside]]
    return out


def nearest_labels(points: np.ndarray, sample_points: np.ndarray, sample_labels: np.ndarray) -> np.ndarray:
    """Label of the nearest labelled sample for each point."""
    keep = sample_labels >= 0
    tree = cKDTree(sample_points[keep])
    _, nearest = tree.query(points, k=1)
    return sample_labels[keep][nearest]


def refine_reference_labels(
    occupied: np.ndarray,
    labels: np.ndarray,
    motion: BodyMotion,
    frames: dict[int, tuple[np.ndarray, np.ndarray]],
    n_bodies: int,
    reach: float = 6.0,
    margin: float = 0.05,
    joint_planes: list[tuple[int, int, np.ndarray, np.ndarray]] | None = None,
) -> np.ndarray:
    """Relabel reference voxels by which nearby body's motion keeps them inside.

    Parameters
    ----------
    occupied : ndarray [M, 3] int
        Occupied voxels of the reference frame.
    labels : ndarray [M] int
        Their first labels.
    motion : BodyMotion
    frames : dict of int to (lo, crop)
        Occupancy crops of the frames to test against.
    n_bodies : int
    reach : float
        Bodies within this many voxels of a voxel are its candidates.
    margin : float
        Bodies whose scores (fraction of frames in which they keep the voxel
        inside) are within this of the best are tied.
    joint_planes : list of (parent, child, joint, normal), optional
        Once the skeleton is known: a voxel tied between a parent and its child
        goes to the child when it lies beyond the plane through their joint
        orthogonal to ``normal`` (the direction from the joint into the child),
        to the parent otherwise. Near a joint both motions keep a voxel inside,
        and the joint is where one body ends and the other begins.

    Returns
    -------
    ndarray [M] int
    """
    occupied = np.asarray(occupied, dtype=np.int64)
    x = occupied.astype(float)
    score = np.full((len(x), n_bodies), -np.inf)
    pad = int(np.ceil(reach)) + 1

    def body_score(b: int) -> tuple[np.ndarray, np.ndarray]:
        mine = occupied[labels == b]
        if len(mine) == 0:
            return np.zeros(0, np.intp), np.zeros(0)
        # Candidates: voxels within ``reach`` of the body's own.
        corner = mine.min(axis=0) - pad
        mask = np.zeros(tuple(mine.max(axis=0) - corner + pad + 1), bool)
        mask[tuple((mine - corner).T)] = True
        near = ndimage.distance_transform_edt(~mask) <= reach
        cand = np.flatnonzero(lookup(near, corner, x, False))
        pts = x[cand]
        inside = np.zeros(len(pts))
        for t, (lo, crop) in frames.items():
            moved = pts @ motion.rotations[t, b].T + motion.translations[t, b]
            inside += lookup(crop, lo, moved, False)
        return cand, inside / max(len(frames), 1)

    # Bodies are independent: threads (the distance transforms and the large
    # lookups run outside the GIL).
    for b, (cand, col) in enumerate(map_ordered(body_score, range(n_bodies))):
        score[cand, b] = col
    # Voxels one body explains best are that body's core; a voxel several bodies
    # explain equally well (near a joint, where all their motions keep it inside)
    # goes to the nearest core among them, so the boundary falls between the
    # parts the motion can tell apart instead of wherever the first labels put it.
    best_score = score.max(axis=1)
    tied = score >= (best_score - margin)[:, None]
    n_tied = tied.sum(axis=1)
    out = np.argmax(score, axis=1)
    core = n_tied == 1
    ambiguous = np.flatnonzero(~core)
    if joint_planes and ambiguous.size:
        settled = np.zeros(ambiguous.size, bool)
        for parent, child, joint, normal in joint_planes:
            rows = np.flatnonzero(~settled & tied[ambiguous, parent] & tied[ambiguous, child]
                                  & (n_tied[ambiguous] == 2))
            if rows.size == 0:
                continue
            beyond = (x[ambiguous[rows]] - joint) @ normal > 0
            out[ambiguous[rows]] = np.where(beyond, child, parent)
            settled[rows] = True
        ambiguous = ambiguous[~settled]
    if ambiguous.size:
        dist = np.full((ambiguous.size, n_bodies), np.inf)
        for b in range(n_bodies):
            rows = np.flatnonzero(tied[ambiguous, b])
            mine = core & (out == b)
            if rows.size == 0 or not mine.any():
                continue
            dist[rows, b], _ = cKDTree(x[mine]).query(x[ambiguous[rows]], k=1)
        nearest = np.argmin(dist, axis=1)
        found = np.isfinite(dist[np.arange(ambiguous.size), nearest])
        keep_own = tied[ambiguous, labels[ambiguous]]
        out[ambiguous] = np.where(found, nearest, np.where(keep_own, labels[ambiguous], out[ambiguous]))
    return out.astype(labels.dtype)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def explained(points: np.ndarray, ref: ReferenceLabels, rotations: np.ndarray, translations: np.ndarray,
              bodies, radius: float) -> np.ndarray:
    """Which of a frame's points lie within ``radius`` voxels of the reference
    voxels of any of ``bodies``, carried by their poses.

    Parameters
    ----------
    points : ndarray [N, 3]
        Voxel positions in the frame.
    ref : ReferenceLabels
    rotations, translations : ndarray [B, 3, 3], [B, 3]
        The frame's poses of every body.
    bodies : iterable of int
    radius : float

    Returns
    -------
    ndarray [N] bool
    """
    return claims(points, ref, rotations, translations, list(bodies), radius).any(axis=0)


def claims(points: np.ndarray, ref: ReferenceLabels, rotations: np.ndarray, translations: np.ndarray,
           bodies, radius: float) -> np.ndarray:
    """`explained` body by body: row k says which points body ``bodies[k]``
    explains (ndarray [len(bodies), N] bool)."""
    x = np.asarray(points, dtype=float)
    cols = np.ascontiguousarray(x.T)
    out = np.zeros((len(bodies), len(x)), dtype=bool)
    for k, b in enumerate(bodies):
        r, tr = rotations[b], translations[b]
        sel = _in_field_box(cols, ref.fields[b], r, tr)
        out[k, sel] = ref.depth(b, (x[sel] - tr) @ r) >= -radius  # R^T (x - t)
    return out


def _in_field_box(cols: np.ndarray, f: BodyField, r: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """Indices of the points (``cols`` [3, N]) inside the box around body field
    ``f`` carried by the pose (r, tr): the only ones its field can score. The
    box is grown by a voxel, more than the half voxel by which a point rounds
    onto the field."""
    corners = f.lo + _CORNERS * (np.array(f.values.shape) - 1)
    moved = corners @ r.T + tr
    lo, hi = moved.min(axis=0) - 1, moved.max(axis=0) + 1
    in_box = (cols[0] >= lo[0]) & (cols[0] <= hi[0])
    for axis in (1, 2):
        in_box &= (cols[axis] >= lo[axis]) & (cols[axis] <= hi[axis])
    return np.flatnonzero(in_box)


def label_frame(occupied: np.ndarray, ref: ReferenceLabels, motion: BodyMotion, t: int) -> np.ndarray:
    """Body of every occupied voxel of frame ``t``: the body whose inverse pose
    carries it deepest into (or nearest to) that body's reference voxels.

    Parameters
    ----------
    occupied : ndarray [M, 3]
        The frame's occupied voxels.
    ref : ReferenceLabels
    motion : BodyMotion
    t : int

    Returns
    -------
    ndarray [M] int16
    """
    x = np.asarray(occupied, dtype=float)
    cols = np.ascontiguousarray(x.T)
    best = np.zeros(len(x), dtype=np.int16)
    score = np.full(len(x), -np.inf, dtype=np.float32)
    for b, f in enumerate(ref.fields):
        r, tr = motion.rotations[t, b], motion.translations[t, b]
        # Only voxels inside the body's field, carried to frame t, can score.
        sel = _in_field_box(cols, f, r, tr)
        if sel.size == 0:
            continue
        d = ref.depth(b, (x[sel] - tr) @ r)  # R^T (x - t)
        better = d > score[sel]
        best[sel[better]] = b
        score[sel[better]] = d[better]
    return best
