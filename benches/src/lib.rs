//! Shared pieces of crosta's benchmarks: the policy's GEMM shapes, deterministic inputs and a
//! wall-clock timer (median of batches) used by the criterion benches and `crosta bench`.

use std::time::{Duration, Instant};

/// The GEMM shapes `(m, k, n)` of the STA policy (batch-1 step, heads, training batch, square).
pub const MATMUL_SHAPES: [(usize, usize, usize); 4] = [
    (8, 512, 2048),
    (16, 512, 512),
    (256, 512, 2048),
    (512, 512, 512),
];

/// Deterministic pseudo-random values in [-1, 1) (an LCG; only for bench inputs).
pub fn rand_vec(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x5DEE_CE66;
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Median seconds per call of `f`, from batches of ~10 ms run for about `budget` after warm-up.
pub fn time_per_call(mut f: impl FnMut(), budget: Duration) -> f64 {
    // Warm up (caches, page faults, thread pool) and calibrate the batch size.
    let t0 = Instant::now();
    let mut calls = 0u64;
    while t0.elapsed() < budget / 10 || calls < 3 {
        f();
        calls += 1;
    }
    let per = t0.elapsed().as_secs_f64() / calls as f64;
    let batch = ((0.01 / per).ceil() as u64).max(1);
    let mut samples = Vec::new();
    let t1 = Instant::now();
    while t1.elapsed() < budget || samples.len() < 5 {
        let s = Instant::now();
        for _ in 0..batch {
            f();
        }
        samples.push(s.elapsed().as_secs_f64() / batch as f64);
    }
    samples.sort_by(|a, b| a.total_cmp(b));
    samples[samples.len() / 2]
}

/// GFLOP/s of an `m×k×n` product taking `secs`.
pub fn gflops(m: usize, k: usize, n: usize, secs: f64) -> f64 {
    2.0 * (m * k * n) as f64 / secs / 1e9
}
