//! Test helpers shared by the crates' tests and benches (not part of the engine's API):
//! a deterministic uniform tensor and the relative error the kernel oracles compare with.

use crate::Tensor;

/// Deterministic uniform [-1, 1) tensor from a local LCG (independent of `crate::rng`, so
/// test data never changes when the engine's generator does).
pub fn rand(shape: &[usize], seed: u64) -> Tensor {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(12345);
    Tensor::from_fn(shape, |_| {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    })
}

/// Deterministic uniform [-1, 1) values from the same LCG, seeded directly (the attention
/// microkernel tests' data; independent of `rand`'s seed mixing).
pub fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// max |a − b| / max(max |b|, 1e-3) (panics when the shapes differ).
pub fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.shape(), b.shape());
    let mx = b
        .data()
        .iter()
        .fold(0.0f32, |m, x| m.max(x.abs()))
        .max(1e-3);
    a.max_abs_diff(b) / mx
}
