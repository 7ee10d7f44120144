//! Running portable loops at the active SIMD width: [`simd`] calls a closure inside a
//! function compiled for AVX-512F or AVX2 + FMA (whichever [`super::isa::vector_isa`] allows),
//! and [`multiversion!`] defines a function with such copies, so `#[inline(always)]` loops
//! vectorize wider than the x86-64 baseline the crate is built for (the repo never bakes
//! `-C target-cpu=native` in).

pub(crate) use super::isa::has_avx512;
use super::isa::{vector_isa, Isa};

/// Runs `f` inside a function compiled with AVX-512F (or AVX2 + FMA) when the active level
/// allows it, so inlined loops vectorize wider than the x86-64 baseline; plain call otherwise.
#[inline(always)]
pub(crate) fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: the active level never exceeds what was detected on this CPU.
        match vector_isa() {
            Isa::Avx512 => return unsafe { run_avx512(f) },
            Isa::Avx2 => return unsafe { run_avx2(f) },
            _ => {}
        }
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn run_avx512<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

/// Defines `fn name(args)` three times: copies compiled with AVX-512F and with AVX2 + FMA
/// (taken when the active level allows) and the baseline copy; the `#[inline(always)]` loops
/// they call are inlined into each.
macro_rules! multiversion {
    ($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block) => {
        $(#[$m])*
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                $(#[$m])*
                unsafe fn fast512($($arg: $ty),*) $body
                #[target_feature(enable = "avx2,fma")]
                $(#[$m])*
                unsafe fn fast256($($arg: $ty),*) $body
                match $crate::cpu::vector_isa() {
                    // SAFETY: the active level never exceeds what was detected on this CPU.
                    $crate::cpu::Isa::Avx512 => return unsafe { fast512($($arg),*) },
                    $crate::cpu::Isa::Avx2 => return unsafe { fast256($($arg),*) },
                    _ => {}
                }
            }
            $body
        }
    };
}
pub(crate) use multiversion;
