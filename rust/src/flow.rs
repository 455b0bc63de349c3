//! Naseer-style network-flow data association, solved exactly by dynamic programming.
//!
//! # The graph (Naseer, Spinello, Burgard, Stachniss, AAAI 2014; T-RO 2018)
//! For a (Q, D) cost matrix `c` (Naseer: `c = 1 / cosine similarity`):
//! * a *match* node `(i, j)` ("query `i` is database image `j`") and a *hidden* node
//!   `h(i, j)` ("query `i` matches nothing; the sequence is near database image `j`") for
//!   every query `i` and database index `j`;
//! * the source feeds every node of query 0; every node of query `Q − 1` drains into the
//!   sink (cost 0);
//! * each node of query `i` (match or hidden) has an edge to the match and the hidden node
//!   of `(i + 1, j + d)` for `d = 0, 1, …, K` (fan-out `K`: `K + 1` successors per kind,
//!   clipped at `D − 1`);
//! * an edge into match node `(i, j)` costs `c[i, j]`, an edge into a hidden node costs `W`.
//!
//! One unit of min-cost flow from source to sink is a shortest source–sink path. The graph
//! is a DAG layered by query, and the cost of entering query `i` at index `j` is
//! `min(c[i, j], W)` whichever predecessor is used, so the shortest path is the dynamic
//! programme `T[0, j] = min(c[0, j], W)`,
//! `T[i, j] = min(c[i, j], W) + min_{j − K ≤ j' ≤ j} T[i − 1, j']`, with the path's node at
//! query `i` a match iff `c[i, j] ≤ W` (ties go to the match). `O(Q·D)` time (a sliding
//! window minimum), `Q·D` bytes for the back pointers.
//!
//! Ties between equal-cost predecessors go to the largest `j'` (the smallest step), and the
//! path ends at the first minimum of the last row; the result is deterministic.

use ndarray::ArrayView2;

use crate::error::{GanlocError, Result};

/// The shortest path through the data-association graph.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FlowPath {
    /// Database index of the path at each query, shape (Q,).
    pub index: Vec<i64>,
    /// Whether the path uses the match node (true) or the hidden node (false), shape (Q,).
    pub matched: Vec<bool>,
    /// Cost of the node used at each query (`c[i, index[i]]` or `W`), shape (Q,).
    pub node_cost: Vec<f64>,
    /// Total cost of the path (the min-cost-flow value).
    pub total_cost: f64,
}

/// Fan-outs up to this use a direct window scan; larger ones a monotone deque.
const SMALL_FAN_OUT: usize = 12;

/// The largest fan-out (back pointers are stored as `u8`).
pub const MAX_FAN_OUT: usize = 255;

/// Solves the data association exactly (see the module docs).
///
/// `cost`: (Q, D), finite; `fan_out`: `K` in 0..=255; `hidden_cost`: `W`, finite. Costs are
/// added in `f64`. `keep_going` is called every 256 queries; `false` stops with
/// [`GanlocError::Interrupted`].
///
/// # Errors
/// [`GanlocError::Parameter`] for `fan_out > 255` or a non-finite `hidden_cost`,
/// [`GanlocError::NonFinite`] for NaN/Inf costs, [`GanlocError::Shape`] for `D = 0` with
/// `Q > 0`.
pub fn flow_match(
    cost: ArrayView2<'_, f32>,
    fan_out: usize,
    hidden_cost: f64,
    keep_going: &mut dyn FnMut() -> bool,
) -> Result<FlowPath> {
    if fan_out > MAX_FAN_OUT {
        return Err(GanlocError::parameter("fan_out", format!("must be <= {MAX_FAN_OUT}, got {fan_out}")));
    }
    if !hidden_cost.is_finite() {
        return Err(GanlocError::parameter("hidden_cost", format!("must be finite, got {hidden_cost}")));
    }
    let (nq, nd) = cost.dim();
    if nq == 0 {
        return Ok(FlowPath::default());
    }
    if nd == 0 {
        return Err(GanlocError::shape("cost", format!("needs at least one database column, got shape ({nq}, 0)")));
    }
    if let Some(((r, c), v)) = cost.indexed_iter().find(|(_, v)| !v.is_finite()) {
        return Err(GanlocError::non_finite("cost", format!("contains non-finite values (first: {v} at [{r}, {c}])")));
    }
    let w = hidden_cost;
    let k = fan_out;
    let mut back = vec![0u8; nq * nd];
    let mut prev: Vec<f64> = cost.row(0).iter().map(|&c| (c as f64).min(w)).collect();
    let mut cur = vec![0f64; nd];
    // Monotone deque of indices into `prev` for the window [j - K, j] (large K only).
    let mut dq: std::collections::VecDeque<usize> = std::collections::VecDeque::with_capacity(k + 2);
    for i in 1..nq {
        let row = cost.row(i);
        let bp = &mut back[i * nd..(i + 1) * nd];
        if k <= SMALL_FAN_OUT {
            // Direct scan from j' = j down to j - K; strict `<` keeps the largest j' on ties.
            for j in 0..nd {
                let lo = j.saturating_sub(k);
                let (mut best, mut bv) = (j, prev[j]);
                for jj in (lo..j).rev() {
                    let v = prev[jj];
                    let better = v < bv;
                    bv = if better { v } else { bv };
                    best = if better { jj } else { best };
                }
                bp[j] = (j - best) as u8;
                cur[j] = (row[j] as f64).min(w) + bv;
            }
        } else {
            dq.clear();
            for j in 0..nd {
                // Ties: pop equal values so the most recent (largest j') wins.
                while dq.back().is_some_and(|&b| prev[b] >= prev[j]) {
                    dq.pop_back();
                }
                dq.push_back(j);
                while dq.front().is_some_and(|&f| f + k < j) {
                    dq.pop_front();
                }
                let best = dq.front().copied().unwrap_or(j);
                bp[j] = (j - best) as u8;
                cur[j] = (row[j] as f64).min(w) + prev[best];
            }
        }
        std::mem::swap(&mut prev, &mut cur);
        if i % 256 == 0 && !keep_going() {
            return Err(GanlocError::Interrupted);
        }
    }
    let (mut j, total) =
        prev.iter().enumerate().fold((0usize, f64::INFINITY), |a, (j, &v)| if v < a.1 { (j, v) } else { a });
    let mut path =
        FlowPath { index: vec![0; nq], matched: vec![false; nq], node_cost: vec![0.0; nq], total_cost: total };
    for i in (0..nq).rev() {
        let c = cost[[i, j]] as f64;
        path.index[i] = j as i64;
        path.matched[i] = c <= w;
        path.node_cost[i] = c.min(w);
        if i > 0 {
            j -= back[i * nd + j] as usize;
        }
    }
    Ok(path)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::needless_range_loop)]
mod tests {
    use super::*;
    use ndarray::Array2;

    fn rand2(q: usize, d: usize, seed: u64) -> Array2<f32> {
        let mut r = crate::testing::xorshift(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        Array2::from_shape_fn((q, d), |_| ((r() >> 40) % 1000) as f32 / 100.0)
    }

    /// Every path by exhaustive enumeration (tiny sizes only).
    fn brute(c: &Array2<f32>, k: usize, w: f64) -> f64 {
        let (nq, nd) = c.dim();
        fn rec(c: &Array2<f32>, k: usize, w: f64, i: usize, j: usize, acc: f64, best: &mut f64) {
            let acc = acc + (c[[i, j]] as f64).min(w);
            if i + 1 == c.dim().0 {
                *best = best.min(acc);
                return;
            }
            for d in 0..=k {
                if j + d < c.dim().1 {
                    rec(c, k, w, i + 1, j + d, acc, best);
                }
            }
        }
        let mut best = f64::INFINITY;
        for j in 0..nd {
            rec(c, k, w, 0, j, 0.0, &mut best);
        }
        let _ = nq;
        best
    }

    #[test]
    fn dp_equals_exhaustive_search() {
        for seed in 0..30 {
            let c = rand2(5, 6, seed);
            for (k, w) in [(0, 100.0), (1, 4.0), (2, 2.5), (5, 0.5)] {
                let p = flow_match(c.view(), k, w, &mut || true).unwrap();
                assert!((p.total_cost - brute(&c, k, w)).abs() < 1e-9, "seed {seed} k {k}");
                // The path is valid and its cost adds up.
                let mut tot = 0.0;
                for i in 0..5 {
                    let j = p.index[i] as usize;
                    tot += p.node_cost[i];
                    assert_eq!(p.matched[i], (c[[i, j]] as f64) <= w);
                    if i > 0 {
                        let d = p.index[i] - p.index[i - 1];
                        assert!((0..=k as i64).contains(&d));
                    }
                }
                assert!((tot - p.total_cost).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn direct_scan_and_deque_agree() {
        // K = 12 uses the scan, K = 13 the deque; with K >= D - 1 both reduce to the same problem.
        let c = rand2(9, 12, 77);
        let a = flow_match(c.view(), 12, 3.0, &mut || true).unwrap();
        let b = flow_match(c.view(), 13, 3.0, &mut || true).unwrap();
        assert_eq!(a, b);
        for seed in 0..5 {
            let c = rand2(4, 30, seed);
            let p = flow_match(c.view(), 20, 2.0, &mut || true).unwrap();
            assert!((p.total_cost - brute(&c, 20, 2.0)).abs() < 1e-9, "seed {seed}");
        }
    }

    #[test]
    fn follows_a_planted_sequence_and_hides_outliers() {
        let mut c = Array2::<f32>::from_elem((20, 50), 10.0);
        for i in 0..20 {
            c[[i, 5 + 2 * i]] = 1.0;
        }
        c[[7, 19]] = 10.0; // an occlusion: no good match for query 7
        let p = flow_match(c.view(), 3, 4.0, &mut || true).unwrap();
        for i in 0..20 {
            // Query 7 is hidden: any position between its neighbours costs the same.
            if i == 7 {
                assert!((p.index[6]..=p.index[8]).contains(&p.index[7]));
            } else {
                assert_eq!(p.index[i], 5 + 2 * i as i64);
            }
            assert_eq!(p.matched[i], i != 7);
        }
        assert!((p.total_cost - (19.0 + 4.0)).abs() < 1e-9);
    }

    #[test]
    fn errors_and_edge_cases() {
        let c = rand2(3, 4, 1);
        assert!(flow_match(c.view(), 256, 1.0, &mut || true).is_err());
        assert!(flow_match(c.view(), 1, f64::NAN, &mut || true).is_err());
        let mut bad = c.clone();
        bad[[1, 1]] = f32::INFINITY;
        assert!(matches!(flow_match(bad.view(), 1, 1.0, &mut || true), Err(GanlocError::NonFinite { .. })));
        let e = Array2::<f32>::zeros((0, 4));
        assert_eq!(flow_match(e.view(), 1, 1.0, &mut || true).unwrap().index.len(), 0);
        let e = Array2::<f32>::zeros((2, 0));
        assert!(flow_match(e.view(), 1, 1.0, &mut || true).is_err());
        let one = Array2::<f32>::from_elem((1, 1), 2.0);
        let p = flow_match(one.view(), 0, 3.0, &mut || true).unwrap();
        assert_eq!((p.index[0], p.matched[0], p.total_cost), (0, true, 2.0));
    }
}
