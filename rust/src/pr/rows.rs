//! Per-query work on a score matrix: best match and rank of the first true match, one row per
//! rayon task.

use std::borrow::Cow;
use std::sync::atomic::AtomicBool;

use ndarray::parallel::prelude::*;
use ndarray::{ArrayView2, Axis};

use super::gt::GroundTruth;
use super::keys::{key, key32, unkey, unkey32, RadixKey};
use crate::error::{GanlocError, Result};
use crate::parallel::stopped;

/// A score element type (`f32` or `f64`); comparisons are done in `f64`, sorting on keys of
/// the type's own width.
pub trait Score: Copy + Send + Sync + 'static {
    /// The order-preserving sort key of this type.
    type Key: RadixKey;
    /// The value as `f64` (exact for both types).
    fn to_f64(self) -> f64;
    /// The key of the effective score (the value, or its negation when lower is better);
    /// `None` for NaN and infinities.
    fn eff_key(self, higher_is_better: bool) -> Option<Self::Key>;
    /// The score (as given, not negated) whose effective key is `k`.
    fn threshold(k: Self::Key, higher_is_better: bool) -> f64;
}

/// [`Score`] for one float type, sorted on the keys of `$key`/`$unkey` (`f64::from` is exact,
/// the identity for `f64`).
macro_rules! impl_score {
    ($f:ty, $k:ty, $key:ident, $unkey:ident) => {
        impl Score for $f {
            type Key = $k;
            #[inline]
            fn to_f64(self) -> f64 {
                f64::from(self)
            }
            #[inline(always)]
            fn eff_key(self, higher: bool) -> Option<$k> {
                self.is_finite().then(|| $key(if higher { self } else { -self }))
            }
            #[inline]
            fn threshold(k: $k, higher: bool) -> f64 {
                let e = $unkey(k);
                f64::from(if higher { e } else { -e })
            }
        }
    };
}

impl_score!(f32, u32, key32, unkey32);
impl_score!(f64, u64, key, unkey);

/// Per-query results of [`scan_rows`].
#[derive(Clone, Debug, PartialEq)]
pub struct RowScan {
    /// Best database index per query: the highest effective score, the lowest index among ties.
    pub best_index: Vec<i64>,
    /// The score of that entry (as given, not negated).
    pub best_score: Vec<f64>,
    /// 0-based rank of the query's best hard match among all non-ignored database entries
    /// (ties broken by lower index first, as for `best_index`), −1 when the query has no hard
    /// match or no ground truth was given. Recall@K is the fraction of queries with a hard
    /// match whose rank is `< K`.
    pub rank: Vec<i64>,
}

/// A row as a contiguous slice (copied only when the view is strided).
fn row_slice<T: Score>(r: ndarray::ArrayView1<'_, T>) -> Cow<'_, [T]> {
    match r.to_slice() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(r.to_vec()),
    }
}

/// The effective score: larger is better.
#[inline(always)]
fn eff<T: Score>(v: T, higher: bool) -> f64 {
    if higher {
        v.to_f64()
    } else {
        -v.to_f64()
    }
}

fn not_finite(q: usize, j: usize, v: f64) -> GanlocError {
    GanlocError::non_finite("scores", format!("{v} at [{q}, {j}]; scores must be finite"))
}

fn scan_row<T: Score>(q: usize, row: &[T], hard: &[i64], soft: &[i64], higher: bool) -> Result<(i64, f64, i64)> {
    // The best hard match (lowest index among equal scores) fixes the rank's reference.
    let mut pbest: Option<(usize, f64)> = None;
    for &p in hard {
        let p = p as usize;
        let e = eff(row[p], higher);
        if !e.is_finite() {
            return Err(not_finite(q, p, row[p].to_f64()));
        }
        if pbest.is_none_or(|(_, b)| e > b) {
            pbest = Some((p, e));
        }
    }
    let mut best_j = 0usize;
    let mut best_e = f64::NEG_INFINITY;
    let mut rank = 0i64;
    let mut si = 0usize;
    for (j, &v) in row.iter().enumerate() {
        let e = eff(v, higher);
        if !e.is_finite() {
            return Err(not_finite(q, j, v.to_f64()));
        }
        if e > best_e || j == 0 {
            best_e = e;
            best_j = j;
        }
        if let Some((p, pe)) = pbest {
            if e > pe || (e == pe && j < p) {
                // soft-only entries do not take a slot; other hard matches never rank ahead of p
                while si < soft.len() && (soft[si] as usize) < j {
                    si += 1;
                }
                if !(si < soft.len() && soft[si] as usize == j) {
                    rank += 1;
                }
            }
        }
    }
    let rank = if pbest.is_some() { rank } else { -1 };
    Ok((best_j as i64, row[best_j].to_f64(), rank))
}

/// Best match and rank of the first true match of every query row of `scores` (Q × D).
///
/// Without `gt`, `rank` is all −1. The best match is the largest score (`higher_is_better`)
/// or the smallest one, the lowest database index among ties (NumPy's `argmax`/`argmin`).
/// `stop` is checked before every row.
///
/// # Errors
/// [`GanlocError::Shape`] for an empty matrix or when `gt` is not Q × D;
/// [`GanlocError::NonFinite`] for a NaN or infinite score (the first one in row order);
/// [`GanlocError::Interrupted`] when `stop` was set.
pub fn scan_rows<T: Score>(
    scores: ArrayView2<'_, T>,
    gt: Option<&GroundTruth<'_>>,
    higher_is_better: bool,
    stop: &AtomicBool,
) -> Result<RowScan> {
    let (nq, nd) = scores.dim();
    if nq == 0 || nd == 0 {
        return Err(GanlocError::shape("scores", format!("must be non-empty, got shape ({nq}, {nd})")));
    }
    if let Some(g) = gt {
        if (g.n_q, g.n_db) != (nq, nd) {
            return Err(GanlocError::shape("gt", format!("is {} x {} but scores is {nq} x {nd}", g.n_q, g.n_db)));
        }
    }
    let per_row: Vec<Result<(i64, f64, i64)>> = scores
        .axis_iter(Axis(0))
        .into_par_iter()
        .enumerate()
        .map(|(q, r)| {
            stopped(stop)?;
            let row = row_slice(r);
            let (hard, soft): (&[i64], &[i64]) = match gt {
                Some(g) => (g.hard_row(q), g.soft_row(q)),
                None => (&[], &[]),
            };
            scan_row(q, &row, hard, soft, higher_is_better)
        })
        .collect();
    let mut out = RowScan {
        best_index: Vec::with_capacity(nq),
        best_score: Vec::with_capacity(nq),
        rank: Vec::with_capacity(nq),
    };
    for r in per_row {
        let (b, s, k) = r?;
        out.best_index.push(b);
        out.best_score.push(s);
        out.rank.push(k);
    }
    Ok(out)
}

/// Best database index and its score per query (see [`scan_rows`]; not interruptible).
///
/// # Errors
/// As [`scan_rows`].
pub fn best_matches<T: Score>(scores: ArrayView2<'_, T>, higher_is_better: bool) -> Result<(Vec<i64>, Vec<f64>)> {
    let s = scan_rows(scores, None, higher_is_better, &AtomicBool::new(false))?;
    Ok((s.best_index, s.best_score))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::go;
    use ndarray::array;

    #[test]
    fn argmax_lowest_index_and_ranks() {
        let s = array![[0.1f32, 0.9, 0.9, 0.3], [0.5, 0.5, 0.2, 0.7], [0.0, 0.0, 0.0, 0.0]];
        // q0: hard {2} -> 0.9 tied with j=1 (lower index ranks first) -> rank 1
        // q1: hard {0, 1} -> best hard is 0 (0.5, lowest index); ahead: j=3 (0.7) -> rank 1,
        //     soft {3} makes j=3 ignored -> rank 0 with soft
        // q2: no hard match
        let gt = GroundTruth::new(3, 4, &[0, 1, 3, 3], &[2, 0, 1], &[0, 0, 0, 0], &[]).expect("valid");
        let r = scan_rows(s.view(), Some(&gt), true, &go()).expect("ok");
        assert_eq!(r.best_index, vec![1, 3, 0]);
        assert_eq!(r.best_score, vec![0.9f32 as f64, 0.7f32 as f64, 0.0]);
        assert_eq!(r.rank, vec![1, 1, -1]);
        let gts = GroundTruth::new(3, 4, &[0, 1, 3, 3], &[2, 0, 1], &[0, 0, 1, 1], &[3]).expect("valid");
        let r = scan_rows(s.view(), Some(&gts), true, &go()).expect("ok");
        assert_eq!(r.rank, vec![1, 0, -1]);
        // lower is better: argmin, lowest index
        let r = scan_rows(s.view(), Some(&gt), false, &go()).expect("ok");
        assert_eq!(r.best_index, vec![0, 2, 0]);
        // q0: hard {2} = 0.9, ahead: 0.1, 0.3 and j=1 (0.9, lower index) -> 3
        assert_eq!(r.rank, vec![3, 1, -1]);
    }

    #[test]
    fn strided_view_and_errors() {
        let s = array![[0.1f64, 0.2], [0.4, 0.3]];
        let t = s.t();
        let r = best_matches(t, true).expect("ok");
        assert_eq!(r.0, vec![1, 1]);
        let bad = array![[0.1f64, f64::NAN]];
        match best_matches(bad.view(), true) {
            Err(GanlocError::NonFinite { msg, .. }) => assert!(msg.contains("[0, 1]"), "{msg}"),
            other => panic!("expected NonFinite, got {other:?}"),
        }
        let inf = array![[f64::INFINITY, 0.0]];
        assert!(best_matches(inf.view(), false).is_err());
        let empty = ndarray::Array2::<f32>::zeros((0, 3));
        assert!(matches!(best_matches(empty.view(), true), Err(GanlocError::Shape { .. })));
    }
}
