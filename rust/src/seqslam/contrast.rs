//! Local contrast enhancement of a difference matrix ([`enhance_contrast`]) and the
//! vectorised NaN/Inf scans the search shares.

use ndarray::{ArrayView2, ArrayViewMut2, Axis};
use rayon::prelude::*;

use super::kernel::min16;
use crate::error::{GanlocError, Result};
use crate::parallel::Threads;
use crate::simd::{simd_dispatch, Isa, Simd};

#[inline(always)]
pub(super) fn any_non_finite_impl(sl: &[f32]) -> bool {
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
pub(super) fn any_non_finite_v<V: Simd>(_: V::Token, sl: &[f32]) -> bool {
    any_non_finite_impl(sl)
}

simd_dispatch! {
    /// Whether a slice holds NaN or ±∞ (exponent bits all ones), vectorised.
    pub(super) fn any_non_finite[](sl: &[f32]) -> bool => any_non_finite_v[];
}

pub(super) fn first_non_finite_2d(x: ArrayView2<'_, f32>, arg: &'static str) -> Result<()> {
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
pub(super) fn enhance_row_impl(x: &[f64], h: usize, mean: &mut [f64], ss: &mut [f64], out: &mut [f32]) -> f32 {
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
    min16(out)
}

#[inline(always)]
pub(super) fn enhance_row_v<V: Simd>(
    _: V::Token,
    x: &[f64],
    h: usize,
    mean: &mut [f64],
    ss: &mut [f64],
    out: &mut [f32],
) -> f32 {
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
pub(super) fn window_stats(x: &[f64], h: usize, mean: &mut [f64], ss: &mut [f64]) {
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
