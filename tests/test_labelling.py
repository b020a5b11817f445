"""Reference labels carried by body poses (`mcubed.labelling`)."""

from __future__ import annotations

import numpy as np

from mcubed.labelling import ReferenceLabels, claims, explained


def _two_blocks() -> tuple[np.ndarray, np.ndarray]:
    """Voxels of two 5³ blocks side by side along x, labelled 0 and 1."""
    grid = np.indices((10, 5, 5)).reshape(3, -1).T
    return grid, (grid[:, 0] >= 5).astype(int)


def test_depth_is_signed_distance_to_a_body_s_reference_voxels():
    occupied, labels = _two_blocks()
    ref = ReferenceLabels.from_points(occupied, labels, 2)
    depth = ref.depth(0, np.array([[2.0, 2.0, 2.0], [4.0, 2.0, 2.0], [6.0, 2.0, 2.0], [40.0, 2.0, 2.0]]))
    assert depth[0] == 3.0  # the centre voxel, three voxels from the outside
    assert depth[1] == 1.0  # a face voxel
    assert depth[2] == -2.0  # two voxels beyond the face
    assert depth[3] == -np.inf  # beyond the field


def test_explained_points_follow_the_bodies_poses():
    occupied, labels = _two_blocks()
    ref = ReferenceLabels.from_points(occupied, labels, 2)
    rotations = np.tile(np.eye(3), (2, 1, 1))
    translations = np.array([[0.0, 0.0, 0.0], [0.0, 20.0, 0.0]])  # body 1 moved 20 voxels along y
    points = np.array([[2.0, 2.0, 2.0], [5.0, 2.0, 2.0], [7.0, 22.0, 2.0], [7.0, 2.0, 2.0], [2.0, 2.0, 5.0]])
    assert list(explained(points, ref, rotations, translations, [0], 1.0)) == [True, True, False, False, True]
    assert list(explained(points, ref, rotations, translations, [1], 1.0)) == [False, False, True, False, False]
    # A radius of 0 keeps only the reference voxels themselves.
    assert list(explained(points, ref, rotations, translations, [0, 1], 0.0)) == [True, False, True, False, False]
    # A quarter turn about z through the origin carries body 0's voxel (2, 2, 2) to (-2, 2, 2).
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    turned = np.stack([quarter, np.eye(3)])
    assert list(explained(np.array([[-2.0, 2.0, 2.0], [2.0, 2.0, 2.0]]), ref, turned, translations, [0], 0.0)) == [
        True, False]


def test_explained_looks_up_only_the_points_near_a_body_with_the_same_answers():
    # Points on and around the turned fields, against every point looked up.
    occupied, labels = _two_blocks()
    ref = ReferenceLabels.from_points(occupied, labels, 2)
    rng = np.random.default_rng(3)
    for _ in range(20):
        axis = rng.normal(size=3)
        angle = rng.uniform(0, np.pi)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]]) / np.linalg.norm(axis)
        r = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
        rotations = np.stack([r, r.T])
        translations = rng.uniform(-5, 5, size=(2, 3))
        points = rng.uniform(-25, 30, size=(4000, 3))
        for b in (0, 1):
            every = ref.depth(b, (points - translations[b]) @ rotations[b]) >= -2.0
            assert every.any()
            assert np.array_equal(explained(points, ref, rotations, translations, [b], 2.0), every)
        # Body by body, the same answers in the order asked.
        rows = claims(points, ref, rotations, translations, [1, 0], 2.0)
        assert rows.shape == (2, len(points))
        assert np.array_equal(rows[0], explained(points, ref, rotations, translations, [1], 2.0))
        assert np.array_equal(rows[1], explained(points, ref, rotations, translations, [0], 2.0))
