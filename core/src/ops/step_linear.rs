//! Inference linears on pre-packed weights for policy step mode: `y (+)= act(x · Wᵀ + b)`
//! with the bias, activation and residual add fused into one pass, the output written with any
//! row stride (straight into a token slot of a larger buffer), and the column panels split
//! over the rayon pool even for a handful of rows.
//!
//! Why a separate path: at batch 1 a step multiplies 8–16 rows by ~90 MB of weights, so it is
//! bound by streaming the weights from memory, not by flops; the generic GEMM entry points stay
//! on one thread below 12 Mflop and re-dispatch per call. Here a [`PackedLinear`] keeps the
//! weight as [`PackedMatrix`] panels (packed once when a step state is built), several
//! same-input projections can be concatenated into one (fewer passes over the input and one
//! dispatch), and both threads stream disjoint panel ranges.

use crate::cpu::{vector_isa, Isa};
use crate::ops::activation::gelu_scalar;
use crate::ops::amx::{self, bf16_round, AmxWeights};
use crate::ops::packed::{panel_gemm, PackedMatrix, NR};
use crate::threads::{in_worker, num_threads};
use crate::Tensor;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};

/// Depth of one cache block (a 32-column panel slice is then 32 KiB).
const KC: usize = 256;
/// Rows of one cache block (a multiple of the 12-row microkernel).
const MC: usize = 144;
/// Panels per cache group: 4 × 32 columns × 512 deep = 256 KiB of weights.
const GROUP: usize = 4;
/// Weight elements above which a product is split over threads whatever its row count: at
/// B = 1 the paper config (512×512 and up) is bandwidth-bound and gains from both cores'
/// streams, while the small config's 128-wide layers lost 2× to fork-join waits (ManiSkill
/// rollout, sta-small B = 1: 1260 µs per step on 2 threads vs 671 µs sequential).
const PAR_MIN_WEIGHTS: usize = 1 << 18;
/// Rows from which a bf16 / int8 panel slice is widened to f32 (then the f32 kernel) rather
/// than in registers by every 6-row block, where the path widens at all ([`Widen`]).
const WIDEN_MIN_ROWS: usize = 24;

/// How bf16 / int8 weights reach the f32 FMAs on many rows (≥ [`WIDEN_MIN_ROWS`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
enum Widen {
    /// This path's default: `Registers` on AVX2, `Block` on AVX-512 and the portable loops.
    Auto = 0,
    /// In registers by the generic microkernel, at every row count. On the AMD EPYC (Zen 3)
    /// this was 1.5–6% faster than f32 on the paper-width shapes (512 and 2048 deep, 8–1024
    /// rows, one thread) while both widened copies below were 1–5% slower (session 12,
    /// `widen_switch_rates`): half / a quarter of the bytes keep a 256-deep slice in L1.
    Registers = 1,
    /// Each `KC × NR` slice widened once per `MC`-row block into L1 (the path since session 9;
    /// measured on the Ice Lake Xeon's AVX-512 path).
    Block = 2,
    /// Each depth slice of a panel group widened once for all row blocks
    /// ([`PackedLinear::group_widened`]); on Zen 3 no faster than `Block` (session 12).
    Once = 3,
}

/// The widening in use (`Auto` until a test or `CROSTA_WIDEN` sets it); read via [`widen`].
static WIDEN: AtomicU8 = AtomicU8::new(Widen::Auto as u8);

/// The widening for `isa`: `CROSTA_WIDEN=registers|block|once` (read once; an A/B switch for
/// timings), else the path's default.
fn widen(isa: Isa) -> Widen {
    static INIT: std::sync::Once = std::sync::Once::new();
    INIT.call_once(|| {
        let w = match std::env::var("CROSTA_WIDEN").as_deref() {
            Ok("registers") => Widen::Registers,
            Ok("block") => Widen::Block,
            Ok("once") => Widen::Once,
            _ => return,
        };
        WIDEN.store(w as u8, Ordering::Relaxed);
    });
    match WIDEN.load(Ordering::Relaxed) {
        1 => Widen::Registers,
        2 => Widen::Block,
        3 => Widen::Once,
        _ if isa == Isa::Avx2 => Widen::Registers,
        _ => Widen::Block,
    }
}

/// Held by the tests that set [`WIDEN`] (one at a time).
#[cfg(test)]
static WIDEN_SWITCHES: std::sync::Mutex<()> = std::sync::Mutex::new(());
/// Rows from which the input is copied at a padded stride ([`padded_stride`]) first.
const PAD_MIN_ROWS: usize = 24;
/// Whether many-row inputs get the padded copy (crate-private switch for A/B timings).
static PAD_INPUT: AtomicBool = AtomicBool::new(true);
/// Flops above which a product is split over threads (≈ 80 µs of single-core work).
const PAR_MIN_FLOPS: usize = 1 << 23;

/// Activation applied after the bias (before any residual add).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Epilogue {
    /// Plain `x · Wᵀ + b`.
    None,
    /// GELU (exact erf form, as `ops::activation::gelu`).
    Gelu,
    /// max(·, 0).
    Relu,
}

/// How a step linear holds its weight (biases and activations stay f32 in every format).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum WeightFormat {
    /// f32 panels.
    #[default]
    F32,
    /// bf16 ([`PackedLinear::to_bf16`]: AMX tiles where available, else widened panels).
    Bf16,
    /// int8 with per-output-channel scales ([`PackedLinear::to_int8`]).
    Int8,
}

/// A `[out, in]` weight packed for the panel kernels, with its bias.
#[derive(Clone, Debug)]
pub struct PackedLinear {
    out_f: usize,
    in_f: usize,
    w: Panels,
    bias: Option<Vec<f32>>,
}

/// The weight: f32, bf16 or int8 panels (same layout: `ceil(out/NR)` panels of `in × NR`),
/// or bf16 AMX B tiles (`ops::amx`).
#[derive(Clone, Debug)]
enum Panels {
    F32(PackedMatrix),
    Bf16(Vec<u16>),
    /// int8 weights `q` with one scale per output column (`w[j, p] = q · scales[j]`; the
    /// scales padded with zeros to whole panels).
    Int8 {
        q: Vec<i8>,
        scales: Vec<f32>,
    },
    Amx(AmxWeights),
}

/// Quantizes `w` `[n, k]` to int8 per output row (symmetric, round to nearest):
/// `scale_j = max_p |w[j, p]| / 127`, `q = round(w / scale_j)`; each weight then moves by at
/// most `scale_j / 2 = max_p |w[j, p]| / 254`. Returns `(q, scales)`.
pub fn quantize_int8_rows(w: &[f32], n: usize, k: usize) -> (Vec<i8>, Vec<f32>) {
    assert_eq!(w.len(), n * k, "quantize_int8_rows: {} ≠ {n}×{k}", w.len());
    let mut q = vec![0i8; n * k];
    let mut scales = vec![0.0f32; n];
    for j in 0..n {
        let row = &w[j * k..(j + 1) * k];
        let amax = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let scale = amax / 127.0;
        scales[j] = scale;
        if scale > 0.0 && scale.is_finite() {
            for (d, &v) in q[j * k..(j + 1) * k].iter_mut().zip(row) {
                *d = (v / scale).round().clamp(-127.0, 127.0) as i8;
            }
        }
    }
    (q, scales)
}

impl PackedLinear {
    /// Packs PyTorch-layout `w` `[out, in]` and an optional bias `[out]`.
    pub fn new(w: &Tensor, bias: Option<&Tensor>) -> PackedLinear {
        Self::cat(&[(w, bias)])
    }

    /// One linear whose outputs are the concatenation of `parts` (same input width, in
    /// order): e.g. q, k, v projections of the same tokens as one `[3d, d]` product.
    /// A part without bias contributes zeros to the concatenated bias.
    pub fn cat(parts: &[(&Tensor, Option<&Tensor>)]) -> PackedLinear {
        assert!(!parts.is_empty(), "PackedLinear::cat: no parts");
        let in_f = parts[0].0.shape().get(1).copied().unwrap_or(0);
        let mut w = Vec::new();
        let mut bias = Vec::new();
        let any_bias = parts.iter().any(|p| p.1.is_some());
        for (i, (pw, pb)) in parts.iter().enumerate() {
            assert!(
                pw.rank() == 2 && pw.dim(1) == in_f,
                "PackedLinear::cat: part {i} weight {:?} is not [out, {in_f}]",
                pw.shape()
            );
            w.extend_from_slice(pw.data());
            match pb {
                Some(b) => {
                    assert_eq!(
                        b.shape(),
                        &[pw.dim(0)],
                        "PackedLinear::cat: part {i} bias {:?} should be [{}]",
                        b.shape(),
                        pw.dim(0)
                    );
                    bias.extend_from_slice(b.data());
                }
                None => bias.resize(bias.len() + pw.dim(0), 0.0),
            }
        }
        let out_f = w.len() / in_f.max(1);
        PackedLinear {
            out_f,
            in_f,
            w: Panels::F32(PackedMatrix::pack_nk(&w, out_f, in_f)),
            bias: any_bias.then_some(bias),
        }
    }

    /// The same layer in reduced precision: its weight rounded to bf16 (round to nearest
    /// even, each weight moves by at most 2⁻⁸ relative; bias stays f32, products accumulate
    /// in f32): half the bytes streamed per step. On CPUs with AMX-BF16 the activations are
    /// rounded to bf16 as well and the products run on the tile unit ([`Self::to_bf16_amx`]);
    /// elsewhere activations stay f32 ([`Self::to_bf16_panels`]).
    pub fn to_bf16(&self) -> PackedLinear {
        self.to_bf16_amx().unwrap_or_else(|| self.to_bf16_panels())
    }

    /// This layer in `format` (`F32` keeps it as it is).
    pub fn into_format(self, format: WeightFormat) -> PackedLinear {
        match format {
            WeightFormat::F32 => self,
            WeightFormat::Bf16 => self.to_bf16(),
            WeightFormat::Int8 => self.to_int8(),
        }
    }

    /// bf16 weight panels, f32 activations (AVX-512, AVX2 or portable kernels).
    pub fn to_bf16_panels(&self) -> PackedLinear {
        let w = match &self.w {
            Panels::Bf16(w) => w.clone(),
            _ => PackedMatrix::pack_nk(&self.weight_rows(), self.out_f, self.in_f)
                .panels()
                .iter()
                .map(|&v| bf16_round(v))
                .collect(),
        };
        PackedLinear {
            w: Panels::Bf16(w),
            bias: self.bias.clone(),
            ..*self
        }
    }

    /// The same layer with int8 weights, one f32 scale per output channel
    /// ([`quantize_int8_rows`]: each weight moves by at most `max_p |w[j, p]| / 254`); bias
    /// and activations stay f32, products accumulate in f32 and are scaled per column at the
    /// store: a quarter of the f32 bytes streamed per step.
    pub fn to_int8(&self) -> PackedLinear {
        let (n, k) = (self.out_f, self.in_f);
        let (q_rows, row_scales) = quantize_int8_rows(&self.weight_rows(), n, k);
        let units = n.div_ceil(NR);
        let mut q = vec![0i8; units * k * NR];
        for j in 0..n {
            for p in 0..k {
                q[(j / NR) * k * NR + p * NR + j % NR] = q_rows[j * k + p];
            }
        }
        let mut scales = vec![0.0f32; units * NR];
        scales[..n].copy_from_slice(&row_scales);
        PackedLinear {
            w: Panels::Int8 { q, scales },
            bias: self.bias.clone(),
            ..*self
        }
    }

    /// bf16 weights and activations on AMX tiles; `None` where AMX is unavailable.
    pub fn to_bf16_amx(&self) -> Option<PackedLinear> {
        amx::available().then(|| PackedLinear {
            w: Panels::Amx(AmxWeights::pack(&self.weight_rows(), self.out_f, self.in_f)),
            bias: self.bias.clone(),
            ..*self
        })
    }

    /// The weight as f32 `[out, in]` rows (bf16 values widened, int8 values times their
    /// scales): the oracle's weights for this layer.
    pub fn weight_rows(&self) -> Vec<f32> {
        let (n, k) = (self.out_f, self.in_f);
        // Element (j, q) of a panel layout: panel j/NR, row q, column j%NR.
        let unpanel = |at: &dyn Fn(usize) -> f32| {
            let mut w = vec![0.0f32; n * k];
            for j in 0..n {
                for q in 0..k {
                    w[j * k + q] = at((j / NR) * k * NR + q * NR + j % NR);
                }
            }
            w
        };
        match &self.w {
            Panels::F32(p) => unpanel(&|i| p.panels()[i]),
            Panels::Bf16(w) => unpanel(&|i| bf16_value(w[i])),
            Panels::Int8 { q, scales } => unpanel(&|i| {
                let j = (i / (k * NR)) * NR + i % NR;
                q[i] as f32 * scales[j]
            }),
            Panels::Amx(a) => a.unpack(),
        }
    }

    /// Whether the weight is held in bf16.
    pub fn is_bf16(&self) -> bool {
        matches!(self.w, Panels::Bf16(_) | Panels::Amx(_))
    }

    /// Whether the weight is held in int8 ([`Self::to_int8`]).
    pub fn is_int8(&self) -> bool {
        matches!(self.w, Panels::Int8 { .. })
    }

    /// Whether the product runs on AMX tiles (activations rounded to bf16 too).
    pub fn is_amx(&self) -> bool {
        matches!(self.w, Panels::Amx(_))
    }

    /// Output features.
    pub fn out_features(&self) -> usize {
        self.out_f
    }

    /// Input features.
    pub fn in_features(&self) -> usize {
        self.in_f
    }

    /// `y = act(x · Wᵀ + b)` (or `y += act(…)` when `accumulate`) for `rows` rows of `x`
    /// (row stride `in`); output row `i` is `y[i·ldy .. i·ldy + out]` (`ldy ≥ out`, other
    /// elements untouched).
    pub fn forward_into(
        &self,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        act: Epilogue,
        accumulate: bool,
    ) {
        let (n, k) = (self.out_features(), self.in_features());
        assert!(
            x.len() >= rows * k,
            "PackedLinear: input has {} floats, expected {rows}×{k}",
            x.len()
        );
        assert!(
            ldy >= n && (rows == 0 || y.len() >= (rows - 1) * ldy + n),
            "PackedLinear: output has {} floats for {rows} rows of {n} at stride {ldy}",
            y.len()
        );
        if rows == 0 || n == 0 {
            return;
        }
        if let Panels::Amx(aw) = &self.w {
            self.forward_amx(aw, x, rows, y, ldy, act, accumulate);
            return;
        }
        let units = n.div_ceil(NR);
        let chunks = self.chunks(rows, units);
        let yp = SendPtr(y.as_mut_ptr());
        let run = |x: &[f32], lda: usize| {
            let xp = SendPtr(x.as_ptr());
            crate::team::par_parts(chunks, |c| {
                let (lo, hi) = (units * c / chunks, units * (c + 1) / chunks);
                if lo < hi {
                    // SAFETY: chunks write disjoint column ranges [lo·NR, hi·NR) of y; the
                    // extents were checked above, `x` holds `rows` rows at stride `lda`.
                    unsafe { self.columns(xp, lda, rows, yp, ldy, lo, hi, act, accumulate) };
                }
            });
        };
        // Many rows at a width whose row stride is a multiple of 4 KiB (2048, the FFN's wide
        // input): every row of a row block then falls into the same L1 sets (and a few L2
        // sets), so the block the kernel re-reads keeps missing. Copy the input once at a
        // padded stride (one pass over x, against `out` FMAs per element).
        let aliasing = k > 0 && (k * 4) % 4096 == 0;
        if rows < PAD_MIN_ROWS || !aliasing || !PAD_INPUT.load(Ordering::Relaxed) {
            run(x, k);
            return;
        }
        XPAD.with(|buf| {
            let mut buf = buf.borrow_mut();
            let lda = padded_stride(k);
            buf.resize(rows * lda, 0.0);
            for (dst, src) in buf.chunks_exact_mut(lda).zip(x.chunks_exact(k)) {
                dst[..k].copy_from_slice(src);
            }
            run(&buf, lda);
        });
    }

    /// How many parts a product of `rows` rows over `units` column units splits into: one
    /// unless it is big enough (weights or flops) and not already inside a parallel section;
    /// else a few per thread, so a descheduled thread's share can be taken over.
    fn chunks(&self, rows: usize, units: usize) -> usize {
        let (n, k) = (self.out_f, self.in_f);
        let threads = num_threads();
        let parallel = threads > 1
            && !in_worker()
            && (k * n >= PAR_MIN_WEIGHTS || 2 * rows * k * n >= PAR_MIN_FLOPS);
        if parallel {
            units.min(4 * threads)
        } else {
            1
        }
    }

    /// [`Self::forward_into`] on AMX tiles: `x` rounded to bf16 once (shared by the threads),
    /// then 32-column units split over the team; each 32×32 f32 block gets the epilogue while
    /// it is in L1.
    #[allow(clippy::too_many_arguments)]
    fn forward_amx(
        &self,
        aw: &AmxWeights,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        ldy: usize,
        act: Epilogue,
        accumulate: bool,
    ) {
        thread_local! {
            static XB: std::cell::RefCell<Vec<u16>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        let n = self.out_features();
        let units = aw.units();
        let chunks = self.chunks(rows, units);
        let yp = SendPtr(y.as_mut_ptr());
        let bias = self.bias.as_deref();
        XB.with(|xb| {
            let mut xb = xb.borrow_mut();
            aw.convert_rows_split(x, rows, &mut xb, chunks);
            let xb: &[u16] = &xb;
            crate::team::par_parts(chunks, |c| {
                let (lo, hi) = (units * c / chunks, units * (c + 1) / chunks);
                if lo >= hi {
                    return;
                }
                // The whole SendPtr, not its raw-pointer field, is captured below.
                #[allow(clippy::redundant_locals)]
                let yp = yp;
                let epilogue = |i0: usize, j0: usize, blk: &[f32]| {
                    let j1 = (j0 + 32).min(n);
                    for i in i0..(i0 + 32).min(rows) {
                        // SAFETY: units own disjoint column ranges; row i < rows at stride
                        // ldy ≥ n was checked by the caller.
                        let row = unsafe {
                            std::slice::from_raw_parts_mut(yp.0.add(i * ldy + j0), j1 - j0)
                        };
                        let src = &blk[(i - i0) * 32..(i - i0) * 32 + (j1 - j0)];
                        let bias = bias.map_or(&[][..], |b| &b[j0..j1]);
                        finish_row(row, src, bias, act, accumulate);
                    }
                };
                // SAFETY: AMX is available (this layer was built by `to_bf16_amx`) and `xb`
                // came from `convert_rows` with `rows`.
                unsafe { aw.blocks(xb, rows, lo, hi, epilogue) };
            });
        });
    }

    /// [`Self::forward_into`] into a fresh `[rows, out]` vector.
    pub fn forward(&self, x: &[f32], rows: usize, act: Epilogue) -> Vec<f32> {
        let n = self.out_features();
        let mut y = vec![0.0f32; rows * n];
        self.forward_into(x, rows, &mut y, n, act, false);
        y
    }

    /// Panels `lo..hi` (output columns `lo·NR .. min(hi·NR, out)`) of the product.
    ///
    /// # Safety
    /// `x` covers `rows` rows of `in` at stride `lda`, `y` covers `rows` rows at stride
    /// `ldy`; no other thread touches these columns.
    #[allow(clippy::too_many_arguments)]
    unsafe fn columns(
        &self,
        x: SendPtr<*const f32>,
        lda: usize,
        rows: usize,
        y: SendPtr<*mut f32>,
        ldy: usize,
        lo: usize,
        hi: usize,
        act: Epilogue,
        accumulate: bool,
    ) {
        let isa = vector_isa();
        let reduced = matches!(self.w, Panels::Bf16(_) | Panels::Int8 { .. });
        let mode = if reduced {
            widen(isa)
        } else {
            Widen::Registers
        };
        let widen_once = mode == Widen::Once
            && rows >= WIDEN_MIN_ROWS
            && self.in_f > 0
            && !(accumulate && act != Epilogue::None);
        // Panel groups outermost: a group's weights (≤ 256 KiB) are read from memory once and
        // stay in L2 while every row block passes over them (the weights of a policy step do
        // not fit in cache, the activations do).
        for g0 in (lo..hi).step_by(GROUP) {
            let g1 = (g0 + GROUP).min(hi);
            if widen_once {
                self.group_widened(x, lda, rows, y, ldy, g0, g1, act, accumulate, isa);
                continue;
            }
            for i0 in (0..rows).step_by(MC) {
                let mc = MC.min(rows - i0);
                self.block(x, lda, i0, mc, y, ldy, g0, g1, act, accumulate, isa, mode);
            }
        }
    }

    /// All rows × panels `g0..g1` of a bf16 / int8 product on many rows: per depth slice, the
    /// group's panel slices are widened to f32 once (`GROUP × KC × NR` floats, 128 KiB: in
    /// L2) and every row block runs the f32 kernel over them, so the widening is paid once
    /// per weight rather than once per row block (a B = 64 step has 4–8 blocks of `MC` rows);
    /// then the epilogue. Not for an activation with accumulate (`block` keeps old values).
    ///
    /// # Safety
    /// As [`Self::columns`]; the weight is bf16 or int8 panels and `in > 0`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn group_widened(
        &self,
        x: SendPtr<*const f32>,
        lda: usize,
        rows: usize,
        y: SendPtr<*mut f32>,
        ldy: usize,
        g0: usize,
        g1: usize,
        act: Epilogue,
        accumulate: bool,
        isa: Isa,
    ) {
        let (n, k) = (self.out_features(), self.in_features());
        WIDE.with(|buf| {
            let mut buf = buf.borrow_mut();
            buf.resize(GROUP * KC * NR, 0.0);
            for k0 in (0..k).step_by(KC) {
                let kc = KC.min(k - k0);
                for pnl in g0..g1 {
                    let (c0, off) = (pnl * NR, pnl * k * NR + k0 * NR);
                    let dst = &mut buf[(pnl - g0) * KC * NR..][..kc * NR];
                    match &self.w {
                        Panels::Bf16(w) => widen_bf16(&w[off..off + kc * NR], dst),
                        Panels::Int8 { q, scales } => {
                            widen_int8(&q[off..off + kc * NR], &scales[c0..c0 + NR], dst)
                        }
                        _ => unreachable!("group_widened takes bf16 / int8 panels"),
                    }
                }
                let acc = accumulate || k0 > 0;
                for i0 in (0..rows).step_by(MC) {
                    let mc = MC.min(rows - i0);
                    let xa = x.0.add(i0 * lda + k0);
                    for pnl in g0..g1 {
                        let c0 = pnl * NR;
                        let (ya, bp) = (
                            y.0.add(i0 * ldy + c0),
                            buf.as_ptr().add((pnl - g0) * KC * NR),
                        );
                        #[cfg(target_arch = "x86_64")]
                        if isa == Isa::Avx512 && generic512() {
                            crate::cpu::avx512::panel(
                                crate::cpu::avx512::F32,
                                xa,
                                lda,
                                mc,
                                kc,
                                bp,
                                NR,
                                NR,
                                NR.min(n - c0),
                                ya,
                                ldy,
                                acc,
                                false,
                            );
                            continue;
                        }
                        panel_gemm(
                            isa,
                            xa,
                            lda,
                            mc,
                            kc,
                            bp,
                            NR,
                            NR.min(n - c0),
                            true,
                            ya,
                            ldy,
                            acc,
                        );
                    }
                }
            }
        });
        let (j0, j1) = (g0 * NR, (g1 * NR).min(n));
        let bias = self.bias.as_deref().map_or(&[][..], |b| &b[j0..j1]);
        if bias.is_empty() && act == Epilogue::None {
            return;
        }
        for i in 0..rows {
            let row = std::slice::from_raw_parts_mut(y.0.add(i * ldy + j0), j1 - j0);
            epilogue_row(row, bias, &[], act);
        }
    }

    /// Rows `i0..i0+mc` × panels `g0..g1` of the product, then the epilogue on that block.
    ///
    /// # Safety
    /// As [`Self::columns`].
    #[allow(clippy::too_many_arguments)]
    unsafe fn block(
        &self,
        x: SendPtr<*const f32>,
        lda: usize,
        i0: usize,
        mc: usize,
        y: SendPtr<*mut f32>,
        ldy: usize,
        g0: usize,
        g1: usize,
        act: Epilogue,
        accumulate: bool,
        isa: Isa,
        mode: Widen,
    ) {
        let (n, k) = (self.out_features(), self.in_features());
        let (j0, j1) = (g0 * NR, (g1 * NR).min(n));
        let w = j1 - j0;
        // With an activation and accumulate, the product goes to y first and the epilogue
        // needs the old value: keep the block's old values aside.
        let fused_acc = accumulate && (act != Epilogue::None);
        let mut old = Vec::new();
        if fused_acc {
            old.reserve(mc * w);
            for i in i0..i0 + mc {
                old.extend_from_slice(std::slice::from_raw_parts(y.0.add(i * ldy + j0), w));
            }
        }
        if k == 0 && (fused_acc || !accumulate) {
            for i in i0..i0 + mc {
                std::slice::from_raw_parts_mut(y.0.add(i * ldy + j0), w).fill(0.0);
            }
        }
        for k0 in (0..k).step_by(KC) {
            let kc = KC.min(k - k0);
            let acc = (accumulate && !fused_acc) || k0 > 0;
            let xa = x.0.add(i0 * lda + k0);
            for pnl in g0..g1 {
                let c0 = pnl * NR;
                let (ya, off) = (y.0.add(i0 * ldy + c0), pnl * k * NR + k0 * NR);
                match &self.w {
                    #[cfg(target_arch = "x86_64")]
                    Panels::F32(p) if isa == Isa::Avx512 && generic512() => {
                        crate::cpu::avx512::panel(
                            crate::cpu::avx512::F32,
                            xa,
                            lda,
                            mc,
                            kc,
                            p.panels().as_ptr().add(off),
                            NR,
                            NR,
                            NR.min(n - c0),
                            ya,
                            ldy,
                            acc,
                            true,
                        )
                    }
                    Panels::F32(p) => panel_gemm(
                        isa,
                        xa,
                        lda,
                        mc,
                        kc,
                        p.panels().as_ptr().add(off),
                        NR,
                        NR.min(n - c0),
                        true,
                        ya,
                        ldy,
                        acc,
                    ),
                    Panels::Amx(_) => unreachable!("AMX layers take forward_amx"),
                    // Many rows: widen the slice once into L1 and run the f32 kernel over
                    // all of them (in-register widening per 6-row block costs vector ops
                    // that compete with the FMAs once the product is compute-bound).
                    Panels::Int8 { .. } | Panels::Bf16(_)
                        if mc >= WIDEN_MIN_ROWS && mode != Widen::Registers =>
                    {
                        WIDE.with(|buf| {
                            let mut buf = buf.borrow_mut();
                            buf.resize(KC * NR, 0.0);
                            let dst = &mut buf[..kc * NR];
                            match &self.w {
                                Panels::Bf16(w) => widen_bf16(&w[off..off + kc * NR], dst),
                                Panels::Int8 { q, scales } => {
                                    widen_int8(&q[off..off + kc * NR], &scales[c0..c0 + NR], dst)
                                }
                                _ => unreachable!(),
                            }
                            #[cfg(target_arch = "x86_64")]
                            if isa == Isa::Avx512 && generic512() {
                                // The widened slice is in L1: no prefetch.
                                crate::cpu::avx512::panel(
                                    crate::cpu::avx512::F32,
                                    xa,
                                    lda,
                                    mc,
                                    kc,
                                    buf.as_ptr(),
                                    NR,
                                    NR,
                                    NR.min(n - c0),
                                    ya,
                                    ldy,
                                    acc,
                                    false,
                                );
                                return;
                            }
                            panel_gemm(
                                isa,
                                xa,
                                lda,
                                mc,
                                kc,
                                buf.as_ptr(),
                                NR,
                                NR.min(n - c0),
                                true,
                                ya,
                                ldy,
                                acc,
                            )
                        })
                    }
                    Panels::Int8 { q, scales } => int8_panel_gemm(
                        isa,
                        xa,
                        lda,
                        mc,
                        kc,
                        q.as_ptr().add(off),
                        scales.as_ptr().add(c0),
                        NR.min(n - c0),
                        ya,
                        ldy,
                        acc,
                    ),
                    Panels::Bf16(w) => bf16_panel_gemm(
                        isa,
                        xa,
                        lda,
                        mc,
                        kc,
                        w.as_ptr().add(off),
                        NR.min(n - c0),
                        ya,
                        ldy,
                        acc,
                    ),
                }
            }
        }
        // Epilogue: bias, activation, residual (values still in cache).
        let bias = self.bias.as_deref().map_or(&[][..], |b| &b[j0..j1]);
        if bias.is_empty() && act == Epilogue::None {
            return;
        }
        for (r, i) in (i0..i0 + mc).enumerate() {
            let row = std::slice::from_raw_parts_mut(y.0.add(i * ldy + j0), w);
            let old = if fused_acc {
                &old[r * w..(r + 1) * w]
            } else {
                &[][..]
            };
            epilogue_row(row, bias, old, act);
        }
    }
}

/// `out (+)= act(v + bias)` over one row segment; `ACT` 0 none, 1 GELU, 2 ReLU (constants,
/// so each of the six loops vectorizes without branches or copies).
#[inline(always)]
fn finish<const ACT: u8, const ACC: bool>(out: &mut [f32], v: &[f32], bias: Option<&[f32]>) {
    let f = |o: &mut f32, x: f32| {
        let x = match ACT {
            1 => gelu_scalar(x),
            2 => x.max(0.0),
            _ => x,
        };
        *o = if ACC { *o + x } else { x };
    };
    match bias {
        Some(b) => out
            .iter_mut()
            .zip(v)
            .zip(b)
            .for_each(|((o, &x), &bv)| f(o, x + bv)),
        None => out.iter_mut().zip(v).for_each(|(o, &x)| f(o, x)),
    }
}

crate::cpu::simd::multiversion! {
/// `out (+)= act(v + bias)` (`bias` empty: none), AVX-512 where available.
fn finish_row(out: &mut [f32], v: &[f32], bias: &[f32], act: Epilogue, accumulate: bool) {
    let bias = (!bias.is_empty()).then_some(bias);
    match (act, accumulate) {
        (Epilogue::None, false) => finish::<0, false>(out, v, bias),
        (Epilogue::None, true) => finish::<0, true>(out, v, bias),
        (Epilogue::Gelu, false) => finish::<1, false>(out, v, bias),
        (Epilogue::Gelu, true) => finish::<1, true>(out, v, bias),
        (Epilogue::Relu, false) => finish::<2, false>(out, v, bias),
        (Epilogue::Relu, true) => finish::<2, true>(out, v, bias),
    }
}
}

/// `row = act(row + bias) (+ old)` (`bias` / `old` empty: none); `ACT` as in [`finish`].
#[inline(always)]
fn epilogue<const ACT: u8>(row: &mut [f32], bias: &[f32], old: &[f32]) {
    let act = |x: f32| match ACT {
        1 => gelu_scalar(x),
        2 => x.max(0.0),
        _ => x,
    };
    match (bias.is_empty(), old.is_empty()) {
        (true, true) => row.iter_mut().for_each(|v| *v = act(*v)),
        (false, true) => row
            .iter_mut()
            .zip(bias)
            .for_each(|(v, &b)| *v = act(*v + b)),
        (true, false) => row.iter_mut().zip(old).for_each(|(v, &o)| *v = act(*v) + o),
        (false, false) => row
            .iter_mut()
            .zip(bias)
            .zip(old)
            .for_each(|((v, &b), &o)| *v = act(*v + b) + o),
    }
}

crate::cpu::simd::multiversion! {
/// The panel path's epilogue on one row segment, at the active SIMD width (the GELU of the
/// FFN's wide layer is most of a small-config step's non-GEMM time otherwise).
fn epilogue_row(row: &mut [f32], bias: &[f32], old: &[f32], act: Epilogue) {
    match act {
        Epilogue::None => epilogue::<0>(row, bias, old),
        Epilogue::Gelu => epilogue::<1>(row, bias, old),
        Epilogue::Relu => epilogue::<2>(row, bias, old),
    }
}
}

/// A/B switch for timings, read once: `CROSTA_F32_PANEL=packed` sends the f32 (and widened
/// bf16 / int8) step-linear panels on AVX-512 to the packed GEMM's `R × 32` kernel without
/// weight prefetch, the path before session 11, instead of the generic
/// [`crate::cpu::avx512`] kernel.
fn generic512() -> bool {
    static G: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *G.get_or_init(|| std::env::var("CROSTA_F32_PANEL").as_deref() != Ok("packed"))
}

/// Row stride of the padded input copy: `k` rounded up to 16 floats plus 16 (a line), so
/// consecutive rows start in different cache sets.
fn padded_stride(k: usize) -> usize {
    k.next_multiple_of(16) + 16
}

thread_local! {
    /// The calling thread's padded copy of a many-row input.
    static XPAD: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    /// One reduced-precision panel slice (`KC × NR`) widened to f32.
    static WIDE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// `dst = src` widened from bf16 (at the active SIMD width).
fn widen_bf16(src: &[u16], dst: &mut [f32]) {
    crate::cpu::simd::simd(|| {
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = bf16_value(s);
        }
    })
}

/// `dst[p·NR + j] = q[p·NR + j] · scales[j]` (one int8 panel slice dequantized, the values
/// [`PackedLinear::weight_rows`] gives).
fn widen_int8(q: &[i8], scales: &[f32], dst: &mut [f32]) {
    crate::cpu::simd::simd(|| {
        for (d, q) in dst.chunks_exact_mut(NR).zip(q.chunks_exact(NR)) {
            for ((d, &q), &s) in d.iter_mut().zip(q).zip(scales) {
                *d = q as f32 * s;
            }
        }
    })
}

/// The f32 value of bf16 bits.
#[inline(always)]
fn bf16_value(b: u16) -> f32 {
    f32::from_bits((b as u32) << 16)
}

/// `c[..m, ..ncols] (+)= a[..m, ..k] · b` for one bf16 panel slice `b` (`k × NR`, row
/// stride NR, readable to NR columns), products in f32.
///
/// # Safety
/// Pointers cover the described ranges.
#[allow(clippy::too_many_arguments)]
unsafe fn bf16_panel_gemm(
    isa: Isa,
    a: *const f32,
    lda: usize,
    m: usize,
    k: usize,
    b: *const u16,
    ncols: usize,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if isa.vector() == Isa::Avx2 {
        crate::cpu::avx2::panel(
            crate::cpu::avx2::Bf16,
            a,
            lda,
            m,
            k,
            b,
            NR,
            NR,
            ncols,
            c,
            ldc,
            acc,
        );
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if isa.vector() == Isa::Avx512 {
        crate::cpu::avx512::panel(
            crate::cpu::avx512::Bf16,
            a,
            lda,
            m,
            k,
            b,
            NR,
            NR,
            ncols,
            c,
            ldc,
            acc,
            true,
        );
        return;
    }
    let _ = isa;
    for i in 0..m {
        for j in 0..ncols {
            let mut s = 0.0f32;
            for p in 0..k {
                s += *a.add(i * lda + p) * bf16_value(*b.add(p * NR + j));
            }
            let o = c.add(i * ldc + j);
            *o = if acc { *o + s } else { s };
        }
    }
}

/// `c[..m, ..ncols] (+)= a[..m, ..k] · (q · diag(scales))` for one int8 panel slice `q`
/// (`k × NR`, row stride NR; `scales` the NR column scales), products in f32: the generic
/// microkernel of the active vector path (`crate::cpu::avx512` / `crate::cpu::avx2`),
/// portable loop otherwise.
///
/// # Safety
/// Pointers cover the described ranges.
#[allow(clippy::too_many_arguments)]
unsafe fn int8_panel_gemm(
    isa: Isa,
    a: *const f32,
    lda: usize,
    m: usize,
    k: usize,
    q: *const i8,
    scales: *const f32,
    ncols: usize,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if isa.vector() == Isa::Avx512 {
        let w = crate::cpu::avx512::I8 { scales };
        crate::cpu::avx512::panel(w, a, lda, m, k, q, NR, NR, ncols, c, ldc, acc, true);
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if isa.vector() == Isa::Avx2 {
        let w = crate::cpu::avx2::I8 { scales };
        crate::cpu::avx2::panel(w, a, lda, m, k, q, NR, NR, ncols, c, ldc, acc);
        return;
    }
    let _ = isa;
    for i in 0..m {
        for j in 0..ncols {
            let mut s = 0.0f32;
            for p in 0..k {
                s += *a.add(i * lda + p) * *q.add(p * NR + j) as f32;
            }
            let s = s * *scales.add(j);
            let o = c.add(i * ldc + j);
            *o = if acc { *o + s } else { s };
        }
    }
}

/// Raw pointer that may cross threads (each thread writes a disjoint column range).
#[derive(Clone, Copy)]
struct SendPtr<T>(T);
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::activation::gelu_f64;
    use crate::rng::{normal_tensor, Rng};

    /// The vector kernel levels this CPU runs (the panel kernels are called at each).
    fn vector_levels() -> Vec<Isa> {
        crate::cpu::available_levels()
            .into_iter()
            .filter(|&i| i != Isa::Amx)
            .collect()
    }

    /// The f64 oracle: `act(x Wᵀ + b)` (+ old when accumulating).
    fn naive(x: &Tensor, w: &Tensor, b: Option<&Tensor>, act: Epilogue) -> Vec<f64> {
        let (rows, k, n) = (x.dim(0), x.dim(1), w.dim(0));
        let mut out = vec![0.0f64; rows * n];
        for i in 0..rows {
            for j in 0..n {
                let mut s: f64 = b.map_or(0.0, |b| b.data()[j] as f64);
                for p in 0..k {
                    s += x.data()[i * k + p] as f64 * w.data()[j * k + p] as f64;
                }
                out[i * n + j] = match act {
                    Epilogue::None => s,
                    Epilogue::Gelu => gelu_f64(s),
                    Epilogue::Relu => s.max(0.0),
                };
            }
        }
        out
    }

    #[test]
    fn matches_naive_on_random_shapes() {
        let mut rng = Rng::new(11);
        // (rows, in, out): tiny, odd, several KC/MC blocks, parallel and sequential sizes.
        let shapes = [
            (1, 1, 1),
            (1, 7, 33),
            (3, 300, 65),
            (8, 512, 512),
            (13, 257, 31),
            (16, 64, 1536),
            (150, 70, 97),
            (300, 520, 40),
        ];
        for (t, &(rows, k, n)) in shapes.iter().enumerate() {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            let b = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            for act in [Epilogue::None, Epilogue::Gelu, Epilogue::Relu] {
                for (bias, acc, pad) in [(true, false, 0), (false, true, 5), (true, true, 3)] {
                    let lin = PackedLinear::new(&w, bias.then_some(&b));
                    let want = naive(&x, &w, bias.then_some(&b), act);
                    let ldy = n + pad;
                    let init: Vec<f32> = (0..rows * ldy).map(|i| (i % 7) as f32 - 3.0).collect();
                    let mut y = init.clone();
                    lin.forward_into(x.data(), rows, &mut y, ldy, act, acc);
                    let tol = 1e-4 * (k as f64).sqrt().max(1.0);
                    for i in 0..rows {
                        for j in 0..ldy {
                            let got = y[i * ldy + j] as f64;
                            let old = init[i * ldy + j] as f64;
                            let expect = if j >= n {
                                old
                            } else {
                                want[i * n + j] + if acc { old } else { 0.0 }
                            };
                            assert!(
                                (got - expect).abs() <= tol,
                                "shape {t} {rows}x{k}x{n} {act:?} bias {bias} acc {acc}: [{i},{j}] {got} vs {expect}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// bf16 weights: equals the f32 product of the bf16-rounded weights (oracle), on the
    /// AVX-512 and the portable path; and each weight moved by ≤ 2⁻⁸ relative.
    #[test]
    fn bf16_matches_naive_of_rounded_weights() {
        let mut rng = Rng::new(21);
        for &(rows, k, n) in &[(1, 5, 3), (8, 512, 96), (13, 300, 65), (150, 70, 40)] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            let b = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            let wr = w.map(|v| bf16_value(bf16_round(v)));
            for (&a, &r) in w.data().iter().zip(wr.data()) {
                assert!((a - r).abs() <= a.abs() * 2f32.powi(-8), "{a} → {r}");
            }
            let lin = PackedLinear::new(&w, Some(&b)).to_bf16_panels();
            assert!(lin.is_bf16() && !lin.is_amx());
            let want = naive(&x, &wr, Some(&b), Epilogue::Gelu);
            let y = lin.forward(x.data(), rows, Epilogue::Gelu);
            let tol = 1e-4 * (k as f64).sqrt().max(1.0);
            for (i, (&g, &e)) in y.iter().zip(&want).enumerate() {
                assert!(
                    (g as f64 - e).abs() <= tol,
                    "{rows}x{k}x{n} [{i}] {g} vs {e}"
                );
            }
            // Every kernel path (portable loop, AVX2, AVX-512) on the same data.
            for isa in vector_levels() {
                if let Panels::Bf16(p) = &lin.w {
                    let mut out = vec![0.0f32; rows * n];
                    for pnl in 0..n.div_ceil(NR) {
                        unsafe {
                            bf16_panel_gemm(
                                isa,
                                x.data().as_ptr(),
                                k,
                                rows,
                                k,
                                p.as_ptr().add(pnl * k * NR),
                                NR.min(n - pnl * NR),
                                out.as_mut_ptr().add(pnl * NR),
                                n,
                                false,
                            )
                        };
                    }
                    let want = naive(&x, &wr, None, Epilogue::None);
                    for (i, (&g, &e)) in out.iter().zip(&want).enumerate() {
                        assert!((g as f64 - e).abs() <= tol, "{isa} [{i}] {g} vs {e}");
                    }
                }
            }
        }
    }

    /// int8 weights: each weight within max|row|/254 of the original (the stated
    /// quantization bound), and the layer equals the f64 product of its dequantized weights
    /// (`weight_rows`, the oracle), on the active path and the portable loop, with bias, GELU,
    /// residual accumulate and a wider output stride; zero rows quantize to zero.
    #[test]
    fn int8_matches_naive_of_dequantized_weights() {
        let mut rng = Rng::new(23);
        for &(rows, k, n) in &[(1, 5, 3), (8, 512, 96), (13, 300, 65), (150, 70, 40)] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let mut w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            w.data_mut()[..k].fill(0.0); // an all-zero output channel
            let b = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            let lin = PackedLinear::new(&w, Some(&b)).to_int8();
            assert!(lin.is_int8() && !lin.is_bf16());
            let wq = lin.weight_rows();
            for j in 0..n {
                let row = &w.data()[j * k..(j + 1) * k];
                let amax = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                for (&a, &r) in row.iter().zip(&wq[j * k..(j + 1) * k]) {
                    assert!((a - r).abs() <= amax / 254.0 * 1.0001, "row {j}: {a} → {r}");
                }
            }
            assert!(wq[..k].iter().all(|&v| v == 0.0));
            let wq = Tensor::from_vec(wq, &[n, k]);
            let want = naive(&x, &wq, Some(&b), Epilogue::Gelu);
            let tol = 1e-4 * (k as f64).sqrt().max(1.0);
            let ldy = n + 2;
            let old: Vec<f32> = (0..rows * ldy).map(|i| (i % 5) as f32 * 0.5).collect();
            let mut y = old.clone();
            lin.forward_into(x.data(), rows, &mut y, ldy, Epilogue::Gelu, true);
            for i in 0..rows {
                for j in 0..ldy {
                    let (g, o) = (y[i * ldy + j] as f64, old[i * ldy + j] as f64);
                    let e = if j < n { want[i * n + j] + o } else { o };
                    assert!((g - e).abs() <= tol, "{rows}x{k}x{n} ({i},{j}) {g} vs {e}");
                }
            }
            // Every kernel path (portable loop, AVX2, AVX-512) on the same panels.
            for isa in vector_levels() {
                if let Panels::Int8 { q, scales } = &lin.w {
                    let mut out = vec![0.0f32; rows * n];
                    for pnl in 0..n.div_ceil(NR) {
                        unsafe {
                            int8_panel_gemm(
                                isa,
                                x.data().as_ptr(),
                                k,
                                rows,
                                k,
                                q.as_ptr().add(pnl * k * NR),
                                scales.as_ptr().add(pnl * NR),
                                NR.min(n - pnl * NR),
                                out.as_mut_ptr().add(pnl * NR),
                                n,
                                false,
                            )
                        };
                    }
                    let want = naive(&x, &wq, None, Epilogue::None);
                    for (i, (&g, &e)) in out.iter().zip(&want).enumerate() {
                        assert!((g as f64 - e).abs() <= tol, "{isa} [{i}] {g} vs {e}");
                    }
                }
            }
        }
    }

    /// bf16 / int8 on many rows (several `MC` row blocks, depth over `KC`, ragged columns and
    /// rows): the three widening strategies (in registers per row block, once per row block,
    /// once per panel group for all row blocks) each equal the f64 oracle of the layer's own
    /// weights, with bias, GELU, residual accumulate (both with and without an activation) and
    /// a wider output stride. Run under `CROSTA_ISA=scalar|avx2|…` for each kernel path.
    #[test]
    fn reduced_precision_many_rows_every_widening() {
        let _guard = WIDEN_SWITCHES.lock().unwrap_or_else(|e| e.into_inner());
        let _ = widen(Isa::Scalar); // the environment's switch is read before the test's own
        let mut rng = Rng::new(29);
        for &(rows, k, n) in &[
            (24, 40, 33),
            (145, 257, 70),
            (300, 520, 161),
            (433, 129, 97),
        ] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            let b = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            let f = PackedLinear::new(&w, Some(&b));
            for lin in [f.to_bf16_panels(), f.to_int8()] {
                let wq = Tensor::from_vec(lin.weight_rows(), &[n, k]);
                let tol = 1e-4 * (k as f64).sqrt();
                for (act, acc) in [
                    (Epilogue::None, false),
                    (Epilogue::Gelu, false),
                    (Epilogue::None, true),
                    (Epilogue::Gelu, true),
                ] {
                    let want = naive(&x, &wq, Some(&b), act);
                    let ldy = n + 3;
                    let old: Vec<f32> = (0..rows * ldy).map(|i| (i % 7) as f32 * 0.25).collect();
                    for mode in [Widen::Registers, Widen::Block, Widen::Once] {
                        WIDEN.store(mode as u8, Ordering::Relaxed);
                        let mut y = old.clone();
                        lin.forward_into(x.data(), rows, &mut y, ldy, act, acc);
                        for i in 0..rows {
                            for j in 0..ldy {
                                let (g, o) = (y[i * ldy + j] as f64, old[i * ldy + j] as f64);
                                let e = if j >= n {
                                    o
                                } else {
                                    want[i * n + j] + if acc { o } else { 0.0 }
                                };
                                assert!(
                                    (g - e).abs() <= tol,
                                    "{} {rows}x{k}x{n} {act:?} acc {acc} {mode:?} [{}] ({i},{j}) {g} vs {e}",
                                    if lin.is_int8() { "int8" } else { "bf16" },
                                    crate::cpu::isa_name()
                                );
                            }
                        }
                    }
                }
            }
        }
        WIDEN.store(Widen::Auto as u8, Ordering::Relaxed);
    }

    /// AMX: equals the f64 product of the bf16-rounded input and weight, with bias, GELU,
    /// residual accumulate and a wider output stride, on shapes with remainders and one large
    /// enough to split over threads (skipped where AMX is unavailable).
    #[test]
    fn amx_matches_naive_of_rounded_operands() {
        let Some(_) = PackedLinear::new(&Tensor::zeros(&[1, 1]), None).to_bf16_amx() else {
            eprintln!("AMX-BF16 not available here; skipped");
            return;
        };
        let mut rng = Rng::new(22);
        for &(rows, k, n) in &[
            (1, 5, 3),
            (8, 512, 96),
            (13, 300, 65),
            (40, 70, 40),
            (24, 512, 1536),
        ] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            let b = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            let round = |t: &Tensor| t.map(|v| bf16_value(bf16_round(v)));
            let (xr, wr) = (round(&x), round(&w));
            let lin = PackedLinear::new(&w, Some(&b)).to_bf16_amx().unwrap();
            assert!(lin.is_amx() && lin.is_bf16());
            let want = naive(&xr, &wr, Some(&b), Epilogue::Gelu);
            let tol = 1e-4 * (k as f64).sqrt().max(1.0);
            // Strided output holding old values: y += GELU(x Wᵀ + b), pad columns untouched.
            let ldy = n + 3;
            let old: Vec<f32> = (0..rows * ldy).map(|i| (i % 7) as f32 * 0.25).collect();
            let mut y = old.clone();
            lin.forward_into(x.data(), rows, &mut y, ldy, Epilogue::Gelu, true);
            for i in 0..rows {
                for j in 0..ldy {
                    let (g, o) = (y[i * ldy + j] as f64, old[i * ldy + j] as f64);
                    if j < n {
                        let e = want[i * n + j] + o;
                        assert!((g - e).abs() <= tol, "{rows}x{k}x{n} ({i},{j}) {g} vs {e}");
                    } else {
                        assert_eq!(g, o, "pad column ({i},{j}) written");
                    }
                }
            }
            let y = lin.forward(x.data(), rows, Epilogue::None);
            let want = naive(&xr, &wr, Some(&b), Epilogue::None);
            for (i, (&g, &e)) in y.iter().zip(&want).enumerate() {
                assert!(
                    (g as f64 - e).abs() <= tol,
                    "{rows}x{k}x{n} plain [{i}] {g} vs {e}"
                );
            }
        }
    }

    #[test]
    fn cat_equals_separate_linears() {
        let mut rng = Rng::new(5);
        let x = normal_tensor(&mut rng, &[9, 40], 0.0, 1.0);
        let w1 = normal_tensor(&mut rng, &[24, 40], 0.0, 0.2);
        let w2 = normal_tensor(&mut rng, &[40, 40], 0.0, 0.2);
        let b1 = normal_tensor(&mut rng, &[24], 0.0, 1.0);
        let cat = PackedLinear::cat(&[(&w1, Some(&b1)), (&w2, None)]);
        assert_eq!((cat.out_features(), cat.in_features()), (64, 40));
        let y = cat.forward(x.data(), 9, Epilogue::None);
        let y1 = naive(&x, &w1, Some(&b1), Epilogue::None);
        let y2 = naive(&x, &w2, None, Epilogue::None);
        for i in 0..9 {
            for j in 0..64 {
                let want = if j < 24 {
                    y1[i * 24 + j]
                } else {
                    y2[i * 40 + j - 24]
                };
                assert!((y[i * 64 + j] as f64 - want).abs() < 1e-4, "[{i},{j}]");
            }
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;
    use crate::ops::matmul::gemm_slices;
    use crate::rng::{normal_tensor, Rng};
    use std::time::Instant;

    /// Prints packed vs generic linear timings on the policy shapes (no assertions):
    /// `cargo test --release -p crosta-core step_linear_timings -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn step_linear_timings() {
        let mut rng = Rng::new(1);
        for &(rows, k, n, copies) in &[
            (512, 128, 128, 8),
            (512, 128, 512, 4),
            (8, 512, 512, 40),
            (8, 512, 2048, 10),
            (16, 512, 1536, 13),
            (512, 512, 512, 2),
            (512, 512, 2048, 1),
            (1024, 512, 1536, 1),
        ] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            // Distinct weight copies so B = 1 shapes stream from memory as in a step.
            let ws: Vec<Tensor> = (0..copies)
                .map(|_| normal_tensor(&mut rng, &[n, k], 0.0, 0.1))
                .collect();
            let lins: Vec<PackedLinear> = ws.iter().map(|w| PackedLinear::new(w, None)).collect();
            let bf16s: Vec<PackedLinear> = lins.iter().map(|l| l.to_bf16_panels()).collect();
            let int8s: Vec<PackedLinear> = lins.iter().map(|l| l.to_int8()).collect();
            let mut y = vec![0.0f32; rows * n];
            let time = |f: &mut dyn FnMut()| {
                let mut best = f64::MAX;
                for _ in 0..15 {
                    let t0 = Instant::now();
                    f();
                    best = best.min(t0.elapsed().as_secs_f64());
                }
                best / copies as f64 * 1e6
            };
            let tp = time(&mut || {
                for l in &lins {
                    l.forward_into(x.data(), rows, &mut y, n, Epilogue::None, false);
                }
            });
            let tb = time(&mut || {
                for l in &bf16s {
                    l.forward_into(x.data(), rows, &mut y, n, Epilogue::None, false);
                }
            });
            let ti = time(&mut || {
                for l in &int8s {
                    l.forward_into(x.data(), rows, &mut y, n, Epilogue::None, false);
                }
            });
            let tg = time(&mut || {
                for w in &ws {
                    gemm_slices(&mut y, x.data(), w.data(), rows, k, n, false, true, false);
                }
            });
            let gf = |us: f64| 2.0 * (rows * k * n) as f64 / us / 1e3;
            eprintln!(
                "{rows}x{k}x{n} [{}]: packed {tp:.1} us ({:.1} GF/s, {:.1} GB/s)  bf16 {tb:.1} us ({:.1} GF/s, {:.1} GB/s)  int8 {ti:.1} us ({:.1} GF/s)  generic {tg:.1} us ({:.1} GF/s)",
                crate::cpu::isa_name(),
                gf(tp),
                (k * n * 4) as f64 / tp / 1e3,
                gf(tb),
                (k * n * 2) as f64 / tb / 1e3,
                gf(ti),
                gf(tg)
            );
        }
    }
}

#[cfg(test)]
mod cpu_rates {
    use super::*;
    use crate::cpu::peak::{active_fma_gflops_per_cpu_second, process_cpu_ns};
    use crate::rng::{normal_tensor, Rng};

    /// GFLOP per CPU-second of the step linears on the paper step's B = 64 and B = 1 shapes,
    /// f32 / bf16 / int8 interleaved, against one core's FMA peak per CPU-second (no
    /// assertions; meaningful on a shared machine, where wall time is not):
    /// `cargo test --release -p crosta-core step_linear_cpu_rates -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn step_linear_cpu_rates() {
        let peak = active_fma_gflops_per_cpu_second(0.3).unwrap_or(f64::NAN);
        eprintln!(
            "core peak {peak:.1} GFLOP per CPU-second [{}]",
            crate::cpu::isa_name()
        );
        let mut rng = Rng::new(3);
        for &(rows, k, n, reps) in &[
            (512, 512, 1536, 4),
            (1024, 512, 1536, 2),
            (512, 512, 2048, 3),
            (512, 2048, 512, 3),
            (8, 512, 2048, 400),
            (16, 512, 1536, 400),
        ] {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            let f = PackedLinear::new(&w, None);
            let lins = [f.to_bf16_panels(), f.to_int8(), f];
            let mut y = vec![0.0f32; rows * n];
            // [pad off, pad on] × [bf16, int8, f32], interleaved round by round.
            let mut cpu = [[0u64; 3]; 2];
            for _round in 0..5 {
                for (pi, pad) in [false, true].into_iter().enumerate() {
                    PAD_INPUT.store(pad, std::sync::atomic::Ordering::Relaxed);
                    for (li, l) in lins.iter().enumerate() {
                        let c0 = process_cpu_ns().unwrap_or(0);
                        for _ in 0..reps {
                            l.forward_into(x.data(), rows, &mut y, n, Epilogue::None, false);
                        }
                        cpu[pi][li] += process_cpu_ns().unwrap_or(0) - c0;
                    }
                }
            }
            PAD_INPUT.store(true, std::sync::atomic::Ordering::Relaxed);
            let flops = 2.0 * (rows * k * n * reps * 5) as f64;
            let rate = |ns: u64| flops / ns as f64;
            for (pi, what) in ["unpadded", "padded"].into_iter().enumerate() {
                let c = cpu[pi];
                eprintln!(
                    "{rows}x{k}x{n} {what}: GFLOP per CPU-s f32 {:.1} ({:.0}%)  bf16 {:.1} ({:.0}%)  int8 {:.1} ({:.0}%)",
                    rate(c[2]),
                    100.0 * rate(c[2]) / peak,
                    rate(c[0]),
                    100.0 * rate(c[0]) / peak,
                    rate(c[1]),
                    100.0 * rate(c[1]) / peak,
                );
            }
        }
    }

    /// Where the bf16 / int8 products should switch from in-register widening to widening
    /// each panel slice once: time over f32's (median and quartiles of 11 interleaved rounds,
    /// ≈ 1 GFLOP each) for rising row counts on a paper-config (512 → 1536) and a
    /// small-config (128 → 384) shape, both strategies; then, on B = 64 shapes, in registers vs
    /// once per row block (before session 12) vs once per panel group (no assertions). Wall time,
    /// so run it on one thread of a quiet machine (process CPU time ticks at 4 ms on some VMs):
    /// `RAYON_NUM_THREADS=1 cargo test --release -p crosta-core widen_switch_rates -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn widen_switch_rates() {
        let _guard = WIDEN_SWITCHES.lock().unwrap_or_else(|e| e.into_inner());
        let _ = widen(Isa::Scalar);
        eprintln!("[{}]", crate::cpu::isa_name());
        let mut rng = Rng::new(4);
        // (rows, in, out, modes): modes (row threshold, once); f32 timed beside each.
        let regs_vs_wide: &[Widen] = &[Widen::Registers, Widen::Block];
        let all_three: &[Widen] = &[Widen::Registers, Widen::Block, Widen::Once];
        let mut cases = Vec::new();
        for &(k, n) in &[(512usize, 1536usize), (128, 384)] {
            for rows in [8usize, 16, 24, 48, 96, 192] {
                cases.push((rows, k, n, regs_vs_wide));
            }
        }
        for &(rows, k, n) in &[
            (512usize, 512usize, 1536usize),
            (512, 2048, 512),
            (1024, 512, 1536),
            (512, 128, 384),
            (512, 512, 128),
        ] {
            cases.push((rows, k, n, all_three));
        }
        for (rows, k, n, modes) in cases {
            let x = normal_tensor(&mut rng, &[rows, k], 0.0, 1.0);
            let w = normal_tensor(&mut rng, &[n, k], 0.0, 0.1);
            let f = PackedLinear::new(&w, None);
            let lins = [f.to_bf16_panels(), f.to_int8(), f];
            let mut y = vec![0.0f32; rows * n];
            // ≈ 1 GFLOP per measurement (10–20 ms on this class of machine).
            let reps = (1e9 / (2 * rows * k * n) as f64).ceil() as usize;
            // ratio[mode][format] per round: CPU time over f32's in the same slot.
            let mut ratio = vec![[Vec::new(), Vec::new()]; modes.len()];
            let mut f32_ns = Vec::new();
            for _round in 0..11 {
                for (mi, &mode) in modes.iter().enumerate() {
                    WIDEN.store(mode as u8, Ordering::Relaxed);
                    let mut ns = [0u64; 3];
                    for (li, l) in lins.iter().enumerate() {
                        let t0 = std::time::Instant::now();
                        for _ in 0..reps {
                            l.forward_into(x.data(), rows, &mut y, n, Epilogue::None, false);
                        }
                        ns[li] = t0.elapsed().as_nanos() as u64;
                    }
                    f32_ns.push(ns[2] as f64);
                    for li in 0..2 {
                        ratio[mi][li].push(ns[li] as f64 / ns[2] as f64);
                    }
                }
            }
            WIDEN.store(Widen::Auto as u8, Ordering::Relaxed);
            let med = |v: &mut Vec<f64>| {
                v.sort_by(|a, b| a.total_cmp(b));
                (v[v.len() / 2], v[v.len() / 4], v[3 * v.len() / 4])
            };
            let flops = 2.0 * (rows * k * n * reps) as f64;
            let mut line = format!(
                "{rows}x{k}x{n}: f32 {:.1} GFLOP/s",
                flops / med(&mut f32_ns).0
            );
            for (mi, &mode) in modes.iter().enumerate() {
                let name = format!("{mode:?}");
                let (b, bl, bh) = med(&mut ratio[mi][0]);
                let (i, il, ih) = med(&mut ratio[mi][1]);
                line += &format!(
                    "  | {name}: time / f32 bf16 {b:.3} [{bl:.3}–{bh:.3}] int8 {i:.3} [{il:.3}–{ih:.3}]"
                );
            }
            eprintln!("{line}");
        }
    }
}
