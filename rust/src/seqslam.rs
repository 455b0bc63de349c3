//! SeqSLAM: the image difference matrix, local contrast enhancement and the sequence search.
//!
//! Layout: every matrix here is **(Q, D)**: row `q` is a query image, column `j` a database
//! image (OpenSeqSLAM stores the transpose; nothing else changes).
//!
//! # Method (OpenSeqSLAM, Sünderhauf 2013, and the SeqSLAM paper)
//! 1. [`sad_matrix`]: `M[q, j]` = mean over pixels of `|q_img − db_img|` (OpenSeqSLAM divides
//!    the sum by a constant; the contrast enhancement below is scale invariant, so the choice
//!    of constant changes nothing downstream).
//! 2. [`enhance_contrast`]: along the database axis, `E[q, j] = (M[q, j] − μ) / σ` with μ, σ
//!    (σ with `ddof = 1`, as MATLAB's `std`) over `M[q, j − R/2 ..= j + R/2]` clipped to the
//!    matrix; then the global minimum is subtracted (`E −= min E`). A window with σ = 0 (all
//!    values equal) gives 0 instead of OpenSeqSLAM's NaN.
//! 3. [`search`]: for query `q` the trajectory covers the query frames `c0 ..= c0 + ds`
//!    (`ds + 1` frames): `c0 = q − ⌊ds/2⌋` (centred, OpenSeqSLAM's code) or `c0 = q − ds`
//!    (causal, the SeqSLAM paper's text). For a database start `s` and velocity `v` its score
//!    is `Σ_k E[c0 + k, s + ⌊k·v⌋]` (offsets computed in `f64` exactly as MATLAB's
//!    `floor((0:ds) .* v)`); a trajectory that leaves the database scores +∞ (OpenSeqSLAM's
//!    extra row of `inf`). `score(s) = min_v`, the best start `s*` is the first minimum, the
//!    match is `s* + (q − c0)` (OpenSeqSLAM's `min_idx + ds/2`, clamped to `D − 1`), and the
//!    uniqueness ratio is `score(s*) / min{score(s) : |s − s*| > ⌊Rwindow/2⌋}` — in [0, 1],
//!    lower is more distinctive; 0 when no finite competitor exists, 1 when both are 0.
//!
//! OpenSeqSLAM's default velocities are the integer moves `vmin·ds ..= vmax·ds` divided by
//! `ds` ([`velocities`] with `v_step = None`); OpenSeqSLAM2 steps `v` by `v_step` instead.
//! OpenSeqSLAM rounds an odd `ds` up to even; here `ds` is used as given (the trajectory
//! has `ds + 1` frames, `⌊ds/2⌋` before the query in the centred window).
//!
//! # Border queries
//! Queries whose window does not fit into `0..Q` (the first `⌊ds/2⌋` and last `⌈ds/2⌉`
//! centred, the first `ds` causal) are OpenSeqSLAM's NaN rows. [`Border::Truncate`] (the
//! default) clips their window to the available frames, so every query gets a finite match,
//! score and ratio from a shorter sequence; [`Border::Skip`] marks them invalid
//! (`valid = false`, `best_index = −1`, score and ratio +∞) for the caller to leave out.
//!
//! # Kernel
//! The trajectories of all velocities form a trie over `k` (for ds = 10 and v = 0.8 … 1.2
//! they share their first offsets); the minimum over velocities distributes over a shared
//! prefix, so every trie edge is added once and a minimum is taken only where trajectories
//! part. Runs of diagonal steps are read from diagonal blocks `G_m[r, s] = Σ_{t<m}
//! E[r + t, s + t]` built once per band of 32 queries and strip of 256 starts, so the band's
//! queries share them; the block lengths are chosen per program from its run lengths, and a
//! short shared prefix is moved into the subtrees where their runs then merge into longer
//! blocks (for OpenSeqSLAM's defaults, blocks of 1 and 5: 10 terms and 4 minima per (query,
//! start) instead of 55 additions and 4 minima); two sibling leaves that read one block at
//! adjacent offsets are loaded once and shifted by a lane in registers (AVX-512). The trie is evaluated query by query on 128 starts at a time
//! (AVX-512; 32 with AVX2), its leaf chains summed in registers, inner nodes kept in a few
//! L1-resident slots. The best start and the uniqueness ratio come from per-strip minima,
//! so only the strips around the best start are rescanned, and the input is checked for
//! NaN/Inf while the bands copy it (no separate pass). Sums are `f32` in a fixed order per
//! entry (not `k = 0, 1, …` but the trie's), so results do not depend on the SIMD width or
//! the number of threads; they equal the direct sums to float32 rounding (~1e-6 relative).

use std::ops::Range;

use ndarray::{Array2, ArrayView2, ArrayView3, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{GanlocError, Result};
use crate::parallel::Threads;
#[cfg(target_arch = "x86_64")]
use crate::simd::x86;
use crate::simd::{simd_dispatch, Isa, Lane, Portable, Simd, LANES};

// ----------------------------------------------------------------------------------------
// Difference matrix
// ----------------------------------------------------------------------------------------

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
fn sad_u8(a: &[u8], b: &[u8]) -> u64 {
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
fn pack<T: SadPixel>(x: ArrayView3<'_, T>, arg: &'static str) -> Result<Vec<T>> {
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
const SAD_DB_BLOCK: usize = 64;
/// Queries per parallel task.
const SAD_Q_CHUNK: usize = 8;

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

// ----------------------------------------------------------------------------------------
// Contrast enhancement
// ----------------------------------------------------------------------------------------

#[inline(always)]
fn any_non_finite_impl(sl: &[f32]) -> bool {
    let mut acc = [false; 16];
    let c = sl.chunks_exact(16);
    let rest = c.remainder();
    for ch in c {
        for (a, &v) in acc.iter_mut().zip(ch) {
            *a |= (v.to_bits() & 0x7f80_0000) == 0x7f80_0000;
        }
    }
    acc.iter().any(|&b| b) || rest.iter().any(|v| !v.is_finite())
}

#[inline(always)]
fn any_non_finite_v<V: Simd>(_: V::Token, sl: &[f32]) -> bool {
    any_non_finite_impl(sl)
}

simd_dispatch! {
    /// Whether a slice holds NaN or ±∞ (exponent bits all ones), vectorised.
    fn any_non_finite[](sl: &[f32]) -> bool => any_non_finite_v[];
}

fn first_non_finite_2d(x: ArrayView2<'_, f32>, arg: &'static str) -> Result<()> {
    // Fast vectorised pass per row, then locate.
    let isa = Isa::detect();
    let row_bad = |row: ndarray::ArrayView1<'_, f32>| -> bool {
        match row.as_slice() {
            Some(sl) => any_non_finite(isa, sl),
            None => row.iter().any(|v| !v.is_finite()),
        }
    };
    let bad = x.axis_iter(Axis(0)).into_par_iter().enumerate().find_map_first(|(r, row)| {
        if row_bad(row) {
            row.iter().position(|v| !v.is_finite()).map(|c| (r, c, row[c]))
        } else {
            None
        }
    });
    match bad {
        None => Ok(()),
        Some((r, c, v)) => {
            Err(GanlocError::non_finite(arg, format!("contains non-finite values (first: {v} at [{r}, {c}])")))
        }
    }
}

/// Local contrast enhancement of a (Q, D) difference matrix along the database axis, in
/// place (see the module docs): `E[q, j] = (M[q, j] − μ) / σ` over the window
/// `j − ⌊R/2⌋ ..= j + ⌊R/2⌋` clipped to `0..D`, σ with `ddof = 1` (σ = 0 or a one-element
/// window gives 0), then `E −= min(E)`. Means and deviations are computed in `f64` (two
/// passes per window).
///
/// # Errors
/// [`GanlocError::Parameter`] when `r < 2` (the window would hold one value), or
/// a `threads` that [`crate::parallel::Threads::new`] rejects; [`GanlocError::NonFinite`] for NaN/Inf entries (checked first).
pub fn enhance_contrast(mut m: ArrayViewMut2<'_, f32>, r: usize, threads: Option<usize>) -> Result<()> {
    if r < 2 {
        return Err(GanlocError::parameter("r", format!("must be >= 2 (the window is j - r/2 ..= j + r/2), got {r}")));
    }
    let pool = Threads::new(threads)?;
    pool.install(|| first_non_finite_2d(m.view(), "diff"))?;
    let (_, nd) = m.dim();
    if m.is_empty() {
        return Ok(());
    }
    let half = r / 2;
    let isa = Isa::detect();
    let min = pool.install(|| {
        m.axis_iter_mut(Axis(0))
            .into_par_iter()
            .map_init(
                || (vec![0f64; nd], vec![0f64; nd], vec![0f64; nd]),
                |(buf, sum, ss), mut row| {
                    for (b, &v) in buf.iter_mut().zip(row.iter()) {
                        *b = v as f64;
                    }
                    let out = row.as_slice_mut();
                    match out {
                        Some(o) => enhance_row(isa, buf, half, sum, ss, o),
                        None => {
                            let mut tmp = vec![0f32; nd];
                            let lo = enhance_row(isa, buf, half, sum, ss, &mut tmp);
                            row.assign(&ndarray::ArrayView1::from(&tmp[..]));
                            lo
                        }
                    }
                },
            )
            .reduce(|| f32::INFINITY, f32::min)
    });
    pool.install(|| m.axis_iter_mut(Axis(0)).into_par_iter().for_each(|mut row| row.mapv_inplace(|v| v - min)));
    Ok(())
}

/// One row of the enhancement (before the global-minimum shift); returns the row minimum.
#[inline(always)]
fn enhance_row_impl(x: &[f64], h: usize, mean: &mut [f64], ss: &mut [f64], out: &mut [f32]) -> f32 {
    window_stats(x, h, mean, ss);
    let d = x.len();
    let z = |v: f64, mu: f64, s2: f64, n: usize| -> f32 {
        let var = if n > 1 { s2 / (n as f64 - 1.0) } else { 0.0 };
        let sd = var.sqrt();
        if sd > 0.0 {
            ((v - mu) / sd) as f32
        } else {
            0.0
        }
    };
    let (a, b) = if d > 2 * h { (h, d - h) } else { (d, d) };
    let inv = 1.0 / (2 * h) as f64;
    for j in a..b {
        let sd = (ss[j] * inv).sqrt();
        let e = (x[j] - mean[j]) / sd;
        out[j] = if sd > 0.0 { e as f32 } else { 0.0 };
    }
    for j in (0..a).chain(b..d) {
        let n = (j + h).min(d - 1) - j.saturating_sub(h) + 1;
        out[j] = z(x[j], mean[j], ss[j], n);
    }
    let mut m = [f32::INFINITY; 16];
    let c = out.chunks_exact(16);
    let rest = c.remainder();
    for ch in c {
        for t in 0..16 {
            m[t] = if ch[t] < m[t] { ch[t] } else { m[t] };
        }
    }
    m.iter().chain(rest).fold(f32::INFINITY, |acc, &v| if v < acc { v } else { acc })
}

#[inline(always)]
fn enhance_row_v<V: Simd>(_: V::Token, x: &[f64], h: usize, mean: &mut [f64], ss: &mut [f64], out: &mut [f32]) -> f32 {
    enhance_row_impl(x, h, mean, ss, out)
}

simd_dispatch! {
    /// One row of the enhancement, compiled for `isa`.
    fn enhance_row[](x: &[f64], h: usize, mean: &mut [f64], ss: &mut [f64], out: &mut [f32]) -> f32
        => enhance_row_v[];
}

/// For every `j`: `mean[j]` and `ss[j] = Σ (x − mean)²` over `x[j − h ..= j + h]` clipped
/// to the row, both summed in window order (the two-pass formula, vectorised across `j`).
#[inline(always)]
fn window_stats(x: &[f64], h: usize, mean: &mut [f64], ss: &mut [f64]) {
    let d = x.len();
    let direct = |j: usize, mean: &mut [f64], ss: &mut [f64]| {
        let w = &x[j.saturating_sub(h)..=(j + h).min(d - 1)];
        let mu = w.iter().sum::<f64>() / w.len() as f64;
        mean[j] = mu;
        ss[j] = w.iter().map(|&v| (v - mu) * (v - mu)).sum();
    };
    if d <= 2 * h {
        for j in 0..d {
            direct(j, mean, ss);
        }
        return;
    }
    // Interior j in [h, d - h): full windows.
    let (a, b) = (h, d - h);
    let n = (2 * h + 1) as f64;
    let m = &mut mean[a..b];
    m.copy_from_slice(&x[..b - a]);
    for t in 1..=2 * h {
        for (mi, &v) in m.iter_mut().zip(&x[t..t + b - a]) {
            *mi += v;
        }
    }
    for mi in m.iter_mut() {
        *mi /= n;
    }
    let sq = &mut ss[a..b];
    for (si, (&v, &mu)) in sq.iter_mut().zip(x[..b - a].iter().zip(m.iter())) {
        *si = (v - mu) * (v - mu);
    }
    for t in 1..=2 * h {
        for (si, (&v, &mu)) in sq.iter_mut().zip(x[t..t + b - a].iter().zip(m.iter())) {
            *si += (v - mu) * (v - mu);
        }
    }
    for j in (0..a).chain(b..d) {
        direct(j, mean, ss);
    }
}

// ----------------------------------------------------------------------------------------
// Sequence search
// ----------------------------------------------------------------------------------------

/// Which query frames a trajectory covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeqWindow {
    /// `q − ⌊ds/2⌋ ..= q + ⌈ds/2⌉` (OpenSeqSLAM's code).
    Centred,
    /// `q − ds ..= q` (the SeqSLAM paper's text; online use).
    Causal,
}

impl std::str::FromStr for SeqWindow {
    type Err = GanlocError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "centred" | "centered" => Ok(Self::Centred),
            "causal" => Ok(Self::Causal),
            o => Err(GanlocError::parameter("window", format!("must be 'centred' or 'causal', got {o:?}"))),
        }
    }
}

/// What to do with queries whose window does not fit into the query sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Border {
    /// Clip the window to the available frames (a shorter trajectory).
    Truncate,
    /// Mark the query invalid.
    Skip,
}

impl std::str::FromStr for Border {
    type Err = GanlocError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "truncate" => Ok(Self::Truncate),
            "skip" => Ok(Self::Skip),
            o => Err(GanlocError::parameter("border", format!("must be 'truncate' or 'skip', got {o:?}"))),
        }
    }
}

/// Sequence-search options. OpenSeqSLAM's defaults: `ds = 10`, velocities
/// `velocities(10, 0.8, 1.2, None)` (0.8, 0.9, …, 1.2), `r_window = 10`, centred.
#[derive(Clone, Debug, PartialEq)]
pub struct SearchParams {
    /// Sequence length: a trajectory has `ds + 1` frames.
    pub ds: usize,
    /// Velocities (database frames per query frame), each finite and ≥ 0.
    pub velocities: Vec<f64>,
    /// Window placement.
    pub window: SeqWindow,
    /// Starts within `±⌊r_window/2⌋` of the best are excluded from the uniqueness ratio.
    pub r_window: usize,
    /// Border-query handling.
    pub border: Border,
}

impl Default for SearchParams {
    fn default() -> Self {
        Self {
            ds: 10,
            velocities: vec![0.8, 0.9, 1.0, 1.1, 1.2],
            window: SeqWindow::Centred,
            r_window: 10,
            border: Border::Truncate,
        }
    }
}

/// The velocities OpenSeqSLAM searches: with `v_step = None` the integer moves
/// `m = vmin·ds, vmin·ds + 1, … ≤ vmax·ds` divided by `ds` (MATLAB's `move_min:move_max`,
/// with a 1e-9 tolerance on the last step); with `Some(step)` the values `vmin + i·step ≤
/// vmax` (OpenSeqSLAM2's `v_step`).
///
/// # Errors
/// [`GanlocError::Parameter`] for non-finite or negative `vmin`, `vmax < vmin`, `ds = 0`
/// with `v_step = None`, a step ≤ 0, or more than 10,000 velocities.
pub fn velocities(ds: usize, vmin: f64, vmax: f64, v_step: Option<f64>) -> Result<Vec<f64>> {
    if !(vmin.is_finite() && vmin >= 0.0) {
        return Err(GanlocError::parameter("vmin", format!("must be finite and >= 0, got {vmin}")));
    }
    if !(vmax.is_finite() && vmax >= vmin) {
        return Err(GanlocError::parameter("vmax", format!("must be finite and >= vmin ({vmin}), got {vmax}")));
    }
    let (start, step, span) = match v_step {
        None => {
            if ds == 0 {
                return Err(GanlocError::parameter("ds", "must be >= 1 for integer-move velocities, got 0"));
            }
            let d = ds as f64;
            (vmin * d, 1.0, vmax * d - vmin * d)
        }
        Some(st) => {
            if !(st.is_finite() && st > 0.0) {
                return Err(GanlocError::parameter("v_step", format!("must be finite and > 0, got {st}")));
            }
            (vmin, st, vmax - vmin)
        }
    };
    let n = (span / step + 1e-9).floor() + 1.0;
    if n > 10_000.0 {
        return Err(GanlocError::parameter("v_step", format!("gives {n} velocities (at most 10000)")));
    }
    let n = n as usize;
    Ok(match v_step {
        None => (0..n).map(|i| (start + i as f64) / ds as f64).collect(),
        Some(_) => (0..n).map(|i| start + i as f64 * step).collect(),
    })
}

/// Per-query output of [`search`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SearchResult {
    /// Matched database index (`−1` for an invalid query).
    pub best_index: Vec<i64>,
    /// Best trajectory start `s*` (`−1` for an invalid query).
    pub best_start: Vec<i64>,
    /// Index into the velocity list of the best trajectory (`−1` for an invalid query).
    pub best_velocity: Vec<i64>,
    /// Best trajectory score (sum of enhanced differences, lower = better; +∞ if invalid).
    pub best_score: Vec<f32>,
    /// Uniqueness ratio in [0, 1], lower = more distinctive (+∞ if invalid).
    pub ratio: Vec<f32>,
    /// Whether the query got a match.
    pub valid: Vec<bool>,
    /// Number of query frames in the query's trajectory (`ds + 1` unless truncated; 0 if invalid).
    pub length: Vec<u32>,
}

/// Queries scored together: they share the diagonal blocks of their rows.
const BAND: usize = 32;
/// Units (bands) per parallel round; an interruption check follows each round.
const ROUND_UNITS: usize = 256;
/// Database starts per strip: diagonal blocks are built strip by strip, and the minimum of
/// every strip is kept per query for the best-match search. 256 (with 128 starts per step)
/// measured fastest among 32–1024 on the development machine.
const TILE: usize = 256;
/// Most diagonal-block lengths a program reads (`G_1` included).
const MAX_BLOCKS: usize = 4;
/// Terms per (query, start) a block length must save to be built: building one costs about
/// as much as reading five or six more terms (measured on 3,576 × 3,576 before shared
/// prefixes were moved: blocks {1, 5} with 13 terms beat {1, 4, 5} with 10 and {1, 2, 4}
/// with 15).
const MIN_BLOCK_SAVING: usize = 6;

/// One term of a trajectory sum: diagonal block `G_m` (`m = Program::blocks[lvl]`) at
/// trajectory frame `k` and database offset `o` (relative to the query's first row and the
/// start).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Term {
    lvl: u8,
    k: u32,
    o: u32,
}

/// An inner node of the trajectory trie:
/// `reg[dst] = min(reg[r] for r in regs, Σ leaf for leaf in leaves, pairs) + Σ own`, or
/// `Σ own` alone when the node has no children (a trie that is a single chain). Leaf chains
/// are summed on the fly and never stored. A pair `t` stands for two sibling leaves of one
/// term each, the same block and frame at offsets `o` and `o + 1`: `min(term t, term t one
/// column later)`, read once.
#[derive(Clone, Debug, PartialEq, Eq)]
struct Node {
    dst: u16,
    regs: Vec<u16>,
    leaves: Vec<Range<usize>>,
    pairs: Vec<usize>,
    own: Range<usize>,
}

/// `min_v Σ_k E[row0 + k, s + ⌊k·v⌋]` for trajectories of `len` frames, as a program over
/// trie nodes.
///
/// The trajectories of all velocities form a trie over `k` (they share their first offsets);
/// the minimum over velocities distributes over a shared prefix, so each trie edge is added
/// once, and a minimum is taken only where trajectories part. Runs of diagonal steps (offset
/// +1 per frame) are read from precomputed diagonal blocks `G_m[r, s] = Σ_{t<m} E[r+t, s+t]`,
/// which the queries of a band share; the block lengths are chosen per program from the
/// lengths of its runs (for OpenSeqSLAM's defaults 1 and 5: 10 terms per start).
#[derive(Clone, Debug)]
struct Program {
    terms: Vec<Term>,
    /// Post-order: children before parents; the last node is the root.
    nodes: Vec<Node>,
    regs: usize,
    /// Block lengths, ascending; `blocks[0] = 1` (the matrix itself).
    blocks: Vec<usize>,
    /// How block `l ≥ 1` is built: `G[l][r, c] = Σ (G[j][r + t, c + t] for (j, t) in
    /// recipe[l])`.
    recipe: Vec<Vec<(usize, usize)>>,
    /// `split[m]`: the blocks (indices) a run of `m` steps is read as, in order.
    split: Vec<Vec<usize>>,
    max_off: usize,
}

/// For every run length `0..=n`, its split into the fewest blocks of `lens` (which holds
/// 1), larger blocks first.
fn splits(lens: &[usize], n: usize) -> Vec<Vec<usize>> {
    let mut count = vec![0usize; n + 1];
    let mut first = vec![0usize; n + 1];
    for m in 1..=n {
        count[m] = usize::MAX;
        for (j, &l) in lens.iter().enumerate().rev() {
            if l <= m && count[m - l] + 1 < count[m] {
                count[m] = count[m - l] + 1;
                first[m] = j;
            }
        }
    }
    (0..=n)
        .map(|m| {
            let mut out = Vec::with_capacity(count[m]);
            let mut r = m;
            while r > 0 {
                out.push(first[r]);
                r -= lens[first[r]];
            }
            out
        })
        .collect()
}

/// The block lengths for a program whose chains hold runs of these lengths: greedily the
/// length that saves the most terms, while it saves at least [`MIN_BLOCK_SAVING`], up to
/// [`MAX_BLOCKS`] (candidates: the run lengths themselves and powers of two).
fn choose_blocks(runs: &[usize]) -> Vec<usize> {
    let n = runs.iter().copied().max().unwrap_or(1);
    let total = |lens: &[usize]| -> usize {
        let sp = splits(lens, n);
        runs.iter().map(|&m| sp[m].len()).sum()
    };
    let mut distinct: Vec<usize> = runs.iter().copied().filter(|&m| m >= 2).collect();
    distinct.sort_unstable();
    distinct.dedup();
    let mut cand: Vec<usize> = distinct.into_iter().rev().take(64).collect();
    cand.extend((1..usize::BITS).map(|b| 1usize << b).take_while(|&m| m <= n));
    cand.sort_unstable();
    cand.dedup();
    let mut lens = vec![1usize];
    let mut cur = total(&lens);
    while lens.len() < MAX_BLOCKS {
        let best = cand
            .iter()
            .filter(|m| !lens.contains(m))
            .map(|&m| {
                let mut l = lens.clone();
                l.push(m);
                l.sort_unstable();
                (cur - total(&l).min(cur), m)
            })
            .max_by_key(|&(saving, m)| (saving, std::cmp::Reverse(m)));
        match best {
            Some((saving, m)) if saving >= MIN_BLOCK_SAVING => {
                lens.push(m);
                lens.sort_unstable();
                cur -= saving;
            }
            _ => break,
        }
    }
    lens
}

struct TrieNode {
    k: usize,
    o: usize,
    children: Vec<usize>,
}

/// Lengths of the maximal runs of diagonal steps (offset +1 per frame) of a chain.
fn run_lengths(chain: &[(usize, usize)]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < chain.len() {
        let mut j = i;
        while j + 1 < chain.len() && chain[j + 1].1 == chain[j].1 + 1 {
            j += 1;
        }
        out.push(j - i + 1);
        i = j + 1;
    }
    out
}

/// A maximal single-child chain of the trie and the chains that branch off its end.
struct Chain {
    steps: Vec<(usize, usize)>,
    kids: Vec<usize>,
}

enum Value {
    Leaf(Range<usize>),
    Reg(u16),
}

impl Program {
    fn compile(offs: &[Vec<usize>], len: usize) -> Program {
        let mut nodes = vec![TrieNode { k: 0, o: 0, children: Vec::new() }];
        for off in offs {
            let mut cur = 0;
            for (k, &o) in off.iter().enumerate().take(len).skip(1) {
                let found = nodes[cur].children.iter().copied().find(|&c| nodes[c].o == o);
                cur = match found {
                    Some(c) => c,
                    None => {
                        nodes.push(TrieNode { k, o, children: Vec::new() });
                        let id = nodes.len() - 1;
                        nodes[cur].children.push(id);
                        id
                    }
                };
            }
        }
        // Chains in pre-order (a parent before its subtree, each subtree contiguous), built
        // with an explicit stack: a trie can be as deep as it has velocities.
        let mut chains: Vec<Chain> = Vec::new();
        let mut todo: Vec<(usize, Option<usize>)> = vec![(0, None)];
        while let Some((id, parent)) = todo.pop() {
            let mut steps = vec![(nodes[id].k, nodes[id].o)];
            let mut cur = id;
            while nodes[cur].children.len() == 1 {
                cur = nodes[cur].children[0];
                steps.push((nodes[cur].k, nodes[cur].o));
            }
            let me = chains.len();
            chains.push(Chain { steps, kids: Vec::new() });
            if let Some(pa) = parent {
                chains[pa].kids.push(me);
            }
            for &c in nodes[cur].children.iter().rev() {
                todo.push((c, Some(me)));
            }
        }
        let runs_of = |chains: &[Chain]| -> Vec<usize> { chains.iter().flat_map(|c| run_lengths(&c.steps)).collect() };
        let mut blocks = choose_blocks(&runs_of(&chains));
        // A shared prefix is read once, but it also ends its runs where the trajectories
        // part. Where moving a chain's steps into each of its children reads fewer blocks
        // in total (the children's runs then extend across the branch), do so; parents
        // first, then choose the blocks again for the new runs. For OpenSeqSLAM's defaults
        // this moves the first frame into both subtrees: 10 terms instead of 13.
        for _ in 0..2 {
            let split = splits(&blocks, len);
            let cost = |steps: &[(usize, usize)]| -> usize { run_lengths(steps).iter().map(|&m| split[m].len()).sum() };
            for ci in 0..chains.len() {
                if chains[ci].kids.is_empty() || chains[ci].steps.is_empty() {
                    continue;
                }
                let kids = chains[ci].kids.clone();
                let joined: Vec<Vec<(usize, usize)>> =
                    kids.iter().map(|&k| [&chains[ci].steps[..], &chains[k].steps[..]].concat()).collect();
                let before = cost(&chains[ci].steps) + kids.iter().map(|&k| cost(&chains[k].steps)).sum::<usize>();
                let after: usize = joined.iter().map(|j| cost(j)).sum();
                if after < before {
                    for (&k, j) in kids.iter().zip(joined) {
                        chains[k].steps = j;
                    }
                    chains[ci].steps.clear();
                }
            }
            blocks = choose_blocks(&runs_of(&chains));
        }
        let runs = runs_of(&chains);
        let split = splits(&blocks, runs.iter().copied().max().unwrap_or(1));
        let recipe: Vec<Vec<(usize, usize)>> = blocks
            .iter()
            .map(|&m| {
                if m == 1 {
                    return Vec::new();
                }
                let sp = splits(&blocks[..blocks.partition_point(|&l| l < m)], m);
                let mut t = 0;
                sp[m]
                    .iter()
                    .map(|&j| {
                        t += blocks[j];
                        (j, t - blocks[j])
                    })
                    .collect()
            })
            .collect();
        let mut p = Program {
            terms: Vec::new(),
            nodes: Vec::new(),
            regs: 0,
            blocks,
            recipe,
            split,
            max_off: offs.iter().map(|o| o[len - 1]).max().unwrap_or(0),
        };
        // Reverse pre-order is a post-order: every chain after all of its descendants.
        let mut value: Vec<Option<Value>> = (0..chains.len()).map(|_| None).collect();
        let mut free: Vec<u16> = Vec::new();
        for ci in (0..chains.len()).rev() {
            let kids: Vec<Value> = chains[ci].kids.iter().filter_map(|&c| value[c].take()).collect();
            let own = p.push_terms(&chains[ci].steps);
            if kids.is_empty() && ci != 0 {
                value[ci] = Some(Value::Leaf(own));
                continue;
            }
            let mut node = Node { dst: 0, regs: Vec::new(), leaves: Vec::new(), pairs: Vec::new(), own };
            for v in kids {
                match v {
                    Value::Leaf(r) => node.leaves.push(r),
                    Value::Reg(r) => node.regs.push(r),
                }
            }
            p.pair_leaves(&mut node);
            // A node reads its children's registers before it writes its own, query by
            // query, so it may reuse one of them.
            free.extend(node.regs.iter().copied());
            node.dst = free.pop().unwrap_or_else(|| {
                p.regs += 1;
                (p.regs - 1) as u16
            });
            value[ci] = Some(Value::Reg(node.dst));
            p.nodes.push(node);
        }
        p
    }

    /// Appends the diagonal-block terms of a chain of `(k, o)` steps; returns their range.
    fn push_terms(&mut self, chain: &[(usize, usize)]) -> Range<usize> {
        let first = self.terms.len();
        let mut i = 0;
        for m in run_lengths(chain) {
            let mut at = i;
            for &j in &self.split[m] {
                self.terms.push(Term { lvl: j as u8, k: chain[at].0 as u32, o: chain[at].1 as u32 });
                at += self.blocks[j];
            }
            i += m;
        }
        first..self.terms.len()
    }

    /// Turns sibling leaves of one term each that read the same block and frame at
    /// adjacent offsets into pairs.
    fn pair_leaves(&self, node: &mut Node) {
        let single = |r: &Range<usize>| (r.len() == 1).then(|| self.terms[r.start]);
        let mut i = 0;
        while i < node.leaves.len() {
            let partner = single(&node.leaves[i]).and_then(|t| {
                node.leaves
                    .iter()
                    .position(|r| single(r).is_some_and(|u| u.lvl == t.lvl && u.k == t.k && u.o == t.o + 1))
            });
            match partner {
                Some(j) => {
                    node.pairs.push(node.leaves[i].start);
                    let (a, b) = (i.max(j), i.min(j));
                    node.leaves.remove(a);
                    node.leaves.remove(b);
                    i = 0;
                }
                None => i += 1,
            }
        }
    }

    /// The register that holds the result.
    fn out(&self) -> u16 {
        self.nodes.last().map_or(0, |n| n.dst)
    }
}

#[inline(always)]
fn add_u<V: Simd, const U: usize>(x: [V; U], y: [V; U]) -> [V; U] {
    std::array::from_fn(|u| x[u].add(y[u]))
}

#[inline(always)]
fn min_u<V: Simd, const U: usize>(x: [V; U], y: [V; U]) -> [V; U] {
    std::array::from_fn(|u| x[u].min(y[u]))
}

/// One query's view of the strip buffer at one strip column: `U` vectors of [`LANES`]
/// lanes at any term offset, read without bounds checks.
#[derive(Clone, Copy)]
struct Window(*const f32);

impl Window {
    /// # Safety
    /// `self.0 + o .. self.0 + o + U·LANES` must lie inside the strip buffer
    /// ([`band_impl`] checks this once per band for every term offset).
    #[inline(always)]
    unsafe fn load<V: Simd, const U: usize>(self, t: V::Token, o: usize) -> [V; U] {
        // SAFETY: in bounds by the caller's contract; `Lane` only needs `f32` alignment.
        std::array::from_fn(|u| V::load(t, unsafe { &*self.0.add(o + u * LANES).cast::<Lane>() }))
    }

    /// `min(values at o, values at o + 1)`: with a register shuffle where that is cheap
    /// (AVX-512), else two loads.
    ///
    /// # Safety
    /// `self.0 + o .. self.0 + o + (U + 1)·LANES` must lie inside the strip buffer.
    #[inline(always)]
    unsafe fn load_pair<V: Simd, const U: usize>(self, t: V::Token, o: usize) -> [V; U] {
        // SAFETY: `o .. o + U·LANES` is inside the buffer (the caller's contract).
        let x = unsafe { self.load::<V, U>(t, o) };
        let y: [V; U] = if V::SHIFT_IN_REGISTERS {
            // SAFETY: `o + U·LANES .. o + (U + 1)·LANES` is inside the buffer (the caller's
            // contract); `Lane` only needs `f32` alignment.
            let extra = V::load(t, unsafe { &*self.0.add(o + U * LANES).cast::<Lane>() });
            std::array::from_fn(|u| x[u].next1(if u + 1 < U { x[u + 1] } else { extra }))
        } else {
            // SAFETY: `o + 1 .. o + 1 + U·LANES` is inside the buffer (the caller's contract).
            unsafe { self.load::<V, U>(t, o + 1) }
        };
        min_u(x, y)
    }

    /// `Σ` of a chain's terms (strip-buffer offsets), in term order.
    ///
    /// # Safety
    /// As [`Window::load`], for every offset in `offs`.
    #[inline(always)]
    unsafe fn chain_sum<V: Simd, const U: usize>(self, t: V::Token, offs: &[usize]) -> [V; U] {
        let Some((&first, rest)) = offs.split_first() else {
            return [V::splat(t, f32::INFINITY); U];
        };
        // SAFETY: the caller's contract.
        let mut acc = unsafe { self.load::<V, U>(t, first) };
        for &o in rest {
            // SAFETY: as above.
            acc = add_u(acc, unsafe { self.load::<V, U>(t, o) });
        }
        acc
    }
}

/// Evaluates every node of `p` for one query at one strip column: register slots
/// `regs[r * U..][..U]` (`regs` holds `p.regs · U` slots). Term `t` reads `win` at offset
/// `toff[t]`.
///
/// # Safety
/// As [`Window::load`], for every offset in `toff`.
#[inline(always)]
unsafe fn run_query<V: Simd, const U: usize>(t: V::Token, p: &Program, toff: &[usize], win: Window, regs: &mut [Slot]) {
    for node in &p.nodes {
        let own = &toff[node.own.clone()];
        let acc = if node.regs.is_empty() && node.leaves.is_empty() && node.pairs.is_empty() {
            // SAFETY: the caller's contract.
            unsafe { win.chain_sum::<V, U>(t, own) }
        } else {
            let mut acc = [V::splat(t, f32::INFINITY); U];
            for &r in &node.regs {
                let at = r as usize * U;
                if let Some(x) = regs.get(at..at + U) {
                    acc = min_u(acc, std::array::from_fn(|u| V::load(t, &x[u].0)));
                }
            }
            for &term in &node.pairs {
                // SAFETY: the caller's contract (for `term` and the term one column later,
                // whose last lane `load_next` reads from 16 more values at the end).
                acc = min_u(acc, unsafe { win.load_pair::<V, U>(t, toff[term]) });
            }
            for leaf in &node.leaves {
                // SAFETY: the caller's contract.
                acc = min_u(acc, unsafe { win.chain_sum::<V, U>(t, &toff[leaf.clone()]) });
            }
            for &o in own {
                // SAFETY: the caller's contract.
                acc = add_u(acc, unsafe { win.load::<V, U>(t, o) });
            }
            acc
        };
        let at = node.dst as usize * U;
        if let Some(x) = regs.get_mut(at..at + U) {
            for (v, dst) in acc.iter().zip(x) {
                v.store(&mut dst.0);
            }
        }
    }
}

/// Block `l` of a strip buffer (`m` steps long) from shorter blocks: `G[l][x] = Σ
/// (G[j][x + t·sw + t] for (j, t) in recipe)` for `x = r·sw + c`, as one pass over the
/// plane, 64 values at a time. Entries whose block leaves the strip (`c > sw − m` or the
/// last `m − 1` rows) hold partial sums or stale values: programs never read them (a term
/// of block `G_m` at column `c` is only read where `c + m ≤ sw − 1`, and its rows lie inside
/// the band).
#[inline(always)]
fn build_block(g: &mut [f32], plane: usize, nrows: usize, sw: usize, l: usize, m: usize, recipe: &[(usize, usize)]) {
    const CH: usize = 64;
    if nrows < m || sw < m {
        return;
    }
    let (src, out) = g.split_at_mut(l * plane);
    let n = (nrows - (m - 1)) * sw - (m - 1);
    let out = &mut out[..n];
    let srcs: Vec<&[f32]> =
        recipe.iter().map(|&(j, t)| &src[j * plane + t * sw + t..j * plane + t * sw + t + n]).collect();
    let Some((first, rest)) = srcs.split_first() else {
        return;
    };
    let full = n - n % CH;
    for x in (0..full).step_by(CH) {
        let mut acc: [f32; CH] = first[x..x + CH].try_into().unwrap_or([0.0; CH]);
        for r in rest {
            for (a, &b) in acc.iter_mut().zip(&r[x..x + CH]) {
                *a += b;
            }
        }
        out[x..x + CH].copy_from_slice(&acc);
    }
    for x in full..n {
        out[x] = rest.iter().fold(first[x], |a, r| a + r[x]);
    }
}

/// Asks the cache for `x[at..at + n]` ahead of use (no-op off x86-64).
#[inline(always)]
fn prefetch(x: &[f32], at: usize, n: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        let end = (at + n).min(x.len());
        let mut i = at;
        while i < end {
            // SAFETY: `i < x.len()`, so the address is inside `x`; a prefetch never faults
            // and reads nothing.
            unsafe { std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(x.as_ptr().add(i).cast()) };
            i += 16;
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (x, at, n);
}

/// One register slot of an inner trie node: 16 lanes on their own cache line.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Slot(Lane);

/// A band: queries `0..nqb` whose trajectories start at rows `lo + i` and share one program.
struct Band<'a> {
    /// First row of the band.
    lo: usize,
    /// Rows the band reads.
    nrows: usize,
    /// Number of queries.
    nqb: usize,
    program: &'a Program,
    /// Rows whose entries the kernel checks for NaN/Inf while it copies them (inside
    /// `lo..lo + nrows`).
    check: Range<usize>,
}

/// Reusable per-task buffers of the band kernel.
#[derive(Default)]
struct BandBufs {
    /// The strip buffer: block `l` (`Program::blocks[l]`), band row `r`, strip column `c` at
    /// `l·plane + r·sw + c` from a 64-byte boundary (see [`band_impl`]).
    strip: Vec<f32>,
    regs: Vec<Slot>,
    /// Query `i`'s scores: [`BandBufs::score_row`] (rows start on a cache line).
    scores: Vec<f32>,
    strip_min: Vec<f32>,
    /// Whether a checked row held NaN or ±∞.
    bad: bool,
}

/// The first index of `x` on a 64-byte boundary (buffers keep `LANES` values of slack).
fn line_start(x: &[f32]) -> usize {
    x.as_ptr().align_offset(64).min(LANES)
}

impl BandBufs {
    /// Distance between two queries' score rows for `d` starts.
    fn score_stride(d: usize) -> usize {
        d.next_multiple_of(LANES)
    }

    /// Query `i`'s `d` scores, as [`band_impl`] left them.
    fn score_row(&self, i: usize, d: usize) -> &[f32] {
        let at = line_start(&self.scores) + i * Self::score_stride(d);
        &self.scores[at..at + d]
    }
}

/// Copies `src` to the front of `dst`; returns whether `src[..checked]` holds NaN or ±∞
/// (`x · 0` is 0 for every finite `x` and NaN otherwise: one multiply-add per value, in the
/// same pass as the copy).
#[inline(always)]
fn copy_row(dst: &mut [f32], src: &[f32], checked: usize) -> bool {
    let checked = checked.min(src.len());
    let n = src.len() - src.len() % LANES;
    let nc = checked - checked % LANES;
    let mut z = [0f32; LANES];
    let (dm, dr) = dst[..src.len()].split_at_mut(n);
    let (sm, sr) = src.split_at(n);
    for (j, (dc, sc)) in dm.chunks_exact_mut(LANES).zip(sm.chunks_exact(LANES)).enumerate() {
        dc.copy_from_slice(sc);
        if j * LANES < nc {
            for t in 0..LANES {
                z[t] += sc[t] * 0.0;
            }
        }
    }
    for (d, &v) in dr.iter_mut().zip(sr) {
        *d = v;
    }
    z.iter().any(|&x| x != 0.0) || src[nc..checked].iter().any(|v| !v.is_finite())
}

/// Scores every query of `band` against every start (query `i`'s row of `bufs.scores`, see
/// [`BandBufs`]) and keeps the minimum of every strip: `bufs.strip_min[i * d.div_ceil(TILE) + t]`.
///
/// The band is processed in strips of `TILE` starts: the strip's rows of the matrix are
/// copied into the strip buffer (+∞ past the database's end) while the next strip's are
/// prefetched, the longer diagonal blocks are built from them once for all queries of the
/// band, then each node of the program runs query by query on `U × 16` starts at a
/// time, its leaf chains summed in registers.
#[inline(always)]
fn band_impl<V: Simd, const U: usize>(t: V::Token, flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs) {
    const { assert!(TILE.is_multiple_of(U * LANES)) };
    let p = band.program;
    // Row stride ≡ −1 (mod 16): the rows a block sums (`x + t·(sw + 1)`) then share one
    // alignment, which the 64-byte-aligned buffer makes a whole cache line.
    let sw = (TILE + p.max_off + 2).next_multiple_of(LANES) - 1;
    let (nrows, nqb) = (band.nrows, band.nqb);
    // Planes start on a cache line too.
    let plane = (nrows * sw).next_multiple_of(LANES);
    let nstrips = d.div_ceil(TILE);
    let BandBufs { strip: buf, regs, scores: sbuf, strip_min, bad } = bufs;
    *bad = false;
    let levels = p.blocks.len();
    // `LANES` values of slack after the planes: a pair reads 16 values past its term.
    buf.resize(levels * plane + 2 * LANES, f32::INFINITY);
    let skew = line_start(buf);
    let strip = &mut buf[skew..skew + levels * plane + LANES];
    regs.resize(p.regs.max(1) * U, Slot([f32::INFINITY; LANES]));
    let ld = BandBufs::score_stride(d);
    sbuf.resize(nqb * ld + LANES, f32::INFINITY);
    let first = line_start(sbuf);
    let scores = &mut sbuf[first..first + nqb * ld];
    strip_min.resize(nqb * nstrips, f32::INFINITY);
    let toff: Vec<usize> = p.terms.iter().map(|t| t.lvl as usize * plane + t.k as usize * sw + t.o as usize).collect();
    // Query `i` at strip column `c < TILE` reads `strip[i·sw + c + toff[t]..][..U·LANES]`
    // (a pair `(U + 1)·LANES`): in bounds for every term, since `k + i < nrows`, `o + TILE <
    // sw` and the slack (checked here once, so that the kernel can read without bounds
    // checks).
    let reach = toff.iter().max().map_or(0, |&o| o + (nqb.max(1) - 1) * sw + TILE + LANES);
    if reach > strip.len() {
        debug_assert!(false, "strip layout");
        return;
    }
    let out = p.out() as usize;
    for ti in 0..nstrips {
        let s0 = ti * TILE;
        let w = sw.min(d - s0);
        for r in 0..nrows {
            let src = (band.lo + r) * d + s0;
            let dst = &mut strip[r * sw..(r + 1) * sw];
            // Each entry of a checked row is checked once: in the strip whose own starts
            // (not its right margin) cover it.
            let checked = if band.check.contains(&(band.lo + r)) { TILE } else { 0 };
            *bad |= copy_row(dst, &flat[src..src + w], checked);
            dst[w..].fill(f32::INFINITY);
        }
        for l in 1..levels {
            build_block(strip, plane, nrows, sw, l, p.blocks[l], &p.recipe[l]);
        }
        let m = TILE.min(d - s0);
        for i in 0..nqb {
            if s0 + sw < d {
                // The next strip's new columns, a few rows per query: spread out, the
                // prefetches overlap with the arithmetic instead of queueing.
                for r in (i..nrows).step_by(nqb) {
                    prefetch(flat, (band.lo + r) * d + s0 + sw, TILE);
                }
            }
            for c in (0..m).step_by(U * LANES) {
                // SAFETY: `i < nqb` and `c + U·LANES ≤ TILE`: inside `reach` (checked above).
                unsafe { run_query::<V, U>(t, p, &toff, Window(strip.as_ptr().add(i * sw + c)), regs) };
                let w = (U * LANES).min(m - c);
                let at = i * ld + s0 + c;
                let slots = &regs[out * U..(out + 1) * U];
                let dst = &mut scores[at..at + w];
                if w == U * LANES {
                    for (d16, s16) in dst.chunks_exact_mut(LANES).zip(slots) {
                        d16.copy_from_slice(&s16.0);
                    }
                } else {
                    for (d16, s16) in dst.chunks_mut(LANES).zip(slots) {
                        d16.copy_from_slice(&s16.0[..d16.len()]);
                    }
                }
            }
        }
        for i in 0..nqb {
            strip_min[i * nstrips + ti] = min16(&scores[i * ld + s0..i * ld + s0 + m]);
        }
    }
}

/// [`band_impl`] with each flavour's unroll `U` (16-lane registers per query step).
trait BandKernel: Simd {
    fn band(t: Self::Token, flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs);
}

#[cfg(target_arch = "x86_64")]
impl BandKernel for x86::Avx512 {
    #[inline(always)]
    fn band(t: Self::Token, flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs) {
        band_impl::<Self, 8>(t, flat, d, band, bufs);
    }
}

#[cfg(target_arch = "x86_64")]
impl BandKernel for x86::Avx2 {
    #[inline(always)]
    fn band(t: Self::Token, flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs) {
        band_impl::<Self, 2>(t, flat, d, band, bufs);
    }
}

impl BandKernel for Portable {
    #[inline(always)]
    fn band(t: Self::Token, flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs) {
        band_impl::<Self, 1>(t, flat, d, band, bufs);
    }
}

#[inline(always)]
fn band_v<V: BandKernel>(t: V::Token, flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs) {
    V::band(t, flat, d, band, bufs);
}

simd_dispatch! {
    /// Score `s` of query `i` = `min_v Σ_k E[lo + i + k, s + ⌊k·v⌋]` (+∞ where a trajectory
    /// leaves the database) for every query `i` of the band, and the strip minima.
    fn score_band[](flat: &[f32], d: usize, band: &Band<'_>, bufs: &mut BandBufs) -> () => band_v[];
}

/// The first minimum of a score row, its value and its uniqueness ratio (`None` if the row
/// is all +∞), from the row and its strip minima (`strip_min[t]` = minimum of
/// `score[t * TILE..(t + 1) * TILE]`): only the strips that hold the best start or the
/// border of its exclusion window are scanned.
fn best_and_ratio(score: &[f32], strip_min: &[f32], half: usize) -> Option<(usize, f32, f32)> {
    let best = min16(strip_min);
    if best == f32::INFINITY {
        return None;
    }
    let n = score.len();
    let t = strip_min.iter().position(|&v| v == best)?;
    let strip = &score[t * TILE..((t + 1) * TILE).min(n)];
    let sb = t * TILE + strip.iter().position(|&v| v == best)?;
    let lo = sb.saturating_sub(half);
    let hi = (sb + half).min(n - 1);
    let mut second = f32::INFINITY;
    for (t, &m) in strip_min.iter().enumerate() {
        let (a, b) = (t * TILE, ((t + 1) * TILE).min(n) - 1);
        if b < lo || a > hi {
            second = second.min(m);
        } else if a < lo || b > hi {
            second = second.min(min16(&score[a..lo.max(a)])).min(min16(&score[(hi + 1).min(b + 1)..=b]));
        }
    }
    let ratio = if second == f32::INFINITY {
        0.0
    } else if second == 0.0 {
        1.0
    } else {
        best / second
    };
    Some((sb, best, ratio))
}

/// Minimum of a slice (+∞ when empty), 16 lanes at a time.
#[inline(always)]
fn min16(x: &[f32]) -> f32 {
    let mut m = [f32::INFINITY; 16];
    let c = x.chunks_exact(16);
    let rest = c.remainder();
    for ch in c {
        for t in 0..16 {
            m[t] = if ch[t] < m[t] { ch[t] } else { m[t] };
        }
    }
    let mut v = rest.iter().fold(f32::INFINITY, |a, &b| if b < a { b } else { a });
    for &t in &m {
        if t < v {
            v = t;
        }
    }
    v
}

/// The first non-finite entry of rows `a..b` of a row-major matrix with `d` columns, as
/// `(row, column, value)`.
fn first_non_finite_rows(isa: Isa, flat: &[f32], d: usize, a: usize, b: usize) -> Option<(usize, usize, f32)> {
    let rows = &flat[a * d..b * d];
    if !any_non_finite(isa, rows) {
        return None;
    }
    let at = rows.iter().position(|v| !v.is_finite())?;
    Some((a + at / d, at % d, rows[at]))
}

/// The query frames `(c0, c1)` of query `q`'s trajectory, or `None` when it is skipped.
fn window_of(q: usize, nq: usize, p: &SearchParams) -> Option<(usize, usize)> {
    let (back, fwd) = match p.window {
        SeqWindow::Centred => (p.ds / 2, p.ds - p.ds / 2),
        SeqWindow::Causal => (p.ds, 0),
    };
    let full = q >= back && q + fwd < nq;
    match (full, p.border) {
        (true, _) => Some((q - back, q + fwd)),
        (false, Border::Skip) => None,
        (false, Border::Truncate) => Some((q.saturating_sub(back), (q + fwd).min(nq - 1))),
    }
}

/// Validates the search options against a (Q, D) matrix; returns the offset table
/// `offs[v][k] = ⌊k·v⌋` for `k = 0..=ds`.
fn check_search(nq: usize, nd: usize, p: &SearchParams) -> Result<Vec<Vec<usize>>> {
    if p.velocities.is_empty() {
        return Err(GanlocError::parameter("velocities", "must not be empty"));
    }
    if p.velocities.len() > u16::MAX as usize {
        return Err(GanlocError::parameter(
            "velocities",
            format!("at most {} velocities, got {}", u16::MAX, p.velocities.len()),
        ));
    }
    if let Some(v) = p.velocities.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
        return Err(GanlocError::parameter("velocities", format!("must be finite and >= 0, got {v}")));
    }
    if p.ds > 100_000 {
        return Err(GanlocError::parameter("ds", format!("must be <= 100000, got {}", p.ds)));
    }
    let offs: Vec<Vec<usize>> = p
        .velocities
        .iter()
        .map(|&v| (0..=p.ds).map(|k| ((k as f64) * v).floor().min(usize::MAX as f64 / 4.0) as usize).collect())
        .collect();
    if nq > 0 && nd > 0 {
        // The longest trajectory any query uses must fit into the database for some velocity.
        let lmax = match p.border {
            Border::Truncate => (p.ds + 1).min(nq),
            Border::Skip => p.ds + 1,
        };
        let shortest = offs.iter().map(|o| o[lmax - 1]).min().unwrap_or(usize::MAX);
        if shortest >= nd && !(p.border == Border::Skip && lmax > nq) {
            return Err(GanlocError::shape(
                "diff",
                format!(
                    "the database axis has {nd} images but the shortest trajectory ({lmax} frames at velocity {}) spans {}",
                    p.velocities.iter().cloned().fold(f64::INFINITY, f64::min),
                    shortest + 1
                ),
            ));
        }
    }
    Ok(offs)
}

/// SeqSLAM's trajectory search over an enhanced (Q, D) difference matrix `dd` (see the
/// module docs for the exact definitions and the border rule).
///
/// When `scores` is given (shape (Q, D)) it receives the sequence score of every query and
/// database index, aligned like `best_index`: `scores[q, j] = score_q(j − (q − c0))`, +∞
/// where no trajectory fits (starts before 0 or running off the database; whole rows of
/// skipped queries). `keep_going` is called on the calling thread between blocks of
/// queries; `false` stops with [`GanlocError::Interrupted`].
///
/// # Errors
/// [`GanlocError::Parameter`] for invalid options or a `threads` that [`crate::parallel::Threads::new`] rejects,
/// [`GanlocError::Shape`] for a `scores` of the wrong shape or a database shorter than every
/// trajectory, [`GanlocError::NonFinite`] for NaN/Inf in `dd`.
pub fn search(
    dd: ArrayView2<'_, f32>,
    p: &SearchParams,
    threads: Option<usize>,
    scores: Option<ArrayViewMut2<'_, f32>>,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<SearchResult> {
    let (nq, nd) = dd.dim();
    let offs = check_search(nq, nd, p)?;
    if let Some(s) = &scores {
        if s.dim() != (nq, nd) {
            return Err(GanlocError::shape("scores", format!("must have shape ({nq}, {nd}), got {:?}", s.dim())));
        }
    }
    let pool = Threads::new(threads)?;
    let mut res = SearchResult {
        best_index: vec![-1; nq],
        best_start: vec![-1; nq],
        best_velocity: vec![-1; nq],
        best_score: vec![f32::INFINITY; nq],
        ratio: vec![f32::INFINITY; nq],
        valid: vec![false; nq],
        length: vec![0; nq],
    };
    if nq == 0 || nd == 0 {
        return Ok(res);
    }
    let dd = dd.as_standard_layout();
    let flat = dd.as_slice().ok_or_else(|| GanlocError::shape("diff", "internal: not contiguous"))?;
    let isa = Isa::detect();
    let half = p.r_window / 2;
    // One program per trajectory length, over the velocities whose trajectory fits into the
    // database (the others score +∞ everywhere; leaving them out bounds the strip width).
    let programs: Vec<Option<Program>> = (1..=p.ds + 1)
        .map(|l| {
            let fit: Vec<Vec<usize>> = offs.iter().filter(|o| o[l - 1] < nd).cloned().collect();
            (!fit.is_empty()).then(|| Program::compile(&fit, l))
        })
        .collect();
    // Work units: runs of up to BAND queries with complete windows (they share rows), and
    // each border query on its own.
    let mut units: Vec<(usize, usize)> = Vec::new();
    let mut q = 0;
    while q < nq {
        let full = window_of(q, nq, p).is_some_and(|(a, b)| b - a == p.ds);
        let mut e = q + 1;
        if full {
            while e < nq && e - q < BAND && window_of(e, nq, p).is_some_and(|(a, b)| b - a == p.ds) {
                e += 1;
            }
        }
        units.push((q, e));
        q = e;
    }
    let mut views: Vec<Option<ArrayViewMut2<'_, f32>>> = Vec::with_capacity(units.len());
    match scores {
        Some(mut rest) => {
            for &(a, b) in &units {
                let (head, tail) = rest.split_at(Axis(0), b - a);
                views.push(Some(head));
                rest = tail;
            }
        }
        None => views.extend(units.iter().map(|_| None)),
    }
    type Row = (i64, i64, i64, f32, f32, bool, u32);
    const INVALID: Row = (-1, -1, -1, f32::INFINITY, f32::INFINITY, false, 0);
    type Bad = Option<(usize, usize, f32)>;
    let nstrips = nd.div_ceil(TILE);
    let work =
        |bufs: &mut BandBufs, (a, b): (usize, usize), sc: &mut Option<ArrayViewMut2<'_, f32>>| -> (Vec<Row>, Bad) {
            // Every row belongs to exactly one unit; the unit checks its own rows, which its
            // band has just read (they are in cache).
            let finish = |out: Vec<Row>, checked: bool| {
                let bad = if checked { None } else { first_non_finite_rows(isa, flat, nd, a, b) };
                (out, bad)
            };
            let wins: Vec<Option<(usize, usize)>> =
                (a..b).map(|q| window_of(q, nq, p).filter(|&(c0, c1)| programs[c1 - c0].is_some())).collect();
            let mut out = Vec::with_capacity(b - a);
            let used: Vec<(usize, usize)> = wins.iter().flatten().copied().collect();
            // A unit is a run of queries with complete windows (consecutive first rows, one
            // program) or a single query.
            let (Some(&(lo, c1)), Some(program)) =
                (used.first(), used.first().and_then(|&(c0, c1)| programs[c1 - c0].as_ref()))
            else {
                if let Some(s) = sc.as_mut() {
                    s.fill(f32::INFINITY);
                }
                out.resize(b - a, INVALID);
                return finish(out, false);
            };
            let band = Band { lo, nrows: c1 - lo + used.len(), nqb: used.len(), program, check: a..b };
            score_band(isa, flat, nd, &band, bufs);
            if bufs.bad {
                return finish(out, false);
            }
            let mut next = 0;
            for (i, win) in wins.iter().enumerate() {
                let qq = a + i;
                let Some((c0, c1)) = *win else {
                    if let Some(s) = sc.as_mut() {
                        s.row_mut(i).fill(f32::INFINITY);
                    }
                    out.push(INVALID);
                    continue;
                };
                let score = bufs.score_row(next, nd);
                let smin = &bufs.strip_min[next * nstrips..(next + 1) * nstrips];
                next += 1;
                let l = c1 - c0 + 1;
                let shift = qq - c0;
                if let Some(s) = sc.as_mut() {
                    let mut row = s.row_mut(i);
                    for j in 0..nd {
                        row[j] = if j >= shift { score[j - shift] } else { f32::INFINITY };
                    }
                }
                let Some((sb, best, ratio)) = best_and_ratio(score, smin, half) else {
                    out.push(INVALID);
                    continue;
                };
                // Velocity of the best start: the first whose own sum is smallest.
                let mut bv = 0usize;
                let mut bvs = f32::INFINITY;
                for (vi, off) in offs.iter().enumerate() {
                    if off[l - 1] + sb < nd {
                        let v: f32 = (0..l).fold(0f32, |acc, k| acc + flat[(c0 + k) * nd + off[k] + sb]);
                        if v < bvs {
                            bvs = v;
                            bv = vi;
                        }
                    }
                }
                let idx = (sb + shift).min(nd - 1);
                out.push((idx as i64, sb as i64, bv as i64, best, ratio, true, l as u32));
            }
            finish(out, true)
        };
    // Rounds of up to ROUND_UNITS units (one parallel pass each, work-stealing inside), with
    // an interruption check between rounds. The input is checked for NaN/Inf inside the
    // units (one pass over cached rows instead of a separate pass over the matrix); the
    // first bad entry stops the search after its round.
    let mut rows: Vec<Row> = Vec::with_capacity(nq);
    let mut u0 = 0;
    while u0 < units.len() {
        let u1 = (u0 + ROUND_UNITS).min(units.len());
        let part: Vec<(Vec<Row>, Bad)> = pool.install(|| {
            units[u0..u1]
                .par_iter()
                .zip(views[u0..u1].par_iter_mut())
                .map_init(BandBufs::default, |bufs, (&u, sc)| work(bufs, u, sc))
                .collect()
        });
        if let Some((r, c, v)) = part.iter().find_map(|x| x.1) {
            return Err(GanlocError::non_finite(
                "diff",
                format!("contains non-finite values (first: {v} at [{r}, {c}])"),
            ));
        }
        rows.extend(part.into_iter().flat_map(|x| x.0));
        if !keep_going() {
            return Err(GanlocError::Interrupted);
        }
        u0 = u1;
    }
    for (q, (i, s, v, sc, r, ok, l)) in rows.into_iter().enumerate() {
        res.best_index[q] = i;
        res.best_start[q] = s;
        res.best_velocity[q] = v;
        res.best_score[q] = sc;
        res.ratio[q] = r;
        res.valid[q] = ok;
        res.length[q] = l;
    }
    Ok(res)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::needless_range_loop)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};

    fn xorshift(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    fn rand2(q: usize, d: usize, seed: u64) -> Array2<f32> {
        let mut r = xorshift(seed);
        Array2::from_shape_fn((q, d), |_| r() as f32)
    }

    /// Direct evaluation of the definition, in f64, for one query.
    fn brute(dd: &Array2<f32>, q: usize, p: &SearchParams) -> Option<(usize, f64, f64)> {
        let (nq, nd) = dd.dim();
        let (a, b) = window_of(q, nq, p)?;
        let l = b - a + 1;
        let mut score = vec![f64::INFINITY; nd];
        for s in 0..nd {
            for &v in &p.velocities {
                let mut tot = 0.0;
                let mut ok = true;
                for k in 0..l {
                    let j = s + ((k as f64) * v).floor() as usize;
                    if j >= nd {
                        ok = false;
                        break;
                    }
                    tot += dd[[a + k, j]] as f64;
                }
                if ok && tot < score[s] {
                    score[s] = tot;
                }
            }
        }
        let (sb, best) =
            score.iter().enumerate().fold((0, f64::INFINITY), |acc, (i, &v)| if v < acc.1 { (i, v) } else { acc });
        let h = p.r_window / 2;
        let second = score
            .iter()
            .enumerate()
            .filter(|(i, _)| i + h < sb || *i > sb + h)
            .map(|(_, &v)| v)
            .fold(f64::INFINITY, f64::min);
        let ratio = if second.is_infinite() { 0.0 } else { best / second };
        Some(((sb + q - a).min(nd - 1), best, ratio))
    }

    #[test]
    fn velocities_match_openseqslam() {
        let v = velocities(10, 0.8, 1.2, None).unwrap();
        assert_eq!(v.len(), 5);
        for (a, b) in v.iter().zip([0.8, 0.9, 1.0, 1.1, 1.2]) {
            assert!((a - b).abs() < 1e-12);
        }
        assert_eq!(velocities(15, 0.8, 1.2, Some(0.1)).unwrap().len(), 5);
        assert_eq!(velocities(15, 0.8, 1.2, None).unwrap().len(), 7);
        assert!(velocities(10, 1.2, 0.8, None).is_err());
        assert!(velocities(10, f64::NAN, 0.8, None).is_err());
        assert!(velocities(10, 0.8, 1.2, Some(0.0)).is_err());
    }

    #[test]
    fn sad_u8_exact_and_f32_close() {
        let mut r = xorshift(3);
        let q = Array3::from_shape_fn((3, 5, 29), |_| (r() * 256.0) as u8);
        let db = Array3::from_shape_fn((4, 5, 29), |_| (r() * 256.0) as u8);
        let m = sad_matrix(q.view(), db.view(), Some(2)).unwrap();
        for i in 0..3 {
            for j in 0..4 {
                let s: i64 = q
                    .index_axis(Axis(0), i)
                    .iter()
                    .zip(db.index_axis(Axis(0), j).iter())
                    .map(|(&a, &b)| (a as i64 - b as i64).abs())
                    .sum();
                assert_eq!(m[[i, j]], (s as f64 / 145.0) as f32);
            }
        }
        let qf = q.mapv(|v| v as f32);
        let dbf = db.mapv(|v| v as f32);
        let mf = sad_matrix(qf.view(), dbf.view(), None).unwrap();
        assert!(mf.iter().zip(m.iter()).all(|(a, b)| (a - b).abs() < 1e-4));
        // Thread-count invariance and non-contiguous input.
        let t = qf.slice(ndarray::s![.., .., ..;2]).to_owned();
        let m1 =
            sad_matrix(qf.slice(ndarray::s![.., .., ..;2]), dbf.slice(ndarray::s![.., .., ..;2]), Some(1)).unwrap();
        let m2 = sad_matrix(t.view(), dbf.slice(ndarray::s![.., .., ..;2]), Some(2)).unwrap();
        assert_eq!(m1, m2);
    }

    #[test]
    fn sad_errors() {
        let a = Array3::<f32>::zeros((2, 4, 4));
        let b = Array3::<f32>::zeros((2, 4, 5));
        assert!(matches!(sad_matrix(a.view(), b.view(), None), Err(GanlocError::Shape { arg: "db", .. })));
        let mut c = Array3::<f32>::zeros((2, 4, 4));
        c[[1, 2, 3]] = f32::NAN;
        assert!(matches!(sad_matrix(a.view(), c.view(), None), Err(GanlocError::NonFinite { arg: "db", .. })));
        let e = Array3::<f32>::zeros((0, 4, 4));
        assert_eq!(sad_matrix(e.view(), a.view(), None).unwrap().dim(), (0, 2));
        assert!(sad_matrix(a.view(), a.view(), Some(0)).is_err());
    }

    #[test]
    fn enhancement_matches_definition_and_flat_rows() {
        let m = rand2(5, 23, 7);
        let mut e = m.clone();
        enhance_contrast(e.view_mut(), 10, None).unwrap();
        let mut want = Array2::<f64>::zeros((5, 23));
        for q in 0..5 {
            for j in 0..23usize {
                let (a, b) = (j.saturating_sub(5), (j + 5).min(22));
                let w: Vec<f64> = (a..=b).map(|k| m[[q, k]] as f64).collect();
                let mu = w.iter().sum::<f64>() / w.len() as f64;
                let sd = (w.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / (w.len() - 1) as f64).sqrt();
                want[[q, j]] = (m[[q, j]] as f64 - mu) / sd;
            }
        }
        let lo = want.iter().cloned().fold(f64::INFINITY, f64::min);
        for (a, b) in e.iter().zip(want.iter()) {
            assert!((*a as f64 - (b - lo)).abs() < 1e-5);
        }
        let mut flat = Array2::<f32>::from_elem((2, 12), 3.0);
        flat[[1, 0]] = 4.0;
        enhance_contrast(flat.view_mut(), 4, None).unwrap();
        assert!(flat.iter().all(|v| v.is_finite()));
        assert!(enhance_contrast(flat.view_mut(), 1, None).is_err());
        let mut bad = flat.clone();
        bad[[0, 3]] = f32::INFINITY;
        assert!(matches!(enhance_contrast(bad.view_mut(), 4, None), Err(GanlocError::NonFinite { .. })));
    }

    #[test]
    fn search_matches_brute_force_all_modes() {
        for (seed, window, border, ds) in [
            (1, SeqWindow::Centred, Border::Truncate, 10),
            (2, SeqWindow::Causal, Border::Truncate, 6),
            (3, SeqWindow::Centred, Border::Skip, 4),
            (4, SeqWindow::Causal, Border::Skip, 5),
            (5, SeqWindow::Centred, Border::Truncate, 0),
        ] {
            let dd = rand2(31, 150, seed);
            let vel = if ds > 0 { velocities(ds, 0.8, 1.2, None).unwrap() } else { vec![1.0] };
            let p = SearchParams { ds, velocities: vel, window, r_window: 10, border };
            let mut sc = Array2::<f32>::zeros((31, 150));
            let r = search(dd.view(), &p, Some(2), Some(sc.view_mut()), &mut || true).unwrap();
            for q in 0..31 {
                match brute(&dd, q, &p) {
                    None => {
                        assert!(!r.valid[q] && r.best_index[q] == -1 && r.ratio[q].is_infinite());
                        assert!(sc.row(q).iter().all(|v| v.is_infinite()));
                    }
                    Some((idx, best, ratio)) => {
                        assert!(r.valid[q]);
                        assert_eq!(r.best_index[q], idx as i64, "seed {seed} q {q}");
                        assert!((r.best_score[q] as f64 - best).abs() < 1e-4);
                        assert!((r.ratio[q] as f64 - ratio).abs() < 1e-5);
                        assert!(r.ratio[q] <= 1.0 && r.ratio[q] >= 0.0);
                        // The aligned score row has its minimum at best_index.
                        let (amin, _) =
                            sc.row(q)
                                .iter()
                                .enumerate()
                                .fold((0, f32::INFINITY), |a, (i, &v)| if v < a.1 { (i, v) } else { a });
                        assert_eq!(amin as i64, r.best_index[q].min(149));
                    }
                }
            }
        }
    }

    #[test]
    fn search_is_thread_invariant_and_finds_planted_diagonal() {
        let mut dd = rand2(60, 200, 9);
        for q in 0..60 {
            dd[[q, q + 70]] = 0.0;
        }
        let p = SearchParams::default();
        let a = search(dd.view(), &p, Some(1), None, &mut || true).unwrap();
        let b = search(dd.view(), &p, Some(2), None, &mut || true).unwrap();
        assert_eq!(a, b);
        for q in 0..60 {
            assert_eq!(a.best_index[q], q as i64 + 70);
            assert!(a.ratio[q] < 0.5);
        }
        // Non-contiguous input gives the same result.
        let t = dd.t().to_owned();
        let c = search(t.t(), &p, None, None, &mut || true).unwrap();
        assert_eq!(a, c);
    }

    #[test]
    fn infeasible_velocities_are_ignored() {
        let dd = rand2(20, 50, 3);
        let mut p = SearchParams { ds: 4, velocities: vec![1.0, 1e9], ..SearchParams::default() };
        let a = search(dd.view(), &p, None, None, &mut || true).unwrap();
        p.velocities = vec![1.0];
        let b = search(dd.view(), &p, None, None, &mut || true).unwrap();
        assert_eq!(a.best_index, b.best_index);
        assert_eq!(a.ratio, b.ratio);
    }

    /// Checks every query of `search` against the brute-force definition.
    fn check_brute(dd: &Array2<f32>, p: &SearchParams, what: &str) {
        let r = search(dd.view(), p, Some(2), None, &mut || true).unwrap();
        for q in 0..dd.nrows() {
            match brute(dd, q, p) {
                None => assert!(!r.valid[q], "{what} q {q}"),
                Some((idx, best, ratio)) => {
                    assert_eq!(r.best_index[q], idx as i64, "{what} q {q}");
                    assert!((r.best_score[q] as f64 - best).abs() < 1e-4 * best.max(1.0), "{what} q {q}");
                    assert!((r.ratio[q] as f64 - ratio).abs() < 1e-5, "{what} q {q}");
                }
            }
        }
    }

    #[test]
    fn search_matches_brute_force_across_bands_strips_and_windows() {
        // 75 queries: two full bands and a partial one plus borders; 700 starts: two full
        // strips and a partial last one; exclusion windows inside one strip, spanning
        // strips, and wider than the database.
        let dd = rand2(75, 700, 11);
        for r_window in [0, 10, 300, 555, 2000] {
            let p = SearchParams { r_window, ..SearchParams::default() };
            check_brute(&dd, &p, &format!("r_window {r_window}"));
        }
        // A deep trie (31 velocities that part at many frames), a single velocity, and
        // OpenSeqSLAM2's ds = 15 with a velocity step.
        let deep = SearchParams {
            ds: 8,
            velocities: velocities(8, 0.5, 2.0, Some(0.05)).unwrap(),
            border: Border::Skip,
            ..SearchParams::default()
        };
        check_brute(&dd, &deep, "deep");
        let one = SearchParams { velocities: vec![1.0], window: SeqWindow::Causal, ..SearchParams::default() };
        check_brute(&dd, &one, "one velocity");
        let os2 =
            SearchParams { ds: 15, velocities: velocities(15, 0.8, 1.2, Some(0.1)).unwrap(), ..Default::default() };
        check_brute(&dd, &os2, "openseqslam2");
    }

    #[test]
    fn search_matches_brute_force_on_random_shapes_and_velocity_sets() {
        // Small and odd shapes (fewer starts than a strip, a single query, D barely longer
        // than a trajectory), velocity sets that share no prefix or many, zero and fast
        // velocities, both windows and borders: the unchecked loads must stay in bounds and
        // every answer must equal the definition.
        let mut r = xorshift(77);
        let mut pick = |n: usize| (r() * n as f64) as usize;
        for case in 0..120 {
            let nq = 1 + pick(40);
            let ds = pick(13);
            let nv = 1 + pick(7);
            let vel: Vec<f64> = (0..nv).map(|_| [0.0, 0.5, 0.8, 1.0, 1.05, 1.3, 2.0, 3.7][pick(8)]).collect();
            let reach = vel.iter().map(|&v| ((ds as f64) * v).floor() as usize).min().unwrap_or(0);
            let nd = reach + 1 + pick(300);
            let p = SearchParams {
                ds,
                velocities: vel,
                window: if pick(2) == 0 { SeqWindow::Centred } else { SeqWindow::Causal },
                r_window: pick(40),
                border: if pick(2) == 0 { Border::Truncate } else { Border::Skip },
            };
            let dd = rand2(nq, nd, 1000 + case);
            // `nd` fits the shortest trajectory, so every case is valid.
            check_brute(&dd, &p, &format!("case {case} {p:?} ({nq}, {nd})"));
        }
    }

    #[test]
    fn non_finite_entries_are_found_where_they_are() {
        // Anywhere in the matrix, the first bad entry (row-major) is named, whether the row
        // belongs to a band, a border query or a skipped query, and in any strip.
        for &(r, c) in &[(0usize, 0usize), (40, 3), (40, 699), (74, 350), (3, 256), (60, 511)] {
            for border in [Border::Truncate, Border::Skip] {
                let mut dd = rand2(75, 700, 12);
                dd[[r, c]] = f32::NAN;
                dd[[74, 699]] = f32::INFINITY;
                let p = SearchParams { border, ..SearchParams::default() };
                match search(dd.view(), &p, Some(2), None, &mut || true) {
                    Err(GanlocError::NonFinite { arg: "diff", msg }) => {
                        let want = if (r, c) == (74, 699) { "inf".to_string() } else { format!("[{r}, {c}]") };
                        assert!(msg.contains(&want), "{msg} ({r}, {c})");
                    }
                    other => panic!("expected NonFinite for ({r}, {c}), got {other:?}"),
                }
            }
        }
    }

    #[test]
    fn program_blocks_and_terms() {
        // OpenSeqSLAM's defaults: blocks of 1 and 5, 10 terms (the first frame moved into
        // both subtrees), 8 children in all, of which two pairs of adjacent single-term
        // leaves (v = 0.8 / 0.9 at frame 6, v = 1.0 / 1.1 at frame 10).
        let offs = check_search(20, 50, &SearchParams::default()).unwrap();
        let p = Program::compile(&offs, 11);
        assert_eq!(p.blocks, vec![1, 5]);
        assert_eq!(p.terms.len(), 10);
        let kids: usize = p.nodes.iter().map(|n| n.leaves.len() + n.regs.len() + 2 * n.pairs.len()).sum();
        assert_eq!(kids, 8);
        let pairs: Vec<(u8, u32, u32)> = p
            .nodes
            .iter()
            .flat_map(|n| n.pairs.iter().map(|&t| (p.terms[t].lvl, p.terms[t].k, p.terms[t].o)))
            .collect();
        assert_eq!(pairs.len(), 2);
        assert!(pairs.contains(&(1, 6, 4)) && pairs.contains(&(0, 10, 10)), "{pairs:?}");
        assert_eq!(p.max_off, 12);
    }

    #[test]
    fn search_errors() {
        let dd = rand2(20, 8, 1);
        // Database shorter than any full trajectory.
        assert!(matches!(
            search(dd.view(), &SearchParams::default(), None, None, &mut || true),
            Err(GanlocError::Shape { .. })
        ));
        let dd = rand2(20, 40, 1);
        let mut p = SearchParams::default();
        p.velocities.clear();
        assert!(search(dd.view(), &p, None, None, &mut || true).is_err());
        let mut p = SearchParams::default();
        p.velocities[0] = -1.0;
        assert!(search(dd.view(), &p, None, None, &mut || true).is_err());
        let mut bad = dd.clone();
        bad[[3, 3]] = f32::NAN;
        assert!(matches!(
            search(bad.view(), &SearchParams::default(), None, None, &mut || true),
            Err(GanlocError::NonFinite { .. })
        ));
        let mut wrong = Array2::<f32>::zeros((3, 3));
        assert!(search(dd.view(), &SearchParams::default(), None, Some(wrong.view_mut()), &mut || true).is_err());
        assert!(matches!(
            search(dd.view(), &SearchParams::default(), None, None, &mut || false),
            Err(GanlocError::Interrupted)
        ));
        assert!("sideways".parse::<SeqWindow>().is_err());
        assert!("drop".parse::<Border>().is_err());
    }
}
