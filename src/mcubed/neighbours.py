"""Nearest surface voxel of many query points: the correspondences of registration.

Registration, the search for missed bodies, the merge tests and the tracking of
fast bodies all ask one question many times over: for each of a few thousand
points, which of a frame's surface voxels is nearest, and how far is it. A
k-d tree per frame answers it; `pykdtree`'s builds in 0.4 and answers these
queries in about half the time of SciPy's `cKDTree` (both exact;
`benchmarks/bench_neighbours.py` on the built-in quadruped's first
registration: 0.21 against 0.56 ms per frame of builds, 3.71 against 7.88 of
queries), and it releases the GIL while it searches, so frames are registered
in parallel on threads.

pykdtree parallelises its queries with OpenMP. mcubed's parallelism is one task
per frame on its own workers (`mcubed.parallel`), so every thread that builds
or queries a tree holds itself to one OpenMP thread first: no thread starts a
team of its own (two workers with two OpenMP threads each would
oversubscribe two cores), and, what matters more, GNU OpenMP's idle team threads
do not survive a fork: a worker process forked after a team was started
deadlocks in its first query. A query's answers do not depend on the threads.
"""

from __future__ import annotations

import threading

import numpy as np
from pykdtree.kdtree import KDTree
from threadpoolctl import ThreadpoolController

__all__ = ["SurfaceTree"]

_runtimes: list | None = None
_runtimes_lock = threading.Lock()


def _openmp_runtimes() -> list:
    """The OpenMP runtimes loaded in this process (pykdtree's among them)."""
    global _runtimes
    if _runtimes is None:
        with _runtimes_lock:
            if _runtimes is None:
                # After pykdtree is imported, so that its OpenMP runtime is seen.
                _runtimes = ThreadpoolController().select(user_api="openmp").lib_controllers
    return _runtimes


def _one_openmp_thread() -> None:
    """Hold the calling thread to one OpenMP thread.

    Checked before every build and query, not once per thread: OpenMP's thread
    count is a per-thread setting, and leaving any `threadpoolctl` context
    (``with threadpool_limits(...)``, in mcubed or in the caller's code) sets
    every runtime it saw back to what it was on entry, ours included. The
    check is two calls into the runtime, about a microsecond.
    """
    for runtime in _openmp_runtimes():
        if runtime.get_num_threads() != 1:
            runtime.set_num_threads(1)


class SurfaceTree:
    """A k-d tree on one frame's surface voxels.

    Parameters
    ----------
    points : ndarray [N, 3]
        Surface voxel coordinates (any real dtype; kept as float64).

    Attributes
    ----------
    data : ndarray [N, 3] float64
        The points, in the order the query's indices refer to.
    """

    def __init__(self, points: np.ndarray):
        self.data = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        _one_openmp_thread()  # (see `_one_openmp_thread`)
        # Leaves of 16 points queried fastest here (8: the same, 32: a fifth slower).
        self._tree = KDTree(self.data, leafsize=16) if len(self.data) else None

    def __len__(self) -> int:
        return len(self.data)

    def query(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to, and index of, the nearest point of every row of ``x`` [M, 3].

        Returns
        -------
        distances : ndarray [M] float64
            Infinite for rows that are not finite.
        indices : ndarray [M] intp
        """
        x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 3)
        if self._tree is None:
            return np.full(len(x), np.inf), np.zeros(len(x), np.intp)
        _one_openmp_thread()
        dist, idx = self._tree.query(x, k=1)
        idx = idx.astype(np.intp)
        # A point with no neighbour (NaN or infinite coordinates) comes back
        # with an index past the end: infinitely far, from a valid index.
        lost = idx >= len(self.data)
        if lost.any():
            dist[lost] = np.inf
            idx[lost] = 0
        return dist, idx
