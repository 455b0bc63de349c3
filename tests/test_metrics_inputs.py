"""Tests of ganloc.evaluation.metrics: ground truth, bad input, evaluate and the public surface."""

from __future__ import annotations

import json

import ganloc
import numpy as np
import pytest
from ganloc.evaluation import metrics as M
from ganloc.exceptions import GanlocValueError, NonFiniteError, ParameterError, ShapeError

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
