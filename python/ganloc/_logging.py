"""The package logger and run-wide determinism helpers."""

from __future__ import annotations

import logging
import sys
from typing import Any

__all__ = ["logger", "setup_logging"]

logger = logging.getLogger("ganloc")
logger.addHandler(logging.NullHandler())


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """A handler writing to ``sys.stderr`` as it is when a record is emitted.

    (Not the stream of the moment it was made: one that was swapped and closed since - a
    test's capture, a notebook's - would turn every record into a logging error.)
    """

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


def setup_logging(level: int = logging.INFO) -> None:
    """Send ganloc's log records to stderr with a short timestamped format.

    Args:
        level: The logging level for the ``ganloc`` logger.
    """
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.NullHandler)
               for h in logger.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("[%(asctime)s ganloc %(levelname)s] %(message)s",
                                               "%H:%M:%S"))
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
