//! Runtime CPU-feature dispatch for hand-written loops: [`simd`] runs a closure inside a
//! function compiled with AVX-512F (or AVX2 + FMA) when the CPU has it, so `#[inline(always)]`
//! loops vectorize wider than the portable x86-64 baseline the crate is built for (the repo
//! never bakes `-C target-cpu=native` in).

/// Runs `f` inside a function compiled with AVX-512F (or AVX2 + FMA) when the CPU has it, so
/// inlined loops vectorize wider than the x86-64 baseline; plain call otherwise.
#[inline(always)]
pub(crate) fn simd<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::atomic::{AtomicU8, Ordering};
        static LEVEL: AtomicU8 = AtomicU8::new(0);
        let mut lvl = LEVEL.load(Ordering::Relaxed);
        if lvl == 0 {
            lvl = if std::is_x86_feature_detected!("avx512f") {
                3
            } else if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            {
                2
            } else {
                1
            };
            LEVEL.store(lvl, Ordering::Relaxed);
        }
        // SAFETY: the features were detected on this CPU just above.
        match lvl {
            3 => return unsafe { run_avx512(f) },
            2 => return unsafe { run_avx2(f) },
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

/// True when the CPU has AVX-512F (checked once).
#[inline]
pub(crate) fn has_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::sync::atomic::{AtomicU8, Ordering};
        static L: AtomicU8 = AtomicU8::new(0);
        let mut l = L.load(Ordering::Relaxed);
        if l == 0 {
            l = if std::is_x86_feature_detected!("avx512f") {
                2
            } else {
                1
            };
            L.store(l, Ordering::Relaxed);
        }
        l == 2
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}
