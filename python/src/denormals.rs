//! Flush-to-zero for the duration of one step, as in the `crosta` binary
//! (`crosta_core::threads::flush_denormals_on_this_thread`, which the binary sets for good on
//! every thread): here the caller's thread is Python's, so its MXCSR is restored afterwards and
//! numpy code on that thread keeps IEEE subnormals. The module's own rayon workers flush for
//! good ([`init_pool`]); that pool is private to this module (rayon is linked statically).

/// Builds this module's global rayon pool (sized by `RAYON_NUM_THREADS`) with flush-to-zero
/// on every worker; a no-op if the pool exists already.
pub fn init_pool() {
    let _ = rayon::ThreadPoolBuilder::new()
        .start_handler(|_| crosta_core::threads::flush_denormals_on_this_thread())
        .build_global();
}

/// Runs `f` with flush-to-zero / denormals-are-zero set on this thread, then restores the
/// thread's previous MXCSR.
pub fn with_flushed_denormals<T>(f: impl FnOnce() -> T) -> T {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: reading and writing MXCSR only changes how this thread rounds subnormals;
        // SSE is always present on x86-64. The saved value is restored below.
        #[allow(deprecated)]
        let saved = unsafe { std::arch::x86_64::_mm_getcsr() };
        crosta_core::threads::flush_denormals_on_this_thread();
        let out = f();
        // SAFETY: as above; writes back the value read from this thread.
        #[allow(deprecated)]
        unsafe {
            std::arch::x86_64::_mm_setcsr(saved)
        };
        out
    }
    #[cfg(not(target_arch = "x86_64"))]
    f()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flushes_inside_and_restores_after() {
        let tiny = std::hint::black_box(1e-30f32);
        let inside = with_flushed_denormals(|| std::hint::black_box(tiny) * 1e-10);
        let after = std::hint::black_box(tiny) * 1e-10;
        if cfg!(target_arch = "x86_64") {
            assert_eq!(inside, 0.0);
        }
        assert!(after > 0.0 && !after.is_normal(), "{after}");
    }
}
