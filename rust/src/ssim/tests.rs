//! Tests of the SSIM core against direct evaluations of the definitions.

use super::driver::compute;
use super::pack::{cancellation_risk, kernel_view, risk_max, Geom};
use super::*;
use crate::error::GanlocError;
use crate::parallel::Threads;
use crate::testing::xorshift;
use ndarray::{Array2, Array3, ArrayView3};

/// Maps of uniform values in [0, 1) from a seeded xorshift stream.
fn rand_maps(n: usize, h: usize, w: usize, seed: u64) -> Array3<f32> {
    let mut r = xorshift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    Array3::from_shape_fn((n, h, w), |_| (r() >> 40) as f32 / (1u64 << 24) as f32)
}

/// The kernel choices this CPU runs.
fn supported_isas() -> impl Iterator<Item = Isa> {
    [Isa::Avx512, Isa::Avx2, Isa::Portable].into_iter().filter(|isa| isa.supported())
}

/// [`score_matrix_into_isa`] into a new matrix, for valid inputs.
fn matrix_isa<TQ: MapValue, TD: MapValue>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    p: &SsimParams,
    threads: Option<usize>,
    isa: Isa,
) -> Array2<f32> {
    let mut out = Array2::<f32>::zeros((q.dim().0, db.dim().0));
    score_matrix_into_isa(q, db, p, threads, out.view_mut(), &mut || true, isa).expect("valid input");
    out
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
            for isa in supported_isas() {
                let out = matrix_isa(q.view(), db.view(), &p, Some(2), isa);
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
        for isa in supported_isas() {
            let out = matrix_isa(qs.view(), ds.view(), &p, None, isa);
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
        for isa in supported_isas() {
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
            let want = naive(&q.index_axis(Axis(0), i).mapv(f64::from), &db.index_axis(Axis(0), j).mapv(f64::from), &p);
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

/// SSIM from the definition about each window's own means (two-pass, f64): no cancellation,
/// so exact to ~1e-12 also where [`naive`]'s `w * x² − μ²` loses every digit.
fn two_pass(a: &Array2<f64>, b: &Array2<f64>, p: &SsimParams) -> f64 {
    let k = p.kernel().expect("valid params");
    let prep = |x: &Array2<f64>| {
        let (lo, hi) = (x.fold(f64::INFINITY, |m, &v| m.min(v)), x.fold(f64::NEG_INFINITY, |m, &v| m.max(v)));
        let x = if !p.normalize {
            x.clone()
        } else if hi > lo {
            x.mapv(|v| (v - lo) / (hi - lo))
        } else {
            x.mapv(|_| 0.0)
        };
        x.mapv(|v| v / p.data_range)
    };
    let (a, b) = (prep(a), prep(b));
    let (h, w) = a.dim();
    let (win, n) = (k.win, k.cov_norm);
    let wt = |i: usize, j: usize| k.w64[i] * k.w64[j];
    let mut total = 0.0;
    for r in 0..=h - win {
        for c in 0..=w - win {
            let at = |x: &Array2<f64>, i, j| x[[r + i, c + j]];
            let (mut ma, mut mb) = (0.0, 0.0);
            for i in 0..win {
                for j in 0..win {
                    ma += wt(i, j) * at(&a, i, j);
                    mb += wt(i, j) * at(&b, i, j);
                }
            }
            let (mut va, mut vb, mut vab) = (0.0, 0.0, 0.0);
            for i in 0..win {
                for j in 0..win {
                    let (x, y) = (at(&a, i, j) - ma, at(&b, i, j) - mb);
                    va += wt(i, j) * x * x;
                    vb += wt(i, j) * y * y;
                    vab += wt(i, j) * x * y;
                }
            }
            let (c1, c2) = (p.k1 * p.k1, p.k2 * p.k2);
            total += ((2.0 * ma * mb + c1) * (2.0 * n * vab + c2)) / ((ma * ma + mb * mb + c1) * (n * (va + vb) + c2));
        }
    }
    total / ((h - win + 1) * (w - win + 1)) as f64
}

/// Issue 26.1: a textured band of height `amp` over an exact plateau at `base` (the band's
/// rows chosen by `seed`), 15 × 12.
fn band_over_plateau(n: usize, base: f64, amp: f64, seed: u64) -> Array3<f64> {
    let r = rand_maps(n, 15, 12, seed);
    Array3::from_shape_fn((n, 15, 12), |(i, y, x)| {
        let rows = 3 + (i * 5 + seed as usize) % 9;
        if y < rows {
            base + amp * f64::from(r[[i, y, x]])
        } else {
            base
        }
    })
}

#[test]
fn plateau_maps_at_any_scale_and_small_data_ranges_are_exact() {
    // The local means sit ~1e7 x data_range from zero and far from the map's mean against
    // the plateau's spread: `w * x² − μ²` on the raw values used to give SSIM off by up to
    // 0.98 (and -0.32 from the f64 path).
    for (base, amp) in [(0.999, 1e-3), (0.5, 1e-5), (-3.0, 1.0)] {
        for scale_exp in [-12, -6, 0, 6, 12] {
            let s = 10f64.powi(scale_exp);
            let q = band_over_plateau(2, base, amp, 41).mapv(|v| v * s);
            let db = band_over_plateau(17, base, amp, 42).mapv(|v| v * s);
            let max_abs = q.iter().chain(db.iter()).fold(0.0f64, |m, &v| m.max(v.abs()));
            for window in [Window::Gaussian, Window::Uniform] {
                for (normalize, data_range) in
                    [(true, 1e-7), (true, 1.0), (false, amp * s * 1e-3), (false, max_abs * 1.01e-8), (false, s)]
                {
                    let data_range = if normalize { data_range } else { data_range.max(max_abs * 1.01e-8) };
                    let p = SsimParams { window, normalize, data_range, ..Default::default() };
                    let want: Vec<f64> = (0..17)
                        .map(|j| {
                            two_pass(&q.index_axis(Axis(0), 0).to_owned(), &db.index_axis(Axis(0), j).to_owned(), &p)
                        })
                        .collect();
                    let one = ssim_f64(q.index_axis(Axis(0), 0), db.index_axis(Axis(0), 0), &p).expect("valid");
                    assert!(
                        (one - want[0]).abs() < 1e-9,
                        "{window:?} {normalize} {data_range:e} s={s:e}: {one} vs {}",
                        want[0]
                    );
                    for isa in supported_isas() {
                        let out = matrix_isa(q.view(), db.view(), &p, Some(2), isa);
                        for (j, w) in want.iter().enumerate() {
                            let got = f64::from(out[[0, j]]);
                            assert!(
                                (got - w).abs() < 1e-5,
                                "{window:?} {isa:?} {normalize} {data_range:e} s={s:e} [0,{j}]: {got} vs {w}"
                            );
                        }
                    }
                }
            }
        }
    }
}
