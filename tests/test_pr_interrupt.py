"""Ctrl-C reaches the PR sweeps: the core stops within a fraction of a long sweep and the
call raises KeyboardInterrupt (as ``ganloc.score_matrix`` does, tests/test_score_matrix.py)."""

from __future__ import annotations

import os
import time
from typing import Any, Callable

import numpy as np
import pytest
from conftest import sigint_latency
from ganloc.evaluation import metrics as M

pytestmark = pytest.mark.skipif(not hasattr(os, "kill") or os.name != "posix",
                                reason="needs POSIX signals")

COLS = 6000


def _scores(rows: int) -> np.ndarray:
    """(rows, COLS) float32 scores with 1e5 distinct values (a short curve, a full sort)."""
    rng = np.random.default_rng(rows)
    return (rng.integers(0, 100_000, (rows, COLS)) / 1e5).astype(np.float32)


def _multi(s: np.ndarray) -> Any:
    return M.pr_curve(s, M.gt_from_tolerance(s.shape[0], s.shape[1], 1), protocol="multi")


def _multi_binned(s: np.ndarray) -> Any:
    return M.pr_curve(s, M.gt_from_tolerance(s.shape[0], s.shape[1], 1), protocol="multi",
                      binned=4096)


def _binary(s: np.ndarray) -> Any:
    flat = s.ravel()
    return M.binary_pr_curve(flat < 0.1, flat)


@pytest.mark.parametrize("sweep", [_multi, _multi_binned, _binary],
                         ids=["multi", "multi-binned", "binary"])
def test_ctrl_c_stops_a_long_pr_sweep_within_a_fraction_of_it(
        sweep: Callable[[np.ndarray], Any]) -> None:
    small = _scores(500)
    sweep(small)  # warm-up (thread pool, page faults)
    t = time.perf_counter()
    sweep(small)
    per_row = (time.perf_counter() - t) / 500
    # A sweep of about 3 s on this machine (at most 12,000 rows, 290 MB of scores).
    rows = int(np.clip(3.0 / per_row, 2000, 12_000))
    s = _scores(rows)
    full = per_row * rows
    latency = sigint_latency(lambda: sweep(s), min(0.3, full / 10))
    assert latency < min(1.0, full / 4), (latency, full)
