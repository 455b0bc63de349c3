//! SSIM between 2-D maps and the query × database SSIM score matrix.
//!
//! # Method
//! For two maps `a`, `b` and a normalised separable window `w` (Gaussian or uniform),
//! scikit-image's SSIM is the mean over the *valid* region (every output pixel whose window
//! lies inside the map) of
//!
//! ```text
//! S = (2 μa μb + C1)(2 σab + C2) / ((μa² + μb² + C1)(σa² + σb² + C2))
//! ```
//!
//! with `μ = w * x`, `σx² = n (w * x² − μx²)`, `σab = n (w * ab − μa μb)`, `n` the sample
//! covariance factor (1 for the Gaussian window, `N/(N−1)` for the uniform one), `C1 = (k1 L)²`,
//! `C2 = (k2 L)²`.
//!
//! Everything that depends on one map only (μ, σ², the min–max normalisation) is computed once
//! per map in `f64`, on the map divided by `data_range` and centred on its mean, so that no
//! product sees the values' offset from zero; where a window's mean is still far from the
//! map's mean against its spread (plateaus) the variance is taken about the window's own
//! mean (`RECOMPUTE_RISK` in `ssim/pack.rs`). Evaluating `w * x² − μ²` on the raw values, as
//! scikit-image does, cancels there (plateau maps with `data_range = 1e-7` gave SSIM off by
//! 0.98; scikit-image is off by 0.04–0.3 on such maps): the reference is exact arithmetic.
//! Only the cross term `w * ab` depends on the pair; it is computed in `f32`
//! on maps centred on their own mean, 16 database maps at a time with the database index in
//! the SIMD lanes: the product, the horizontal and the vertical pass are pure lane-wise FMAs
//! without shuffles, and the vertical pass streams through ring buffers of rows, so the working
//! set of one (query, 16 maps) unit stays in L1/L2. The kernel is compiled three times
//! (AVX-512, AVX2 + FMA, portable) and chosen at run time, so the build stays portable.
//!
//! # Precision of the cross term
//! `σab = n (w * a'b' − Sa Sb)` (`a'`, `b'` the centred maps, `Sa`, `Sb` their local means) is a
//! small difference of large terms wherever both maps are nearly constant far from their
//! means (a saturated sky, plateaus): there `f32` rounding is amplified by `1 / C2`, and being
//! the same at every pixel of the region it does not average out. Three things keep the error
//! below 1e-5 (measured: ≤ 3.9e-6 on every pair family of the real Nordland frames, ≤ 7e-6 on
//! adversarial plateau maps, against 2.8e-5 before):
//!
//! * both passes run in *difference form* ([`diff_coefficients`]): they sum the differences of
//!   neighbouring values (small on smooth regions) and add the large centre value last, so a
//!   pass costs about one rounding instead of one per tap;
//! * `Sa`, `Sb` are computed (in `f64`, from the `f32` centred maps) with the window the
//!   kernel's `f32` coefficients realise exactly, which sums to 1: the subtraction cancels
//!   exactly on flat windows instead of leaving `(W² − 1) Sa Sb` for weights of sum `W ≠ 1`;
//! * a window on which the query map is constant has `σab = 0` exactly, and is given that.
//!
//! What `f32` cannot do: windows that are *nearly* (not exactly) constant, with a spread near
//! `k2`, at a level `D` (in units of `data_range`) from their map's mean lose about
//! `1e-6 D²` in the rounding of `v ≈ Sa Sb` (measured worst: 3e-6 at `D = 1`, the most
//! `normalize` allows; 3e-5 at `D = 3`, 2e-2 at `D = 100`). Exactly constant regions at any
//! `D` (and everything [`ssim_f64`] computes) are exact.
//!
//! The difference form costs ~20 % more, so it is used where it is needed: each map gets a
//! [`cancellation_risk`] (how much its cross term can exceed its covariance, relative to the
//! SSIM denominator), and a pair whose risk product guarantees an error within
//! [`PLAIN_ERROR_BUDGET`] even in the plain sums ([`risk_max`]; random and textured maps)
//! takes the plain kernel. Which kernel a pair takes depends on the 16 database maps of its
//! group, never on the number of threads.
//!
//! Each entry is computed by one thread in a fixed order, so results do not depend on the
//! number of threads.
//!
//! # Code
//! This file: the `f64` reference [`ssim_f64`]; `ssim/params.rs`: the options and their
//! resolved constants; `ssim/driver.rs`: input checks and the score-matrix driver;
//! `ssim/pack.rs`: per-map statistics, packing and cancellation risk; `ssim/kernel.rs`: the
//! pair kernels (plain and difference form) and their SIMD dispatch; `ssim/prepared.rs`: a
//! database packed once for many calls; `ssim/tests.rs`.

use ndarray::{ArrayView2, Axis};

use crate::error::Result;

pub use crate::simd::Isa;
/// Number of database maps scored together, one per SIMD lane.
pub use crate::simd::LANES;

mod driver;
mod kernel;
mod pack;
mod params;
pub mod prepared;
#[cfg(test)]
mod tests;

pub use driver::{score_matrix, score_matrix_into, score_matrix_into_isa, BLOCK_BUDGET_BYTES};
pub use pack::PLAIN_ERROR_BUDGET;
pub use params::{SsimKernel, SsimParams, Window, K_RANGE, MAX_SCALED_VALUE};

use driver::{check_inputs, check_values};
use pack::{filter_valid, map_stats, pixel_risk, window_cov, RECOMPUTE_RISK};

/// The element types of maps (`f32`, `f64`, ...): every per-map statistic is computed on
/// their `f64` values.
pub trait MapValue: Copy + Into<f64> + Send + Sync {}

impl<T: Copy + Into<f64> + Send + Sync> MapValue for T {}

/// Mean SSIM of one pair of maps, computed entirely in `f64` (a reference path: it does not
/// use the packed kernel): on the centred maps divided by `data_range`, in difference form
/// (`w * a'b' − Sa Sb`), and about the windows' own means wherever that would cancel, so it
/// agrees with exact arithmetic to ~1e-9 at any scale within [`MAX_SCALED_VALUE`].
///
/// # Errors
/// As [`score_matrix_into`].
pub fn ssim_f64<TA: MapValue, TB: MapValue>(
    a: ArrayView2<'_, TA>,
    b: ArrayView2<'_, TB>,
    params: &SsimParams,
) -> Result<f64> {
    let qa = a.insert_axis(Axis(0));
    let qb = b.insert_axis(Axis(0));
    let (k, g) = check_inputs(&qa, &qb, params, ("a", "b"))?;
    check_values(qa, "a", &k)?;
    check_values(qb, "b", &k)?;
    let sa = map_stats(a, g, &k);
    let sb = map_stats(b, g, &k);
    let prod: Vec<f64> = sa.centered.iter().zip(&sb.centered).map(|(&x, &y)| x * y).collect();
    let exy = filter_valid(&prod, g, &k.w64);
    let mut total = 0.0;
    for (p, &e) in exy.iter().enumerate() {
        let (ma, mb) = (sa.mu[p], sb.mu[p]);
        let (ca, cb) = (sa.cmu[p], sb.cmu[p]);
        // As the variances (`map_stats`): about the local means where the separable
        // `w * a'b' − Sa Sb` would lose more than ~1e-9 of the denominator (Cauchy–Schwarz
        // bounds its rounding by the geometric mean of the two maps' pixel risks).
        let risky = pixel_risk(ca, sa.var[p], &k) * pixel_risk(cb, sb.var[p], &k) > RECOMPUTE_RISK * RECOMPUTE_RISK;
        let cross = if risky { window_cov(&sa.centered, &sb.centered, g, &k.w64, p, ca, cb) } else { e - ca * cb };
        let vxy = k.cov_norm * cross;
        total += ((2.0 * ma * mb + k.c1) * (2.0 * vxy + k.c2))
            / ((ma * ma + mb * mb + k.c1) * (sa.var[p] + sb.var[p] + k.c2));
    }
    Ok(total / (g.ho * g.wo) as f64)
}
