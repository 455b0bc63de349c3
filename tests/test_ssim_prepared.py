"""ganloc.prepare_database / ganloc.score_prepared: a database packed once, scored many times."""

from __future__ import annotations

import ganloc
import numpy as np
import pytest
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError
from hypothesis import given, settings
from hypothesis import strategies as st


def _maps(n: int, h: int = 20, w: int = 18, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n, h, w), dtype=np.float32)


@pytest.mark.parametrize("options", [{}, {"window": "uniform", "normalize": False},
                                      {"data_range": 4.0, "k2": 0.05}])
def test_equals_score_matrix_bit_for_bit(options):
    q, db = _maps(3, seed=1), _maps(21, seed=2)
    db[4] = 0.5  # a constant map
    prepared = ganloc.prepare_database(db, **options)
    assert prepared.dtype == np.uint32 and prepared.shape[0] == 21
    np.testing.assert_array_equal(ganloc.score_prepared(q, prepared, **options),
                                  ganloc.score_matrix(q, db, **options))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(0, 19), max_size=40), st.integers(1, 3))
def test_rows_select_in_order(rows, nq):
    db = _maps(20, 16, 16, seed=3)
    q = _maps(nq, 16, 16, seed=4)
    prepared = ganloc.prepare_database(db)
    got = ganloc.score_prepared(q, prepared, rows=np.array(rows, np.int64))
    assert got.shape == (nq, len(rows))
    if rows:
        want = ganloc.score_matrix(q, db[rows])
        if len(rows) >= nq:  # score_matrix keeps the roles: the same arithmetic
            np.testing.assert_array_equal(got, want)
        else:  # score_matrix swaps the roles (fewer maps than queries): rounding apart
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_memmapped_rows_and_out(tmp_path):
    db = _maps(9, seed=5)
    n_words = ganloc.prepare_database(db[:1]).shape[1]
    mm = np.lib.format.open_memmap(tmp_path / "p.npy", "w+", np.uint32, (9, n_words))
    assert ganloc.prepare_database(db, out=mm) is mm
    mm.flush()
    loaded = np.load(tmp_path / "p.npy", mmap_mode="r")
    out = np.empty((2, 3), np.float32)
    assert ganloc.score_prepared(db[:2], loaded, rows=[8, 0, 1], out=out) is out
    np.testing.assert_array_equal(out, ganloc.score_matrix(db[:2], db[[8, 0, 1]]))


def test_refusals():
    db = _maps(4, 16, 16)
    prepared = ganloc.prepare_database(db)
    q = db[:2]
    with pytest.raises(ParameterError, match="db: row 0 was prepared with other SSIM options"):
        ganloc.score_prepared(q, prepared, k2=0.05)
    with pytest.raises(ShapeError, match="db: rows of"):
        ganloc.score_prepared(_maps(1, 16, 17), prepared)
    with pytest.raises(ShapeError, match="rows: index 4 is out of range"):
        ganloc.score_prepared(q, prepared, rows=[0, 4])
    with pytest.raises(ShapeError, match="rows: index -1 is negative"):
        ganloc.score_prepared(q, prepared, rows=[-1])
    with pytest.raises(TypeError, match="rows: expected integer"):
        ganloc.score_prepared(q, prepared, rows=[0.5])
    with pytest.raises(TypeError, match="db: expected the uint32 array"):
        ganloc.score_prepared(q, prepared.astype(np.int64))
    with pytest.raises(ShapeError, match="out: must have shape"):
        ganloc.score_prepared(q, prepared, out=np.empty((2, 3), np.float32))
    with pytest.raises(ShapeError, match="out: must have shape"):
        ganloc.prepare_database(db, out=np.empty((4, 3), np.uint32))
    bad = q.copy()
    bad[0, 1, 1] = np.inf
    with pytest.raises(NonFiniteError, match="q"):
        ganloc.score_prepared(bad, prepared)
    assert ganloc.score_prepared(q, prepared, rows=[]).shape == (2, 0)


def test_normalize_must_be_a_bool_as_in_score_matrix():
    db = _maps(2, 16, 16)
    with pytest.raises(TypeError, match="normalize"):
        ganloc.prepare_database(db, normalize="no")
    with pytest.raises(TypeError, match="normalize"):
        ganloc.score_prepared(db, ganloc.prepare_database(db), normalize="no")
