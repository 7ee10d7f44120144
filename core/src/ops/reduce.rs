//! Reductions: sum / mean / max along one axis (max also yields argmax indices for backward)
//! and over all elements (rank-0 results).

use crate::Tensor;

/// The output shape of reducing `axis` of `shape` (kept as 1 when `keepdim`).
pub fn reduced_shape(shape: &[usize], axis: usize, keepdim: bool) -> Vec<usize> {
    let mut s = shape.to_vec();
    if keepdim {
        s[axis] = 1;
    } else {
        s.remove(axis);
    }
    s
}

fn check_axis(op: &str, t: &Tensor, axis: usize) {
    assert!(
        axis < t.rank(),
        "{op}: axis {axis} out of range for shape {:?}",
        t.shape()
    );
}

/// Sum along `axis`.
pub fn sum_axis(t: &Tensor, axis: usize, keepdim: bool) -> Tensor {
    check_axis("sum_axis", t, axis);
    let (outer, n, inner) = t.split_at_axis(axis);
    let mut out = Tensor::zeros(&reduced_shape(t.shape(), axis, keepdim));
    let (od, td) = (out.data_mut(), t.data());
    for o in 0..outer {
        let dst = &mut od[o * inner..(o + 1) * inner];
        for k in 0..n {
            let src = &td[(o * n + k) * inner..(o * n + k + 1) * inner];
            dst.iter_mut().zip(src).for_each(|(d, &x)| *d += x);
        }
    }
    out
}

/// Mean along `axis` (NaN for an empty axis).
pub fn mean_axis(t: &Tensor, axis: usize, keepdim: bool) -> Tensor {
    let n = t.shape().get(axis).copied().unwrap_or(1);
    let inv = 1.0 / n as f32;
    let mut s = sum_axis(t, axis, keepdim);
    s.data_mut().iter_mut().for_each(|x| *x *= inv);
    s
}

/// Max along `axis`.
pub fn max_axis(t: &Tensor, axis: usize, keepdim: bool) -> Tensor {
    max_axis_with_indices(t, axis, keepdim).0
}

/// Max along `axis` and, per output element, the index along `axis` of the first maximum.
/// A NaN is never chosen unless it is the first element. Panics on an empty axis.
pub fn max_axis_with_indices(t: &Tensor, axis: usize, keepdim: bool) -> (Tensor, Vec<usize>) {
    check_axis("max_axis", t, axis);
    let (outer, n, inner) = t.split_at_axis(axis);
    assert!(
        n > 0,
        "max_axis: axis {axis} of shape {:?} is empty",
        t.shape()
    );
    let td = t.data();
    let mut vals = Vec::with_capacity(outer * inner);
    let mut idx = vec![0usize; outer * inner];
    for o in 0..outer {
        let base = o * n * inner;
        vals.extend_from_slice(&td[base..base + inner]);
        let (v, ix) = (
            &mut vals[o * inner..(o + 1) * inner],
            &mut idx[o * inner..(o + 1) * inner],
        );
        for k in 1..n {
            let src = &td[base + k * inner..base + (k + 1) * inner];
            for i in 0..inner {
                if src[i] > v[i] {
                    v[i] = src[i];
                    ix[i] = k;
                }
            }
        }
    }
    (
        Tensor::from_vec(vals, &reduced_shape(t.shape(), axis, keepdim)),
        idx,
    )
}

/// Sum of all elements as a rank-0 tensor (accumulated in f64).
pub fn sum_all(t: &Tensor) -> Tensor {
    Tensor::scalar(t.data().iter().map(|&x| x as f64).sum::<f64>() as f32)
}

/// Mean of all elements as a rank-0 tensor (NaN when empty).
pub fn mean_all(t: &Tensor) -> Tensor {
    let s: f64 = t.data().iter().map(|&x| x as f64).sum();
    Tensor::scalar((s / t.numel() as f64) as f32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal_tensor, Rng};

    /// Naive oracle: fold over axis `axis` by full multi-indices.
    fn naive(t: &Tensor, axis: usize, init: f32, f: impl Fn(f32, f32) -> f32) -> Tensor {
        let s = t.shape();
        let out_shape = reduced_shape(s, axis, true);
        Tensor::from_fn(&out_shape, |flat| {
            let mut idx = vec![0usize; s.len()];
            let mut rem = flat;
            for k in (0..s.len()).rev() {
                idx[k] = rem % out_shape[k];
                rem /= out_shape[k];
            }
            let mut acc = init;
            for j in 0..s[axis] {
                idx[axis] = j;
                acc = f(acc, t.at(&idx));
            }
            acc
        })
    }

    #[test]
    fn axis_reductions_match_oracle() {
        let mut rng = Rng::new(21);
        for shape in [vec![5], vec![3, 4], vec![2, 3, 4], vec![2, 1, 3, 2]] {
            let t = normal_tensor(&mut rng, &shape, 0.0, 1.0);
            for axis in 0..shape.len() {
                let want = naive(&t, axis, 0.0, |a, x| a + x);
                let got = sum_axis(&t, axis, true);
                assert!(got.max_abs_diff(&want) < 1e-5, "{shape:?} axis {axis}");
                let flat = sum_axis(&t, axis, false);
                assert_eq!(flat.shape(), &reduced_shape(&shape, axis, false)[..]);
                let m = mean_axis(&t, axis, true);
                let want_m = want.map(|x| x / shape[axis] as f32);
                assert!(m.max_abs_diff(&want_m) < 1e-6);
                let (mx, ix) = max_axis_with_indices(&t, axis, true);
                let want_mx = naive(&t, axis, f32::NEG_INFINITY, f32::max);
                assert_eq!(mx, want_mx);
                // The index points at the maximum.
                let (outer, n, inner) = t.split_at_axis(axis);
                for o in 0..outer {
                    for i in 0..inner {
                        let k = ix[o * inner + i];
                        assert!(k < n);
                        assert_eq!(t.data()[(o * n + k) * inner + i], mx.data()[o * inner + i]);
                    }
                }
            }
        }
    }

    #[test]
    fn max_picks_first_of_ties_and_all_reductions() {
        let t = Tensor::from_vec(vec![1.0, 3.0, 3.0, -1.0, -2.0, -1.0], &[2, 3]);
        let (v, i) = max_axis_with_indices(&t, 1, false);
        assert_eq!(v.data(), &[3.0, -1.0]);
        assert_eq!(i, vec![1, 0]);
        assert_eq!(sum_all(&t).shape(), &[] as &[usize]);
        assert_eq!(sum_all(&t).item(), 3.0);
        assert_eq!(mean_all(&t).item(), 0.5);
        assert_eq!(max_axis(&t, 0, false).data(), &[1.0, 3.0, 3.0]);
    }

    #[test]
    #[should_panic(expected = "sum_axis: axis 2 out of range")]
    fn bad_axis_panics() {
        sum_axis(&Tensor::zeros(&[2, 3]), 2, false);
    }
}
