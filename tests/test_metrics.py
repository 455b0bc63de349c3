"""Tests of ganloc.evaluation.metrics against scikit-learn and independent references."""

from __future__ import annotations

import numpy as np
import pytest
from ganloc.evaluation import metrics as M
from ganloc.exceptions import GanlocValueError
from hypothesis import given
from hypothesis import strategies as st
from metrics_reference import (
    SETTINGS,
    assert_curve_equal,
    multi_curve,
    problems,
    ref_ranks,
    ref_single,
)
from sklearn.metrics import auc, average_precision_score, precision_recall_curve

# ---------------------------------------------------------------------------------------------
# equality with scikit-learn
# ---------------------------------------------------------------------------------------------


@SETTINGS
@given(problems(), st.booleans())
def test_multi_equals_sklearn(prob: tuple, higher: bool) -> None:
    scores, hard, _ = prob
    c, keep = multi_curve(prob, higher)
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


@SETTINGS
@given(problems(), st.booleans())
def test_counts_equal_brute_force(prob: tuple, higher: bool) -> None:
    scores, hard, _ = prob
    c, keep = multi_curve(prob, higher)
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
