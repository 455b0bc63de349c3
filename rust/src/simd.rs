//! 16 `f32` lanes for the SIMD kernels (SSIM, SeqSLAM), and the instruction sets they are
//! compiled for, chosen at run time.

use std::sync::OnceLock;

/// Number of `f32` lanes of [`Simd`].
pub const LANES: usize = 16;
/// 16 `f32` lanes in memory.
pub type Lane = [f32; LANES];

/// The instruction sets the kernel is compiled for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512 F/VL/DQ with FMA.
    Avx512,
    /// AVX2 with FMA.
    Avx2,
    /// Whatever the build target allows (no FMA contraction).
    Portable,
}

impl Isa {
    /// Whether this CPU can run the kernel compiled for `self`.
    pub fn supported(self) -> bool {
        match self {
            Isa::Portable => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => {
                std::arch::is_x86_feature_detected!("avx512f")
                    && std::arch::is_x86_feature_detected!("avx512vl")
                    && std::arch::is_x86_feature_detected!("avx512dq")
                    && std::arch::is_x86_feature_detected!("fma")
            }
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma"),
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }

    /// The best supported kernel, or the one named by `GANLOC_SIMD` (`avx512`, `avx2`,
    /// `portable`) when that is supported.
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            let wanted = std::env::var("GANLOC_SIMD").ok().and_then(|v| match v.to_ascii_lowercase().as_str() {
                "avx512" => Some(Isa::Avx512),
                "avx2" => Some(Isa::Avx2),
                "portable" => Some(Isa::Portable),
                _ => None,
            });
            match wanted {
                Some(i) if i.supported() => i,
                _ => [Isa::Avx512, Isa::Avx2].into_iter().find(|i| i.supported()).unwrap_or(Isa::Portable),
            }
        })
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Avx512 => "avx512",
            Isa::Avx2 => "avx2",
            Isa::Portable => "portable",
        }
    }
}

/// 16 f32 lanes as the kernel computes with them. Implemented for AVX-512 (one register),
/// AVX2 (two registers) and portable arrays; every method is `#[inline(always)]` so that,
/// inlined into a `#[target_feature]` function, it becomes one or two instructions.
///
/// The x86 implementations call CPU-specific intrinsics: they are only used inside
/// functions compiled with the matching `#[target_feature]` (`ssim::task_avx512`,
/// `seqslam::band_avx2`, …), which run only after [`Isa::supported`] said yes.
pub(crate) trait Simd: Copy {
    fn splat(x: f32) -> Self;
    fn load(x: &Lane) -> Self;
    fn store(self, out: &mut Lane);
    /// `self * b + c`.
    fn fma(self, b: Self, c: Self) -> Self;
    fn mul(self, b: Self) -> Self;
    fn add(self, b: Self) -> Self;
    fn sub(self, b: Self) -> Self;
    /// Lane-wise `if b < self { b } else { self }`.
    fn min(self, b: Self) -> Self;
    /// Whether [`Simd::next1`] is one register shuffle (cheaper than a second unaligned load
    /// of the same values one position later).
    const SHIFT_IN_REGISTERS: bool = false;
    /// Lanes 1..16 of `self`, then lane 0 of `hi`: the 16 values one position later.
    fn next1(self, hi: Self) -> Self;
    /// `acc + self / b` (the SIMD flavours refine a reciprocal estimate with Newton steps, the
    /// last one fused with the addition: a relative error of about 1e-7, like a division, at a
    /// fraction of its cost).
    fn div_add(self, b: Self, acc: Self) -> Self;
}

#[derive(Clone, Copy)]
pub(crate) struct Portable(Lane);

impl Simd for Portable {
    #[inline(always)]
    fn splat(x: f32) -> Self {
        Self([x; LANES])
    }
    #[inline(always)]
    fn load(x: &Lane) -> Self {
        Self(*x)
    }
    #[inline(always)]
    fn store(self, out: &mut Lane) {
        *out = self.0;
    }
    #[inline(always)]
    fn fma(self, b: Self, c: Self) -> Self {
        Self(std::array::from_fn(|l| self.0[l] * b.0[l] + c.0[l]))
    }
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        Self(std::array::from_fn(|l| self.0[l] * b.0[l]))
    }
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        Self(std::array::from_fn(|l| self.0[l] + b.0[l]))
    }
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        Self(std::array::from_fn(|l| self.0[l] - b.0[l]))
    }
    #[inline(always)]
    fn min(self, b: Self) -> Self {
        Self(std::array::from_fn(|l| if b.0[l] < self.0[l] { b.0[l] } else { self.0[l] }))
    }
    #[inline(always)]
    fn next1(self, hi: Self) -> Self {
        Self(std::array::from_fn(|l| if l + 1 < LANES { self.0[l + 1] } else { hi.0[0] }))
    }
    #[inline(always)]
    fn div_add(self, b: Self, acc: Self) -> Self {
        Self(std::array::from_fn(|l| acc.0[l] + self.0[l] / b.0[l]))
    }
}

#[cfg(target_arch = "x86_64")]
pub(crate) mod x86 {
    //! SAFETY (whole module): these types are only created inside functions compiled with
    //! the matching `#[target_feature]` and called only after run-time feature detection;
    //! `Lane` is 16 f32, so every load/store below stays inside its array.
    use super::{Lane, Simd};
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    pub(crate) struct Avx512(__m512);

    impl Simd for Avx512 {
        #[inline(always)]
        fn splat(x: f32) -> Self {
            Self(unsafe { _mm512_set1_ps(x) })
        }
        #[inline(always)]
        fn load(x: &Lane) -> Self {
            Self(unsafe { _mm512_loadu_ps(x.as_ptr()) })
        }
        #[inline(always)]
        fn store(self, out: &mut Lane) {
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn fma(self, b: Self, c: Self) -> Self {
            Self(unsafe { _mm512_fmadd_ps(self.0, b.0, c.0) })
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            Self(unsafe { _mm512_mul_ps(self.0, b.0) })
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            Self(unsafe { _mm512_add_ps(self.0, b.0) })
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            Self(unsafe { _mm512_sub_ps(self.0, b.0) })
        }
        #[inline(always)]
        fn min(self, b: Self) -> Self {
            // minps(x, y) = x < y ? x : y.
            Self(unsafe { _mm512_min_ps(b.0, self.0) })
        }
        const SHIFT_IN_REGISTERS: bool = true;
        #[inline(always)]
        fn next1(self, hi: Self) -> Self {
            // valignd: the 32-lane concatenation hi:self shifted right by one lane.
            unsafe {
                Self(_mm512_castsi512_ps(_mm512_alignr_epi32::<1>(
                    _mm512_castps_si512(hi.0),
                    _mm512_castps_si512(self.0),
                )))
            }
        }
        #[inline(always)]
        fn div_add(self, b: Self, acc: Self) -> Self {
            unsafe {
                // self · r (2 − b r) + acc with r = rcp14(b): one Newton step, fused.
                let r = _mm512_rcp14_ps(b.0);
                let t = _mm512_fnmadd_ps(b.0, r, _mm512_set1_ps(2.0));
                Self(_mm512_fmadd_ps(_mm512_mul_ps(self.0, r), t, acc.0))
            }
        }
    }

    #[derive(Clone, Copy)]
    pub(crate) struct Avx2([__m256; 2]);

    impl Simd for Avx2 {
        #[inline(always)]
        fn splat(x: f32) -> Self {
            unsafe { Self([_mm256_set1_ps(x); 2]) }
        }
        #[inline(always)]
        fn load(x: &Lane) -> Self {
            unsafe { Self([_mm256_loadu_ps(x.as_ptr()), _mm256_loadu_ps(x.as_ptr().add(8))]) }
        }
        #[inline(always)]
        fn store(self, out: &mut Lane) {
            unsafe {
                _mm256_storeu_ps(out.as_mut_ptr(), self.0[0]);
                _mm256_storeu_ps(out.as_mut_ptr().add(8), self.0[1]);
            }
        }
        #[inline(always)]
        fn fma(self, b: Self, c: Self) -> Self {
            unsafe { Self([_mm256_fmadd_ps(self.0[0], b.0[0], c.0[0]), _mm256_fmadd_ps(self.0[1], b.0[1], c.0[1])]) }
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            unsafe { Self([_mm256_mul_ps(self.0[0], b.0[0]), _mm256_mul_ps(self.0[1], b.0[1])]) }
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            unsafe { Self([_mm256_add_ps(self.0[0], b.0[0]), _mm256_add_ps(self.0[1], b.0[1])]) }
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            unsafe { Self([_mm256_sub_ps(self.0[0], b.0[0]), _mm256_sub_ps(self.0[1], b.0[1])]) }
        }
        #[inline(always)]
        fn min(self, b: Self) -> Self {
            // minps(x, y) = x < y ? x : y.
            unsafe { Self([_mm256_min_ps(b.0[0], self.0[0]), _mm256_min_ps(b.0[1], self.0[1])]) }
        }
        #[inline(always)]
        fn next1(self, hi: Self) -> Self {
            // Rotate each half down by one lane, then take lane 7 from the next half.
            unsafe {
                let rot = _mm256_setr_epi32(1, 2, 3, 4, 5, 6, 7, 0);
                let r0 = _mm256_permutevar8x32_ps(self.0[0], rot);
                let r1 = _mm256_permutevar8x32_ps(self.0[1], rot);
                let r2 = _mm256_permutevar8x32_ps(hi.0[0], rot);
                Self([_mm256_blend_ps::<0x80>(r0, r1), _mm256_blend_ps::<0x80>(r1, r2)])
            }
        }
        #[inline(always)]
        fn div_add(self, b: Self, acc: Self) -> Self {
            unsafe {
                // Two Newton steps, the last one fused with the addition.
                let two = _mm256_set1_ps(2.0);
                let f = |n: __m256, d: __m256, a: __m256| {
                    let r = _mm256_rcp_ps(d);
                    let r = _mm256_mul_ps(r, _mm256_fnmadd_ps(d, r, two));
                    let t = _mm256_fnmadd_ps(d, r, two);
                    _mm256_fmadd_ps(_mm256_mul_ps(n, r), t, a)
                };
                Self([f(self.0[0], b.0[0], acc.0[0]), f(self.0[1], b.0[1], acc.0[1])])
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check_next1<V: Simd>() {
        let a: Lane = std::array::from_fn(|l| l as f32);
        let b: Lane = std::array::from_fn(|l| 100.0 + l as f32);
        let mut out = [0.0; LANES];
        V::load(&a).next1(V::load(&b)).store(&mut out);
        let want: Lane = std::array::from_fn(|l| if l + 1 < LANES { l as f32 + 1.0 } else { 100.0 });
        assert_eq!(out, want);
        let mut m = [0.0; LANES];
        V::load(&a).min(V::load(&want)).store(&mut m);
        assert_eq!(m, a);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
    fn check_avx512() {
        check_next1::<x86::Avx512>();
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn check_avx2() {
        check_next1::<x86::Avx2>();
    }

    #[test]
    fn next1_and_min_on_every_supported_kernel() {
        check_next1::<Portable>();
        #[cfg(target_arch = "x86_64")]
        {
            if Isa::Avx512.supported() {
                // SAFETY: the CPU has the features (checked just above).
                unsafe { check_avx512() };
            }
            if Isa::Avx2.supported() {
                // SAFETY: as above.
                unsafe { check_avx2() };
            }
        }
    }
}
