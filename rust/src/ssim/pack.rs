//! Per-map work, done once per map: statistics in `f64`, the packed `f32` data of a query
//! and of a group of 16 database maps, and each map's cancellation risk.

use ndarray::{ArrayView2, ArrayView3, Axis};

use crate::simd::LANES;
use crate::simd::{simd_dispatch, Lane, Simd};

use super::{MapValue, SsimKernel};

/// Map sizes shared by every map of one computation.
#[derive(Clone, Copy, Debug)]
pub(super) struct Geom {
    pub(super) h: usize,
    pub(super) w: usize,
    pub(super) ho: usize,
    pub(super) wo: usize,
}

impl Geom {
    pub(super) fn new(h: usize, w: usize, win: usize) -> Self {
        Self { h, w, ho: h + 1 - win, wo: w + 1 - win }
    }
}

/// What one map contributes, independent of the other map of a pair.
pub(super) struct MapStats {
    /// The (normalised) map divided by `data_range`, minus its mean, row-major `h × w`.
    pub(super) centered: Vec<f64>,
    /// The mean subtracted.
    pub(super) mean: f64,
    /// Local means of `centered` over the valid region, `ho × wo`.
    pub(super) cmu: Vec<f64>,
    /// Local means over the valid region (`cmu + mean`).
    pub(super) mu: Vec<f64>,
    /// Local variances `n Σ w (x − μ)²` over the valid region.
    pub(super) var: Vec<f64>,
}

/// A pixel whose [`pixel_risk`] exceeds this has its variance (and, in [`super::ssim_f64`],
/// its covariance) recomputed about its local mean ([`window_cov`]): the separable
/// `w * x² − μ²` loses about `(2 win + 4) u ρ` of `σ² + C2 / 2` to rounding (`u = 2⁻⁵³`),
/// at most 6e-10 of it here, so the SSIM of the other pixels is exact to ~1e-9.
pub(super) const RECOMPUTE_RISK: f64 = 1e5;

/// `(S² + σ² / n) / (σ² + C2 / 2)`: the local second moment of the centred map (`S` its
/// local mean) over the local variance, the factor by which rounding in `w * x² − S²` is
/// amplified relative to the SSIM denominator.
#[inline(always)]
pub(super) fn pixel_risk(sm: f64, var: f64, k: &SsimKernel) -> f64 {
    let v = var.max(0.0);
    (sm * sm + v / k.cov_norm) / (v + 0.5 * k.c2)
}

/// `Σ_{i,j} w[i] w[j] (a − ma)(b − mb)` over the window of valid pixel `p` (row-major
/// `h × w` maps): the covariance about the local means, two-pass, without cancellation.
#[inline(always)]
pub(super) fn window_cov(a: &[f64], b: &[f64], g: Geom, w: &[f64], p: usize, ma: f64, mb: f64) -> f64 {
    let (r, c) = (p / g.wo, p % g.wo);
    let mut total = 0.0;
    for (i, &wi) in w.iter().enumerate() {
        let o = (r + i) * g.w + c;
        let (ra, rb) = (&a[o..o + w.len()], &b[o..o + w.len()]);
        let mut s = 0.0;
        for ((&wj, &x), &y) in w.iter().zip(ra).zip(rb) {
            s += wj * ((x - ma) * (y - mb));
        }
        total += wi * s;
    }
    total
}

/// What the `f32` kernel reads of one map: the centred map rounded to `f32`, and its local
/// sums under the kernel's own window (`SsimKernel::w_kernel`), in `f64`. The cross term
/// subtracts products of these sums, so the rounding of the weights and of the centred values
/// cancels instead of biasing every covariance by about `(W² − 1) μa μb` (with `f32` weights
/// of sum `W ≠ 1`, the cause of errors up to 2.8e-5 on real frames).
#[inline(always)]
pub(super) fn kernel_view(s: &MapStats, g: Geom, k: &SsimKernel) -> (Vec<f32>, Vec<f64>) {
    let c32: Vec<f32> = s.centered.iter().map(|&v| v as f32).collect();
    let c64: Vec<f64> = c32.iter().map(|&v| f64::from(v)).collect();
    let sums = filter_valid(&c64, g, &k.w_kernel);
    (c32, sums)
}

/// Valid-region separable filter of a row-major `h × w` map. For each output the taps are
/// summed in order `k = 0..win`, in registers, eight outputs at a time (which the compiler
/// vectorises without changing that order).
#[inline(always)]
pub(super) fn filter_valid(x: &[f64], g: Geom, w: &[f64]) -> Vec<f64> {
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
pub(super) fn sum8(x: &[f64]) -> f64 {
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
pub(super) fn min_max(x: &[f64]) -> (f64, f64) {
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

/// The statistics of one map. Everything is computed on the map centred on its mean, so
/// no product sees the offset of the values from zero; pixels whose local mean is still far
/// from the map's mean against their local spread ([`RECOMPUTE_RISK`]: plateaus, a
/// saturated sky) get their variance about the local mean instead.
#[inline(always)]
pub(super) fn map_stats<T: MapValue>(map: ArrayView2<'_, T>, g: Geom, k: &SsimKernel) -> MapStats {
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
    x.iter_mut().for_each(|v| *v -= mean);
    let cmu = filter_valid(&x, g, &k.w64);
    let sq: Vec<f64> = x.iter().map(|v| v * v).collect();
    let exx = filter_valid(&sq, g, &k.w64);
    let mut var: Vec<f64> = exx.iter().zip(&cmu).map(|(e, m)| k.cov_norm * (e - m * m)).collect();
    // First whether any pixel has `pixel_risk > RECOMPUTE_RISK` (no division per pixel;
    // random and textured maps have none), then those pixels.
    let (inv_n, half_c2) = (1.0 / k.cov_norm, 0.5 * k.c2);
    let risky = var.iter().zip(&cmu).any(|(&v, &m)| {
        let v = v.max(0.0);
        m * m + v * inv_n > RECOMPUTE_RISK * (v + half_c2)
    });
    if risky {
        for (p, (v, &m)) in var.iter_mut().zip(&cmu).enumerate() {
            if pixel_risk(m, *v, k) > RECOMPUTE_RISK {
                *v = k.cov_norm * window_cov(&x, &x, g, &k.w64, p, m, m);
            }
        }
    }
    let mu = cmu.iter().map(|&m| m + mean).collect();
    MapStats { centered: x, mean, cmu, mu, var }
}

/// A query map, packed for the kernel: the centred map `a'` and per valid pixel
/// `[2 μa, 2 μa / W², Sa / W², μa², σa², 2 n / W² (0 on a flat window)]`, `Sa` the local sum
/// of `a'` under the kernel's window ([`kernel_view`]) and `W²` the sum of its 2-D weights.
pub(super) struct PackedQuery {
    pub(super) a: Vec<f32>,
    pub(super) px: Vec<[f32; 5]>,
    /// [`cancellation_risk`] of the map (its flat windows left out: their cross term is
    /// exactly 0 in both kernels).
    pub(super) risk: f64,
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
pub(super) fn risk_max(k: &SsimKernel) -> f64 {
    let gamma = (2 * k.win + 3) as f64 * f64::from(f32::EPSILON) / 2.0;
    (PLAIN_ERROR_BUDGET / (k.cov_norm * gamma)).powi(2)
}

/// How much the cross term `w * a'b'` of a map can exceed the covariance it yields, relative
/// to the SSIM denominator: `max_p (S(p)² + σ²(p) / n) / (σ²(p) + C2 / 2)`, the local second
/// moment of the centred map over its local variance (plus C2 / 2), over the pixels not in
/// `skip`.
#[inline(always)]
pub(super) fn cancellation_risk(sums: &[f64], var: &[f64], skip: Option<&[bool]>, k: &SsimKernel) -> f64 {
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
pub(super) fn pack_query<T: MapValue>(map: ArrayView2<'_, T>, g: Geom, k: &SsimKernel) -> PackedQuery {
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
pub(super) fn flat_windows(x: &[f32], g: Geom, win: usize) -> Vec<bool> {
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
pub(super) struct PackedGroup {
    pub(super) b: Vec<Lane>,
    pub(super) st: Vec<[Lane; 3]>,
    pub(super) mean: Lane,
    /// The largest [`cancellation_risk`] of the group's maps.
    pub(super) risk: f64,
}

#[inline(always)]
pub(super) fn pack_group<T: MapValue>(maps: ArrayView3<'_, T>, g: Geom, k: &SsimKernel) -> PackedGroup {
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
pub(super) fn pack_query_simd<V: Simd, T: MapValue>(
    _: V::Token,
    map: ArrayView2<'_, T>,
    g: Geom,
    k: &SsimKernel,
) -> PackedQuery {
    pack_query(map, g, k)
}

/// [`pack_group`] for the dispatch (as [`pack_query_simd`]).
#[inline(always)]
pub(super) fn pack_group_simd<V: Simd, T: MapValue>(
    _: V::Token,
    maps: ArrayView3<'_, T>,
    g: Geom,
    k: &SsimKernel,
) -> PackedGroup {
    pack_group(maps, g, k)
}

simd_dispatch! {
    /// [`pack_query`] compiled for `isa`.
    pub(super) fn pack_query_isa[T: MapValue](map: ArrayView2<'_, T>, g: Geom, k: &SsimKernel) -> PackedQuery
        => pack_query_simd[T];
}

simd_dispatch! {
    /// [`pack_group`] compiled for `isa`.
    pub(super) fn pack_group_isa[T: MapValue](maps: ArrayView3<'_, T>, g: Geom, k: &SsimKernel) -> PackedGroup
        => pack_group_simd[T];
}
