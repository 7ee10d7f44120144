//! Thread policy: one rayon pool (sized by `RAYON_NUM_THREADS`), and never nested parallelism.
//! Kernels called from inside a rayon worker run sequentially so threads do not multiply.

use faer::Par;

/// Number of threads the global pool uses (honours `RAYON_NUM_THREADS`).
pub fn num_threads() -> usize {
    rayon::current_num_threads()
}

/// True when called from inside a rayon worker or a team section (`crate::team`); kernels
/// must then not spawn more work.
pub fn in_worker() -> bool {
    rayon::current_thread_index().is_some() || crate::team::in_section()
}

/// The faer parallelism for a kernel doing about `flops` floating-point operations:
/// sequential below `threshold` flops, inside a rayon worker, or with a single thread.
pub fn par_for(flops: usize, threshold: usize) -> Par {
    if flops < threshold || in_worker() || num_threads() <= 1 {
        Par::Seq
    } else {
        Par::rayon(0)
    }
}

/// Sets flush-to-zero and denormals-are-zero on the calling thread (x86-64 MXCSR bits 15 and
/// 6; a no-op elsewhere). Subnormal floats (|x| < 1.2e-38: far-tail softmax weights, their
/// products in backward passes) make every SIMD instruction that touches them take a
/// microcode assist, ~100× slower; training slowed 2× after a few dozen steps without this.
/// Results change only where a value would have been subnormal.
pub fn flush_denormals_on_this_thread() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: writing MXCSR's FTZ/DAZ bits changes only how subnormals are rounded; SSE is
    // always present on x86-64.
    #[allow(deprecated)]
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | 0x8040);
    }
}

/// Builds the global rayon pool (sized by `RAYON_NUM_THREADS`, as rayon's default) with
/// [`flush_denormals_on_this_thread`] on every worker, and sets it on the calling thread.
/// Returns false if the global pool already existed (its workers are then left as they are).
/// Binaries call this first thing; libraries never do.
pub fn init_threads_flushing_denormals() -> bool {
    flush_denormals_on_this_thread();
    rayon::ThreadPoolBuilder::new()
        .start_handler(|_| flush_denormals_on_this_thread())
        .build_global()
        .is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flushed_threads_turn_subnormal_results_into_zero() {
        let tiny = std::hint::black_box(1e-30f32);
        let before = std::thread::spawn(move || tiny * 1e-10).join().unwrap();
        assert!(before > 0.0 && !before.is_normal(), "{before}");
        let after = std::thread::spawn(move || {
            flush_denormals_on_this_thread();
            std::hint::black_box(tiny) * 1e-10
        })
        .join()
        .unwrap();
        if cfg!(target_arch = "x86_64") {
            assert_eq!(after, 0.0);
        }
    }
}
