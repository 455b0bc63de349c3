//! The exact threshold sweep and the precision–recall curve built from it.

use std::borrow::Cow;

use ndarray::{ArrayView1, ArrayView2};
use rayon::prelude::*;

use super::fused;
use super::gt::{GroundTruth, Label};
use super::keys::{radix_sort, RadixKey};
use super::rows::Score;
use crate::error::{GanlocError, Result};

/// Cumulative counts at every distinct threshold, strictest first.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sweep {
    /// Thresholds as score values, strictest first (decreasing for higher-is-better scores,
    /// increasing for lower-is-better ones).
    pub thresholds: Vec<f64>,
    /// Positives whose score passes each threshold (non-decreasing).
    pub tp: Vec<u64>,
    /// Negatives whose score passes each threshold (non-decreasing).
    pub fp: Vec<u64>,
}

/// A precision–recall curve in scikit-learn's `precision_recall_curve` layout.
#[derive(Clone, Debug, PartialEq)]
pub struct PrCurve {
    /// `TP / (TP + FP)` per threshold, then 1.0 (the end point). Length `n + 1`.
    pub precision: Vec<f64>,
    /// `TP / n_relevant` per threshold, then 0.0 (0 everywhere when `n_relevant` is 0). Length `n + 1`.
    pub recall: Vec<f64>,
    /// The `n` thresholds, most permissive first.
    pub thresholds: Vec<f64>,
    /// True positives per threshold (length `n`), or empty when not stored (large exact
    /// sweeps skip writing them; [`PrCurve::counts`] recovers them exactly).
    pub tp: Vec<u64>,
    /// False positives per threshold (length `n`), or empty when not stored.
    pub fp: Vec<u64>,
    /// When `tp`/`fp` are not stored: the false positives of the final points whose TP is 0
    /// (the only counts precision and recall cannot give back).
    pub fp_tail: Vec<u64>,
    /// The recall denominator.
    pub n_relevant: u64,
}

impl PrCurve {
    /// `(tp, fp)` per threshold: the stored arrays, or recovered exactly from the curve.
    ///
    /// Recovery: `tp = rint(recall · n_relevant)` and `tp + fp = rint(tp / precision)` (for
    /// `tp > 0`) are exact, because `recall` and `precision` are correctly rounded quotients of
    /// integers below 2^50, so the relative error of each product or quotient stays below
    /// 2^-51 and the absolute error below 0.5; points with `tp = 0` take `fp` from `fp_tail`.
    ///
    /// # Errors
    /// [`GanlocError::Shape`] when the arrays do not fit together.
    pub fn counts(&self) -> Result<(Vec<u64>, Vec<u64>)> {
        let n = self.thresholds.len();
        if self.tp.len() == n && self.fp.len() == n {
            return Ok((self.tp.clone(), self.fp.clone()));
        }
        if self.precision.len() != n + 1 || self.recall.len() != n + 1 {
            return Err(GanlocError::shape("curve", "precision and recall must have one entry more than thresholds"));
        }
        let den = self.n_relevant as f64;
        let tp: Vec<u64> =
            self.recall[..n].iter().map(|&r| if self.n_relevant > 0 { (r * den).round() as u64 } else { 0 }).collect();
        let n_zero = tp.iter().rev().take_while(|&&t| t == 0).count();
        if n_zero != self.fp_tail.len() {
            return Err(GanlocError::shape(
                "curve",
                format!("fp_tail has {} entries for {n_zero} points with TP = 0", self.fp_tail.len()),
            ));
        }
        let mut fp: Vec<u64> =
            tp[..n - n_zero].iter().zip(&self.precision).map(|(&t, &p)| (t as f64 / p).round() as u64 - t).collect();
        fp.extend_from_slice(&self.fp_tail);
        Ok((tp, fp))
    }

    /// Reverses `sweep` into scikit-learn's order and appends the (1, 0) end point.
    pub fn from_sweep(sweep: Sweep, n_relevant: u64) -> Self {
        let Sweep { mut thresholds, mut tp, mut fp } = sweep;
        thresholds.reverse();
        tp.reverse();
        fp.reverse();
        let n = tp.len();
        let mut precision = Vec::with_capacity(n + 1);
        let mut recall = Vec::with_capacity(n + 1);
        let den = n_relevant as f64;
        for (&t, &f) in tp.iter().zip(&fp) {
            let ps = t + f;
            precision.push(if ps != 0 { t as f64 / ps as f64 } else { 0.0 });
            recall.push(if n_relevant > 0 { t as f64 / den } else { 0.0 });
        }
        precision.push(1.0);
        recall.push(0.0);
        Self { precision, recall, thresholds, tp, fp, fp_tail: Vec::new(), n_relevant }
    }
}

/// The curve of sorted (ascending) keys of positives and negatives, built directly in
/// scikit-learn's order: at each distinct key `k`, TP and FP count the items with key `≥ k`.
///
/// `threshold` maps a key back to the threshold reported (the score as given).
pub fn curve_from_sorted<K: RadixKey>(
    pos: &[K],
    neg: &[K],
    n_relevant: u64,
    threshold: impl Fn(K) -> f64 + Sync,
) -> PrCurve {
    let with_sentinel = |v: &[K]| {
        let mut w = Vec::with_capacity(v.len() + 1);
        w.extend_from_slice(v);
        w.push(K::SENTINEL);
        w
    };
    curve_sentinel(&with_sentinel(pos), &with_sentinel(neg), n_relevant, threshold)
}

/// Sorts both key sets (in parallel) and builds the curve. Each vector holds its keys and then
/// one slot that is overwritten with the sentinel (see [`with_slot`]).
pub(crate) fn sort_and_curve<K: RadixKey>(
    mut pos: Vec<K>,
    mut neg: Vec<K>,
    n_relevant: u64,
    threshold: impl Fn(K) -> f64 + Sync,
) -> PrCurve {
    let (np, nn) = (pos.len() - 1, neg.len() - 1);
    pos[np] = K::SENTINEL;
    neg[nn] = K::SENTINEL;
    rayon::join(|| radix_sort(&mut pos[..np]), || radix_sort(&mut neg[..nn]));
    curve_sentinel(&pos, &neg, n_relevant, threshold)
}

/// A zeroed key buffer of `n` keys plus the sentinel slot.
pub(crate) fn with_slot<K: RadixKey>(n: usize) -> Vec<K> {
    vec![K::default(); n + 1]
}

/// [`curve_from_sorted`] on slices that end with one [`RadixKey::SENTINEL`] each (larger than
/// every key), which keeps the merge free of end checks. Large inputs are cut into key ranges
/// (at keys of the larger set, so equal keys stay together) that are counted, then filled, in
/// parallel.
fn curve_sentinel<K: RadixKey>(pos: &[K], neg: &[K], n_relevant: u64, threshold: impl Fn(K) -> f64 + Sync) -> PrCurve {
    let (np, nn) = (pos.len() - 1, neg.len() - 1);
    let n_ranges = if np + nn < 1 << 16 { 1 } else { 4 * rayon::current_num_threads().max(1) };
    let big = if np >= nn { &pos[..np] } else { &neg[..nn] };
    let mut splits: Vec<K> = (1..n_ranges).map(|r| big[big.len() * r / n_ranges]).collect();
    splits.dedup();
    let mut bounds = Vec::with_capacity(splits.len() + 2);
    bounds.push((0usize, 0usize));
    for &s in &splits {
        bounds.push((pos[..np].partition_point(|&x| x < s), neg[..nn].partition_point(|&x| x < s)));
    }
    bounds.push((np, nn));
    let ranges: Vec<((usize, usize), (usize, usize))> = bounds.windows(2).map(|w| (w[0], w[1])).collect();
    // Within a range, reading one past its end sees the next range's first key (or the
    // sentinel), which is larger than all of the range's keys: no bounds checks needed.
    let lens: Vec<usize> = ranges
        .par_iter()
        .map(|&((mut i, mut j), (i1, j1))| {
            let mut n = 0;
            while i < i1 || j < j1 {
                let (a, b) = (pos[i], neg[j]);
                let k = a.min(b);
                n += 1;
                i += usize::from(a == k);
                j += usize::from(b == k);
                while pos[i] == k {
                    i += 1;
                }
                while neg[j] == k {
                    j += 1;
                }
            }
            n
        })
        .collect();
    let total: usize = lens.iter().sum();
    let mut c = PrCurve {
        precision: vec![0.0; total + 1],
        recall: vec![0.0; total + 1],
        thresholds: vec![0.0; total],
        tp: vec![0; total],
        fp: vec![0; total],
        fp_tail: Vec::new(),
        n_relevant,
    };
    let den = n_relevant as f64;
    {
        let parts = split_many(&mut c.thresholds, &lens)
            .into_iter()
            .zip(split_many(&mut c.tp, &lens))
            .zip(split_many(&mut c.fp, &lens))
            .zip(split_many(&mut c.precision[..total], &lens))
            .zip(split_many(&mut c.recall[..total], &lens))
            .zip(ranges)
            .collect::<Vec<_>>();
        parts.into_par_iter().for_each(|(((((th, tp), fp), pr), re), ((mut i, mut j), _))| {
            for o in 0..th.len() {
                let (a, b) = (pos[i], neg[j]);
                let k = a.min(b);
                let (t, f) = ((np - i) as u64, (nn - j) as u64);
                th[o] = threshold(k);
                tp[o] = t;
                fp[o] = f;
                pr[o] = t as f64 / (t + f) as f64;
                re[o] = if n_relevant > 0 { t as f64 / den } else { 0.0 };
                i += usize::from(a == k);
                j += usize::from(b == k);
                while pos[i] == k {
                    i += 1;
                }
                while neg[j] == k {
                    j += 1;
                }
            }
        });
    }
    c.precision[total] = 1.0;
    c.recall[total] = 0.0;
    c
}

/// Cuts `buf` into consecutive slices of the given lengths (which must sum to `buf.len()`).
pub(crate) fn split_many<'a, K>(mut buf: &'a mut [K], lens: &[usize]) -> Vec<&'a mut [K]> {
    let mut out = Vec::with_capacity(lens.len());
    for &l in lens {
        let (a, b) = std::mem::take(&mut buf).split_at_mut(l);
        out.push(a);
        buf = b;
    }
    out
}

/// Exact curve of flat `(scores, labels)`: `sklearn.metrics.precision_recall_curve(labels,
/// scores)` for `higher_is_better`, and the same on the negated scores otherwise (thresholds
/// reported as given). The recall denominator is the number of positive labels.
///
/// # Errors
/// [`GanlocError::Shape`] for empty or different-length inputs; [`GanlocError::NonFinite`]
/// for a NaN or infinite score (the first one).
pub fn binary_sweep<T: Score>(
    scores: ArrayView1<'_, T>,
    labels: ArrayView1<'_, bool>,
    higher_is_better: bool,
) -> Result<PrCurve> {
    check_flat(scores.len(), labels.len())?;
    let s = scores.as_slice().map(Cow::Borrowed).unwrap_or_else(|| Cow::Owned(scores.to_vec()));
    let l = labels.as_slice().map(Cow::Borrowed).unwrap_or_else(|| Cow::Owned(labels.to_vec()));
    fused::curve(&fused::Flat { s: &s, l: &l, higher: higher_is_better }, |k| T::threshold(k, higher_is_better))
}

pub(crate) fn check_flat(ns: usize, nl: usize) -> Result<()> {
    if ns == 0 {
        return Err(GanlocError::shape("scores", "must be non-empty"));
    }
    if ns != nl {
        return Err(GanlocError::shape("labels", format!("has {nl} entries but scores has {ns}")));
    }
    Ok(())
}

pub(crate) fn check_matrix(nq: usize, nd: usize, gt: &GroundTruth<'_>) -> Result<()> {
    if nq == 0 || nd == 0 {
        return Err(GanlocError::shape("scores", format!("must be non-empty, got shape ({nq}, {nd})")));
    }
    if (gt.n_q, gt.n_db) != (nq, nd) {
        return Err(GanlocError::shape("gt", format!("is {} x {} but scores is {nq} x {nd}", gt.n_q, gt.n_db)));
    }
    Ok(())
}

/// Exact all-pairs ("multi") curve of a Q × D score matrix: every pair is an item, hard pairs
/// are positives, soft-only pairs are dropped. Equal to scikit-learn's
/// `precision_recall_curve(hard[keep], scores[keep])` with `keep` the non-ignored pairs; the
/// recall denominator is the number of hard pairs.
///
/// # Errors
/// [`GanlocError::Shape`] for an empty matrix or a mismatched `gt`;
/// [`GanlocError::NonFinite`] for a NaN or infinite score on a non-ignored pair (the first
/// one in row order).
pub fn multi_sweep<T: Score>(
    scores: ArrayView2<'_, T>,
    gt: &GroundTruth<'_>,
    higher_is_better: bool,
) -> Result<PrCurve> {
    let (nq, nd) = scores.dim();
    check_matrix(nq, nd, gt)?;
    fused::curve(&fused::Matrix { s: scores, gt, higher: higher_is_better }, |k| T::threshold(k, higher_is_better))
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
        let c = binary_sweep(array![0.1f64, 0.4, 0.35, 0.8].view(), array![false, false, true, true].view(), true)
            .expect("ok");
        close(&c.precision, &[0.5, 2.0 / 3.0, 0.5, 1.0, 1.0]);
        close(&c.recall, &[1.0, 1.0, 0.5, 0.5, 0.0]);
        close(&c.thresholds, &[0.1, 0.35, 0.4, 0.8]);
        assert_eq!(c.n_relevant, 2);
    }

    #[test]
    fn ties_cross_together_and_lower_is_better() {
        // scores 1,1,2 ; labels T,F,T -> thresholds [1,2]; at 1: tp 2 fp 1; at 2: tp 1 fp 0
        let c = binary_sweep(array![1.0f32, 1.0, 2.0].view(), array![true, false, true].view(), true).expect("ok");
        assert_eq!(c.thresholds, vec![1.0, 2.0]);
        assert_eq!(c.counts().expect("ok"), (vec![2, 1], vec![1, 0]));
        // distances: the same data negated must give the same counts, thresholds as given
        let d = binary_sweep(array![-1.0f32, -1.0, -2.0].view(), array![true, false, true].view(), false).expect("ok");
        assert_eq!(d.thresholds, vec![-1.0, -2.0]);
        assert_eq!((d.counts().expect("ok"), d.precision, d.recall), (c.counts().expect("ok"), c.precision, c.recall));
    }

    #[test]
    fn multi_drops_soft_pairs() {
        let s = array![[0.9f64, 0.8, 0.1], [0.7, 0.6, 0.5]];
        // hard: (0,0), (1,1); soft: (0,1) and (1,1) (the latter is hard: stays hard)
        let gt = GroundTruth::new(2, 3, &[0, 1, 2], &[0, 1], &[0, 1, 2], &[1, 1]).expect("valid");
        let c = multi_sweep(s.view(), &gt, true).expect("ok");
        // items: 0.9 P, 0.1 N, 0.7 N, 0.6 P, 0.5 N
        close(&c.thresholds, &[0.1, 0.5, 0.6, 0.7, 0.9]);
        assert_eq!(c.counts().expect("ok"), (vec![2, 2, 2, 1, 1], vec![3, 2, 1, 1, 0]));
        assert_eq!(c.n_relevant, 2);
        let bad = array![[0.9f64, f64::NAN, 0.1], [0.7, 0.6, 0.5]];
        assert!(multi_sweep(bad.view(), &gt, true).is_ok(), "NaN on an ignored pair is never read");
        let bad = array![[0.9f64, 0.2, f64::NAN], [0.7, 0.6, 0.5]];
        assert!(matches!(multi_sweep(bad.view(), &gt, true), Err(GanlocError::NonFinite { .. })));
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
    fn parallel_curve_equals_sequential_count() {
        let mut st = 7u64;
        let mut next = || {
            st ^= st << 13;
            st ^= st >> 7;
            st ^= st << 17;
            st
        };
        for levels in [3u64, 1000, 1 << 40] {
            let mut pos: Vec<u64> = (0..150_000).map(|_| next() % levels).collect();
            let mut neg: Vec<u64> = (0..90_000).map(|_| next() % levels).collect();
            radix_sort(&mut pos);
            radix_sort(&mut neg);
            let c = curve_from_sorted(&pos, &neg, 150_000, |k| k as f64);
            // reference: every distinct key, counts of keys >= it
            let mut all: Vec<u64> = pos.iter().chain(&neg).copied().collect();
            all.sort_unstable();
            all.dedup();
            assert_eq!(c.thresholds.len(), all.len());
            for (o, &k) in all.iter().enumerate().step_by(97) {
                let tp = pos.len() - pos.partition_point(|&x| x < k);
                let fp = neg.len() - neg.partition_point(|&x| x < k);
                assert_eq!((c.thresholds[o], c.tp[o], c.fp[o]), (k as f64, tp as u64, fp as u64));
                assert_eq!(c.precision[o], tp as f64 / (tp + fp) as f64);
            }
            assert_eq!((c.precision[all.len()], c.recall[all.len()]), (1.0, 0.0));
        }
    }

    #[test]
    fn empty_sweep_is_end_point_only() {
        let c = PrCurve::from_sweep(Sweep::default(), 3);
        assert_eq!((c.precision, c.recall, c.thresholds.len()), (vec![1.0], vec![0.0], 0));
    }
}
