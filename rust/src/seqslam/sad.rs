//! The image difference matrix: [`sad_matrix`], `M[q, j]` = mean `|q_img − db_img|`.

use ndarray::{Array2, ArrayView3, Axis};
use rayon::prelude::*;

use crate::error::{GanlocError, Result};
use crate::parallel::Threads;

/// Pixel types [`sad_matrix`] accepts: `u8` (summed exactly in integers, as OpenSeqSLAM's
/// patch-normalised `uint8` images) and `f32`.
pub trait SadPixel: Copy + Send + Sync + 'static {
    /// Sum of `|a[i] − b[i]|` over equal-length slices, as `f64`.
    fn sad(a: &[Self], b: &[Self]) -> f64;
    /// Whether the value is finite (always true for integers).
    fn finite(self) -> bool;
    /// The value as `f64` (error messages).
    fn as_f64(self) -> f64;
}

impl SadPixel for u8 {
    #[inline]
    fn sad(a: &[u8], b: &[u8]) -> f64 {
        sad_u8(a, b) as f64
    }
    fn finite(self) -> bool {
        true
    }
    fn as_f64(self) -> f64 {
        self as f64
    }
}

/// Exact Σ |a − b| of two byte slices of equal length.
#[inline]
pub(super) fn sad_u8(a: &[u8], b: &[u8]) -> u64 {
    let n = a.len().min(b.len());
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{
            __m128i, _mm_add_epi64, _mm_cvtsi128_si64, _mm_loadu_si128, _mm_sad_epu8, _mm_setzero_si128,
            _mm_unpackhi_epi64,
        };
        let chunks = n / 16;
        // SAFETY: SSE2 is part of the x86-64 baseline; every load reads 16 bytes at
        // `16 * i < 16 * chunks <= n`, inside both slices; unaligned loads are allowed.
        let total = unsafe {
            let mut acc = _mm_setzero_si128();
            let (pa, pb) = (a.as_ptr() as *const __m128i, b.as_ptr() as *const __m128i);
            for i in 0..chunks {
                let x = _mm_loadu_si128(pa.add(i));
                let y = _mm_loadu_si128(pb.add(i));
                acc = _mm_add_epi64(acc, _mm_sad_epu8(x, y));
            }
            (_mm_cvtsi128_si64(acc) + _mm_cvtsi128_si64(_mm_unpackhi_epi64(acc, acc))) as u64
        };
        total + a[chunks * 16..n].iter().zip(&b[chunks * 16..n]).map(|(&x, &y)| x.abs_diff(y) as u64).sum::<u64>()
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        a[..n].iter().zip(&b[..n]).map(|(&x, &y)| x.abs_diff(y) as u64).sum()
    }
}

impl SadPixel for f32 {
    #[inline]
    fn sad(a: &[f32], b: &[f32]) -> f64 {
        // 16 independent f32 lanes (vectorisable without reassociation), combined in f64.
        let mut acc = [0f32; 16];
        let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (x, y) in ca.zip(cb) {
            for i in 0..16 {
                acc[i] += (x[i] - y[i]).abs();
            }
        }
        let mut total: f64 = acc.iter().map(|&v| v as f64).sum();
        for (&x, &y) in ra.iter().zip(rb) {
            total += (x - y).abs() as f64;
        }
        total
    }
    fn finite(self) -> bool {
        self.is_finite()
    }
    fn as_f64(self) -> f64 {
        self as f64
    }
}

/// Copies every image of an (N, H, W) stack into one contiguous row of an (N, H·W) buffer.
pub(super) fn pack<T: SadPixel>(x: ArrayView3<'_, T>, arg: &'static str) -> Result<Vec<T>> {
    let (n, h, w) = x.dim();
    let mut out = Vec::with_capacity(n * h * w);
    for (i, img) in x.axis_iter(Axis(0)).enumerate() {
        for ((r, c), &v) in img.indexed_iter() {
            if !v.finite() {
                return Err(GanlocError::non_finite(
                    arg,
                    format!("contains non-finite values (first: {} at [{i}, {r}, {c}])", v.as_f64()),
                ));
            }
            out.push(v);
        }
    }
    Ok(out)
}

/// Database images scored against one query chunk before moving on (keeps them in L2).
pub(super) const SAD_DB_BLOCK: usize = 64;
/// Queries per parallel task.
pub(super) const SAD_Q_CHUNK: usize = 8;

/// Mean absolute difference between every query and every database image: `M[q, j] =
/// mean(|q[q] − db[j]|)`, shape (Q, D).
///
/// `u8` images are summed exactly in integers (the result is the exact mean rounded to
/// `f32`); `f32` images in 16 `f32` lanes combined in `f64`. Results do not depend on the
/// number of threads.
///
/// # Errors
/// [`GanlocError::Shape`] when `q` and `db` differ in (H, W) or the images are empty,
/// [`GanlocError::NonFinite`] for NaN/Inf pixels, [`GanlocError::Parameter`] for
/// a `threads` that [`crate::parallel::Threads::new`] rejects.
pub fn sad_matrix<T: SadPixel>(
    q: ArrayView3<'_, T>,
    db: ArrayView3<'_, T>,
    threads: Option<usize>,
) -> Result<Array2<f32>> {
    let (nq, h, w) = q.dim();
    let (nd, hd, wd) = db.dim();
    if (h, w) != (hd, wd) {
        return Err(GanlocError::shape(
            "db",
            format!("images must have the same (H, W) as q: q has ({h}, {w}), db has ({hd}, {wd})"),
        ));
    }
    if h * w == 0 {
        return Err(GanlocError::shape("q", format!("images must not be empty, got ({h}, {w})")));
    }
    let pool = Threads::new(threads)?;
    let npx = h * w;
    let (qp, dp) = pool.install(|| rayon::join(|| pack(q, "q"), || pack(db, "db")));
    let (qp, dp) = (qp?, dp?);
    let mut out = Array2::<f32>::zeros((nq, nd));
    if nq == 0 || nd == 0 {
        return Ok(out);
    }
    let inv = 1.0 / npx as f64;
    let out_slice = out.as_slice_mut().ok_or_else(|| GanlocError::shape("out", "internal: not contiguous"))?;
    pool.install(|| {
        out_slice.par_chunks_mut(nd * SAD_Q_CHUNK).enumerate().for_each(|(ci, rows)| {
            let q0 = ci * SAD_Q_CHUNK;
            let nrows = rows.len() / nd;
            for j0 in (0..nd).step_by(SAD_DB_BLOCK) {
                let j1 = (j0 + SAD_DB_BLOCK).min(nd);
                for r in 0..nrows {
                    let qi = &qp[(q0 + r) * npx..(q0 + r + 1) * npx];
                    let row = &mut rows[r * nd..(r + 1) * nd];
                    for j in j0..j1 {
                        row[j] = (T::sad(qi, &dp[j * npx..(j + 1) * npx]) * inv) as f32;
                    }
                }
            }
        });
    });
    Ok(out)
}
