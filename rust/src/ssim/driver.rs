//! The score-matrix driver: input checks, blocking, packing, and the parallel loop over
//! (query chunk, lane group) units of the pair kernels.

use std::sync::atomic::{AtomicBool, Ordering};

use ndarray::{ArrayView3, ArrayViewMut2, Axis};
use rayon::prelude::*;

use super::kernel::{run_units, KernelConsts};
use super::pack::{pack_group_isa, pack_query_isa, risk_max, Geom, PackedGroup, PackedQuery};
use super::{MapValue, SsimKernel, SsimParams, MAX_SCALED_VALUE};
use crate::error::{GanlocError, Result};
use crate::parallel::Threads;
use crate::simd::{Isa, Lane, LANES};

/// Bytes of packed map data the score matrix keeps per side (queries, database) at a time.
pub const BLOCK_BUDGET_BYTES: usize = 64 << 20;

/// Checks that every value of `x` is finite and, without normalisation, that the values
/// divided by `data_range` stay within [`MAX_SCALED_VALUE`].
pub(super) fn check_values<T: MapValue>(x: ArrayView3<'_, T>, arg: &'static str, k: &SsimKernel) -> Result<()> {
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
pub(super) fn check_inputs<TQ, TD>(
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
pub fn score_matrix_into<TQ: MapValue, TD: MapValue>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    params: &SsimParams,
    threads: Option<usize>,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<()> {
    score_matrix_into_isa(q, db, params, threads, out, keep_going, Isa::detect())
}

/// [`score_matrix_into`] with an explicit kernel choice (tests and benchmarks).
///
/// # Errors
/// As [`score_matrix_into`], and [`GanlocError::Parameter`] when `isa` is not supported here.
pub fn score_matrix_into_isa<TQ: MapValue, TD: MapValue>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    params: &SsimParams,
    threads: Option<usize>,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
    isa: Isa,
) -> Result<()> {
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
pub(super) fn compute<TQ: MapValue, TD: MapValue>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    k: &SsimKernel,
    g: Geom,
    out: ArrayViewMut2<'_, f32>,
    keep_going: &mut dyn FnMut() -> bool,
    isa: Isa,
    pool: &Threads,
    risk_max: f64,
) -> Result<()> {
    let group = |s: usize, e: usize| pack_group_isa(isa, db.slice(ndarray::s![s..e, .., ..]), g, k);
    compute_groups(q, db.dim().0, group, k, g, out, keep_going, isa, pool, risk_max)
}

/// The score matrix of the queries `q` against `nd` database maps, whose packed groups
/// `group(s, e)` returns (maps `s..e`, at most [`LANES`] of them): packed from the maps
/// themselves ([`score_matrix_into`]) or gathered from a prepared database
/// ([`super::prepared::score_prepared_into`]).
#[allow(clippy::too_many_arguments)]
pub(super) fn compute_groups<TQ, G>(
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
    TQ: MapValue,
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
pub fn score_matrix<TQ: MapValue, TD: MapValue>(
    q: ArrayView3<'_, TQ>,
    db: ArrayView3<'_, TD>,
    params: &SsimParams,
    threads: Option<usize>,
) -> Result<ndarray::Array2<f32>> {
    let mut out = ndarray::Array2::<f32>::zeros((q.dim().0, db.dim().0));
    score_matrix_into(q, db, params, threads, out.view_mut(), &mut || true)?;
    Ok(out)
}
