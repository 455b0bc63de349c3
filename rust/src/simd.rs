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
/// The x86 implementations call CPU-specific intrinsics. The compiler enforces that they only
/// run on a CPU that has them: a value of a flavour can only be made by [`Simd::splat`] or
/// [`Simd::load`], which take the flavour's [`Simd::Token`], and the x86 tokens can only be
/// made by run-time feature detection ([`x86::Avx512Token::new`], [`x86::Avx2Token::new`]).
/// So wherever a `Simd` value exists, its instructions are supported; and [`simd_dispatch!`]
/// calls the `#[target_feature]` functions only with a token in hand.
pub(crate) trait Simd: Copy {
    /// Zero-sized proof that this CPU runs the flavour's instructions.
    type Token: Copy;
    fn splat(t: Self::Token, x: f32) -> Self;
    fn load(t: Self::Token, x: &Lane) -> Self;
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

/// Defines `fn $name(isa: Isa, args…) -> R` that runs `$imp::<V, …>(token, args…)` with `V`
/// the flavour of `isa`, compiled with that flavour's `#[target_feature]`s (AVX-512 F/VL/DQ +
/// AVX2 + FMA, or AVX2 + FMA), or portable code. The x86 flavours run only when their token
/// can be made (run-time detection); otherwise, and for `Isa::Portable`, the portable code
/// runs. `$imp` must be `#[inline(always)]` (with everything generic it calls), so that its
/// body is compiled into each flavour. Generic parameters go in brackets, e.g.
/// `fn run[const W: usize](…) -> R => run_task[W];` (the flavour is always `$imp`'s first).
macro_rules! simd_dispatch {
    ($(#[$m:meta])* $vis:vis fn $name:ident [$($gp:tt)*] ($($a:ident: $t:ty),* $(,)?) -> $r:ty => $imp:ident [$($ga:tt)*];) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name<$($gp)*>(isa: $crate::simd::Isa, $($a: $t),*) -> $r {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx512dq,avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            fn avx512<$($gp)*>(t: $crate::simd::x86::Avx512Token, $($a: $t),*) -> $r {
                $imp::<$crate::simd::x86::Avx512, $($ga)*>(t, $($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            #[allow(clippy::too_many_arguments)]
            fn avx2<$($gp)*>(t: $crate::simd::x86::Avx2Token, $($a: $t),*) -> $r {
                $imp::<$crate::simd::x86::Avx2, $($ga)*>(t, $($a),*)
            }
            #[cfg(target_arch = "x86_64")]
            match isa {
                $crate::simd::Isa::Avx512 => {
                    if let Some(t) = $crate::simd::x86::Avx512Token::new() {
                        // SAFETY: `t` exists, so this CPU has every feature `avx512` enables.
                        return unsafe { avx512::<$($ga)*>(t, $($a),*) };
                    }
                }
                $crate::simd::Isa::Avx2 => {
                    if let Some(t) = $crate::simd::x86::Avx2Token::new() {
                        // SAFETY: `t` exists, so this CPU has every feature `avx2` enables.
                        return unsafe { avx2::<$($ga)*>(t, $($a),*) };
                    }
                }
                $crate::simd::Isa::Portable => {}
            }
            #[cfg(not(target_arch = "x86_64"))]
            let _ = isa;
            $imp::<$crate::simd::Portable, $($ga)*>($crate::simd::PortableToken, $($a),*)
        }
    };
}
pub(crate) use simd_dispatch;

/// The token of [`Portable`] (any CPU runs it).
#[derive(Clone, Copy)]
pub(crate) struct PortableToken;

#[derive(Clone, Copy)]
pub(crate) struct Portable(Lane);

impl Simd for Portable {
    type Token = PortableToken;
    #[inline(always)]
    fn splat(_: PortableToken, x: f32) -> Self {
        Self([x; LANES])
    }
    #[inline(always)]
    fn load(_: PortableToken, x: &Lane) -> Self {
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
    //! The AVX-512 and AVX2 flavours. Their values are only made by `splat`/`load`, which
    //! take the flavour's token, and a token only by `new`, which checks the CPU: so the
    //! intrinsics below only ever run where they are supported. `Lane` is 16 `f32`, so every
    //! load and store below stays inside its array.
    use super::{Isa, Lane, Simd};
    use std::arch::x86_64::*;

    /// Proof that this CPU has AVX-512 F/VL/DQ, AVX2 and FMA (see [`Isa::Avx512`]).
    #[derive(Clone, Copy)]
    pub(crate) struct Avx512Token(());

    impl Avx512Token {
        /// The token, when run-time detection finds the features.
        #[inline(always)]
        pub(crate) fn new() -> Option<Self> {
            Isa::Avx512.supported().then_some(Self(()))
        }
    }

    /// Proof that this CPU has AVX2 and FMA (see [`Isa::Avx2`]).
    #[derive(Clone, Copy)]
    pub(crate) struct Avx2Token(());

    impl Avx2Token {
        /// The token, when run-time detection finds the features.
        #[inline(always)]
        pub(crate) fn new() -> Option<Self> {
            Isa::Avx2.supported().then_some(Self(()))
        }
    }

    #[derive(Clone, Copy)]
    pub(crate) struct Avx512(__m512);

    impl Simd for Avx512 {
        type Token = Avx512Token;
        #[inline(always)]
        fn splat(_: Avx512Token, x: f32) -> Self {
            // SAFETY: the token proves AVX-512F.
            Self(unsafe { _mm512_set1_ps(x) })
        }
        #[inline(always)]
        fn load(_: Avx512Token, x: &Lane) -> Self {
            // SAFETY: the token proves AVX-512F; the unaligned load reads the 64 bytes of `x`.
            Self(unsafe { _mm512_loadu_ps(x.as_ptr()) })
        }
        #[inline(always)]
        fn store(self, out: &mut Lane) {
            // SAFETY: `self` was made with a token (AVX-512F); the store writes the 64 bytes
            // of `out`.
            unsafe { _mm512_storeu_ps(out.as_mut_ptr(), self.0) }
        }
        #[inline(always)]
        fn fma(self, b: Self, c: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX-512F (and FMA) are present.
            Self(unsafe { _mm512_fmadd_ps(self.0, b.0, c.0) })
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX-512F is present.
            Self(unsafe { _mm512_mul_ps(self.0, b.0) })
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX-512F is present.
            Self(unsafe { _mm512_add_ps(self.0, b.0) })
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX-512F is present.
            Self(unsafe { _mm512_sub_ps(self.0, b.0) })
        }
        #[inline(always)]
        fn min(self, b: Self) -> Self {
            // minps(x, y) = x < y ? x : y.
            // SAFETY: `self` was made with a token: AVX-512F is present.
            Self(unsafe { _mm512_min_ps(b.0, self.0) })
        }
        const SHIFT_IN_REGISTERS: bool = true;
        #[inline(always)]
        fn next1(self, hi: Self) -> Self {
            // valignd: the 32-lane concatenation hi:self shifted right by one lane.
            // SAFETY: `self` was made with a token: AVX-512F is present.
            unsafe {
                Self(_mm512_castsi512_ps(_mm512_alignr_epi32::<1>(
                    _mm512_castps_si512(hi.0),
                    _mm512_castps_si512(self.0),
                )))
            }
        }
        #[inline(always)]
        fn div_add(self, b: Self, acc: Self) -> Self {
            // self · r (2 − b r) + acc with r = rcp14(b): one Newton step, fused.
            // SAFETY: `self` was made with a token: AVX-512F (and FMA) are present.
            unsafe {
                let r = _mm512_rcp14_ps(b.0);
                let t = _mm512_fnmadd_ps(b.0, r, _mm512_set1_ps(2.0));
                Self(_mm512_fmadd_ps(_mm512_mul_ps(self.0, r), t, acc.0))
            }
        }
    }

    #[derive(Clone, Copy)]
    pub(crate) struct Avx2([__m256; 2]);

    impl Simd for Avx2 {
        type Token = Avx2Token;
        #[inline(always)]
        fn splat(_: Avx2Token, x: f32) -> Self {
            // SAFETY: the token proves AVX (part of AVX2).
            unsafe { Self([_mm256_set1_ps(x); 2]) }
        }
        #[inline(always)]
        fn load(_: Avx2Token, x: &Lane) -> Self {
            // SAFETY: the token proves AVX; the two unaligned loads read the 64 bytes of `x`.
            unsafe { Self([_mm256_loadu_ps(x.as_ptr()), _mm256_loadu_ps(x.as_ptr().add(8))]) }
        }
        #[inline(always)]
        fn store(self, out: &mut Lane) {
            // SAFETY: `self` was made with a token (AVX); the two stores write the 64 bytes of
            // `out`.
            unsafe {
                _mm256_storeu_ps(out.as_mut_ptr(), self.0[0]);
                _mm256_storeu_ps(out.as_mut_ptr().add(8), self.0[1]);
            }
        }
        #[inline(always)]
        fn fma(self, b: Self, c: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX and FMA are present.
            unsafe { Self([_mm256_fmadd_ps(self.0[0], b.0[0], c.0[0]), _mm256_fmadd_ps(self.0[1], b.0[1], c.0[1])]) }
        }
        #[inline(always)]
        fn mul(self, b: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX is present.
            unsafe { Self([_mm256_mul_ps(self.0[0], b.0[0]), _mm256_mul_ps(self.0[1], b.0[1])]) }
        }
        #[inline(always)]
        fn add(self, b: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX is present.
            unsafe { Self([_mm256_add_ps(self.0[0], b.0[0]), _mm256_add_ps(self.0[1], b.0[1])]) }
        }
        #[inline(always)]
        fn sub(self, b: Self) -> Self {
            // SAFETY: `self` was made with a token: AVX is present.
            unsafe { Self([_mm256_sub_ps(self.0[0], b.0[0]), _mm256_sub_ps(self.0[1], b.0[1])]) }
        }
        #[inline(always)]
        fn min(self, b: Self) -> Self {
            // minps(x, y) = x < y ? x : y.
            // SAFETY: `self` was made with a token: AVX is present.
            unsafe { Self([_mm256_min_ps(b.0[0], self.0[0]), _mm256_min_ps(b.0[1], self.0[1])]) }
        }
        #[inline(always)]
        fn next1(self, hi: Self) -> Self {
            // Rotate each half down by one lane, then take lane 7 from the next half.
            // SAFETY: `self` was made with a token: AVX2 is present.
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
            // Two Newton steps, the last one fused with the addition.
            // SAFETY: `self` was made with a token: AVX and FMA are present.
            unsafe {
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

    #[inline(always)]
    fn check_next1<V: Simd>(t: V::Token) -> bool {
        let a: Lane = std::array::from_fn(|l| l as f32);
        let b: Lane = std::array::from_fn(|l| 100.0 + l as f32);
        let mut out = [0.0; LANES];
        V::load(t, &a).next1(V::load(t, &b)).store(&mut out);
        let want: Lane = std::array::from_fn(|l| if l + 1 < LANES { l as f32 + 1.0 } else { 100.0 });
        let mut m = [0.0; LANES];
        V::load(t, &a).min(V::load(t, &want)).store(&mut m);
        let mut d = [0.0; LANES];
        V::load(t, &a).div_add(V::splat(t, 4.0), V::splat(t, 1.0)).store(&mut d);
        let dd = d.iter().zip(&a).all(|(x, y)| (x - (1.0 + y / 4.0)).abs() < 1e-6);
        out == want && m == a && dd
    }

    simd_dispatch! {
        fn check[]() -> bool => check_next1[];
    }

    #[test]
    fn next1_min_and_div_add_on_every_supported_kernel() {
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Portable] {
            assert!(check(isa), "{isa:?}");
        }
    }
}
