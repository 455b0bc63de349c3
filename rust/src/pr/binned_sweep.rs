//! The binned sweep: a histogram instead of a sort, for ≥ 1e8 scores.
//!
//! The effective scores' range `[lo, hi]` is cut at `n_bins` equally spaced edges
//! `e_k = lo + (hi − lo)·k / n_bins`, `k = 0..n_bins`; each item is counted in the bin of the
//! largest edge `≤` its effective score (checked against the edges themselves, so rounding never
//! misplaces an item). The curve has one threshold per non-empty bin, its edge, and the counts
//! there are the *exact* counts of items scoring at or past that edge.
//!
//! **Error bound.** Every point of the binned curve is a point of the exact curve (the one at
//! the smallest distinct score `≥` the edge). Between two consecutive binned points the exact
//! curve only adds the items of one bin, so no exact point lies further than
//! [`Binned::max_recall_gap`] `= max_k positives(bin k) / n_relevant` in recall from the binned
//! curve, and precision is bracketed by the two neighbouring binned points' counts.

use std::sync::atomic::AtomicBool;

use ndarray::{ArrayView1, ArrayView2};
use rayon::prelude::*;

use super::curve::{check_flat, check_matrix, PrCurve, Sweep};
use super::gt::{GroundTruth, Label, RowLabeler};
use super::rows::Score;
use crate::error::{GanlocError, Result};
use crate::parallel::stopped;

/// A binned curve and its error bound.
#[derive(Clone, Debug, PartialEq)]
pub struct Binned {
    /// The curve (thresholds are bin edges).
    pub curve: PrCurve,
    /// Number of bins asked for.
    pub n_bins: usize,
    /// The largest number of positives in one bin.
    pub max_bin_positives: u64,
    /// `max_bin_positives / n_relevant` (0 when there are no positives): the largest recall
    /// step of the exact curve that the binned one can hide.
    pub max_recall_gap: f64,
}

/// The largest number of bins accepted.
pub const MAX_BINS: usize = 1 << 24;

trait Items: Sync {
    fn n_chunks(&self) -> usize;
    /// Calls `f(effective score, is_positive)` for every non-ignored item of chunk `c`.
    fn visit<F: FnMut(f64, bool)>(&self, c: usize, f: F) -> Result<()>;
}

const CHUNK: usize = 1 << 16;

struct Flat<'a, T> {
    s: ArrayView1<'a, T>,
    l: ArrayView1<'a, bool>,
    higher: bool,
}

impl<T: Score> Items for Flat<'_, T> {
    fn n_chunks(&self) -> usize {
        self.s.len().div_ceil(CHUNK)
    }

    fn visit<F: FnMut(f64, bool)>(&self, c: usize, mut f: F) -> Result<()> {
        let a = c * CHUNK;
        let b = (a + CHUNK).min(self.s.len());
        for i in a..b {
            let x = self.s[i].to_f64();
            if !x.is_finite() {
                return Err(GanlocError::non_finite("scores", format!("{x} at index {i}; scores must be finite")));
            }
            f(if self.higher { x } else { -x }, self.l[i]);
        }
        Ok(())
    }
}

struct Matrix<'a, T> {
    s: ArrayView2<'a, T>,
    gt: &'a GroundTruth<'a>,
    higher: bool,
}

impl<T: Score> Items for Matrix<'_, T> {
    fn n_chunks(&self) -> usize {
        self.s.nrows()
    }

    fn visit<F: FnMut(f64, bool)>(&self, q: usize, mut f: F) -> Result<()> {
        let mut lab = RowLabeler::new(self.gt.hard_row(q), self.gt.soft_row(q));
        for (j, &v) in self.s.row(q).iter().enumerate() {
            let l = lab.next(j as i64);
            if l == Label::Ignored {
                continue;
            }
            let x = v.to_f64();
            if !x.is_finite() {
                return Err(GanlocError::non_finite("scores", format!("{x} at [{q}, {j}]; scores must be finite")));
            }
            f(if self.higher { x } else { -x }, l == Label::Positive);
        }
        Ok(())
    }
}

/// Runs `work(chunk, acc)` over all chunks with one accumulator per thread, then merges
/// (`stop` is checked before every chunk).
fn per_thread<I: Items, A: Send>(
    items: &I,
    init: impl Fn() -> A + Sync,
    work: impl Fn(usize, &mut A) -> Result<()> + Sync,
    stop: &AtomicBool,
) -> Result<Vec<A>> {
    let n = items.n_chunks();
    let groups = rayon::current_num_threads().max(1).min(n.max(1));
    (0..groups)
        .into_par_iter()
        .map(|g| {
            let mut acc = init();
            for c in (g..n).step_by(groups) {
                stopped(stop)?;
                work(c, &mut acc)?;
            }
            Ok(acc)
        })
        .collect()
}

fn binned<I: Items>(items: &I, n_bins: usize, higher: bool, stop: &AtomicBool) -> Result<Binned> {
    if n_bins == 0 || n_bins > MAX_BINS {
        return Err(GanlocError::parameter(
            "binned",
            format!("must be a number of bins in 1..={MAX_BINS}, got {n_bins}"),
        ));
    }
    let ranges = per_thread(
        items,
        || (f64::INFINITY, f64::NEG_INFINITY),
        |c, acc| {
            items.visit(c, |e, _| {
                acc.0 = acc.0.min(e);
                acc.1 = acc.1.max(e);
            })
        },
        stop,
    )?;
    let lo = ranges.iter().map(|r| r.0).fold(f64::INFINITY, f64::min);
    let hi = ranges.iter().map(|r| r.1).fold(f64::NEG_INFINITY, f64::max);
    if lo > hi {
        // every item ignored
        return Ok(Binned {
            curve: PrCurve::from_sweep(Sweep::default(), 0),
            n_bins,
            max_bin_positives: 0,
            max_recall_gap: 0.0,
        });
    }
    let width = hi - lo;
    if !width.is_finite() {
        return Err(GanlocError::parameter("binned", format!("score range [{lo}, {hi}] is too wide to bin")));
    }
    let edges: Vec<f64> = (0..n_bins).map(|k| lo + width * (k as f64 / n_bins as f64)).collect();
    let inv = if width > 0.0 { n_bins as f64 / width } else { 0.0 };
    let bin = |e: f64| -> usize {
        let mut k = (((e - lo) * inv) as usize).min(n_bins - 1);
        while k + 1 < n_bins && e >= edges[k + 1] {
            k += 1;
        }
        while k > 0 && e < edges[k] {
            k -= 1;
        }
        k
    };
    let hists = per_thread(
        items,
        || (vec![0u64; n_bins], vec![0u64; n_bins]),
        |c, acc| {
            items.visit(c, |e, p| {
                let k = bin(e);
                if p {
                    acc.0[k] += 1;
                } else {
                    acc.1[k] += 1;
                }
            })
        },
        stop,
    )?;
    let (mut hp, mut hn) = (vec![0u64; n_bins], vec![0u64; n_bins]);
    for (p, n) in hists {
        hp.iter_mut().zip(p).for_each(|(a, b)| *a += b);
        hn.iter_mut().zip(n).for_each(|(a, b)| *a += b);
    }
    let mut s = Sweep::default();
    let (mut tp, mut fp) = (0u64, 0u64);
    for k in (0..n_bins).rev() {
        if hp[k] + hn[k] == 0 {
            continue;
        }
        tp += hp[k];
        fp += hn[k];
        s.thresholds.push(if higher { edges[k] } else { -edges[k] });
        s.tp.push(tp);
        s.fp.push(fp);
    }
    let max_bin_positives = hp.iter().copied().max().unwrap_or(0);
    let max_recall_gap = if tp > 0 { max_bin_positives as f64 / tp as f64 } else { 0.0 };
    Ok(Binned { curve: PrCurve::from_sweep(s, tp), n_bins, max_bin_positives, max_recall_gap })
}

/// Binned version of [`super::binary_sweep`] (see the module docs for the error bound;
/// `stop` is checked per chunk).
///
/// # Errors
/// As [`super::binary_sweep`], plus [`GanlocError::Parameter`] for `n_bins` outside
/// `1..=MAX_BINS` or a score range too wide to represent.
pub fn binary_sweep_binned<T: Score>(
    scores: ArrayView1<'_, T>,
    labels: ArrayView1<'_, bool>,
    higher_is_better: bool,
    n_bins: usize,
    stop: &AtomicBool,
) -> Result<Binned> {
    check_flat(scores.len(), labels.len())?;
    binned(&Flat { s: scores, l: labels, higher: higher_is_better }, n_bins, higher_is_better, stop)
}

/// Binned version of [`super::multi_sweep`] (see the module docs for the error bound).
///
/// # Errors
/// As [`super::multi_sweep`], plus those of [`binary_sweep_binned`].
pub fn multi_sweep_binned<T: Score>(
    scores: ArrayView2<'_, T>,
    gt: &GroundTruth<'_>,
    higher_is_better: bool,
    n_bins: usize,
    stop: &AtomicBool,
) -> Result<Binned> {
    let (nq, nd) = scores.dim();
    check_matrix(nq, nd, gt)?;
    binned(&Matrix { s: scores, gt, higher: higher_is_better }, n_bins, higher_is_better, stop)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pr::binary_sweep;
    use crate::testing::{go, xorshift};
    use ndarray::Array1;

    #[test]
    fn binned_points_are_exact_points() {
        let mut next = xorshift(99);
        let n = 20_000;
        let scores: Array1<f32> = (0..n).map(|_| ((next() >> 40) % 1000) as f32 / 37.0).collect();
        let labels: Array1<bool> = (0..n).map(|i| next() % 3 < 1 || i % 7 < 1).collect();
        for higher in [true, false] {
            let exact = binary_sweep(scores.view(), labels.view(), higher, &go()).expect("ok");
            let (etp, efp) = exact.counts().expect("ok");
            for nb in [1usize, 7, 100, 5000] {
                let b = binary_sweep_binned(scores.view(), labels.view(), higher, nb, &go()).expect("ok");
                assert_eq!(b.curve.n_relevant, exact.n_relevant);
                for (i, &t) in b.curve.thresholds.iter().enumerate() {
                    // the exact point: most permissive exact threshold passing t... i.e. the
                    // strictest-first sweep point with all items at or past t
                    let idx = exact
                        .thresholds
                        .iter()
                        .position(|&x| if higher { x >= t } else { x <= t })
                        .expect("some exact threshold passes the edge");
                    assert_eq!((b.curve.tp[i], b.curve.fp[i]), (etp[idx], efp[idx]), "nb={nb} i={i}");
                    assert_eq!(b.curve.precision[i], exact.precision[idx]);
                    assert_eq!(b.curve.recall[i], exact.recall[idx]);
                }
                // recall steps between consecutive binned points are within the bound
                for w in b.curve.recall.windows(2) {
                    assert!(w[0] - w[1] <= b.max_recall_gap + 1e-12);
                }
                if nb == 1 {
                    assert_eq!(b.curve.thresholds.len(), 1);
                }
            }
        }
        assert!(binary_sweep_binned(scores.view(), labels.view(), true, 0, &go()).is_err());
    }
}
