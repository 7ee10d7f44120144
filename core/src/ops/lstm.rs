//! LSTM cell math with PyTorch's gate order (i, f, g, o), forward and backward. The caller
//! computes the pre-activation gates `x·W_ihᵀ + b_ih + h·W_hhᵀ + b_hh` with `linear`.
//!
//! c = σ(f)⊙c_prev + σ(i)⊙tanh(g),  h = σ(o)⊙tanh(c).

use crate::cpu::simd::multiversion;
use crate::ops::fastmath::exp_f32;
use crate::Tensor;

/// σ(x) through the branch-free [`exp_f32`] (std's `exp`/`tanh` are a libm call per element:
/// they dominated LSTM training). `exp_f32` clamps its input, so both tails saturate cleanly.
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// tanh(x) = 2σ(2x) − 1 (absolute error ≲ 3e-7).
#[inline(always)]
fn tanh(x: f32) -> f32 {
    2.0 * sigmoid(2.0 * x) - 1.0
}

multiversion! {
/// Forward of one row (see [`lstm_cell`]).
fn cell_row(gr: &[f32], cp: &[f32], hr: &mut [f32], cr: &mut [f32]) {
    let hd = cp.len();
    let (gi, rest) = gr.split_at(hd);
    let (gf, rest) = rest.split_at(hd);
    let (gg, go) = rest.split_at(hd);
    let (hr, cr) = (&mut hr[..hd], &mut cr[..hd]);
    for j in 0..hd {
        let (i, f) = (sigmoid(gi[j]), sigmoid(gf[j]));
        let (g, o) = (tanh(gg[j]), sigmoid(go[j]));
        let c = f * cp[j] + i * g;
        cr[j] = c;
        hr[j] = o * tanh(c);
    }
}
}

multiversion! {
/// Backward of one row (see [`lstm_cell_backward`]); `dh`, `dc` empty mean zero.
#[allow(clippy::too_many_arguments)]
fn cell_row_backward(
    gr: &[f32],
    cp: &[f32],
    cr: &[f32],
    dh: &[f32],
    dc: &[f32],
    dgr: &mut [f32],
    dcpr: &mut [f32],
) {
    let hd = cp.len();
    let (gi, rest) = gr.split_at(hd);
    let (gf, rest) = rest.split_at(hd);
    let (gg, go) = rest.split_at(hd);
    let (dgi, rest) = dgr.split_at_mut(hd);
    let (dgf, rest) = rest.split_at_mut(hd);
    let (dgg, dgo) = rest.split_at_mut(hd);
    let (cr, dcpr) = (&cr[..hd], &mut dcpr[..hd]);
    for j in 0..hd {
        let (i, f) = (sigmoid(gi[j]), sigmoid(gf[j]));
        let (g, o) = (tanh(gg[j]), sigmoid(go[j]));
        let tc = tanh(cr[j]);
        let dhj = if dh.is_empty() { 0.0 } else { dh[j] };
        let dcj = if dc.is_empty() { 0.0 } else { dc[j] };
        let dct = dcj + dhj * o * (1.0 - tc * tc);
        dgi[j] = dct * g * i * (1.0 - i);
        dgf[j] = dct * cp[j] * f * (1.0 - f);
        dgg[j] = dct * i * (1.0 - g * g);
        dgo[j] = dhj * tc * o * (1.0 - o);
        dcpr[j] = dct * f;
    }
}
}

/// Validates `gates` `[B, 4H]` against `c_prev` `[B, H]`; returns (B, H).
fn dims(op: &str, gates: &Tensor, c_prev: &Tensor) -> (usize, usize) {
    let ok = gates.rank() == 2
        && c_prev.rank() == 2
        && gates.dim(0) == c_prev.dim(0)
        && gates.dim(1) == 4 * c_prev.dim(1);
    assert!(
        ok,
        "{op}: gates {:?} must be [B, 4H] for c_prev {:?} [B, H]",
        gates.shape(),
        c_prev.shape()
    );
    (c_prev.dim(0), c_prev.dim(1))
}

/// One LSTM step: `gates` `[B, 4H]` (i, f, g, o blocks), `c_prev` `[B, H]` → `(h, c)`, both `[B, H]`.
pub fn lstm_cell(gates: &Tensor, c_prev: &Tensor) -> (Tensor, Tensor) {
    let (b, hd) = dims("lstm_cell", gates, c_prev);
    let mut h = Tensor::zeros(&[b, hd]);
    let mut c = Tensor::zeros(&[b, hd]);
    for r in 0..b {
        cell_row(
            &gates.data()[r * 4 * hd..(r + 1) * 4 * hd],
            &c_prev.data()[r * hd..(r + 1) * hd],
            &mut h.data_mut()[r * hd..(r + 1) * hd],
            &mut c.data_mut()[r * hd..(r + 1) * hd],
        );
    }
    (h, c)
}

/// Backward of [`lstm_cell`]: given the forward inputs, the new cell state `c`, and the
/// gradients `dh`, `dc` of the outputs (either may be absent = zero), returns
/// `(d gates [B, 4H], d c_prev [B, H])`.
///
/// With dc_tot = dc + dh⊙σ(o)⊙(1 − tanh²c):
/// d i = dc_tot⊙tanh(g)⊙σ'(i), d f = dc_tot⊙c_prev⊙σ'(f), d g = dc_tot⊙σ(i)⊙(1 − tanh²g),
/// d o = dh⊙tanh(c)⊙σ'(o), d c_prev = dc_tot⊙σ(f).
pub fn lstm_cell_backward(
    gates: &Tensor,
    c_prev: &Tensor,
    c: &Tensor,
    dh: Option<&Tensor>,
    dc: Option<&Tensor>,
) -> (Tensor, Tensor) {
    let (b, hd) = dims("lstm_cell_backward", gates, c_prev);
    for (name, t) in [("c", Some(c)), ("dh", dh), ("dc", dc)] {
        if let Some(t) = t {
            assert_eq!(
                t.shape(),
                c_prev.shape(),
                "lstm_cell_backward: {name} {:?} should be {:?}",
                t.shape(),
                c_prev.shape()
            );
        }
    }
    let mut dg = Tensor::zeros(&[b, 4 * hd]);
    let mut dcp = Tensor::zeros(&[b, hd]);
    for r in 0..b {
        let row = r * hd..(r + 1) * hd;
        cell_row_backward(
            &gates.data()[r * 4 * hd..(r + 1) * 4 * hd],
            &c_prev.data()[row.clone()],
            &c.data()[row.clone()],
            dh.map_or(&[][..], |t| &t.data()[row.clone()]),
            dc.map_or(&[][..], |t| &t.data()[row.clone()]),
            &mut dg.data_mut()[r * 4 * hd..(r + 1) * 4 * hd],
            &mut dcp.data_mut()[row],
        );
    }
    (dg, dcp)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tiny deterministic generator (xorshift64*), values in [-2, 2).
    fn tensor(shape: &[usize], seed: u64) -> Tensor {
        let mut s = seed | 1;
        Tensor::from_fn(shape, |_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let z = s.wrapping_mul(0x2545_F491_4F6C_DD1D);
            (z >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0
        })
    }

    fn sig64(x: f64) -> f64 {
        1.0 / (1.0 + (-x).exp())
    }

    /// Scalar f64 oracle for one element: (h, c).
    fn oracle(gi: f64, gf: f64, gg: f64, go: f64, cp: f64) -> (f64, f64) {
        let c = sig64(gf) * cp + sig64(gi) * gg.tanh();
        (sig64(go) * c.tanh(), c)
    }

    #[test]
    fn lstm_cell_matches_oracle() {
        for (b, hd, seed) in [(1, 1, 3), (3, 5, 4), (2, 8, 5)] {
            let gates = tensor(&[b, 4 * hd], seed);
            let cp = tensor(&[b, hd], seed + 100);
            let (h, c) = lstm_cell(&gates, &cp);
            for r in 0..b {
                for j in 0..hd {
                    let g = |k: usize| gates.at(&[r, k * hd + j]) as f64;
                    let (eh, ec) = oracle(g(0), g(1), g(2), g(3), cp.at(&[r, j]) as f64);
                    assert!((h.at(&[r, j]) as f64 - eh).abs() < 1e-5);
                    assert!((c.at(&[r, j]) as f64 - ec).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn lstm_backward_matches_finite_differences() {
        let (b, hd) = (2, 3);
        let gates = tensor(&[b, 4 * hd], 11);
        let cp = tensor(&[b, hd], 12);
        let dh = tensor(&[b, hd], 13);
        let dc = tensor(&[b, hd], 14);
        let (_, c) = lstm_cell(&gates, &cp);
        let (dg, dcp) = lstm_cell_backward(&gates, &cp, &c, Some(&dh), Some(&dc));
        // L = Σ dh⊙h + dc⊙c, evaluated in f64 by the oracle.
        let loss = |gt: &Tensor, cpt: &Tensor| -> f64 {
            let mut l = 0.0;
            for r in 0..b {
                for j in 0..hd {
                    let g = |k: usize| gt.at(&[r, k * hd + j]) as f64;
                    let (h, c) = oracle(g(0), g(1), g(2), g(3), cpt.at(&[r, j]) as f64);
                    l += dh.at(&[r, j]) as f64 * h + dc.at(&[r, j]) as f64 * c;
                }
            }
            l
        };
        let eps = 1e-3f32;
        for (which, base, grad) in [(0, &gates, &dg), (1, &cp, &dcp)] {
            for k in 0..base.numel() {
                let (mut p, mut m) = ((*base).clone(), (*base).clone());
                p.data_mut()[k] += eps;
                m.data_mut()[k] -= eps;
                let num = if which == 0 {
                    (loss(&p, &cp) - loss(&m, &cp)) / (2.0 * eps as f64)
                } else {
                    (loss(&gates, &p) - loss(&gates, &m)) / (2.0 * eps as f64)
                };
                let a = grad.data()[k] as f64;
                assert!(
                    (a - num).abs() < 1e-3,
                    "input {which} elem {k}: {a} vs {num}"
                );
            }
        }
        // Absent gradients count as zero.
        let (dg0, dcp0) = lstm_cell_backward(&gates, &cp, &c, None, None);
        assert!(dg0.data().iter().chain(dcp0.data()).all(|&v| v == 0.0));
    }

    #[test]
    #[should_panic(expected = "lstm_cell")]
    fn lstm_cell_rejects_bad_gates() {
        lstm_cell(&Tensor::zeros(&[2, 7]), &Tensor::zeros(&[2, 2]));
    }
}
