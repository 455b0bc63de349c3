"""Ground truth of a place-recognition problem: :class:`GroundTruth` and its builders.

Hard matches must be found, soft matches may match (a soft-only pair is ignored by every
metric); see :mod:`ganloc.evaluation.metrics` for the conventions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from typing import Any, Literal, Optional, Protocol, Union

import numpy as np
import numpy.typing as npt

from ganloc import _core
from ganloc.exceptions import GanlocValueError, ParameterError, ShapeError, check_int, check_ndim

__all__ = [
    "GroundTruth",
    "RouteGroundTruth",
    "gt_from_bool",
    "gt_from_lists",
    "gt_from_route",
    "gt_from_tolerance",
]

_I64 = npt.NDArray[np.int64]
_F64 = npt.NDArray[np.float64]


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

    def _core_args(self) -> _core.GroundTruth:
        """This ground truth as the core takes it (its CSR arrays, contiguous int64)."""
        return _core.GroundTruth(int(self.n_queries), int(self.n_db),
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


def _band(centres: _I64, n_db: int, tol: int) -> tuple[_I64, _I64]:
    lo = np.maximum(centres - tol, 0)
    hi = np.minimum(centres + tol, n_db - 1)
    counts = np.maximum(hi - lo + 1, 0)
    indptr = np.zeros(len(centres) + 1, dtype=np.int64)
    np.cumsum(counts, out=indptr[1:])
    total = int(indptr[-1])
    indices = np.arange(total, dtype=np.int64) - np.repeat(indptr[:-1] - lo, counts)
    return indptr, indices


#: The most queries / database entries a ground truth may have (an int32 count).
_MAX_COUNT = 2**31 - 1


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
    n_q = check_int(n_q, "n_q", 1, _MAX_COUNT)
    n_db = check_int(n_db, "n_db", 1, _MAX_COUNT)
    tolerance = check_int(tolerance, "tolerance", 0)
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
    # a tolerance of D or more matches every pair: clamped (no overflow of huge values)
    hp, hi = _band(centres, n_db, min(tolerance, n_db))
    if soft_tolerance is None:
        sp, si = _empty_csr(n_q)
    else:
        soft_tolerance = check_int(soft_tolerance, "soft_tolerance", 0)
        if soft_tolerance < tolerance:
            raise ParameterError(f"soft_tolerance: must be >= tolerance ({tolerance}), got "
                                 f"{soft_tolerance}")
        sp, si = _band(centres, n_db, min(soft_tolerance, n_db))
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
    check_ndim(a, name, 2, "(Q, D)")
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
    n_db = check_int(n_db, "n_db", 1)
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



class RouteGroundTruth(Protocol):
    """What :func:`gt_from_route` reads of a route (:class:`ganloc.data.Route` has it)."""

    def ground_truth(self, query_condition: str, db_condition: str,
                     tolerance: float | None = None, *, query_indices: Any = None,
                     db_indices: Any = None) -> list[np.ndarray]:
        """Positive database indices of every query."""

    def indices(self, condition: str, indices: Any = None) -> np.ndarray:
        """The image indices of ``condition`` that ``indices`` selects."""


def gt_from_route(route: RouteGroundTruth, query_condition: str, db_condition: str,
                  tolerance: float | None = None, *, query_indices: Any = None,
                  db_indices: Any = None, soft_tolerance: float | None = None) -> GroundTruth:
    """Ground truth of a route's query and database conditions (for :func:`pr_curve`).

    Args:
        route: A :class:`ganloc.data.Route` (anything with its ``ground_truth`` and
            ``indices``).
        query_condition: Condition of the queries.
        db_condition: Condition of the database.
        tolerance: Frames or metres (the route's ``gt_mode``); default the route's.
        query_indices: Subset of query images (default all).
        db_indices: Subset of database images (default all).
        soft_tolerance: Optional tolerance >= ``tolerance``: the pairs between the two are
            soft (ignored by the metrics).

    Returns:
        The :class:`GroundTruth` (rows: the selected queries; columns: the selected
        database images).
    """
    kw = {"query_indices": query_indices, "db_indices": db_indices}
    hard = route.ground_truth(query_condition, db_condition, tolerance, **kw)
    n_db = route.indices(db_condition, db_indices).size
    soft = None
    if soft_tolerance is not None:
        soft = route.ground_truth(query_condition, db_condition, soft_tolerance, **kw)
    return gt_from_lists(hard, n_db, soft)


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
