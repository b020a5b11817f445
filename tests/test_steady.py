"""Choices over a sequence that stay steady from frame to frame."""

from __future__ import annotations

import numpy as np

from mcubed.steady import steady_path


def test_a_steady_path_measures_angles_the_short_way_round_and_keeps_to_its_limit():
    # Choice 0 fits best and sits at 5°, 355°, 5°: 10° steps round the circle.
    # Choice 1 fits a little worse and stays at 5°.
    cost = np.zeros((3, 2, 1))
    cost[:, 1, 0] = 0.01
    offset = np.full((3, 2, 1), np.radians(5.0))
    offset[1, 0, 0] = np.radians(355.0)
    assert list(steady_path(cost, offset, 0.01, period=2 * np.pi)[:, 0]) == [0, 0, 0]
    # Measured straight, those steps are 350° each, and worth avoiding.
    assert list(steady_path(cost, offset, 0.01)[:, 0]) == [0, 1, 0]
    # Changes beyond the limit into a frame are ruled out.
    limit = np.full((3, 1), np.radians(5.0))
    assert list(steady_path(cost, offset, 0.01, period=2 * np.pi, limit=limit)[:, 0]) == [0, 1, 0]
