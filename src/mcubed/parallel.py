"""Running independent per-frame work on several cores or machines.

The per-frame stages (surface extraction, registration, labelling) spend their
time in NumPy, SciPy's KD-tree and ndimage, which release the GIL, so a thread
pool runs them in parallel without copying the frames to other processes
(`Threads`, the default, which gives the one stage that holds the GIL to
forked worker processes, `Processes`). `DaskEngine` runs them on a
dask.distributed cluster. Either way each task is a module-level function of a
frame index and some shared objects, results come back in frame order, and the
output does not depend on the engine or the number of workers.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections import deque
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from contextvars import ContextVar
from functools import partial
from typing import Any, Callable, Iterable, Iterator, TypeVar

from .errors import McubedError

T = TypeVar("T")
R = TypeVar("R")


class EngineError(McubedError):
    """The engine could not run a task (a cluster not reachable, a worker lost)."""


def default_workers() -> int:
    """All the cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


#: Workers for calls that do not say (see `worker_count`); None: all cores.
_WORKERS: ContextVar[int | None] = ContextVar("mcubed_workers", default=None)


@contextmanager
def worker_count(workers: int | None) -> Iterator[None]:
    """Within the block, parallel work that is not given a number of workers
    uses ``workers`` (None: all cores): a run's ``--workers`` then holds for
    its helpers' threads too, not only for the per-frame stages."""
    token = _WORKERS.set(workers)
    try:
        yield
    finally:
        _WORKERS.reset(token)


def _count(workers: int | None) -> int:
    """Workers asked for (None: those of `worker_count`, else all cores), at least one."""
    if workers is None:
        workers = _WORKERS.get()
    return default_workers() if workers is None else max(1, int(workers))


def _in_order(submit: Callable[[Any], Any], items: Iterable[Any], window: int) -> Iterator[Any]:
    """Results of ``submit(item)`` futures in item order, with at most ``window``
    in flight, so a long sequence never has more than a few frames' results
    waiting in memory. Futures not yet collected are cancelled on the way out."""
    pending: deque = deque()
    try:
        for item in items:
            pending.append(submit(item))
            if len(pending) >= window:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        for fut in pending:
            fut.cancel()


def map_ordered(fn: Callable[[T], R], items: Iterable[T], workers: int | None = None) -> Iterator[R]:
    """``map(fn, items)`` on ``workers`` threads (default: all cores), in order."""
    n = _count(workers)
    if n == 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(max_workers=n) as pool:
        yield from _in_order(partial(pool.submit, fn), items, 4 * n)


class Threads:
    """Per-frame tasks on a pool of threads in this process (the default engine).

    Tasks marked ``gil_bound`` (many small NumPy calls, which hold the GIL
    between them: labelling, the articulated registration) go to forked
    processes instead where the platform has them (`Processes`): with 2
    workers, the quadruped's labelling ran 1.71× faster than serially that way
    against 1.07× on threads, its articulated registration 1.26× against 0.78×
    (``benchmarks/bench_workers.py --subject quadruped``, ``--engine plain-threads``).

    Parameters
    ----------
    workers : int, optional
        Threads (default: all cores).
    """

    name = "threads"

    def __init__(self, workers: int | None = None):
        self.workers = workers

    def map(self, fn: Callable[..., R], items: Iterable[Any], gil_bound: bool = False,
            **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item, in order."""
        if gil_bound and Processes.available():
            return Processes(self.workers).map(fn, items, **shared)
        return map_ordered(partial(fn, **shared), items, self.workers)

    def close(self) -> None:
        pass


#: Shared objects of the `Processes.map` running now, inherited by its forked workers.
_FORK_SHARED: dict[str, Any] = {}


def _call_with_shared(fn: Callable[..., R], batch: list) -> list:
    return [fn(item, **_FORK_SHARED) for item in batch]


def _batches(items: Iterable[Any], size: int) -> Iterator[list]:
    batch = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def _quiet_worker() -> None:
    # Interrupts are the parent's to handle (it stops the pool and says so);
    # a worker would only print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class Processes:
    """Per-frame tasks on forked worker processes.

    Stages whose NumPy work is many small calls (labelling, the articulated
    registration) hold the GIL too long for threads to scale; processes do not
    share it. The workers are forked when a stage starts, so they inherit its
    shared objects (the volume sequence, the templates) without copying or
    pickling them; only frame indices go out and per-frame results come back.
    Needs the ``fork`` start method (Linux, macOS); elsewhere `Threads` is used.

    Parameters
    ----------
    workers : int, optional
        Processes (default: all cores).
    """

    name = "processes"
    #: Frames per task.
    batch = 4

    def __init__(self, workers: int | None = None):
        self.workers = workers

    @staticmethod
    def available() -> bool:
        return "fork" in multiprocessing.get_all_start_methods()

    def map(self, fn: Callable[..., R], items: Iterable[Any], gil_bound: bool = False,
            **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item, in order."""
        n = _count(self.workers)
        if n == 1 or not self.available():
            yield from map_ordered(partial(fn, **shared), items, n)
            return
        global _FORK_SHARED
        if _FORK_SHARED:
            raise RuntimeError("Processes.map does not nest")
        _FORK_SHARED = shared
        try:
            with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("fork"),
                                     initializer=_quiet_worker) as pool:
                # A few frames per task: each round trip to a worker costs more
                # than a small frame's work.
                for results in _in_order(partial(pool.submit, _call_with_shared, fn),
                                         _batches(items, self.batch), 4 * n):
                    yield from results
        except BrokenProcessPool:
            raise EngineError(f"a worker process died running {fn.__name__}") from None
        finally:
            _FORK_SHARED = {}

    def close(self) -> None:
        pass


class DaskEngine:
    """Per-frame tasks on a dask.distributed cluster.

    The shared objects of a stage (the volume sequence, the body templates, the
    motion) are scattered to every worker once; each task then carries only its
    frame index. A folder input is scattered as its file list, so the workers
    read their frames from the shared file system themselves.

    Parameters
    ----------
    address : str
        A scheduler address (``tcp://host:8786``), or ``local`` / ``local:N`` to
        start a local cluster of N worker processes (default: one per core).
    """

    name = "dask"

    def __init__(self, address: str):
        try:
            from distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - depends on the install
            raise EngineError("--dask needs dask.distributed (pip install 'mcubed[dask]')") from exc
        self.address = address
        self._cluster = None
        try:
            if address == "local" or address.startswith("local:"):
                n = int(address.split(":", 1)[1]) if ":" in address else default_workers()
                if n < 1:
                    raise ValueError
                # One thread per worker process: the tasks are CPU-bound NumPy.
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                             dashboard_address=":0", silence_logs=50)
                self.client = Client(self._cluster)
            else:
                self.client = Client(address, timeout="10s")
        except ValueError:
            raise EngineError(f"bad dask address {address!r} (local, local:N or tcp://host:port)") from None
        except OSError as exc:
            self.close()
            raise EngineError(f"cannot reach the dask scheduler at {address}: {exc}") from None

    def map(self, fn: Callable[..., R], items: Iterable[Any], gil_bound: bool = False,
            **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item on the cluster, in order, with a
        bounded number of tasks in flight (``gil_bound`` makes no difference
        there: every worker is a process)."""
        from distributed import KilledWorker

        # Each object as one piece (`scatter` would send a list or a dict
        # element by element, and give back a list or dict of futures).
        futures = {k: self.client.scatter([v], broadcast=True)[0] for k, v in shared.items()}
        window = 4 * max(1, len(self.client.scheduler_info().get("workers", {})))
        try:
            yield from _in_order(partial(self.client.submit, fn, pure=False, **futures), items, window)
        except KilledWorker as exc:
            raise EngineError(f"a dask worker died running {getattr(fn, '__name__', 'a task')}: {exc}") from None
        finally:
            for fut in futures.values():
                fut.release()

    def close(self) -> None:
        client = getattr(self, "client", None)
        if client is not None:
            client.close()
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None

    def __enter__(self) -> "DaskEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
