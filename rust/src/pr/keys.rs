//! Order-preserving `u64` keys of scores and an LSD radix sort over them.

use rayon::prelude::*;

/// An order-preserving key of a float type and its inverse: `$key` flips every bit of a
/// negative value and only the sign bit of a positive one (after `+ 0.0`, so −0.0 and +0.0
/// share a key).
macro_rules! float_key {
    ($(#[$kd:meta])* $key:ident, $(#[$ud:meta])* $unkey:ident, $f:ty, $u:ty) => {
        $(#[$kd])*
        #[inline]
        pub fn $key(x: $f) -> $u {
            const SIGN: u32 = <$u>::BITS - 1;
            let b = (x + 0.0).to_bits(); // -0.0 + 0.0 == +0.0
            if b >> SIGN == 1 {
                !b
            } else {
                b | (1 << SIGN)
            }
        }

        $(#[$ud])*
        #[inline]
        pub fn $unkey(k: $u) -> $f {
            const SIGN: u32 = <$u>::BITS - 1;
            <$f>::from_bits(if k >> SIGN == 1 { k & !(1 << SIGN) } else { !k })
        }
    };
}

float_key!(
    /// The order-preserving key of a finite `f64`: `a < b ⇔ key(a) < key(b)` and
    /// `a == b ⇔ key(a) == key(b)` (so −0.0 and +0.0 share a key).
    key,
    /// The inverse of [`key`] (−0.0 comes back as +0.0).
    unkey,
    f64,
    u64
);
float_key!(
    /// [`key`] for `f32` scores: half the bytes to sort.
    key32,
    /// The inverse of [`key32`].
    unkey32,
    f32,
    u32
);

pub(crate) const DIGIT: u32 = 11;
pub(crate) const RADIX: usize = 1 << DIGIT;
const MASK: u64 = RADIX as u64 - 1;
const SMALL: usize = 1 << 12;

/// An unsigned key the radix sort handles (`u32`: 3 passes of 11 bits, `u64`: 6).
pub trait RadixKey: Copy + Ord + Default + Send + Sync + 'static {
    /// Number of 11-bit digits.
    const PASSES: usize;
    /// The largest value, never the key of a finite score (the key of +inf is smaller).
    const SENTINEL: Self;
    /// Width in bits.
    const BITS: u32;
    /// Widening conversion.
    fn to_u64(self) -> u64;
    /// Narrowing conversion (the value must fit).
    fn from_u64(x: u64) -> Self;
    /// Digit `pass` (least significant first).
    fn digit(self, pass: usize) -> usize;
}

/// [`RadixKey`] for one unsigned type: `BITS / DIGIT` rounded up passes.
macro_rules! impl_radix_key {
    ($t:ty) => {
        impl RadixKey for $t {
            const PASSES: usize = <$t>::BITS.div_ceil(DIGIT) as usize;
            const SENTINEL: Self = <$t>::MAX;
            const BITS: u32 = <$t>::BITS;
            #[inline(always)]
            fn to_u64(self) -> u64 {
                u64::from(self)
            }
            #[inline(always)]
            fn from_u64(x: u64) -> Self {
                x as $t
            }
            #[inline(always)]
            fn digit(self, pass: usize) -> usize {
                ((u64::from(self) >> (pass as u32 * DIGIT)) & MASK) as usize
            }
        }
    };
}

impl_radix_key!(u32);
impl_radix_key!(u64);

/// Sorts `v` ascending. LSD radix sort with 11-bit digits; digits on which all keys agree
/// (e.g. the high exponent bits of scores in [0, 1]) are skipped. Above `PARALLEL_MIN` (65,536)
/// keys, each pass counts and scatters chunk by chunk in parallel (a stable parallel LSD pass);
/// small inputs use the standard library's sort.
pub fn radix_sort<K: RadixKey>(v: &mut [K]) {
    let n = v.len();
    if n <= SMALL {
        v.sort_unstable();
        return;
    }
    let passes = K::PASSES;
    let chunk = n.div_ceil(rayon::current_num_threads().max(1)).max(PARALLEL_MIN / 2);
    let hist = v
        .par_chunks(chunk)
        .map(|c| {
            let mut h = vec![0usize; passes * RADIX];
            for &x in c {
                for p in 0..passes {
                    h[p * RADIX + x.digit(p)] += 1;
                }
            }
            h
        })
        .reduce(
            || vec![0usize; passes * RADIX],
            |mut a, b| {
                a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                a
            },
        );
    let mut buf = vec![K::default(); n];
    let mut in_v = true;
    for p in 0..passes {
        if hist[p * RADIX..(p + 1) * RADIX].contains(&n) {
            continue; // every key has the same digit here
        }
        if in_v {
            pass(v, &mut buf, p, chunk);
        } else {
            pass(&buf, v, p, chunk);
        }
        in_v = !in_v;
    }
    if !in_v {
        v.copy_from_slice(&buf);
    }
}

/// Inputs of at least this many keys are sorted with parallel passes.
pub const PARALLEL_MIN: usize = 1 << 16;

/// A raw destination pointer shared by the scatter workers.
struct Dst<K>(*mut K);
// SAFETY: the workers write disjoint index sets of one live buffer (see `pass`).
unsafe impl<K: Send> Sync for Dst<K> {}
unsafe impl<K: Send> Send for Dst<K> {}
impl<K> Dst<K> {
    fn ptr(&self) -> *mut K {
        self.0
    }
}

/// One stable LSD pass on digit `p`: `dst` = `src` ordered by that digit.
fn pass<K: RadixKey>(src: &[K], dst: &mut [K], p: usize, chunk: usize) {
    scatter_by(src, dst, chunk, |x| x.digit(p));
}

/// Stable counting scatter of `src` into `dst` by `digit(x) < RADIX` (2048 buckets); chunks of
/// `chunk` keys are counted and scattered in parallel when `src` has at least
/// [`PARALLEL_MIN`] keys. Returns the bucket sizes.
pub(crate) fn scatter_by<K: Copy + Send + Sync>(
    src: &[K],
    dst: &mut [K],
    chunk: usize,
    digit: impl Fn(K) -> usize + Sync,
) -> Vec<usize> {
    let n = src.len();
    let chunk = chunk.max(1);
    if n < PARALLEL_MIN || chunk >= n {
        let mut h = vec![0usize; RADIX];
        for &x in src {
            h[digit(x)] += 1;
        }
        let mut offs = vec![0usize; RADIX];
        let mut sum = 0;
        for (o, &c) in offs.iter_mut().zip(&h) {
            *o = sum;
            sum += c;
        }
        for &x in src {
            let d = digit(x);
            dst[offs[d]] = x;
            offs[d] += 1;
        }
        return h;
    }
    let counts: Vec<Vec<usize>> = src
        .par_chunks(chunk)
        .map(|c| {
            let mut h = vec![0usize; RADIX];
            for &x in c {
                h[digit(x)] += 1;
            }
            h
        })
        .collect();
    // Chunk c's keys with digit d go to [offs[c][d], offs[c][d] + counts[c][d]): digit-major,
    // chunk-minor, so the pass is stable and the intervals partition 0..n.
    let mut offs: Vec<Vec<usize>> = vec![vec![0usize; RADIX]; counts.len()];
    let mut total = vec![0usize; RADIX];
    let mut sum = 0usize;
    for d in 0..RADIX {
        for (c, h) in counts.iter().enumerate() {
            offs[c][d] = sum;
            sum += h[d];
            total[d] += h[d];
        }
    }
    assert!(sum == n && dst.len() >= n, "radix scatter: inconsistent counts");
    let out = Dst(dst.as_mut_ptr());
    src.par_chunks(chunk).zip(offs.par_iter_mut()).for_each(|(c, off)| {
        for &x in c {
            let d = digit(x);
            // SAFETY: `off[d]` walks this chunk's own interval for digit `d`, which lies in
            // 0..n <= dst.len() and is disjoint from every other chunk's and digit's interval,
            // so each index is written exactly once, by one thread, while `dst` is borrowed
            // mutably by this function.
            unsafe { out.ptr().add(off[d]).write(x) };
            off[d] += 1;
        }
    });
    total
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
            let y = x as f32;
            assert_eq!(unkey32(key32(y)), y);
        }
        for w in xs.windows(2) {
            let (a, b) = (w[0] as f32, w[1] as f32);
            assert_eq!(a < b, key32(a) < key32(b));
            assert_eq!(a == b, key32(a) == key32(b));
        }
    }

    #[test]
    fn radix_sort_matches_std() {
        let mut next = crate::testing::xorshift(0x1234_5678_9abc_def1);
        for &n in &[0usize, 1, 100, 5000, 70_000, 300_001] {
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
                let mut v32: Vec<u32> = v.iter().map(|&x| (x >> 32) as u32 ^ x as u32).collect();
                let mut w32 = v32.clone();
                radix_sort(&mut v);
                w.sort_unstable();
                assert_eq!(v, w, "n={n} kind={kind}");
                radix_sort(&mut v32);
                w32.sort_unstable();
                assert_eq!(v32, w32, "n={n} kind={kind}");
            }
        }
    }
}
