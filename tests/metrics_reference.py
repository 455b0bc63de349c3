"""Shared strategies and brute-force references for the tests of ganloc.evaluation.metrics."""

from __future__ import annotations

import numpy as np
from ganloc.evaluation import metrics as M
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


# ---------------------------------------------------------------------------------------------
# strategies and references
# ---------------------------------------------------------------------------------------------


@st.composite
def problems(draw: st.DrawFn,
             soft: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Tie-heavy (Q, D) integer-valued float scores, hard bool GT (>= 1 match), optional soft."""
    q = draw(st.integers(1, 9))
    d = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**32 - 1))
    levels = draw(st.sampled_from([2, 3, 5, 50]))
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    rng = np.random.default_rng(seed)
    scores = (rng.integers(0, levels, (q, d)) - levels // 2).astype(dtype)
    hard = rng.random((q, d)) < draw(st.sampled_from([0.1, 0.3, 0.7]))
    hard[rng.integers(q), rng.integers(d)] = True
    s = None
    if soft and draw(st.booleans()):
        s = rng.random((q, d)) < 0.3
    return scores, hard, s


def ref_single(best: np.ndarray, conf: np.ndarray, hard: np.ndarray, soft: np.ndarray | None,
               vprbench: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Brute-force "single" curve: one threshold per distinct confidence, straight counting."""
    q = np.arange(len(best))
    pred = best >= 0
    bi = np.where(pred, best, 0)
    correct = pred & hard[q, bi]
    ignored = pred & ~correct & (soft[q, bi] if soft is not None else False)
    used = pred & ~ignored
    has_pos = hard.any(axis=1)
    den = int(correct.sum()) if vprbench else int((has_pos & ~ignored).sum())
    ths = np.unique(conf[used])
    prec, rec = [], []
    for t in ths:
        sel = used & (conf >= t)
        tp = int((sel & correct).sum())
        prec.append(tp / int(sel.sum()))
        rec.append(tp / den if den else 0.0)
    return np.array(prec + [1.0]), np.array(rec + [0.0]), ths


def ref_ranks(scores: np.ndarray, hard: np.ndarray, soft: np.ndarray | None,
              higher: bool) -> np.ndarray:
    """0-based rank of the first hard match after a stable sort, soft-only entries removed."""
    out = np.full(scores.shape[0], -1)
    for q in range(scores.shape[0]):
        keep = ~(soft[q] & ~hard[q]) if soft is not None else np.ones(scores.shape[1], bool)
        cols = np.flatnonzero(keep)
        key = -scores[q, cols] if higher else scores[q, cols]
        order = cols[np.argsort(key, kind="stable")]
        hits = np.flatnonzero(hard[q, order])
        if hits.size:
            out[q] = hits[0]
    return out


def assert_curve_equal(c: M.PRCurve, p: np.ndarray, r: np.ndarray, t: np.ndarray) -> None:
    np.testing.assert_array_equal(c.precision, p)
    np.testing.assert_array_equal(c.recall, r)
    np.testing.assert_array_equal(c.thresholds, t)


def multi_curve(prob: tuple, higher: bool) -> tuple[M.PRCurve, np.ndarray]:
    """The "multi" curve of a drawn problem and its kept (not soft-only) mask."""
    scores, hard, soft = prob
    keep = ~(soft & ~hard) if soft is not None else np.ones(hard.shape, bool)
    assert hard[keep].any()  # problems() draws a hard match, and hard entries are always kept
    c = M.pr_curve(scores, hard, protocol="multi", higher_is_better=higher, soft=soft)
    return c, keep
