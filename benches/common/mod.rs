//! Deterministic synthetic inputs shared by the criterion benches.

use ndarray::Array3;

/// `n` maps of `h × w` with values in [0, 1) from a fixed xorshift stream.
pub fn random_maps(n: usize, h: usize, w: usize, seed: u64) -> Array3<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    Array3::from_shape_fn((n, h, w), |_| {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    })
}
