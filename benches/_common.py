"""Helpers shared by the benchmark scripts (timing)."""

from __future__ import annotations

import statistics
import time
from typing import Any, Callable

__all__ = ["median_seconds"]


def median_seconds(fn: Callable[[], Any], repeat: int, *, warmup: int = 1,
                   sync: bool = False) -> float:
    """The median wall time of ``repeat`` calls of ``fn``, after ``warmup`` untimed calls.

    Args:
        fn: What to time.
        repeat: Timed calls.
        warmup: Untimed calls first (compilation, caches, allocator).
        sync: ``torch.cuda.synchronize()`` before and after each timed call (CUDA work is
            asynchronous).
    """
    if sync:
        import torch
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        if sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        fn()
        if sync:
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)
