//! Tests of the SeqSLAM core against direct evaluations of the definitions.

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use super::*;
use ndarray::{Array2, Array3};

/// Uniform values in [0, 1) from a seeded xorshift stream.
fn uniform(seed: u64) -> impl FnMut() -> f64 {
    let mut r = crate::testing::xorshift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    move || (r() >> 11) as f64 / (1u64 << 53) as f64
}

fn rand2(q: usize, d: usize, seed: u64) -> Array2<f32> {
    let mut r = uniform(seed);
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
    let mut r = uniform(3);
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
    let m1 = sad_matrix(qf.slice(ndarray::s![.., .., ..;2]), dbf.slice(ndarray::s![.., .., ..;2]), Some(1)).unwrap();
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
    let os2 = SearchParams { ds: 15, velocities: velocities(15, 0.8, 1.2, Some(0.1)).unwrap(), ..Default::default() };
    check_brute(&dd, &os2, "openseqslam2");
}

#[test]
fn search_matches_brute_force_on_random_shapes_and_velocity_sets() {
    // Small and odd shapes (fewer starts than a strip, a single query, D barely longer
    // than a trajectory), velocity sets that share no prefix or many, zero and fast
    // velocities, both windows and borders: the unchecked loads must stay in bounds and
    // every answer must equal the definition.
    let mut r = uniform(77);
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
    let offs = check_search(20, 50, &SearchParams::default(), "diff").unwrap();
    let p = Program::compile(&offs, 11);
    assert_eq!(p.blocks, vec![1, 5]);
    assert_eq!(p.terms.len(), 10);
    let kids: usize = p.nodes.iter().map(|n| n.leaves.len() + n.regs.len() + 2 * n.pairs.len()).sum();
    assert_eq!(kids, 8);
    let pairs: Vec<(u8, u32, u32)> =
        p.nodes.iter().flat_map(|n| n.pairs.iter().map(|&t| (p.terms[t].lvl, p.terms[t].k, p.terms[t].o))).collect();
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

// ---------------------------------------------------------------- one-frame search

/// Row `q` of a batch result, in the shape of [`search_last`]'s.
fn row_of(r: &SearchResult, sc: &Array2<f32>, q: usize) -> SearchLast {
    SearchLast {
        best_index: r.best_index[q],
        best_start: r.best_start[q],
        best_velocity: r.best_velocity[q],
        best_score: r.best_score[q],
        ratio: r.ratio[q],
        valid: r.valid[q],
        length: r.length[q],
        scores: Some(sc.row(q).to_vec()),
    }
}

/// `search_last` on the causal window of every query (and on the whole prefix, which it must
/// cut to the same window) equals the batch search's row bit for bit; the best score is the
/// direct sum's to float32 rounding.
fn check_last(dd: &Array2<f32>, ds: usize, vel: &[f64], r_window: usize, threads: Option<usize>, what: &str) {
    let (nq, nd) = dd.dim();
    let p =
        SearchParams { ds, velocities: vel.to_vec(), window: SeqWindow::Causal, r_window, border: Border::Truncate };
    let mut sc = Array2::<f32>::zeros((nq, nd));
    let r = search(dd.view(), &p, Some(2), Some(sc.view_mut()), &mut || true).unwrap();
    for t in 0..nq {
        let want = row_of(&r, &sc, t);
        let win = dd.slice(ndarray::s![t.saturating_sub(ds)..=t, ..]);
        let got = search_last(win, ds, vel, r_window, threads, true).unwrap();
        assert_eq!(got, want, "{what} t {t}");
        let prefix = search_last(dd.slice(ndarray::s![..=t, ..]), ds, vel, r_window, threads, false).unwrap();
        assert_eq!(prefix, SearchLast { scores: None, ..want.clone() }, "{what} t {t} (prefix)");
        if let Some((idx, best, ratio)) = brute(dd, t, &p) {
            assert!(got.valid, "{what} t {t}");
            assert!((got.best_score as f64 - best).abs() <= 1e-5 * best.abs().max(1e-3), "{what} t {t}");
            // `brute` divides 0 by 0 where the definition says 1.
            let ratio = if ratio.is_nan() { 1.0 } else { ratio };
            assert!((got.ratio as f64 - ratio).abs() < 1e-5, "{what} t {t}");
            // The brute force takes the first minimum of its f64 sums; a different float32
            // argmin is only allowed between starts whose sums tie to float32 rounding.
            if got.best_index != idx as i64 {
                let s = got.scores.as_ref().unwrap();
                let (a, b) = (s[got.best_index as usize] as f64, s[idx] as f64);
                assert!((a - b).abs() <= 1e-5 * a.abs().max(1e-3), "{what} t {t}: {idx} vs {}", got.best_index);
            }
        }
    }
}

#[test]
fn search_last_equals_the_causal_search_row_on_random_cases() {
    // Windows shorter than ds + 1 (stream start) and full ones, deep and shallow tries,
    // velocities that leave the database (D barely longer than the shortest trajectory),
    // zero and fast velocities, exclusion windows from 0 to wider than the database.
    let mut r = uniform(4242);
    let mut pick = |n: usize| (r() * n as f64) as usize;
    for case in 0..80 {
        let ds = pick(13);
        let nq = 1 + pick(2 * ds + 6);
        let nv = 1 + pick(7);
        let vel: Vec<f64> = (0..nv).map(|_| [0.0, 0.5, 0.8, 1.0, 1.05, 1.3, 2.0, 3.7][pick(8)]).collect();
        let reach = vel.iter().map(|&v| ((ds.min(nq - 1) as f64) * v).floor() as usize).min().unwrap_or(0);
        let nd = reach + 1 + if pick(3) == 0 { pick(3) } else { pick(600) };
        let dd = rand2(nq, nd, 5000 + case);
        check_last(&dd, ds, &vel, pick(40), None, &format!("case {case} ds {ds} vel {vel:?} ({nq}, {nd})"));
    }
    // OpenSeqSLAM's and OpenSeqSLAM2's settings.
    let dd = rand2(30, 700, 8);
    check_last(&dd, 10, &velocities(10, 0.8, 1.2, None).unwrap(), 10, Some(1), "openseqslam");
    check_last(&dd, 15, &velocities(15, 0.8, 1.2, Some(0.1)).unwrap(), 10, None, "openseqslam2");
}

#[test]
fn search_last_ties_pick_the_same_first_minimum() {
    // Small integers: every sum is exact, so many starts tie exactly, in every order of
    // summation; the first minimum, its velocity and the ratio (1 when both are 0) must be the
    // batch search's and the definition's.
    let mut r = uniform(99);
    for (case, levels) in [(0u64, 1usize), (1, 2), (2, 3), (3, 2)] {
        let dd = Array2::from_shape_fn((25, 90 + 40 * case as usize), |_| (r() * levels as f64).floor() as f32);
        let vel = velocities(6, 0.5, 1.5, None).unwrap();
        for r_window in [0, 4, 10] {
            check_last(&dd, 6, &vel, r_window, None, &format!("ties case {case} r_window {r_window}"));
        }
        let p = SearchParams { ds: 6, velocities: vel.clone(), window: SeqWindow::Causal, ..SearchParams::default() };
        for t in 0..25 {
            let got = search_last(dd.slice(ndarray::s![..=t, ..]), 6, &vel, 10, None, false).unwrap();
            assert_eq!(got.best_index, brute(&dd, t, &p).unwrap().0 as i64, "ties case {case} t {t}");
        }
    }
}

#[test]
fn search_last_is_thread_invariant_and_chunks_match_the_whole_row() {
    // Large databases run in chunks of starts on the pool: chunk borders inside and outside
    // the trajectories' reach, a last chunk shorter than a strip (24,676 starts on 7 threads:
    // 3 x 8,192 + 100); the answer does not depend on the thread count and equals the batch
    // search's row (and a planted match is found).
    let vel = velocities(10, 0.8, 1.2, None).unwrap();
    for (nd, seed) in [(step::PAR_MIN_STARTS, 1u64), (20_000, 2), (17_001, 3), (24_676, 4)] {
        let mut dd = rand2(14, nd, seed);
        for q in 0..14 {
            dd[[q, nd - 700 + q]] = 0.0;
        }
        let one = search_last(dd.view(), 10, &vel, 10, Some(1), true).unwrap();
        assert_eq!(one.best_index, (nd - 700 + 13) as i64);
        for threads in [Some(2), Some(3), Some(7), None] {
            assert_eq!(search_last(dd.view(), 10, &vel, 10, threads, true).unwrap(), one, "D {nd} {threads:?}");
        }
        check_last(&dd.slice(ndarray::s![..12, ..]).to_owned(), 10, &vel, 10, Some(2), &format!("D {nd}"));
        // Non-contiguous input (a transposed copy viewed back).
        let t = dd.t().to_owned();
        assert_eq!(search_last(t.t(), 10, &vel, 10, Some(2), true).unwrap(), one);
    }
}

#[test]
fn search_last_marks_overflowing_sums_invalid_like_search() {
    // Finite entries whose sums overflow float32: no finite trajectory, as the batch search.
    let dd = Array2::<f32>::from_elem((6, 40), 3e38);
    let vel = [1.0];
    let p = SearchParams { ds: 3, velocities: vel.to_vec(), window: SeqWindow::Causal, ..SearchParams::default() };
    let mut sc = Array2::<f32>::zeros((6, 40));
    let r = search(dd.view(), &p, None, Some(sc.view_mut()), &mut || true).unwrap();
    let got = search_last(dd.slice(ndarray::s![2.., ..]), 3, &vel, 10, None, true).unwrap();
    assert!(!got.valid && got.best_index == -1 && got.ratio.is_infinite());
    assert_eq!(got, row_of(&r, &sc, 5));
}

#[test]
fn search_last_errors() {
    let vel = velocities(10, 0.8, 1.2, None).unwrap();
    let dd = rand2(15, 50, 1);
    let e = Array2::<f32>::zeros((0, 50));
    assert!(matches!(search_last(e.view(), 10, &vel, 10, None, false), Err(GanlocError::Shape { arg: "window", .. })));
    let e = Array2::<f32>::zeros((3, 0));
    assert!(matches!(search_last(e.view(), 10, &vel, 10, None, false), Err(GanlocError::Shape { arg: "window", .. })));
    // A database shorter than every trajectory of the window's length (11 frames at v >= 0.8
    // span 9 columns; 2 frames span 1).
    let short = rand2(15, 8, 1);
    assert!(matches!(
        search_last(short.view(), 10, &vel, 10, None, false),
        Err(GanlocError::Shape { arg: "window", .. })
    ));
    assert!(search_last(short.slice(ndarray::s![..2, ..]), 10, &vel, 10, None, false).unwrap().valid);
    assert!(matches!(search_last(dd.view(), 10, &[], 10, None, false), Err(GanlocError::Parameter { .. })));
    assert!(matches!(search_last(dd.view(), 10, &[1.0, -0.5], 10, None, false), Err(GanlocError::Parameter { .. })));
    assert!(matches!(search_last(dd.view(), 10, &[f64::NAN], 10, None, false), Err(GanlocError::Parameter { .. })));
    assert!(matches!(search_last(dd.view(), usize::MAX, &vel, 10, None, false), Err(GanlocError::Parameter { .. })));
    assert!(matches!(search_last(dd.view(), 10, &vel, 10, Some(0), false), Err(GanlocError::Parameter { .. })));
    // NaN/Inf in a row read: named by its place in `window`; in a row before the last ds + 1: not read.
    for (r, c, v) in [(14usize, 0usize, f32::NAN), (4, 49, f32::INFINITY), (9, 17, f32::NEG_INFINITY)] {
        let mut bad = dd.clone();
        bad[[r, c]] = v;
        match search_last(bad.view(), 10, &vel, 10, None, false) {
            Err(GanlocError::NonFinite { arg: "window", msg }) => {
                assert!(msg.contains(&format!("[{r}, {c}]")), "{msg}")
            }
            other => panic!("expected NonFinite at [{r}, {c}], got {other:?}"),
        }
    }
    let mut early = dd.clone();
    early[[3, 3]] = f32::NAN;
    assert_eq!(
        search_last(early.view(), 10, &vel, 10, None, false).unwrap(),
        search_last(dd.view(), 10, &vel, 10, None, false).unwrap()
    );
    // The same in chunks of a long row (the last column, read only by the last chunk).
    let mut wide = rand2(11, 20_000, 4);
    wide[[7, 19_999]] = f32::NAN;
    match search_last(wide.view(), 10, &vel, 10, Some(2), false) {
        Err(GanlocError::NonFinite { arg: "window", msg }) => assert!(msg.contains("[7, 19999]"), "{msg}"),
        other => panic!("expected NonFinite, got {other:?}"),
    }
}
