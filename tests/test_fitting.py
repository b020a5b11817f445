"""Step 1: split stage, merge stage, adjacency and relative thresholds (mcubed.fitting)."""

from __future__ import annotations

import numpy as np
import pytest
from analytic import purity, random_rotation, voxel_points, voxelize_ellipsoids

from mcubed.fitting import (
    FitParameters,
    Thresholds,
    adjacency,
    fit_pieces,
    merge_stage,
    split_stage,
)

I3 = np.eye(3)


@pytest.fixture(scope="module")
def dumbbell():
    """Two solid spheres (radius 9) joined by a thin bar: labels 0, 1 (spheres), 2 (bar)."""
    occ, lab = voxelize_ellipsoids((70, 40, 40), [
        ((15, 20, 20), I3, (9, 9, 9)),
        ((50, 20, 20), I3, (9, 9, 9)),
        ((32.5, 20, 20), I3, (10, 2.5, 2.5)),
    ])
    return voxel_points(occ, lab)


@pytest.fixture(scope="module")
def one_ellipsoid():
    rot = random_rotation(np.random.default_rng(0))
    occ, _ = voxelize_ellipsoids((60, 60, 60), [((30, 30, 30), rot, (25, 12, 8))])
    return voxel_points(occ)


def _leaf_sides(labels, truth, a=0, b=1):
    """For each leaf, the share of its voxels that belong to blob a among those of a or b."""
    shares = []
    for leaf in np.unique(labels):
        t = truth[labels == leaf]
        n = np.count_nonzero((t == a) | (t == b))
        if n:
            shares.append(np.count_nonzero(t == a) / n)
    return np.array(shares)


def test_split_separates_the_two_ends_of_a_dumbbell(dumbbell):
    pts, surf, truth = dumbbell
    labels, ell = split_stage(pts, surf, 0.9, FitParameters())
    assert len(ell) > 2
    assert np.all(ell.errors[ell.counts >= 2 * FitParameters().min_points] <= 0.9)
    # No leaf straddles the two spheres.
    shares = _leaf_sides(labels, truth)
    assert np.all((shares < 0.02) | (shares > 0.98))
    assert purity(labels, truth) > 0.97


def test_split_separates_two_separate_blobs():
    occ, lab = voxelize_ellipsoids((60, 30, 30), [((12, 15, 15), I3, (8, 6, 6)),
                                                  ((45, 15, 15), I3, (8, 8, 5))])
    pts, surf, truth = voxel_points(occ, lab)
    labels, ell = split_stage(pts, surf, 0.9, FitParameters())
    assert len(ell) >= 2
    assert purity(labels, truth) == 1.0


def test_split_respects_max_levels(dumbbell):
    pts, surf, _ = dumbbell
    for levels in range(5):
        labels, ell = split_stage(pts, surf, 0.0, FitParameters(max_levels=levels))
        assert len(ell) == 2**levels  # t_split 0: every shell splits until the level limit
        assert np.array_equal(np.unique(labels), np.arange(len(ell)))


def test_split_respects_thresholds(dumbbell, one_ellipsoid):
    pts, surf, _ = dumbbell
    counts = [len(split_stage(pts, surf, t, FitParameters())[1]) for t in (5.0, 2.0, 1.2, 0.9)]
    assert counts[0] == 1  # the whole fits well enough
    assert counts == sorted(counts)  # a lower threshold never gives fewer shells
    assert counts[-1] > counts[1]
    # A shell with fewer than 2 × min_points voxels is never split.
    _, ell = split_stage(pts, surf, 0.0, FitParameters(min_points=len(pts)))
    assert len(ell) == 1
    # An ellipsoid whose fitting error is below the threshold stays whole.
    e_pts, e_surf = one_ellipsoid
    whole = fit_pieces(e_pts, e_surf, np.zeros(len(e_pts), int), 1, FitParameters())
    labels, ell = split_stage(e_pts, e_surf, whole.errors[0] * 1.1, FitParameters())
    assert len(ell) == 1 and np.all(labels == 0)


def test_split_cuts_orthogonal_to_the_main_axis(one_ellipsoid):
    pts, surf = one_ellipsoid
    labels, ell = split_stage(pts, surf, 0.0, FitParameters(max_levels=1))
    whole = fit_pieces(pts, surf, np.zeros(len(pts), int), 1, FitParameters())
    axis = whole.axes[0][:, 0]
    side = (pts - whole.centers[0]) @ axis > 0
    assert np.array_equal(labels == labels[np.flatnonzero(side)[0]], side)
    # Both halves' centres lie on the main axis, ~3/8 of the radius out.
    for c in ell.centers:
        off = c - whole.centers[0]
        along = off @ axis
        assert abs(abs(along) - 3 / 8 * 25) < 0.5
        assert np.linalg.norm(off - along * axis) < 0.3


def test_initial_labels_are_split_independently(dumbbell):
    pts, surf, truth = dumbbell
    start = np.where(truth == 1, 1, 0)
    labels, _ = split_stage(pts, surf, 0.0, FitParameters(max_levels=1), labels=start)
    for leaf in np.unique(labels):
        assert len(np.unique(start[labels == leaf])) == 1


@pytest.mark.parametrize("levels", [1, 2, 3])
def test_merge_reassembles_the_pieces_of_one_ellipsoid(one_ellipsoid, levels):
    pts, surf = one_ellipsoid
    pieces, ell = split_stage(pts, surf, 0.0, FitParameters(max_levels=levels))
    assert len(ell) == 2**levels
    # Every union of neighbouring pieces on the way back fits within ~1 voxel.
    labels, merged = merge_stage(pts, surf, pieces, 1.2, FitParameters())
    assert len(merged) == 1 and np.all(labels == 0)
    # A threshold below the pieces' own error merges nothing.
    labels, merged = merge_stage(pts, surf, pieces, 0.3, FitParameters())
    assert len(merged) == len(ell)


def test_merge_keeps_distinct_blobs_apart(dumbbell):
    pts, surf, truth = dumbbell
    pieces, _ = split_stage(pts, surf, 0.9, FitParameters())
    labels, merged = merge_stage(pts, surf, pieces, 1.2, FitParameters())
    assert len(merged) < len(np.unique(pieces))  # the spheres' own pieces merge ...
    assert len(merged) >= 3  # ... but not across the bar
    shares = _leaf_sides(labels, truth)
    assert np.all((shares < 0.02) | (shares > 0.98))
    assert np.all(merged.errors[merged.counts >= 50] < 1.2)
    # Each sphere ends up (almost) whole in one merged shell.
    for blob in (0, 1):
        biggest = np.bincount(labels[truth == blob]).max()
        assert biggest > 0.95 * np.count_nonzero(truth == blob)


def test_merge_keeps_two_touching_spheres_apart():
    occ, lab = voxelize_ellipsoids((50, 30, 30), [((14, 15, 15), I3, (10, 10, 10)),
                                                  ((32, 15, 15), I3, (10, 10, 10))])
    pts, surf, truth = voxel_points(occ, lab)
    pieces, _ = split_stage(pts, surf, 0.0, FitParameters(max_levels=3))
    labels, merged = merge_stage(pts, surf, pieces, 1.2, FitParameters())
    assert len(merged) >= 2
    assert purity(labels, truth) > 0.97


def test_merge_output_is_numbered_by_first_voxel(dumbbell):
    pts, surf, _ = dumbbell
    pieces, _ = split_stage(pts, surf, 0.9, FitParameters())
    labels, merged = merge_stage(pts, surf, pieces, 1.2, FitParameters())
    firsts = [np.flatnonzero(labels == k)[0] for k in range(len(merged))]
    assert firsts == sorted(firsts)


def test_adjacency_26_connectivity():
    cube = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 3)
    face = np.concatenate([cube, cube + [3, 0, 0]])
    assert adjacency(face, np.repeat([0, 1], 27)) == {(0, 1)}
    corner = np.concatenate([cube, cube + [3, 3, 3]])  # touching at one corner only
    assert adjacency(corner, np.repeat([0, 1], 27)) == {(0, 1)}
    gap = np.concatenate([cube, cube + [4, 0, 0]])  # one empty voxel between them
    assert adjacency(gap, np.repeat([0, 1], 27)) == set()
    row = np.concatenate([cube, cube + [3, 0, 0], cube + [6, 0, 0]])
    assert adjacency(row, np.repeat([2, 0, 1], 27)) == {(0, 2), (0, 1)}
    assert adjacency(np.zeros((0, 3)), np.zeros(0, int)) == set()


def test_thresholds_are_relative_to_the_subject():
    params = FitParameters(split_fraction=0.1, merge_fraction=0.05, min_error_voxels=0.6)
    sizes = {}
    for scale in (1, 2):
        occ, _ = voxelize_ellipsoids((50 * scale,) * 3, [((25 * scale,) * 3, I3, (20 * scale, 8, 8))])
        pts, surf = voxel_points(occ)
        th = Thresholds.from_subject(pts, surf, params)
        sizes[scale] = th
        assert th.t_split == pytest.approx(0.1 * 20 * scale, rel=0.03)
        assert th.t_merge == pytest.approx(0.05 * 20 * scale, rel=0.03)
    # Bounded below by min_error_voxels (the voxelisation noise).
    occ, _ = voxelize_ellipsoids((12, 12, 12), [((6, 6, 6), I3, (4, 3, 3))])
    pts, surf = voxel_points(occ)
    th = Thresholds.from_subject(pts, surf, params)
    assert th.t_split == pytest.approx(0.6) and th.t_merge == pytest.approx(0.6)
