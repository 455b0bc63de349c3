"""Scalar metrics of a curve (max F1, AUC-PR, AP, R@100P, EP) and recall@K."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Optional, Union

import numpy as np
import numpy.typing as npt

import ganloc._core as _core
from ganloc.evaluation.metrics.curves import PRCurve, _as_scores
from ganloc.evaluation.metrics.ground_truth import _F64, _I64, GroundTruth, _resolve_gt
from ganloc.exceptions import GanlocValueError, ParameterError, check_bool

__all__ = ["auc_pr", "average_precision", "extended_precision", "max_f1",
           "recall_at_100_precision", "recall_at_k"]


def max_f1(curve: PRCurve) -> tuple[float, float]:
    """Maximum F1 = 2PR / (P + R) over the curve's thresholds, and that threshold.

    Among equal maxima the first in the curve's order (the most permissive threshold) is
    returned. A curve without thresholds (nothing predicted) gives ``(0.0, nan)``.

    Returns:
        ``(f1, threshold)``.
    """
    n = len(curve)
    if n == 0:
        return 0.0, float("nan")
    p, r = curve.precision[:n], curve.recall[:n]
    den = p + r
    f1 = np.divide(2.0 * p * r, den, out=np.zeros(n), where=den > 0)
    i = int(np.argmax(f1))
    return float(f1[i]), float(curve.thresholds[i])


def _trapezoid(y: _F64, x: _F64) -> float:
    # NumPy >= 2 has trapezoid, NumPy < 2 only trapz
    fn = getattr(np, "trapezoid", None) or getattr(np, "trapz")  # noqa: B009
    return float(fn(y, x))


def auc_pr(curve: PRCurve) -> float:
    """Area under the PR curve by the trapezoidal rule.

    Over all the curve's points, end point included: ``sklearn.metrics.auc(recall,
    precision)`` (VPR-Bench's and VPR_Tutorial's "AUC"). Not :func:`average_precision`.
    """
    return -_trapezoid(curve.precision, curve.recall)


def average_precision(curve: PRCurve) -> float:
    """Average precision, scikit-learn's definition (step integral, no interpolation).

    ``sum_n (R_n - R_{n+1}) P_n``; equals ``sklearn.metrics.average_precision_score`` for
    "multi", "vprbench" and "binary" curves.
    """
    return float(max(0.0, -np.sum(np.diff(curve.recall) * curve.precision[:-1])))


def recall_at_100_precision(curve: PRCurve) -> float:
    """Largest recall at which precision is exactly 1 (0 when no threshold reaches it)."""
    m = curve.precision == 1.0
    return float(curve.recall[m].max()) if m.any() else 0.0


def extended_precision(curve: PRCurve) -> float:
    """VPR-Bench's extended precision EP = (P_R0 + R_P100) / 2.

    ``P_R0`` is the precision at the strictest threshold (lowest recall); ``R_P100`` the
    recall at 100 % precision, counted as 0 when ``P_R0 < 1``. VPR-Bench computes it on the
    "vprbench" curve. NaN for a curve without thresholds.
    """
    if len(curve) == 0:
        return float("nan")
    p_r0 = float(curve.precision[-2])
    r_p100 = recall_at_100_precision(curve) if p_r0 >= 1.0 else 0.0
    return (p_r0 + r_p100) / 2.0


def _check_ks(ks: Any) -> tuple[int, ...]:
    if isinstance(ks, (int, np.integer)) and not isinstance(ks, bool):
        ks = (ks,)
    try:
        out = tuple(ks)
    except TypeError:
        raise TypeError(f"ks: expected an integer or a sequence of integers, got {ks!r}") from None
    for k in out:
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ParameterError(f"ks: every K must be an integer >= 1, got {k!r}")
    return tuple(int(k) for k in out)


def _recall_from_ranks(rank: _I64, ks: tuple[int, ...]) -> dict[int, float]:
    valid = rank >= 0
    n = int(valid.sum())
    if n == 0:
        raise GanlocValueError("gt: no query has a hard match, so recall@K is undefined")
    r = rank[valid]
    return {k: float(np.count_nonzero(r < k)) / n for k in ks}


def _ranked(scores: npt.ArrayLike, gt: Union[GroundTruth, npt.ArrayLike],
            soft: Optional[Union[GroundTruth, npt.ArrayLike]], higher_is_better: Any,
            threads: Optional[int]) -> tuple[Any, GroundTruth, bool, Any]:
    """The checked scores, ground truth and direction, and the core's row scan of them.

    Shared by :func:`recall_at_k` and :func:`ganloc.evaluation.metrics.evaluate`.

    Returns:
        ``(scores, gt, higher_is_better, scan)``; the scan has each row's ``best_index``,
        ``best_score`` and the ``rank`` of its first hard match.
    """
    s = _as_scores(scores, "scores", 2)
    g = _resolve_gt(gt, soft, s.shape)
    higher_is_better = check_bool(higher_is_better, "higher_is_better")
    scan = _core.pr_scan_rows(s, g._core_args(), higher_is_better=higher_is_better,
                              threads=threads)
    return s, g, higher_is_better, scan


def recall_at_k(
    scores: npt.ArrayLike,
    gt: Union[GroundTruth, npt.ArrayLike],
    ks: Union[int, Sequence[int]] = (1, 5, 10),
    *,
    higher_is_better: bool = True,
    soft: Optional[Union[GroundTruth, npt.ArrayLike]] = None,
    threads: Optional[int] = None,
) -> dict[int, float]:
    """Recall@K: the fraction of queries with a hard match found among their K best entries.

    Ranking: by score (descending, or ascending when lower is better), ties broken by lower
    database index first, soft-only entries skipped (they take no slot). Queries without a
    hard match are left out (VPR_Tutorial, gmberton's VPR-methods-evaluation).

    Args:
        scores: (Q, D) float32/float64 scores.
        gt: :class:`GroundTruth` or (Q, D) bool matrix.
        ks: One K or a sequence of K >= 1 (K > D counts every query with a match).
        higher_is_better: Direction of the scores.
        soft: Optional extra soft ground truth.
        threads: Worker threads.

    Returns:
        ``{K: recall}`` in the order of ``ks``.

    Raises:
        As :func:`pr_curve`; ParameterError for a bad K.
    """
    k = _check_ks(ks)
    scan = _ranked(scores, gt, soft, higher_is_better, threads)[3]
    return _recall_from_ranks(scan.rank, k)
