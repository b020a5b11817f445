"""Property-based tests (hypothesis) of steps 1-2 on random volumes.

Random unions of solid ellipsoids, in random poses, go through the split and
merge stages and the tracking; the invariants below must hold for every one:

* split: every voxel has exactly one shell; no more than 2^max_levels shells;
  one more level only splits shells further (the tree is nested);
* merge: the pieces of a partition stay a partition, never more shells;
* tracking: the count is kept, and a scene moved rigidly by a small step is
  followed: each shell's centre moves with the scene to within a voxel.
"""

from __future__ import annotations

import numpy as np
from analytic import axis_angle, random_rotation, voxel_points, voxelize_ellipsoids
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcubed.fitting import FitParameters, Thresholds, merge_stage, split_stage
from mcubed.matching import MatchParameters, track_frame

SHAPE = (48, 48, 48)
CENTRE = np.array([24.0, 24.0, 24.0])

blob = st.tuples(
    st.lists(st.floats(-8.0, 8.0), min_size=3, max_size=3),  # offset from the centre
    st.lists(st.floats(3.0, 10.0), min_size=3, max_size=3),  # radii
    st.integers(0, 2**32 - 1),  # rotation seed
)
scenes = st.lists(blob, min_size=1, max_size=4)
SETTINGS = settings(max_examples=25, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])


def _volume(blobs, rot=np.eye(3), shift=np.zeros(3)):
    ells = [(CENTRE + shift + rot @ np.array(off), rot @ random_rotation(np.random.default_rng(seed)), radii)
            for off, radii, seed in blobs]
    occ, _ = voxelize_ellipsoids(SHAPE, ells)
    return occ


@SETTINGS
@given(blobs=scenes, levels=st.integers(0, 6))
def test_split_is_a_partition_within_its_bounds(blobs, levels):
    occ = _volume(blobs)
    points, surface = voxel_points(occ)
    params = FitParameters(max_levels=levels)
    th = Thresholds.from_subject(points, surface, params)
    labels, ell = split_stage(points, surface, th.t_split, params)
    assert labels.shape == (len(points),) and labels.min() == 0
    assert len(ell) == labels.max() + 1 <= 2**levels
    counts = np.bincount(labels, minlength=len(ell))
    assert np.all(counts > 0) and counts.sum() == len(points)
    if levels == 0:
        assert len(ell) == 1
    else:
        # One more level may only split further (each new shell inside an old one).
        coarser, _ = split_stage(points, surface, th.t_split, FitParameters(max_levels=levels - 1))
        assert coarser.max() <= labels.max()
        for piece in np.unique(labels):
            assert np.unique(coarser[labels == piece]).size == 1


@SETTINGS
@given(blobs=scenes)
def test_merge_keeps_a_partition_and_never_adds_shells(blobs):
    occ = _volume(blobs)
    points, surface = voxel_points(occ)
    params = FitParameters()
    th = Thresholds.from_subject(points, surface, params)
    labels, ell = split_stage(points, surface, th.t_split, params)
    merged, mell = merge_stage(points, surface, labels, th.t_merge, params)
    assert len(mell) <= len(ell)
    assert np.array_equal(np.unique(merged), np.arange(len(mell)))
    # Merging only joins whole pieces: each split piece lies in one merged shell.
    for piece in np.unique(labels):
        assert np.unique(merged[labels == piece]).size == 1


@SETTINGS
@given(blobs=scenes, step=st.lists(st.floats(-1.5, 1.5), min_size=3, max_size=3),
       turn=st.floats(-4.0, 4.0))
def test_tracking_follows_a_small_rigid_motion(blobs, step, turn):
    occ0 = _volume(blobs)
    rot = axis_angle([0.2, 0.4, 1.0], turn)
    occ1 = _volume(blobs, rot, np.array(step))
    p0, s0 = voxel_points(occ0)
    p1, s1 = voxel_points(occ1)
    params = FitParameters()
    th = Thresholds.from_subject(p0, s0, params)
    lab0, ell0 = split_stage(p0, s0, th.t_split, params)
    lab1, ell1 = track_frame(p1, s1, ell0, params, MatchParameters())
    assert len(ell1) == len(ell0) and lab1.shape == (len(p1),)
    # Shells big enough to be tracked reliably follow the scene's motion. Shells
    # of a few dozen voxels inside a uniform solid can slide a little along each
    # other (16 shells in a 3×9×10 ellipsoid moved by (1, 1, 0): one by 1.6
    # voxels), so the bound is on the mean, with a looser one on the worst.
    big = ell0.counts >= 60
    expected = (ell0.centers - CENTRE) @ rot.T + CENTRE + np.array(step)
    err = np.linalg.norm(ell1.centers - expected, axis=1)
    if big.any():
        assert err[big].mean() < 1.0 and err[big].max() < 2.0, (err[big], ell0.counts[big])


@given(shape=st.tuples(st.integers(1, 9), st.integers(1, 9), st.integers(1, 9)),
       density=st.floats(0.0, 1.0), seed=st.integers(0, 2**16))
def test_occupied_and_surface_voxels(shape, density, seed):
    from scipy import ndimage

    from mcubed.surface import frame_voxels, occupied_voxels

    vol = np.random.default_rng(seed).random(shape) < density
    fv = frame_voxels(vol)
    assert np.array_equal(fv.occupied, np.argwhere(vol))  # flatnonzero order
    assert np.array_equal(occupied_voxels(vol), np.argwhere(vol))
    if not vol.any():
        return
    interior = ndimage.binary_erosion(np.pad(vol, 1))[1:-1, 1:-1, 1:-1]
    ijk = fv.occupied.astype(int)
    assert np.array_equal(fv.surface, ~interior[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
