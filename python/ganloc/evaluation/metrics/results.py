"""One-call evaluation: :class:`EvalResult`, :func:`evaluate` and :func:`evaluate_matches`."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

from ganloc.evaluation.metrics.curves import (
    PRCurve,
    Protocol,
    _check_protocol,
    pr_curve,
    pr_from_matches,
)
from ganloc.evaluation.metrics.ground_truth import GroundTruth, _resolve_gt
from ganloc.evaluation.metrics.scalars import (
    _check_ks,
    _ranked,
    _recall_from_ranks,
    auc_pr,
    average_precision,
    extended_precision,
    max_f1,
    recall_at_100_precision,
)
from ganloc.exceptions import GanlocValueError, ParameterError

__all__ = ["EvalResult", "evaluate", "evaluate_matches"]


@dataclasses.dataclass(frozen=True, eq=False)
class EvalResult:
    """Every scalar metric of one evaluation, plus the curve.

    Attributes:
        protocol: The PR protocol of ``curve`` and the curve-based scalars.
        higher_is_better: Direction of the scores.
        n_queries: Q.
        n_db: D.
        n_relevant: The curve's recall denominator.
        max_f1: Maximum F1 over the thresholds (Table 2's F1 for "single").
        f1_threshold: Threshold reaching ``max_f1``.
        auc_pr: Trapezoidal area under the PR curve.
        average_precision: scikit-learn's average precision of the curve.
        recall_at_100_precision: Largest recall at precision 1.
        extended_precision: VPR-Bench's EP of the curve.
        recall_at_k: ``{K: recall@K}`` (for match-style methods only K = 1).
        curve: The :class:`PRCurve`.
    """

    protocol: str
    higher_is_better: bool
    n_queries: int
    n_db: int
    n_relevant: int
    max_f1: float
    f1_threshold: float
    auc_pr: float
    average_precision: float
    recall_at_100_precision: float
    extended_precision: float
    recall_at_k: Mapping[int, float]
    curve: PRCurve

    def to_dict(self, include_curve: bool = False) -> dict[str, Any]:
        """A JSON-serialisable dict of the scalars (``"recall@K"`` keys).

        With ``include_curve``, also the curve's arrays as lists.
        """
        d: dict[str, Any] = {
            "protocol": self.protocol, "higher_is_better": self.higher_is_better,
            "n_queries": self.n_queries, "n_db": self.n_db, "n_relevant": self.n_relevant,
            "recall_denominator": self.curve.recall_denominator, "n_ignored": self.curve.n_ignored,
            "max_f1": self.max_f1, "f1_threshold": self.f1_threshold, "auc_pr": self.auc_pr,
            "average_precision": self.average_precision,
            "recall_at_100_precision": self.recall_at_100_precision,
            "extended_precision": self.extended_precision,
        }
        for k, v in self.recall_at_k.items():
            d[f"recall@{k}"] = v
        if include_curve:
            d["curve"] = {"precision": self.curve.precision.tolist(),
                          "recall": self.curve.recall.tolist(),
                          "thresholds": self.curve.thresholds.tolist()}
        return d


def _result(curve: PRCurve, n_q: int, n_db: int, rk: dict[int, float]) -> EvalResult:
    f1, thr = max_f1(curve)
    return EvalResult(
        protocol=curve.protocol, higher_is_better=curve.higher_is_better, n_queries=n_q,
        n_db=n_db, n_relevant=curve.n_relevant, max_f1=f1, f1_threshold=thr,
        auc_pr=auc_pr(curve), average_precision=average_precision(curve),
        recall_at_100_precision=recall_at_100_precision(curve),
        extended_precision=extended_precision(curve), recall_at_k=rk, curve=curve)


def evaluate(
    scores: npt.ArrayLike,
    gt: Union[GroundTruth, npt.ArrayLike],
    *,
    higher_is_better: bool = True,
    protocol: Protocol = "single",
    ks: Union[int, Sequence[int]] = (1, 5, 10),
    soft: Optional[Union[GroundTruth, npt.ArrayLike]] = None,
    binned: Optional[int] = None,
    threads: Optional[int] = None,
) -> EvalResult:
    """Evaluate a (Q, D) score matrix: the PR curve and every scalar metric.

    PR curve under ``protocol``, max F1, AUC-PR, AP, R@100P, EP and recall@K, in one pass
    over the matrix for "single"/"vprbench" (best matches and recall@K ranks come from the
    same scan).

    Args:
        scores: (Q, D) float32/float64 scores.
        gt: :class:`GroundTruth` or (Q, D) bool matrix.
        higher_is_better: ``False`` for distances / SeqSLAM difference scores.
        protocol: ``"single"`` (default), ``"vprbench"`` or ``"multi"``.
        ks: K values of recall@K (``()`` for none).
        soft: Optional extra soft ground truth.
        binned: "multi" only: number of bins (see :func:`pr_curve`).
        threads: Worker threads.

    Returns:
        The :class:`EvalResult`.

    Raises:
        As :func:`pr_curve` and :func:`recall_at_k`.

    Example:
        >>> S = np.array([[0.9, 0.1], [0.2, 0.8], [0.7, 0.6]])
        >>> r = evaluate(S, gt_from_tolerance(3, 2, 0), ks=(1,))
        >>> round(r.max_f1, 4), r.recall_at_k[1]
        (1.0, 1.0)
    """
    protocol = _check_protocol(protocol)  # type: ignore[assignment]
    k = _check_ks(ks)
    s, g, higher_is_better, scan = _ranked(scores, gt, soft, higher_is_better, threads)
    idx, val, rank = scan.best_index, scan.best_score, scan.rank
    if protocol == "multi":
        curve = pr_curve(s, g, protocol="multi", higher_is_better=higher_is_better,
                         binned=binned, threads=threads)
    else:
        if binned is not None:
            raise ParameterError(f"binned: only the 'multi' protocol is binned, got "
                                 f"protocol={protocol!r}")
        curve = pr_from_matches(idx, val, g, higher_is_better=higher_is_better, protocol=protocol)
    rk = _recall_from_ranks(rank, k) if k else {}
    return _result(curve, s.shape[0], s.shape[1], rk)


def evaluate_matches(
    best_index: npt.ArrayLike,
    confidence: npt.ArrayLike,
    gt: Union[GroundTruth, npt.ArrayLike],
    *,
    higher_is_better: bool = True,
    protocol: Literal["single", "vprbench"] = "single",
    soft: Optional[Union[GroundTruth, npt.ArrayLike]] = None,
) -> EvalResult:
    """Evaluate a method that outputs one match and a confidence per query.

    For SeqSLAM, network flow (``-1`` = no match), ...: the :func:`pr_from_matches` curve
    and its scalars.

    ``recall_at_k`` holds only K = 1: the fraction of the non-ignored queries with a hard
    match whose predicted match is a hard match (``-1`` counts as a miss), whatever the
    confidence.

    Args:
        best_index: (Q,) integer predicted index, ``-1`` = no match.
        confidence: (Q,) confidence of each prediction.
        gt: :class:`GroundTruth` or (Q, D) bool matrix.
        higher_is_better: Direction of ``confidence``.
        protocol: ``"single"`` or ``"vprbench"``.
        soft: Optional extra soft ground truth.

    Returns:
        The :class:`EvalResult`.

    Raises:
        As :func:`pr_from_matches`.
    """
    g = _resolve_gt(gt, soft, None)
    curve = pr_from_matches(best_index, confidence, g, higher_is_better=higher_is_better,
                            protocol=protocol)
    outcome = curve.outcome if curve.outcome is not None else np.zeros(g.n_queries, np.int8)
    has_pos = np.diff(g.hard_indptr) > 0
    counted = has_pos & (outcome != -2)
    n = int(counted.sum())
    if n == 0:
        raise GanlocValueError("gt: no query with a hard match has a non-ignored prediction, so "
                               "recall@1 is undefined")
    r1 = float(np.count_nonzero(counted & (outcome == 1))) / n
    return _result(curve, g.n_queries, g.n_db, {1: r1})
