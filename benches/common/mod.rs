//! Deterministic synthetic inputs shared by the criterion benches (each bench uses some).
#![allow(dead_code)]

use ndarray::Array3;

/// A fixed xorshift stream of `u64`s.
pub fn stream(seed: u64) -> impl FnMut() -> u64 {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    }
}

/// The same stream as `f32` values in [0, 1).
pub fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut r = stream(seed);
    move || (r() >> 40) as f32 / (1u64 << 24) as f32
}

/// `n` maps of `h × w` with values in [0, 1) from [`uniform`].
pub fn random_maps(n: usize, h: usize, w: usize, seed: u64) -> Array3<f32> {
    let mut r = uniform(seed);
    Array3::from_shape_fn((n, h, w), |_| r())
}
