//! The pair kernels: for one query and one group of 16 database maps, the mean SSIM of
//! every pair, in the plain or the difference form (see the module docs).

use std::sync::atomic::{AtomicBool, Ordering};

use crate::simd::{simd_dispatch, Lane, Simd};
use crate::simd::{Isa, LANES};

use super::pack::{Geom, PackedGroup, PackedQuery};

/// Per-call constants of the kernel.
pub(super) struct KernelConsts<'a> {
    /// Difference-form coefficients of the passes (see [`diff_coefficients`]).
    pub(super) coef: &'a [f32],
    /// Weights of the plain kernel's passes.
    pub(super) w: &'a [f32],
    /// Pairs up to this risk product take the plain kernel ([`risk_max`]).
    pub(super) risk_max: f64,
    pub(super) c1: f32,
    pub(super) c2: f32,
    pub(super) inv_area: f64,
}

/// Output columns computed together: independent FMA chains hide the FMA latency.
pub(super) const CB: usize = 8;

/// `Σ_{k ≥ SKIP} w[k] src[at(k) + c + j]` for the `N` outputs `j` starting at column `c`:
/// every filter pass of both kernels, in one loop (`at` is `|k| k` along a row, the ring
/// slots `|k| offs[k]` down a column).
#[inline(always)]
pub(super) fn weighted<const N: usize, const SKIP: usize, V: Simd>(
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
pub(super) fn taps<const N: usize, V: Simd>(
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
pub(super) fn ssim_pixel<V: Simd>(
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

/// The vertical pass of output row `o` fused with the SSIM formula, added to the per-lane
/// sums `total` (in `f64`) of one unit: `block(c)` gives the cross terms `w * (a'b')` of the
/// [`CB`] outputs from column `c` (the kernel's vertical pass), `one(c)` that of output `c`
/// alone. The pixels alternate between two accumulators (independent `div_add` chains).
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn add_row<V: Simd>(
    t: V::Token,
    o: usize,
    q: &PackedQuery,
    grp: &PackedGroup,
    g: Geom,
    kc: &KernelConsts<'_>,
    mean_b: V,
    total: &mut [f64; LANES],
    block: impl Fn(usize) -> [V; CB],
    one: impl Fn(usize) -> [V; 1],
) {
    let wo = g.wo;
    let qpx = &q.px[o * wo..(o + 1) * wo];
    let gst = &grp.st[o * wo..(o + 1) * wo];
    let mut row_acc = [V::splat(t, 0.0); 2];
    let mut c = 0;
    for (qb, gb) in qpx.as_chunks::<CB>().0.iter().zip(gst.as_chunks::<CB>().0) {
        for (j, vj) in block(c).into_iter().enumerate() {
            row_acc[j % 2] = ssim_pixel(t, vj, &qb[j], &gb[j], mean_b, kc, row_acc[j % 2]);
        }
        c += CB;
    }
    while c < wo {
        let [v] = one(c);
        row_acc[0] = ssim_pixel(t, v, &qpx[c], &gst[c], mean_b, kc, row_acc[0]);
        c += 1;
    }
    let mut lanes = [0.0f32; LANES];
    row_acc[0].add(row_acc[1]).store(&mut lanes);
    for l in 0..LANES {
        total[l] += f64::from(lanes[l]);
    }
}

/// The mean SSIM per lane of one unit, from its per-lane sums over the valid pixels.
#[inline(always)]
fn lane_means(total: &[f64; LANES], kc: &KernelConsts<'_>) -> Lane {
    std::array::from_fn(|l| (total[l] * kc.inv_area) as f32)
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
pub(super) fn unit<const W: usize, V: Simd>(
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
        add_row::<V>(
            t,
            o,
            q,
            grp,
            g,
            kc,
            mean_b,
            &mut total,
            |c| taps::<CB, V>(t, coef, rows, |m| offs[m], c, centre),
            |c| taps::<1, V>(t, coef, rows, |m| offs[m], c, centre),
        );
    }
    lane_means(&total, kc)
}

/// The scores of the queries `qs` against one group, one [`Lane`] per query; fewer when
/// `stop` was set (checked before every query).
#[inline(always)]
pub(super) fn run_task<V: Simd, const W: usize>(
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
pub(super) fn unit_plain<const W: usize, V: Simd>(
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
        add_row::<V>(
            t,
            o,
            q,
            grp,
            g,
            kc,
            mean_b,
            &mut total,
            |c| weighted::<CB, 0, V>(t, w, rows, |k| offs[k], c),
            |c| weighted::<1, 0, V>(t, w, rows, |k| offs[k], c),
        );
    }
    lane_means(&total, kc)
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
pub(super) fn run_units(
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
