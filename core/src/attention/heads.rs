//! Head layout conversions between the models' token-major activations `[B,T,X,H·dh]` and the
//! kernels' head-major blocks `[B,H,T,X,dh]` (one contiguous block per batch element × head),
//! done in one pass each way (no intermediate reshape copies).

use crate::Tensor;

/// `[B,T,X,H·dh]` → `[B,H,T,X,dh]`.
pub fn to_heads(x: &Tensor, heads: usize) -> Tensor {
    let s = x.shape();
    assert!(
        s.len() == 4 && heads > 0 && s[3].is_multiple_of(heads),
        "to_heads: expected [B,T,X,H·dh] with H = {heads} dividing the last axis, got {s:?}"
    );
    let (b, t, n, d) = (s[0], s[1], s[2], s[3]);
    let dh = d / heads;
    // Appended in output order, so the buffer needs no zero fill first.
    let mut out = Vec::with_capacity(x.numel());
    let src = x.data();
    for bi in 0..b {
        for h in 0..heads {
            for row in 0..t * n {
                out.extend_from_slice(&src[(bi * t * n + row) * d + h * dh..][..dh]);
            }
        }
    }
    Tensor::from_vec(out, &[b, heads, t, n, dh])
}

/// `[B,H,T,X,dh]` → `[B,T,X,H·dh]` (the inverse of [`to_heads`]).
pub fn from_heads(x: &Tensor) -> Tensor {
    let s = x.shape();
    assert!(s.len() == 5, "from_heads: expected [B,H,T,X,dh], got {s:?}");
    let (b, heads, t, n, dh) = (s[0], s[1], s[2], s[3], s[4]);
    let d = heads * dh;
    // Appended in output order, so the buffer needs no zero fill first.
    let mut out = Vec::with_capacity(x.numel());
    let src = x.data();
    for bi in 0..b {
        for row in 0..t * n {
            for h in 0..heads {
                out.extend_from_slice(&src[((bi * heads + h) * t * n + row) * dh..][..dh]);
            }
        }
    }
    Tensor::from_vec(out, &[b, t, n, d])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heads_round_trip_and_match_permute() {
        let x = Tensor::from_fn(&[2, 3, 5, 12], |i| i as f32);
        let h = to_heads(&x, 4);
        let want = x.reshaped(&[2, 3, 5, 4, 3]).permute(&[0, 3, 1, 2, 4]);
        assert_eq!(h, want);
        assert_eq!(from_heads(&h), x);
    }
}
