"""SeqSLAM: the Rust path against the plain NumPy OpenSeqSLAM transcription.

The reference lives in tests/seqslam_reference.py.
"""

from __future__ import annotations

import sys
from pathlib import Path

import ganloc
import numpy as np
import pytest
from ganloc.evaluation import metrics
from ganloc.evaluation import seqslam as ss
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError
from hypothesis import given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent))
import seqslam_reference as ref  # noqa: E402
from conftest import load_nordland  # noqa: E402

# ---------------------------------------------------------------- patch normalisation


def test_patch_normalize_matches_reference_and_hand_case(rng: np.random.Generator) -> None:
    imgs = rng.integers(0, 256, (3, 32, 64), dtype=np.uint8)
    got = ss.patch_normalize(imgs)
    want = np.stack([ref.patch_normalize(im) for im in imgs])
    np.testing.assert_array_equal(got, want)
    # Mode 0 and partial edge patches (37 x 21 with 8 x 8 patches).
    odd = rng.integers(0, 256, (2, 37, 21), dtype=np.uint8)
    np.testing.assert_array_equal(ss.patch_normalize(odd, 8, 0),
                                  np.stack([ref.patch_normalize(im, 8, 0) for im in odd]))
    np.testing.assert_array_equal(ss.patch_normalize(odd, 8, 1),
                                  np.stack([ref.patch_normalize(im, 8, 1) for im in odd]))
    # Hand case: a 2x2 patch [0, 0, 0, 4]: mean 1, std (ddof 1) 2 -> z = -0.5, -0.5, -0.5,
    # 1.5 -> MATLAB round -> -1, -1, -1, 2 -> 126, 126, 126, 129.
    hand = np.array([[[0, 0], [0, 4]]], dtype=np.uint8)
    np.testing.assert_array_equal(ss.patch_normalize(hand, 2)[0], [[126, 126], [126, 129]])


def test_flat_patches_do_not_give_nan() -> None:
    flat = np.full((2, 32, 64), 77, dtype=np.uint8)
    flat[1, :8, :8] = 200
    out = ss.patch_normalize(flat)
    assert out.dtype == np.uint8 and (out == 127).all()
    assert (ss.patch_normalize(flat, 8, 0) == 0).all()
    # The whole pipeline on constant images stays finite.
    m = ss.seqslam(np.zeros((12, 32, 64), np.uint8), np.zeros((30, 32, 64), np.uint8), ds=4)
    assert np.isfinite(m.ratio).all() and np.isfinite(m.score).all()


# ---------------------------------------------------------------- difference matrix


def test_sad_matrix_exact_for_uint8_and_close_for_float(rng: np.random.Generator) -> None:
    q = rng.integers(0, 256, (7, 32, 64), dtype=np.uint8)
    db = rng.integers(0, 256, (11, 32, 64), dtype=np.uint8)
    got = ss.sad_matrix(q, db)
    want = ref.difference_matrix(db, q).T
    assert got.dtype == np.float32 and got.shape == (7, 11)
    np.testing.assert_array_equal(got, want.astype(np.float32))
    gf = ss.sad_matrix(q.astype(np.float64) / 255, db.astype(np.float32) / 255)
    np.testing.assert_allclose(gf, want / 255, rtol=1e-5)
    assert np.array_equal(ss.sad_matrix(q, db, threads=1), ss.sad_matrix(q, db, threads=2))
    assert ss.sad_matrix(q[0], db).shape == (1, 11)


def test_sad_matrix_bad_input() -> None:
    a = np.zeros((2, 8, 8), np.float32)
    with pytest.raises(ShapeError, match="db"):
        ss.sad_matrix(a, np.zeros((2, 8, 9), np.float32))
    bad = a.copy()
    bad[1, 2, 3] = np.nan
    with pytest.raises(NonFiniteError, match="q"):
        ss.sad_matrix(bad, a)
    with pytest.raises(TypeError, match="q"):
        ss.sad_matrix(np.zeros((2, 8, 8), bool), a)
    with pytest.raises(TypeError, match="db"):
        ss.sad_matrix(a, np.zeros((2, 2, 8, 8), np.float32))
    with pytest.raises(ParameterError, match="threads"):
        ss.sad_matrix(a, a, threads=0)


# ---------------------------------------------------------------- contrast enhancement


def test_enhance_contrast_matches_reference(rng: np.random.Generator) -> None:
    m = rng.random((9, 40)) * 30
    got = ss.enhance_contrast(m, 10)
    want = ref.contrast_enhancement(m.T, 10).T
    np.testing.assert_allclose(got, want, atol=2e-5)
    assert got.min() == 0.0
    # overwrite=True works in place on float32 input, otherwise the input is untouched.
    m32 = m.astype(np.float32)
    keep = m32.copy()
    ss.enhance_contrast(m32, 10)
    assert np.array_equal(m32, keep)
    out = ss.enhance_contrast(m32, 10, overwrite=True)
    assert out is m32


def test_enhance_contrast_flat_windows_and_errors() -> None:
    flat = np.ones((3, 20), np.float32)
    flat[0, 5] = 2.0
    out = ss.enhance_contrast(flat, 4)
    assert np.isfinite(out).all()
    with pytest.raises(ParameterError, match="r"):
        ss.enhance_contrast(flat, 1)
    bad = flat.copy()
    bad[1, 1] = np.inf
    with pytest.raises(NonFiniteError, match="diff"):
        ss.enhance_contrast(bad, 10)
    with pytest.raises(TypeError, match="diff"):
        ss.enhance_contrast(np.ones(5), 10)


# ---------------------------------------------------------------- search


def _rust_vs_reference(dd_ref: np.ndarray, ds: int, r_window: int = 10) -> None:
    """dd_ref is (R, Q) as in MATLAB; compare the interior queries."""
    want = ref.find_matches(dd_ref, ds=ds, r_window=r_window)
    got = ss.seqslam_search(dd_ref.T.astype(np.float32), ds=ds, r_window=r_window, border="skip")
    inside = ~np.isnan(want[:, 0])
    np.testing.assert_array_equal(got.valid, inside)
    np.testing.assert_array_equal(got.best_index[inside], want[inside, 0].astype(np.int64))
    np.testing.assert_allclose(got.ratio[inside], want[inside, 1], rtol=1e-5, atol=1e-6)
    assert (got.best_index[~inside] == -1).all()


def test_search_matches_openseqslam_reference_on_random_data(rng: np.random.Generator) -> None:
    for ds, (nr, nq) in [(10, (120, 40)), (4, (60, 25)), (6, (80, 7))]:
        dd = ref.contrast_enhancement(rng.random((nr, nq)), 10)
        _rust_vs_reference(dd, ds)
    # r_window 0: the ratio is the best over every other start.
    _rust_vs_reference(ref.contrast_enhancement(rng.random((50, 30)), 10), 10, r_window=0)


def test_search_matches_vectorised_reference(rng: np.random.Generator) -> None:
    """Against the whole-matrix NumPy formulation (the benchmark peer); the Rust kernel adds
    the same float32 terms in another order (shared trie prefixes, diagonal blocks)."""
    for ds, v in [(10, ss.seqslam_velocities(10, 0.8, 1.2)),
                  (15, ss.seqslam_velocities(15, 0.8, 1.2, 0.1)), (8, [0.5, 1.0, 2.0])]:
        dd = ss.enhance_contrast(rng.random((70, 300)), 10)
        bi, best, ratio = ref.search_vectorised(dd, ds, np.array(v), 10)
        got = ss.seqslam_search(dd, ds=ds, velocities=v, border="skip")
        sl = slice(ds // 2, 70 - (ds - ds // 2))
        np.testing.assert_array_equal(got.best_index[sl], bi)
        np.testing.assert_allclose(got.score[sl], best, rtol=2e-6)
        np.testing.assert_allclose(got.ratio[sl], ratio, rtol=1e-5)


def _brute(dd: np.ndarray, q: int, c0: int, c1: int, vel: list[float], hw: int
           ) -> tuple[int, float, float]:
    nd = dd.shape[1]
    score = np.full(nd, np.inf)
    for s in range(nd):
        for v in vel:
            js = s + np.floor(np.arange(c1 - c0 + 1) * v).astype(int)
            if js[-1] < nd:
                score[s] = min(score[s], dd[np.arange(c0, c1 + 1), js].astype(np.float64).sum())
    sb = int(np.argmin(score))
    out = np.r_[score[:max(0, sb - hw)], score[sb + hw + 1:]]
    second = out.min() if out.size else np.inf
    return min(sb + q - c0, nd - 1), score[sb], 0.0 if np.isinf(second) else score[sb] / second


@pytest.mark.parametrize("window", ["centred", "causal"])
def test_truncated_borders_and_causal_window_match_brute_force(
        rng: np.random.Generator, window: str) -> None:
    dd = rng.random((18, 45)).astype(np.float32)
    ds = 6
    vel = ss.seqslam_velocities(ds, 0.8, 1.2)
    got = ss.seqslam_search(dd, ds=ds, window=window, r_window=6, return_scores=True)
    back, fwd = (ds // 2, ds - ds // 2) if window == "centred" else (ds, 0)
    assert got.valid.all() and np.isfinite(got.ratio).all()
    for q in range(18):
        c0, c1 = max(0, q - back), min(17, q + fwd)
        idx, best, ratio = _brute(dd, q, c0, c1, vel, 3)
        assert got.best_index[q] == idx
        assert got.length[q] == c1 - c0 + 1
        assert got.score[q] == pytest.approx(best, rel=1e-5)
        assert got.ratio[q] == pytest.approx(ratio, rel=1e-5, abs=1e-7)
        assert np.argmin(got.scores[q]) == got.best_index[q]
    assert np.isfinite(got.score_matrix()).all()


def test_search_options_and_errors(rng: np.random.Generator) -> None:
    dd = rng.random((30, 60)).astype(np.float32)
    a = ss.seqslam_search(dd, threads=1)
    b = ss.seqslam_search(dd, threads=2)
    assert np.array_equal(a.best_index, b.best_index) and np.array_equal(a.ratio, b.ratio)
    assert ss.seqslam_velocities(15, 0.8, 1.2, 0.1) == pytest.approx([0.8, 0.9, 1.0, 1.1, 1.2])
    assert len(ss.seqslam_velocities(15, 0.8, 1.2)) == 7
    v = ss.seqslam_search(dd, velocities=[1.0])
    assert set(v.velocity.tolist()) == {1.0}
    with pytest.raises(ShapeError, match="database"):
        ss.seqslam_search(dd[:, :5])
    with pytest.raises(ParameterError, match="window"):
        ss.seqslam_search(dd, window="sideways")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="border"):
        ss.seqslam_search(dd, border="drop")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="vmax"):
        ss.seqslam_search(dd, vmin=1.2, vmax=0.8)
    with pytest.raises(ParameterError, match="velocities"):
        ss.seqslam_search(dd, velocities=[-1.0])
    bad = dd.copy()
    bad[2, 2] = np.nan
    with pytest.raises(NonFiniteError):
        ss.seqslam_search(bad)
    with pytest.raises(TypeError, match="ds"):
        ss.seqslam_search(dd, ds=2.5)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="scores"):
        a.score_matrix()


def test_huge_integer_options_are_parameter_errors(rng: np.random.Generator) -> None:
    """Issue 16.11: ``ds=10**30`` was a bare OverflowError."""
    dd = rng.random((20, 20)).astype(np.float32)
    with pytest.raises(ParameterError, match="ds: must be a non-negative integer"):
        ss.seqslam_search(dd, ds=10**30)
    with pytest.raises(ParameterError, match="r_window: must be a non-negative integer"):
        ss.seqslam_search(dd, ds=4, r_window=10**30)
    with pytest.raises(ParameterError, match="r: must be a non-negative integer"):
        ss.enhance_contrast(dd, 10**30)
    with pytest.raises(ParameterError, match="threads: must be an integer in 1"):
        ss.sad_matrix(dd[None], dd[None], threads=10**30)


@settings(max_examples=25, deadline=None)
@given(st.integers(1, 25), st.integers(14, 60), st.integers(0, 8), st.integers(0, 12),
       st.sampled_from(["centred", "causal"]), st.integers(0, 2**31 - 1))
def test_search_properties(nq: int, nd: int, ds: int, rw: int, window: str, seed: int) -> None:
    dd = np.random.default_rng(seed).random((nq, nd)).astype(np.float32)
    m = ss.seqslam_search(dd, ds=ds, r_window=rw, window=window)  # type: ignore[arg-type]
    assert m.valid.all()
    assert ((m.best_index >= 0) & (m.best_index < nd)).all()
    assert np.isfinite(m.ratio).all() and ((m.ratio >= 0) & (m.ratio <= 1)).all()
    assert np.isfinite(m.score).all()


# ---------------------------------------------------------------- pipeline and metrics


def test_pipeline_presets_and_metrics(rng: np.random.Generator) -> None:
    db = rng.integers(0, 256, (80, 32, 64), dtype=np.uint8)
    noise = rng.integers(-40, 41, (50, 32, 64))
    q = np.clip(db[20:70].astype(int) + noise, 0, 255).astype(np.uint8)
    gt = metrics.gt_from_tolerance(50, 80, 1, query_indices=np.arange(50) + 20)
    for preset in ("openseqslam", "openseqslam2"):
        m = ss.seqslam(q, db, preset)
        assert (np.abs(m.best_index - (np.arange(50) + 20)) <= 1).all()
        assert m.evaluate(gt).max_f1 == pytest.approx(1.0)
    # RGB float input, resized from 64 x 128; "skip" borders enter the metrics as no match.
    rgb = np.repeat(q[..., None], 3, axis=-1).astype(np.float32) / 255
    big = np.kron(rgb, np.ones((1, 2, 2, 1), np.float32))
    m = ss.seqslam(big, db, border="skip", return_scores=True)
    idx, conf = m.matches()
    assert (idx[:5] == -1).all() and (idx[-5:] == -1).all() and np.isfinite(conf).all()
    res = m.evaluate(gt)
    assert res.curve.recall.max() == pytest.approx(40 / 50)
    assert np.isfinite(m.score_matrix()).all()
    full = metrics.evaluate(m.score_matrix(), gt, higher_is_better=False)
    assert 0 < full.max_f1 <= 1
    with pytest.raises(ParameterError, match="preset"):
        ss.seqslam(q, db, "matlab")
    with pytest.raises(ParameterError, match="unknown"):
        ss.seqslam(q, db, dss=3)
    with pytest.raises(ParameterError, match="images"):
        ss.seqslam(q.astype(np.float32), db)
    assert "seqslam" in ganloc.__all__


def test_real_nordland_frames_match_reference(nordland_root: Path) -> None:
    names = [f"images-{10 * i:05d}.png" for i in range(101, 161)]
    summer = load_nordland(nordland_root, "summer", names)
    winter = load_nordland(nordland_root, "winter", names)
    keep = (summer.mean(axis=(1, 2)) * 255 >= 5) & (winter.mean(axis=(1, 2)) * 255 >= 5)
    s8 = np.round(summer[keep] * 255).astype(np.uint8)
    w8 = np.round(winter[keep] * 255).astype(np.uint8)
    want = ref.openseqslam(s8, w8)                     # rows: database (summer)
    got = ss.seqslam(w8, s8, border="skip")
    inside = ~np.isnan(want[:, 0])
    np.testing.assert_array_equal(got.valid, inside)
    np.testing.assert_array_equal(got.best_index[inside], want[inside, 0].astype(np.int64))
    np.testing.assert_allclose(got.ratio[inside], want[inside, 1], rtol=1e-4, atol=1e-6)
