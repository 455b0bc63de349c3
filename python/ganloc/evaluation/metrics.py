"""Place-recognition metrics: ground truth, PR curves, F1, AUC, AP, R@100P, EP and recall@K.

This module is **the** evaluation path of ganloc: every method's output (a (Q, D) score
matrix, or one predicted match plus a confidence per query) goes through :func:`evaluate` /
:func:`evaluate_matches` or the functions below. The threshold sweeps, per-row best matches
and recall@K ranks run in ganloc's Rust core with the GIL released.

Conventions
-----------
* ``scores[q, j]`` compares query ``q`` with database entry ``j``; shape (Q, D) (VPR_Tutorial
  stores the transpose). ``higher_is_better=True`` for similarities (SSIM, cosine);
  ``False`` for distances and SeqSLAM difference scores, with nothing negated by the caller.
* Ground truth (:class:`GroundTruth`) holds *hard* matches (must be found) and optional
  *soft* matches (may match, VPR_Tutorial's ``GTsoft``); a soft pair that is not hard is
  **ignored** by every metric.
* **Thresholds and ties.** A threshold sits at every distinct score; at threshold ``t`` an
  item is a predicted positive when its score is ``>= t`` (``<= t`` for lower-is-better
  scores). All items with equal scores cross a threshold together, as in
  ``sklearn.metrics.precision_recall_curve``.
* **Best match.** The best match of a query row is its largest score (smallest when lower is
  better); among equal scores the **lowest database index** wins (``np.argmax``'s rule).
* **Curve layout** (scikit-learn's): ``thresholds`` from the most permissive to the
  strictest, ``precision`` and ``recall`` one longer, ending with the point (1, 0).

Protocols (``protocol=``) and their recall denominators
-------------------------------------------------------
``"single"`` (default; Table 2's F1, VPR_Tutorial ``matching='single'``)
    Each query contributes its best match with that match's score: a true positive when the
    pair is a hard match, a false positive otherwise, once the score passes the threshold.
    Recall = TP / (number of queries with at least one hard match). Precision at the most
    permissive threshold is the top-1 accuracy over all queries. On a matrix this is exactly
    :func:`pr_from_matches` applied to (per-row best index, its score).
``"vprbench"`` (VPR-Bench)
    The same items, curve = ``sklearn.metrics.precision_recall_curve(correct, best_score)``:
    recall = TP / (number of queries whose best match is correct), so recall always reaches 1.
``"multi"`` (all pairs; VPR_Tutorial ``matching='multi'``)
    Every (q, j) pair is an item; curve = ``precision_recall_curve(hard.ravel(),
    scores.ravel())`` with the ignored (soft-only) pairs removed. Recall = TP / (number of
    hard pairs).

Soft ground truth in "single"/"vprbench": a query whose predicted match is a soft-only pair is
dropped (neither TP nor FP, and not in the recall denominator); ``curve.n_ignored`` counts
them. In recall@K, soft-only candidates are skipped in the ranking (they take no slot). A
query whose predicted index is ``-1`` ("no match", e.g. network flow's hidden node) is never a
predicted positive but stays in the "single" denominator.

Degenerate input: NaN/Inf scores, shape mismatches, empty inputs and ground truth without any
hard match raise :class:`~ganloc.exceptions.GanlocValueError` subclasses; wrong dtypes raise
``TypeError``. A "vprbench" curve with no correct query (or a "single" curve whose relevant
queries were all ignored) has recall 0 everywhere; a warning is logged on ``ganloc``'s logger.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

from ganloc import _core
from ganloc._logging import logger
from ganloc.exceptions import GanlocValueError, ParameterError, ShapeError

__all__ = [
    "EvalResult",
    "GroundTruth",
    "PRCurve",
    "Protocol",
    "auc_pr",
    "average_precision",
    "best_matches",
    "binary_pr_curve",
    "evaluate",
    "evaluate_matches",
    "extended_precision",
    "gt_from_bool",
    "gt_from_lists",
    "gt_from_tolerance",
    "max_f1",
    "pr_curve",
    "pr_from_matches",
    "recall_at_100_precision",
    "recall_at_k",
]

Protocol = Literal["single", "vprbench", "multi"]
_PROTOCOLS = ("single", "vprbench", "multi")
_I64 = npt.NDArray[np.int64]
_F64 = npt.NDArray[np.float64]


# --------------------------------------------------------------------------------------------
# Ground truth
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class GroundTruth:
    """Sparse hard and soft ground truth of a (Q, D) place-recognition problem.

    Row ``q`` of a pattern holds the sorted, unique database indices
    ``indices[indptr[q]:indptr[q + 1]]`` (CSR without values). Build it with
    :func:`gt_from_tolerance`, :func:`gt_from_bool` or :func:`gt_from_lists`.

    Attributes:
        n_queries: Q.
        n_db: D.
        hard_indptr: (Q + 1,) int64 row pointers of the hard matches.
        hard_indices: (nnz,) int64 database indices of the hard matches.
        soft_indptr: (Q + 1,) int64 row pointers of the soft matches (may overlap hard ones;
            a pair that is soft but not hard is ignored by every metric).
        soft_indices: (nnz_soft,) int64 database indices of the soft matches.
    """

    n_queries: int
    n_db: int
    hard_indptr: _I64
    hard_indices: _I64
    soft_indptr: _I64
    soft_indices: _I64

    @property
    def shape(self) -> tuple[int, int]:
        """(Q, D)."""
        return (self.n_queries, self.n_db)

    @property
    def n_hard_pairs(self) -> int:
        """Number of hard (query, database) matches."""
        return int(self.hard_indices.shape[0])

    @property
    def has_soft(self) -> bool:
        """Whether any soft pair is stored."""
        return bool(self.soft_indices.shape[0] > 0)

    @property
    def n_positive_queries(self) -> int:
        """Number of queries with at least one hard match."""
        return int(np.count_nonzero(np.diff(self.hard_indptr)))

    def positives(self, q: int) -> _I64:
        """Sorted hard-match database indices of query ``q``."""
        return self.hard_indices[self.hard_indptr[q]:self.hard_indptr[q + 1]]

    def soft(self, q: int) -> _I64:
        """Sorted soft-match database indices of query ``q``."""
        return self.soft_indices[self.soft_indptr[q]:self.soft_indptr[q + 1]]

    def to_dense(self, which: Literal["hard", "soft", "ignored"] = "hard") -> npt.NDArray[np.bool_]:
        """Dense (Q, D) boolean matrix of the hard, soft or ignored pairs.

        ``"ignored"`` = soft and not hard. Memory Q * D bytes.
        """
        def dense(indptr: _I64, indices: _I64) -> npt.NDArray[np.bool_]:
            m = np.zeros(self.shape, dtype=bool)
            rows = np.repeat(np.arange(self.n_queries), np.diff(indptr))
            m[rows, indices] = True
            return m
        if which == "hard":
            return dense(self.hard_indptr, self.hard_indices)
        if which == "soft":
            return dense(self.soft_indptr, self.soft_indices)
        if which == "ignored":
            return dense(self.soft_indptr, self.soft_indices) & ~dense(
                self.hard_indptr, self.hard_indices)
        raise ParameterError(f"which: must be 'hard', 'soft' or 'ignored', got {which!r}")

    def with_soft(self, soft: Union[GroundTruth, npt.ArrayLike]) -> GroundTruth:
        """A copy whose soft pattern also holds the pairs of ``soft``.

        ``soft`` is a GroundTruth (its hard *and* soft pairs are used) or a (Q, D) bool matrix.
        """
        other = soft if isinstance(soft, GroundTruth) else gt_from_bool(soft)
        if other.shape != self.shape:
            raise ShapeError(f"soft: must have shape {self.shape}, got {other.shape}")
        keys = np.union1d(np.union1d(self._pair_keys("soft"), other._pair_keys("hard")),
                          other._pair_keys("soft"))
        sp, si = self._csr_from_keys(keys)
        return dataclasses.replace(self, soft_indptr=sp, soft_indices=si)

    @property
    def n_ignored_pairs(self) -> int:
        """Number of soft pairs that are not hard (ignored by the metrics)."""
        soft = self._pair_keys("soft")
        both = np.intersect1d(soft, self._pair_keys("hard"), assume_unique=True)
        return int(soft.shape[0] - both.shape[0])

    def _pair_keys(self, which: Literal["hard", "soft"]) -> _I64:
        """Sorted ``q * n_db + j`` of the hard or soft pairs."""
        indptr, indices = ((self.hard_indptr, self.hard_indices) if which == "hard"
                           else (self.soft_indptr, self.soft_indices))
        rows = np.repeat(np.arange(self.n_queries, dtype=np.int64), np.diff(indptr))
        return rows * np.int64(self.n_db) + indices

    def _csr_from_keys(self, keys: _I64) -> tuple[_I64, _I64]:
        rows, cols = np.divmod(keys, np.int64(self.n_db))
        indptr = np.zeros(self.n_queries + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=self.n_queries), out=indptr[1:])
        return indptr, cols.astype(np.int64)

    def _core_args(self) -> tuple[int, int, _I64, _I64, _I64, _I64]:
        return (int(self.n_queries), int(self.n_db),
                np.ascontiguousarray(self.hard_indptr, dtype=np.int64),
                np.ascontiguousarray(self.hard_indices, dtype=np.int64),
                np.ascontiguousarray(self.soft_indptr, dtype=np.int64),
                np.ascontiguousarray(self.soft_indices, dtype=np.int64))

    def __repr__(self) -> str:
        return (f"GroundTruth(n_queries={self.n_queries}, n_db={self.n_db}, "
                f"hard_pairs={self.n_hard_pairs}, soft_pairs={int(self.soft_indices.shape[0])})")


def _csr_from_rows(rows: Sequence[npt.NDArray[Any]]) -> tuple[_I64, _I64]:
    counts = np.fromiter((len(r) for r in rows), dtype=np.int64, count=len(rows))
    indptr = np.zeros(len(rows) + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    indices = (np.concatenate([np.asarray(r, dtype=np.int64) for r in rows])
               if rows and indptr[-1] > 0 else np.zeros(0, dtype=np.int64))
    return indptr, indices


def _empty_csr(n_q: int) -> tuple[_I64, _I64]:
    return np.zeros(n_q + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)


def _check_count(x: Any, name: str, minimum: int) -> int:
    if isinstance(x, bool) or not isinstance(x, (int, np.integer)):
        raise TypeError(f"{name}: expected an integer, got {type(x).__name__}")
    if x < minimum:
        raise ParameterError(f"{name}: must be >= {minimum}, got {x}")
    return int(x)


def _band(centres: _I64, n_db: int, tol: int) -> tuple[_I64, _I64]:
    lo = np.maximum(centres - tol, 0)
    hi = np.minimum(centres + tol, n_db - 1)
    counts = np.maximum(hi - lo + 1, 0)
    indptr = np.zeros(len(centres) + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    total = int(indptr[-1])
    indices = np.arange(total, dtype=np.int64) - np.repeat(indptr[:-1] - lo, counts)
    return indptr, indices


def gt_from_tolerance(
    n_q: int,
    n_db: int,
    tolerance: int,
    *,
    query_indices: Optional[npt.ArrayLike] = None,
    soft_tolerance: Optional[int] = None,
) -> GroundTruth:
    """Ground truth of aligned sequences, with a frame tolerance.

    Query ``i`` matches database ``j`` when ``|j - c_i| <= tolerance``, with
    ``c_i = query_indices[i]`` (or ``i``).

    Args:
        n_q: Number of queries Q >= 1.
        n_db: Number of database entries D >= 1.
        tolerance: Hard tolerance in frames, >= 0 (0 = same index only; Nordland* uses 1,
            full Nordland often 10).
        query_indices: Optional (Q,) integer database position of each query, in [0, D)
            (for subsampled queries, e.g. every 5th frame: ``np.arange(Q) * 5``).
        soft_tolerance: Optional soft tolerance >= ``tolerance``: pairs with
            ``tolerance < |j - c_i| <= soft_tolerance`` are ignored by the metrics.

    Returns:
        The :class:`GroundTruth`; rows are clipped to [0, D).

    Raises:
        TypeError: Non-integer counts or ``query_indices``.
        ParameterError: Negative tolerances, ``soft_tolerance < tolerance``, counts < 1,
            ``query_indices`` outside [0, D).
        ShapeError: ``query_indices`` not of shape (Q,).

    Example:
        >>> gt = gt_from_tolerance(3, 5, 1)
        >>> gt.positives(0).tolist(), gt.positives(2).tolist()
        ([0, 1], [1, 2, 3])
    """
    n_q = _check_count(n_q, "n_q", 1)
    n_db = _check_count(n_db, "n_db", 1)
    tolerance = _check_count(tolerance, "tolerance", 0)
    if query_indices is None:
        centres = np.arange(n_q, dtype=np.int64)
    else:
        qi = np.asarray(query_indices)
        if qi.dtype.kind not in "iu":
            raise TypeError(f"query_indices: expected an integer array, got dtype {qi.dtype}")
        if qi.shape != (n_q,):
            raise ShapeError(f"query_indices: must have shape ({n_q},), got {qi.shape}")
        if qi.size and (qi.min() < 0 or qi.max() >= n_db):
            raise ParameterError(f"query_indices: values must lie in [0, {n_db}), got "
                                 f"[{qi.min()}, {qi.max()}]")
        centres = qi.astype(np.int64)
    hp, hi = _band(centres, n_db, tolerance)
    if soft_tolerance is None:
        sp, si = _empty_csr(n_q)
    else:
        soft_tolerance = _check_count(soft_tolerance, "soft_tolerance", 0)
        if soft_tolerance < tolerance:
            raise ParameterError(f"soft_tolerance: must be >= tolerance ({tolerance}), got "
                                 f"{soft_tolerance}")
        sp, si = _band(centres, n_db, soft_tolerance)
    return GroundTruth(n_q, n_db, hp, hi, sp, si)


def _as_bool_matrix(m: Any, name: str) -> npt.NDArray[np.bool_]:
    if m is None or isinstance(m, (str, bytes)):
        raise TypeError(f"{name}: expected a boolean (Q, D) array, got {type(m).__name__}")
    a = np.asarray(m)
    if a.dtype == np.bool_:
        pass
    elif a.dtype.kind in "iu":
        if a.size and not np.isin(a, (0, 1)).all():
            raise TypeError(f"{name}: integer ground truth must hold only 0 and 1")
        a = a.astype(bool)
    else:
        raise TypeError(f"{name}: expected dtype bool (or 0/1 integers), got {a.dtype}")
    if a.ndim != 2:
        raise ShapeError(f"{name}: expected a 2-D (Q, D) array, got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0:
        raise ShapeError(f"{name}: must be non-empty, got shape {a.shape}")
    return a


def _csr_from_bool(a: npt.NDArray[np.bool_]) -> tuple[_I64, _I64]:
    rows, cols = np.nonzero(a)
    indptr = np.zeros(a.shape[0] + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=a.shape[0]), out=indptr[1:])
    return indptr, cols.astype(np.int64)


def gt_from_bool(matrix: npt.ArrayLike, soft: Optional[npt.ArrayLike] = None) -> GroundTruth:
    """Ground truth from a dense (Q, D) boolean matrix (VPR_Tutorial's ``GThard``).

    Args:
        matrix: (Q, D) bool (or 0/1 integer) array; ``True`` = hard match.
        soft: Optional (Q, D) bool array of soft matches (``GTsoft``); soft-only pairs are
            ignored by the metrics.

    Returns:
        The :class:`GroundTruth`.

    Raises:
        TypeError: Not boolean / 0-1 data.
        ShapeError: Not 2-D, empty, or ``soft`` of another shape.
    """
    a = _as_bool_matrix(matrix, "matrix")
    hp, hi = _csr_from_bool(a)
    if soft is None:
        sp, si = _empty_csr(a.shape[0])
    else:
        s = _as_bool_matrix(soft, "soft")
        if s.shape != a.shape:
            raise ShapeError(f"soft: must have the shape of matrix {a.shape}, got {s.shape}")
        sp, si = _csr_from_bool(s)
    return GroundTruth(a.shape[0], a.shape[1], hp, hi, sp, si)


def _rows_from_lists(lists: Any, n_db: int, name: str) -> list[_I64]:
    if isinstance(lists, (str, bytes)) or not isinstance(lists, Iterable):
        raise TypeError(f"{name}: expected a sequence of per-query index lists, got "
                        f"{type(lists).__name__}")
    rows = []
    for q, r in enumerate(lists):
        a = np.asarray(r if r is not None else [])
        if a.size == 0:
            rows.append(np.zeros(0, dtype=np.int64))
            continue
        if a.dtype.kind not in "iu":
            raise TypeError(f"{name}[{q}]: expected integer database indices, got dtype {a.dtype}")
        a = np.unique(a.astype(np.int64).ravel())
        if a[0] < 0 or a[-1] >= n_db:
            raise ParameterError(f"{name}[{q}]: indices must lie in [0, {n_db}), got "
                                 f"[{a[0]}, {a[-1]}]")
        rows.append(a)
    return rows


def gt_from_lists(
    lists: Sequence[Iterable[int]],
    n_db: int,
    soft: Optional[Sequence[Iterable[int]]] = None,
) -> GroundTruth:
    """Ground truth from per-query lists of matching database indices (sparse).

    VPR-Bench's ``ground_truth_new.npy`` holds ``[query_index, [indices...]]`` rows: pass
    ``[row[1] for row in gt]``.

    Args:
        lists: Q iterables of database indices (duplicates removed, any order; empty = no
            match).
        n_db: Number of database entries D >= 1.
        soft: Optional Q iterables of soft-match indices.

    Returns:
        The :class:`GroundTruth`.

    Raises:
        TypeError: Not a sequence of integer lists.
        ParameterError: An index outside [0, D).
        ShapeError: No queries, or ``soft`` of another length.
    """
    n_db = _check_count(n_db, "n_db", 1)
    rows = _rows_from_lists(lists, n_db, "lists")
    if not rows:
        raise ShapeError("lists: needs at least one query")
    hp, hi = _csr_from_rows(rows)
    if soft is None:
        sp, si = _empty_csr(len(rows))
    else:
        srows = _rows_from_lists(soft, n_db, "soft")
        if len(srows) != len(rows):
            raise ShapeError(f"soft: has {len(srows)} queries but lists has {len(rows)}")
        sp, si = _csr_from_rows(srows)
    return GroundTruth(len(rows), n_db, hp, hi, sp, si)


# --------------------------------------------------------------------------------------------
# Curves
# --------------------------------------------------------------------------------------------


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
    if a.ndim != ndim:
        raise ShapeError(f"{name}: expected a {ndim}-D array, got shape {a.shape}")
    if a.size == 0:
        raise ShapeError(f"{name}: must be non-empty, got shape {a.shape}")
    if not a.dtype.isnative:
        a = a.astype(a.dtype.newbyteorder("="))
    return np.ascontiguousarray(a)


def _resolve_gt(gt: Any, soft: Any, shape: Optional[tuple[int, int]]) -> GroundTruth:
    if isinstance(gt, GroundTruth):
        g = gt if soft is None else gt.with_soft(soft)
    else:
        g = gt_from_bool(gt, None if isinstance(soft, GroundTruth) else soft)
        if isinstance(soft, GroundTruth):
            g = g.with_soft(soft)
    if shape is not None and g.shape != shape:
        raise ShapeError(f"gt: has shape {g.shape} but scores has shape {shape}")
    if g.n_hard_pairs == 0:
        raise GanlocValueError("gt: has no hard matches, so recall is undefined")
    return g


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
    scan = _core.pr_scan_rows(s, None, higher_is_better=bool(higher_is_better), threads=threads)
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
    if bi.ndim != 1:
        raise ShapeError(f"best_index: expected shape (Q,), got {bi.shape}")
    if cf.shape != bi.shape:
        raise ShapeError(f"confidence: must have the shape of best_index {bi.shape}, "
                         f"got {cf.shape}")
    g = _resolve_gt(gt, soft, None)
    # uint64 goes to the core as is: its values beyond int64 are errors, not "no match".
    idx: Union[_I64, npt.NDArray[np.uint64]] = (
        np.ascontiguousarray(bi, dtype=np.uint64) if bi.dtype.kind == "u" and bi.dtype.itemsize == 8
        else np.ascontiguousarray(bi, dtype=np.int64))
    raw = _core.pr_matches_curve(
        idx, np.ascontiguousarray(cf, dtype=np.float64),
        g._core_args(), higher_is_better=bool(higher_is_better), protocol=protocol)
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
    s = _as_scores(scores, "scores", 2)
    g = _resolve_gt(gt, soft, s.shape)
    if protocol == "multi":
        raw = _core.pr_multi_curve(s, g._core_args(), higher_is_better=bool(higher_is_better),
                                   binned=binned, threads=threads)
        n_ign = g.n_ignored_pairs if g.has_soft else 0
        return _make_curve(raw, "multi", higher_is_better, n_ignored=n_ign)
    if binned is not None:
        raise ParameterError(f"binned: only the 'multi' protocol is binned (protocol={protocol!r} "
                             f"sweeps one score per query)")
    scan = _core.pr_scan_rows(s, None, higher_is_better=bool(higher_is_better), threads=threads)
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
    raw = _core.pr_binary_curve(s, np.ascontiguousarray(y),
                                higher_is_better=bool(higher_is_better), binned=binned,
                                threads=threads)
    return _make_curve(raw, "binary", higher_is_better)


# --------------------------------------------------------------------------------------------
# Scalars
# --------------------------------------------------------------------------------------------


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
    s = _as_scores(scores, "scores", 2)
    g = _resolve_gt(gt, soft, s.shape)
    scan = _core.pr_scan_rows(s, g._core_args(), higher_is_better=bool(higher_is_better),
                              threads=threads)
    return _recall_from_ranks(scan.rank, k)


# --------------------------------------------------------------------------------------------
# One-call evaluation
# --------------------------------------------------------------------------------------------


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
    s = _as_scores(scores, "scores", 2)
    g = _resolve_gt(gt, soft, s.shape)
    scan = _core.pr_scan_rows(s, g._core_args(), higher_is_better=bool(higher_is_better),
                              threads=threads)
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
