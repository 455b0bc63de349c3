//! SeqSLAM: the image difference matrix, local contrast enhancement and the sequence search.
//!
//! Layout: every matrix here is **(Q, D)**: row `q` is a query image, column `j` a database
//! image (OpenSeqSLAM stores the transpose; nothing else changes).
//!
//! # Method (OpenSeqSLAM, Sünderhauf 2013, and the SeqSLAM paper)
//! 1. [`sad_matrix`]: `M[q, j]` = mean over pixels of `|q_img − db_img|` (OpenSeqSLAM divides
//!    the sum by a constant; the contrast enhancement below is scale invariant, so the choice
//!    of constant changes nothing downstream).
//! 2. [`enhance_contrast`]: along the database axis, `E[q, j] = (M[q, j] − μ) / σ` with μ, σ
//!    (σ with `ddof = 1`, as MATLAB's `std`) over `M[q, j − R/2 ..= j + R/2]` clipped to the
//!    matrix; then the global minimum is subtracted (`E −= min E`). A window with σ = 0 (all
//!    values equal) gives 0 instead of OpenSeqSLAM's NaN.
//! 3. [`search`]: for query `q` the trajectory covers the query frames `c0 ..= c0 + ds`
//!    (`ds + 1` frames): `c0 = q − ⌊ds/2⌋` (centred, OpenSeqSLAM's code) or `c0 = q − ds`
//!    (causal, the SeqSLAM paper's text). For a database start `s` and velocity `v` its score
//!    is `Σ_k E[c0 + k, s + ⌊k·v⌋]` (offsets computed in `f64` exactly as MATLAB's
//!    `floor((0:ds) .* v)`); a trajectory that leaves the database scores +∞ (OpenSeqSLAM's
//!    extra row of `inf`). `score(s) = min_v`, the best start `s*` is the first minimum, the
//!    match is `s* + (q − c0)` (OpenSeqSLAM's `min_idx + ds/2`, clamped to `D − 1`), and the
//!    uniqueness ratio is `score(s*) / min{score(s) : |s − s*| > ⌊Rwindow/2⌋}` — in [0, 1],
//!    lower is more distinctive; 0 when no finite competitor exists, 1 when both are 0.
//!
//! OpenSeqSLAM's default velocities are the integer moves `vmin·ds ..= vmax·ds` divided by
//! `ds` ([`velocities`] with `v_step = None`); OpenSeqSLAM2 steps `v` by `v_step` instead.
//! OpenSeqSLAM rounds an odd `ds` up to even; here `ds` is used as given (the trajectory
//! has `ds + 1` frames, `⌊ds/2⌋` before the query in the centred window).
//!
//! # One frame at a time
//! [`search_last`] is the causal search of the newest query frame of a live stream: from the
//! last `ds + 1` rows of `E` (fewer at the start of the stream) it finds that frame's match,
//! score, ratio and score row in O(ds · V · D) work, through the same kernel as [`search`];
//! the result equals row `t` of `search` with `window = Causal`, `border = Truncate` on the
//! whole matrix bit for bit (`seqslam/step.rs`).
//!
//! # Border queries
//! Queries whose window does not fit into `0..Q` (the first `⌊ds/2⌋` and last `⌈ds/2⌉`
//! centred, the first `ds` causal) are OpenSeqSLAM's NaN rows. [`Border::Truncate`] (the
//! default) clips their window to the available frames, so every query gets a finite match,
//! score and ratio from a shorter sequence; [`Border::Skip`] marks them invalid
//! (`valid = false`, `best_index = −1`, score and ratio +∞) for the caller to leave out.
//!
//! # Kernel
//! The trajectories of all velocities form a trie over `k` (for ds = 10 and v = 0.8 … 1.2
//! they share their first offsets); the minimum over velocities distributes over a shared
//! prefix, so every trie edge is added once and a minimum is taken only where trajectories
//! part. Runs of diagonal steps are read from diagonal blocks `G_m[r, s] = Σ_{t<m}
//! E[r + t, s + t]` built once per band of 32 queries and strip of 256 starts, so the band's
//! queries share them; the block lengths are chosen per program from its run lengths, and a
//! short shared prefix is moved into the subtrees where their runs then merge into longer
//! blocks (for OpenSeqSLAM's defaults, blocks of 1 and 5: 10 terms and 4 minima per (query,
//! start) instead of 55 additions and 4 minima); two sibling leaves that read one block at
//! adjacent offsets are loaded once and shifted by a lane in registers (AVX-512). The trie is evaluated query by query on 128 starts at a time
//! (AVX-512; 32 with AVX2), its leaf chains summed in registers, inner nodes kept in a few
//! L1-resident slots. The best start and the uniqueness ratio come from per-strip minima,
//! so only the strips around the best start are rescanned, and the input is checked for
//! NaN/Inf while the bands copy it (no separate pass). Sums are `f32` in a fixed order per
//! entry (not `k = 0, 1, …` but the trie's), so results do not depend on the SIMD width or
//! the number of threads; they equal the direct sums to float32 rounding (~1e-6 relative).
//!
//! # Code
//! `seqslam/sad.rs` (the difference matrix), `seqslam/contrast.rs` (the enhancement and the
//! NaN/Inf scans), `seqslam/program.rs` (the trajectory trie as a program of terms and nodes),
//! `seqslam/kernel.rs` (the SIMD band kernel), `seqslam/step.rs` (the one-frame search), this
//! file (options, validation and the search driver), `seqslam/tests.rs`.

use ndarray::{ArrayView2, ArrayViewMut2, Axis};
use rayon::prelude::*;

use crate::error::{named_options, GanlocError, Result};
use crate::parallel::Threads;
use crate::simd::Isa;

mod contrast;
mod kernel;
mod program;
mod sad;
mod step;
#[cfg(test)]
mod tests;

pub use contrast::enhance_contrast;
pub use sad::{sad_matrix, SadPixel};
pub use step::{search_last, SearchLast};

use contrast::any_non_finite;
use kernel::{min16, score_band, Band, BandBufs};
use program::{Program, BAND, ROUND_UNITS, TILE};

// ----------------------------------------------------------------------------------------
// Sequence search
// ----------------------------------------------------------------------------------------

/// Which query frames a trajectory covers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SeqWindow {
    /// `q − ⌊ds/2⌋ ..= q + ⌈ds/2⌉` (OpenSeqSLAM's code).
    Centred,
    /// `q − ds ..= q` (the SeqSLAM paper's text; online use).
    Causal,
}

named_options!(SeqWindow, "window", { "centred" | "centered" => Centred, "causal" => Causal });

/// What to do with queries whose window does not fit into the query sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Border {
    /// Clip the window to the available frames (a shorter trajectory).
    Truncate,
    /// Mark the query invalid.
    Skip,
}

named_options!(Border, "border", { "truncate" => Truncate, "skip" => Skip });

/// Sequence-search options. OpenSeqSLAM's defaults: `ds = 10`, velocities
/// `velocities(10, 0.8, 1.2, None)` (0.8, 0.9, …, 1.2), `r_window = 10`, centred.
#[derive(Clone, Debug, PartialEq)]
pub struct SearchParams {
    /// Sequence length: a trajectory has `ds + 1` frames.
    pub ds: usize,
    /// Velocities (database frames per query frame), each finite and ≥ 0.
    pub velocities: Vec<f64>,
    /// Window placement.
    pub window: SeqWindow,
    /// Starts within `±⌊r_window/2⌋` of the best are excluded from the uniqueness ratio.
    pub r_window: usize,
    /// Border-query handling.
    pub border: Border,
}

impl Default for SearchParams {
    fn default() -> Self {
        Self {
            ds: 10,
            velocities: vec![0.8, 0.9, 1.0, 1.1, 1.2],
            window: SeqWindow::Centred,
            r_window: 10,
            border: Border::Truncate,
        }
    }
}

/// The velocities OpenSeqSLAM searches: with `v_step = None` the integer moves
/// `m = vmin·ds, vmin·ds + 1, … ≤ vmax·ds` divided by `ds` (MATLAB's `move_min:move_max`,
/// with a 1e-9 tolerance on the last step); with `Some(step)` the values `vmin + i·step ≤
/// vmax` (OpenSeqSLAM2's `v_step`).
///
/// # Errors
/// [`GanlocError::Parameter`] for non-finite or negative `vmin`, `vmax < vmin`, `ds = 0`
/// with `v_step = None`, a step ≤ 0, or more than 10,000 velocities.
pub fn velocities(ds: usize, vmin: f64, vmax: f64, v_step: Option<f64>) -> Result<Vec<f64>> {
    if !(vmin.is_finite() && vmin >= 0.0) {
        return Err(GanlocError::parameter("vmin", format!("must be finite and >= 0, got {vmin}")));
    }
    if !(vmax.is_finite() && vmax >= vmin) {
        return Err(GanlocError::parameter("vmax", format!("must be finite and >= vmin ({vmin}), got {vmax}")));
    }
    let (start, step, span) = match v_step {
        None => {
            if ds == 0 {
                return Err(GanlocError::parameter("ds", "must be >= 1 for integer-move velocities, got 0"));
            }
            let d = ds as f64;
            (vmin * d, 1.0, vmax * d - vmin * d)
        }
        Some(st) => {
            if !(st.is_finite() && st > 0.0) {
                return Err(GanlocError::parameter("v_step", format!("must be finite and > 0, got {st}")));
            }
            (vmin, st, vmax - vmin)
        }
    };
    let n = (span / step + 1e-9).floor() + 1.0;
    if n > 10_000.0 {
        return Err(GanlocError::parameter("v_step", format!("gives {n} velocities (at most 10000)")));
    }
    let n = n as usize;
    Ok(match v_step {
        None => (0..n).map(|i| (start + i as f64) / ds as f64).collect(),
        Some(_) => (0..n).map(|i| start + i as f64 * step).collect(),
    })
}

/// Per-query output of [`search`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SearchResult {
    /// Matched database index (`−1` for an invalid query).
    pub best_index: Vec<i64>,
    /// Best trajectory start `s*` (`−1` for an invalid query).
    pub best_start: Vec<i64>,
    /// Index into the velocity list of the best trajectory (`−1` for an invalid query).
    pub best_velocity: Vec<i64>,
    /// Best trajectory score (sum of enhanced differences, lower = better; +∞ if invalid).
    pub best_score: Vec<f32>,
    /// Uniqueness ratio in [0, 1], lower = more distinctive (+∞ if invalid).
    pub ratio: Vec<f32>,
    /// Whether the query got a match.
    pub valid: Vec<bool>,
    /// Number of query frames in the query's trajectory (`ds + 1` unless truncated; 0 if invalid).
    pub length: Vec<u32>,
}

/// The first minimum of a score row, its value and its uniqueness ratio (`None` if the row
/// is all +∞), from the row and its strip minima (`strip_min[t]` = minimum of
/// `score[t * TILE..(t + 1) * TILE]`): only the strips that hold the best start or the
/// border of its exclusion window are scanned.
fn best_and_ratio(score: &[f32], strip_min: &[f32], half: usize) -> Option<(usize, f32, f32)> {
    let best = min16(strip_min);
    if best == f32::INFINITY {
        return None;
    }
    let n = score.len();
    let t = strip_min.iter().position(|&v| v == best)?;
    let strip = &score[t * TILE..((t + 1) * TILE).min(n)];
    let sb = t * TILE + strip.iter().position(|&v| v == best)?;
    let lo = sb.saturating_sub(half);
    let hi = (sb + half).min(n - 1);
    let mut second = f32::INFINITY;
    for (t, &m) in strip_min.iter().enumerate() {
        let (a, b) = (t * TILE, ((t + 1) * TILE).min(n) - 1);
        if b < lo || a > hi {
            second = second.min(m);
        } else if a < lo || b > hi {
            second = second.min(min16(&score[a..lo.max(a)])).min(min16(&score[(hi + 1).min(b + 1)..=b]));
        }
    }
    let ratio = if second == f32::INFINITY {
        0.0
    } else if second == 0.0 {
        1.0
    } else {
        best / second
    };
    Some((sb, best, ratio))
}

/// The score row of a query aligned with its match (`search`'s `scores` row): `score(j −
/// shift)` at database index `j`, +∞ for `j < shift`.
fn aligned(score: &[f32], shift: usize) -> impl Iterator<Item = f32> + '_ {
    (0..score.len()).map(move |j| if j >= shift { score[j - shift] } else { f32::INFINITY })
}

/// The velocity (index into `offs`) of the best start `sb`: the first whose own sum
/// `Σ_k rows[k, sb + offs[v][k]]` (in `k` order) is smallest, over the velocities whose
/// trajectory of `l` frames fits into the `nd` columns; `rows` holds the trajectory's rows
/// (row-major, `nd` columns) from its first frame on.
fn best_velocity(rows: &[f32], nd: usize, l: usize, offs: &[Vec<usize>], sb: usize) -> usize {
    let mut bv = 0usize;
    let mut bvs = f32::INFINITY;
    for (vi, off) in offs.iter().enumerate() {
        if off[l - 1] + sb < nd {
            let v: f32 = (0..l).fold(0f32, |acc, k| acc + rows[k * nd + off[k] + sb]);
            if v < bvs {
                bvs = v;
                bv = vi;
            }
        }
    }
    bv
}

/// The first non-finite entry of rows `a..b` of a row-major matrix with `d` columns, as
/// `(row, column, value)`.
fn first_non_finite_rows(isa: Isa, flat: &[f32], d: usize, a: usize, b: usize) -> Option<(usize, usize, f32)> {
    let rows = &flat[a * d..b * d];
    if !any_non_finite(isa, rows) {
        return None;
    }
    let at = rows.iter().position(|v| !v.is_finite())?;
    Some((a + at / d, at % d, rows[at]))
}

/// The query frames `(c0, c1)` of query `q`'s trajectory, or `None` when it is skipped.
fn window_of(q: usize, nq: usize, p: &SearchParams) -> Option<(usize, usize)> {
    let (back, fwd) = match p.window {
        SeqWindow::Centred => (p.ds / 2, p.ds - p.ds / 2),
        SeqWindow::Causal => (p.ds, 0),
    };
    let full = q >= back && q + fwd < nq;
    match (full, p.border) {
        (true, _) => Some((q - back, q + fwd)),
        (false, Border::Skip) => None,
        (false, Border::Truncate) => Some((q.saturating_sub(back), (q + fwd).min(nq - 1))),
    }
}

/// Validates the search options against a (Q, D) matrix (named `arg` in errors); returns the
/// offset table `offs[v][k] = ⌊k·v⌋` for `k = 0..=ds`.
fn check_search(nq: usize, nd: usize, p: &SearchParams, arg: &'static str) -> Result<Vec<Vec<usize>>> {
    if p.velocities.is_empty() {
        return Err(GanlocError::parameter("velocities", "must not be empty"));
    }
    if p.velocities.len() > u16::MAX as usize {
        return Err(GanlocError::parameter(
            "velocities",
            format!("at most {} velocities, got {}", u16::MAX, p.velocities.len()),
        ));
    }
    if let Some(v) = p.velocities.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
        return Err(GanlocError::parameter("velocities", format!("must be finite and >= 0, got {v}")));
    }
    if p.ds > 100_000 {
        return Err(GanlocError::parameter("ds", format!("must be <= 100000, got {}", p.ds)));
    }
    let offs: Vec<Vec<usize>> = p
        .velocities
        .iter()
        .map(|&v| (0..=p.ds).map(|k| ((k as f64) * v).floor().min(usize::MAX as f64 / 4.0) as usize).collect())
        .collect();
    if nq > 0 && nd > 0 {
        // The longest trajectory any query uses must fit into the database for some velocity.
        let lmax = match p.border {
            Border::Truncate => (p.ds + 1).min(nq),
            Border::Skip => p.ds + 1,
        };
        let shortest = offs.iter().map(|o| o[lmax - 1]).min().unwrap_or(usize::MAX);
        if shortest >= nd && !(p.border == Border::Skip && lmax > nq) {
            return Err(GanlocError::shape(
                arg,
                format!(
                    "the database axis has {nd} images but the shortest trajectory ({lmax} frames at velocity {}) spans {}",
                    p.velocities.iter().cloned().fold(f64::INFINITY, f64::min),
                    shortest + 1
                ),
            ));
        }
    }
    Ok(offs)
}

/// SeqSLAM's trajectory search over an enhanced (Q, D) difference matrix `dd` (see the
/// module docs for the exact definitions and the border rule).
///
/// When `scores` is given (shape (Q, D)) it receives the sequence score of every query and
/// database index, aligned like `best_index`: `scores[q, j] = score_q(j − (q − c0))`, +∞
/// where no trajectory fits (starts before 0 or running off the database; whole rows of
/// skipped queries). `keep_going` is called on the calling thread between blocks of
/// queries; `false` stops with [`GanlocError::Interrupted`].
///
/// # Errors
/// [`GanlocError::Parameter`] for invalid options or a `threads` that [`crate::parallel::Threads::new`] rejects,
/// [`GanlocError::Shape`] for a `scores` of the wrong shape or a database shorter than every
/// trajectory, [`GanlocError::NonFinite`] for NaN/Inf in `dd`.
pub fn search(
    dd: ArrayView2<'_, f32>,
    p: &SearchParams,
    threads: Option<usize>,
    scores: Option<ArrayViewMut2<'_, f32>>,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<SearchResult> {
    let (nq, nd) = dd.dim();
    let offs = check_search(nq, nd, p, "diff")?;
    if let Some(s) = &scores {
        if s.dim() != (nq, nd) {
            return Err(GanlocError::shape("scores", format!("must have shape ({nq}, {nd}), got {:?}", s.dim())));
        }
    }
    let pool = Threads::new(threads)?;
    let mut res = SearchResult {
        best_index: vec![-1; nq],
        best_start: vec![-1; nq],
        best_velocity: vec![-1; nq],
        best_score: vec![f32::INFINITY; nq],
        ratio: vec![f32::INFINITY; nq],
        valid: vec![false; nq],
        length: vec![0; nq],
    };
    if nq == 0 || nd == 0 {
        return Ok(res);
    }
    let dd = dd.as_standard_layout();
    let flat = dd.as_slice().ok_or_else(|| GanlocError::shape("diff", "internal: not contiguous"))?;
    let isa = Isa::detect();
    let half = p.r_window / 2;
    // One program per trajectory length, over the velocities whose trajectory fits into the
    // database (the others score +∞ everywhere; leaving them out bounds the strip width).
    let programs: Vec<Option<Program>> = (1..=p.ds + 1)
        .map(|l| {
            let fit: Vec<Vec<usize>> = offs.iter().filter(|o| o[l - 1] < nd).cloned().collect();
            (!fit.is_empty()).then(|| Program::compile(&fit, l))
        })
        .collect();
    // Work units: runs of up to BAND queries with complete windows (they share rows), and
    // each border query on its own.
    let mut units: Vec<(usize, usize)> = Vec::new();
    let mut q = 0;
    while q < nq {
        let full = window_of(q, nq, p).is_some_and(|(a, b)| b - a == p.ds);
        let mut e = q + 1;
        if full {
            while e < nq && e - q < BAND && window_of(e, nq, p).is_some_and(|(a, b)| b - a == p.ds) {
                e += 1;
            }
        }
        units.push((q, e));
        q = e;
    }
    let mut views: Vec<Option<ArrayViewMut2<'_, f32>>> = Vec::with_capacity(units.len());
    match scores {
        Some(mut rest) => {
            for &(a, b) in &units {
                let (head, tail) = rest.split_at(Axis(0), b - a);
                views.push(Some(head));
                rest = tail;
            }
        }
        None => views.extend(units.iter().map(|_| None)),
    }
    type Row = (i64, i64, i64, f32, f32, bool, u32);
    const INVALID: Row = (-1, -1, -1, f32::INFINITY, f32::INFINITY, false, 0);
    type Bad = Option<(usize, usize, f32)>;
    let nstrips = nd.div_ceil(TILE);
    let work =
        |bufs: &mut BandBufs, (a, b): (usize, usize), sc: &mut Option<ArrayViewMut2<'_, f32>>| -> (Vec<Row>, Bad) {
            // Every row belongs to exactly one unit; the unit checks its own rows, which its
            // band has just read (they are in cache).
            let finish = |out: Vec<Row>, checked: bool| {
                let bad = if checked { None } else { first_non_finite_rows(isa, flat, nd, a, b) };
                (out, bad)
            };
            let wins: Vec<Option<(usize, usize)>> =
                (a..b).map(|q| window_of(q, nq, p).filter(|&(c0, c1)| programs[c1 - c0].is_some())).collect();
            let mut out = Vec::with_capacity(b - a);
            let used: Vec<(usize, usize)> = wins.iter().flatten().copied().collect();
            // A unit is a run of queries with complete windows (consecutive first rows, one
            // program) or a single query.
            let (Some(&(lo, c1)), Some(program)) =
                (used.first(), used.first().and_then(|&(c0, c1)| programs[c1 - c0].as_ref()))
            else {
                if let Some(s) = sc.as_mut() {
                    s.fill(f32::INFINITY);
                }
                out.resize(b - a, INVALID);
                return finish(out, false);
            };
            let band = Band { lo, nrows: c1 - lo + used.len(), nqb: used.len(), program, check: a..b, stride: nd };
            score_band(isa, flat, nd, &band, bufs);
            if bufs.bad {
                return finish(out, false);
            }
            let mut next = 0;
            for (i, win) in wins.iter().enumerate() {
                let qq = a + i;
                let Some((c0, c1)) = *win else {
                    if let Some(s) = sc.as_mut() {
                        s.row_mut(i).fill(f32::INFINITY);
                    }
                    out.push(INVALID);
                    continue;
                };
                let score = bufs.score_row(next, nd);
                let smin = &bufs.strip_min[next * nstrips..(next + 1) * nstrips];
                next += 1;
                let l = c1 - c0 + 1;
                let shift = qq - c0;
                if let Some(s) = sc.as_mut() {
                    for (dst, v) in s.row_mut(i).iter_mut().zip(aligned(score, shift)) {
                        *dst = v;
                    }
                }
                let Some((sb, best, ratio)) = best_and_ratio(score, smin, half) else {
                    out.push(INVALID);
                    continue;
                };
                let bv = best_velocity(&flat[c0 * nd..], nd, l, &offs, sb);
                let idx = (sb + shift).min(nd - 1);
                out.push((idx as i64, sb as i64, bv as i64, best, ratio, true, l as u32));
            }
            finish(out, true)
        };
    // Rounds of up to ROUND_UNITS units (one parallel pass each, work-stealing inside), with
    // an interruption check between rounds. The input is checked for NaN/Inf inside the
    // units (one pass over cached rows instead of a separate pass over the matrix); the
    // first bad entry stops the search after its round.
    let mut rows: Vec<Row> = Vec::with_capacity(nq);
    let mut u0 = 0;
    while u0 < units.len() {
        let u1 = (u0 + ROUND_UNITS).min(units.len());
        let part: Vec<(Vec<Row>, Bad)> = pool.install(|| {
            units[u0..u1]
                .par_iter()
                .zip(views[u0..u1].par_iter_mut())
                .map_init(BandBufs::default, |bufs, (&u, sc)| work(bufs, u, sc))
                .collect()
        });
        if let Some((r, c, v)) = part.iter().find_map(|x| x.1) {
            return Err(GanlocError::non_finite(
                "diff",
                format!("contains non-finite values (first: {v} at [{r}, {c}])"),
            ));
        }
        rows.extend(part.into_iter().flat_map(|x| x.0));
        if !keep_going() {
            return Err(GanlocError::Interrupted);
        }
        u0 = u1;
    }
    for (q, (i, s, v, sc, r, ok, l)) in rows.into_iter().enumerate() {
        res.best_index[q] = i;
        res.best_start[q] = s;
        res.best_velocity[q] = v;
        res.best_score[q] = sc;
        res.ratio[q] = r;
        res.valid[q] = ok;
        res.length[q] = l;
    }
    Ok(res)
}
