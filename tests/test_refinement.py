"""Search for missed bodies and the joining of bodies that move as one."""

from __future__ import annotations

import numpy as np

from mcubed.refinement import _join_contact
from mcubed.skeleton import contact_counts


def test_joined_contact_counts_equal_counting_again():
    """Updating the touching-pair counts as bodies join gives what counting the
    relabelled voxels again gives."""
    rng = np.random.default_rng(1)
    points = np.argwhere(rng.random((16, 16, 16)) < 0.5)
    labels = rng.integers(0, 6, len(points))
    contact = contact_counts(points, labels, 6)
    for gone, into in [(2, 4), (0, 4), (5, 1), (4, 1)]:
        _join_contact(contact, gone, into)
        labels = np.where(labels == gone, into, labels)
        assert np.array_equal(contact, contact_counts(points, labels, 6))
    assert contact.sum() == 2 * contact[1, 3]  # two bodies left: only their pairs
