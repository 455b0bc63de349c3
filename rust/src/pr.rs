//! Place-recognition metrics: exact precision–recall sweeps under the standard VPR protocols.
//!
//! # Model
//! Every protocol reduces to one binary sweep over *(score, label)* items, where a label is
//! [`Label::Positive`], [`Label::Negative`] or [`Label::Ignored`] (dropped):
//!
//! * **multi**: every (query, database) pair of a score matrix; soft-only pairs are ignored
//!   ([`multi_sweep`]);
//! * **single** / **vprbench**: one item per query, its predicted match and confidence; the
//!   item is positive when the match is a hard ground-truth pair, ignored when it is a soft-only
//!   pair or when the query predicts no match (index −1) ([`classify_matches`]);
//! * **binary**: a flat `(scores, labels)` pair, scikit-learn's `precision_recall_curve` input
//!   ([`binary_sweep`]).
//!
//! The sweep puts a threshold at every distinct score and counts, per threshold `t`, the
//! positives (TP) and negatives (FP) with effective score `≥ t`, where the effective score is the
//! score itself (`higher_is_better`) or its negation (distances). All items with equal scores
//! cross a threshold together, which is scikit-learn's tie handling. The curve
//! ([`PrCurve::from_sweep`]) is then in scikit-learn's layout: thresholds from the most
//! permissive to the strictest, followed by the end point (precision 1, recall 0); precision is
//! `TP / (TP + FP)` and recall `TP / n_relevant` in `f64`, the same operations scikit-learn
//! performs, so the results are bit-for-bit identical to it.
//!
//! # Speed
//! Scores are mapped to order-preserving keys of their own width (`u32` for `f32`, `u64` for
//! `f64`). Large flat and all-pairs sweeps fuse sorting and counting (module `fused`): items
//! `(key − min) << 1 | label` are scattered into ~2,048 equal-size buckets (balanced with a
//! 16-bit histogram), each bucket is radix-sorted in cache and scanned in parallel, and TP/FP
//! are not stored but recovered exactly on demand ([`PrCurve::counts`]). Match curves sort
//! positives and negatives separately ([`radix_sort`], parallel LSD passes) and merge them.
//! Per-row work on score matrices (best match, rank of the first true match) runs one row per
//! rayon task. The optional binned sweep ([`binary_sweep_binned`], [`multi_sweep_binned`])
//! replaces the sort with a histogram for ≥ 1e8 scores ([`Binned`]).

mod binned_sweep;
mod curve;
mod fused;
mod gt;
mod keys;
mod rows;
mod sweep;

pub use binned_sweep::{binary_sweep_binned, multi_sweep_binned, Binned};
pub use curve::{curve_from_sorted, PrCurve, Sweep};
pub use gt::{Csr, GroundTruth, Label};
pub use keys::{key, key32, radix_sort, unkey, unkey32, RadixKey};
pub use rows::{best_matches, scan_rows, RowScan, Score};
pub use sweep::{binary_sweep, classify_matches, index_error, multi_sweep, MatchOutcome};
