"""The package logger and run-wide determinism helpers."""

from __future__ import annotations

import logging

__all__ = ["logger", "setup_logging"]

logger = logging.getLogger("ganloc")
logger.addHandler(logging.NullHandler())


def setup_logging(level: int = logging.INFO) -> None:
    """Send ganloc's log records to stderr with a short timestamped format.

    Args:
        level: The logging level for the ``ganloc`` logger.
    """
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.NullHandler)
               for h in logger.handlers):
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("[%(asctime)s ganloc %(levelname)s] %(message)s",
                                               "%H:%M:%S"))
        logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False
