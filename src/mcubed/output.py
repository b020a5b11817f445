"""Atomic writing of output files and folders.

Results are written to a hidden temporary sibling and renamed into place only
when complete, so an error or an interrupt never leaves a partial output behind.
"""

from __future__ import annotations

import io
import os
import shutil
import tempfile
import zipfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, NoReturn

import numpy as np

from .errors import McubedError

#: The interruption a signal handler raised (`interrupt`), until `clear_interruption`.
_pending: list[type[BaseException]] = []


def interrupt(kind: type[BaseException]) -> NoReturn:
    """Raise ``kind`` from a signal handler, and remember it.

    Python ignores an exception raised inside a finalizer (``__del__``, a
    weakref callback), only printing it, and a signal lands there now and then
    (the pipeline's process pools and queues have finalizers): the run would
    go on and write its outputs as if never stopped. Remembered, the
    interruption is raised again before any output is renamed into place.
    """
    if kind not in _pending:
        _pending.append(kind)
    raise kind()


def clear_interruption() -> None:
    """Forget a remembered interruption (a new run starts)."""
    _pending.clear()


def _raise_interruption() -> None:
    if _pending:
        raise _pending[0]()


@contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path that becomes ``path`` when the block succeeds."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent)
    except OSError as exc:
        raise McubedError(f"{path}: cannot write ({exc.strerror or exc})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        _raise_interruption()
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_directory(path: str | Path) -> Iterator[Path]:
    """Yield a temporary folder that replaces ``path`` when the block succeeds.

    An existing folder at ``path`` is replaced only once the new one is complete.
    """
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if path.exists() and not path.is_dir():
        raise McubedError(f"{path}: exists and is not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=parent))
    except OSError as exc:
        raise McubedError(f"{path}: cannot create output folder ({exc.strerror or exc})") from None
    try:
        yield tmp
        _raise_interruption()
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=parent))
            os.replace(path, old / "previous")
            os.replace(tmp, path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def save_npz(path: str | Path, /, compress: bool = False, **arrays) -> None:
    """Write arrays to an ``.npz`` atomically, byte-identical for identical arrays.

    ``path`` is positional-only, so that an array may be called ``path`` (as in
    ``ellipsoids.npz``); ``compress`` cannot be an array name.

    `numpy.savez` stamps each member with the current time; a fixed timestamp
    keeps repeated runs bit-for-bit reproducible.
    """
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with atomic_file(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=method, allowZip64=True) as zf:
            for name, value in arrays.items():
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.asarray(value), allow_pickle=False)
                info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = method
                zf.writestr(info, buf.getvalue())
