"""The package logger and run-wide determinism helpers."""

from __future__ import annotations

import logging
import os
import random

import numpy as np

__all__ = ["logger", "make_deterministic", "setup_logging"]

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


def make_deterministic(seed: int) -> None:
    """Seed Python, NumPy and (when imported) PyTorch, and ask PyTorch for deterministic kernels.

    Args:
        seed: The seed for every generator.
    """
    random.seed(seed)
    np.random.seed(seed % 2**32)
    os.environ.setdefault("PYTHONHASHSEED", str(seed))
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
