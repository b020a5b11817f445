"""Progress bars on stderr for the long stages (tqdm), silent when not wanted."""

from __future__ import annotations

import sys
from typing import Iterable, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], label: str, show: bool, total: int | None = None) -> Iterable[T]:
    """Wrap ``items`` in a tqdm bar labelled ``label`` when ``show`` is true and
    stderr is a terminal; otherwise return them unchanged.

    ``total`` gives the bar its length when ``items`` has none (a generator).
    """
    if not show or not sys.stderr.isatty():
        return items
    from tqdm import tqdm

    return tqdm(items, desc=label, unit="frame", total=total, leave=False, dynamic_ncols=True,
                mininterval=0.25)
