//! A database prepared once for many score-matrix calls.
//!
//! [`super::score_matrix_into`] packs every database map on every call: its `f64` statistics
//! (local means, variances, the kernel-window sums of the centred map) cost about as much as
//! scoring it against a dozen queries, so one query against a few database maps (a
//! localizer's shortlist, a live stream's frame against the whole map) is dominated by
//! packing. [`prepare_database_into`] stores what the packing produces, one row of `u32`
//! words per map (the `f32` values' bits, plus the map's cancellation risk and a fingerprint
//! of the options and map size in `f64` bits); [`score_prepared_into`] gathers the rows it
//! needs into the kernel's lane groups. The scores are bit-identical to
//! [`super::score_matrix_into`] on the same maps in the same order (which, with fewer
//! database maps than [`LANES`] and than queries, swaps the two sides and rounds otherwise).
//!
//! Row layout (`h × w` maps, `ho × wo` valid pixels): the centred map `b'` (`h·w` words), per
//! valid pixel `[Sb, μb² + C1, σb² + C2]` (`3·ho·wo`), then the mean subtracted, the risk
//! (two words) and the fingerprint (two words).

use std::sync::atomic::{AtomicBool, Ordering};

use ndarray::{ArrayView2, ArrayView3, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{GanlocError, Result};
use crate::parallel::Threads;
use crate::simd::{Isa, LANES};

use super::driver::{check_inputs, check_values, compute_groups};
use super::pack::risk_max;
use super::pack::{pack_group_isa, Geom, PackedGroup};
use super::{MapValue, SsimKernel, SsimParams};

/// Words after the per-pixel data: mean, risk (2), fingerprint (2).
const TAIL: usize = 5;

/// Bumped whenever the row layout or the packed statistics change.
const LAYOUT_VERSION: u64 = 2;

/// Words per prepared row for `h × w` maps and a window of side `win`.
fn row_len(h: usize, w: usize, win: usize) -> usize {
    let g = Geom::new(h, w, win);
    h * w + 3 * g.ho * g.wo + TAIL
}

/// FNV-1a of the options, the map size and the layout: rows prepared otherwise are refused.
fn fingerprint(k: &SsimKernel, h: usize, w: usize) -> u64 {
    let mut words = vec![LAYOUT_VERSION, h as u64, w as u64, k.win as u64, u64::from(k.normalize)];
    words.extend(k.w64.iter().map(|v| v.to_bits()));
    words.extend([k.cov_norm, k.c1, k.c2, k.data_range].iter().map(|v| v.to_bits()));
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for word in words {
        for byte in word.to_le_bytes() {
            hash ^= u64::from(byte);
            hash = hash.wrapping_mul(0x0100_0000_01b3);
        }
    }
    hash
}

fn split(v: u64) -> [u32; 2] {
    [v as u32, (v >> 32) as u32]
}

fn join(lo: u32, hi: u32) -> u64 {
    u64::from(lo) | (u64::from(hi) << 32)
}

/// The number of `u32` words per map that [`prepare_database_into`] writes for `h × w` maps.
///
/// # Errors
/// [`GanlocError::Parameter`] for invalid options, [`GanlocError::Shape`] for maps smaller
/// than the window.
pub fn prepared_len(h: usize, w: usize, params: &SsimParams) -> Result<usize> {
    let k = params.kernel()?;
    if h < k.win || w < k.win {
        return Err(GanlocError::shape(
            "db",
            format!("maps of ({h}, {w}) are smaller than the {0} x {0} window", k.win),
        ));
    }
    Ok(row_len(h, w, k.win))
}

/// Writes the prepared rows of the maps `db` (D, H, W) into `out` (D, [`prepared_len`]).
///
/// `keep_going` is polled as in [`super::score_matrix_into`]; an interrupted call leaves
/// `out` partly written.
///
/// # Errors
/// As [`super::score_matrix_into`] for the maps and options; [`GanlocError::Shape`] for an
/// `out` of the wrong shape.
pub fn prepare_database_into<T: MapValue>(
    db: ArrayView3<'_, T>,
    params: &SsimParams,
    threads: Option<usize>,
    mut out: ArrayViewMut2<'_, u32>,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<()> {
    let (k, g) = check_inputs(&db, &db, params, ("db", "db"))?;
    let (nd, h, w) = db.dim();
    let len = row_len(h, w, k.win);
    if out.dim() != (nd, len) {
        return Err(GanlocError::shape("out", format!("must have shape ({nd}, {len}), got {:?}", out.dim())));
    }
    let pool = Threads::new(threads)?;
    pool.install(|| check_values(db, "db", &k))?;
    let isa = Isa::detect();
    let fp = split(fingerprint(&k, h, w));
    let res = pool.install_polled(keep_going, |stop: &AtomicBool| {
        out.axis_iter_mut(Axis(0)).into_par_iter().enumerate().try_for_each(|(i, mut row)| {
            if stop.load(Ordering::Relaxed) {
                return None;
            }
            let grp = pack_group_isa(isa, db.slice(ndarray::s![i..i + 1, .., ..]), g, &k);
            let words = grp
                .b
                .iter()
                .map(|l| l[0].to_bits())
                .chain(grp.st.iter().flat_map(|e| e.iter().map(|l| l[0].to_bits())))
                .chain([grp.mean[0].to_bits()])
                .chain(split(grp.risk.to_bits()))
                .chain(fp);
            for (o, v) in row.iter_mut().zip(words) {
                *o = v;
            }
            Some(())
        })
    })?;
    res.ok_or(GanlocError::Interrupted)
}

/// Rows of `db` as slices, each checked to be a row [`prepare_database_into`] wrote for maps
/// of `g` with the options of `k`.
fn checked_rows<'a>(db: &'a ArrayView2<'_, u32>, rows: &[usize], g: Geom, k: &SsimKernel) -> Result<Vec<&'a [u32]>> {
    let fp = fingerprint(k, g.h, g.w);
    rows.iter()
        .map(|&r| {
            let row = db.row(r).to_slice().ok_or_else(|| {
                GanlocError::shape(
                    "db",
                    "rows must be contiguous (a C-ordered array); copy it with np.ascontiguousarray",
                )
            })?;
            let n = row.len();
            if join(row[n - 2], row[n - 1]) != fp {
                return Err(GanlocError::parameter(
                    "db",
                    format!(
                        "row {r} was prepared with other SSIM options or another map size than these queries' \
                         ({}, {}); prepare the database again with the options you score with",
                        g.h, g.w
                    ),
                ));
            }
            Ok(row)
        })
        .collect()
}

/// The lane group of up to [`LANES`] prepared rows (as [`super::pack::pack_group`] packs the
/// maps themselves, padding included).
fn gather(rows: &[&[u32]], g: Geom, k: &SsimKernel) -> PackedGroup {
    let n = rows.len().min(LANES);
    let (hw, px) = (g.h * g.w, g.ho * g.wo);
    let lane = |off: usize, pad: f32| -> [f32; LANES] {
        std::array::from_fn(|l| if l < n { f32::from_bits(rows[l][off]) } else { pad })
    };
    let (c1, c2) = (k.c1 as f32, k.c2 as f32);
    let b = (0..hw).map(|p| lane(p, 0.0)).collect();
    let st = (0..px).map(|p| [lane(hw + 3 * p, 0.0), lane(hw + 3 * p + 1, c1), lane(hw + 3 * p + 2, c2)]).collect();
    let tail = hw + 3 * px;
    let mean = lane(tail, 0.0);
    let risk = rows[..n].iter().map(|r| f64::from_bits(join(r[tail + 1], r[tail + 2]))).fold(0.0, f64::max);
    PackedGroup { b, st, mean, risk }
}

/// Fills `out[i, j]` with the mean SSIM of `q[i]` and the database map of row `rows[j]` of
/// the prepared database `db` (all rows in order when `rows` is `None`): equal, bit for bit,
/// to [`super::score_matrix_into`] of `q` and those maps whenever that does not swap sides.
///
/// # Errors
/// As [`super::score_matrix_into`] for `q` and the options; [`GanlocError::Shape`] for a `db`
/// whose rows do not fit `q`'s map size or are not contiguous, an `out` of the wrong shape or
/// an index of `rows` out of range; [`GanlocError::Parameter`] for a row prepared with other
/// options or another map size.
pub fn score_prepared_into<TQ: MapValue>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView2<'_, u32>,
    rows: Option<&[usize]>,
    params: &SsimParams,
    threads: Option<usize>,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<()> {
    let (k, g) = check_inputs(&q, &q, params, ("q", "q"))?;
    let (nq, h, w) = q.dim();
    let (nd, len) = db.dim();
    let want = row_len(h, w, k.win);
    if len != want {
        return Err(GanlocError::shape(
            "db",
            format!(
                "rows of {len} words were not prepared for ({h}, {w}) maps with a {0} x {0} window (those have {want})",
                k.win
            ),
        ));
    }
    let all: Vec<usize>;
    let rows = match rows {
        Some(r) => r,
        None => {
            all = (0..nd).collect();
            &all
        }
    };
    if let Some(&bad) = rows.iter().find(|&&r| r >= nd) {
        return Err(GanlocError::shape("rows", format!("index {bad} is out of range for a database of {nd} maps")));
    }
    if out.dim() != (nq, rows.len()) {
        return Err(GanlocError::shape("out", format!("must have shape ({nq}, {}), got {:?}", rows.len(), out.dim())));
    }
    let slices = checked_rows(&db, rows, g, &k)?;
    let pool = Threads::new(threads)?;
    pool.install(|| check_values(q, "q", &k))?;
    if nq == 0 || rows.is_empty() {
        return Ok(());
    }
    let groups = |s: usize, e: usize| gather(&slices[s..e], g, &k);
    compute_groups(q, rows.len(), groups, &k, g, out, keep_going, Isa::detect(), &pool, risk_max(&k))
}

#[cfg(test)]
mod tests {
    use ndarray::{Array2, Array3};

    use super::*;
    use crate::ssim::{score_matrix, Window};

    fn maps(n: usize, h: usize, w: usize, seed: u64) -> Array3<f32> {
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        Array3::from_shape_simple_fn((n, h, w), || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
    }

    fn prepare(db: &Array3<f32>, p: &SsimParams) -> Array2<u32> {
        let (n, h, w) = db.dim();
        let mut out = Array2::<u32>::zeros((n, prepared_len(h, w, p).expect("valid")));
        prepare_database_into(db.view(), p, Some(2), out.view_mut(), &mut || true).expect("prepared");
        out
    }

    fn scored(q: &Array3<f32>, db: &Array2<u32>, rows: Option<&[usize]>, p: &SsimParams) -> Result<Array2<f32>> {
        let n = rows.map_or(db.dim().0, <[usize]>::len);
        let mut out = Array2::<f32>::zeros((q.dim().0, n));
        score_prepared_into(q.view(), db.view(), rows, p, Some(2), out.view_mut(), &mut || true)?;
        Ok(out)
    }

    #[test]
    fn equals_score_matrix_bit_for_bit() {
        for (p, size) in [
            (SsimParams::default(), (20, 17)),
            (SsimParams { window: Window::Uniform, normalize: false, ..SsimParams::default() }, (12, 15)),
        ] {
            let (h, w) = size;
            let q = maps(5, h, w, 1);
            let mut db = maps(37, h, w, 2);
            db.index_axis_mut(Axis(0), 3).fill(0.25); // a flat map takes the padding paths
            let prepared = prepare(&db, &p);
            let got = scored(&q, &prepared, None, &p).expect("scored");
            let want = score_matrix(q.view(), db.view(), &p, Some(2)).expect("scored");
            assert_eq!(got, want);
            let rows = [36usize, 0, 3, 3, 20];
            let picked = ndarray::stack(Axis(0), &rows.map(|r| db.index_axis(Axis(0), r))).expect("stack");
            let got = scored(&q, &prepared, Some(&rows), &p).expect("scored");
            let want = score_matrix(q.view(), picked.view(), &p, Some(2)).expect("scored");
            assert_eq!(got, want);
        }
    }

    #[test]
    fn refuses_other_options_sizes_and_rows() {
        let p = SsimParams::default();
        let db = prepare(&maps(4, 16, 16, 3), &p);
        let q = maps(2, 16, 16, 4);
        let other = SsimParams { k2: 0.05, ..p.clone() };
        let err = scored(&q, &db, None, &other).expect_err("other options");
        assert!(matches!(err, GanlocError::Parameter { arg: "db", .. }), "{err}");
        let err = scored(&maps(2, 16, 17, 4), &db, None, &p).expect_err("other size");
        assert!(matches!(err, GanlocError::Shape { arg: "db", .. }), "{err}");
        let err = scored(&q, &db, Some(&[1, 4]), &p).expect_err("row out of range");
        assert!(matches!(err, GanlocError::Shape { arg: "rows", .. }), "{err}");
        let mut nan = q.clone();
        nan[[1, 2, 3]] = f32::NAN;
        let err = scored(&nan, &db, None, &p).expect_err("nan");
        assert!(matches!(err, GanlocError::NonFinite { .. }), "{err}");
        let empty = scored(&q, &db, Some(&[]), &p).expect("no rows");
        assert_eq!(empty.dim(), (2, 0));
    }
}
