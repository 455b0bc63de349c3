//! The precision–recall curve ([`PrCurve`]), the sweep it is built from ([`Sweep`]), and the
//! builders shared by the exact sweeps (`sweep`, `fused`) and the binned one: the types
//! every sweep produces live here, so the sweep modules depend on this one and not on each
//! other.

use rayon::prelude::*;

use super::gt::GroundTruth;
use super::keys::{radix_sort, RadixKey};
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
                (_, i, j) = next_key(pos, neg, i, j);
                n += 1;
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
                let (t, f) = ((np - i) as u64, (nn - j) as u64);
                let k;
                (k, i, j) = next_key(pos, neg, i, j);
                th[o] = threshold(k);
                tp[o] = t;
                fp[o] = f;
                pr[o] = t as f64 / (t + f) as f64;
                re[o] = if n_relevant > 0 { t as f64 / den } else { 0.0 };
            }
        });
    }
    c.precision[total] = 1.0;
    c.recall[total] = 0.0;
    c
}

/// One step of the merge of `pos` and `neg` (sorted, each ending with a sentinel above every
/// key) from positions `(i, j)`: the smallest key there and the positions after all its copies.
#[inline(always)]
fn next_key<K: RadixKey>(pos: &[K], neg: &[K], mut i: usize, mut j: usize) -> (K, usize, usize) {
    let (a, b) = (pos[i], neg[j]);
    let k = a.min(b);
    i += usize::from(a == k);
    j += usize::from(b == k);
    while pos[i] == k {
        i += 1;
    }
    while neg[j] == k {
        j += 1;
    }
    (k, i, j)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parallel_curve_equals_sequential_count() {
        let mut next = crate::testing::xorshift(7);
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
