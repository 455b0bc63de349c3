//! ganloc's Rust core: parallel SSIM score matrices over fused feature maps.
//!
//! The core is pure Rust: `ndarray` views in, [`error::Result`] out, no Python types. The
//! optional `python` feature adds the thin pyo3 glue that maturin builds into
//! `ganloc._core`.

pub mod error;
pub mod flow;
pub mod parallel;
pub mod pr;
pub mod seqslam;
pub mod simd;
pub mod ssim;

#[cfg(feature = "python")]
mod python;

pub use error::{GanlocError, Result};

/// The crate version, the single source of the Python package's version too.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// Helpers shared by the modules' tests.
#[cfg(test)]
pub(crate) mod testing {
    use std::sync::atomic::AtomicBool;

    /// A xorshift stream of `u64`s from the non-zero `state`, so tests need no extra crates.
    pub(crate) fn xorshift(mut state: u64) -> impl FnMut() -> u64 {
        move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        }
    }

    /// A stop flag that nobody sets (for calls that are not interrupted).
    pub(crate) fn go() -> AtomicBool {
        AtomicBool::new(false)
    }
}
