//! Order-preserving `u64` keys of scores and an LSD radix sort over them.

use rayon::prelude::*;

/// The order-preserving key of a finite `f64`: `a < b ⇔ key(a) < key(b)` and
/// `a == b ⇔ key(a) == key(b)` (so −0.0 and +0.0 share a key).
#[inline]
pub fn key(x: f64) -> u64 {
    let b = (x + 0.0).to_bits(); // -0.0 + 0.0 == +0.0
    if b >> 63 == 1 {
        !b
    } else {
        b | (1 << 63)
    }
}

/// The inverse of [`key`] (−0.0 comes back as +0.0).
#[inline]
pub fn unkey(k: u64) -> f64 {
    f64::from_bits(if k >> 63 == 1 { k & !(1 << 63) } else { !k })
}

const DIGIT: u32 = 11;
const RADIX: usize = 1 << DIGIT;
const PASSES: usize = 6; // 6 × 11 ≥ 64
const MASK: u64 = RADIX as u64 - 1;
const SMALL: usize = 1 << 12;

/// Sorts `v` ascending. LSD radix sort with 11-bit digits; digits on which all keys agree
/// (e.g. the 29 low mantissa bits of `f32` scores widened to `f64`) are skipped. Histograms
/// are counted in parallel; small inputs use the standard library's sort.
pub fn radix_sort(v: &mut [u64]) {
    let n = v.len();
    if n <= SMALL {
        v.sort_unstable();
        return;
    }
    let hist = v
        .par_chunks(1 << 16)
        .fold(
            || vec![0usize; PASSES * RADIX],
            |mut h, chunk| {
                for &x in chunk {
                    for p in 0..PASSES {
                        h[p * RADIX + ((x >> (p as u32 * DIGIT)) & MASK) as usize] += 1;
                    }
                }
                h
            },
        )
        .reduce(
            || vec![0usize; PASSES * RADIX],
            |mut a, b| {
                a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                a
            },
        );
    let mut buf = vec![0u64; n];
    let mut in_v = true;
    for p in 0..PASSES {
        let h = &hist[p * RADIX..(p + 1) * RADIX];
        if h.contains(&n) {
            continue; // every key has the same digit here
        }
        let mut offs = vec![0usize; RADIX];
        let mut sum = 0;
        for (o, &c) in offs.iter_mut().zip(h) {
            *o = sum;
            sum += c;
        }
        let shift = p as u32 * DIGIT;
        if in_v {
            scatter(v, &mut buf, &mut offs, shift);
        } else {
            scatter(&buf, v, &mut offs, shift);
        }
        in_v = !in_v;
    }
    if !in_v {
        v.copy_from_slice(&buf);
    }
}

#[inline]
fn scatter(src: &[u64], dst: &mut [u64], offs: &mut [usize], shift: u32) {
    for &x in src {
        let d = ((x >> shift) & MASK) as usize;
        dst[offs[d]] = x;
        offs[d] += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_preserves_order_and_ties() {
        let xs = [f64::NEG_INFINITY, -1e300, -2.5, -1.0, -1e-300, -0.0, 0.0, 1e-300, 1.0, 3.0, 1e300, f64::INFINITY];
        for w in xs.windows(2) {
            if w[0] == w[1] {
                assert_eq!(key(w[0]), key(w[1]));
            } else {
                assert!(key(w[0]) < key(w[1]), "{} {}", w[0], w[1]);
            }
        }
        for &x in &xs {
            assert_eq!(unkey(key(x)), x);
        }
    }

    #[test]
    fn radix_sort_matches_std() {
        let mut s = 0x1234_5678_9abc_def1u64;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for &n in &[0usize, 1, 100, 5000, 70_000] {
            // full 64-bit keys, f32-like keys (low bits zero) and heavy ties
            for kind in 0..3 {
                let mut v: Vec<u64> = (0..n)
                    .map(|_| match kind {
                        0 => next(),
                        1 => key(f64::from((next() >> 40) as f32 / 7.0 - 1000.0)),
                        _ => key((next() % 5) as f64),
                    })
                    .collect();
                let mut w = v.clone();
                radix_sort(&mut v);
                w.sort_unstable();
                assert_eq!(v, w, "n={n} kind={kind}");
            }
        }
    }
}
