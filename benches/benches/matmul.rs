//! Criterion bench of f32 GEMM on the policy's shapes: `gemm_slices` with plain and
//! `[out, in]` (transposed) B, and the pre-packed kernel. Throughput is reported in flop/s.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use crosta_benches::{rand_vec, MATMUL_SHAPES};
use crosta_core::ops::matmul::gemm_slices;
use crosta_core::ops::packed::PackedMatrix;
use crosta_core::Tensor;
use std::hint::black_box;
use std::time::Duration;

fn bench_matmul(c: &mut Criterion) {
    let mut g = c.benchmark_group("matmul");
    g.measurement_time(Duration::from_secs(2))
        .warm_up_time(Duration::from_millis(500))
        .sample_size(20);
    for (si, &(m, k, n)) in MATMUL_SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, si as u64);
        let w_kn = rand_vec(k * n, 10 + si as u64);
        let w_nk = rand_vec(n * k, 20 + si as u64);
        let packed = PackedMatrix::pack(&Tensor::from_vec(w_nk.clone(), &[n, k]));
        let mut out = vec![0.0f32; m * n];
        let id = format!("{m}x{k}x{n}");
        g.throughput(Throughput::Elements((2 * m * k * n) as u64));
        g.bench_function(BenchmarkId::new("plain", &id), |b| {
            b.iter(|| gemm_slices(&mut out, black_box(&x), &w_kn, m, k, n, false, false, false))
        });
        g.bench_function(BenchmarkId::new("wt", &id), |b| {
            b.iter(|| gemm_slices(&mut out, black_box(&x), &w_nk, m, k, n, false, true, false))
        });
        g.bench_function(BenchmarkId::new("packed", &id), |b| {
            b.iter(|| packed.matmul_into(black_box(&x), m, &mut out, false))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_matmul);
criterion_main!(benches);
