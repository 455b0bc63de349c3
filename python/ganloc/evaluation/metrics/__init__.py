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

from ganloc.evaluation.metrics.curves import (
    PRCurve,
    Protocol,
    best_matches,
    binary_pr_curve,
    pr_curve,
    pr_from_matches,
)
from ganloc.evaluation.metrics.ground_truth import (
    GroundTruth,
    RouteGroundTruth,
    gt_from_bool,
    gt_from_lists,
    gt_from_route,
    gt_from_tolerance,
)
from ganloc.evaluation.metrics.results import EvalResult, evaluate, evaluate_matches
from ganloc.evaluation.metrics.scalars import (
    auc_pr,
    average_precision,
    extended_precision,
    max_f1,
    recall_at_100_precision,
    recall_at_k,
)

__all__ = [
    "EvalResult",
    "GroundTruth",
    "PRCurve",
    "Protocol",
    "RouteGroundTruth",
    "auc_pr",
    "average_precision",
    "best_matches",
    "binary_pr_curve",
    "evaluate",
    "evaluate_matches",
    "extended_precision",
    "gt_from_bool",
    "gt_from_lists",
    "gt_from_route",
    "gt_from_tolerance",
    "max_f1",
    "pr_curve",
    "pr_from_matches",
    "recall_at_100_precision",
    "recall_at_k",
]
