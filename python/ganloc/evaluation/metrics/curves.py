"""Precision-recall curves: :class:`PRCurve` under the VPR protocols, and best matches.

The sweeps run in ganloc's Rust core; see :mod:`ganloc.evaluation.metrics` for the protocols,
their recall denominators and tie handling.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

import ganloc._core as _core
from ganloc._logging import logger
from ganloc.evaluation.metrics.ground_truth import _F64, _I64, GroundTruth, _resolve_gt
from ganloc.exceptions import (
    GanlocValueError,
    ParameterError,
    ShapeError,
    check_bool,
    check_ndim,
)

__all__ = ["PRCurve", "Protocol", "best_matches", "binary_pr_curve", "pr_curve",
           "pr_from_matches"]

Protocol = Literal["single", "vprbench", "multi"]
_PROTOCOLS = ("single", "vprbench", "multi")


@dataclasses.dataclass(frozen=True, eq=False)
class PRCurve:
    """A precision-recall curve in scikit-learn's layout.

    Attributes:
        precision: (n + 1,) float64, TP / (TP + FP) per threshold, then 1.0.
        recall: (n + 1,) float64, TP / ``n_relevant`` per threshold, then 0.0.
        thresholds: (n,) float64 thresholds, most permissive first (increasing for
            higher-is-better scores, decreasing otherwise).
        protocol: ``"single"``, ``"vprbench"``, ``"multi"`` or ``"binary"``.
        n_relevant: The recall denominator (see the module docstring).
        recall_denominator: That denominator in words.
        higher_is_better: Direction of the scores.
        n_ignored: Items dropped: soft-only predicted matches (single/vprbench) or soft-only
            pairs (multi).
        outcome: For single/vprbench, (Q,) int8 per query: 1 correct, 0 wrong, -1 no match
            predicted, -2 ignored; otherwise ``None``.
        max_recall_gap: For a binned curve, the largest recall step of the exact curve the
            bins can hide (every binned point is an exact point); ``None`` for exact curves.
        tp: (n,) int64 true positives per threshold (property).
        fp: (n,) int64 false positives per threshold (property). Large exact sweeps do not
            write these two arrays; they are recovered exactly on first access from
            ``precision``, ``recall`` and ``n_relevant`` (plus the FP of the points with TP = 0).
    """

    precision: _F64
    recall: _F64
    thresholds: _F64
    protocol: str
    n_relevant: int
    recall_denominator: str
    higher_is_better: bool
    n_ignored: int = 0
    outcome: Optional[npt.NDArray[np.int8]] = None
    max_recall_gap: Optional[float] = None
    _tp: Optional[_I64] = dataclasses.field(default=None, repr=False)
    _fp: Optional[_I64] = dataclasses.field(default=None, repr=False)
    _fp_tail: Optional[_I64] = dataclasses.field(default=None, repr=False)

    def __len__(self) -> int:
        """Number of thresholds."""
        return int(self.thresholds.shape[0])

    def _counts(self) -> tuple[_I64, _I64]:
        tp, fp = self._tp, self._fp
        if tp is None or fp is None or tp.shape[0] != len(self):
            tail = self._fp_tail if self._fp_tail is not None else np.zeros(0, np.int64)
            tp, fp = _core.pr_counts(self.precision, self.recall, len(self), self.n_relevant, tail)
            object.__setattr__(self, "_tp", tp)  # cache (the dataclass is frozen)
            object.__setattr__(self, "_fp", fp)
        return tp, fp

    @property
    def tp(self) -> _I64:
        """(n,) int64 true positives per threshold."""
        return self._counts()[0]

    @property
    def fp(self) -> _I64:
        """(n,) int64 false positives per threshold."""
        return self._counts()[1]


_DENOMINATORS = {
    "single": "queries with at least one hard match",
    "vprbench": "queries whose best match is correct",
    "multi": "hard (query, database) pairs",
    "binary": "positive labels",
}


def _as_scores(x: Any, name: str, ndim: int) -> npt.NDArray[np.floating[Any]]:
    if x is None or isinstance(x, (str, bytes)):
        raise TypeError(f"{name}: expected a float32 or float64 array, got {type(x).__name__}")
    a = np.asarray(x)
    if a.dtype.kind != "f" or a.dtype.itemsize not in (4, 8):  # either byte order
        raise TypeError(f"{name}: expected dtype float32 or float64, got {a.dtype} "
                        f"(convert with .astype(np.float64))")
    check_ndim(a, name, ndim)
    if a.size == 0:
        raise ShapeError(f"{name}: must be non-empty, got shape {a.shape}")
    if not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))
    return np.ascontiguousarray(a)


def _check_protocol(protocol: str, allowed: Sequence[str] = _PROTOCOLS) -> str:
    if protocol not in allowed:
        raise ParameterError(f"protocol: must be one of {', '.join(map(repr, allowed))}, "
                             f"got {protocol!r}")
    return protocol


def _make_curve(raw: _core.Curve, protocol: str, higher_is_better: bool, **kw: Any) -> PRCurve:
    stored = raw.tp.shape[0] == raw.thresholds.shape[0]
    return PRCurve(precision=raw.precision, recall=raw.recall, thresholds=raw.thresholds,
                   protocol=protocol, n_relevant=int(raw.n_relevant),
                   recall_denominator=_DENOMINATORS[protocol],
                   higher_is_better=bool(higher_is_better), outcome=raw.outcome,
                   max_recall_gap=raw.max_recall_gap, _tp=raw.tp if stored else None,
                   _fp=raw.fp if stored else None, _fp_tail=raw.fp_tail, **kw)


def best_matches(
    scores: npt.ArrayLike, *, higher_is_better: bool = True, threads: Optional[int] = None
) -> tuple[_I64, _F64]:
    """Best database match per query row and its score.

    Args:
        scores: (Q, D) float32/float64 score matrix.
        higher_is_better: ``True``: largest score wins; ``False``: smallest.
        threads: Worker threads (``None``: all cores).

    Returns:
        ``(best_index, best_score)``: (Q,) int64 (lowest index among ties) and (Q,) float64.

    Raises:
        TypeError: Wrong dtype. ShapeError: Not 2-D or empty. NonFiniteError: NaN/Inf.
    """
    s = _as_scores(scores, "scores", 2)
    higher_is_better = check_bool(higher_is_better, "higher_is_better")
    scan = _core.pr_scan_rows(s, None, higher_is_better=higher_is_better, threads=threads)
    return scan.best_index, scan.best_score


def pr_from_matches(
    best_index: npt.ArrayLike,
    confidence: npt.ArrayLike,
    gt: Union[GroundTruth, npt.ArrayLike],
    *,
    higher_is_better: bool = True,
    protocol: Literal["single", "vprbench"] = "single",
    soft: Optional[Union[GroundTruth, npt.ArrayLike]] = None,
) -> PRCurve:
    """PR curve of a method that predicts one match and a confidence per query.

    For SeqSLAM (confidence = its uniqueness ratio or difference score), network flow (index
    ``-1`` = the hidden node, no match predicted) and the "single" protocol itself:
    ``pr_curve(S, gt)`` is exactly ``pr_from_matches(*best_matches(S), gt)``.

    Args:
        best_index: (Q,) integer predicted database index per query; ``-1`` = no match
            (never a predicted positive; its confidence is not read and may be NaN).
        confidence: (Q,) float confidence of each prediction; a prediction counts as
            positive at threshold ``t`` when ``confidence >= t`` (``<= t`` if
            ``higher_is_better`` is False). Ties cross together.
        gt: :class:`GroundTruth` (or a (Q, D) bool matrix).
        higher_is_better: Direction of ``confidence``.
        protocol: ``"single"`` (recall / queries with a hard match) or ``"vprbench"``
            (recall / correct predictions).
        soft: Optional extra soft ground truth (a GroundTruth or (Q, D) bool matrix).

    Returns:
        The :class:`PRCurve`, with ``outcome`` per query and ``n_ignored`` queries whose
        prediction was a soft-only pair.

    Raises:
        TypeError: Non-integer ``best_index`` or non-numeric ``confidence``.
        ShapeError: Lengths differ from Q, index outside [-1, D).
        NonFiniteError: NaN/Inf confidence of a predicted match.
        GanlocValueError: ``gt`` has no hard match.
    """
    protocol = _check_protocol(protocol, ("single", "vprbench"))  # type: ignore[assignment]
    bi = np.asarray(best_index)
    if bi.dtype.kind not in "iu":
        raise TypeError(f"best_index: expected an integer array, got dtype {bi.dtype}")
    cf = np.asarray(confidence)
    if cf.dtype.kind not in "fiu" or cf.dtype == np.bool_:
        raise TypeError(f"confidence: expected a float array, got dtype {cf.dtype}")
    check_ndim(bi, "best_index", 1, "(Q,)")
    if cf.shape != bi.shape:
        raise ShapeError(f"confidence: must have the shape of best_index {bi.shape}, "
                         f"got {cf.shape}")
    g = _resolve_gt(gt, soft, None)
    # uint64 goes to the core as is: its values beyond int64 are errors, not "no match".
    idx: Union[_I64, npt.NDArray[np.uint64]] = (
        np.ascontiguousarray(bi, dtype=np.uint64) if bi.dtype.kind == "u" and bi.dtype.itemsize == 8
        else np.ascontiguousarray(bi, dtype=np.int64))
    higher_is_better = check_bool(higher_is_better, "higher_is_better")
    raw = _core.pr_matches_curve(
        idx, np.ascontiguousarray(cf, dtype=np.float64),
        g._core_args(), higher_is_better=higher_is_better, protocol=protocol)
    curve = _make_curve(raw, protocol, higher_is_better,
                        n_ignored=int(np.sum(raw.outcome == -2)))
    if curve.n_relevant == 0:
        logger.warning("pr_from_matches(protocol=%r): recall denominator (%s) is 0; recall is "
                       "0 everywhere", protocol, curve.recall_denominator)
    return curve


def pr_curve(
    scores: npt.ArrayLike,
    gt: Union[GroundTruth, npt.ArrayLike],
    *,
    protocol: Protocol = "single",
    higher_is_better: bool = True,
    soft: Optional[Union[GroundTruth, npt.ArrayLike]] = None,
    binned: Optional[int] = None,
    threads: Optional[int] = None,
) -> PRCurve:
    """Exact precision-recall curve of a (Q, D) score matrix under a VPR protocol.

    See the module docstring for the protocols, their recall denominators, tie handling
    (scikit-learn's) and soft ground truth. "multi" equals
    ``sklearn.metrics.precision_recall_curve(hard[keep], scores[keep])`` element-wise
    (``keep`` = non-ignored pairs), "vprbench" equals it on (best-match correct, best score).

    Args:
        scores: (Q, D) float32/float64 scores; finite.
        gt: :class:`GroundTruth` or a (Q, D) bool matrix of hard matches.
        protocol: ``"single"`` (default), ``"vprbench"`` or ``"multi"``.
        higher_is_better: ``False`` for distances (nothing to negate).
        soft: Optional soft ground truth added to ``gt``'s (GroundTruth or (Q, D) bool).
        binned: Only for "multi": a number of bins; thresholds at equally spaced edges
            between the smallest and largest score instead of every distinct score (a
            histogram instead of a sort, for >= 1e8 scores). Every binned point is a point of
            the exact curve; ``curve.max_recall_gap`` bounds how far in recall an exact point
            can lie from the binned curve.
        threads: Worker threads (``None``: all cores).

    Returns:
        The :class:`PRCurve`.

    Raises:
        TypeError: Wrong dtypes. ShapeError: Shapes differ, empty input.
        NonFiniteError: NaN/Inf score (on a non-ignored pair for "multi").
        ParameterError: Unknown protocol, bad ``binned``/``threads``.
        GanlocValueError: ``gt`` has no hard match.

    Example:
        >>> S = np.array([[0.9, 0.1], [0.2, 0.8], [0.7, 0.6]])
        >>> c = pr_curve(S, gt_from_tolerance(3, 2, 0))
        >>> c.thresholds.tolist(), c.precision.tolist(), c.recall.tolist()
        ([0.7, 0.8, 0.9], [0.6666666666666666, 1.0, 1.0, 1.0], [1.0, 1.0, 0.5, 0.0])
    """
    protocol = _check_protocol(protocol)  # type: ignore[assignment]
    higher_is_better = check_bool(higher_is_better, "higher_is_better")
    s = _as_scores(scores, "scores", 2)
    g = _resolve_gt(gt, soft, s.shape)
    if protocol == "multi":
        raw = _core.pr_multi_curve(s, g._core_args(), higher_is_better=higher_is_better,
                                   binned=binned, threads=threads)
        n_ign = g.n_ignored_pairs if g.has_soft else 0
        return _make_curve(raw, "multi", higher_is_better, n_ignored=n_ign)
    if binned is not None:
        raise ParameterError(f"binned: only the 'multi' protocol is binned (protocol={protocol!r} "
                             f"sweeps one score per query)")
    scan = _core.pr_scan_rows(s, None, higher_is_better=higher_is_better, threads=threads)
    return pr_from_matches(scan.best_index, scan.best_score, g,
                           higher_is_better=higher_is_better, protocol=protocol)


def binary_pr_curve(
    y_true: npt.ArrayLike,
    y_score: npt.ArrayLike,
    *,
    higher_is_better: bool = True,
    binned: Optional[int] = None,
    threads: Optional[int] = None,
) -> PRCurve:
    """``sklearn.metrics.precision_recall_curve(y_true, y_score)`` for flat binary data.

    Element-wise equal to scikit-learn (same thresholds, ties and arithmetic), computed by the
    Rust radix-sort sweep. ``higher_is_better=False`` equals scikit-learn on ``-y_score`` with
    the thresholds reported as given.

    Args:
        y_true: (N,) bool or 0/1 integer labels.
        y_score: (N,) float32/float64 finite scores.
        higher_is_better: Direction of the scores.
        binned: Optional number of bins (see :func:`pr_curve`).
        threads: Worker threads (``None``: all cores).

    Returns:
        The :class:`PRCurve` (``protocol="binary"``).

    Raises:
        TypeError: Wrong dtypes. ShapeError: Lengths differ, empty. NonFiniteError: NaN/Inf.
        GanlocValueError: No positive label.
    """
    s = _as_scores(y_score, "y_score", 1)
    y = np.asarray(y_true)
    if y.dtype != np.bool_:
        if y.dtype.kind not in "iu" or (y.size and not np.isin(y, (0, 1)).all()):
            raise TypeError(f"y_true: expected bool or 0/1 integer labels, got dtype {y.dtype}")
        y = y.astype(bool)
    if y.shape != s.shape:
        raise ShapeError(f"y_true: must have the shape of y_score {s.shape}, got {y.shape}")
    if not y.any():
        raise GanlocValueError("y_true: has no positive label, so recall is undefined")
    higher_is_better = check_bool(higher_is_better, "higher_is_better")
    raw = _core.pr_binary_curve(s, np.ascontiguousarray(y),
                                higher_is_better=higher_is_better, binned=binned,
                                threads=threads)
    return _make_curve(raw, "binary", higher_is_better)
