//! Pre-packed weights and the SIMD microkernels behind skinny (few-row) matrix products.
//! [`PackedMatrix`] re-lays a `[out, in]` weight once as 32-column panels the kernels stream.

use crate::threads::in_worker;
use crate::Tensor;

/// Width (output columns) of one packed panel; two AVX-512 vectors.
pub const NR: usize = 32;

/// Depth of one cache block of a packed product (a 32-column panel slice is 32 KiB).
const KC: usize = 256;

/// Rows of one cache block of a packed product (a multiple of the 12-row microkernel).
const MC: usize = 144;

/// Work (flops) below which the kernels here stay on the calling thread. A (16×512)·(512×512)
/// product (8 Mflop, ~30 µs on one core) already gains from two threads: 125 → 205 GFLOP/s
/// best-of-40 (`backend_timings` in `ops::matmul`).
pub const PAR_MIN_FLOPS: usize = 4 << 20;

/// Instruction-set path of the microkernels (`crate::cpu::Isa`; `Amx` runs the vector
/// kernels on AVX-512).
pub use crate::cpu::Isa;

/// Raw pointer that may cross threads (each thread writes a disjoint column range).
#[derive(Clone, Copy)]
struct SendPtr<T>(T);
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

/// Number of column chunks to split `units` column blocks over, for a product of `flops`.
fn split_count(flops: usize, units: usize, parallel: bool) -> usize {
    if !parallel || flops < PAR_MIN_FLOPS || in_worker() {
        return 1;
    }
    rayon::current_num_threads().min(units).max(1)
}

/// Runs `f(lo, hi)` over `units` column blocks, split into `chunks` contiguous ranges (on the
/// calling thread and the team, `crate::team`).
fn for_chunks(units: usize, chunks: usize, f: impl Fn(usize, usize) + Sync) {
    crate::team::par_parts(chunks, |c| {
        let lo = units * c / chunks;
        let hi = units * (c + 1) / chunks;
        if lo < hi {
            f(lo, hi);
        }
    });
}

/// Handles the degenerate products (no rows, columns or depth: `dst` is left, or zeroed
/// unless accumulating); returns whether there is nothing left to compute.
fn empty_product(dst: &mut [f32], m: usize, n: usize, k: usize, accumulate: bool) -> bool {
    if m == 0 || n == 0 {
        return true;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return true;
    }
    false
}

/// Row-block height for `m` rows with at most `mr` per block, balanced (16 rows → 8 + 8).
fn row_block(m: usize, mr: usize) -> usize {
    let blocks = m.div_ceil(mr);
    m.div_ceil(blocks.max(1))
}

/// `c[..m, ..ncols] (+)= a[..m, ..k] · b[..k, ..ncols]` where `b[p, j] = b[p·ldb + j]`,
/// `ncols ≤ NR`; `padded` says every `b` row is readable up to `NR` columns.
///
/// # Safety
/// Pointers must cover the described ranges; `isa` must be available.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn panel_gemm(
    isa: Isa,
    a: *const f32,
    lda: usize,
    m: usize,
    k: usize,
    b: *const f32,
    ldb: usize,
    ncols: usize,
    padded: bool,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    match isa.vector() {
        // Packed panels: the generic AVX-512 kernel, whose first row block fetches the
        // weight rows ahead (the old kernel below did not, for contiguous panels; on the
        // Ice Lake Xeon the step linears ran about 17% less CPU time with it).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 if ldb == NR => crate::cpu::avx512::panel(
            crate::cpu::avx512::F32,
            a,
            lda,
            m,
            k,
            b,
            ldb,
            if padded { NR } else { ncols },
            ncols,
            c,
            ldc,
            accumulate,
            true,
        ),
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => {
            let rb = row_block(m, 12);
            let mut i = 0;
            while i < m {
                let r = rb.min(m - i);
                x86::panel512::<false>(
                    r,
                    a.add(i * lda),
                    lda,
                    k,
                    b,
                    ldb,
                    if padded { NR } else { ncols },
                    ncols,
                    c.add(i * ldc),
                    ldc,
                    accumulate,
                );
                i += r;
            }
        }
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => crate::cpu::avx2::panel(
            crate::cpu::avx2::F32,
            a,
            lda,
            m,
            k,
            b,
            ldb,
            if padded { NR } else { ncols },
            ncols,
            c,
            ldc,
            accumulate,
        ),
        _ => {
            for i in 0..m {
                for j in 0..ncols {
                    let mut s = 0.0f32;
                    for p in 0..k {
                        s += *a.add(i * lda + p) * *b.add(p * ldb + j);
                    }
                    let o = c.add(i * ldc + j);
                    *o = if accumulate { *o + s } else { s };
                }
            }
        }
    }
}

/// Copies the `mc×kc` block of a transposed `a` (`k×m` storage, element (i, p) at
/// `a[p·lda + i]`) into `dst` as row blocks of `row_block(mc, 12)` rows: block `[i, i + r)` at
/// `dst[i·kc..]`, depth-major (`r` contiguous values per depth step), which is the order the
/// broadcasts of the `R×32` kernel read. Contiguous 12-float runs, so no transposition: the
/// in-place layout would instead step `lda` floats per depth step, a power-of-two stride at
/// typical widths that keeps the block from staying in L1.
///
/// # Safety
/// `a` covers `kc` depth rows of stride `lda` from the block origin, `mc` wide; `dst` `mc·kc`.
unsafe fn pack_a_transposed(dst: *mut f32, a: *const f32, lda: usize, mc: usize, kc: usize) {
    let rb = row_block(mc, 12);
    let mut i = 0;
    while i < mc {
        let r = rb.min(mc - i);
        let blk = dst.add(i * kc);
        // A constant run length, so each copy is a few moves rather than a `memcpy` call.
        macro_rules! runs {
            ($($n:literal)*) => {
                match r {
                    $($n => for p in 0..kc {
                        std::ptr::copy_nonoverlapping(a.add(p * lda + i), blk.add(p * $n), $n);
                    },)*
                    _ => unreachable!("row blocks have 1..=12 rows"),
                }
            };
        }
        runs!(1 2 3 4 5 6 7 8 9 10 11 12);
        i += r;
    }
}

/// [`panel_gemm`] on an A block packed by [`pack_a_transposed`]; AVX-512 only
/// (`Backend::resolve` sends other ISAs elsewhere).
///
/// # Safety
/// As [`panel_gemm`]; AVX-512F must be available.
#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
unsafe fn panel_gemm_packed_a(
    a: *const f32,
    m: usize,
    k: usize,
    b: *const f32,
    ldb: usize,
    ncols: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let rb = row_block(m, 12);
    let mut i = 0;
    while i < m {
        let r = rb.min(m - i);
        x86::panel512::<true>(
            r,
            a.add(i * k),
            r,
            k,
            b,
            ldb,
            NR,
            ncols,
            c.add(i * ldc),
            ldc,
            accumulate,
        );
        i += r;
    }
}

/// `c[..m, ..n] (+)= a[..m, ..k] · wᵀ` for `w` row-major `[n, k]` (dot products, no packing).
///
/// # Safety
/// Pointers must cover the described ranges; `isa` must be available.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn dot_gemm(
    isa: Isa,
    a: *const f32,
    lda: usize,
    m: usize,
    k: usize,
    w: *const f32,
    ldw: usize,
    n: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let isa = isa.vector();
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 | Isa::Avx2 => {
            let (mr, nc) = if isa == Isa::Avx512 { (8, 3) } else { (4, 3) };
            let rb = row_block(m, mr);
            let mut j = 0;
            while j < n {
                let cols = nc.min(n - j);
                let mut i = 0;
                while i < m {
                    let r = rb.min(m - i);
                    let (ap, wp, cp) = (a.add(i * lda), w.add(j * ldw), c.add(i * ldc + j));
                    if isa == Isa::Avx512 {
                        x86::dot512(r, cols, ap, lda, k, wp, ldw, cp, ldc, accumulate);
                    } else {
                        x86::dot256(r, cols, ap, lda, k, wp, ldw, cp, ldc, accumulate);
                    }
                    i += r;
                }
                j += cols;
            }
        }
        _ => {
            for i in 0..m {
                for j in 0..n {
                    let mut s = 0.0f32;
                    for p in 0..k {
                        s += *a.add(i * lda + p) * *w.add(j * ldw + p);
                    }
                    let o = c.add(i * ldc + j);
                    *o = if accumulate { *o + s } else { s };
                }
            }
        }
    }
}

/// Row-major `dst[m×n] (+)= a[m×k] · b`, with `b` plain `[k, n]` (`tb = false`) or `[n, k]`
/// (`tb = true`), using the unpacked kernels; splits columns over rayon when `parallel`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn skinny_gemm(
    isa: Isa,
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    tb: bool,
    accumulate: bool,
    parallel: bool,
) {
    assert!(
        isa.available(),
        "matmul: {isa:?} kernels not supported here"
    );
    assert!(dst.len() >= m * n && a.len() >= m * k && b.len() >= k * n);
    if empty_product(dst, m, n, k, accumulate) {
        return;
    }
    let (ap, bp, cp) = (
        SendPtr(a.as_ptr()),
        SendPtr(b.as_ptr()),
        SendPtr(dst.as_mut_ptr()),
    );
    if tb {
        // Column blocks of 3 (the dot kernel's width); chunk boundaries on multiples of 3.
        let units = n.div_ceil(3);
        let chunks = split_count(2 * m * k * n, units, parallel);
        for_chunks(units, chunks, |lo, hi| {
            let (j0, j1) = (lo * 3, (hi * 3).min(n));
            let (ap, bp, cp) = (ap, bp, cp);
            unsafe {
                dot_gemm(
                    isa,
                    ap.0,
                    k,
                    m,
                    k,
                    bp.0.add(j0 * k),
                    k,
                    j1 - j0,
                    cp.0.add(j0),
                    n,
                    accumulate,
                )
            }
        });
    } else {
        let units = n.div_ceil(NR);
        let chunks = split_count(2 * m * k * n, units, parallel);
        for_chunks(units, chunks, |lo, hi| {
            let (ap, bp, cp) = (ap, bp, cp);
            for pnl in lo..hi {
                let j0 = pnl * NR;
                let w = NR.min(n - j0);
                unsafe {
                    panel_gemm(
                        isa,
                        ap.0,
                        k,
                        m,
                        k,
                        bp.0.add(j0),
                        n,
                        w,
                        false,
                        cp.0.add(j0),
                        n,
                        accumulate,
                    )
                }
            }
        });
    }
}

/// A weight re-laid once for the microkernels: `ceil(out/NR)` panels, each `in × NR`
/// contiguous (row `p` of a panel holds the `NR` output columns at input `p`, zero-padded).
#[derive(Clone, Debug)]
pub struct PackedMatrix {
    out_f: usize,
    in_f: usize,
    data: Vec<f32>,
}

impl PackedMatrix {
    /// Packs a PyTorch-layout weight `w` `[out, in]` (the product is then `x · wᵀ`).
    pub fn pack(w: &Tensor) -> PackedMatrix {
        assert_eq!(
            w.rank(),
            2,
            "PackedMatrix::pack: weight must be [out, in], got {:?}",
            w.shape()
        );
        let (out_f, in_f) = (w.dim(0), w.dim(1));
        Self::pack_nk(w.data(), out_f, in_f)
    }

    /// Packs a plain row-major `b` `[k, n]` (the product is then `x · b`).
    pub fn pack_kn(b: &[f32], k: usize, n: usize) -> PackedMatrix {
        assert_eq!(
            b.len(),
            k * n,
            "PackedMatrix::pack_kn: {} ≠ {k}×{n}",
            b.len()
        );
        let mut data = vec![0.0f32; n.div_ceil(NR) * k * NR];
        pack_into(&mut data, b, k, n, false);
        PackedMatrix {
            out_f: n,
            in_f: k,
            data,
        }
    }

    /// Packs a row-major `[n, k]` slice (as [`Self::pack`] does a tensor).
    pub fn pack_nk(w: &[f32], n: usize, k: usize) -> PackedMatrix {
        assert_eq!(
            w.len(),
            k * n,
            "PackedMatrix::pack_nk: {} ≠ {n}×{k}",
            w.len()
        );
        let mut data = vec![0.0f32; n.div_ceil(NR) * k * NR];
        pack_into(&mut data, w, k, n, true);
        PackedMatrix {
            out_f: n,
            in_f: k,
            data,
        }
    }

    /// Output features (columns of the product).
    pub fn out_features(&self) -> usize {
        self.out_f
    }

    /// Input features (the contraction length).
    pub fn in_features(&self) -> usize {
        self.in_f
    }

    /// The packed panels (`ceil(out/NR)` panels of `in × NR`), for crate-internal kernels.
    pub(crate) fn panels(&self) -> &[f32] {
        &self.data
    }

    /// `out[rows×out] (+)= x[rows×in] · Wᵀ` on row-major slices, best available kernel.
    pub fn matmul_into(&self, x: &[f32], rows: usize, out: &mut [f32], accumulate: bool) {
        self.matmul_into_isa(crate::cpu::vector_isa(), x, rows, out, accumulate, true);
    }

    /// As [`Self::matmul_into`] with a forced kernel path and optional column threading.
    pub fn matmul_into_isa(
        &self,
        isa: Isa,
        x: &[f32],
        rows: usize,
        out: &mut [f32],
        accumulate: bool,
        parallel: bool,
    ) {
        packed_matmul(
            isa, &self.data, self.out_f, self.in_f, x, rows, out, accumulate, parallel,
        );
    }

    /// `x · Wᵀ + b` for `x` `[..., in]`; returns `[..., out]`.
    pub fn linear(&self, x: &Tensor, bias: Option<&Tensor>) -> Tensor {
        let (n, k) = (self.out_f, self.in_f);
        assert_eq!(
            x.shape().last().copied(),
            Some(k),
            "packed linear: input {:?} does not end in {k}",
            x.shape()
        );
        let rows = x.numel() / k.max(1);
        let mut shape = x.shape().to_vec();
        *shape.last_mut().unwrap() = n;
        let mut out = match bias {
            Some(b) => {
                assert_eq!(
                    b.shape(),
                    &[n],
                    "packed linear: bias {:?} should be [{n}]",
                    b.shape()
                );
                let mut o = Tensor::zeros(&shape);
                for row in o.data_mut().chunks_mut(n.max(1)) {
                    row.copy_from_slice(b.data());
                }
                o
            }
            None => Tensor::zeros(&shape),
        };
        // The bias is pre-loaded, so the product accumulates onto it.
        self.matmul_into(x.data(), rows, out.data_mut(), bias.is_some());
        out
    }
}

/// Fills `dst` (`(hi − lo)·k·NR` floats) with panels `lo..hi` of B, given plain `[k, n]` or,
/// when `tb`, `[n, k]`; padding columns of the last panel are zeroed.
fn pack_panels(dst: &mut [f32], b: &[f32], k: usize, n: usize, tb: bool, lo: usize, hi: usize) {
    assert_eq!(dst.len(), (hi - lo) * k * NR);
    for pnl in lo..hi {
        let j0 = pnl * NR;
        let w = NR.min(n - j0);
        let panel = &mut dst[(pnl - lo) * k * NR..(pnl - lo + 1) * k * NR];
        if tb {
            // Transpose in 64-deep slices so the written part of the panel (8 KiB) stays in L1
            // while the 32 source rows are read contiguously.
            for p0 in (0..k).step_by(64) {
                let p1 = (p0 + 64).min(k);
                for jj in 0..w {
                    let src = &b[(j0 + jj) * k + p0..(j0 + jj) * k + p1];
                    for (p, &v) in (p0..p1).zip(src) {
                        panel[p * NR + jj] = v;
                    }
                }
            }
            if w < NR {
                for p in 0..k {
                    panel[p * NR + w..(p + 1) * NR].fill(0.0);
                }
            }
        } else {
            for p in 0..k {
                let row = &mut panel[p * NR..(p + 1) * NR];
                row[..w].copy_from_slice(&b[p * n + j0..p * n + j0 + w]);
                row[w..].fill(0.0);
            }
        }
    }
}

/// Fills `dst` (`ceil(n/NR)·k·NR` floats) with all panels of B (see [`pack_panels`]).
fn pack_into(dst: &mut [f32], b: &[f32], k: usize, n: usize, tb: bool) {
    pack_panels(dst, b, k, n, tb, 0, n.div_ceil(NR));
}

/// `dst (+)= op(a) · op(b)` by packing B into a reused thread-local buffer, then the blocked
/// panel kernel (pays `k·n` copies per call; meant for many rows). A transposed `a` (`ta`,
/// AVX-512 only) is copied block by block into the kernel's order ([`pack_a_transposed`]).
/// When the product is split over threads, each thread packs the panels of its own column
/// range, so the copies run in parallel too and nothing is shared but the (read-only)
/// operands.
///
/// # Safety
/// `m`, `n`, `k` are non-zero; `dst` is valid for writes of `m·n` floats (and for reads,
/// initialized, when `accumulate`); without `accumulate` every element is written before any
/// is read, so it may be uninitialized.
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn pack_and_gemm(
    dst: *mut f32,
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
    accumulate: bool,
    parallel: bool,
) {
    thread_local! {
        static BUF: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    assert!(a.len() >= m * k && b.len() >= k * n);
    // Its one caller (`gemm_raw`) has already handled empty products.
    debug_assert!(m > 0 && n > 0 && k > 0);
    let isa = crate::cpu::vector_isa();
    assert!(
        !ta || isa == Isa::Avx512,
        "packed product with transposed lhs needs AVX-512"
    );
    BUF.with(|buf| {
        let mut buf = buf.borrow_mut();
        let units = n.div_ceil(NR);
        let len = units * k * NR;
        if buf.len() < len {
            buf.resize(len, 0.0);
        }
        let chunks = split_count(2 * m * k * n, units, parallel);
        let (xp, bp, cp) = (SendPtr(a.as_ptr()), SendPtr(buf.as_mut_ptr()), SendPtr(dst));
        for_chunks(units, chunks, |lo, hi| {
            let (xp, bp, cp) = (xp, bp, cp);
            // SAFETY: chunks own disjoint panel ranges of the buffer and column ranges of dst.
            unsafe {
                let panels =
                    std::slice::from_raw_parts_mut(bp.0.add(lo * k * NR), (hi - lo) * k * NR);
                pack_panels(panels, b, k, n, tb, lo, hi);
                blocked_chunk(isa, bp.0, n, k, xp.0, ta, m, cp.0, accumulate, lo, hi);
            }
        });
    });
}

/// `out[rows×n] (+)= x[rows×k] · B` with B given as packed panels `data`.
#[allow(clippy::too_many_arguments)]
fn packed_matmul(
    isa: Isa,
    data: &[f32],
    n: usize,
    k: usize,
    x: &[f32],
    rows: usize,
    out: &mut [f32],
    accumulate: bool,
    parallel: bool,
) {
    assert_eq!(
        x.len(),
        rows * k,
        "packed matmul: x has {} ≠ {rows}×{k}",
        x.len()
    );
    assert_eq!(
        out.len(),
        rows * n,
        "packed matmul: out has {} ≠ {rows}×{n}",
        out.len()
    );
    assert!(
        isa.available(),
        "packed matmul: {isa:?} kernels not supported here"
    );
    if empty_product(out, rows, n, k, accumulate) {
        return;
    }
    let units = n.div_ceil(NR);
    let chunks = split_count(2 * rows * k * n, units, parallel);
    let (xp, bp, cp) = (
        SendPtr(x.as_ptr()),
        SendPtr(data.as_ptr()),
        SendPtr(out.as_mut_ptr()),
    );
    for_chunks(units, chunks, |lo, hi| {
        let (xp, bp, cp) = (xp, bp, cp);
        // SAFETY: chunks write disjoint column ranges of out.
        unsafe { blocked_chunk(isa, bp.0, n, k, xp.0, false, rows, cp.0, accumulate, lo, hi) };
    });
}

/// Panels `lo..hi` of `out[rows×n] (+)= x[rows×k] · B` (B packed at `b`): blocked loops so a
/// KC-deep slice of a panel (32 KiB) stays in L1 and an MC×KC block of x in L2 while the
/// panels of this chunk stream past. With `tx`, `x` is stored transposed (`k×rows`).
///
/// # Safety
/// `b` holds all `ceil(n/NR)` panels (at least `lo..hi`), `x` `rows×k` (stored `k×rows` with
/// `tx`), `out` `rows×n`; `isa` is available, and is AVX-512 when `tx`.
#[allow(clippy::too_many_arguments)]
unsafe fn blocked_chunk(
    isa: Isa,
    b: *const f32,
    n: usize,
    k: usize,
    x: *const f32,
    tx: bool,
    rows: usize,
    out: *mut f32,
    accumulate: bool,
    lo: usize,
    hi: usize,
) {
    thread_local! {
        static A_BLOCK: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    A_BLOCK.with(|ablock| {
        let mut ablock = ablock.borrow_mut();
        if tx && ablock.len() < MC * KC {
            ablock.resize(MC * KC, 0.0);
        }
        for k0 in (0..k).step_by(KC) {
            let kc = KC.min(k - k0);
            let acc = accumulate || k0 > 0;
            for i0 in (0..rows).step_by(MC) {
                let mc = MC.min(rows - i0);
                if tx {
                    pack_a_transposed(ablock.as_mut_ptr(), x.add(k0 * rows + i0), rows, mc, kc);
                }
                for pnl in lo..hi {
                    let j0 = pnl * NR;
                    let w = NR.min(n - j0);
                    let bp = b.add(pnl * k * NR + k0 * NR);
                    let cp = out.add(i0 * n + j0);
                    if tx {
                        #[cfg(target_arch = "x86_64")]
                        panel_gemm_packed_a(ablock.as_ptr(), mc, kc, bp, NR, w, cp, n, acc);
                        #[cfg(not(target_arch = "x86_64"))]
                        unreachable!("transposed packed products need AVX-512");
                    } else {
                        let xa = x.add(i0 * k + k0);
                        panel_gemm(isa, xa, k, mc, kc, bp, NR, w, true, cp, n, acc);
                    }
                }
            }
        }
    });
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    //! AVX-512 / AVX2 microkernels; `R` (rows) and `C` (dot columns) are compile-time so the
    //! accumulators live in registers.
    #![allow(clippy::needless_range_loop)]
    use std::arch::x86_64::*;

    /// Dispatches `r` (1..=12) rows to the AVX-512 `R×32` kernel. With `TA`, `a` is
    /// depth-major: element (i, p) at `a[p·lda + i]`.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn panel512<const TA: bool>(
        r: usize,
        a: *const f32,
        lda: usize,
        k: usize,
        b: *const f32,
        ldb: usize,
        readable: usize,
        ncols: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
    ) {
        macro_rules! go {
            ($($n:literal)*) => {
                match r {
                    $($n => mk512::<$n, TA>(a, lda, k, b, ldb, readable, ncols, c, ldc, acc),)*
                    _ => unreachable!(),
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12)
    }

    /// Mask of the low `n` of 16 lanes.
    #[inline(always)]
    fn mask16(n: usize) -> u16 {
        if n >= 16 {
            u16::MAX
        } else {
            ((1u32 << n) - 1) as u16
        }
    }

    /// Rows of B fetched ahead by the `R × 32` panel kernel.
    const PREFETCH_ROWS: usize = 8;

    /// The depth loop of [`mk512`] over a fully readable 32-column panel.
    #[inline(always)]
    unsafe fn full_depth<const R: usize, const PREFETCH: bool, const TA: bool>(
        a: *const f32,
        lda: usize,
        k: usize,
        b: *const f32,
        ldb: usize,
        c0: &mut [__m512; R],
        c1: &mut [__m512; R],
    ) {
        for p in 0..k {
            let bp = b.add(p * ldb);
            if PREFETCH {
                let ahead = bp.wrapping_add(PREFETCH_ROWS * ldb) as *const i8;
                _mm_prefetch::<_MM_HINT_T0>(ahead);
                _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
            }
            let b0 = _mm512_loadu_ps(bp);
            let b1 = _mm512_loadu_ps(bp.add(16));
            for i in 0..R {
                let av = _mm512_set1_ps(a_at::<TA>(a, lda, i, p));
                c0[i] = _mm512_fmadd_ps(av, b0, c0[i]);
                c1[i] = _mm512_fmadd_ps(av, b1, c1[i]);
            }
        }
    }

    /// Element (i, p) of `a`: row-major with row stride `lda`, or with `TA` depth-major
    /// (depth stride `lda`).
    #[inline(always)]
    unsafe fn a_at<const TA: bool>(a: *const f32, lda: usize, i: usize, p: usize) -> f32 {
        if TA {
            *a.add(p * lda + i)
        } else {
            *a.add(i * lda + p)
        }
    }

    /// `R × 32` panel: per depth step, two vector loads of `b` and `R` broadcasts of `a`.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn mk512<const R: usize, const TA: bool>(
        a: *const f32,
        lda: usize,
        k: usize,
        b: *const f32,
        ldb: usize,
        readable: usize,
        ncols: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
    ) {
        let mut c0 = [_mm512_setzero_ps(); R];
        let mut c1 = [_mm512_setzero_ps(); R];
        let (l0, l1) = (mask16(readable), mask16(readable.saturating_sub(16)));
        if readable >= 32 {
            // Rows of plain B sit one `ldb` apart, often a page or more: beyond the hardware
            // stride prefetchers' reach, so fetch PREFETCH_ROWS rows ahead. Packed panels
            // (`ldb == NR`) stream contiguously and need no help.
            if ldb > super::NR {
                full_depth::<R, true, TA>(a, lda, k, b, ldb, &mut c0, &mut c1);
            } else {
                full_depth::<R, false, TA>(a, lda, k, b, ldb, &mut c0, &mut c1);
            }
        } else {
            for p in 0..k {
                let bp = b.add(p * ldb);
                let b0 = _mm512_maskz_loadu_ps(l0, bp);
                let b1 = _mm512_maskz_loadu_ps(l1, bp.add(16));
                for i in 0..R {
                    let av = _mm512_set1_ps(a_at::<TA>(a, lda, i, p));
                    c0[i] = _mm512_fmadd_ps(av, b0, c0[i]);
                    c1[i] = _mm512_fmadd_ps(av, b1, c1[i]);
                }
            }
        }
        let (s0, s1) = (mask16(ncols), mask16(ncols.saturating_sub(16)));
        for i in 0..R {
            let cp = c.add(i * ldc);
            let (mut v0, mut v1) = (c0[i], c1[i]);
            if acc {
                v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(s0, cp));
                v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(s1, cp.add(16)));
            }
            _mm512_mask_storeu_ps(cp, s0, v0);
            _mm512_mask_storeu_ps(cp.add(16), s1, v1);
        }
    }

    /// Lane mask (all-ones lanes first) selecting the low `n` of 8 lanes.
    #[inline(always)]
    unsafe fn mask8(n: usize) -> __m256i {
        const M: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
        _mm256_loadu_si256(M.as_ptr().add(8 - n.min(8)) as *const __m256i)
    }

    /// Dispatches an `r × cols` (r ≤ 8, cols ≤ 3) block to the AVX-512 dot kernel.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn dot512(
        r: usize,
        cols: usize,
        a: *const f32,
        lda: usize,
        k: usize,
        w: *const f32,
        ldw: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
    ) {
        macro_rules! go {
            ($($n:literal)*) => {
                match (r, cols) {
                    $(($n, 3) => dk512::<$n, 3>(a, lda, k, w, ldw, c, ldc, acc),
                      ($n, 2) => dk512::<$n, 2>(a, lda, k, w, ldw, c, ldc, acc),
                      ($n, 1) => dk512::<$n, 1>(a, lda, k, w, ldw, c, ldc, acc),)*
                    _ => unreachable!(),
                }
            };
        }
        go!(1 2 3 4 5 6 7 8)
    }

    /// `R × C` block of dot products over `k`, 16 lanes at a time, masked tail.
    #[target_feature(enable = "avx512f")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dk512<const R: usize, const C: usize>(
        a: *const f32,
        lda: usize,
        k: usize,
        w: *const f32,
        ldw: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
    ) {
        let mut s = [[_mm512_setzero_ps(); C]; R];
        let kf = k / 16 * 16;
        let mut p = 0;
        while p < kf {
            let mut wv = [_mm512_setzero_ps(); C];
            for (j, v) in wv.iter_mut().enumerate() {
                *v = _mm512_loadu_ps(w.add(j * ldw + p));
            }
            for i in 0..R {
                let av = _mm512_loadu_ps(a.add(i * lda + p));
                for j in 0..C {
                    s[i][j] = _mm512_fmadd_ps(av, wv[j], s[i][j]);
                }
            }
            p += 16;
        }
        if p < k {
            let m = mask16(k - p);
            let mut wv = [_mm512_setzero_ps(); C];
            for (j, v) in wv.iter_mut().enumerate() {
                *v = _mm512_maskz_loadu_ps(m, w.add(j * ldw + p));
            }
            for i in 0..R {
                let av = _mm512_maskz_loadu_ps(m, a.add(i * lda + p));
                for j in 0..C {
                    s[i][j] = _mm512_fmadd_ps(av, wv[j], s[i][j]);
                }
            }
        }
        for i in 0..R {
            for j in 0..C {
                let v = _mm512_reduce_add_ps(s[i][j]);
                let o = c.add(i * ldc + j);
                *o = if acc { *o + v } else { v };
            }
        }
    }

    /// Dispatches an `r × cols` (r ≤ 4, cols ≤ 3) block to the AVX2 dot kernel.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn dot256(
        r: usize,
        cols: usize,
        a: *const f32,
        lda: usize,
        k: usize,
        w: *const f32,
        ldw: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
    ) {
        macro_rules! go {
            ($($n:literal)*) => {
                match (r, cols) {
                    $(($n, 3) => dk256::<$n, 3>(a, lda, k, w, ldw, c, ldc, acc),
                      ($n, 2) => dk256::<$n, 2>(a, lda, k, w, ldw, c, ldc, acc),
                      ($n, 1) => dk256::<$n, 1>(a, lda, k, w, ldw, c, ldc, acc),)*
                    _ => unreachable!(),
                }
            };
        }
        go!(1 2 3 4)
    }

    /// Horizontal sum of 8 lanes.
    #[target_feature(enable = "avx2,fma")]
    fn hsum256(v: __m256) -> f32 {
        let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let d = _mm_add_ps(q, _mm_movehl_ps(q, q));
        _mm_cvtss_f32(_mm_add_ss(d, _mm_shuffle_ps(d, d, 1)))
    }

    /// `R × C` block of dot products with AVX2 FMA, 8 lanes at a time, masked tail.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn dk256<const R: usize, const C: usize>(
        a: *const f32,
        lda: usize,
        k: usize,
        w: *const f32,
        ldw: usize,
        c: *mut f32,
        ldc: usize,
        acc: bool,
    ) {
        let mut s = [[_mm256_setzero_ps(); C]; R];
        let kf = k / 8 * 8;
        let mut p = 0;
        while p < kf {
            let mut wv = [_mm256_setzero_ps(); C];
            for (j, v) in wv.iter_mut().enumerate() {
                *v = _mm256_loadu_ps(w.add(j * ldw + p));
            }
            for i in 0..R {
                let av = _mm256_loadu_ps(a.add(i * lda + p));
                for j in 0..C {
                    s[i][j] = _mm256_fmadd_ps(av, wv[j], s[i][j]);
                }
            }
            p += 8;
        }
        if p < k {
            let m = mask8(k - p);
            let mut wv = [_mm256_setzero_ps(); C];
            for (j, v) in wv.iter_mut().enumerate() {
                *v = _mm256_maskload_ps(w.add(j * ldw + p), m);
            }
            for i in 0..R {
                let av = _mm256_maskload_ps(a.add(i * lda + p), m);
                for j in 0..C {
                    s[i][j] = _mm256_fmadd_ps(av, wv[j], s[i][j]);
                }
            }
        }
        for i in 0..R {
            for j in 0..C {
                let v = hsum256(s[i][j]);
                let o = c.add(i * ldc + j);
                *o = if acc { *o + v } else { v };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::matmul::matmul_naive;

    /// Deterministic pseudo-random tensor in [-1, 1).
    use crate::testing::rand;

    fn isas() -> Vec<Isa> {
        crate::cpu::available_levels()
            .into_iter()
            .filter(|&i| i != Isa::Amx)
            .collect()
    }

    const SHAPES: &[(usize, usize, usize)] = &[
        (1, 1, 1),
        (1, 17, 33),
        (3, 5, 7),
        (8, 64, 32),
        (13, 37, 65),
        (16, 100, 47),
        (25, 19, 16),
        (2, 0, 5),
        (150, 300, 70),
    ];

    #[test]
    fn packed_matches_naive_every_path() {
        for isa in isas() {
            for (t, &(m, k, n)) in SHAPES.iter().enumerate() {
                let x = rand(&[m, k], t as u64);
                let w = rand(&[n, k], 100 + t as u64);
                let want = matmul_naive(&x, &w, false, true);
                let pw = PackedMatrix::pack(&w);
                for &par in &[false, true] {
                    let mut out = vec![f32::NAN; m * n];
                    pw.matmul_into_isa(isa, x.data(), m, &mut out, false, par);
                    let got = Tensor::from_vec(out.clone(), &[m, n]);
                    assert!(got.max_abs_diff(&want) < 1e-4, "{isa:?} {m}x{k}x{n}");
                    // Accumulate onto the previous result: doubles it.
                    pw.matmul_into_isa(isa, x.data(), m, &mut out, true, par);
                    let got = Tensor::from_vec(out, &[m, n]);
                    let want2 = Tensor::from_fn(&[m, n], |i| 2.0 * want.data()[i]);
                    assert!(got.max_abs_diff(&want2) < 2e-4, "{isa:?} acc {m}x{k}x{n}");
                }
                // Plain [k, n] packing gives the same product.
                let wt = w.t();
                let pk = PackedMatrix::pack_kn(wt.data(), k, n);
                let mut out = vec![0.0; m * n];
                pk.matmul_into_isa(isa, x.data(), m, &mut out, false, false);
                assert!(Tensor::from_vec(out, &[m, n]).max_abs_diff(&want) < 1e-4);
            }
        }
    }

    #[test]
    fn skinny_kernels_match_naive_every_path() {
        for isa in isas() {
            for (t, &(m, k, n)) in SHAPES.iter().enumerate() {
                let x = rand(&[m, k], 7 + t as u64);
                let bt = rand(&[n, k], 70 + t as u64);
                let bp = bt.t();
                let want = matmul_naive(&x, &bt, false, true);
                for &(tb, b) in &[(true, &bt), (false, &bp)] {
                    for &par in &[false, true] {
                        let mut out = vec![f32::NAN; m * n];
                        skinny_gemm(isa, &mut out, x.data(), b.data(), m, k, n, tb, false, par);
                        let got = Tensor::from_vec(out.clone(), &[m, n]);
                        assert!(
                            got.max_abs_diff(&want) < 1e-4,
                            "{isa:?} tb={tb} {m}x{k}x{n}"
                        );
                        skinny_gemm(isa, &mut out, x.data(), b.data(), m, k, n, tb, true, par);
                        let got = Tensor::from_vec(out, &[m, n]);
                        let want2 = Tensor::from_fn(&[m, n], |i| 2.0 * want.data()[i]);
                        assert!(got.max_abs_diff(&want2) < 2e-4, "{isa:?} acc tb={tb}");
                    }
                }
            }
        }
    }

    #[test]
    fn packed_linear_adds_bias_and_big_shapes_thread() {
        let x = rand(&[2, 3, 130], 1);
        let w = rand(&[300, 130], 2);
        let b = rand(&[300], 3);
        let got = PackedMatrix::pack(&w).linear(&x, Some(&b));
        assert_eq!(got.shape(), &[2, 3, 300]);
        let x2 = x.reshaped(&[6, 130]);
        let want = matmul_naive(&x2, &w, false, true);
        for i in 0..6 {
            for j in 0..300 {
                let d = got.data()[i * 300 + j] - want.data()[i * 300 + j] - b.data()[j];
                assert!(d.abs() < 1e-4);
            }
        }
        // Big enough to cross PAR_MIN_FLOPS, so the threaded split runs.
        let x = rand(&[32, 512], 4);
        let w = rand(&[520, 512], 5);
        let want = matmul_naive(&x, &w, false, true);
        let got = PackedMatrix::pack(&w).linear(&x, None);
        assert!(got.max_abs_diff(&want) < 1e-4);
    }
}
