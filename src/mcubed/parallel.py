"""Running independent per-frame work on several cores.

The per-frame stages (surface extraction, registration, labelling) spend their
time in NumPy, SciPy's KD-tree and ndimage, which release the GIL, so a thread
pool runs them in parallel without copying the frames to other processes. Results
come back in frame order, so the output does not depend on the number of workers.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Iterator, TypeVar

T = TypeVar("T")
R = TypeVar("R")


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
