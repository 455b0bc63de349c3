//! The exact sweep of large item sets: sort and curve fused bucket by bucket.
//!
//! Items are `(key − min) << 1 | is_positive`, which fits the key's width whenever the keys
//! span less than half of it (always for scores of one sign or of moderate range). A
//! histogram of the top 16 bits of the relative keys cuts the key range into at most 2,048
//! buckets of about equal size (runs of whole 16-bit bins, so equal keys share a bucket); one
//! parallel counting pass scatters the items into them, and each bucket (a contiguous slice,
//! a few thousand items for any smooth score distribution) is then radix-sorted in L1/L2 with
//! 8-bit digits and scanned on its own, in parallel: distinct keys are runs of equal
//! `item >> 1`, positives are the low bits.
//! TP/FP at a key follow from the bucket's prefix counts. This replaces three full-array
//! radix passes and a two-array merge by one full pass plus in-cache work. When the items do
//! not fit, the sweep falls back to sorting positives and negatives separately and merging.

use std::sync::atomic::{AtomicBool, Ordering};

use rayon::prelude::*;

use super::gt::{GroundTruth, Label, RowLabeler};
use super::keys::{radix_sort, scatter_by, RadixKey, RADIX};

/// Bits of the fine histogram that balances the buckets.
const FINE_BITS: u32 = 16;
use super::curve::{sort_and_curve, split_many, with_slot, PrCurve, Sweep};
use super::rows::Score;
use crate::error::{GanlocError, Result};
use crate::parallel::stopped;

/// A set of labelled items, visited chunk by chunk (chunks may be visited in parallel).
pub(crate) trait KeySource: Sync {
    /// The key type.
    type K: RadixKey;
    /// Number of chunks.
    fn n_chunks(&self) -> usize;
    /// Calls `f(key, is_positive)` for every non-ignored item of chunk `c`, in order.
    ///
    /// # Errors
    /// [`GanlocError::NonFinite`] for a NaN or infinite score.
    fn visit<F: FnMut(Self::K, bool)>(&self, c: usize, f: F) -> Result<()>;
}

pub(crate) const CHUNK: usize = 1 << 16;

/// Flat `(scores, labels)` slices, in chunks of [`CHUNK`].
pub(crate) struct Flat<'a, T> {
    pub(crate) s: &'a [T],
    pub(crate) l: &'a [bool],
    pub(crate) higher: bool,
}

impl<T: Score> KeySource for Flat<'_, T> {
    type K = T::Key;

    fn n_chunks(&self) -> usize {
        self.s.len().div_ceil(CHUNK)
    }

    fn visit<F: FnMut(T::Key, bool)>(&self, c: usize, mut f: F) -> Result<()> {
        let a = c * CHUNK;
        let b = (a + CHUNK).min(self.s.len());
        for (i, (&v, &y)) in self.s[a..b].iter().zip(&self.l[a..b]).enumerate() {
            let k = v.eff_key(self.higher).ok_or_else(|| {
                GanlocError::non_finite("scores", format!("{} at index {}; scores must be finite", v.to_f64(), a + i))
            })?;
            f(k, y);
        }
        Ok(())
    }
}

/// All non-ignored pairs of a score matrix, one row per chunk.
pub(crate) struct Matrix<'a, T> {
    pub(crate) s: ndarray::ArrayView2<'a, T>,
    pub(crate) gt: &'a GroundTruth<'a>,
    pub(crate) higher: bool,
}

impl<T: Score> KeySource for Matrix<'_, T> {
    type K = T::Key;

    fn n_chunks(&self) -> usize {
        self.s.nrows()
    }

    fn visit<F: FnMut(T::Key, bool)>(&self, q: usize, mut f: F) -> Result<()> {
        let mut lab = RowLabeler::new(self.gt.hard_row(q), self.gt.soft_row(q));
        for (j, &v) in self.s.row(q).iter().enumerate() {
            let l = lab.next(j as i64);
            if l == Label::Ignored {
                continue;
            }
            let k = v.eff_key(self.higher).ok_or_else(|| {
                GanlocError::non_finite("scores", format!("{} at [{q}, {j}]; scores must be finite", v.to_f64()))
            })?;
            f(k, l == Label::Positive);
        }
        Ok(())
    }
}

/// Per-chunk statistics of the first pass.
#[derive(Clone, Copy)]
struct Stats {
    lo: u64,
    hi: u64,
    n: usize,
    n_pos: usize,
}

fn first_error<T>(rs: Vec<Result<T>>) -> Result<Vec<T>> {
    rs.into_iter().collect()
}

/// The first pass: per chunk, its key range and its items and positives (`par`: chunks in
/// parallel).
fn chunk_stats<S: KeySource>(src: &S, par: bool, stop: &AtomicBool) -> Result<Vec<Stats>> {
    let one = |c: usize| {
        stopped(stop)?;
        let mut st = Stats { lo: u64::MAX, hi: 0, n: 0, n_pos: 0 };
        src.visit(c, |k, y| {
            let k = k.to_u64();
            st.lo = st.lo.min(k);
            st.hi = st.hi.max(k);
            st.n += 1;
            st.n_pos += usize::from(y);
        })?;
        Ok(st)
    };
    let nch = src.n_chunks();
    first_error(if par { (0..nch).into_par_iter().map(one).collect() } else { (0..nch).map(one).collect() })
}

/// The exact curve of `src` (recall denominator: its number of positives). `stop` is
/// checked per chunk, per bucket and between the passes.
///
/// # Errors
/// The first error of [`KeySource::visit`] in chunk order; [`GanlocError::Interrupted`]
/// when `stop` was set.
pub(crate) fn curve<S: KeySource>(
    src: &S,
    threshold: impl Fn(S::K) -> f64 + Sync,
    stop: &AtomicBool,
) -> Result<PrCurve> {
    let stats = chunk_stats(src, true, stop)?;
    let n: usize = stats.iter().map(|s| s.n).sum();
    let n_pos: usize = stats.iter().map(|s| s.n_pos).sum();
    if n == 0 {
        return Ok(PrCurve::from_sweep(Sweep::default(), 0));
    }
    let lo = stats.iter().map(|s| s.lo).min().unwrap_or(0);
    let hi = stats.iter().map(|s| s.hi).max().unwrap_or(0);
    let bits = 64 - (hi - lo).leading_zeros(); // bits of the largest relative key
    if bits + 1 > S::K::BITS {
        return separate(src, &stats, threshold, stop);
    }
    // Items, in chunk order.
    let lens: Vec<usize> = stats.iter().map(|s| s.n).collect();
    let mut items = vec![S::K::default(); n];
    first_error(
        split_many(&mut items, &lens)
            .into_par_iter()
            .enumerate()
            .map(|(c, out)| {
                stopped(stop)?;
                let mut i = 0;
                src.visit(c, |k, y| {
                    out[i] = S::K::from_u64(((k.to_u64() - lo) << 1) | u64::from(y));
                    i += 1;
                })
            })
            .collect(),
    )?;
    // Buckets are functions of the key alone (never of the label bit), non-decreasing in it:
    // the top 16 bits of the relative key ("fine bins") are counted, and runs of consecutive
    // fine bins are grouped into at most 2,048 buckets of about equal size, so that each
    // bucket is small enough to sort in cache whatever the score distribution.
    let shift = 1 + bits.saturating_sub(FINE_BITS);
    let chunk = n.div_ceil(rayon::current_num_threads().max(1));
    let fine = items
        .par_chunks(chunk)
        .map(|c| {
            let mut h = vec![0usize; 1 << FINE_BITS];
            for &x in c {
                h[(x.to_u64() >> shift) as usize] += 1;
            }
            h
        })
        .reduce(
            || vec![0usize; 1 << FINE_BITS],
            |mut a, b| {
                a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                a
            },
        );
    stopped(stop)?;
    let target = n.div_ceil(RADIX);
    let mut table = vec![0u16; 1 << FINE_BITS];
    let (mut bucket, mut acc) = (0usize, 0usize);
    for (t, &c) in table.iter_mut().zip(&fine) {
        if acc >= target && bucket + 1 < RADIX {
            bucket += 1;
            acc = 0;
        }
        *t = bucket as u16;
        acc += c;
    }
    let mut sorted = vec![S::K::default(); n];
    let bucket_lens = scatter_by(&items, &mut sorted, chunk, |x| usize::from(table[(x.to_u64() >> shift) as usize]));
    drop(items);
    stopped(stop)?;
    // Sort and count each bucket (all skipped once `stop` is set: the counts are then unused).
    let counts: Vec<(usize, usize)> = split_many(&mut sorted, &bucket_lens)
        .into_par_iter()
        .map(|b| {
            if stop.load(Ordering::Relaxed) {
                return (0, 0);
            }
            sort_bucket(b);
            let (mut distinct, mut pos, mut i) = (0usize, 0usize, 0usize);
            while i < b.len() {
                let k = b[i].to_u64() >> 1;
                distinct += 1;
                while i < b.len() && b[i].to_u64() >> 1 == k {
                    pos += (b[i].to_u64() & 1) as usize;
                    i += 1;
                }
            }
            (distinct, pos)
        })
        .collect();
    stopped(stop)?;
    let out_lens: Vec<usize> = counts.iter().map(|c| c.0).collect();
    let total: usize = out_lens.iter().sum();
    // Items and positives before each bucket.
    let mut before = Vec::with_capacity(counts.len());
    let (mut n_before, mut p_before) = (0usize, 0usize);
    for (b, c) in bucket_lens.iter().zip(&counts) {
        before.push((n_before, p_before));
        n_before += b;
        p_before += c.1;
    }
    let n_neg = n - n_pos;
    let mut c = PrCurve {
        precision: vec![0.0; total + 1],
        recall: vec![0.0; total + 1],
        thresholds: vec![0.0; total],
        tp: Vec::new(),
        fp: Vec::new(),
        fp_tail: Vec::new(),
        n_relevant: n_pos as u64,
    };
    let den = n_pos as f64;
    {
        let buckets: Vec<&[S::K]> = {
            let mut v = Vec::with_capacity(bucket_lens.len());
            let mut rest: &[S::K] = &sorted;
            for &l in &bucket_lens {
                let (a, b) = rest.split_at(l);
                v.push(a);
                rest = b;
            }
            v
        };
        let parts = split_many(&mut c.thresholds, &out_lens)
            .into_iter()
            .zip(split_many(&mut c.precision[..total], &out_lens))
            .zip(split_many(&mut c.recall[..total], &out_lens))
            .zip(buckets)
            .zip(before)
            .collect::<Vec<_>>();
        // tp and fp are not written (recovered on demand by `PrCurve::counts`), except fp
        // where tp is 0.
        let tails: Vec<Vec<u64>> = parts
            .into_par_iter()
            .map(|((((th, pr), re), b), (nb, pb))| {
                let mut tail = Vec::new();
                if stop.load(Ordering::Relaxed) {
                    return tail;
                }
                let (mut seen, mut seen_pos) = (nb, pb);
                let mut i = 0;
                for o in 0..th.len() {
                    let k = b[i].to_u64() >> 1;
                    let t = (n_pos - seen_pos) as u64;
                    let f = (n_neg - (seen - seen_pos)) as u64;
                    th[o] = threshold(S::K::from_u64(k + lo));
                    if t == 0 {
                        tail.push(f);
                    }
                    pr[o] = t as f64 / (t + f) as f64;
                    re[o] = if n_pos > 0 { t as f64 / den } else { 0.0 };
                    while i < b.len() && b[i].to_u64() >> 1 == k {
                        seen_pos += (b[i].to_u64() & 1) as usize;
                        seen += 1;
                        i += 1;
                    }
                }
                tail
            })
            .collect();
        c.fp_tail = tails.concat();
    }
    stopped(stop)?;
    c.precision[total] = 1.0;
    c.recall[total] = 0.0;
    Ok(c)
}

/// Sorts one bucket: an LSD radix sort with 8-bit digits on `x − min` (digits all items share
/// are skipped; the histograms stay in L1), or the generic radix sort for big buckets.
fn sort_bucket<K: RadixKey>(b: &mut [K]) {
    let n = b.len();
    if n <= 64 {
        b.sort_unstable();
        return;
    }
    if n > 1 << 16 {
        radix_sort(b);
        return;
    }
    let lo = b.iter().map(|x| x.to_u64()).min().unwrap_or(0);
    let hi = b.iter().map(|x| x.to_u64()).max().unwrap_or(0);
    let passes = (64 - (hi - lo).leading_zeros()).div_ceil(8) as usize;
    let mut h = [[0usize; 256]; 8];
    for &x in b.iter() {
        let r = x.to_u64() - lo;
        for (p, hp) in h.iter_mut().enumerate().take(passes) {
            hp[((r >> (8 * p)) & 255) as usize] += 1;
        }
    }
    let mut buf = vec![K::default(); n];
    let mut in_b = true;
    for (p, hp) in h.iter().enumerate().take(passes) {
        if hp.contains(&n) {
            continue;
        }
        let mut offs = [0usize; 256];
        let mut sum = 0;
        for (o, &c) in offs.iter_mut().zip(hp) {
            *o = sum;
            sum += c;
        }
        let (src, dst): (&[K], &mut [K]) = if in_b { (&*b, &mut buf) } else { (&buf, &mut *b) };
        for &x in src {
            let d = (((x.to_u64() - lo) >> (8 * p)) & 255) as usize;
            dst[offs[d]] = x;
            offs[d] += 1;
        }
        in_b = !in_b;
    }
    if !in_b {
        b.copy_from_slice(&buf);
    }
}

/// Fallback: keys of positives and negatives sorted separately, then merged (`stop` is
/// checked per chunk of the pass that collects them).
fn separate<S: KeySource>(
    src: &S,
    stats: &[Stats],
    threshold: impl Fn(S::K) -> f64 + Sync,
    stop: &AtomicBool,
) -> Result<PrCurve> {
    let n_pos: Vec<usize> = stats.iter().map(|s| s.n_pos).collect();
    let n_neg: Vec<usize> = stats.iter().map(|s| s.n - s.n_pos).collect();
    let (tp_all, tn_all): (usize, usize) = (n_pos.iter().sum(), n_neg.iter().sum());
    let mut pos = with_slot::<S::K>(tp_all);
    let mut neg = with_slot::<S::K>(tn_all);
    first_error(
        split_many(&mut pos[..tp_all], &n_pos)
            .into_par_iter()
            .zip(split_many(&mut neg[..tn_all], &n_neg))
            .enumerate()
            .map(|(c, (pd, nd))| {
                stopped(stop)?;
                let (mut i, mut j) = (0usize, 0usize);
                src.visit(c, |k, y| {
                    if y {
                        pd[i] = k;
                        i += 1;
                    } else {
                        nd[j] = k;
                        j += 1;
                    }
                })
            })
            .collect(),
    )?;
    Ok(sort_and_curve(pos, neg, tp_all as u64, threshold))
}

/// The separate-sort path on any input (for tests comparing both paths).
#[cfg(test)]
pub(crate) fn curve_separate<S: KeySource>(src: &S, threshold: impl Fn(S::K) -> f64 + Sync) -> Result<PrCurve> {
    let go = AtomicBool::new(false);
    let stats = chunk_stats(src, false, &go)?;
    separate(src, &stats, threshold, &go)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{go, xorshift};

    #[test]
    fn fused_equals_separate() {
        let mut next = xorshift(11);
        // narrow, wide (both signs), tie-heavy and huge-range f32 data; sizes around the chunking
        for kind in 0..6 {
            for &n in &[1usize, 1000, 70_000, 300_000] {
                let s: Vec<f32> = (0..n)
                    .map(|_| {
                        let u = (next() >> 40) as f32 / (1u64 << 24) as f32;
                        match kind {
                            0 => 0.9 + u * 0.01,
                            1 => 2.0 * u - 1.0,
                            2 => (u * 7.0).floor(),
                            3 => (u - 0.5) * 3e38,
                            4 => 0.25,
                            _ => (u * 3.0).floor() * 2f32.powi(-140), // subnormals, 2 bits of range
                        }
                    })
                    .collect();
                let l: Vec<bool> = (0..n).map(|_| next() % 5 < 1).collect();
                for higher in [true, false] {
                    let src = Flat { s: &s, l: &l, higher };
                    let thr = |k| f32::threshold(k, higher);
                    let a = curve(&src, thr, &go()).expect("ok");
                    let b = curve_separate(&src, thr).expect("ok");
                    let ctx = format!("kind={kind} n={n} higher={higher}");
                    assert_eq!(
                        (&a.precision, &a.recall, &a.thresholds, a.n_relevant),
                        (&b.precision, &b.recall, &b.thresholds, b.n_relevant),
                        "{ctx}"
                    );
                    assert_eq!(a.counts().expect("consistent"), (b.tp.clone(), b.fp.clone()), "{ctx}");
                }
            }
        }
    }

    #[test]
    fn errors_come_in_chunk_order() {
        let mut s = vec![0.5f64; 3 * CHUNK];
        s[CHUNK + 5] = f64::NAN;
        s[2 * CHUNK + 1] = f64::INFINITY;
        let l = vec![true; s.len()];
        match curve(&Flat { s: &s, l: &l, higher: true }, |k| f64::threshold(k, true), &go()) {
            Err(GanlocError::NonFinite { msg, .. }) => assert!(msg.contains(&format!("index {}", CHUNK + 5)), "{msg}"),
            other => panic!("expected NonFinite, got {other:?}"),
        }
    }
}
