"""Engines of the per-frame stages: the output does not depend on them.

Threads with any worker count, and a dask.distributed cluster of worker
processes (`mcubed.parallel.DaskEngine`), must give byte-identical results; a
lost worker or an unreachable scheduler is a one-line error.
"""

from __future__ import annotations

import json
import os
import pickle
import threading
import time

import numpy as np
import pytest

from mcubed.cli import main
from mcubed.errors import InputError
from mcubed.export import motion_arrays
from mcubed.parallel import EngineError, Processes, Threads, stage_task
from mcubed.pipeline import Parameters, run
from mcubed.synth.render import render_sequence
from mcubed.synth.subjects import SUBJECTS
from mcubed.volumes import VolumeSequence, open_volumes


@pytest.fixture(scope="module")
def arm():
    occ, grid, _ = render_sequence(SUBJECTS["robot_arm"](n_frames=16), resolution=64)
    return occ, grid


def _same(a, b) -> None:
    ma, mb = motion_arrays(a), motion_arrays(b)
    assert ma.keys() == mb.keys()
    for key in ma:
        assert np.array_equal(np.asarray(ma[key]), np.asarray(mb[key])), key


def test_thread_count_does_not_change_the_result(arm):
    volumes = VolumeSequence.from_array(*arm, source="arm")
    _same(run(volumes, Parameters(workers=1)), run(volumes, Parameters(workers=2)))
    _same(run(volumes, Parameters(workers=1)), run(volumes, engine=Threads(3)))


def test_one_worker_runs_everything_in_the_calling_thread(arm, monkeypatch):
    """``workers=1`` holds for the helpers' threads too (`worker_count`): no pool is
    ever started, and the result is the threaded one."""
    import mcubed.parallel as parallel

    volumes = VolumeSequence.from_array(*arm, source="arm")
    threaded = run(volumes, Parameters(workers=2))

    def no_pool(*a, **k):
        raise AssertionError("a thread pool was started with workers=1")

    monkeypatch.setattr(parallel, "ThreadPoolExecutor", no_pool)
    _same(run(volumes, Parameters(workers=1)), threaded)
    with parallel.worker_count(1):
        here = threading.get_ident()
        assert set(parallel.map_ordered(lambda _: threading.get_ident(), range(4))) == {here}
    assert parallel._count(None) == parallel.default_workers()


def _exit_worker(item):
    os._exit(1)


_CALLER = os.getpid()


@stage_task("test")
def _exit_forked_worker(item):
    # A forked worker dies (the calling process works too, and must survive).
    if os.getpid() != _CALLER:
        os._exit(1)
    time.sleep(0.05)  # leaves the workers frames to take
    return item


needs_fork = pytest.mark.skipif(not Processes.available(), reason="needs the fork start method")


@needs_fork
def test_processes_give_the_thread_result(arm):
    volumes = VolumeSequence.from_array(*arm, source="arm")
    _same(run(volumes, engine=Threads(2)), run(volumes, engine=Processes(2)))


@needs_fork
def test_processes_pass_shared_objects_and_errors():
    assert list(Processes(2).map(_scaled, range(5), factor=3)) == [0, 3, 6, 9, 12]
    with pytest.raises(ValueError, match="item 2"):
        list(Processes(2).map(_fail_on_two, range(4)))
    with pytest.raises(EngineError, match="worker process died running the test stage"):
        list(Processes(2).map(_exit_forked_worker, range(40)))
    # An input error raised in a worker reaches the caller as itself.
    with pytest.raises(InputError, match="frame.npy: frame 5 is empty") as caught:
        list(Processes(2).map(_bad_frame, range(40)))
    assert caught.value.source == "frame.npy"
    err = pickle.loads(pickle.dumps(InputError("a.npz", "truncated")))
    assert (err.source, err.problem, str(err)) == ("a.npz", "truncated", "a.npz: truncated")


def test_processes_keep_order_and_stop_early():
    """Results come in item order whichever process computed them, and a caller
    that stops early leaves no worker behind."""
    import multiprocessing

    assert list(Processes(3).map(_scaled, range(101), factor=2)) == list(range(0, 202, 2))
    first = []
    for value in Processes(2).map(_slow_scaled, range(200), factor=1):
        first.append(value)
        if len(first) == 5:
            break
    assert first == [0, 1, 2, 3, 4]
    deadline = time.time() + 10
    while multiprocessing.active_children() and time.time() < deadline:
        time.sleep(0.05)
    assert not multiprocessing.active_children()


def test_batches_shrink_towards_the_end_and_cover_every_item_once():
    import multiprocessing

    from mcubed.parallel import _Batches

    ctx = multiprocessing.get_context()
    for n_items, size, processes in ((90, 8, 2), (7, 8, 4), (1000, 8, 3), (1, 1, 2)):
        bounds = _Batches(ctx, list(range(n_items)), size, window=8, processes=processes).bounds
        sizes = np.diff(bounds)
        assert bounds[0] == 0 and bounds[-1] == n_items
        assert np.all(sizes >= 1) and np.all(sizes <= size) and np.all(np.diff(sizes) <= 0)
        assert sizes[-1] == 1  # the last batches are single items
    # One item per batch where asked (a few long tasks).
    assert list(Processes(2).map(_scaled, range(5), batch=1, factor=2)) == [0, 2, 4, 6, 8]
    # Fewer batches than processes (no worker forked for nothing), and none.
    assert list(Processes(4).map(_scaled, range(2), batch=1, factor=3)) == [0, 3]
    assert list(Processes(4).map(_scaled, range(1), factor=3)) == [0]
    assert list(Processes(4).map(_scaled, [], factor=3)) == []


def _scaled(item, factor):
    return item * factor


def _slow_scaled(item, factor):
    time.sleep(0.002)
    return item * factor


def _bad_frame(item):
    if item == 5:
        raise InputError("frame.npy", "frame 5 is empty")
    return item


def _fail_on_two(item):
    if item == 2:
        raise ValueError("item 2")
    return item


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", silence_logs=50) as c:
        yield c


@pytest.mark.slow
# The engine releases what it scattered when a stage ends: a failure there is
# only reported as unraisable, so it is made an error.
@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_dask_cluster_gives_the_local_result(arm, cluster, tmp_path):
    from mcubed.parallel import DaskEngine

    occ, grid = arm
    # A folder input: the workers read their frames themselves.
    folder = tmp_path / "frames"
    folder.mkdir()
    for t, frame in enumerate(occ):
        np.save(folder / f"{t:04d}.npy", frame)
    meta = {"origin": list(map(float, grid.origin)), "voxel_size": float(grid.voxel_size),
            "fps": float(grid.fps), "up": int(grid.up)}
    (folder / "grid.json").write_text(json.dumps(meta))
    volumes = open_volumes(folder)
    local = run(volumes)
    with DaskEngine(cluster.scheduler_address) as engine:
        assert len(engine.client.scheduler_info()["workers"]) == 2
        _same(local, run(volumes, engine=engine))
        # In-memory input too (scattered to the workers once).
        _same(local, run(VolumeSequence.from_array(occ, grid, source="arm"), engine=engine))


@pytest.mark.slow
def test_dask_cluster_repairs_as_the_local_engines(cluster, monkeypatch):
    """The registration's repair sweeps, their groups of chains on the cluster,
    give the poses of the local run (the quadruped at 64³ has bad poses to
    repair; every sweep goes to the engine, however few they are)."""
    from mcubed import registration
    from mcubed.parallel import DaskEngine

    monkeypatch.setattr(registration, "_REPAIR_IN_PROCESS", 0)
    occ, grid, _ = render_sequence(SUBJECTS["quadruped"](n_frames=20), resolution=64)
    volumes = VolumeSequence.from_array(occ, grid, source="quadruped")
    swept = []
    real = registration._repair_groups
    monkeypatch.setattr(registration, "_repair_groups", lambda bad, n: swept.append(real(bad, n)) or swept[-1])
    local = run(volumes, Parameters(workers=2))
    assert sum(len(groups) for groups in swept) >= 3  # groups to run side by side
    with DaskEngine(cluster.scheduler_address) as engine:
        _same(local, run(volumes, engine=engine))


@pytest.mark.slow
def test_a_dead_dask_worker_is_an_engine_error(cluster):
    import dask

    from mcubed.parallel import DaskEngine

    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        with DaskEngine(cluster.scheduler_address) as engine:
            with pytest.raises(EngineError, match="worker died"):
                list(engine.map(_exit_worker, [0]))


def test_bad_dask_address_is_a_one_line_error(tmp_path, capsys):
    pytest.importorskip("distributed")
    occ, grid, _ = render_sequence(SUBJECTS["robot_arm"](n_frames=3), resolution=32)
    path = tmp_path / "v.npz"
    np.savez(path, occupancy=occ, origin=grid.origin, voxel_size=grid.voxel_size)
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--dask", "local:zero"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad dask address" in err
    assert not out.exists()
