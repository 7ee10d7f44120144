//! Normalizations over the last axis, as PyTorch's `nn.RMSNorm` and `nn.LayerNorm` (biased
//! variance), with their backward kernels (shared by the autograd rules and fused layers).

use crate::attention::tiny_loops::dot;
use crate::cpu::simd::multiversion;
use crate::Tensor;

/// Default RMSNorm eps used by crosta (PyTorch's `eps=None` would use f32 machine epsilon).
pub const RMS_NORM_EPS: f32 = 1e-6;
/// Default LayerNorm eps (PyTorch's default).
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// Checks `x` `[.., D]` against a `[D]` parameter and returns D.
fn check(op: &str, x: &Tensor, p: &Tensor, what: &str) -> usize {
    let d = x.shape().last().copied().unwrap_or_else(|| {
        panic!("{op}: input must have rank ≥ 1, got {:?}", x.shape());
    });
    assert_eq!(
        p.shape(),
        &[d],
        "{op}: {what} {:?} does not match input {:?}",
        p.shape(),
        x.shape()
    );
    d
}

/// 1/√(mean(x²) + eps) of one row.
#[inline(always)]
fn rms_rstd(row: &[f32], eps: f32) -> f32 {
    // 16 partial sums (a plain `sum` of squares is a serial chain: floats do not reassociate).
    let ms = dot(row, row) / row.len() as f32;
    1.0 / (ms + eps).sqrt()
}

/// Mean and 1/√(var + eps) of one row (two-pass, biased variance).
fn ln_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

/// RMSNorm over the last axis: y = x / √(mean(x²) + eps) · weight, `weight` `[D]`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f32) -> Tensor {
    let d = check("rms_norm", x, weight, "weight");
    let mut out = x.clone();
    if d == 0 {
        return out;
    }
    let w = weight.data();
    for row in out.data_mut().chunks_exact_mut(d) {
        let r = rms_rstd(row, eps);
        row.iter_mut().zip(w).for_each(|(v, &wv)| *v *= r * wv);
    }
    out
}

/// LayerNorm over the last axis: y = (x − mean) / √(var + eps) · weight + bias (biased var).
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f32) -> Tensor {
    let d = check("layer_norm", x, weight, "weight");
    check("layer_norm", x, bias, "bias");
    let mut out = x.clone();
    if d == 0 {
        return out;
    }
    let (w, b) = (weight.data(), bias.data());
    for row in out.data_mut().chunks_exact_mut(d) {
        let (mean, r) = ln_stats(row, eps);
        for ((v, &wv), &bv) in row.iter_mut().zip(w).zip(b) {
            *v = (*v - mean) * r * wv + bv;
        }
    }
    out
}

/// Gradients of [`rms_norm`] w.r.t. x and weight, given the output gradient `dy`:
/// with x̂ = x·r, dx = r (ĝ − x̂ · mean(ĝ ⊙ x̂)) where ĝ = dy ⊙ w, and dw = Σ_rows dy ⊙ x̂.
pub fn rms_norm_backward(x: &Tensor, weight: &Tensor, eps: f32, dy: &Tensor) -> (Tensor, Tensor) {
    let d = check("rms_norm_backward", x, weight, "weight");
    assert_eq!(x.shape(), dy.shape(), "rms_norm_backward: dy shape differs");
    let mut dx = Tensor::zeros(x.shape());
    let mut dw = Tensor::zeros(&[d]);
    if d == 0 {
        return (dx, dw);
    }
    let mut gh = vec![0.0f32; d];
    rms_backward_rows(
        x.data(),
        dy.data(),
        weight.data(),
        eps,
        dx.data_mut(),
        dw.data_mut(),
        &mut gh,
    );
    (dx, dw)
}

multiversion! {
/// Rows of [`rms_norm_backward`]: `dx` overwritten, `dw` accumulated, `gh` a `[D]` scratch.
fn rms_backward_rows(
    x: &[f32],
    dy: &[f32],
    w: &[f32],
    eps: f32,
    dx: &mut [f32],
    dw: &mut [f32],
    gh: &mut [f32],
) {
    let d = w.len();
    for ((xr, gr), dxr) in x
        .chunks_exact(d)
        .zip(dy.chunks_exact(d))
        .zip(dx.chunks_exact_mut(d))
    {
        let r = rms_rstd(xr, eps);
        // Zipped iterators (no bounds checks) so the loops vectorize.
        for (((h, dwi), (&g, &wi)), &xi) in gh.iter_mut().zip(dw.iter_mut()).zip(gr.iter().zip(w)).zip(xr) {
            *h = g * wi;
            *dwi += g * (xi * r);
        }
        // mean(ĝ ⊙ x̂) = r · (ĝ · x) / D.
        let c = r * dot(gh, xr) / d as f32;
        for ((o, &h), &xi) in dxr.iter_mut().zip(gh.iter()).zip(xr) {
            *o = r * (h - xi * r * c);
        }
    }
}
}

/// Gradients of [`layer_norm`] w.r.t. x, weight and bias, given `dy`:
/// dx = r (ĝ − mean(ĝ) − x̂ · mean(ĝ ⊙ x̂)), dw = Σ_rows dy ⊙ x̂, db = Σ_rows dy.
pub fn layer_norm_backward(
    x: &Tensor,
    weight: &Tensor,
    eps: f32,
    dy: &Tensor,
) -> (Tensor, Tensor, Tensor) {
    let d = check("layer_norm_backward", x, weight, "weight");
    assert_eq!(
        x.shape(),
        dy.shape(),
        "layer_norm_backward: dy shape differs"
    );
    let mut dx = Tensor::zeros(x.shape());
    let mut dw = Tensor::zeros(&[d]);
    let mut db = Tensor::zeros(&[d]);
    if d == 0 {
        return (dx, dw, db);
    }
    let w = weight.data();
    let (mut gh, mut xh) = (vec![0.0f32; d], vec![0.0f32; d]);
    let (dwd, dbd) = (dw.data_mut(), db.data_mut());
    for ((xr, gr), dxr) in x
        .data()
        .chunks_exact(d)
        .zip(dy.data().chunks_exact(d))
        .zip(dx.data_mut().chunks_exact_mut(d))
    {
        let (mean, r) = ln_stats(xr, eps);
        let (mut sg, mut sgx) = (0.0f32, 0.0f32);
        for i in 0..d {
            xh[i] = (xr[i] - mean) * r;
            gh[i] = gr[i] * w[i];
            sg += gh[i];
            sgx += gh[i] * xh[i];
            dwd[i] += gr[i] * xh[i];
            dbd[i] += gr[i];
        }
        let (mg, mgx) = (sg / d as f32, sgx / d as f32);
        for i in 0..d {
            dxr[i] = r * (gh[i] - mg - xh[i] * mgx);
        }
    }
    (dx, dw, db)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal_tensor, Rng};

    /// f64 oracles straight from the definitions.
    fn naive_rms(x: &Tensor, w: &Tensor, eps: f64) -> Tensor {
        let d = w.numel();
        let mut out = Vec::new();
        for row in x.data().chunks(d) {
            let ms: f64 = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / d as f64;
            let r = 1.0 / (ms + eps).sqrt();
            out.extend(
                row.iter()
                    .zip(w.data())
                    .map(|(&v, &wv)| (v as f64 * r * wv as f64) as f32),
            );
        }
        Tensor::from_vec(out, x.shape())
    }

    fn naive_ln(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Tensor {
        let d = w.numel();
        let mut out = Vec::new();
        for row in x.data().chunks(d) {
            let m: f64 = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var: f64 = row.iter().map(|&v| (v as f64 - m).powi(2)).sum::<f64>() / d as f64;
            let r = 1.0 / (var + eps).sqrt();
            for ((&v, &wv), &bv) in row.iter().zip(w.data()).zip(b.data()) {
                out.push(((v as f64 - m) * r * wv as f64 + bv as f64) as f32);
            }
        }
        Tensor::from_vec(out, x.shape())
    }

    #[test]
    fn norms_match_oracles() {
        let mut rng = Rng::new(41);
        for shape in [vec![6], vec![3, 8], vec![2, 3, 5], vec![4, 1]] {
            let d = *shape.last().unwrap();
            let x = normal_tensor(&mut rng, &shape, 0.5, 2.0);
            let w = normal_tensor(&mut rng, &[d], 1.0, 0.5);
            let b = normal_tensor(&mut rng, &[d], 0.0, 0.5);
            let got = rms_norm(&x, &w, RMS_NORM_EPS);
            assert!(
                got.max_abs_diff(&naive_rms(&x, &w, 1e-6)) < 1e-5,
                "{shape:?}"
            );
            let got = layer_norm(&x, &w, &b, LAYER_NORM_EPS);
            assert!(
                got.max_abs_diff(&naive_ln(&x, &w, &b, 1e-5)) < 1e-4,
                "{shape:?}"
            );
        }
    }

    #[test]
    fn normalized_rows_have_unit_scale() {
        let mut rng = Rng::new(42);
        let x = normal_tensor(&mut rng, &[4, 16], 3.0, 5.0);
        let ones = Tensor::ones(&[16]);
        let y = layer_norm(&x, &ones, &Tensor::zeros(&[16]), 1e-5);
        for row in y.data().chunks(16) {
            let m: f32 = row.iter().sum::<f32>() / 16.0;
            let v: f32 = row.iter().map(|x| (x - m) * (x - m)).sum::<f32>() / 16.0;
            assert!(m.abs() < 1e-5 && (v - 1.0).abs() < 1e-3, "mean {m} var {v}");
        }
        let y = rms_norm(&x, &ones, 1e-6);
        for row in y.data().chunks(16) {
            let ms: f32 = row.iter().map(|x| x * x).sum::<f32>() / 16.0;
            assert!((ms - 1.0).abs() < 1e-4, "ms {ms}");
        }
    }

    #[test]
    #[should_panic(expected = "rms_norm: weight [3] does not match input [2, 4]")]
    fn weight_shape_checked() {
        rms_norm(&Tensor::zeros(&[2, 4]), &Tensor::ones(&[3]), 1e-6);
    }
}
