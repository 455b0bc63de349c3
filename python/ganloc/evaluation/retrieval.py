"""Matching global descriptors (NetVLAD): cosine score matrices and top-K, in bounded memory.

Descriptors are rows of unit-norm float32 vectors, so the cosine similarity is a dot product.
:func:`cosine_scores` gives the (Q, D) score matrix every method hands to
:func:`ganloc.evaluation.metrics.evaluate`; :func:`top_k` gives each query's K best database
entries without ever holding the (Q, D) matrix: blocks of ``query_block x db_block``
products are merged into a running top-K, so memory is
``O(query_block * (db_block + K))`` whatever the database size.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_ndim

__all__ = ["check_descriptors", "cosine_scores", "top_k"]


def check_descriptors(x: Any, name: str) -> np.ndarray:
    """A (N, dim) float32 C-contiguous copy-free view of descriptors.

    Raises:
        TypeError: Not a numpy array or not float32/float64.
        DimensionError: Not 2-D (a TypeError and a ShapeError).
        ShapeError: No rows or no columns.
        NonFiniteError: NaN / Inf values.
    """
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{name}: expected a numpy array, got {type(x).__name__}")
    if x.dtype not in (np.float32, np.float64):
        raise TypeError(f"{name}: expected float32 or float64 descriptors, got {x.dtype}")
    check_ndim(x, name, 2, "(N, dim)")
    if x.shape[0] == 0 or x.shape[1] == 0:
        raise ShapeError(f"{name}: empty descriptor array {x.shape}")
    a = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(a).all():
        raise NonFiniteError(f"{name}: descriptors contain NaN or Inf")
    return a


def _pair(queries: Any, database: Any) -> tuple[np.ndarray, np.ndarray]:
    q = check_descriptors(queries, "queries")
    db = check_descriptors(database, "database")
    if q.shape[1] != db.shape[1]:
        raise ShapeError(f"queries / database: descriptor dimensions differ ({q.shape[1]} vs "
                         f"{db.shape[1]})")
    return q, db


def _block(v: Any, name: str) -> int:
    if not isinstance(v, int) or isinstance(v, bool) or v < 1:
        raise ParameterError(f"{name}: expected a positive int, got {v!r}")
    return v


def cosine_scores(queries: Any, database: Any, *, block: int = 4096) -> np.ndarray:
    """The (Q, D) dot products of query and database descriptors (cosines for unit rows).

    Args:
        queries: (Q, dim) float32 descriptors.
        database: (D, dim) float32 descriptors.
        block: Query rows per matrix product (bounds the temporaries to ``block x D``).

    Returns:
        (Q, D) float32 scores, higher is better.
    """
    q, db = _pair(queries, database)
    b = _block(block, "block")
    out = np.empty((q.shape[0], db.shape[0]), np.float32)
    for s in range(0, q.shape[0], b):
        np.matmul(q[s:s + b], db.T, out=out[s:s + b])
    return out


def top_k(queries: Any, database: Any, k: int, *, query_block: int = 1024,
          db_block: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """Each query's ``k`` highest-scoring database entries, by blocked matrix products.

    Args:
        queries: (Q, dim) float32 descriptors.
        database: (D, dim) float32 descriptors.
        k: Entries per query (at most D).
        query_block: Query rows per block.
        db_block: Database rows per block.

    Returns:
        ``(indices, scores)``: (Q, k) int64 database indices and their (Q, k) float32
        scores, best first (equal scores: the lower index first; which of several entries
        tied at the k-th score are kept is unspecified).

    Raises:
        ParameterError: ``k`` not in 1..D or a bad block size.
    """
    q, db = _pair(queries, database)
    if not isinstance(k, int) or isinstance(k, bool) or not 1 <= k <= db.shape[0]:
        raise ParameterError(f"k: expected an int in 1..{db.shape[0]}, got {k!r}")
    bq, bd = _block(query_block, "query_block"), _block(db_block, "db_block")
    idx = np.empty((q.shape[0], k), np.int64)
    val = np.empty((q.shape[0], k), np.float32)
    for s in range(0, q.shape[0], bq):
        qb = q[s:s + bq]
        best_v = np.full((qb.shape[0], 0), -np.inf, np.float32)
        best_i = np.zeros((qb.shape[0], 0), np.int64)
        for t in range(0, db.shape[0], bd):
            sc = qb @ db[t:t + bd].T
            cand_v = np.concatenate([best_v, sc], axis=1)
            cand_i = np.concatenate([best_i, np.broadcast_to(
                np.arange(t, t + sc.shape[1], dtype=np.int64), sc.shape)], axis=1)
            kk = min(k, cand_v.shape[1])
            if cand_v.shape[1] > kk:
                part = np.argpartition(-cand_v, kk - 1, axis=1)[:, :kk]
                cand_v = np.take_along_axis(cand_v, part, axis=1)
                cand_i = np.take_along_axis(cand_i, part, axis=1)
            order = np.lexsort((cand_i, -cand_v), axis=1)  # score descending, index ascending
            best_v = np.take_along_axis(cand_v, order, axis=1)
            best_i = np.take_along_axis(cand_i, order, axis=1)
        idx[s:s + bq], val[s:s + bq] = best_i, best_v
    return idx, val
