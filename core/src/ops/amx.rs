//! AMX (Advanced Matrix Extensions) bf16 tile products for the opt-in reduced-precision policy
//! step: weights and activations rounded to bf16, products summed in f32 by `TDPBF16PS`
//! (16×16 f32 += 16×32 bf16 · 32×16 bf16 per instruction; ~8× the f32 FMA throughput).
//!
//! Rust has no stable AMX intrinsics, so the few instructions are inline assembly; tile
//! registers are not used by compiled code, so their state persists between the `asm!` blocks
//! of one thread. Linux hands out AMX state only after `arch_prctl(ARCH_REQ_XCOMP_PERM)`,
//! requested once per process by [`available`].
//!
//! Layouts. Weights `[n, k]` (PyTorch `[out, in]`) are packed per 16-column block as `kp/2`
//! rows of 16 bf16 pairs — row `r` holds `(W[j][2r], W[j][2r+1])` for the block's 16 columns
//! `j` (the "VNNI" B-tile layout) — with `k` zero-padded to `kp`, a multiple of 32, and `n` to
//! a multiple of 16. Activations are rounded to bf16 rows of `kp` elements, padded to a
//! multiple of 16 rows.

use std::sync::OnceLock;

/// Depth of one tile step (bf16 elements per tile row).
const TK: usize = 32;
/// Rows and columns of one f32 result tile.
const T: usize = 16;

/// Whether the AMX-BF16 path is in use: the CPU has it, the OS granted this process the tile
/// state, and the level is not capped below `amx` (`crate::cpu`: `CROSTA_ISA`, or
/// `CROSTA_NO_AMX=1`).
pub fn available() -> bool {
    crate::cpu::active() == crate::cpu::Isa::Amx
}

/// CPUID reports AMX-BF16 + AMX-TILE and the OS grants the tile state (requested once;
/// `crate::cpu::isa::detected` asks).
pub(crate) fn request_tiles() -> bool {
    static OK: OnceLock<bool> = OnceLock::new();
    *OK.get_or_init(imp::request)
}

/// The bf16 bits nearest to `v` (round to nearest even).
#[inline]
pub fn bf16_round(v: f32) -> u16 {
    let u = v.to_bits();
    let rounded = (u.wrapping_add(0x7fff + ((u >> 16) & 1)) >> 16) as u16;
    // NaN stays NaN (quiet); written as a select so conversion loops vectorize.
    let nan = (u & 0x7fff_ffff) > 0x7f80_0000;
    if nan {
        ((u >> 16) | 0x40) as u16
    } else {
        rounded
    }
}

crate::cpu::simd::multiversion! {
/// One activation row into its tile row: element `p` of `src` goes to
/// `dst[(p / TK)·T·TK + p % TK]` (the row's slot in each successive 16×32 tile), rounded to
/// bf16; the rest of the last tile row and, for an empty `src` (a padding row), all tile rows
/// `dst` reaches are zero.
fn round_tile_row(dst: &mut [u16], src: &[f32]) {
    for (s, out) in dst.chunks_mut(T * TK).enumerate() {
        let out = &mut out[..TK];
        let chunk = src.get(s * TK..).unwrap_or(&[]);
        let chunk = &chunk[..chunk.len().min(TK)];
        for (d, &v) in out.iter_mut().zip(chunk) {
            *d = bf16_round(v);
        }
        out[chunk.len()..].fill(0);
    }
}
}

/// A `[n, k]` weight in the AMX B-tile layout (see the module docs).
#[derive(Clone, Debug)]
pub struct AmxWeights {
    n: usize,
    k: usize,
    kp: usize,
    data: Vec<u16>,
}

impl AmxWeights {
    /// Packs a row-major `[n, k]` weight (rounded to bf16).
    pub fn pack(w: &[f32], n: usize, k: usize) -> AmxWeights {
        assert_eq!(
            w.len(),
            n * k,
            "AmxWeights: weight has {} ≠ {n}×{k}",
            w.len()
        );
        let kp = k.div_ceil(TK).max(1) * TK;
        let blocks = n.div_ceil(T);
        let mut data = vec![0u16; blocks * kp * T];
        for j in 0..n {
            let (cb, jj) = (j / T, j % T);
            let blk = &mut data[cb * kp * T..(cb + 1) * kp * T];
            for (p, &v) in w[j * k..(j + 1) * k].iter().enumerate() {
                // Pair row p/2, column jj, half p%2.
                blk[(p / 2) * 2 * T + 2 * jj + (p % 2)] = bf16_round(v);
            }
        }
        AmxWeights { n, k, kp, data }
    }

    /// Output features `n`.
    pub fn out_features(&self) -> usize {
        self.n
    }

    /// Input features `k`.
    pub fn in_features(&self) -> usize {
        self.k
    }

    /// The weight as f32 (its bf16 values), `[n, k]` row-major (tests and oracles).
    pub fn unpack(&self) -> Vec<f32> {
        let mut w = vec![0.0f32; self.n * self.k];
        for j in 0..self.n {
            let (cb, jj) = (j / T, j % T);
            for p in 0..self.k {
                let b = self.data[cb * self.kp * T + (p / 2) * 2 * T + 2 * jj + (p % 2)];
                w[j * self.k + p] = f32::from_bits((b as u32) << 16);
            }
        }
        w
    }

    /// Rounds `rows` rows of `x` (row stride `k`) to bf16 into `dst`, as the A operand in tile
    /// order: for each group of 16 rows, `kp/32` contiguous 16×32 tiles (1 KiB each, so a tile
    /// load reads 16 consecutive lines); padding rows and depth are zero. Returns the padded
    /// row count (a multiple of 16).
    pub fn convert_rows(&self, x: &[f32], rows: usize, dst: &mut Vec<u16>) -> usize {
        self.convert_rows_split(x, rows, dst, 1)
    }

    /// [`Self::convert_rows`] with the 16-row groups split into `parts` parts over the thread
    /// team (`crate::team::par_parts`; serial inside a parallel section).
    pub fn convert_rows_split(
        &self,
        x: &[f32],
        rows: usize,
        dst: &mut Vec<u16>,
        parts: usize,
    ) -> usize {
        let (k, kp) = (self.k, self.kp);
        assert!(
            x.len() >= rows * k,
            "AmxWeights: input has {} < {rows}×{k}",
            x.len()
        );
        let rp = rows.div_ceil(T).max(1) * T;
        // Old contents may stay: every element, padding included, is written below.
        dst.resize(rp * kp, 0);
        let groups = rp / T;
        let parts = parts.clamp(1, groups);
        let base = dst.as_mut_ptr() as usize;
        crate::team::par_parts(parts, |part| {
            let (g0, g1) = (groups * part / parts, groups * (part + 1) / parts);
            // SAFETY: parts own disjoint row groups g0..g1 of `dst` (rp·kp elements).
            let span = unsafe {
                std::slice::from_raw_parts_mut(
                    (base as *mut u16).add(g0 * T * kp),
                    (g1 - g0) * T * kp,
                )
            };
            for (gi, group) in span.chunks_exact_mut(T * kp).enumerate() {
                for r in 0..T {
                    let i = (g0 + gi) * T + r;
                    let src = if i < rows {
                        &x[i * k..(i + 1) * k]
                    } else {
                        &[][..]
                    };
                    round_tile_row(&mut group[r * TK..], src);
                }
            }
        });
        rp
    }

    /// Number of 32-column units (pairs of 16-column blocks) the products split over.
    pub fn units(&self) -> usize {
        self.n.div_ceil(2 * T)
    }

    /// For column units `lo..hi`, every 32×32 block of `x · Wᵀ` (`x` from
    /// [`Self::convert_rows`], `rows` valid rows): calls `f(i0, j0, block)` with the block's f32
    /// values at row stride 32 (rows past `rows` and columns past `n` are padding).
    ///
    /// # Safety
    /// [`available`] must have returned true; `xb` must come from `convert_rows` with `rows`.
    pub unsafe fn blocks(
        &self,
        xb: &[u16],
        rows: usize,
        lo: usize,
        hi: usize,
        mut f: impl FnMut(usize, usize, &[f32]),
    ) {
        let kp = self.kp;
        let rp = rows.div_ceil(T).max(1) * T;
        assert!(xb.len() >= rp * kp);
        let nblk = self.n.div_ceil(T);
        let mut out = [0.0f32; 4 * T * T];
        imp::configure();
        for u in lo..hi {
            let cb = 2 * u;
            let two_cols = cb + 1 < nblk;
            let b0 = self.data.as_ptr().add(cb * kp * T);
            let b1 = if two_cols { b0.add(kp * T) } else { b0 };
            for i0 in (0..rp).step_by(2 * T) {
                let two_rows = i0 + T < rp;
                let a0 = xb.as_ptr().add(i0 * kp);
                let a1 = if two_rows { a0.add(T * kp) } else { a0 };
                imp::block(
                    a0,
                    a1,
                    b0,
                    b1,
                    kp / TK,
                    two_rows,
                    two_cols,
                    out.as_mut_ptr(),
                );
                f(i0, cb * T, &out);
            }
        }
        imp::release();
    }
}

#[cfg(target_arch = "x86_64")]
mod imp {
    use std::arch::asm;

    /// The 64-byte tile configuration: palette 1, tiles 0..8 all 16 rows × 64 bytes.
    #[repr(C, align(64))]
    struct TileConfig([u8; 64]);

    const CONFIG: TileConfig = {
        let mut c = [0u8; 64];
        c[0] = 1;
        let mut t = 0;
        while t < 8 {
            c[16 + 2 * t] = 64;
            c[48 + t] = 16;
            t += 1;
        }
        TileConfig(c)
    };

    /// CPUID says AMX-BF16 and AMX-TILE, and `arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA)`
    /// succeeds (Linux ≥ 5.16).
    pub(super) fn request() -> bool {
        if !cfg!(target_os = "linux") {
            return false;
        }
        let c = std::arch::x86_64::__cpuid_count(7, 0);
        if (c.edx >> 22) & 1 == 0 || (c.edx >> 24) & 1 == 0 {
            return false;
        }
        let ret: i64;
        // SAFETY: arch_prctl (syscall 158) with ARCH_REQ_XCOMP_PERM (0x1023) and feature 18
        // only changes which xsave state the kernel lets this process use.
        unsafe {
            asm!(
                "syscall",
                inlateout("rax") 158i64 => ret,
                in("rdi") 0x1023i64,
                in("rsi") 18i64,
                lateout("rcx") _,
                lateout("r11") _,
                options(nostack)
            );
        }
        ret == 0
    }

    /// Loads the tile configuration on this thread.
    pub(super) unsafe fn configure() {
        asm!("ldtilecfg [{c}]", c = in(reg) CONFIG.0.as_ptr(), options(nostack, readonly));
    }

    /// Returns the tile state of this thread to init (so context switches save nothing).
    pub(super) unsafe fn release() {
        asm!("tilerelease", options(nostack, nomem));
    }

    /// One 32×32 (or smaller by halves) f32 block: `steps` tile steps over the A tiles at
    /// `a0`/`a1` and the B column blocks at `b0`/`b1` (both 1 KiB per tile step), stored to
    /// `out` (row stride 32 floats).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) unsafe fn block(
        a0: *const u16,
        a1: *const u16,
        b0: *const u16,
        b1: *const u16,
        steps: usize,
        two_rows: bool,
        two_cols: bool,
        out: *mut f32,
    ) {
        let sa = 64usize; // A tile row stride in bytes
        let sb = 64usize; // B pair-row stride in bytes
        asm!(
            "tilezero tmm0",
            "tilezero tmm1",
            "tilezero tmm2",
            "tilezero tmm3",
            options(nostack, nomem)
        );
        for s in 0..steps {
            let (pa0, pa1) = (a0.add(s * 512), a1.add(s * 512));
            let (pb0, pb1) = (b0.add(s * 512), b1.add(s * 512));
            match (two_rows, two_cols) {
                (true, true) => asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm5, [{a1} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) pa0, a1 = in(reg) pa1, b0 = in(reg) pb0, b1 = in(reg) pb1,
                    sa = in(reg) sa, sb = in(reg) sb, options(nostack, readonly)
                ),
                (true, false) => asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm5, [{a1} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    a0 = in(reg) pa0, a1 = in(reg) pa1, b0 = in(reg) pb0,
                    sa = in(reg) sa, sb = in(reg) sb, options(nostack, readonly)
                ),
                (false, true) => asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    a0 = in(reg) pa0, b0 = in(reg) pb0, b1 = in(reg) pb1,
                    sa = in(reg) sa, sb = in(reg) sb, options(nostack, readonly)
                ),
                (false, false) => asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    a0 = in(reg) pa0, b0 = in(reg) pb0,
                    sa = in(reg) sa, sb = in(reg) sb, options(nostack, readonly)
                ),
            }
        }
        let so = 128usize; // out row stride in bytes (32 floats)
        asm!(
            "tilestored [{o00} + {so}*1], tmm0",
            "tilestored [{o01} + {so}*1], tmm1",
            "tilestored [{o10} + {so}*1], tmm2",
            "tilestored [{o11} + {so}*1], tmm3",
            o00 = in(reg) out,
            o01 = in(reg) out.add(16),
            o10 = in(reg) out.add(16 * 32),
            o11 = in(reg) out.add(16 * 32 + 16),
            so = in(reg) so,
            options(nostack)
        );
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod imp {
    pub(super) fn request() -> bool {
        false
    }
    pub(super) unsafe fn configure() {}
    pub(super) unsafe fn release() {}
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn block(
        _: *const u16,
        _: *const u16,
        _: *const u16,
        _: *const u16,
        _: usize,
        _: bool,
        _: bool,
        _: *mut f32,
    ) {
        unreachable!("AMX is x86-64 only")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal_tensor, Rng};

    /// Blocks of `x · Wᵀ` equal the f64 product of the bf16-rounded operands, on random
    /// shapes with row, column and depth remainders (skipped where AMX is unavailable).
    #[test]
    fn blocks_match_the_product_of_rounded_operands() {
        if !available() {
            eprintln!("AMX-BF16 not available here; skipped");
            return;
        }
        let mut rng = Rng::new(7);
        for &(rows, k, n) in &[
            (1, 1, 1),
            (8, 512, 512),
            (16, 40, 33),
            (33, 96, 48),
            (70, 300, 130),
            (5, 9, 17),
        ] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.5);
            let aw = AmxWeights::pack(w.data(), n, k);
            let wr = aw.unpack();
            let xr: Vec<f32> = x
                .data()
                .iter()
                .map(|&v| f32::from_bits((bf16_round(v) as u32) << 16))
                .collect();
            let mut xb = Vec::new();
            aw.convert_rows(x.data(), rows, &mut xb);
            let mut got = vec![f32::NAN; rows * n];
            let mut seen = vec![0u8; rows * n];
            // Split the units as threads would.
            let u = aw.units();
            for (lo, hi) in [(0, u / 2), (u / 2, u)] {
                unsafe {
                    aw.blocks(&xb, rows, lo, hi, |i0, j0, blk| {
                        for i in i0..(i0 + 32).min(rows) {
                            for j in j0..(j0 + 32).min(n) {
                                got[i * n + j] = blk[(i - i0) * 32 + (j - j0)];
                                seen[i * n + j] += 1;
                            }
                        }
                    })
                };
            }
            assert!(
                seen.iter().all(|&s| s == 1),
                "{rows}x{k}x{n}: every output once"
            );
            for i in 0..rows {
                for j in 0..n {
                    let want: f64 = (0..k)
                        .map(|p| xr[i * k + p] as f64 * wr[j * k + p] as f64)
                        .sum();
                    let g = got[i * n + j] as f64;
                    assert!(
                        (g - want).abs() < 1e-4 * (k as f64).sqrt(),
                        "{rows}x{k}x{n} ({i},{j}): {g} vs {want}"
                    );
                }
            }
        }
    }

    /// `convert_rows[_split]` lay rows out in tile order with zero padding, whatever the
    /// buffer held before and however the row groups are split (no AMX needed).
    #[test]
    fn converted_rows_are_in_tile_order_with_zero_padding() {
        let mut rng = Rng::new(3);
        let mut xb = Vec::new();
        // Larger first so later conversions reuse a buffer full of stale values.
        for &(rows, k, parts) in &[(70, 300, 1), (33, 40, 3), (5, 9, 2), (16, 64, 4), (1, 1, 2)] {
            let aw = AmxWeights::pack(&vec![0.0; 3 * k], 3, k);
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let rp = aw.convert_rows_split(x.data(), rows, &mut xb, parts);
            let kp = k.div_ceil(TK) * TK;
            assert_eq!(rp, rows.div_ceil(T) * T);
            assert_eq!(xb.len(), rp * kp);
            for i in 0..rp {
                for p in 0..kp {
                    let at = (i / T) * T * kp + (p / TK) * T * TK + (i % T) * TK + p % TK;
                    let want = if i < rows && p < k {
                        bf16_round(x.data()[i * k + p])
                    } else {
                        0
                    };
                    assert_eq!(xb[at], want, "{rows}x{k} parts {parts}: row {i}, depth {p}");
                }
            }
        }
    }

    #[test]
    fn bf16_rounding_is_nearest_even() {
        assert_eq!(bf16_round(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between bf16 1.0 and 1.0078125: ties to even (1.0).
        assert_eq!(bf16_round(1.0 + 1.0 / 256.0), 0x3f80);
        assert_eq!(bf16_round(1.0 + 3.0 / 256.0), 0x3f82);
        assert_eq!(bf16_round(-2.0), 0xc000);
    }
}
