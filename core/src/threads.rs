//! Thread policy: one rayon pool (sized by `RAYON_NUM_THREADS`), and never nested parallelism.
//! Kernels called from inside a rayon worker run sequentially so threads do not multiply.

use faer::Par;
use std::cell::Cell;

thread_local! {
    /// Set on the calling thread while [`serial`] runs.
    static SERIAL: Cell<bool> = const { Cell::new(false) };
}

/// Number of threads the global pool uses (honours `RAYON_NUM_THREADS`).
pub fn num_threads() -> usize {
    rayon::current_num_threads()
}

/// True when called from inside a rayon worker, a team section (`crate::team`) or [`serial`];
/// kernels must then not spawn more work.
pub fn in_worker() -> bool {
    rayon::current_thread_index().is_some() || crate::team::in_section() || SERIAL.with(|c| c.get())
}

/// Runs `f` with every kernel it calls kept on this thread (no rayon jobs, no team section),
/// as inside a worker. For a caller that knows the other cores are busy with other processes:
/// a pipelined evaluation's policy steps while ManiSkill worker processes simulate on every
/// core, where fork-join waits on helpers the OS has not scheduled (2-core AMD EPYC: the
/// sta-small policy took 10.5 ms per batch step of 8 envs with 2 threads there, 2.3 ms on one).
/// Results are the same wherever a kernel splits its work by rows or columns, as the step
/// linears of a pipelined evaluation do (`rows_are_stepped_alike_whole_or_by_blocks` in
/// crosta-sim checks their blocks under `serial` against the whole batch with threads).
pub fn serial<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            SERIAL.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(SERIAL.with(|c| c.replace(true)));
    f()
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
    fn serial_keeps_kernels_on_the_calling_thread_and_restores_after() {
        assert!(!in_worker(), "the test thread is no worker");
        let nested = serial(|| {
            assert!(in_worker());
            assert!(matches!(par_for(usize::MAX, 0), Par::Seq));
            serial(in_worker)
        });
        assert!(nested);
        assert!(!in_worker(), "restored after serial");
        let caught = std::panic::catch_unwind(|| serial(|| panic!("inside")));
        assert!(caught.is_err());
        assert!(!in_worker(), "restored after a panic inside serial");
    }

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
