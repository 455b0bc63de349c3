//! The exact threshold sweeps of the protocols (flat, all pairs, one match per query); the
//! curve types and builders they share with `fused` are in `curve`.

use std::borrow::Cow;
use std::sync::atomic::AtomicBool;

use ndarray::{ArrayView1, ArrayView2};

use super::curve::{check_flat, check_matrix, sort_and_curve, with_slot, PrCurve};
use super::fused;
use super::gt::{GroundTruth, Label};
use super::rows::Score;
use crate::error::{GanlocError, Result};

/// Exact curve of flat `(scores, labels)`: `sklearn.metrics.precision_recall_curve(labels,
/// scores)` for `higher_is_better`, and the same on the negated scores otherwise (thresholds
/// reported as given). The recall denominator is the number of positive labels. `stop` is
/// checked throughout (as [`crate::parallel::Threads::install_polled`] sets it).
///
/// # Errors
/// [`GanlocError::Shape`] for empty or different-length inputs; [`GanlocError::NonFinite`]
/// for a NaN or infinite score (the first one); [`GanlocError::Interrupted`] when `stop`
/// was set.
pub fn binary_sweep<T: Score>(
    scores: ArrayView1<'_, T>,
    labels: ArrayView1<'_, bool>,
    higher_is_better: bool,
    stop: &AtomicBool,
) -> Result<PrCurve> {
    check_flat(scores.len(), labels.len())?;
    let s = scores.as_slice().map(Cow::Borrowed).unwrap_or_else(|| Cow::Owned(scores.to_vec()));
    let l = labels.as_slice().map(Cow::Borrowed).unwrap_or_else(|| Cow::Owned(labels.to_vec()));
    let src = fused::Flat { s: &s, l: &l, higher: higher_is_better };
    fused::curve(&src, |k| T::threshold(k, higher_is_better), stop)
}

/// Exact all-pairs ("multi") curve of a Q × D score matrix: every pair is an item, hard pairs
/// are positives, soft-only pairs are dropped. Equal to scikit-learn's
/// `precision_recall_curve(hard[keep], scores[keep])` with `keep` the non-ignored pairs; the
/// recall denominator is the number of hard pairs. `stop` as in [`binary_sweep`].
///
/// # Errors
/// [`GanlocError::Shape`] for an empty matrix or a mismatched `gt`;
/// [`GanlocError::NonFinite`] for a NaN or infinite score on a non-ignored pair (the first
/// one in row order); [`GanlocError::Interrupted`] when `stop` was set.
pub fn multi_sweep<T: Score>(
    scores: ArrayView2<'_, T>,
    gt: &GroundTruth<'_>,
    higher_is_better: bool,
    stop: &AtomicBool,
) -> Result<PrCurve> {
    let (nq, nd) = scores.dim();
    check_matrix(nq, nd, gt)?;
    let src = fused::Matrix { s: scores, gt, higher: higher_is_better };
    fused::curve(&src, |k| T::threshold(k, higher_is_better), stop)
}

/// Per-query outcome of a one-match-per-query method.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct MatchOutcome {
    /// Keys of the confidences of correct matches (hard pairs).
    pub pos_keys: Vec<u64>,
    /// Keys of the confidences of wrong matches.
    pub neg_keys: Vec<u64>,
    /// Per query: 1 correct, 0 wrong, −1 no match predicted, −2 ignored (soft-only pair).
    pub outcome: Vec<i8>,
    /// Queries with at least one hard match and a non-ignored prediction: the "single"
    /// protocol's recall denominator.
    pub n_relevant_queries: u64,
}

impl MatchOutcome {
    /// The "single" curve: recall denominator = queries with a hard match (ignored ones excluded).
    pub fn single_curve(&self, higher_is_better: bool) -> PrCurve {
        self.curve(self.n_relevant_queries, higher_is_better)
    }

    /// The "vprbench" curve: recall denominator = number of correct matches.
    pub fn vprbench_curve(&self, higher_is_better: bool) -> PrCurve {
        self.curve(self.pos_keys.len() as u64, higher_is_better)
    }

    fn curve(&self, n_rel: u64, higher_is_better: bool) -> PrCurve {
        let slot = |v: &[u64]| {
            let mut w = with_slot::<u64>(v.len());
            w[..v.len()].copy_from_slice(v);
            w
        };
        sort_and_curve(slot(&self.pos_keys), slot(&self.neg_keys), n_rel, |k| f64::threshold(k, higher_is_better))
    }
}

/// The error for a predicted index `b` of query `q` outside `-1..n_db` (`b` as given, which
/// may be an unsigned value beyond `i64`).
pub fn index_error(q: usize, b: &dyn std::fmt::Display, n_db: usize) -> GanlocError {
    GanlocError::shape("best_index", format!("query {q}: {b} outside -1..{n_db} (-1 = no match)"))
}

/// Labels each query's predicted match: correct when `(q, best_index[q])` is a hard pair,
/// ignored when it is a soft-only pair, no prediction when `best_index[q] == -1` (its
/// confidence is then not read, NaN allowed), wrong otherwise.
///
/// # Errors
/// [`GanlocError::Shape`] when the lengths are not `gt.n_q` or an index is outside
/// `-1..n_db`; [`GanlocError::NonFinite`] for a NaN/Inf confidence of a predicted match.
pub fn classify_matches(
    best_index: &[i64],
    confidence: &[f64],
    gt: &GroundTruth<'_>,
    higher_is_better: bool,
) -> Result<MatchOutcome> {
    let nq = gt.n_q;
    if best_index.len() != nq {
        return Err(GanlocError::shape(
            "best_index",
            format!("has {} entries but gt has {nq} queries", best_index.len()),
        ));
    }
    if confidence.len() != nq {
        return Err(GanlocError::shape(
            "confidence",
            format!("has {} entries but gt has {nq} queries", confidence.len()),
        ));
    }
    let mut out = MatchOutcome { outcome: Vec::with_capacity(nq), ..Default::default() };
    for q in 0..nq {
        let b = best_index[q];
        let has_pos = !gt.hard_row(q).is_empty();
        if b == -1 {
            out.outcome.push(-1);
            out.n_relevant_queries += u64::from(has_pos);
            continue;
        }
        if b < -1 || b as u64 >= gt.n_db as u64 {
            return Err(index_error(q, &b, gt.n_db));
        }
        let label = gt.label(q, b as usize);
        if label == Label::Ignored {
            out.outcome.push(-2);
            continue;
        }
        out.n_relevant_queries += u64::from(has_pos);
        let k = confidence[q].eff_key(higher_is_better).ok_or_else(|| {
            GanlocError::non_finite(
                "confidence",
                format!("{} at query {q}; confidences of predicted matches must be finite", confidence[q]),
            )
        })?;
        if label == Label::Positive {
            out.outcome.push(1);
            out.pos_keys.push(k);
        } else {
            out.outcome.push(0);
            out.neg_keys.push(k);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::go;
    use ndarray::array;

    fn close(a: &[f64], b: &[f64]) {
        assert_eq!(a.len(), b.len(), "{a:?} vs {b:?}");
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-12, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn binary_matches_sklearn_docstring_example() {
        // sklearn: y_true [0,0,1,1], scores [0.1,0.4,0.35,0.8]
        let c =
            binary_sweep(array![0.1f64, 0.4, 0.35, 0.8].view(), array![false, false, true, true].view(), true, &go())
                .expect("ok");
        close(&c.precision, &[0.5, 2.0 / 3.0, 0.5, 1.0, 1.0]);
        close(&c.recall, &[1.0, 1.0, 0.5, 0.5, 0.0]);
        close(&c.thresholds, &[0.1, 0.35, 0.4, 0.8]);
        assert_eq!(c.n_relevant, 2);
    }

    #[test]
    fn ties_cross_together_and_lower_is_better() {
        // scores 1,1,2 ; labels T,F,T -> thresholds [1,2]; at 1: tp 2 fp 1; at 2: tp 1 fp 0
        let c =
            binary_sweep(array![1.0f32, 1.0, 2.0].view(), array![true, false, true].view(), true, &go()).expect("ok");
        assert_eq!(c.thresholds, vec![1.0, 2.0]);
        assert_eq!(c.counts().expect("ok"), (vec![2, 1], vec![1, 0]));
        // distances: the same data negated must give the same counts, thresholds as given
        let d = binary_sweep(array![-1.0f32, -1.0, -2.0].view(), array![true, false, true].view(), false, &go())
            .expect("ok");
        assert_eq!(d.thresholds, vec![-1.0, -2.0]);
        assert_eq!((d.counts().expect("ok"), d.precision, d.recall), (c.counts().expect("ok"), c.precision, c.recall));
    }

    #[test]
    fn multi_drops_soft_pairs() {
        let s = array![[0.9f64, 0.8, 0.1], [0.7, 0.6, 0.5]];
        // hard: (0,0), (1,1); soft: (0,1) and (1,1) (the latter is hard: stays hard)
        let gt = GroundTruth::new(2, 3, &[0, 1, 2], &[0, 1], &[0, 1, 2], &[1, 1]).expect("valid");
        let c = multi_sweep(s.view(), &gt, true, &go()).expect("ok");
        // items: 0.9 P, 0.1 N, 0.7 N, 0.6 P, 0.5 N
        close(&c.thresholds, &[0.1, 0.5, 0.6, 0.7, 0.9]);
        assert_eq!(c.counts().expect("ok"), (vec![2, 2, 2, 1, 1], vec![3, 2, 1, 1, 0]));
        assert_eq!(c.n_relevant, 2);
        let bad = array![[0.9f64, f64::NAN, 0.1], [0.7, 0.6, 0.5]];
        assert!(multi_sweep(bad.view(), &gt, true, &go()).is_ok(), "NaN on an ignored pair is never read");
        let bad = array![[0.9f64, 0.2, f64::NAN], [0.7, 0.6, 0.5]];
        assert!(matches!(multi_sweep(bad.view(), &gt, true, &go()), Err(GanlocError::NonFinite { .. })));
    }

    #[test]
    fn matches_single_and_vprbench() {
        // 4 queries; hard: q0 {0}, q1 {1}, q2 {}, q3 {3}; soft: q3 {2}
        let gt = GroundTruth::new(4, 4, &[0, 1, 2, 2, 3], &[0, 1, 3], &[0, 0, 0, 0, 1], &[2]).expect("valid");
        let best = [0, 2, 1, 2];
        let conf = [0.9, 0.8, 0.7, 0.6];
        let m = classify_matches(&best, &conf, &gt, true).expect("ok");
        assert_eq!(m.outcome, vec![1, 0, 0, -2]);
        assert_eq!(m.n_relevant_queries, 2); // q0, q1 (q3 ignored, q2 has no match)
        let c = m.single_curve(true);
        close(&c.thresholds, &[0.7, 0.8, 0.9]);
        close(&c.precision, &[1.0 / 3.0, 0.5, 1.0, 1.0]);
        close(&c.recall, &[0.5, 0.5, 0.5, 0.0]);
        let v = m.vprbench_curve(true);
        close(&v.recall, &[1.0, 1.0, 1.0, 0.0]);
        assert_eq!(v.precision, c.precision);
        // -1 = no prediction: NaN confidence allowed, query still in the denominator
        let m = classify_matches(&[-1, 1, -1, 3], &[f64::NAN, 0.5, f64::NAN, 0.4], &gt, true).expect("ok");
        assert_eq!(m.outcome, vec![-1, 1, -1, 1]);
        assert_eq!(m.n_relevant_queries, 3);
        assert!(classify_matches(&[5, 0, 0, 0], &conf, &gt, true).is_err());
        assert!(classify_matches(&[-2, 0, 0, 0], &conf, &gt, true).is_err());
        assert!(classify_matches(&[0, 0, 0], &conf[..3], &gt, true).is_err());
        assert!(classify_matches(&[0, 0, 0, 0], &[f64::NAN, 0.0, 0.0, 0.0], &gt, true).is_err());
    }

    #[test]
    fn a_set_stop_interrupts_every_sweep() {
        use crate::pr::{binary_sweep_binned, multi_sweep_binned, scan_rows};
        let stop = AtomicBool::new(true);
        let s = array![[0.9f64, 0.8], [0.7, 0.6]];
        let gt = GroundTruth::new(2, 2, &[0, 1, 2], &[0, 1], &[0, 0, 0], &[]).expect("valid");
        let (f, l) = (array![0.5f32, 0.2], array![true, false]);
        let int = |e: GanlocError| assert_eq!(e, GanlocError::Interrupted);
        int(multi_sweep(s.view(), &gt, true, &stop).expect_err("stopped"));
        int(multi_sweep_binned(s.view(), &gt, true, 8, &stop).expect_err("stopped"));
        int(binary_sweep(f.view(), l.view(), true, &stop).expect_err("stopped"));
        int(binary_sweep_binned(f.view(), l.view(), true, 8, &stop).expect_err("stopped"));
        int(scan_rows(s.view(), Some(&gt), true, &stop).expect_err("stopped"));
    }
}
