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
//! per map in `f64`. Only the cross term `w * ab` depends on the pair; it is computed in `f32`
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
//! The difference form costs ~20 % more, so it is used where it is needed: each map gets a
//! [`cancellation_risk`] (how much its cross term can exceed its covariance, relative to the
//! SSIM denominator), and a pair whose risk product guarantees an error within
//! [`PLAIN_ERROR_BUDGET`] even in the plain sums ([`risk_max`]; random and textured maps)
//! takes the plain kernel. Which kernel a pair takes depends on the 16 database maps of its
//! group, never on the number of threads.
//!
//! Each entry is computed by one thread in a fixed order, so results do not depend on the
//! number of threads.

use std::sync::atomic::{AtomicBool, Ordering};

use ndarray::{ArrayView2, ArrayView3, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{GanlocError, Result};
use crate::parallel::Threads;

pub use crate::simd::Isa;
/// Number of database maps scored together, one per SIMD lane.
pub use crate::simd::LANES;
use crate::simd::{simd_dispatch, Lane, Simd};

/// Bytes of packed map data the score matrix keeps per side (queries, database) at a time.
pub const BLOCK_BUDGET_BYTES: usize = 64 << 20;

/// The SSIM window.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Window {
    /// Gaussian weights (σ = `sigma`), population covariance: scikit-image's
    /// `gaussian_weights=True, use_sample_covariance=False`.
    Gaussian,
    /// Uniform `win_size × win_size` weights, sample covariance: scikit-image's default.
    Uniform,
}

impl std::str::FromStr for Window {
    type Err = GanlocError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "gaussian" => Ok(Self::Gaussian),
            "uniform" => Ok(Self::Uniform),
            other => Err(GanlocError::parameter("window", format!("must be 'gaussian' or 'uniform', got {other:?}"))),
        }
    }
}

/// SSIM options; the defaults are the paper's setting (Gaussian σ = 1.5, 11 × 11).
#[derive(Clone, Debug, PartialEq)]
pub struct SsimParams {
    /// Window shape.
    pub window: Window,
    /// Odd window side ≥ 3; `None`: 2·⌊3.5σ + 0.5⌋ + 1 (11 for σ = 1.5) for the Gaussian
    /// window, as scikit-image, and 7 for the uniform one.
    pub win_size: Option<usize>,
    /// Standard deviation of the Gaussian window.
    pub sigma: f64,
    /// Dynamic range L of the values, used in C1 and C2.
    pub data_range: f64,
    /// Rescale every map to [0, 1] by its own min and max first (a constant map becomes 0).
    pub normalize: bool,
    /// C1 = (k1 L)².
    pub k1: f64,
    /// C2 = (k2 L)².
    pub k2: f64,
}

impl Default for SsimParams {
    fn default() -> Self {
        Self {
            window: Window::Gaussian,
            win_size: None,
            sigma: 1.5,
            data_range: 1.0,
            normalize: true,
            k1: 0.01,
            k2: 0.03,
        }
    }
}

/// Smallest and largest accepted `k1`, `k2`: the constants `C = k²` (on values divided by
/// `data_range`) and their products stay normal `f32` numbers, so no SSIM denominator can
/// underflow to 0 or overflow.
pub const K_RANGE: (f64, f64) = (1e-8, 1e4);

/// Largest accepted `|value| / data_range` (after the optional normalisation). SSIM is computed
/// on the values divided by `data_range`; up to this bound every term of the `f32` kernel
/// (products of local means and variances up to ~1e33) stays finite.
pub const MAX_SCALED_VALUE: f64 = 1e8;

/// Validated, resolved SSIM constants.
#[derive(Clone, Debug)]
pub struct SsimKernel {
    w64: Vec<f64>,
    /// The `f32` coefficients of the kernel's passes in difference form (see
    /// [`diff_coefficients`]; entry 0 is unused), and the 1-D window they realise exactly, in
    /// `f64` (it sums to 1, and is `w64` within `f32` rounding).
    coef32: Vec<f32>,
    w_kernel: Vec<f64>,
    /// `w_kernel` rounded to `f32`: the weights of the plain (direct-sum) kernel.
    w_plain: Vec<f32>,
    win: usize,
    cov_norm: f64,
    /// `k1²` and `k2²`: the constants of the maps divided by `data_range`.
    c1: f64,
    c2: f64,
    data_range: f64,
    normalize: bool,
}

impl SsimKernel {
    /// The window side.
    pub fn win(&self) -> usize {
        self.win
    }

    /// The 1-D window weights (they sum to 1; the 2-D window is their outer product).
    pub fn weights(&self) -> &[f64] {
        &self.w64
    }
}

fn check_positive(arg: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(GanlocError::parameter(arg, format!("must be a finite number > 0, got {v}")))
    }
}

fn check_k(arg: &'static str, v: f64) -> Result<()> {
    check_positive(arg, v)?;
    let (lo, hi) = K_RANGE;
    if (lo..=hi).contains(&v) {
        Ok(())
    } else {
        Err(GanlocError::parameter(arg, format!("must lie in [{lo:e}, {hi:e}], got {v}")))
    }
}

impl SsimParams {
    /// Validates the options and resolves the window.
    ///
    /// # Errors
    /// [`GanlocError::Parameter`] for an even or too small `win_size`, a `sigma` or
    /// `data_range` that is not finite and positive, or a `k1` or `k2` outside [`K_RANGE`].
    pub fn kernel(&self) -> Result<SsimKernel> {
        check_positive("data_range", self.data_range)?;
        if self.normalize && 1.0 / self.data_range > MAX_SCALED_VALUE {
            return Err(GanlocError::parameter(
                "data_range",
                format!(
                    "is {}, but normalize=True maps values to [0, 1]: SSIM is computed on values / data_range, \
                     which must stay within {MAX_SCALED_VALUE:e}",
                    self.data_range
                ),
            ));
        }
        check_k("k1", self.k1)?;
        check_k("k2", self.k2)?;
        if self.window == Window::Gaussian {
            check_positive("sigma", self.sigma)?;
        }
        let win = match self.win_size {
            Some(n) => n,
            None => match self.window {
                // scikit-image: r = int(3.5 * sigma + 0.5), win = 2r + 1.
                Window::Gaussian => {
                    let r = (3.5 * self.sigma + 0.5).floor();
                    if r > 1e6 {
                        return Err(GanlocError::parameter(
                            "sigma",
                            format!("gives a window wider than any map ({})", self.sigma),
                        ));
                    }
                    if r < 1.0 {
                        return Err(GanlocError::parameter(
                            "sigma",
                            format!(
                                "must be at least 1/7 (0.1429) when win_size=None: the default window, \
                                 2 * int(3.5 * sigma + 0.5) + 1, would be 1 x 1; pass win_size >= 3 \
                                 for a smaller sigma, got {}",
                                self.sigma
                            ),
                        ));
                    }
                    2 * (r as usize) + 1
                }
                Window::Uniform => 7,
            },
        };
        if win < 3 || win % 2 == 0 {
            return Err(GanlocError::parameter("win_size", format!("must be odd and at least 3, got {win}")));
        }
        let w64: Vec<f64> = match self.window {
            Window::Gaussian => {
                let r = (win / 2) as f64;
                let raw: Vec<f64> = (0..win)
                    .map(|i| {
                        let x = i as f64 - r;
                        (-0.5 * x * x / (self.sigma * self.sigma)).exp()
                    })
                    .collect();
                let s: f64 = raw.iter().sum();
                raw.iter().map(|v| v / s).collect()
            }
            Window::Uniform => vec![1.0 / win as f64; win],
        };
        let np = (win * win) as f64;
        let cov_norm = match self.window {
            Window::Gaussian => 1.0,
            Window::Uniform => np / (np - 1.0),
        };
        let (coef32, w_kernel) = diff_coefficients(&w64);
        Ok(SsimKernel {
            coef32,
            w_plain: w_kernel.iter().map(|&v| v as f32).collect(),
            w_kernel,
            w64,
            win,
            cov_norm,
            c1: self.k1 * self.k1,
            c2: self.k2 * self.k2,
            data_range: self.data_range,
            normalize: self.normalize,
        })
    }
}

/// The kernel filters in *difference form*: with `R = win / 2` and `D(x) = p(x) − p(x − 1)`,
///
/// ```text
/// Σ_k w[k] p(c + k) = p(c + R) + Σ_{m=1}^{win−1} coef[m] D(c + m),
/// coef[m] = Σ_{k ≥ m} w[k] (m > R),   coef[m] = −Σ_{k < m} w[k] (m ≤ R)
/// ```
///
/// (for weights summing to 1). The terms summed are differences of neighbouring values, small
/// wherever the map is smooth, and the large centre value is added once, so the `f32` error of
/// a pass is about one rounding of the result instead of one per tap: on nearly constant
/// regions far from the map's mean (where the covariance is a small difference of large
/// products) this keeps the cross term accurate. Returns the `f32` coefficients (entry 0
/// unused) and the window they realise exactly, `w'[j] = [j = R] + coef[j] − coef[j + 1]`
/// (`coef[0] = coef[win] = 0`), which sums to exactly 1 and is `w` within `f32` rounding.
fn diff_coefficients(w: &[f64]) -> (Vec<f32>, Vec<f64>) {
    let win = w.len();
    let r = win / 2;
    let coef: Vec<f32> = (0..win)
        .map(|m| match m {
            0 => 0.0,
            m if m > r => w[m..].iter().sum::<f64>() as f32,
            m => -(w[..m].iter().sum::<f64>()) as f32,
        })
        .collect();
    let c = |j: usize| if j < win { f64::from(coef[j]) } else { 0.0 };
    let eff = (0..win).map(|j| f64::from(u8::from(j == r)) + c(j) - c(j + 1)).collect();
    (coef, eff)
}

/// Map sizes shared by every map of one computation.
#[derive(Clone, Copy, Debug)]
struct Geom {
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    fn new(h: usize, w: usize, win: usize) -> Self {
        Self { h, w, ho: h + 1 - win, wo: w + 1 - win }
    }
}

/// What one map contributes, independent of the other map of a pair.
struct MapStats {
    /// The (normalised) map minus its mean, row-major `h × w`.
    centered: Vec<f64>,
    /// The mean subtracted.
    mean: f64,
    /// Local means over the valid region, `ho × wo`.
    mu: Vec<f64>,
    /// Local variances `n (w * x² − μ²)` over the valid region.
    var: Vec<f64>,
}

/// What the `f32` kernel reads of one map: the centred map rounded to `f32`, and its local
/// sums under the kernel's own window (`SsimKernel::w_kernel`), in `f64`. The cross term
/// subtracts products of these sums, so the rounding of the weights and of the centred values
/// cancels instead of biasing every covariance by about `(W² − 1) μa μb` (with `f32` weights
/// of sum `W ≠ 1`, the cause of errors up to 2.8e-5 on real frames).
#[inline(always)]
fn kernel_view(s: &MapStats, g: Geom, k: &SsimKernel) -> (Vec<f32>, Vec<f64>) {
    let c32: Vec<f32> = s.centered.iter().map(|&v| v as f32).collect();
    let c64: Vec<f64> = c32.iter().map(|&v| f64::from(v)).collect();
    let sums = filter_valid(&c64, g, &k.w_kernel);
    (c32, sums)
}

/// Valid-region separable filter of a row-major `h × w` map. For each output the taps are
/// summed in order `k = 0..win`, in registers, eight outputs at a time (which the compiler
/// vectorises without changing that order).
#[inline(always)]
fn filter_valid(x: &[f64], g: Geom, w: &[f64]) -> Vec<f64> {
    const B: usize = 8;
    let mut hz = vec![0.0; g.h * g.wo];
    for (row, out) in x.chunks_exact(g.w).zip(hz.chunks_exact_mut(g.wo)) {
        let mut c = 0;
        for dst in out.as_chunks_mut::<B>().0 {
            let mut acc = [0.0f64; B];
            for (k, &wk) in w.iter().enumerate() {
                let src = &row[c + k..c + k + B];
                for j in 0..B {
                    acc[j] += wk * src[j];
                }
            }
            *dst = acc;
            c += B;
        }
        for (c, o) in out.iter_mut().enumerate().skip(c) {
            *o = w.iter().enumerate().fold(0.0, |a, (k, &wk)| a + wk * row[c + k]);
        }
    }
    let mut out = vec![0.0; g.ho * g.wo];
    for (o, dst) in out.chunks_exact_mut(g.wo).enumerate() {
        let mut c = 0;
        for d in dst.as_chunks_mut::<B>().0 {
            let mut acc = [0.0f64; B];
            for (k, &wk) in w.iter().enumerate() {
                let src = &hz[(o + k) * g.wo + c..(o + k) * g.wo + c + B];
                for j in 0..B {
                    acc[j] += wk * src[j];
                }
            }
            *d = acc;
            c += B;
        }
        for (c, d) in dst.iter_mut().enumerate().skip(c) {
            *d = w.iter().enumerate().fold(0.0, |a, (k, &wk)| a + wk * hz[(o + k) * g.wo + c]);
        }
    }
    out
}

/// The sum in eight interleaved partial sums (vectorises; any fixed order would do).
#[inline(always)]
fn sum8(x: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v;
        }
    }
    acc.iter().sum::<f64>() + rest.iter().sum::<f64>()
}

/// Minimum and maximum (exact in any order; eight lanes, so it vectorises).
#[inline(always)]
fn min_max(x: &[f64]) -> (f64, f64) {
    let (mut lo, mut hi) = ([f64::INFINITY; 8], [f64::NEG_INFINITY; 8]);
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for ((l, h), &v) in lo.iter_mut().zip(hi.iter_mut()).zip(c) {
            *l = l.min(v);
            *h = h.max(v);
        }
    }
    let lo = lo.iter().chain(rest).fold(f64::INFINITY, |a, &b| a.min(b));
    let hi = hi.iter().chain(rest).fold(f64::NEG_INFINITY, |a, &b| a.max(b));
    (lo, hi)
}

#[inline(always)]
fn map_stats<T: Copy + Into<f64>>(map: ArrayView2<'_, T>, g: Geom, k: &SsimKernel) -> MapStats {
    let mut x: Vec<f64> = map.iter().map(|&v| v.into()).collect();
    if k.normalize {
        let (lo, hi) = min_max(&x);
        if hi > lo {
            let span = hi - lo;
            x.iter_mut().for_each(|v| *v = (*v - lo) / span);
        } else {
            x.iter_mut().for_each(|v| *v = 0.0);
        }
    }
    // SSIM of (x, y) with range L equals SSIM of (x / L, y / L) with range 1, whose terms
    // stay in range for any scale of the values (see `MAX_SCALED_VALUE`).
    if k.data_range != 1.0 {
        x.iter_mut().for_each(|v| *v /= k.data_range);
    }
    let mean = sum8(&x) / x.len() as f64;
    let mu = filter_valid(&x, g, &k.w64);
    let sq: Vec<f64> = x.iter().map(|v| v * v).collect();
    let exx = filter_valid(&sq, g, &k.w64);
    let var = exx.iter().zip(&mu).map(|(e, m)| k.cov_norm * (e - m * m)).collect();
    x.iter_mut().for_each(|v| *v -= mean);
    MapStats { centered: x, mean, mu, var }
}

/// A query map, packed for the kernel: the centred map `a'` and per valid pixel
/// `[2 μa, 2 μa / W², Sa / W², μa², σa², 2 n / W² (0 on a flat window)]`, `Sa` the local sum
/// of `a'` under the kernel's window ([`kernel_view`]) and `W²` the sum of its 2-D weights.
struct PackedQuery {
    a: Vec<f32>,
    px: Vec<[f32; 5]>,
    /// [`cancellation_risk`] of the map (its flat windows left out: their cross term is
    /// exactly 0 in both kernels).
    risk: f64,
}

/// The SSIM error a pair may get from the plain kernel's `f32` sums, at most (half the 1e-5
/// contract; the rest of the computation stays far below the other half).
pub const PLAIN_ERROR_BUDGET: f64 = 5e-6;

/// The largest [`cancellation_risk`] product of a pair that the plain kernel may take.
///
/// At a pixel, the plain kernel's cross term is off by at most `γ Σ w |a'| |b'|` with
/// `γ = (2 win + 3) u` (one rounding per product, per tap of both passes and in the
/// subtraction; `u = 2⁻²⁴`), so SSIM by at most `2 n γ ra rb / (σa² + σb² + C2) ≤ n γ
/// √(ρa ρb)` (Cauchy–Schwarz, then `σa² + σb² + C2 ≥ 2 √((σa² + C2/2)(σb² + C2/2))`), whatever
/// the maps. Requiring that to stay within [`PLAIN_ERROR_BUDGET`] gives the bound (11.3 for the
/// 11 × 11 window, 24 for 7 × 7; in practice the roundings are random and the error is ~1e-7).
/// Random and textured maps have risks of 1–2; maps with nearly constant regions far from their
/// mean (a saturated sky, plateaus) reach 10³–10⁶ and take the difference-form kernel.
fn risk_max(k: &SsimKernel) -> f64 {
    let gamma = (2 * k.win + 3) as f64 * f64::from(f32::EPSILON) / 2.0;
    (PLAIN_ERROR_BUDGET / (k.cov_norm * gamma)).powi(2)
}

/// How much the cross term `w * a'b'` of a map can exceed the covariance it yields, relative
/// to the SSIM denominator: `max_p (S(p)² + σ²(p) / n) / (σ²(p) + C2 / 2)`, the local second
/// moment of the centred map over its local variance (plus C2 / 2), over the pixels not in
/// `skip`.
#[inline(always)]
fn cancellation_risk(sums: &[f64], var: &[f64], skip: Option<&[bool]>, k: &SsimKernel) -> f64 {
    let mut r = 0.0f64;
    for (p, (&sm, &v)) in sums.iter().zip(var).enumerate() {
        if skip.is_some_and(|f| f[p]) {
            continue;
        }
        let v = v.max(0.0);
        r = r.max((sm * sm + v / k.cov_norm) / (v + 0.5 * k.c2));
    }
    r
}

#[inline(always)]
fn pack_query<T: Copy + Into<f64>>(map: ArrayView2<'_, T>, g: Geom, k: &SsimKernel) -> PackedQuery {
    let s = map_stats(map, g, k);
    let (a, sum32) = kernel_view(&s, g, k);
    let two_cn = 2.0 * k.cov_norm;
    let flat = flat_windows(&a, g, k.win);
    let risk = cancellation_risk(&sum32, &s.var, Some(&flat), k);
    let px =
        s.mu.iter()
            .zip(&s.var)
            .zip(&sum32)
            .zip(&flat)
            .map(|(((&m, &v), &sa), &f)| {
                let cross = if f { 0.0 } else { two_cn };
                [(2.0 * m) as f32, -sa as f32, (m * m) as f32, v as f32, cross as f32]
            })
            .collect();
    PackedQuery { a, px, risk }
}

/// Whether each valid window of `x` (row-major `h × w`) holds a single value. There the
/// covariance with any map is exactly 0, and the kernel uses that instead of its `f32` cross
/// term, whose rounding would otherwise be the same at every pixel of a flat region (a
/// saturated sky, say) and bias the mean.
#[inline(always)]
fn flat_windows(x: &[f32], g: Geom, win: usize) -> Vec<bool> {
    // Separable running minimum and maximum (loops across columns, which vectorise).
    let mut lo = vec![f32::INFINITY; g.h * g.wo];
    let mut hi = vec![f32::NEG_INFINITY; g.h * g.wo];
    for ((row, l), h) in x.chunks_exact(g.w).zip(lo.chunks_exact_mut(g.wo)).zip(hi.chunks_exact_mut(g.wo)) {
        for k in 0..win {
            for ((l, h), &v) in l.iter_mut().zip(h.iter_mut()).zip(&row[k..k + g.wo]) {
                *l = l.min(v);
                *h = h.max(v);
            }
        }
    }
    let mut vlo = vec![f32::INFINITY; g.ho * g.wo];
    let mut vhi = vec![f32::NEG_INFINITY; g.ho * g.wo];
    for (o, (l, h)) in vlo.chunks_exact_mut(g.wo).zip(vhi.chunks_exact_mut(g.wo)).enumerate() {
        for k in 0..win {
            let r = (o + k) * g.wo..(o + k + 1) * g.wo;
            for (((l, h), &a), &b) in l.iter_mut().zip(h.iter_mut()).zip(&lo[r.clone()]).zip(&hi[r]) {
                *l = l.min(a);
                *h = h.max(b);
            }
        }
    }
    vlo.iter().zip(&vhi).map(|(l, h)| l == h).collect()
}

/// Up to [`LANES`] database maps, interleaved lane-wise: centred maps `b'` (`h·w` lanes), per
/// valid pixel `[Sb, μb² + C1, σb² + C2]` (`Sb` the kernel-weight local sum of `b'`), and the
/// means subtracted.
struct PackedGroup {
    b: Vec<Lane>,
    st: Vec<[Lane; 3]>,
    mean: Lane,
    /// The largest [`cancellation_risk`] of the group's maps.
    risk: f64,
}

#[inline(always)]
fn pack_group<T: Copy + Into<f64> + Sync>(maps: ArrayView3<'_, T>, g: Geom, k: &SsimKernel) -> PackedGroup {
    let n = maps.dim().0.min(LANES);
    // A plain loop (not an iterator adapter's closure), so that this code is inlined into the
    // `#[target_feature]` wrapper `pack_group_isa` and vectorised for its instruction set.
    let mut per = Vec::with_capacity(n);
    for m in maps.axis_iter(Axis(0)).take(LANES) {
        let s = map_stats(m, g, k);
        let (b, sums) = kernel_view(&s, g, k);
        per.push((s, b, sums));
    }
    // Interleaved pixel by pixel (contiguous writes). Padding lanes keep an all-zero map
    // (μ = σ = 0): finite, and discarded.
    let b = (0..g.h * g.w).map(|p| std::array::from_fn(|l| if l < n { per[l].1[p] } else { 0.0 })).collect();
    let (c1, c2) = (k.c1 as f32, k.c2 as f32);
    let st = (0..g.ho * g.wo)
        .map(|p| {
            let mut e = [[0.0f32; LANES], [c1; LANES], [c2; LANES]];
            for (l, (s, _, sums)) in per.iter().enumerate() {
                e[0][l] = sums[p] as f32;
                e[1][l] = (s.mu[p] * s.mu[p] + k.c1) as f32;
                e[2][l] = (s.var[p] + k.c2) as f32;
            }
            e
        })
        .collect();
    let mean = std::array::from_fn(|l| if l < n { per[l].0.mean as f32 } else { 0.0 });
    let mut risk = 0.0f64;
    for (s, _, sums) in &per {
        risk = risk.max(cancellation_risk(sums, &s.var, None, k));
    }
    PackedGroup { b, st, mean, risk }
}

/// [`pack_query`] for the dispatch: the per-map `f64` filters then vectorise for the
/// flavour's instruction set (the results are the same for every flavour: no operation is
/// reordered).
#[inline(always)]
fn pack_query_simd<V: Simd, T: Copy + Into<f64>>(
    _: V::Token,
    map: ArrayView2<'_, T>,
    g: Geom,
    k: &SsimKernel,
) -> PackedQuery {
    pack_query(map, g, k)
}

/// [`pack_group`] for the dispatch (as [`pack_query_simd`]).
#[inline(always)]
fn pack_group_simd<V: Simd, T: Copy + Into<f64> + Sync>(
    _: V::Token,
    maps: ArrayView3<'_, T>,
    g: Geom,
    k: &SsimKernel,
) -> PackedGroup {
    pack_group(maps, g, k)
}

simd_dispatch! {
    /// [`pack_query`] compiled for `isa`.
    fn pack_query_isa[T: Copy + Into<f64>](map: ArrayView2<'_, T>, g: Geom, k: &SsimKernel) -> PackedQuery
        => pack_query_simd[T];
}

simd_dispatch! {
    /// [`pack_group`] compiled for `isa`.
    fn pack_group_isa[T: Copy + Into<f64> + Sync](maps: ArrayView3<'_, T>, g: Geom, k: &SsimKernel) -> PackedGroup
        => pack_group_simd[T];
}

/// Per-call constants of the kernel.
struct KernelConsts<'a> {
    /// Difference-form coefficients of the passes (see [`diff_coefficients`]).
    coef: &'a [f32],
    /// Weights of the plain kernel's passes.
    w: &'a [f32],
    /// Pairs up to this risk product take the plain kernel ([`risk_max`]).
    risk_max: f64,
    c1: f32,
    c2: f32,
    inv_area: f64,
}

/// Output columns computed together: independent FMA chains hide the FMA latency.
const CB: usize = 8;

/// `Σ_{k ≥ SKIP} w[k] src[at(k) + c + j]` for the `N` outputs `j` starting at column `c`:
/// every filter pass of both kernels, in one loop (`at` is `|k| k` along a row, the ring
/// slots `|k| offs[k]` down a column).
#[inline(always)]
fn weighted<const N: usize, const SKIP: usize, V: Simd>(
    t: V::Token,
    w: &[f32],
    src: &[Lane],
    at: impl Fn(usize) -> usize,
    c: usize,
) -> [V; N] {
    let mut acc = [V::splat(t, 0.0); N];
    for (k, &wk) in w.iter().enumerate().skip(SKIP) {
        let wv = V::splat(t, wk);
        let off = at(k);
        let s = &src[off + c..off + c + N];
        for j in 0..N {
            acc[j] = wv.fma(V::load(t, &s[j]), acc[j]);
        }
    }
    acc
}

/// One filter pass in difference form for the `N` outputs `j` starting at column `c`:
/// `centre[c + j] + Σ_{m ≥ 1} coef[m] diff[at(m) + c + j]` (see [`diff_coefficients`] and
/// [`weighted`]); the small terms are summed first and the centre value added last.
#[inline(always)]
fn taps<const N: usize, V: Simd>(
    t: V::Token,
    coef: &[f32],
    diff: &[Lane],
    at: impl Fn(usize) -> usize,
    c: usize,
    centre: &[Lane],
) -> [V; N] {
    let mut acc = weighted::<N, 1, V>(t, coef, diff, at, c);
    let ctr = &centre[c..c + N];
    for j in 0..N {
        acc[j] = acc[j].add(V::load(t, &ctr[j]));
    }
    acc
}

/// The SSIM formula for one valid pixel of 16 pairs, given the cross term `v = w * (a'b')`
/// under the kernel's window `w` (which sums to 1).
///
/// With `Sa`, `Sb` the local means of `a'`, `b'` under the same window, the covariance is
/// `v − Sa Sb`: one FMA on values rounded once each (no `f32` weight or mean enters it), and
/// `2 n` (0 on a flat query window) scales only that difference. The luminance term uses
/// `μb = Sb + mean_b` (well conditioned).
#[inline(always)]
fn ssim_pixel<V: Simd>(
    t: V::Token,
    v: V,
    qpx: &[f32; 5],
    gst: &[Lane; 3],
    mean_b: V,
    kc: &KernelConsts<'_>,
    acc: V,
) -> V {
    let [qa2, neg_sa, qa_sq, qvar, two_cn] = *qpx;
    let sb = V::load(t, &gst[0]);
    let a1 = V::splat(t, qa2).fma(sb.add(mean_b), V::splat(t, kc.c1));
    let cov = V::splat(t, neg_sa).fma(sb, v);
    let a2 = V::splat(t, two_cn).fma(cov, V::splat(t, kc.c2));
    let den = V::splat(t, qa_sq).add(V::load(t, &gst[1])).mul(V::splat(t, qvar).add(V::load(t, &gst[2])));
    a1.mul(a2).div_add(den, acc)
}

/// Mean SSIM of one query against the maps of one group. `W` is the window side when known
/// at compile time (0: use `kc.coef.len()`), so the common windows get fully unrolled loops.
///
/// Per input row `r`: the products `p = a'·b'` and their differences along the row
/// (`prod`, `diff`), then the horizontal pass in difference form, stored in `hrow` (slot
/// `r % win`) and, as its difference from row `r − 1`, in `ring`, where row `r` sits at
/// slots `r % win` and `r % win + win`, so the `win` difference rows output row `o` needs
/// are contiguous; the vertical pass adds them to the centre row of `hrow`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn unit<const W: usize, V: Simd>(
    t: V::Token,
    q: &PackedQuery,
    grp: &PackedGroup,
    g: Geom,
    kc: &KernelConsts<'_>,
    ring: &mut [Lane],
    hring: &mut [Lane],
    offs: &mut [usize],
    prod: &mut [Lane],
    diff: &mut [Lane],
) -> Lane {
    let win = if W > 0 { W } else { kc.coef.len() };
    let coef = &kc.coef[..win];
    let half = win / 2;
    let (wd, wo) = (g.w, g.wo);
    let mean_b = V::load(t, &grp.mean);
    let mut total = [0.0f64; LANES];
    for r in 0..g.h {
        // Products of the query row with the group's rows, and their differences.
        let arow = &q.a[r * wd..(r + 1) * wd];
        let brow = &grp.b[r * wd..(r + 1) * wd];
        let mut prev = V::splat(t, arow[0]).mul(V::load(t, &brow[0]));
        prev.store(&mut prod[0]);
        for (((p, d), &a), b) in prod[1..wd].iter_mut().zip(&mut diff[1..wd]).zip(&arow[1..]).zip(&brow[1..]) {
            let cur = V::splat(t, a).mul(V::load(t, b));
            cur.store(p);
            cur.sub(prev).store(d);
            prev = cur;
        }
        // Horizontal pass into slot r % win of `hring`, its difference from row r − 1 into
        // the same slot of `ring`.
        let hn = half + 1;
        let (slot, prev) = (r % hn, (r + hn - 1) % hn);
        let (hcur, hprev) = if prev < slot {
            let (a, b) = hring.split_at_mut(slot * wo);
            (&mut b[..wo], &a[prev * wo..(prev + 1) * wo])
        } else {
            let (a, b) = hring.split_at_mut(prev * wo);
            (&mut a[slot * wo..(slot + 1) * wo], &b[..wo])
        };
        let dslot = r % (win - 1);
        let drow = &mut ring[dslot * wo..(dslot + 1) * wo];
        let centre = &prod[half..half + wo];
        let mut c = 0;
        for ((h, hp), d) in
            hcur.as_chunks_mut::<CB>().0.iter_mut().zip(hprev.as_chunks::<CB>().0).zip(drow.as_chunks_mut::<CB>().0)
        {
            let acc = taps::<CB, V>(t, coef, diff, |m| m, c, centre);
            for j in 0..CB {
                acc[j].store(&mut h[j]);
                acc[j].sub(V::load(t, &hp[j])).store(&mut d[j]);
            }
            c += CB;
        }
        while c < wo {
            let [a] = taps::<1, V>(t, coef, diff, |m| m, c, centre);
            a.store(&mut hcur[c]);
            a.sub(V::load(t, &hprev[c])).store(&mut drow[c]);
            c += 1;
        }
        if r + 1 < win {
            continue;
        }
        // Vertical pass for output row o, fused with the SSIM formula.
        let o = r + 1 - win;
        for (m, off) in offs.iter_mut().enumerate() {
            *off = ((o + m) % (win - 1)) * wo; // entry 0 (row o) is not read
        }
        let offs = &offs[..win];
        let rows = &ring[..(win - 1) * wo];
        let cs = (o + half) % hn;
        let centre = &hring[cs * wo..(cs + 1) * wo];
        let qpx = &q.px[o * wo..(o + 1) * wo];
        let gst = &grp.st[o * wo..(o + 1) * wo];
        let mut row_acc = [V::splat(t, 0.0); 2];
        let mut c = 0;
        for (qb, gb) in qpx.as_chunks::<CB>().0.iter().zip(gst.as_chunks::<CB>().0) {
            let v = taps::<CB, V>(t, coef, rows, |m| offs[m], c, centre);
            for (j, vj) in v.into_iter().enumerate() {
                row_acc[j % 2] = ssim_pixel(t, vj, &qb[j], &gb[j], mean_b, kc, row_acc[j % 2]);
            }
            c += CB;
        }
        while c < wo {
            let [v] = taps::<1, V>(t, coef, rows, |m| offs[m], c, centre);
            row_acc[0] = ssim_pixel(t, v, &qpx[c], &gst[c], mean_b, kc, row_acc[0]);
            c += 1;
        }
        let mut lanes = [0.0f32; LANES];
        row_acc[0].add(row_acc[1]).store(&mut lanes);
        for l in 0..LANES {
            total[l] += f64::from(lanes[l]);
        }
    }
    let mut out = [0.0f32; LANES];
    for l in 0..LANES {
        out[l] = (total[l] * kc.inv_area) as f32;
    }
    out
}

/// The scores of the queries `qs` against one group, one [`Lane`] per query; fewer when
/// `stop` was set (checked before every query).
#[inline(always)]
fn run_task<V: Simd, const W: usize>(
    t: V::Token,
    qs: &[PackedQuery],
    grp: &PackedGroup,
    g: Geom,
    kc: &KernelConsts<'_>,
    stop: &AtomicBool,
) -> Vec<Lane> {
    let win = kc.coef.len();
    let mut ring = vec![[0.0f32; LANES]; win * g.wo];
    let mut hring = vec![[0.0f32; LANES]; (win / 2 + 1) * g.wo];
    let mut offs = vec![0usize; win];
    let mut prod = vec![[0.0f32; LANES]; g.w];
    let mut diff = vec![[0.0f32; LANES]; g.w];
    let mut out = Vec::with_capacity(qs.len());
    for q in qs {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // Precision where it is needed: pairs that cannot lose more than the contract in the
        // direct sums take the plain kernel; the others the difference form (~20 % slower).
        out.push(if q.risk * grp.risk <= kc.risk_max {
            unit_plain::<W, V>(t, q, grp, g, kc, &mut ring, &mut offs, &mut prod)
        } else {
            unit::<W, V>(t, q, grp, g, kc, &mut ring, &mut hring, &mut offs, &mut prod, &mut diff)
        });
    }
    out
}

/// [`unit`] with plain direct sums (both passes `Σ_k w[k] x[k]`): for pairs whose
/// [`cancellation_risk`] product is at most [`risk_max`]. `ring` holds `win` rows of the
/// horizontal pass (row `r` at slot `r % win`).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn unit_plain<const W: usize, V: Simd>(
    t: V::Token,
    q: &PackedQuery,
    grp: &PackedGroup,
    g: Geom,
    kc: &KernelConsts<'_>,
    ring: &mut [Lane],
    offs: &mut [usize],
    prod: &mut [Lane],
) -> Lane {
    let win = if W > 0 { W } else { kc.w.len() };
    let w = &kc.w[..win];
    let (wd, wo) = (g.w, g.wo);
    let mean_b = V::load(t, &grp.mean);
    let mut total = [0.0f64; LANES];
    for r in 0..g.h {
        let arow = &q.a[r * wd..(r + 1) * wd];
        let brow = &grp.b[r * wd..(r + 1) * wd];
        for ((p, &a), b) in prod[..wd].iter_mut().zip(arow).zip(brow) {
            V::splat(t, a).mul(V::load(t, b)).store(p);
        }
        let slot = r % win;
        let hrow = &mut ring[slot * wo..(slot + 1) * wo];
        let mut c = 0;
        for h in hrow.as_chunks_mut::<CB>().0 {
            let acc = weighted::<CB, 0, V>(t, w, prod, |k| k, c);
            for j in 0..CB {
                acc[j].store(&mut h[j]);
            }
            c += CB;
        }
        while c < wo {
            let [a] = weighted::<1, 0, V>(t, w, prod, |k| k, c);
            a.store(&mut hrow[c]);
            c += 1;
        }
        if r + 1 < win {
            continue;
        }
        let o = r + 1 - win;
        for (k, off) in offs.iter_mut().enumerate() {
            *off = ((o + k) % win) * wo;
        }
        let offs = &offs[..win];
        let rows = &ring[..win * wo];
        let qpx = &q.px[o * wo..(o + 1) * wo];
        let gst = &grp.st[o * wo..(o + 1) * wo];
        let mut row_acc = [V::splat(t, 0.0); 2];
        let mut c = 0;
        for (qb, gb) in qpx.as_chunks::<CB>().0.iter().zip(gst.as_chunks::<CB>().0) {
            let v = weighted::<CB, 0, V>(t, w, rows, |k| offs[k], c);
            for (j, vj) in v.into_iter().enumerate() {
                row_acc[j % 2] = ssim_pixel(t, vj, &qb[j], &gb[j], mean_b, kc, row_acc[j % 2]);
            }
            c += CB;
        }
        while c < wo {
            let [v] = weighted::<1, 0, V>(t, w, rows, |k| offs[k], c);
            row_acc[0] = ssim_pixel(t, v, &qpx[c], &gst[c], mean_b, kc, row_acc[0]);
            c += 1;
        }
        let mut lanes = [0.0f32; LANES];
        row_acc[0].add(row_acc[1]).store(&mut lanes);
        for l in 0..LANES {
            total[l] += f64::from(lanes[l]);
        }
    }
    let mut out = [0.0f32; LANES];
    for l in 0..LANES {
        out[l] = (total[l] * kc.inv_area) as f32;
    }
    out
}

simd_dispatch! {
    /// [`run_task`] compiled for `isa`.
    fn dispatch[const W: usize](
        qs: &[PackedQuery],
        grp: &PackedGroup,
        g: Geom,
        kc: &KernelConsts<'_>,
        stop: &AtomicBool,
    ) -> Vec<Lane> => run_task[W];
}

/// The scores of the queries `qs` against one group, one [`Lane`] per query; fewer when
/// `stop` was set (checked before every query).
fn run_units(
    isa: Isa,
    qs: &[PackedQuery],
    grp: &PackedGroup,
    g: Geom,
    kc: &KernelConsts<'_>,
    stop: &AtomicBool,
) -> Vec<Lane> {
    match kc.coef.len() {
        7 => dispatch::<7>(isa, qs, grp, g, kc, stop),
        11 => dispatch::<11>(isa, qs, grp, g, kc, stop),
        _ => dispatch::<0>(isa, qs, grp, g, kc, stop),
    }
}

/// Checks that every value of `x` is finite and, without normalisation, that the values
/// divided by `data_range` stay within [`MAX_SCALED_VALUE`].
fn check_values<T: Copy + Into<f64> + Sync>(x: ArrayView3<'_, T>, arg: &'static str, k: &SsimKernel) -> Result<()> {
    let per_map: Vec<std::result::Result<f64, (usize, usize, usize, f64)>> = x
        .axis_iter(Axis(0))
        .into_par_iter()
        .enumerate()
        .map(|(n, m)| {
            // Fast pass without branches (vectorises); the slow one only locates a bad value.
            let (mut max_abs, mut bad) = (0.0f64, false);
            for row in m.rows() {
                for &v in row {
                    let v: f64 = v.into();
                    bad |= !v.is_finite();
                    max_abs = max_abs.max(v.abs());
                }
            }
            if bad {
                if let Some(((r, c), &v)) = m.indexed_iter().find(|(_, &v)| !v.into().is_finite()) {
                    return Err((n, r, c, v.into()));
                }
            }
            Ok(max_abs)
        })
        .collect();
    let mut max_abs = 0.0f64;
    for m in per_map {
        match m {
            Ok(v) => max_abs = max_abs.max(v),
            Err((n, r, c, v)) => {
                return Err(GanlocError::non_finite(
                    arg,
                    format!("contains non-finite values (first: {v} at [{n}, {r}, {c}])"),
                ))
            }
        }
    }
    if !k.normalize && max_abs / k.data_range > MAX_SCALED_VALUE {
        return Err(GanlocError::parameter(
            "data_range",
            format!(
                "is {}, but {arg} holds values up to {max_abs:e}: SSIM is computed on values / data_range, which \
                 must stay within {MAX_SCALED_VALUE:e} (pass the range the values span, or normalize=True)",
                k.data_range
            ),
        ));
    }
    Ok(())
}

/// Validates the shapes of a score-matrix call and returns the resolved kernel and map size.
/// `names` are the arguments as the caller knows them (`("q", "db")` or `("a", "b")`).
fn check_inputs<TQ, TD>(
    q: &ArrayView3<'_, TQ>,
    db: &ArrayView3<'_, TD>,
    params: &SsimParams,
    names: (&'static str, &'static str),
) -> Result<(SsimKernel, Geom)> {
    let (nq, nd) = names;
    let k = params.kernel()?;
    let (_, h, w) = q.dim();
    let (_, hd, wdb) = db.dim();
    if (h, w) != (hd, wdb) {
        return Err(GanlocError::shape(
            nd,
            format!("maps must have the same (H, W) as {nq}: {nq} has ({h}, {w}), {nd} has ({hd}, {wdb})"),
        ));
    }
    if h < k.win || w < k.win {
        return Err(GanlocError::shape(nq, format!("maps of ({h}, {w}) are smaller than the {0} x {0} window", k.win)));
    }
    let g = Geom::new(h, w, k.win);
    Ok((k, g))
}

/// Maps of `h × w` that fit into [`BLOCK_BUDGET_BYTES`], rounded to whole lane groups.
fn block_len(g: Geom) -> usize {
    let per_map = 4 * (g.h * g.w + 4 * g.ho * g.wo);
    ((BLOCK_BUDGET_BYTES / per_map.max(1)) / LANES).max(1) * LANES
}

/// Queries handed to one task together.
const QUERY_CHUNK: usize = 8;

/// Fills `out[i, j]` with the mean SSIM of `q[i]` and `db[j]`.
///
/// `q`: (Q, H, W), `db`: (D, H, W), `out`: (Q, D), any strides. The inputs are packed block
/// by block, so besides the inputs and `out` the call needs at most about
/// 2 × [`BLOCK_BUDGET_BYTES`] (plus 50 kB per thread), whatever Q and D.
/// `keep_going` is called on the calling thread every 20 ms while the workers compute (and
/// once after each stage); when it returns `false` the workers stop before their next map or
/// query, and the call returns [`GanlocError::Interrupted`]. `out` then holds the scores of
/// the (query block × database block) tiles finished before, and its old values elsewhere
/// (a call whose inputs fit one block of [`BLOCK_BUDGET_BYTES`] writes nothing).
///
/// # Errors
/// [`GanlocError::Shape`] for mismatched or too small maps or a wrong `out` shape,
/// [`GanlocError::Parameter`] for invalid options or a `threads` that [`crate::parallel::Threads::new`] rejects,
/// [`GanlocError::NonFinite`] for NaN/Inf inputs (checked before anything is written).
pub fn score_matrix_into<TQ, TD>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    params: &SsimParams,
    threads: Option<usize>,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<()>
where
    TQ: Copy + Into<f64> + Send + Sync,
    TD: Copy + Into<f64> + Send + Sync,
{
    score_matrix_into_isa(q, db, params, threads, out, keep_going, Isa::detect())
}

/// [`score_matrix_into`] with an explicit kernel choice (tests and benchmarks).
///
/// # Errors
/// As [`score_matrix_into`], and [`GanlocError::Parameter`] when `isa` is not supported here.
pub fn score_matrix_into_isa<TQ, TD>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    params: &SsimParams,
    threads: Option<usize>,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
    isa: Isa,
) -> Result<()>
where
    TQ: Copy + Into<f64> + Send + Sync,
    TD: Copy + Into<f64> + Send + Sync,
{
    if !isa.supported() {
        return Err(GanlocError::parameter("isa", format!("{} is not supported by this CPU", isa.name())));
    }
    let (k, g) = check_inputs(&q, &db, params, ("q", "db"))?;
    let (nq, nd) = (q.dim().0, db.dim().0);
    if out.dim() != (nq, nd) {
        return Err(GanlocError::shape("out", format!("must have shape ({nq}, {nd}), got {:?}", out.dim())));
    }
    let pool = Threads::new(threads)?;
    pool.install(|| {
        check_values(q, "q", &k)?;
        check_values(db, "db", &k)
    })?;
    if nq == 0 || nd == 0 {
        return Ok(());
    }
    // The database runs along the SIMD lanes: with few database maps and many queries,
    // swap the roles (SSIM is symmetric) instead of leaving most lanes empty.
    if nd < LANES && nq > nd {
        compute(db, q, &k, g, out.reversed_axes(), keep_going, isa, &pool, risk_max(&k))
    } else {
        compute(q, db, &k, g, out, keep_going, isa, &pool, risk_max(&k))
    }
}

#[allow(clippy::too_many_arguments)]
fn compute<TQ, TD>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    k: &SsimKernel,
    g: Geom,
    mut out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
    isa: Isa,
    pool: &Threads,
    risk_max: f64,
) -> Result<()>
where
    TQ: Copy + Into<f64> + Send + Sync,
    TD: Copy + Into<f64> + Send + Sync,
{
    let (nq, nd) = (q.dim().0, db.dim().0);
    let block = block_len(g);
    let kc = KernelConsts {
        coef: &k.coef32,
        w: &k.w_plain,
        risk_max,
        c1: k.c1 as f32,
        c2: k.c2 as f32,
        inv_area: 1.0 / (g.ho * g.wo) as f64,
    };
    // Every stage runs polled (`Threads::install_polled`): the calling thread checks
    // `keep_going` every 20 ms while the workers check `stop` per map and per query, so an
    // interrupt takes effect within milliseconds, not at the end of a block.
    let pack_queries = |start: usize, stop: &AtomicBool| -> Option<Vec<PackedQuery>> {
        let end = (start + block).min(nq);
        (start..end)
            .into_par_iter()
            .map(|i| (!stop.load(Ordering::Relaxed)).then(|| pack_query_isa(isa, q.index_axis(Axis(0), i), g, k)))
            .collect()
    };
    let interrupted = || GanlocError::Interrupted;
    // With a single query block, pack it once for every database block.
    let single = if nq <= block {
        Some(pool.install_polled(keep_going, |stop| pack_queries(0, stop))?.ok_or_else(interrupted)?)
    } else {
        None
    };
    for d0 in (0..nd).step_by(block) {
        let d1 = (d0 + block).min(nd);
        let starts: Vec<usize> = (d0..d1).step_by(LANES).collect();
        let groups: Vec<PackedGroup> = pool
            .install_polled(keep_going, |stop| {
                starts
                    .into_par_iter()
                    .map(|s| {
                        (!stop.load(Ordering::Relaxed))
                            .then(|| pack_group_isa(isa, db.slice(ndarray::s![s..(s + LANES).min(d1), .., ..]), g, k))
                    })
                    .collect::<Option<Vec<_>>>()
            })?
            .ok_or_else(interrupted)?;
        for q0 in (0..nq).step_by(block) {
            let owned;
            let qs: &[PackedQuery] = match &single {
                Some(v) => v,
                None => {
                    owned = pool.install_polled(keep_going, |stop| pack_queries(q0, stop))?.ok_or_else(interrupted)?;
                    &owned
                }
            };
            let n_chunks = qs.len().div_ceil(QUERY_CHUNK);
            // Stopped tasks return fewer rows; the whole block is then discarded.
            let results: Vec<Vec<Lane>> = pool.install_polled(keep_going, |stop| {
                (0..groups.len() * n_chunks)
                    .into_par_iter()
                    .map(|t| {
                        let (gi, ci) = (t / n_chunks, t % n_chunks);
                        let chunk = &qs[ci * QUERY_CHUNK..((ci + 1) * QUERY_CHUNK).min(qs.len())];
                        run_units(isa, chunk, &groups[gi], g, &kc, stop)
                    })
                    .collect()
            })?;
            for (t, lanes) in results.iter().enumerate() {
                let (gi, ci) = (t / n_chunks, t % n_chunks);
                let j0 = d0 + gi * LANES;
                let nl = (d1 - j0).min(LANES);
                for (qi, lane) in lanes.iter().enumerate() {
                    let i = q0 + ci * QUERY_CHUNK + qi;
                    for (l, &v) in lane[..nl].iter().enumerate() {
                        out[[i, j0 + l]] = v;
                    }
                }
            }
        }
    }
    Ok(())
}

/// Mean SSIM of every query map against every database map, as a new (Q, D) array.
///
/// # Errors
/// As [`score_matrix_into`].
pub fn score_matrix<TQ, TD>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    params: &SsimParams,
    threads: Option<usize>,
) -> Result<ndarray::Array2<f32>>
where
    TQ: Copy + Into<f64> + Send + Sync,
    TD: Copy + Into<f64> + Send + Sync,
{
    let mut out = ndarray::Array2::<f32>::zeros((q.dim().0, db.dim().0));
    score_matrix_into(q, db, params, threads, out.view_mut(), &mut || true)?;
    Ok(out)
}

/// Mean SSIM of one pair of maps, computed entirely in `f64` (a reference path: it does not
/// use the packed kernel).
///
/// # Errors
/// As [`score_matrix_into`].
pub fn ssim_f64<TA, TB>(a: ArrayView2<'_, TA>, b: ArrayView2<'_, TB>, params: &SsimParams) -> Result<f64>
where
    TA: Copy + Into<f64> + Send + Sync,
    TB: Copy + Into<f64> + Send + Sync,
{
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
        let vxy = k.cov_norm * (e - (ma - sa.mean) * (mb - sb.mean));
        total += ((2.0 * ma * mb + k.c1) * (2.0 * vxy + k.c2))
            / ((ma * ma + mb * mb + k.c1) * (sa.var[p] + sb.var[p] + k.c2));
    }
    Ok(total / (g.ho * g.wo) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array2, Array3};

    /// A small deterministic generator (xorshift), so tests need no extra crates.
    fn rand_maps(n: usize, h: usize, w: usize, seed: u64) -> Array3<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Array3::from_shape_fn((n, h, w), |_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
    }

    /// Textbook SSIM straight from the definition: full 2-D window sums, no centring, f64.
    fn naive(a: &Array2<f64>, b: &Array2<f64>, p: &SsimParams) -> f64 {
        let k = p.kernel().expect("valid params");
        let norm = |x: &Array2<f64>| {
            let lo = x.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            if p.normalize {
                if hi > lo {
                    x.mapv(|v| (v - lo) / (hi - lo))
                } else {
                    x.mapv(|_| 0.0)
                }
            } else {
                x.clone()
            }
        };
        let (a, b) = (norm(a), norm(b));
        let (h, w) = a.dim();
        let win = k.win;
        let mut total = 0.0;
        for r in 0..=h - win {
            for c in 0..=w - win {
                let (mut ma, mut mb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for i in 0..win {
                    for j in 0..win {
                        let wt = k.w64[i] * k.w64[j];
                        let (x, y) = (a[[r + i, c + j]], b[[r + i, c + j]]);
                        ma += wt * x;
                        mb += wt * y;
                        saa += wt * x * x;
                        sbb += wt * y * y;
                        sab += wt * x * y;
                    }
                }
                let n = k.cov_norm;
                let (va, vb, vab) = (n * (saa - ma * ma), n * (sbb - mb * mb), n * (sab - ma * mb));
                let (c1, c2) = ((p.k1 * p.data_range).powi(2), (p.k2 * p.data_range).powi(2));
                total += ((2.0 * ma * mb + c1) * (2.0 * vab + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2));
            }
        }
        total / ((h - win + 1) * (w - win + 1)) as f64
    }

    #[test]
    fn kernel_defaults_match_scikit_image() {
        let k = SsimParams::default().kernel().expect("valid");
        assert_eq!(k.win(), 11);
        let s: f64 = k.weights().iter().sum();
        assert!((s - 1.0).abs() < 1e-12);
        let u = SsimParams { window: Window::Uniform, ..Default::default() }.kernel().expect("valid");
        assert_eq!(u.win(), 7);
        assert!((u.cov_norm - 49.0 / 48.0).abs() < 1e-15);
    }

    #[test]
    fn matrix_matches_naive_definition_for_every_isa_and_window() {
        let q = rand_maps(5, 23, 19, 1);
        let db = rand_maps(21, 23, 19, 2);
        for window in [Window::Gaussian, Window::Uniform] {
            for (normalize, data_range) in [(true, 1.0), (false, 1.0), (true, 2.5), (false, 0.7)] {
                let p = SsimParams { window, normalize, data_range, ..Default::default() };
                for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
                    if !isa.supported() {
                        continue;
                    }
                    let mut out = Array2::<f32>::zeros((5, 21));
                    score_matrix_into_isa(q.view(), db.view(), &p, Some(2), out.view_mut(), &mut || true, isa)
                        .expect("valid input");
                    for i in 0..5 {
                        for j in 0..21 {
                            let a = q.index_axis(Axis(0), i).mapv(f64::from);
                            let b = db.index_axis(Axis(0), j).mapv(f64::from);
                            let want = naive(&a, &b, &p);
                            let got = f64::from(out[[i, j]]);
                            assert!((got - want).abs() < 2e-6, "{window:?} {isa:?} [{i},{j}]: {got} vs {want}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn any_scale_with_a_matching_data_range_gives_the_same_finite_scores() {
        let q = rand_maps(3, 20, 20, 21);
        let db = rand_maps(17, 20, 20, 22);
        let p1 = SsimParams { normalize: false, ..Default::default() };
        let want = score_matrix(q.view(), db.view(), &p1, None).expect("valid");
        for e in (-30..=30).step_by(5) {
            let s = 10f64.powi(e);
            let (qs, ds) = (q.mapv(|v| f64::from(v) * s), db.mapv(|v| f64::from(v) * s));
            let p = SsimParams { data_range: s, ..p1.clone() };
            for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
                if !isa.supported() {
                    continue;
                }
                let mut out = Array2::<f32>::zeros((3, 17));
                score_matrix_into_isa(qs.view(), ds.view(), &p, None, out.view_mut(), &mut || true, isa)
                    .expect("valid input");
                for (g, w) in out.iter().zip(want.iter()) {
                    assert!(g.is_finite() && (g - w).abs() < 1e-6, "scale {s:e} {isa:?}: {g} vs {w}");
                }
            }
            let r = ssim_f64(qs.index_axis(Axis(0), 0), ds.index_axis(Axis(0), 0), &p).expect("valid");
            assert!((r - f64::from(want[[0, 0]])).abs() < 1e-6, "scale {s:e}: {r}");
        }
    }

    #[test]
    fn values_far_outside_data_range_are_a_parameter_error() {
        let q = rand_maps(2, 16, 16, 23).mapv(|v| v * 1e9);
        let p = SsimParams { normalize: false, ..Default::default() };
        let e = score_matrix(q.view(), q.view(), &p, None).expect_err("out of range");
        assert!(matches!(e, GanlocError::Parameter { arg: "data_range", .. }), "{e}");
        let ok = SsimParams { data_range: 1e9, ..p.clone() };
        assert!(score_matrix(q.view(), q.view(), &ok, None).is_ok());
        let tiny = SsimParams { data_range: 1e-9, ..Default::default() };
        assert!(matches!(tiny.kernel(), Err(GanlocError::Parameter { arg: "data_range", .. })));
        for (k1, k2) in [(1e-9, 0.03), (0.01, 1e5)] {
            let bad = SsimParams { k1, k2, ..Default::default() };
            assert!(matches!(bad.kernel(), Err(GanlocError::Parameter { .. })), "{k1} {k2}");
        }
        // The extreme accepted constants still give finite scores, also on constant maps.
        let z = Array3::<f32>::zeros((1, 16, 16));
        for (k1, k2) in [(K_RANGE.0, K_RANGE.0), (K_RANGE.1, K_RANGE.1)] {
            let p = SsimParams { k1, k2, ..Default::default() };
            let s = score_matrix(z.view(), z.view(), &p, None).expect("valid");
            assert!((s[[0, 0]] - 1.0).abs() < 1e-6, "{k1} {k2}: {}", s[[0, 0]]);
            let s = score_matrix(q.view(), z.view(), &p, None).expect("valid");
            assert!(s.iter().all(|v| v.is_finite()));
        }
    }

    /// The score matrix with every pair forced through one kernel: `risk_max` −1 (the
    /// difference form) or +∞ (the plain sums).
    fn forced(q: &Array3<f64>, db: &Array3<f64>, p: &SsimParams, isa: Isa, risk_max: f64) -> Array2<f32> {
        let (k, g) = check_inputs(&q.view(), &db.view(), p, ("q", "db")).expect("valid");
        let mut out = Array2::<f32>::zeros((q.dim().0, db.dim().0));
        let pool = Threads::new(Some(2)).expect("valid");
        compute(q.view(), db.view(), &k, g, out.view_mut(), &mut || true, isa, &pool, risk_max).expect("valid");
        out
    }

    /// Maps of random rectangular plateaus at `levels`, plus uniform noise of `noise`.
    fn plateaus(n: usize, levels: &[f64], noise: f64, seed: u64) -> Array3<f64> {
        let r = rand_maps(n, 24, 24, seed);
        let pick = rand_maps(n, 4, 4, seed + 100);
        Array3::from_shape_fn((n, 24, 24), |(i, y, x)| {
            let l = (pick[[i, y / 7, x / 9]] * levels.len() as f32) as usize % levels.len();
            levels[l] + noise * f64::from(r[[i, y, x]])
        })
    }

    #[test]
    fn both_kernels_are_exact_and_the_risky_pairs_take_the_difference_form() {
        let rq = rand_maps(3, 24, 24, 31).mapv(f64::from);
        let rd = rand_maps(18, 24, 24, 32).mapv(f64::from);
        let pq = plateaus(3, &[0.0, 1.0, 0.37], 1e-6, 33);
        let pd = plateaus(18, &[0.0, 1.0, 0.37], 1e-6, 34);
        for window in [Window::Gaussian, Window::Uniform] {
            let p = SsimParams { window, ..Default::default() };
            let k = p.kernel().expect("valid");
            let g = Geom::new(24, 24, k.win);
            // Random maps are low-risk (the plain kernel), plateau maps far above the bound.
            let risk = |m: &Array3<f64>| {
                (0..m.dim().0)
                    .map(|i| {
                        let s = map_stats(m.index_axis(Axis(0), i), g, &k);
                        let (_, sums) = kernel_view(&s, g, &k);
                        cancellation_risk(&sums, &s.var, None, &k)
                    })
                    .fold(0.0, f64::max)
            };
            assert!(risk(&rq) * risk(&rd) <= risk_max(&k), "{} {}", risk(&rq), risk(&rd));
            assert!(risk(&pq) * risk(&pd) > 100.0 * risk_max(&k));
            for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
                if !isa.supported() {
                    continue;
                }
                for (q, db, tol) in [(&rq, &rd, 2e-6), (&pq, &pd, 1e-5)] {
                    let auto = forced(q, db, &p, isa, risk_max(&k));
                    let diff = forced(q, db, &p, isa, -1.0);
                    let plain = forced(q, db, &p, isa, f64::INFINITY);
                    for i in 0..q.dim().0 {
                        for j in 0..db.dim().0 {
                            let want =
                                naive(&q.index_axis(Axis(0), i).to_owned(), &db.index_axis(Axis(0), j).to_owned(), &p);
                            let (a, d) = (f64::from(auto[[i, j]]), f64::from(diff[[i, j]]));
                            assert!((a - want).abs() < tol, "{window:?} {isa:?} auto [{i},{j}] {a} vs {want}");
                            assert!((d - want).abs() < tol, "{window:?} {isa:?} diff [{i},{j}] {d} vs {want}");
                        }
                    }
                    if tol < 1e-5 {
                        // Low-risk pairs: the automatic choice is the plain kernel.
                        assert_eq!(auto, plain, "{window:?} {isa:?}");
                    } else {
                        assert_eq!(auto, diff, "{window:?} {isa:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn odd_window_sizes_use_the_generic_kernel() {
        let q = rand_maps(2, 15, 17, 3);
        let db = rand_maps(3, 15, 17, 4);
        let p = SsimParams { window: Window::Uniform, win_size: Some(5), ..Default::default() };
        let s = score_matrix(q.view(), db.view(), &p, None).expect("valid");
        for i in 0..2 {
            for j in 0..3 {
                let want =
                    naive(&q.index_axis(Axis(0), i).mapv(f64::from), &db.index_axis(Axis(0), j).mapv(f64::from), &p);
                assert!((f64::from(s[[i, j]]) - want).abs() < 2e-6);
            }
        }
    }

    #[test]
    fn identical_maps_score_one_and_swap_path_agrees() {
        let m = rand_maps(3, 20, 20, 5);
        let p = SsimParams::default();
        let s = score_matrix(m.view(), m.view(), &p, None).expect("valid");
        for i in 0..3 {
            assert!((s[[i, i]] - 1.0).abs() < 1e-6);
        }
        // Many queries, few database maps: the roles are swapped internally.
        let q = rand_maps(40, 20, 20, 6);
        let a = score_matrix(q.view(), m.view(), &p, None).expect("valid");
        let b = score_matrix(m.view(), q.view(), &p, None).expect("valid");
        for i in 0..40 {
            for j in 0..3 {
                assert!((a[[i, j]] - b[[j, i]]).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn thread_count_does_not_change_bits() {
        let q = rand_maps(9, 16, 16, 7);
        let db = rand_maps(40, 16, 16, 8);
        let p = SsimParams::default();
        let one = score_matrix(q.view(), db.view(), &p, Some(1)).expect("valid");
        let two = score_matrix(q.view(), db.view(), &p, Some(2)).expect("valid");
        let five = score_matrix(q.view(), db.view(), &p, Some(5)).expect("valid");
        assert_eq!(one, two);
        assert_eq!(one, five);
    }

    #[test]
    fn f64_reference_path_agrees() {
        let q = rand_maps(1, 30, 25, 9);
        let db = rand_maps(1, 30, 25, 10);
        let p = SsimParams::default();
        let s = score_matrix(q.view(), db.view(), &p, None).expect("valid");
        let r = ssim_f64(q.index_axis(Axis(0), 0), db.index_axis(Axis(0), 0), &p).expect("valid");
        assert!((f64::from(s[[0, 0]]) - r).abs() < 1e-6);
    }

    #[test]
    fn constant_maps_normalise_to_zero() {
        let c = Array3::<f32>::from_elem((1, 12, 12), 3.0);
        let z = Array3::<f32>::zeros((1, 12, 12));
        let s = score_matrix(c.view(), z.view(), &SsimParams::default(), None).expect("valid");
        assert!((s[[0, 0]] - 1.0).abs() < 1e-6);
    }

    #[test]
    fn bad_inputs_are_errors_not_panics() {
        let a = rand_maps(2, 16, 16, 11);
        let p = SsimParams::default();
        let small = rand_maps(2, 8, 8, 12);
        assert!(matches!(score_matrix(small.view(), small.view(), &p, None), Err(GanlocError::Shape { .. })));
        let other = rand_maps(2, 16, 17, 13);
        assert!(matches!(score_matrix(a.view(), other.view(), &p, None), Err(GanlocError::Shape { arg: "db", .. })));
        let mut nan = a.clone();
        nan[[1, 3, 4]] = f32::NAN;
        let e = score_matrix(a.view(), nan.view(), &p, None).expect_err("NaN");
        assert!(matches!(e, GanlocError::NonFinite { arg: "db", .. }), "{e}");
        assert!(e.to_string().contains("[1, 3, 4]"));
        for bad in [
            SsimParams { win_size: Some(4), ..p.clone() },
            SsimParams { win_size: Some(1), ..p.clone() },
            SsimParams { data_range: 0.0, ..p.clone() },
            SsimParams { data_range: f64::NAN, ..p.clone() },
            SsimParams { sigma: -1.0, ..p.clone() },
            SsimParams { k1: 0.0, ..p.clone() },
        ] {
            assert!(matches!(score_matrix(a.view(), a.view(), &bad, None), Err(GanlocError::Parameter { .. })));
        }
        assert!(matches!(
            score_matrix(a.view(), a.view(), &p, Some(0)),
            Err(GanlocError::Parameter { arg: "threads", .. })
        ));
        let mut out = Array2::<f32>::zeros((3, 2));
        let e = score_matrix_into(a.view(), a.view(), &p, None, out.view_mut(), &mut || true).expect_err("shape");
        assert!(matches!(e, GanlocError::Shape { arg: "out", .. }));
        // The single-pair path names its own arguments.
        let e = ssim_f64(small.index_axis(Axis(0), 0), small.index_axis(Axis(0), 1), &p).expect_err("small");
        assert!(matches!(e, GanlocError::Shape { arg: "a", .. }), "{e}");
        let e = ssim_f64(a.index_axis(Axis(0), 0), other.index_axis(Axis(0), 0), &p).expect_err("shape");
        assert!(matches!(e, GanlocError::Shape { arg: "b", .. }) && e.to_string().contains("as a:"), "{e}");
        // A sigma too small for the default window is blamed on sigma, not win_size.
        let e = SsimParams { sigma: 0.1, ..p.clone() }.kernel().expect_err("sigma");
        assert!(matches!(e, GanlocError::Parameter { arg: "sigma", .. }), "{e}");
        assert!(SsimParams { sigma: 1.0 / 7.0 + 1e-12, ..p.clone() }.kernel().is_ok());
        assert!(SsimParams { sigma: 0.1, win_size: Some(3), ..p.clone() }.kernel().is_ok());
    }

    #[test]
    fn empty_inputs_give_empty_matrices() {
        let a = rand_maps(0, 16, 16, 14);
        let b = rand_maps(3, 16, 16, 15);
        let s = score_matrix(a.view(), b.view(), &SsimParams::default(), None).expect("valid");
        assert_eq!(s.dim(), (0, 3));
        let s = score_matrix(b.view(), a.view(), &SsimParams::default(), None).expect("valid");
        assert_eq!(s.dim(), (3, 0));
    }

    #[test]
    fn interruption_stops_inside_a_block_and_writes_nothing() {
        let a = rand_maps(2, 16, 16, 16);
        let mut out = Array2::<f32>::zeros((2, 2));
        let e = score_matrix_into(a.view(), a.view(), &SsimParams::default(), None, out.view_mut(), &mut || false);
        assert_eq!(e, Err(GanlocError::Interrupted));
        // One block of 3,000 x 3,000 maps of 32 x 32 (seconds of work even in release): the
        // first poll, 20 ms in, stops it.
        let q = rand_maps(3000, 32, 32, 17);
        let mut out = Array2::<f32>::from_elem((3000, 3000), -7.0);
        let caller = std::thread::current().id();
        let mut polls = 0;
        let start = std::time::Instant::now();
        let e = score_matrix_into(q.view(), q.view(), &SsimParams::default(), Some(2), out.view_mut(), &mut || {
            assert_eq!(std::thread::current().id(), caller);
            polls += 1;
            polls < 2
        });
        let took = start.elapsed();
        assert_eq!(e, Err(GanlocError::Interrupted));
        assert!(took < std::time::Duration::from_secs(2), "{took:?}");
        assert!(out.iter().all(|&v| v == -7.0));
    }

    #[test]
    fn strided_inputs_and_outputs() {
        let big = rand_maps(6, 20, 40, 17);
        let q = big.slice(ndarray::s![..;2, .., ..;2]);
        let dense = q.to_owned();
        let p = SsimParams::default();
        let want = score_matrix(dense.view(), dense.view(), &p, None).expect("valid");
        let mut store = Array2::<f32>::zeros((3, 6));
        let view = store.slice_mut(ndarray::s![.., ..;2]);
        score_matrix_into(q, q, &p, None, view, &mut || true).expect("valid");
        assert_eq!(store.slice(ndarray::s![.., ..;2]), want);
    }
}
