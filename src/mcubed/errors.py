"""Exceptions that the command line turns into one-line messages.

Every error caused by the user's input or options derives from `McubedError`;
the CLI prints its message without a traceback and exits with status 2.
Anything else is a bug and is reported as an internal error.
"""

from __future__ import annotations

import logging
from contextlib import contextmanager
from pathlib import Path


class McubedError(Exception):
    """Base class of the errors mcubed reports to the user in one line."""


class InputError(McubedError):
    """Input data that cannot be used, with the file it came from.

    Parameters
    ----------
    source : str or Path or None
        The file or folder at fault, named first in the message.
    problem : str
        What is wrong, as a short phrase.
    """

    def __init__(self, source: str | Path | None, problem: str):
        self.source = None if source is None else str(source)
        self.problem = problem
        super().__init__(problem if source is None else f"{source}: {problem}")

    def __reduce__(self):
        # Raised in a worker process (`mcubed.parallel`), it reaches the
        # caller pickled; the default would call __init__ with the message alone.
        return type(self), (self.source, self.problem)


def reason(exc: BaseException) -> str:
    """A library's exception as a short phrase for an `InputError`: its type and
    the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class ParameterError(McubedError):
    """An option value outside what the pipeline accepts."""


@contextmanager
def quiet_logger(name: str):
    """Silence a library's logger for a while: readers log what they repair or
    reject in a damaged file, and mcubed reports the problem in its own one line."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)
