//! The trajectory trie as a program: terms over diagonal blocks, inner nodes, block lengths
//! (see the kernel section of the module docs).

use std::ops::Range;

/// Queries scored together: they share the diagonal blocks of their rows.
pub(super) const BAND: usize = 32;
/// Units (bands) per parallel round; an interruption check follows each round.
pub(super) const ROUND_UNITS: usize = 256;
/// Database starts per strip: diagonal blocks are built strip by strip, and the minimum of
/// every strip is kept per query for the best-match search. 256 (with 128 starts per step)
/// measured fastest among 32–1024 on the development machine.
pub(super) const TILE: usize = 256;
/// Most diagonal-block lengths a program reads (`G_1` included).
pub(super) const MAX_BLOCKS: usize = 4;
/// Terms per (query, start) a block length must save to be built: building one costs about
/// as much as reading five or six more terms (measured on 3,576 × 3,576 before shared
/// prefixes were moved: blocks {1, 5} with 13 terms beat {1, 4, 5} with 10 and {1, 2, 4}
/// with 15).
pub(super) const MIN_BLOCK_SAVING: usize = 6;

/// One term of a trajectory sum: diagonal block `G_m` (`m = Program::blocks[lvl]`) at
/// trajectory frame `k` and database offset `o` (relative to the query's first row and the
/// start).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct Term {
    pub(super) lvl: u8,
    pub(super) k: u32,
    pub(super) o: u32,
}

/// An inner node of the trajectory trie:
/// `reg[dst] = min(reg[r] for r in regs, Σ leaf for leaf in leaves, pairs) + Σ own`, or
/// `Σ own` alone when the node has no children (a trie that is a single chain). Leaf chains
/// are summed on the fly and never stored. A pair `t` stands for two sibling leaves of one
/// term each, the same block and frame at offsets `o` and `o + 1`: `min(term t, term t one
/// column later)`, read once.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(super) struct Node {
    pub(super) dst: u16,
    pub(super) regs: Vec<u16>,
    pub(super) leaves: Vec<Range<usize>>,
    pub(super) pairs: Vec<usize>,
    pub(super) own: Range<usize>,
}

/// `min_v Σ_k E[row0 + k, s + ⌊k·v⌋]` for trajectories of `len` frames, as a program over
/// trie nodes.
///
/// The trajectories of all velocities form a trie over `k` (they share their first offsets);
/// the minimum over velocities distributes over a shared prefix, so each trie edge is added
/// once, and a minimum is taken only where trajectories part. Runs of diagonal steps (offset
/// +1 per frame) are read from precomputed diagonal blocks `G_m[r, s] = Σ_{t<m} E[r+t, s+t]`,
/// which the queries of a band share; the block lengths are chosen per program from the
/// lengths of its runs (for OpenSeqSLAM's defaults 1 and 5: 10 terms per start).
#[derive(Clone, Debug)]
pub(super) struct Program {
    pub(super) terms: Vec<Term>,
    /// Post-order: children before parents; the last node is the root.
    pub(super) nodes: Vec<Node>,
    pub(super) regs: usize,
    /// Block lengths, ascending; `blocks[0] = 1` (the matrix itself).
    pub(super) blocks: Vec<usize>,
    /// How block `l ≥ 1` is built: `G[l][r, c] = Σ (G[j][r + t, c + t] for (j, t) in
    /// recipe[l])`.
    pub(super) recipe: Vec<Vec<(usize, usize)>>,
    /// `split[m]`: the blocks (indices) a run of `m` steps is read as, in order.
    pub(super) split: Vec<Vec<usize>>,
    pub(super) max_off: usize,
}

/// For every run length `0..=n`, its split into the fewest blocks of `lens` (which holds
/// 1), larger blocks first.
pub(super) fn splits(lens: &[usize], n: usize) -> Vec<Vec<usize>> {
    let mut count = vec![0usize; n + 1];
    let mut first = vec![0usize; n + 1];
    for m in 1..=n {
        count[m] = usize::MAX;
        for (j, &l) in lens.iter().enumerate().rev() {
            if l <= m && count[m - l] + 1 < count[m] {
                count[m] = count[m - l] + 1;
                first[m] = j;
            }
        }
    }
    (0..=n)
        .map(|m| {
            let mut out = Vec::with_capacity(count[m]);
            let mut r = m;
            while r > 0 {
                out.push(first[r]);
                r -= lens[first[r]];
            }
            out
        })
        .collect()
}

/// The block lengths for a program whose chains hold runs of these lengths: greedily the
/// length that saves the most terms, while it saves at least [`MIN_BLOCK_SAVING`], up to
/// [`MAX_BLOCKS`] (candidates: the run lengths themselves and powers of two).
pub(super) fn choose_blocks(runs: &[usize]) -> Vec<usize> {
    let n = runs.iter().copied().max().unwrap_or(1);
    let total = |lens: &[usize]| -> usize {
        let sp = splits(lens, n);
        runs.iter().map(|&m| sp[m].len()).sum()
    };
    let mut distinct: Vec<usize> = runs.iter().copied().filter(|&m| m >= 2).collect();
    distinct.sort_unstable();
    distinct.dedup();
    let mut cand: Vec<usize> = distinct.into_iter().rev().take(64).collect();
    cand.extend((1..usize::BITS).map(|b| 1usize << b).take_while(|&m| m <= n));
    cand.sort_unstable();
    cand.dedup();
    let mut lens = vec![1usize];
    let mut cur = total(&lens);
    while lens.len() < MAX_BLOCKS {
        let best = cand
            .iter()
            .filter(|m| !lens.contains(m))
            .map(|&m| {
                let mut l = lens.clone();
                l.push(m);
                l.sort_unstable();
                (cur - total(&l).min(cur), m)
            })
            .max_by_key(|&(saving, m)| (saving, std::cmp::Reverse(m)));
        match best {
            Some((saving, m)) if saving >= MIN_BLOCK_SAVING => {
                lens.push(m);
                lens.sort_unstable();
                cur -= saving;
            }
            _ => break,
        }
    }
    lens
}

pub(super) struct TrieNode {
    k: usize,
    o: usize,
    children: Vec<usize>,
}

/// Lengths of the maximal runs of diagonal steps (offset +1 per frame) of a chain.
pub(super) fn run_lengths(chain: &[(usize, usize)]) -> Vec<usize> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < chain.len() {
        let mut j = i;
        while j + 1 < chain.len() && chain[j + 1].1 == chain[j].1 + 1 {
            j += 1;
        }
        out.push(j - i + 1);
        i = j + 1;
    }
    out
}

/// A maximal single-child chain of the trie and the chains that branch off its end.
pub(super) struct Chain {
    steps: Vec<(usize, usize)>,
    kids: Vec<usize>,
}

pub(super) enum Value {
    Leaf(Range<usize>),
    Reg(u16),
}

impl Program {
    pub(super) fn compile(offs: &[Vec<usize>], len: usize) -> Program {
        let mut nodes = vec![TrieNode { k: 0, o: 0, children: Vec::new() }];
        for off in offs {
            let mut cur = 0;
            for (k, &o) in off.iter().enumerate().take(len).skip(1) {
                let found = nodes[cur].children.iter().copied().find(|&c| nodes[c].o == o);
                cur = match found {
                    Some(c) => c,
                    None => {
                        nodes.push(TrieNode { k, o, children: Vec::new() });
                        let id = nodes.len() - 1;
                        nodes[cur].children.push(id);
                        id
                    }
                };
            }
        }
        // Chains in pre-order (a parent before its subtree, each subtree contiguous), built
        // with an explicit stack: a trie can be as deep as it has velocities.
        let mut chains: Vec<Chain> = Vec::new();
        let mut todo: Vec<(usize, Option<usize>)> = vec![(0, None)];
        while let Some((id, parent)) = todo.pop() {
            let mut steps = vec![(nodes[id].k, nodes[id].o)];
            let mut cur = id;
            while nodes[cur].children.len() == 1 {
                cur = nodes[cur].children[0];
                steps.push((nodes[cur].k, nodes[cur].o));
            }
            let me = chains.len();
            chains.push(Chain { steps, kids: Vec::new() });
            if let Some(pa) = parent {
                chains[pa].kids.push(me);
            }
            for &c in nodes[cur].children.iter().rev() {
                todo.push((c, Some(me)));
            }
        }
        let runs_of = |chains: &[Chain]| -> Vec<usize> { chains.iter().flat_map(|c| run_lengths(&c.steps)).collect() };
        let mut blocks = choose_blocks(&runs_of(&chains));
        // A shared prefix is read once, but it also ends its runs where the trajectories
        // part. Where moving a chain's steps into each of its children reads fewer blocks
        // in total (the children's runs then extend across the branch), do so; parents
        // first, then choose the blocks again for the new runs. For OpenSeqSLAM's defaults
        // this moves the first frame into both subtrees: 10 terms instead of 13.
        for _ in 0..2 {
            let split = splits(&blocks, len);
            let cost = |steps: &[(usize, usize)]| -> usize { run_lengths(steps).iter().map(|&m| split[m].len()).sum() };
            for ci in 0..chains.len() {
                if chains[ci].kids.is_empty() || chains[ci].steps.is_empty() {
                    continue;
                }
                let kids = chains[ci].kids.clone();
                let joined: Vec<Vec<(usize, usize)>> =
                    kids.iter().map(|&k| [&chains[ci].steps[..], &chains[k].steps[..]].concat()).collect();
                let before = cost(&chains[ci].steps) + kids.iter().map(|&k| cost(&chains[k].steps)).sum::<usize>();
                let after: usize = joined.iter().map(|j| cost(j)).sum();
                if after < before {
                    for (&k, j) in kids.iter().zip(joined) {
                        chains[k].steps = j;
                    }
                    chains[ci].steps.clear();
                }
            }
            blocks = choose_blocks(&runs_of(&chains));
        }
        let runs = runs_of(&chains);
        let split = splits(&blocks, runs.iter().copied().max().unwrap_or(1));
        let recipe: Vec<Vec<(usize, usize)>> = blocks
            .iter()
            .map(|&m| {
                if m == 1 {
                    return Vec::new();
                }
                let sp = splits(&blocks[..blocks.partition_point(|&l| l < m)], m);
                let mut t = 0;
                sp[m]
                    .iter()
                    .map(|&j| {
                        t += blocks[j];
                        (j, t - blocks[j])
                    })
                    .collect()
            })
            .collect();
        let mut p = Program {
            terms: Vec::new(),
            nodes: Vec::new(),
            regs: 0,
            blocks,
            recipe,
            split,
            max_off: offs.iter().map(|o| o[len - 1]).max().unwrap_or(0),
        };
        // Reverse pre-order is a post-order: every chain after all of its descendants.
        let mut value: Vec<Option<Value>> = (0..chains.len()).map(|_| None).collect();
        let mut free: Vec<u16> = Vec::new();
        for ci in (0..chains.len()).rev() {
            let kids: Vec<Value> = chains[ci].kids.iter().filter_map(|&c| value[c].take()).collect();
            let own = p.push_terms(&chains[ci].steps);
            if kids.is_empty() && ci != 0 {
                value[ci] = Some(Value::Leaf(own));
                continue;
            }
            let mut node = Node { dst: 0, regs: Vec::new(), leaves: Vec::new(), pairs: Vec::new(), own };
            for v in kids {
                match v {
                    Value::Leaf(r) => node.leaves.push(r),
                    Value::Reg(r) => node.regs.push(r),
                }
            }
            p.pair_leaves(&mut node);
            // A node reads its children's registers before it writes its own, query by
            // query, so it may reuse one of them.
            free.extend(node.regs.iter().copied());
            node.dst = free.pop().unwrap_or_else(|| {
                p.regs += 1;
                (p.regs - 1) as u16
            });
            value[ci] = Some(Value::Reg(node.dst));
            p.nodes.push(node);
        }
        p
    }

    /// Appends the diagonal-block terms of a chain of `(k, o)` steps; returns their range.
    pub(super) fn push_terms(&mut self, chain: &[(usize, usize)]) -> Range<usize> {
        let first = self.terms.len();
        let mut i = 0;
        for m in run_lengths(chain) {
            let mut at = i;
            for &j in &self.split[m] {
                self.terms.push(Term { lvl: j as u8, k: chain[at].0 as u32, o: chain[at].1 as u32 });
                at += self.blocks[j];
            }
            i += m;
        }
        first..self.terms.len()
    }

    /// Turns sibling leaves of one term each that read the same block and frame at
    /// adjacent offsets into pairs.
    pub(super) fn pair_leaves(&self, node: &mut Node) {
        let single = |r: &Range<usize>| (r.len() == 1).then(|| self.terms[r.start]);
        let mut i = 0;
        while i < node.leaves.len() {
            let partner = single(&node.leaves[i]).and_then(|t| {
                node.leaves
                    .iter()
                    .position(|r| single(r).is_some_and(|u| u.lvl == t.lvl && u.k == t.k && u.o == t.o + 1))
            });
            match partner {
                Some(j) => {
                    node.pairs.push(node.leaves[i].start);
                    let (a, b) = (i.max(j), i.min(j));
                    node.leaves.remove(a);
                    node.leaves.remove(b);
                    i = 0;
                }
                None => i += 1,
            }
        }
    }

    /// The register that holds the result.
    pub(super) fn out(&self) -> u16 {
        self.nodes.last().map_or(0, |n| n.dst)
    }
}
