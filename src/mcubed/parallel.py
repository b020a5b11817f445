"""Running independent per-frame work on several cores or machines.

The per-frame stages (surface extraction, registration, labelling) spend their
time in NumPy, SciPy's ndimage and a k-d tree, in many small calls that hold
the GIL between them, so threads hardly run them in parallel: the default
engine (`Threads`) gives them to forked worker processes (`Processes`), which
inherit a stage's shared objects instead of copying them, and keeps threads
for the helpers' work that releases the GIL. `DaskEngine` runs the stages on
a dask.distributed cluster. Either way each task is a module-level function of
a frame index and some shared objects, results come back in frame order, and
the output does not depend on the engine or the number of workers.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import queue
import signal
from collections import deque
from concurrent.futures import ThreadPoolExecutor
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


def stage_task(stage: str) -> Callable[[Callable[..., R]], Callable[..., R]]:
    """Mark a function as the per-frame task of ``stage`` (what a failure names)."""
    def mark(fn: Callable[..., R]) -> Callable[..., R]:
        fn.stage = stage
        return fn
    return mark


def _task_name(fn: Callable) -> str:
    stage = getattr(fn, "stage", None)
    return f"the {stage} stage" if stage else getattr(fn, "__name__", "a task")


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
    between them: every per-frame stage) go to forked processes instead
    where the platform has them (`Processes`). With 2 workers
    (``benchmarks/bench_workers.py --engine threads,plain-threads``,
    2026-12-15), the human's registration ran 1.72× faster than serially
    that way against 1.51× on threads, its labelling 1.69× against 0.95×; the
    quadruped's registration 1.50× against 1.25×, its articulated
    registration 1.71× against 0.88×; surface extraction 1.35× against 1.15×
    on the quadruped and 1.46× against 1.36× on the human (``--engine
    threads,processes``, measured while this engine still kept it on threads).

    Parameters
    ----------
    workers : int, optional
        Threads (default: all cores).
    """

    name = "threads"

    def __init__(self, workers: int | None = None):
        self.workers = workers

    def map(self, fn: Callable[..., R], items: Iterable[Any], gil_bound: bool = False,
            batch: int | None = None, **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item, in order (``batch``: items per
        batch where they go to processes, see `Processes.map`)."""
        if gil_bound and Processes.available():
            return Processes(self.workers).map(fn, items, batch=batch, **shared)
        return map_ordered(partial(fn, **shared), items, self.workers)

    def close(self) -> None:
        pass


#: Shared objects of the `Processes.map` running now, inherited by its forked workers.
_FORK_SHARED: dict[str, Any] = {}


def _quiet_worker() -> None:
    # Interrupts are the parent's to handle (it stops the workers and says so);
    # a worker would only print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


class _Batches:
    """The batches of one `Processes.map`, handed out one at a time to
    whichever process (a forked worker or the calling one) asks next.

    Batches hold ``size`` items, fewer towards the end (half of what is left
    per process, as in guided scheduling), so the processes run out of work at
    about the same time instead of one finishing a whole last batch while the
    others wait (measured in docs/results.md, "guided batches").

    ``slots`` bounds the batches the workers have computed and the caller not
    yet taken, so a long sequence never has more than a few frames' results
    waiting in memory."""

    def __init__(self, ctx, items: list, size: int, window: int, processes: int):
        self.items, self.window = items, window
        self.bounds = [0]
        while self.bounds[-1] < len(items):
            left = len(items) - self.bounds[-1]
            self.bounds.append(self.bounds[-1] + max(1, min(size, left // (2 * processes))))
        self.count = len(self.bounds) - 1
        self._next = ctx.RawValue("q", 0)
        self._lock = ctx.Lock()
        self.slots = ctx.Semaphore(window)
        self.results = ctx.Queue()
        #: Workers whose last message has not come yet (kept by the caller).
        self.running = 0

    def take(self) -> int:
        """Index of the next batch nobody has taken (``count`` once all are)."""
        with self._lock:
            k = self._next.value
            self._next.value = min(k + 1, self.count)
        return k

    def run(self, fn: Callable[..., R], k: int, shared: dict) -> list:
        return [fn(item, **shared) for item in self.items[self.bounds[k]:self.bounds[k + 1]]]

    def close(self, workers: int) -> None:
        """Hand out nothing more; wake the ``workers`` that may wait for a slot."""
        with self._lock:
            self._next.value = self.count
        for _ in range(workers):
            self.slots.release()


def _worker(fn: Callable[..., R], batches: _Batches) -> None:
    """A forked worker: batches until none is left, each result to the caller."""
    _quiet_worker()
    try:
        while True:
            batches.slots.acquire()
            k = batches.take()
            if k >= batches.count:
                break
            try:
                batches.results.put((k, True, batches.run(fn, k, _FORK_SHARED)))
            except BaseException as exc:  # the caller raises it
                batches.results.put((k, False, _portable(exc)))
                break
    finally:
        batches.results.put(None)  # this worker is done
        batches.results.close()
        batches.results.join_thread()


def _portable(exc: BaseException) -> BaseException:
    """The exception itself if it survives pickling, else one of its kind
    (`McubedError` or RuntimeError) with its message."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        kind = McubedError if isinstance(exc, McubedError) else RuntimeError
        return kind(f"{type(exc).__name__}: {exc}")


class Processes:
    """Per-frame tasks on forked worker processes and the calling one.

    The per-frame stages' NumPy work is many small calls, which hold the GIL
    too long for threads to scale; processes do not share it. The workers are forked when a stage starts, so they inherit its
    shared objects (the volume sequence, the templates) without copying or
    pickling them; only per-frame results come back. The calling process
    works too, rather than waiting on a pool: with N workers it forks N - 1,
    and batches of frames go to whichever process is free. A pool
    (`concurrent.futures.ProcessPoolExecutor`, before this) had its workers
    share the cores with the process that fed them and collected their
    results: the human's labelling on 2 workers ran 1.41–1.61× faster than
    serially on it, 1.65–1.84× this way (``benchmarks/bench_workers.py``).
    Needs the ``fork`` start method (Linux, macOS); elsewhere `Threads` is used.

    Parameters
    ----------
    workers : int, optional
        Processes, the calling one included (default: all cores).
    """

    name = "processes"
    #: Frames per batch.
    batch = 4

    def __init__(self, workers: int | None = None):
        self.workers = workers

    @staticmethod
    def available() -> bool:
        return "fork" in multiprocessing.get_all_start_methods()

    def map(self, fn: Callable[..., R], items: Iterable[Any], gil_bound: bool = False,
            batch: int | None = None, **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item, in order, handed out ``batch``
        items at a time (default `Processes.batch`; 1 for a few long tasks)."""
        n = _count(self.workers)
        if n == 1 or not self.available():
            yield from map_ordered(partial(fn, **shared), items, n)
            return
        global _FORK_SHARED
        if _FORK_SHARED:
            raise RuntimeError("Processes.map does not nest")
        ctx = multiprocessing.get_context("fork")
        batches = _Batches(ctx, list(items), batch or self.batch, window=4 * n, processes=n)
        _FORK_SHARED = shared
        try:
            # No more workers than batches beside the caller's (a few long tasks).
            forks = min(n, batches.count) - 1
            workers = [ctx.Process(target=_worker, args=(fn, batches), daemon=True) for _ in range(forks)]
            for w in workers:
                w.start()
        finally:
            _FORK_SHARED = {}
        batches.running = len(workers)
        try:
            yield from _collect(fn, batches, workers, shared)
        finally:
            batches.close(len(workers))
            # Workers that have sent their last message are exiting: they are
            # not waited for (taking down a large forked process's memory costs
            # several milliseconds) and are reaped when the next stage starts
            # its own. After an error or an interrupt, the others' results are
            # not wanted.
            if batches.running:
                for w in workers:
                    w.terminate()
                    w.join()

    def close(self) -> None:
        pass


def _collect(fn, batches: _Batches, workers: list, shared: dict) -> Iterator[Any]:
    """Results of every batch in order: the workers' as they arrive, and the
    calling process's own, computed while the next batch in order is not in
    (and at most ``batches.window`` batches wait)."""
    done: dict[int, list] = {}
    own: set[int] = set()

    def receive(block: bool) -> bool:
        try:
            message = batches.results.get(timeout=1.0) if block else batches.results.get_nowait()
        except queue.Empty:
            if block and any(w.exitcode not in (None, 0) for w in workers):
                raise EngineError(f"a worker process died running {_task_name(fn)}") from None
            return False
        if message is None:
            batches.running -= 1
        else:
            k, ok, value = message
            if not ok:
                raise value
            done[k] = value
        return True

    for k in range(batches.count):
        while k not in done:
            if receive(block=False):
                continue
            if len(done) < batches.window:
                mine = batches.take()
                if mine < batches.count:
                    done[mine] = batches.run(fn, mine, shared)
                    own.add(mine)
                    continue
            if batches.running == 0 and k not in done:
                raise EngineError(f"a worker process died running {_task_name(fn)}")
            receive(block=True)
        results = done.pop(k)
        if k in own:
            own.discard(k)
        else:
            batches.slots.release()
        if k == batches.count - 1:
            # Before the last results (a caller may stop pulling once it has
            # them): every worker's last message, after which it writes
            # nothing more and exits on its own.
            batches.close(len(workers))
            while batches.running:
                receive(block=True)
        yield from results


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
            batch: int | None = None, **shared: Any) -> Iterator[R]:
        """``fn(item, **shared)`` for each item on the cluster, in order, with a
        bounded number of tasks in flight (``gil_bound`` and ``batch`` make no
        difference there: every worker is a process, every item a task)."""
        from distributed import KilledWorker

        # Each object as one piece (`scatter` would send a list or a dict
        # element by element, and give back a list or dict of futures), under
        # a key of its own: by content, the same object scattered again by the
        # next stage would get the key the scheduler is still releasing from
        # this one, and its tasks would lose it.
        futures = {k: self.client.scatter([v], broadcast=True, hash=False)[0] for k, v in shared.items()}
        window = 4 * max(1, len(self.client.scheduler_info().get("workers", {})))
        try:
            yield from _in_order(partial(self.client.submit, fn, pure=False, **futures), items, window)
        except KilledWorker as exc:
            raise EngineError(f"a dask worker died running {_task_name(fn)}: {exc}") from None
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
