"""Nearest surface voxel queries (mcubed.neighbours)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.spatial import cKDTree

from mcubed.neighbours import SurfaceTree


def _lattice_and_queries(seed: int = 0):
    rng = np.random.default_rng(seed)
    surface = np.unique(rng.integers(0, 40, (3000, 3)), axis=0).astype(np.float32)
    queries = surface[rng.choice(len(surface), 2000)] + rng.normal(0, 1.5, (2000, 3))
    return surface, queries


def test_nearest_matches_scipy():
    surface, queries = _lattice_and_queries()
    dist, idx = SurfaceTree(surface).query(queries)
    ref_dist, _ = cKDTree(surface).query(queries, k=1)
    np.testing.assert_allclose(dist, ref_dist, rtol=0, atol=1e-12)
    # The index names a point at that distance (ties may pick either point).
    assert idx.dtype == np.intp
    np.testing.assert_allclose(np.linalg.norm(surface[idx] - queries, axis=1), dist, atol=1e-9)


def test_data_is_float64_in_input_order():
    surface, _ = _lattice_and_queries(1)
    tree = SurfaceTree(surface)
    assert tree.data.dtype == np.float64 and len(tree) == len(surface)
    np.testing.assert_array_equal(tree.data, surface)


def test_empty_tree_and_empty_query():
    dist, idx = SurfaceTree(np.zeros((0, 3))).query(np.ones((4, 3)))
    assert np.isinf(dist).all() and idx.shape == (4,)
    dist, idx = SurfaceTree(np.ones((5, 3))).query(np.zeros((0, 3)))
    assert dist.shape == (0,) and idx.shape == (0,)


def test_answers_do_not_depend_on_the_calling_threads():
    surface, queries = _lattice_and_queries(2)
    tree = SurfaceTree(surface)
    serial = [tree.query(q) for q in np.array_split(queries, 8)]
    with ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(tree.query, np.array_split(queries, 8)))
    for (d1, i1), (d2, i2) in zip(serial, threaded):
        np.testing.assert_array_equal(d1, d2)
        np.testing.assert_array_equal(i1, i2)


_FORK_AFTER_A_TEAM = """
import numpy as np
from threadpoolctl import ThreadpoolController
from mcubed.neighbours import SurfaceTree
from mcubed.parallel import Processes

def near(t, tree):
    return float(tree.query(np.full((1, 3), float(t)))[0][0])

surface = np.unique(np.random.default_rng(0).integers(0, 40, (3000, 3)), axis=0)
tree = SurfaceTree(surface)
# As a threadpoolctl context leaves it when it exits: two OpenMP threads here.
for runtime in ThreadpoolController().select(user_api="openmp").lib_controllers:
    runtime.set_num_threads(2)
tree.query(np.random.default_rng(1).normal(20, 5, (5000, 3)))
got = list(Processes(2).map(near, range(8), tree=tree))
assert got == [near(t, tree) for t in range(8)], got
print("ok")
"""


def test_processes_forked_after_queries_do_not_hang():
    # GNU OpenMP's team threads do not survive fork(): had a query started a
    # team of two in this thread, the forked workers' first query would hang.
    import subprocess
    import sys

    from mcubed.parallel import Processes

    if not Processes.available():
        return
    done = subprocess.run([sys.executable, "-c", _FORK_AFTER_A_TEAM], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


def test_points_that_are_not_finite_are_infinitely_far():
    tree = SurfaceTree(np.arange(30, dtype=float).reshape(10, 3))
    dist, idx = tree.query(np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0], [0.0, 1.0, 2.0]]))
    assert np.isinf(dist[:2]).all() and dist[2] == 0.0
    assert (idx >= 0).all() and (idx < 10).all() and idx[2] == 0
