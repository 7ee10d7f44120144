//! The machine's two roofs, measured: AVX2 and AVX-512 FMA throughput (independent FMA
//! chains, no memory traffic) and the read bandwidth of a buffer far larger than the caches. A policy step at
//! B = 1 is bounded by streaming its weights (bandwidth), at B = 64 by FMA throughput; the
//! bench notes quote both. Numbers only, used by ignored timing tests and benches, never
//! asserted.

use std::time::Instant;

/// GFLOP/s of AVX2 FMAs on `threads` threads (each `secs` seconds of 10 independent 8-lane
/// FMA chains: enough to cover the FMA latency × issue width); `None` without AVX2 + FMA.
pub fn avx2_fma_gflops(threads: usize, secs: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if super::detected() >= super::Isa::Avx2 {
        let per: Vec<f64> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads.max(1))
                .map(|_| s.spawn(move || unsafe { fma_loop(secs) }))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap_or(0.0)).collect()
        });
        return Some(per.iter().sum());
    }
    let _ = (threads, secs);
    None
}

/// GFLOP/s of AVX-512F FMAs on `threads` threads (as [`avx2_fma_gflops`], 16-lane
/// chains); `None` without AVX-512F (or when the `CROSTA_ISA` cap is below `avx512`, so a
/// capped run reports the peak of the path it runs).
pub fn avx512_fma_gflops(threads: usize, secs: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if super::vector_isa() >= super::Isa::Avx512 {
        let per: Vec<f64> = std::thread::scope(|s| {
            let hs: Vec<_> = (0..threads.max(1))
                .map(|_| s.spawn(move || unsafe { fma_loop512(secs) }))
                .collect();
            hs.into_iter().map(|h| h.join().unwrap_or(0.0)).collect()
        });
        return Some(per.iter().sum());
    }
    let _ = (threads, secs);
    None
}

/// The FMA GFLOP/s of the vector path the kernels use now: AVX-512 where active, else AVX2
/// (`None` on the scalar path).
pub fn active_fma_gflops(threads: usize, secs: f64) -> Option<f64> {
    avx512_fma_gflops(threads, secs).or_else(|| {
        (super::vector_isa() >= super::Isa::Avx2)
            .then(|| avx2_fma_gflops(threads, secs))
            .flatten()
    })
}

/// GFLOP of AVX2 FMAs per second of CPU time the calling thread got (about `secs` seconds
/// of the loop [`avx2_fma_gflops`] runs, on this thread): one core's peak as a rate that
/// does not count the time other processes held the core. `None` without AVX2 + FMA or where
/// the thread's CPU time cannot be read (Linux `/proc/thread-self/schedstat`).
pub fn avx2_fma_gflops_per_cpu_second(secs: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if super::detected() >= super::Isa::Avx2 {
        let c0 = thread_cpu_ns()?;
        let t0 = Instant::now();
        let gflops = unsafe { fma_loop(secs) };
        let wall = t0.elapsed().as_secs_f64();
        let cpu = (thread_cpu_ns()? - c0) as f64 / 1e9;
        return (cpu > 0.0).then(|| gflops * wall / cpu);
    }
    let _ = secs;
    None
}

/// As [`avx2_fma_gflops_per_cpu_second`] for the vector path the kernels use now (the
/// AVX-512 loop where active).
pub fn active_fma_gflops_per_cpu_second(secs: f64) -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    if super::vector_isa() >= super::Isa::Avx512 {
        let c0 = thread_cpu_ns()?;
        let t0 = Instant::now();
        let gflops = unsafe { fma_loop512(secs) };
        let wall = t0.elapsed().as_secs_f64();
        let cpu = (thread_cpu_ns()? - c0) as f64 / 1e9;
        return (cpu > 0.0).then(|| gflops * wall / cpu);
    }
    if super::vector_isa() >= super::Isa::Avx2 {
        return avx2_fma_gflops_per_cpu_second(secs);
    }
    let _ = secs;
    None
}

/// Nanoseconds this process's live threads have run on a CPU (Linux; `None` elsewhere).
pub fn process_cpu_ns() -> Option<u64> {
    let mut total = 0u64;
    for t in std::fs::read_dir("/proc/self/task").ok()? {
        let p = t.ok()?.path().join("schedstat");
        let s = std::fs::read_to_string(p).ok()?;
        total += s.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

/// Nanoseconds the calling thread has run on a CPU (Linux).
pub fn thread_cpu_ns() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// One thread's FMA GFLOP/s over about `secs` seconds.
///
/// # Safety
/// AVX2 + FMA are available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_loop(secs: f64) -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 10;
    const INNER: usize = 1 << 16;
    let mut acc = [_mm256_set1_ps(0.0); CHAINS];
    let (m, a) = (_mm256_set1_ps(0.999_999), _mm256_set1_ps(1e-7));
    let t0 = Instant::now();
    let mut rounds = 0u64;
    while t0.elapsed().as_secs_f64() < secs {
        for _ in 0..INNER {
            for v in acc.iter_mut() {
                *v = _mm256_fmadd_ps(*v, m, a);
            }
        }
        rounds += 1;
    }
    let dt = t0.elapsed().as_secs_f64();
    // Keep the chains alive.
    let mut sink = [0.0f32; 8];
    let mut s = acc[0];
    for v in &acc[1..] {
        s = _mm256_add_ps(s, *v);
    }
    _mm256_storeu_ps(sink.as_mut_ptr(), s);
    std::hint::black_box(sink);
    (rounds as f64 * INNER as f64 * CHAINS as f64 * 16.0) / dt / 1e9
}

/// One thread's AVX-512F FMA GFLOP/s over about `secs` seconds (12 independent 16-lane
/// chains: 2 FMA ports × 4-cycle latency need 8, the rest is slack).
///
/// # Safety
/// AVX-512F is available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn fma_loop512(secs: f64) -> f64 {
    use std::arch::x86_64::*;
    const CHAINS: usize = 12;
    const INNER: usize = 1 << 16;
    let mut acc = [_mm512_set1_ps(0.0); CHAINS];
    let (m, a) = (_mm512_set1_ps(0.999_999), _mm512_set1_ps(1e-7));
    let t0 = Instant::now();
    let mut rounds = 0u64;
    while t0.elapsed().as_secs_f64() < secs {
        for _ in 0..INNER {
            for v in acc.iter_mut() {
                *v = _mm512_fmadd_ps(*v, m, a);
            }
        }
        rounds += 1;
    }
    let dt = t0.elapsed().as_secs_f64();
    let mut s = acc[0];
    for v in &acc[1..] {
        s = _mm512_add_ps(s, *v);
    }
    std::hint::black_box(_mm512_reduce_add_ps(s));
    (rounds as f64 * INNER as f64 * CHAINS as f64 * 32.0) / dt / 1e9
}

/// GB/s reading `mib` MiB (split over `threads` threads, each summing its contiguous part),
/// best of `reps` passes.
pub fn read_gbs(threads: usize, mib: usize, reps: usize) -> f64 {
    let n = mib << 18; // f32 elements
    let buf: Vec<f32> = (0..n).map(|i| (i % 7) as f32).collect();
    let threads = threads.max(1);
    let mut best = f64::MAX;
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        std::thread::scope(|s| {
            for part in buf.chunks(n.div_ceil(threads)) {
                s.spawn(move || {
                    let sum = super::simd::simd(|| {
                        let mut acc = [0.0f32; 16];
                        for c in part.chunks_exact(16) {
                            for i in 0..16 {
                                acc[i] += c[i];
                            }
                        }
                        acc.iter().sum::<f32>()
                    });
                    std::hint::black_box(sum);
                });
            }
        });
        best = best.min(t0.elapsed().as_secs_f64());
    }
    (n * 4) as f64 / best / 1e9
}

#[cfg(test)]
mod timing {
    /// Prints the roofs: `cargo test --release -p crosta-core machine_roofs -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn machine_roofs() {
        for t in [1, 2] {
            eprintln!(
                "{t} thread(s): AVX2 FMA {:?} GFLOP/s, AVX-512 FMA {:?} GFLOP/s, read {:.1} GB/s (512 MiB)",
                super::avx2_fma_gflops(t, 1.0),
                super::avx512_fma_gflops(t, 1.0),
                super::read_gbs(t, 512, 5)
            );
        }
        // One core's peaks per second of CPU time the thread got (meaningful when other
        // processes share the cores; wall-time peaks are not then).
        let avx512 = (super::super::vector_isa() >= super::super::Isa::Avx512)
            .then(|| super::active_fma_gflops_per_cpu_second(1.0))
            .flatten();
        eprintln!(
            "per CPU-second, 1 core: AVX2 FMA {:?} GFLOP/s, AVX-512 FMA {:?} GFLOP/s",
            super::avx2_fma_gflops_per_cpu_second(1.0),
            avx512
        );
    }
}
