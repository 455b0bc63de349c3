//! The SSIM options ([`SsimParams`]) and the constants they resolve to ([`SsimKernel`]): the
//! window's weights, their `f32` coefficients in difference form, the covariance factor and
//! `C1`, `C2`.

use crate::error::{named_options, GanlocError, Result};

/// The SSIM window.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Window {
    /// Gaussian weights (σ = `sigma`), population covariance: scikit-image's
    /// `gaussian_weights=True, use_sample_covariance=False`.
    Gaussian,
    /// Uniform `win_size × win_size` weights, sample covariance: scikit-image's default.
    Uniform,
}

named_options!(Window, "window", { "gaussian" => Gaussian, "uniform" => Uniform });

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
    pub(super) w64: Vec<f64>,
    /// The `f32` coefficients of the kernel's passes in difference form (see
    /// [`diff_coefficients`]; entry 0 is unused), and the 1-D window they realise exactly, in
    /// `f64` (it sums to 1, and is `w64` within `f32` rounding).
    pub(super) coef32: Vec<f32>,
    pub(super) w_kernel: Vec<f64>,
    /// `w_kernel` rounded to `f32`: the weights of the plain (direct-sum) kernel.
    pub(super) w_plain: Vec<f32>,
    pub(super) win: usize,
    pub(super) cov_norm: f64,
    /// `k1²` and `k2²`: the constants of the maps divided by `data_range`.
    pub(super) c1: f64,
    pub(super) c2: f64,
    pub(super) data_range: f64,
    pub(super) normalize: bool,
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
pub(super) fn diff_coefficients(w: &[f64]) -> (Vec<f32>, Vec<f64>) {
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
