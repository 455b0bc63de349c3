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
//! This file: options, validation and the score-matrix driver; `ssim/pack.rs`: per-map
//! statistics, packing and cancellation risk; `ssim/kernel.rs`: the pair kernels (plain and
//! difference form) and their SIMD dispatch; `ssim/tests.rs`.

use std::sync::atomic::{AtomicBool, Ordering};

use ndarray::{ArrayView2, ArrayView3, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{GanlocError, Result};
use crate::parallel::Threads;

pub use crate::simd::Isa;
use crate::simd::Lane;
/// Number of database maps scored together, one per SIMD lane.
pub use crate::simd::LANES;

mod kernel;
mod pack;
pub mod prepared;
#[cfg(test)]
mod tests;

pub use pack::PLAIN_ERROR_BUDGET;

use kernel::{run_units, KernelConsts};
use pack::{
    filter_valid, map_stats, pack_group_isa, pack_query_isa, pixel_risk, risk_max, window_cov, Geom, PackedGroup, PackedQuery,
    RECOMPUTE_RISK,
};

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

/// The score matrix of `q` against the maps `db`, packed group by group ([`compute_groups`]).
#[allow(clippy::too_many_arguments)]
fn compute<TQ, TD>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    k: &SsimKernel,
    g: Geom,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
    isa: Isa,
    pool: &Threads,
    risk_max: f64,
) -> Result<()>
where
    TQ: Copy + Into<f64> + Send + Sync,
    TD: Copy + Into<f64> + Send + Sync,
{
    let group = |s: usize, e: usize| pack_group_isa(isa, db.slice(ndarray::s![s..e, .., ..]), g, k);
    compute_groups(q, db.dim().0, group, k, g, out, keep_going, isa, pool, risk_max)
}

/// The score matrix of the queries `q` against `nd` database maps, whose packed groups
/// `group(s, e)` returns (maps `s..e`, at most [`LANES`] of them): packed from the maps
/// themselves ([`score_matrix_into`]) or gathered from a prepared database
/// ([`prepared::score_prepared_into`]).
#[allow(clippy::too_many_arguments)]
fn compute_groups<TQ, G>(
    q: ArrayView3<'_, TQ>,
    nd: usize,
    group: G,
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
    G: Fn(usize, usize) -> PackedGroup + Sync,
{
    let nq = q.dim().0;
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
                    .map(|s| (!stop.load(Ordering::Relaxed)).then(|| group(s, (s + LANES).min(d1))))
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
/// use the packed kernel): on the centred maps divided by `data_range`, in difference form
/// (`w * a'b' − Sa Sb`), and about the windows' own means wherever that would cancel, so it
/// agrees with exact arithmetic to ~1e-9 at any scale within [`MAX_SCALED_VALUE`].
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
