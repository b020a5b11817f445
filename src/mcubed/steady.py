"""Choices over a sequence that stay steady from frame to frame.

Where a body's voxels hardly tell two poses apart (a limb slid along itself, a
round limb turned about its own bone), choosing the best-fitting one frame by
frame makes it jump between them with the noise. `steady_path` chooses over the
whole sequence instead: the fit of each frame's choice plus a cost for every
change between consecutive frames, minimised by dynamic programming (a Viterbi
pass over the frames), so a jump is only made where the fit pays for it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["steady_path"]


def steady_path(cost: np.ndarray, offset: np.ndarray, weight: float, period: float | None = None,
                limit: np.ndarray | None = None) -> np.ndarray:
    """Per body, the choice per frame that minimises fit plus change.

    Parameters
    ----------
    cost : ndarray [T, C, n]
        Fit of choice c of body i in frame t (lower is better; ``inf`` rules a
        choice out).
    offset : ndarray [T, C, n]
        Where each choice is, on the scale the change is measured in (a slide
        in spreads, a turn in radians).
    weight : float
        Cost of a unit change of ``offset`` from one frame to the next.
    period : float, optional
        Offsets that differ by this much are the same (``2π`` for angles): the
        change is measured the short way round.

    Returns
    -------
    ndarray [T, n] int
        The chosen choice of every body in every frame; the lowest choice on a tie.
    """
    frames, choices, n = cost.shape
    total = cost[0].copy()
    back = np.zeros((frames, choices, n), dtype=np.intp)
    for t in range(1, frames):
        change = np.abs(offset[t][:, None] - offset[t - 1][None])  # [new, old, n]
        if period is not None:
            change = np.mod(change, period)
            change = np.minimum(change, period - change)
        step = total[None] + weight * change
        if limit is not None:
            step = np.where(change <= limit[t][None, None], step, np.inf)
        back[t] = np.argmin(step, axis=1)
        total = cost[t] + np.min(step, axis=1)
    path = np.empty((frames, n), dtype=np.intp)
    path[-1] = np.argmin(total, axis=0)
    for t in range(frames - 1, 0, -1):
        path[t - 1] = back[t, path[t], np.arange(n)]
    return path
