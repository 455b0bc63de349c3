"""Tests of ganloc.evaluation.metrics against scikit-learn and independent references."""

from __future__ import annotations

import json

import ganloc
import numpy as np
import pytest
from ganloc.evaluation import metrics as M
from ganloc.exceptions import GanlocValueError, NonFiniteError, ParameterError, ShapeError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sklearn.metrics import auc, average_precision_score, precision_recall_curve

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


# ---------------------------------------------------------------------------------------------
# equality with scikit-learn
# ---------------------------------------------------------------------------------------------


@SETTINGS
@given(problems(), st.booleans())
def test_multi_equals_sklearn(prob: tuple, higher: bool) -> None:
    scores, hard, soft = prob
    keep = ~(soft & ~hard) if soft is not None else np.ones(hard.shape, bool)
    if not hard[keep].any():
        return
    c = M.pr_curve(scores, hard, protocol="multi", higher_is_better=higher, soft=soft)
    sk = scores[keep] if higher else -scores[keep]
    p, r, t = precision_recall_curve(hard[keep], sk)
    assert_curve_equal(c, p, r, t if higher else -t)
    assert c.n_relevant == int(hard.sum())
    assert c.n_ignored == int((~keep).sum())
    assert M.average_precision(c) == average_precision_score(hard[keep], sk)
    assert M.auc_pr(c) == pytest.approx(auc(r, p), abs=1e-12)


@SETTINGS
@given(problems(), st.booleans())
def test_vprbench_equals_sklearn(prob: tuple, higher: bool) -> None:
    scores, hard, soft = prob
    q = np.arange(scores.shape[0])
    best = scores.argmax(1) if higher else scores.argmin(1)
    correct = hard[q, best]
    used = ~(~correct & soft[q, best]) if soft is not None else np.ones(len(q), bool)
    if not correct.any():
        return
    c = M.pr_curve(scores, M.gt_from_bool(hard, soft), protocol="vprbench", higher_is_better=higher)
    conf = scores[q, best].astype(np.float64)
    sk = conf[used] if higher else -conf[used]
    p, r, t = precision_recall_curve(correct[used], sk)
    assert_curve_equal(c, p, r, t if higher else -t)
    assert M.average_precision(c) == average_precision_score(correct[used], sk)
    # VPR-Bench's extended precision, from its definition on sklearn's arrays
    p_r0 = p[-2]
    r_p100 = 0.0 if p_r0 < 1 else r[np.flatnonzero(p == 1).min()]
    assert M.extended_precision(c) == pytest.approx((p_r0 + r_p100) / 2)


@SETTINGS
@given(st.integers(1, 300), st.integers(0, 2**32 - 1), st.sampled_from([2, 7, 1000]))
def test_binary_equals_sklearn(n: int, seed: int, levels: int) -> None:
    rng = np.random.default_rng(seed)
    y = rng.random(n) < 0.4
    y[rng.integers(n)] = True
    s = rng.integers(0, levels, n).astype(np.float64) / 3.0
    c = M.binary_pr_curve(y, s)
    assert_curve_equal(c, *precision_recall_curve(y, s))
    assert M.average_precision(c) == average_precision_score(y, s)


def test_binary_float32_random_and_signed_zero() -> None:
    rng = np.random.default_rng(1)
    s = rng.standard_normal(300_000).astype(np.float32)  # large enough for the parallel paths
    s[:50] = 0.0
    s[50:100] = -0.0
    s[100:50_000] = np.round(s[100:50_000], 1)  # heavy ties
    y = rng.random(300_000) < 0.1
    c = M.binary_pr_curve(y, s)
    assert_curve_equal(c, *precision_recall_curve(y, s))


# ---------------------------------------------------------------------------------------------
# "single" protocol
# ---------------------------------------------------------------------------------------------


def test_single_hand_computed() -> None:
    # q0 best 0 (0.9, correct); q1 best 1 (0.8, correct); q2 best 0 (0.7, wrong: GT {2});
    # q3 has no match, best 1 (0.95, wrong)
    s = np.array([[0.9, 0.1, 0.0], [0.2, 0.8, 0.1], [0.7, 0.6, 0.5], [0.1, 0.95, 0.2]])
    gt = M.gt_from_lists([[0], [1], [2], []], 3)
    c = M.pr_curve(s, gt)
    np.testing.assert_array_equal(c.thresholds, [0.7, 0.8, 0.9, 0.95])
    np.testing.assert_allclose(c.precision, [2 / 4, 2 / 3, 1 / 2, 0 / 1, 1.0])
    np.testing.assert_allclose(c.recall, [2 / 3, 2 / 3, 1 / 3, 0.0, 0.0])
    assert c.n_relevant == 3 and c.recall_denominator.startswith("queries with")
    np.testing.assert_array_equal(c.tp, [2, 2, 1, 0])
    np.testing.assert_array_equal(c.fp, [2, 1, 1, 1])
    np.testing.assert_array_equal(c.outcome, [1, 1, 0, 0])
    f1, thr = M.max_f1(c)
    # F1 at 0.7: 2*(.5)(2/3)/(.5+2/3) = 4/7; at 0.8: 2/3
    assert f1 == pytest.approx(2 / 3) and thr == 0.8
    assert M.recall_at_100_precision(c) == 0.0
    assert M.extended_precision(c) == 0.0  # P at lowest recall is 0
    # VPR-Bench style: denominator = 2 correct queries
    v = M.pr_curve(s, gt, protocol="vprbench")
    np.testing.assert_allclose(v.recall, [1.0, 1.0, 0.5, 0.0, 0.0])
    np.testing.assert_array_equal(v.precision, c.precision)


def test_single_ties_cross_together() -> None:
    # all best scores equal: one threshold, all four queries enter together
    s = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 1.0]])
    c = M.pr_curve(s, M.gt_from_lists([[0], [1], [1], [1]], 2))
    np.testing.assert_array_equal(c.thresholds, [1.0])
    np.testing.assert_allclose(c.precision, [3 / 4, 1.0])
    np.testing.assert_allclose(c.recall, [3 / 4, 0.0])


def test_argmax_tie_lowest_index() -> None:
    s = np.array([[0.5, 0.5, 0.1], [0.2, 0.9, 0.9]], dtype=np.float32)
    idx, val = M.best_matches(s)
    np.testing.assert_array_equal(idx, [0, 1])
    np.testing.assert_array_equal(val, [0.5, np.float32(0.9)])
    idx, _ = M.best_matches(-s, higher_is_better=False)
    np.testing.assert_array_equal(idx, [0, 1])
    # the tie rule decides correctness: GT {1} for q0 -> wrong
    c = M.pr_curve(s, M.gt_from_lists([[1], [1]], 3))
    np.testing.assert_array_equal(c.outcome, [0, 1])


@SETTINGS
@given(problems(), st.booleans(), st.booleans())
def test_single_equals_reference_and_matches_path(prob: tuple, higher: bool, vpr: bool) -> None:
    scores, hard, soft = prob
    protocol = "vprbench" if vpr else "single"
    gt = M.gt_from_bool(hard, soft)
    c = M.pr_curve(scores, gt, protocol=protocol, higher_is_better=higher)
    best = scores.argmax(1) if higher else scores.argmin(1)
    conf = scores[np.arange(len(best)), best].astype(np.float64)
    key = conf if higher else -conf
    p, r, t = ref_single(best, key, hard, soft, vprbench=vpr)
    np.testing.assert_allclose(c.precision, p, rtol=0, atol=1e-15)
    np.testing.assert_allclose(c.recall, r, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(c.thresholds, t if higher else -t)
    m = M.pr_from_matches(best, conf, gt, higher_is_better=higher, protocol=protocol)
    for a in ("precision", "recall", "thresholds", "tp", "fp", "outcome"):
        np.testing.assert_array_equal(getattr(c, a), getattr(m, a))


def test_matches_with_no_prediction() -> None:
    gt = M.gt_from_tolerance(4, 4, 0)
    # q1 predicts nothing (NaN confidence is fine), q3 predicts the wrong place
    c = M.pr_from_matches([0, -1, 2, 0], [0.9, np.nan, 0.5, 0.7], gt)
    np.testing.assert_array_equal(c.outcome, [1, -1, 1, 0])
    np.testing.assert_array_equal(c.thresholds, [0.5, 0.7, 0.9])
    np.testing.assert_allclose(c.precision, [2 / 3, 1 / 2, 1.0, 1.0])
    np.testing.assert_allclose(c.recall, [2 / 4, 1 / 4, 1 / 4, 0.0])  # q1 stays in the denominator
    r = M.evaluate_matches([0, -1, 2, 0], [0.9, np.nan, 0.5, 0.7], gt)
    assert r.recall_at_k == {1: 0.5}
    assert r.max_f1 == pytest.approx(2 * (2 / 3) * 0.5 / (2 / 3 + 0.5))
    # everything hidden: only the end point
    e = M.pr_from_matches([-1] * 4, [0.0] * 4, gt)
    assert len(e) == 0 and M.max_f1(e)[0] == 0.0 and np.isnan(M.max_f1(e)[1])


def test_single_soft_prediction_is_ignored() -> None:
    # q0 best = 1, a soft-only pair (hard {0}, soft {0, 1}); q1 correct; q2 wrong
    s = np.array([[0.2, 0.9, 0.0], [0.0, 0.8, 0.1], [0.7, 0.0, 0.1]])
    gt = M.gt_from_lists([[0], [1], [2]], 3, soft=[[0, 1], [], []])
    c = M.pr_curve(s, gt)
    np.testing.assert_array_equal(c.outcome, [-2, 1, 0])
    assert c.n_ignored == 1 and c.n_relevant == 2
    np.testing.assert_array_equal(c.thresholds, [0.7, 0.8])
    np.testing.assert_allclose(c.precision, [1 / 2, 1.0, 1.0])
    np.testing.assert_allclose(c.recall, [1 / 2, 1 / 2, 0.0])
    # without soft GT the same prediction is a false positive
    c0 = M.pr_curve(s, M.gt_from_lists([[0], [1], [2]], 3))
    np.testing.assert_array_equal(c0.outcome, [0, 1, 0])


# ---------------------------------------------------------------------------------------------
# lower is better, recall@K, scalars
# ---------------------------------------------------------------------------------------------


@SETTINGS
@given(problems(), st.sampled_from(["single", "vprbench", "multi"]))
def test_lower_is_better_mirrors_negation(prob: tuple, protocol: str) -> None:
    scores, hard, soft = prob
    gt = M.gt_from_bool(hard, soft)
    try:
        a = M.evaluate(scores, gt, protocol=protocol, ks=(1, 3))
    except GanlocValueError:
        return
    b = M.evaluate(-scores, gt, protocol=protocol, ks=(1, 3), higher_is_better=False)
    np.testing.assert_array_equal(a.curve.precision, b.curve.precision)
    np.testing.assert_array_equal(a.curve.recall, b.curve.recall)
    np.testing.assert_array_equal(a.curve.thresholds, -b.curve.thresholds)
    assert a.recall_at_k == b.recall_at_k
    np.testing.assert_array_equal([a.max_f1, a.f1_threshold], [b.max_f1, -b.f1_threshold])


@SETTINGS
@given(problems(), st.booleans())
def test_recall_at_k_equals_reference(prob: tuple, higher: bool) -> None:
    scores, hard, soft = prob
    ranks = ref_ranks(scores, hard, soft, higher)
    ks = (1, 2, 5, 100)
    got = M.recall_at_k(scores, hard, ks, higher_is_better=higher, soft=soft)
    valid = ranks >= 0
    for k in ks:
        assert got[k] == np.count_nonzero(ranks[valid] < k) / valid.sum()


def test_recall_at_k_ties_and_soft() -> None:
    s = np.array([[0.5, 0.9, 0.9, 0.1]])
    # hard {2}: tie with 1 at 0.9, lower index ranks first -> rank 1
    assert M.recall_at_k(s, M.gt_from_lists([[2]], 4), (1, 2)) == {1: 0.0, 2: 1.0}
    # soft {1}: the soft-only entry takes no slot -> rank 0
    assert M.recall_at_k(s, M.gt_from_lists([[2]], 4, soft=[[1]]), 1) == {1: 1.0}
    # distances
    assert M.recall_at_k(s, M.gt_from_lists([[3]], 4), (1,), higher_is_better=False) == {1: 1.0}


@SETTINGS
@given(problems(), st.sampled_from(["single", "vprbench", "multi"]))
def test_scalars_against_definitions(prob: tuple, protocol: str) -> None:
    scores, hard, soft = prob
    try:
        c = M.pr_curve(scores, hard, protocol=protocol, soft=soft)
    except GanlocValueError:
        return
    n = len(c)
    p, r = c.precision, c.recall
    f1 = [2 * p[i] * r[i] / (p[i] + r[i]) if p[i] + r[i] > 0 else 0.0 for i in range(n)]
    got, thr = M.max_f1(c)
    if n:
        assert got == pytest.approx(max(f1), abs=1e-15)
        assert thr == c.thresholds[int(np.argmax(f1))]
    assert M.recall_at_100_precision(c) == max([r[i] for i in range(n + 1) if p[i] == 1.0])
    assert M.auc_pr(c) == pytest.approx(sum((r[i] - r[i + 1]) * (p[i] + p[i + 1]) / 2
                                            for i in range(n)), abs=1e-12)
    assert M.average_precision(c) == pytest.approx(sum((r[i] - r[i + 1]) * p[i]
                                                       for i in range(n)), abs=1e-12)


# ---------------------------------------------------------------------------------------------
# binned sweep
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("higher", [True, False])
@pytest.mark.parametrize("n_bins", [1, 3, 64, 4096])
def test_binned_points_are_exact_points(higher: bool, n_bins: int) -> None:
    rng = np.random.default_rng(7)
    s = rng.standard_normal((40, 500)).astype(np.float32)
    hard = rng.random((40, 500)) < 0.05
    hard[:, 0] = True
    s[hard] += 1.0
    exact = M.pr_curve(s, hard, protocol="multi", higher_is_better=higher)
    b = M.pr_curve(s, hard, protocol="multi", higher_is_better=higher, binned=n_bins)
    assert b.max_recall_gap is not None and exact.max_recall_gap is None
    assert len(b) <= n_bins
    t_exact = exact.thresholds if higher else -exact.thresholds
    for i, t in enumerate(b.thresholds):
        j = int(np.searchsorted(t_exact, t if higher else -t, side="left"))
        assert (b.tp[i], b.fp[i]) == (exact.tp[j], exact.fp[j])
        assert b.precision[i] == exact.precision[j] and b.recall[i] == exact.recall[j]
    # every exact point lies within max_recall_gap (in recall) of a binned point
    dist = np.abs(exact.recall[:, None] - b.recall[None, :]).min(axis=1)
    assert dist.max() <= b.max_recall_gap + 1e-12
    assert abs(M.average_precision(b) - M.average_precision(exact)) <= 1.0


def test_binned_equals_exact_on_bin_edges() -> None:
    rng = np.random.default_rng(3)
    y = rng.random(5000) < 0.3
    y[0] = True
    s = rng.integers(0, 9, 5000).astype(np.float64)  # values 0..8, range 8
    s[0], s[1] = 0.0, 8.0
    b = M.binary_pr_curve(y, s, binned=8)  # edges 0, 1, ..., 7 (8 lands in the top bin)
    e = M.binary_pr_curve(y[s < 8], s[s < 8])
    # the top bin merges 7 and 8; all other points coincide with sklearn's
    p, r, t = precision_recall_curve(y, s)
    np.testing.assert_array_equal(b.thresholds, t[:-1])
    np.testing.assert_array_equal(b.precision[:-1], p[:-2])
    np.testing.assert_array_equal(b.recall[:-1], r[:-2])
    assert len(e) == 8


# ---------------------------------------------------------------------------------------------
# ground truth
# ---------------------------------------------------------------------------------------------


def test_gt_constructors_agree() -> None:
    n_q, n_db = 6, 20
    qi = np.arange(n_q) * 3
    gt = M.gt_from_tolerance(n_q, n_db, 1, query_indices=qi, soft_tolerance=3)
    dense = np.abs(np.arange(n_db)[None, :] - qi[:, None]) <= 1
    dsoft = np.abs(np.arange(n_db)[None, :] - qi[:, None]) <= 3
    np.testing.assert_array_equal(gt.to_dense(), dense)
    np.testing.assert_array_equal(gt.to_dense("soft"), dsoft)
    np.testing.assert_array_equal(gt.to_dense("ignored"), dsoft & ~dense)
    b = M.gt_from_bool(dense, dsoft)
    lists = M.gt_from_lists([np.flatnonzero(r)[::-1].tolist() * 2 for r in dense], n_db,
                            soft=[np.flatnonzero(r) for r in dsoft])
    for g in (b, lists):
        for a in ("hard_indptr", "hard_indices", "soft_indptr", "soft_indices"):
            np.testing.assert_array_equal(getattr(g, a), getattr(gt, a))
    assert gt.n_positive_queries == n_q and gt.n_hard_pairs == int(dense.sum())
    assert gt.positives(0).tolist() == [0, 1]
    assert "hard_pairs=" in repr(gt)
    # rows are clipped at the ends; queries past the database have no match
    g2 = M.gt_from_tolerance(5, 3, 1)
    assert [g2.positives(q).tolist() for q in range(5)] == [[0, 1], [0, 1, 2], [1, 2], [2], []]
    # with_soft adds to the soft pattern
    g3 = M.gt_from_tolerance(3, 3, 0).with_soft(np.ones((3, 3), bool))
    assert g3.to_dense("ignored").sum() == 6 == g3.n_ignored_pairs
    np.testing.assert_array_equal(g3.to_dense("soft"), np.ones((3, 3), bool))
    g4 = gt.with_soft(M.gt_from_tolerance(n_q, n_db, 0, query_indices=qi + 4))
    np.testing.assert_array_equal(g4.to_dense("soft"),
                                  dsoft | (np.arange(n_db)[None, :] == qi[:, None] + 4))
    assert g4.n_ignored_pairs == int((g4.to_dense("soft") & ~dense).sum())


def test_gt_bad_input() -> None:
    with pytest.raises(ParameterError, match="tolerance"):
        M.gt_from_tolerance(3, 3, -1)
    with pytest.raises(ParameterError, match="soft_tolerance"):
        M.gt_from_tolerance(3, 3, 2, soft_tolerance=1)
    with pytest.raises(ParameterError, match="n_q"):
        M.gt_from_tolerance(0, 3, 1)
    with pytest.raises(TypeError, match="tolerance"):
        M.gt_from_tolerance(3, 3, 1.5)  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="query_indices"):
        M.gt_from_tolerance(3, 9, 1, query_indices=[0, 1])
    with pytest.raises(ParameterError, match="query_indices"):
        M.gt_from_tolerance(2, 9, 1, query_indices=[0, 9])
    with pytest.raises(TypeError, match="query_indices"):
        M.gt_from_tolerance(2, 9, 1, query_indices=[0.0, 1.0])
    with pytest.raises(TypeError, match="matrix"):
        M.gt_from_bool(np.full((2, 2), 0.5))
    with pytest.raises(TypeError, match="0 and 1"):
        M.gt_from_bool(np.full((2, 2), 2))
    with pytest.raises(ShapeError, match="2-D"):
        M.gt_from_bool(np.ones(3, bool))
    with pytest.raises(ShapeError, match="non-empty"):
        M.gt_from_bool(np.ones((0, 3), bool))
    with pytest.raises(ShapeError, match="soft"):
        M.gt_from_bool(np.ones((2, 2), bool), np.ones((2, 3), bool))
    with pytest.raises(ParameterError, match=r"lists\[1\]"):
        M.gt_from_lists([[0], [5]], 3)
    with pytest.raises(TypeError, match="lists"):
        M.gt_from_lists([[0.5]], 3)
    with pytest.raises(ShapeError, match="soft"):
        M.gt_from_lists([[0], [1]], 3, soft=[[0]])
    # a hand-made malformed GroundTruth is caught by the core, not a crash
    g = M.gt_from_tolerance(2, 3, 0)
    bad = M.GroundTruth(2, 3, np.array([0, 2, 2]), np.array([1, 1]), g.soft_indptr, g.soft_indices)
    with pytest.raises(ShapeError, match="strictly increasing"):
        M.pr_curve(np.zeros((2, 3)), bad)
    bad = M.GroundTruth(2, 3, g.hard_indptr, np.array([0, 3]), g.soft_indptr, g.soft_indices)
    with pytest.raises(ShapeError, match="outside"):
        M.evaluate(np.zeros((2, 3)), bad)
    bad = M.GroundTruth(2, 3, np.array([0, 1]), g.hard_indices, g.soft_indptr, g.soft_indices)
    with pytest.raises(ShapeError, match="indptr"):
        M.pr_curve(np.zeros((2, 3)), bad, protocol="multi")


# ---------------------------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", ["single", "vprbench", "multi"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_scores(protocol: str, bad: float) -> None:
    s = np.zeros((3, 4), np.float32)
    s[1, 2] = bad
    with pytest.raises(NonFiniteError, match=r"\[1, 2\]"):
        M.pr_curve(s, M.gt_from_tolerance(3, 4, 0), protocol=protocol)
    with pytest.raises(NonFiniteError):
        M.recall_at_k(s, M.gt_from_tolerance(3, 4, 0))
    with pytest.raises(NonFiniteError, match="index 1"):
        M.binary_pr_curve([True, False], [0.0, bad])


def test_bad_input_errors() -> None:
    gt = M.gt_from_tolerance(3, 4, 0)
    s = np.zeros((3, 4))
    with pytest.raises(ShapeError, match="gt: has shape"):
        M.pr_curve(np.zeros((3, 5)), gt)
    with pytest.raises(ShapeError, match="2-D"):
        M.pr_curve(np.zeros(4), gt)
    with pytest.raises(ShapeError, match="non-empty"):
        M.pr_curve(np.zeros((0, 4)), gt)
    with pytest.raises(TypeError, match="float32 or float64"):
        M.pr_curve(np.zeros((3, 4), np.int64), gt)
    with pytest.raises(TypeError, match="scores"):
        M.pr_curve(None, gt)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="protocol"):
        M.pr_curve(s, gt, protocol="best")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="binned"):
        M.pr_curve(s, gt, binned=10)
    with pytest.raises(ParameterError, match="binned"):
        M.pr_curve(s, gt, protocol="multi", binned=0)
    with pytest.raises(ParameterError, match="threads"):
        M.pr_curve(s, gt, threads=0)
    with pytest.raises(ParameterError, match="ks"):
        M.recall_at_k(s, gt, (1, 0))
    with pytest.raises(GanlocValueError, match="no hard matches"):
        M.pr_curve(s, np.zeros((3, 4), bool))
    with pytest.raises(GanlocValueError, match="no positive"):
        M.binary_pr_curve([False, False], [0.1, 0.2])
    with pytest.raises(ShapeError, match="y_true"):
        M.binary_pr_curve([True], [0.1, 0.2])
    with pytest.raises(TypeError, match="y_true"):
        M.binary_pr_curve([0.5, 1.0], [0.1, 0.2])
    with pytest.raises(ShapeError, match="best_index"):
        M.pr_from_matches([0, 4, 0], [1.0, 1.0, 1.0], gt)
    with pytest.raises(ShapeError, match="best_index"):
        M.pr_from_matches([0, 0], [1.0, 1.0], gt)
    with pytest.raises(ShapeError, match="confidence"):
        M.pr_from_matches([0, 0, 0], [1.0, 1.0], gt)
    with pytest.raises(TypeError, match="best_index"):
        M.pr_from_matches([0.0, 1.0, 2.0], [1.0, 1.0, 1.0], gt)
    with pytest.raises(TypeError, match="confidence"):
        M.pr_from_matches([0, 1, 2], [True, False, True], gt)
    with pytest.raises(NonFiniteError, match="confidence"):
        M.pr_from_matches([0, 1, 2], [1.0, np.nan, 1.0], gt)
    with pytest.raises(ParameterError, match="protocol"):
        M.pr_from_matches([0, 1, 2], [1.0, 1.0, 1.0], gt, protocol="multi")  # type: ignore[arg-type]


def test_big_endian_scores_and_unsigned_indices() -> None:
    """Issue 16.11: big-endian scores were rejected (score_matrix accepts them); a uint64
    index 2**64 - 1 silently meant "no match"."""
    rng = np.random.default_rng(7)
    s = rng.random((6, 9))
    gt = M.gt_from_tolerance(6, 9, 1)
    for dt in (">f8", ">f4"):
        b = s.astype(dt)
        assert np.array_equal(M.best_matches(b)[0], M.best_matches(s.astype(dt[1:]))[0])
        for protocol in ("single", "multi"):
            want = M.pr_curve(s.astype("=" + dt[1:]), gt, protocol=protocol)
            got = M.pr_curve(b, gt, protocol=protocol)
            assert np.array_equal(got.precision, want.precision)
            assert np.array_equal(got.thresholds, want.thresholds)
        bc = M.binary_pr_curve(s.ravel() > 0.5, b.ravel())
        assert np.array_equal(bc.recall, M.binary_pr_curve(s.ravel() > 0.5, s.ravel()).recall)
    idx = np.array([0, 1, 2, 3, 4, 5], np.uint64)
    conf = np.ones(6)
    ok = M.pr_from_matches(idx, conf, gt)
    assert np.array_equal(ok.outcome, np.ones(6))
    idx[2] = 2**64 - 1
    with pytest.raises(ShapeError, match="best_index: query 2: 18446744073709551615 outside"):
        M.pr_from_matches(idx, conf, gt)
    with pytest.raises(ShapeError, match="best_index: query 0: 4294967295 outside"):
        M.pr_from_matches(np.full(6, 2**32 - 1, np.uint32), conf, gt)


def test_huge_integer_options_are_parameter_errors() -> None:
    """Issue 16.11: ``binned=10**30`` was a bare OverflowError."""
    s = np.random.default_rng(8).random((5, 5))
    gt = M.gt_from_tolerance(5, 5, 0)
    with pytest.raises(ParameterError, match="binned: must be a non-negative integer"):
        M.pr_curve(s, gt, protocol="multi", binned=10**30)
    with pytest.raises(ParameterError, match="threads"):
        M.evaluate(s, gt, threads=10**30)


def test_zero_denominator_warns_and_gives_zero_recall(caplog: pytest.LogCaptureFixture) -> None:
    s = np.array([[0.0, 1.0], [1.0, 0.0]])  # both best matches wrong
    with caplog.at_level("WARNING", logger="ganloc"):
        c = M.pr_curve(s, M.gt_from_tolerance(2, 2, 0), protocol="vprbench")
    assert "recall denominator" in caplog.text
    np.testing.assert_array_equal(c.recall, [0.0, 0.0])
    np.testing.assert_array_equal(c.precision, [0.0, 1.0])


# ---------------------------------------------------------------------------------------------
# evaluate, layouts, threads, public surface
# ---------------------------------------------------------------------------------------------


def test_evaluate_is_consistent_and_serialisable() -> None:
    rng = np.random.default_rng(5)
    s = rng.random((50, 60)).astype(np.float32)
    s[np.arange(50), np.arange(50)] += 0.5
    gt = M.gt_from_tolerance(50, 60, 1)
    r = M.evaluate(s, gt, ks=(1, 5))
    c = M.pr_curve(s, gt)
    np.testing.assert_array_equal(r.curve.precision, c.precision)
    assert (r.max_f1, r.f1_threshold) == M.max_f1(c)
    assert r.recall_at_k == M.recall_at_k(s, gt, (1, 5))
    assert r.auc_pr == M.auc_pr(c) and r.average_precision == M.average_precision(c)
    d = json.loads(json.dumps(r.to_dict(include_curve=True)))
    assert d["recall@5"] == r.recall_at_k[5] and len(d["curve"]["thresholds"]) == len(c)
    assert d["recall_denominator"] == "queries with at least one hard match"
    m = M.evaluate(s, gt, protocol="multi", ks=())
    assert m.recall_at_k == {} and m.n_relevant == gt.n_hard_pairs
    # layouts and threads do not change anything
    f = np.asfortranarray(s)
    for other in (M.evaluate(f, gt, ks=(1, 5)), M.evaluate(s.astype(np.float64), gt, ks=(1, 5)),
                  M.evaluate(s, gt, ks=(1, 5), threads=1),
                  M.evaluate(s, gt.to_dense(), ks=(1, 5))):
        np.testing.assert_array_equal(other.curve.recall, r.curve.recall)
        assert other.recall_at_k == r.recall_at_k


def test_public_surface() -> None:
    for name in ("GroundTruth", "PRCurve", "EvalResult", "gt_from_tolerance", "gt_from_bool",
                 "gt_from_lists", "pr_curve", "pr_from_matches", "max_f1", "auc_pr",
                 "average_precision", "recall_at_100_precision", "extended_precision",
                 "recall_at_k", "evaluate", "evaluate_matches"):
        assert getattr(ganloc, name) is getattr(M, name)
        assert name in ganloc.__all__ and name in ganloc.evaluation.__all__
    assert set(M.__all__) <= set(dir(M))


@SETTINGS
@given(problems(), st.booleans())
def test_counts_equal_brute_force(prob: tuple, higher: bool) -> None:
    scores, hard, soft = prob
    keep = ~(soft & ~hard) if soft is not None else np.ones(hard.shape, bool)
    if not hard[keep].any():
        return
    c = M.pr_curve(scores, hard, protocol="multi", higher_is_better=higher, soft=soft)
    s, y = scores[keep].astype(np.float64), hard[keep]
    t = c.thresholds[:, None]
    passed = (s[None, :] >= t) if higher else (s[None, :] <= t)
    np.testing.assert_array_equal(c.tp, (passed & y).sum(1))
    np.testing.assert_array_equal(c.fp, (passed & ~y).sum(1))
    assert c.tp.dtype == np.int64 and c.fp.dtype == np.int64


def test_counts_recovered_on_large_sweep() -> None:
    # large enough for the fused sweep, which does not store tp/fp; top scores all negative
    rng = np.random.default_rng(11)
    s = rng.standard_normal(200_000)
    y = rng.random(200_000) < 0.2
    s[:300] = 10.0 + rng.random(300)
    y[:300] = False
    c = M.binary_pr_curve(y, s)
    order = np.argsort(c.thresholds)
    assert np.all(order == np.arange(len(c)))
    srt_pos, srt_neg = np.sort(s[y]), np.sort(s[~y])
    tp = len(srt_pos) - np.searchsorted(srt_pos, c.thresholds, side="left")
    fp = len(srt_neg) - np.searchsorted(srt_neg, c.thresholds, side="left")
    np.testing.assert_array_equal(c.tp, tp)
    np.testing.assert_array_equal(c.fp, fp)
    assert (c.tp == 0).sum() >= 300
