"""Global-descriptor matching: blocked cosine scores and top-K against brute force."""

from __future__ import annotations

import numpy as np
import pytest
from ganloc.evaluation.retrieval import cosine_scores, top_k
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError


def _unit(rng, n, d):
    x = rng.standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_cosine_scores_blocked_equals_brute(rng):
    q, db = _unit(rng, 37, 16), _unit(rng, 53, 16)
    ref = q.astype(np.float64) @ db.astype(np.float64).T
    for block in (1, 5, 4096):
        s = cosine_scores(q, db, block=block)
        assert s.dtype == np.float32 and s.shape == (37, 53)
        np.testing.assert_allclose(s, ref, atol=1e-6)


@pytest.mark.parametrize("k,qb,dbb", [(1, 7, 11), (5, 3, 4), (53, 100, 100), (10, 1, 53)])
def test_top_k_equals_full_sort(rng, k, qb, dbb):
    q, db = _unit(rng, 29, 8), _unit(rng, 53, 8)
    full = q.astype(np.float64) @ db.astype(np.float64).T
    idx, val = top_k(q, db, k, query_block=qb, db_block=dbb)
    want = np.argsort(-full, axis=1, kind="stable")[:, :k]
    np.testing.assert_array_equal(idx, want)
    np.testing.assert_allclose(val, np.take_along_axis(full, want, axis=1), atol=1e-6)


def test_top_k_ties_lower_index_first():
    db = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [1.0, 0.0]], np.float32)
    idx, _ = top_k(np.array([[1.0, 0.0]], np.float32), db, 3, db_block=1)
    np.testing.assert_array_equal(idx, [[0, 2, 3]])


def test_bad_descriptors(rng):
    q = _unit(rng, 3, 4)
    with pytest.raises(TypeError, match="float32"):
        cosine_scores(q.astype(np.int32), q)
    with pytest.raises(TypeError, match=r"\(N, dim\)"):
        cosine_scores(q[None], q)
    with pytest.raises(TypeError, match="numpy array"):
        cosine_scores(q.tolist(), q)
    with pytest.raises(ShapeError, match="dimensions differ"):
        cosine_scores(q, _unit(rng, 3, 5))
    with pytest.raises(ShapeError, match="empty"):
        cosine_scores(q[:0], q)
    bad = q.copy()
    bad[1, 2] = np.nan
    with pytest.raises(NonFiniteError, match="database"):
        top_k(q, bad, 1)
    with pytest.raises(ParameterError, match="k: expected an int in 1..3"):
        top_k(q, q, 4)
    with pytest.raises(ParameterError, match="block"):
        cosine_scores(q, q, block=0)
