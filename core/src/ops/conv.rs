//! Convolutions in NCHW layout with PyTorch weight layout: `conv2d` (stride, zero padding) and
//! `conv1d_causal` (dilated, left-padded so output t sees inputs ≤ t), via im2col + one GEMM.
//!
//! All variants share one geometry: a 2-D convolution with per-axis stride, dilation and
//! *leading* padding, and an explicitly given output size (trailing padding is implied).
//! The forward pass uses a tap-major im2col per image, `[C·kh·kw, P]` (P = Ho·Wo), so that
//! Y_b [O, P] = W · col_b is already NCHW. The backward passes use a `[B·P, C·kh·kw]` im2col so
//! that the weight and input gradients are each a single GEMM over the whole batch:
//!   weight   dW [O, CKK]   = dY'ᵀ · col
//!   input    dcol [B·P, CKK] = dY' · W, then col2im (scatter-add)
//! where Y' is the output permuted to `[B, P, O]`.

use crate::ops::matmul::gemm_slices;
use crate::threads::{in_worker, num_threads};
use crate::Tensor;
use rayon::prelude::*;

/// Geometry of one convolution (2-D; 1-D uses h = kh = 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geom {
    b: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    sh: usize,
    sw: usize,
    dh: usize,
    dw: usize,
    ph: usize,
    pw: usize,
    ho: usize,
    wo: usize,
}

impl Geom {
    /// Output pixels per image.
    fn p(&self) -> usize {
        self.ho * self.wo
    }
    /// Columns of the im2col matrix (C·kh·kw).
    fn ckk(&self) -> usize {
        self.c * self.kh * self.kw
    }
}

/// Runs `f(index, chunk)` over `chunk`-sized pieces of `data`, in parallel unless already in a
/// rayon worker, with one thread, or with a single piece.
fn for_each_chunk(data: &mut [f32], chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if chunk == 0 {
        return;
    }
    if in_worker() || num_threads() <= 1 || data.len() <= chunk {
        data.chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    } else {
        data.par_chunks_mut(chunk)
            .enumerate()
            .for_each(|(i, c)| f(i, c));
    }
}

/// The input coordinate read by output coordinate `o` and kernel tap `k`, if inside the image.
#[inline]
fn src(o: usize, k: usize, stride: usize, dil: usize, pad: usize, size: usize) -> Option<usize> {
    let i = (o * stride + k * dil) as isize - pad as isize;
    (i >= 0 && (i as usize) < size).then_some(i as usize)
}

/// im2col of the whole batch: `[B·P, C·kh·kw]`, zero where the kernel reads padding.
fn im2col(x: &[f32], g: &Geom) -> Vec<f32> {
    let (p, ckk) = (g.p(), g.ckk());
    let mut col = vec![0.0f32; g.b * p * ckk];
    let img = g.c * g.h * g.w;
    for_each_chunk(&mut col, p * ckk, |bi, colb| {
        let xb = &x[bi * img..(bi + 1) * img];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = &mut colb[(oy * g.wo + ox) * ckk..(oy * g.wo + ox + 1) * ckk];
                for c in 0..g.c {
                    for i in 0..g.kh {
                        let Some(iy) = src(oy, i, g.sh, g.dh, g.ph, g.h) else {
                            continue;
                        };
                        let xrow = &xb[(c * g.h + iy) * g.w..(c * g.h + iy + 1) * g.w];
                        let base = (c * g.kh + i) * g.kw;
                        for j in 0..g.kw {
                            if let Some(ix) = src(ox, j, g.sw, g.dw, g.pw, g.w) {
                                row[base + j] = xrow[ix];
                            }
                        }
                    }
                }
            }
        }
    });
    col
}

/// col2im: scatter-adds `[B·P, C·kh·kw]` back into an input-shaped `[B, C, H, W]` buffer.
fn col2im(col: &[f32], g: &Geom) -> Vec<f32> {
    let (p, ckk) = (g.p(), g.ckk());
    let img = g.c * g.h * g.w;
    let mut dx = vec![0.0f32; g.b * img];
    for_each_chunk(&mut dx, img, |bi, dxb| {
        let colb = &col[bi * p * ckk..(bi + 1) * p * ckk];
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                let row = &colb[(oy * g.wo + ox) * ckk..(oy * g.wo + ox + 1) * ckk];
                for c in 0..g.c {
                    for i in 0..g.kh {
                        let Some(iy) = src(oy, i, g.sh, g.dh, g.ph, g.h) else {
                            continue;
                        };
                        let base = (c * g.kh + i) * g.kw;
                        let xoff = (c * g.h + iy) * g.w;
                        for j in 0..g.kw {
                            if let Some(ix) = src(ox, j, g.sw, g.dw, g.pw, g.w) {
                                dxb[xoff + ix] += row[base + j];
                            }
                        }
                    }
                }
            }
        }
    });
    dx
}

/// `[B, O, P]` → `[B, P, O]` (or back with the roles of `o` and `p` swapped).
fn swap_last(data: &[f32], b: usize, r: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; data.len()];
    for bi in 0..b {
        let s = &data[bi * r * c..(bi + 1) * r * c];
        let d = &mut out[bi * r * c..(bi + 1) * r * c];
        for i in 0..r {
            for j in 0..c {
                d[j * r + i] = s[i * c + j];
            }
        }
    }
    out
}

/// The output range `[lo, hi)` along one axis whose input coordinate `o·stride + k·dil − pad`
/// for kernel tap `k` lies inside `[0, size)`.
fn valid_range(
    k: usize,
    stride: usize,
    dil: usize,
    pad: usize,
    size: usize,
    out: usize,
) -> (usize, usize) {
    let off = (k * dil) as isize - pad as isize;
    let s = stride as isize;
    // o·s + off ≥ 0  ⇔  o ≥ ceil(−off / s);   o·s + off < size  ⇔  o < ceil((size − off) / s).
    let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s };
    let hi = ((size as isize - off) + s - 1).div_euclid(s).max(0);
    let (lo, hi) = (lo as usize, (hi as usize).min(out));
    (lo.min(hi), hi)
}

/// im2col of one image for the forward pass, transposed: `[C·kh·kw, P]` (one row per kernel
/// tap, one column per output pixel), so each row segment is a strided copy of one input row
/// and `W · col` is already the NCHW output (no transpose after the GEMM).
fn im2col_taps(xb: &[f32], g: &Geom, col: &mut [f32]) {
    let p = g.p();
    for c in 0..g.c {
        for i in 0..g.kh {
            for j in 0..g.kw {
                let r = (c * g.kh + i) * g.kw + j;
                let row = &mut col[r * p..(r + 1) * p];
                let (x0, x1) = valid_range(j, g.sw, g.dw, g.pw, g.w, g.wo);
                let off = (j * g.dw) as isize - g.pw as isize;
                for oy in 0..g.ho {
                    let dst = &mut row[oy * g.wo..(oy + 1) * g.wo];
                    let Some(iy) = src(oy, i, g.sh, g.dh, g.ph, g.h) else {
                        dst.fill(0.0);
                        continue;
                    };
                    let xrow = &xb[(c * g.h + iy) * g.w..(c * g.h + iy + 1) * g.w];
                    dst[..x0].fill(0.0);
                    dst[x1..].fill(0.0);
                    for (ox, d) in (x0..x1).zip(&mut dst[x0..x1]) {
                        *d = xrow[(ox as isize * g.sw as isize + off) as usize];
                    }
                }
            }
        }
    }
}

/// Forward pass on raw slices: returns `[B, O, Ho, Wo]` data. Per image (in parallel over the
/// batch): `Y_b [O, P] = W [O, CKK] · col_b [CKK, P]` with the tap-major im2col.
fn forward(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &Geom) -> Vec<f32> {
    let (p, ckk) = (g.p(), g.ckk());
    let mut y = vec![0.0f32; g.b * g.o * p];
    if y.is_empty() {
        return y;
    }
    let img = g.c * g.h * g.w;
    for_each_chunk(&mut y, g.o * p, |bi, yb| {
        let mut col = vec![0.0f32; ckk * p];
        im2col_taps(&x[bi * img..(bi + 1) * img], g, &mut col);
        gemm_slices(yb, w, &col, g.o, ckk, p, false, false, false);
        if let Some(bias) = bias {
            for (plane, &bv) in yb.chunks_mut(p).zip(bias) {
                plane.iter_mut().for_each(|v| *v += bv);
            }
        }
    });
    y
}

/// Input gradient on raw slices: returns `[B, C, H, W]` data.
fn backward_input(dy: &[f32], w: &[f32], g: &Geom) -> Vec<f32> {
    let (p, ckk) = (g.p(), g.ckk());
    let rows = g.b * p;
    if rows == 0 || g.o == 0 || ckk == 0 {
        return vec![0.0; g.b * g.c * g.h * g.w];
    }
    let dyt = swap_last(dy, g.b, g.o, p);
    let mut dcol = vec![0.0f32; rows * ckk];
    gemm_slices(&mut dcol, &dyt, w, rows, g.o, ckk, false, false, false);
    col2im(&dcol, g)
}

/// Weight gradient on raw slices: returns `[O, C, kh, kw]` data.
fn backward_weight(dy: &[f32], x: &[f32], g: &Geom) -> Vec<f32> {
    let (p, ckk) = (g.p(), g.ckk());
    let rows = g.b * p;
    let mut dw = vec![0.0f32; g.o * ckk];
    if rows == 0 || g.o == 0 || ckk == 0 {
        return dw;
    }
    let col = im2col(x, g);
    let dyt = swap_last(dy, g.b, g.o, p);
    gemm_slices(&mut dw, &dyt, &col, g.o, rows, ckk, true, false, false);
    dw
}

/// Geometry of `conv2d`, validating the shapes (panics naming the op and shapes).
fn geom2d(
    op: &str,
    x: &[usize],
    w: &[usize],
    stride: (usize, usize),
    padding: (usize, usize),
) -> Geom {
    assert!(
        x.len() == 4 && w.len() == 4 && x[1] == w[1],
        "{op}: input {x:?} must be [B, C, H, W] and weight {w:?} [O, C, kh, kw] with equal C"
    );
    assert!(
        stride.0 > 0 && stride.1 > 0,
        "{op}: stride {stride:?} must be positive"
    );
    let (hp, wp) = (x[2] + 2 * padding.0, x[3] + 2 * padding.1);
    assert!(
        hp >= w[2] && wp >= w[3],
        "{op}: kernel {w:?} larger than padded input {x:?} (padding {padding:?})"
    );
    Geom {
        b: x[0],
        c: x[1],
        h: x[2],
        w: x[3],
        o: w[0],
        kh: w[2],
        kw: w[3],
        sh: stride.0,
        sw: stride.1,
        dh: 1,
        dw: 1,
        ph: padding.0,
        pw: padding.1,
        ho: (hp - w[2]) / stride.0 + 1,
        wo: (wp - w[3]) / stride.1 + 1,
    }
}

/// Geometry of `conv1d_causal` as a 2-D convolution over `[B, C, 1, T]`.
fn geom1d(op: &str, x: &[usize], w: &[usize], dilation: usize) -> Geom {
    assert!(
        x.len() == 3 && w.len() == 3 && x[1] == w[1],
        "{op}: input {x:?} must be [B, C, T] and weight {w:?} [O, C, K] with equal C"
    );
    assert!(
        dilation > 0 && w[2] > 0,
        "{op}: dilation {dilation} and kernel {w:?} must be positive"
    );
    Geom {
        b: x[0],
        c: x[1],
        h: 1,
        w: x[2],
        o: w[0],
        kh: 1,
        kw: w[2],
        sh: 1,
        sw: 1,
        dh: 1,
        dw: dilation,
        ph: 0,
        pw: (w[2] - 1) * dilation,
        ho: 1,
        wo: x[2],
    }
}

fn check_bias(op: &str, b: Option<&Tensor>, o: usize) {
    if let Some(b) = b {
        assert_eq!(
            b.shape(),
            &[o],
            "{op}: bias {:?} should be [{o}]",
            b.shape()
        );
    }
}

fn check_dy(op: &str, dy: &Tensor, want: &[usize]) {
    assert_eq!(
        dy.shape(),
        want,
        "{op}: output gradient {:?} should be {want:?}",
        dy.shape()
    );
}

/// 2-D convolution: `x` `[B, C, H, W]`, `w` `[O, C, kh, kw]`, `b` `[O]` → `[B, O, Ho, Wo]` with
/// `Ho = (H + 2·ph − kh)/sh + 1` (PyTorch `Conv2d` semantics, zero padding).
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Tensor {
    let g = geom2d("conv2d", x.shape(), w.shape(), stride, padding);
    check_bias("conv2d", b, g.o);
    let y = forward(x.data(), w.data(), b.map(|b| b.data()), &g);
    Tensor::from_vec(y, &[g.b, g.o, g.ho, g.wo])
}

/// Gradient of `conv2d` with respect to its input, given the output gradient `dy`.
pub fn conv2d_backward_input(
    dy: &Tensor,
    w: &Tensor,
    x_shape: &[usize],
    stride: (usize, usize),
    padding: (usize, usize),
) -> Tensor {
    let g = geom2d("conv2d_backward_input", x_shape, w.shape(), stride, padding);
    check_dy("conv2d_backward_input", dy, &[g.b, g.o, g.ho, g.wo]);
    Tensor::from_vec(backward_input(dy.data(), w.data(), &g), x_shape)
}

/// Gradient of `conv2d` with respect to its weight `[O, C, kh, kw]`.
pub fn conv2d_backward_weight(
    dy: &Tensor,
    x: &Tensor,
    w_shape: &[usize],
    stride: (usize, usize),
    padding: (usize, usize),
) -> Tensor {
    let g = geom2d(
        "conv2d_backward_weight",
        x.shape(),
        w_shape,
        stride,
        padding,
    );
    check_dy("conv2d_backward_weight", dy, &[g.b, g.o, g.ho, g.wo]);
    Tensor::from_vec(backward_weight(dy.data(), x.data(), &g), w_shape)
}

/// Gradient of a convolution's bias: `dy` `[B, O, ...]` summed over every axis but 1.
pub fn conv_backward_bias(dy: &Tensor) -> Tensor {
    assert!(
        dy.rank() >= 2,
        "conv_backward_bias: gradient {:?} must be [B, O, ...]",
        dy.shape()
    );
    let o = dy.dim(1);
    let inner: usize = dy.shape()[2..].iter().product();
    let mut db = vec![0.0f64; o];
    if inner > 0 {
        for (k, plane) in dy.data().chunks(inner).enumerate() {
            db[k % o] += plane.iter().map(|&v| v as f64).sum::<f64>();
        }
    }
    Tensor::from_vec(db.into_iter().map(|v| v as f32).collect(), &[o])
}

/// Causal dilated 1-D convolution: `x` `[B, C, T]`, `w` `[O, C, K]`, `b` `[O]` → `[B, O, T]`,
/// left-padded by (K−1)·dilation so output t depends only on inputs ≤ t:
/// `y[b,o,t] = b[o] + Σ_{c,k} w[o,c,k] · x[b, c, t − (K−1−k)·dilation]`.
pub fn conv1d_causal(x: &Tensor, w: &Tensor, b: Option<&Tensor>, dilation: usize) -> Tensor {
    let g = geom1d("conv1d_causal", x.shape(), w.shape(), dilation);
    check_bias("conv1d_causal", b, g.o);
    let y = forward(x.data(), w.data(), b.map(|b| b.data()), &g);
    Tensor::from_vec(y, &[g.b, g.o, g.wo])
}

/// Gradient of `conv1d_causal` with respect to its input `[B, C, T]`.
pub fn conv1d_causal_backward_input(
    dy: &Tensor,
    w: &Tensor,
    x_shape: &[usize],
    dilation: usize,
) -> Tensor {
    let g = geom1d("conv1d_causal_backward_input", x_shape, w.shape(), dilation);
    check_dy("conv1d_causal_backward_input", dy, &[g.b, g.o, g.wo]);
    Tensor::from_vec(backward_input(dy.data(), w.data(), &g), x_shape)
}

/// Gradient of `conv1d_causal` with respect to its weight `[O, C, K]`.
pub fn conv1d_causal_backward_weight(
    dy: &Tensor,
    x: &Tensor,
    w_shape: &[usize],
    dilation: usize,
) -> Tensor {
    let g = geom1d(
        "conv1d_causal_backward_weight",
        x.shape(),
        w_shape,
        dilation,
    );
    check_dy("conv1d_causal_backward_weight", dy, &[g.b, g.o, g.wo]);
    Tensor::from_vec(backward_weight(dy.data(), x.data(), &g), w_shape)
}

/// Direct-loop `conv2d` (the oracle for the tests).
pub fn conv2d_naive(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: (usize, usize),
    padding: (usize, usize),
) -> Tensor {
    let g = geom2d("conv2d_naive", x.shape(), w.shape(), stride, padding);
    let mut y = Tensor::zeros(&[g.b, g.o, g.ho, g.wo]);
    let mut n = 0;
    for bi in 0..g.b {
        for o in 0..g.o {
            for oy in 0..g.ho {
                for ox in 0..g.wo {
                    let mut s = b.map_or(0.0, |b| b.data()[o] as f64);
                    for c in 0..g.c {
                        for i in 0..g.kh {
                            for j in 0..g.kw {
                                let iy = (oy * g.sh + i) as isize - g.ph as isize;
                                let ix = (ox * g.sw + j) as isize - g.pw as isize;
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                s += w.at(&[o, c, i, j]) as f64
                                    * x.at(&[bi, c, iy as usize, ix as usize]) as f64;
                            }
                        }
                    }
                    y.data_mut()[n] = s as f32;
                    n += 1;
                }
            }
        }
    }
    y
}

/// Direct-loop `conv1d_causal` (the oracle for the tests).
pub fn conv1d_causal_naive(x: &Tensor, w: &Tensor, b: Option<&Tensor>, dilation: usize) -> Tensor {
    let g = geom1d("conv1d_causal_naive", x.shape(), w.shape(), dilation);
    let k = g.kw;
    let mut y = Tensor::zeros(&[g.b, g.o, g.w]);
    let mut n = 0;
    for bi in 0..g.b {
        for o in 0..g.o {
            for t in 0..g.w {
                let mut s = b.map_or(0.0, |b| b.data()[o] as f64);
                for c in 0..g.c {
                    for j in 0..k {
                        let back = (k - 1 - j) * dilation;
                        if back <= t {
                            s += w.at(&[o, c, j]) as f64 * x.at(&[bi, c, t - back]) as f64;
                        }
                    }
                }
                y.data_mut()[n] = s as f32;
                n += 1;
            }
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tiny deterministic generator (xorshift64*), values in [-1, 1).
    struct Gen(u64);
    impl Gen {
        fn next(&mut self) -> f32 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            let z = self.0.wrapping_mul(0x2545_F491_4F6C_DD1D);
            (z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        }
        fn below(&mut self, n: usize) -> usize {
            ((self.next() + 1.0) * 0.5 * n as f32) as usize % n
        }
        fn tensor(&mut self, shape: &[usize]) -> Tensor {
            Tensor::from_fn(shape, |_| self.next())
        }
    }

    /// Σ a ⊙ b in f64.
    fn dot(a: &Tensor, b: &Tensor) -> f64 {
        a.data()
            .iter()
            .zip(b.data())
            .map(|(&x, &y)| x as f64 * y as f64)
            .sum()
    }

    #[test]
    fn conv2d_matches_naive_on_random_shapes() {
        let mut r = Gen(0x1234_5678);
        for case in 0..40 {
            let (b, c, o) = (1 + r.below(3), 1 + r.below(4), 1 + r.below(5));
            let (kh, kw) = (1 + r.below(3), 1 + r.below(3));
            let stride = (1 + r.below(2), 1 + r.below(2));
            let padding = (r.below(2), r.below(2));
            let (h, w) = (kh + r.below(6), kw + r.below(6));
            let x = r.tensor(&[b, c, h, w]);
            let wt = r.tensor(&[o, c, kh, kw]);
            let bias = r.tensor(&[o]);
            let bias = (case % 2 == 0).then_some(&bias);
            let y = conv2d(&x, &wt, bias, stride, padding);
            let yn = conv2d_naive(&x, &wt, bias, stride, padding);
            assert_eq!(y.shape(), yn.shape());
            assert!(
                y.max_abs_diff(&yn) < 1e-4,
                "case {case}: {:?} {:?} {stride:?} {padding:?}",
                x.shape(),
                wt.shape()
            );
        }
    }

    #[test]
    fn conv2d_output_shape_follows_pytorch() {
        let y = conv2d(
            &Tensor::zeros(&[2, 3, 7, 8]),
            &Tensor::zeros(&[4, 3, 3, 3]),
            None,
            (2, 2),
            (1, 1),
        );
        assert_eq!(y.shape(), &[2, 4, 4, 4]);
    }

    #[test]
    fn conv1d_causal_matches_naive_and_is_causal() {
        let mut r = Gen(0xDEAD_BEEF);
        for case in 0..30 {
            let (b, c, o, k) = (
                1 + r.below(3),
                1 + r.below(4),
                1 + r.below(4),
                1 + r.below(3),
            );
            let d = [1, 2, 4][case % 3];
            let t = 1 + r.below(12);
            let x = r.tensor(&[b, c, t]);
            let w = r.tensor(&[o, c, k]);
            let bias = r.tensor(&[o]);
            let y = conv1d_causal(&x, &w, Some(&bias), d);
            let yn = conv1d_causal_naive(&x, &w, Some(&bias), d);
            assert_eq!(y.shape(), &[b, o, t]);
            assert!(y.max_abs_diff(&yn) < 1e-4, "case {case}");
            // Changing the last input step changes only the last output step.
            let mut x2 = x.clone();
            for bi in 0..b {
                for ci in 0..c {
                    x2.data_mut()[(bi * c + ci) * t + t - 1] += 1.0;
                }
            }
            let y2 = conv1d_causal(&x2, &w, Some(&bias), d);
            for bi in 0..b {
                for oi in 0..o {
                    for ti in 0..t - 1 {
                        assert_eq!(y.at(&[bi, oi, ti]), y2.at(&[bi, oi, ti]));
                    }
                }
            }
        }
    }

    /// Backward kernels are the adjoints of the forward: ⟨dy, conv(x)⟩ = ⟨dx, x⟩ = ⟨dw, w⟩.
    #[test]
    fn conv2d_backward_is_adjoint_of_forward() {
        let mut r = Gen(42);
        for _ in 0..20 {
            let (b, c, o) = (1 + r.below(3), 1 + r.below(3), 1 + r.below(4));
            let (kh, kw) = (1 + r.below(3), 1 + r.below(3));
            let stride = (1 + r.below(2), 1 + r.below(2));
            let padding = (r.below(2), r.below(2));
            let (h, w) = (kh + r.below(5), kw + r.below(5));
            let x = r.tensor(&[b, c, h, w]);
            let wt = r.tensor(&[o, c, kh, kw]);
            let y = conv2d(&x, &wt, None, stride, padding);
            let dy = r.tensor(y.shape());
            let dx = conv2d_backward_input(&dy, &wt, x.shape(), stride, padding);
            let dw = conv2d_backward_weight(&dy, &x, wt.shape(), stride, padding);
            let lhs = dot(&dy, &y);
            assert!((lhs - dot(&dx, &x)).abs() < 1e-3 * (1.0 + lhs.abs()));
            assert!((lhs - dot(&dw, &wt)).abs() < 1e-3 * (1.0 + lhs.abs()));
        }
    }

    #[test]
    fn conv1d_backward_is_adjoint_and_bias_sums() {
        let mut r = Gen(7);
        for case in 0..15 {
            let (b, c, o, k) = (
                1 + r.below(3),
                1 + r.below(3),
                1 + r.below(4),
                1 + r.below(3),
            );
            let d = [1, 2, 4][case % 3];
            let t = 1 + r.below(10);
            let x = r.tensor(&[b, c, t]);
            let w = r.tensor(&[o, c, k]);
            let y = conv1d_causal(&x, &w, None, d);
            let dy = r.tensor(y.shape());
            let dx = conv1d_causal_backward_input(&dy, &w, x.shape(), d);
            let dw = conv1d_causal_backward_weight(&dy, &x, w.shape(), d);
            let lhs = dot(&dy, &y);
            assert!((lhs - dot(&dx, &x)).abs() < 1e-3 * (1.0 + lhs.abs()));
            assert!((lhs - dot(&dw, &w)).abs() < 1e-3 * (1.0 + lhs.abs()));
            let db = conv_backward_bias(&dy);
            for oi in 0..o {
                let mut s = 0.0;
                for bi in 0..b {
                    for ti in 0..t {
                        s += dy.at(&[bi, oi, ti]);
                    }
                }
                assert!((db.data()[oi] - s).abs() < 1e-4);
            }
        }
    }

    #[test]
    #[should_panic(expected = "conv2d")]
    fn conv2d_rejects_channel_mismatch() {
        conv2d(
            &Tensor::zeros(&[1, 3, 4, 4]),
            &Tensor::zeros(&[2, 2, 3, 3]),
            None,
            (1, 1),
            (0, 0),
        );
    }
}
