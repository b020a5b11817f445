"""Running independent per-frame work on several cores or machines.

The per-frame stages (surface extraction, registration, labelling) spend their
time in NumPy, SciPy's KD-tree and ndimage, which release the GIL, so a thread
pool runs them in parallel without copying the frames to other processes
(`Threads`, the default). `DaskEngine` runs the same tasks on a dask.distributed
cluster instead. Either way each task is a module-level function of a frame
index and some shared objects, results come back in frame order, and the output
does not depend on the engine or the number of workers.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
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


def map_ordered(fn: Callable[[T], R], items: Iterable[T], workers: int | None = None) -> Iterator[R]:
    """``map(fn, items)`` on ``workers`` threads (default: all cores), in order.

    Items are submitted a bounded number at a time, so a long sequence never has
    more than a few frames' results waiting in memory.
    """
    n = default_workers() if workers is None else max(1, int(workers))
    if n == 1:
        yield from map(fn, items)
        return
    window = 4 * n
    with ThreadPoolExecutor(max_workers=n) as pool:
        pending = []
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= window:
                yield pending.pop(0).result()
        for fut in pending:
            yield fut.result()


class Threads:
    """Per-frame tasks on a pool of threads in this process.

    Parameters
    ----------
    workers : int, optional
        Threads (default: all cores).
    """

    name = "threads"

    def __init__(self, workers: int | None = None):
        self.workers = workers

    def map(self, fn: Callable[..., R], items: Iterable[Any], **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item, in order."""
        return map_ordered(partial(fn, **shared), items, self.workers)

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

    def map(self, fn: Callable[..., R], items: Iterable[Any], **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item on the cluster, in order, with a
        bounded number of tasks in flight."""
        from distributed import KilledWorker

        futures = {k: self.client.scatter(v, broadcast=True) for k, v in shared.items()}
        window = 4 * max(1, len(self.client.scheduler_info().get("workers", {})))
        pending = []
        try:
            for item in items:
                pending.append(self.client.submit(fn, item, pure=False, **futures))
                if len(pending) >= window:
                    yield pending.pop(0).result()
            while pending:
                yield pending.pop(0).result()
        except KilledWorker as exc:
            raise EngineError(f"a dask worker died running {getattr(fn, '__name__', 'a task')}: {exc}") from None
        finally:
            for fut in pending:
                fut.cancel()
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
