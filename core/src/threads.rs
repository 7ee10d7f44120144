//! Thread policy: one rayon pool (sized by `RAYON_NUM_THREADS`), and never nested parallelism.
//! Kernels called from inside a rayon worker run sequentially so threads do not multiply.

use faer::Par;

/// Number of threads the global pool uses (honours `RAYON_NUM_THREADS`).
pub fn num_threads() -> usize {
    rayon::current_num_threads()
}

/// True when called from inside a rayon worker (then kernels must not spawn more work).
pub fn in_worker() -> bool {
    rayon::current_thread_index().is_some()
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
