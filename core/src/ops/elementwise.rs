//! Elementwise kernels: NumPy-style broadcasting binary ops (add, sub, mul, div), scalar ops,
//! unary maps, and `reduce_to_shape` (summing a broadcast gradient back to an input's shape).

use crate::tensor::MAX_RANK;
use crate::threads;
use crate::Tensor;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// The broadcast of two shapes (right-aligned; a dim of 1 stretches), or None if incompatible.
pub fn broadcast_shape(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let r = a.len().max(b.len());
    let mut out = vec![0; r];
    for i in 0..r {
        // Dimension i counted from the right; missing dims act as 1.
        let da = if i < a.len() { a[a.len() - 1 - i] } else { 1 };
        let db = if i < b.len() { b[b.len() - 1 - i] } else { 1 };
        out[r - 1 - i] = match (da, db) {
            (x, y) if x == y => x,
            (1, y) => y,
            (x, 1) => x,
            _ => return None,
        };
    }
    Some(out)
}

/// Strides of `shape` laid right-aligned under `out`, in elements, with 0 on broadcast axes.
pub fn broadcast_strides(shape: &[usize], out: &[usize]) -> [usize; MAX_RANK] {
    let r = out.len();
    let off = r - shape.len();
    let mut s = [0usize; MAX_RANK];
    let mut acc = 1;
    for i in (0..shape.len()).rev() {
        s[off + i] = if shape[i] == 1 && out[off + i] != 1 {
            0
        } else {
            acc
        };
        acc *= shape[i];
    }
    s
}

/// Calls `f(row, off_a, off_b)` for every row (all axes but the last) of `dims`, where the
/// offsets are the row starts under strides `sa` and `sb`.
fn for_rows(
    dims: &[usize],
    sa: &[usize; MAX_RANK],
    sb: &[usize; MAX_RANK],
    mut f: impl FnMut(usize, usize, usize),
) {
    let r = dims.len();
    if r == 0 {
        f(0, 0, 0);
        return;
    }
    let outer: usize = dims[..r - 1].iter().product();
    let mut idx = [0usize; MAX_RANK];
    let (mut oa, mut ob) = (0usize, 0usize);
    for row in 0..outer {
        f(row, oa, ob);
        // Odometer increment over axes 0..r-1, keeping the offsets in step.
        let mut ax = r - 1;
        while ax > 0 {
            ax -= 1;
            idx[ax] += 1;
            oa += sa[ax];
            ob += sb[ax];
            if idx[ax] < dims[ax] {
                break;
            }
            oa -= sa[ax] * dims[ax];
            ob -= sb[ax] * dims[ax];
            idx[ax] = 0;
        }
    }
}

/// `shape` without its leading 1s (so `[1, 1, 4]` matches a trailing `[.., 4]`).
fn strip_leading_ones(shape: &[usize]) -> &[usize] {
    let k = shape.iter().take_while(|&&d| d == 1).count();
    &shape[k..]
}

/// True when `small` (leading 1s ignored) equals the trailing dims of `big`.
fn is_trailing(small: &[usize], big: &[usize]) -> bool {
    let s = strip_leading_ones(small);
    s.len() <= big.len() && big[big.len() - s.len()..] == *s && small.len() <= big.len()
}

/// Broadcasting `f(a, b)` elementwise; `op` names the operation in the panic message.
fn binary(op: &str, a: &Tensor, b: &Tensor, f: impl Fn(f32, f32) -> f32) -> Tensor {
    let out_shape = broadcast_shape(a.shape(), b.shape()).unwrap_or_else(|| {
        panic!(
            "{op}: shapes {:?} and {:?} do not broadcast",
            a.shape(),
            b.shape()
        )
    });
    let n: usize = out_shape.iter().product();
    if n == 0 {
        return Tensor::zeros(&out_shape);
    }
    let (ad, bd) = (a.data(), b.data());
    if a.shape() == b.shape() {
        let data = ad.iter().zip(bd).map(|(&x, &y)| f(x, y)).collect();
        return Tensor::from_vec(data, &out_shape);
    }
    if out_shape == a.shape() && is_trailing(b.shape(), a.shape()) {
        // [.., D] ∘ [D] (also scalars): b repeats over a's rows.
        let mut data = Vec::with_capacity(n);
        for row in ad.chunks_exact(bd.len()) {
            data.extend(row.iter().zip(bd).map(|(&x, &y)| f(x, y)));
        }
        return Tensor::from_vec(data, &out_shape);
    }
    if out_shape == b.shape() && is_trailing(a.shape(), b.shape()) {
        let mut data = Vec::with_capacity(n);
        for row in bd.chunks_exact(ad.len()) {
            data.extend(ad.iter().zip(row).map(|(&x, &y)| f(x, y)));
        }
        return Tensor::from_vec(data, &out_shape);
    }
    let sa = broadcast_strides(a.shape(), &out_shape);
    let sb = broadcast_strides(b.shape(), &out_shape);
    let r = out_shape.len();
    let inner = out_shape[r - 1];
    let (ia, ib) = (sa[r - 1], sb[r - 1]);
    let mut data = Vec::with_capacity(n);
    for_rows(&out_shape, &sa, &sb, |_, oa, ob| {
        data.extend((0..inner).map(|j| f(ad[oa + j * ia], bd[ob + j * ib])));
    });
    Tensor::from_vec(data, &out_shape)
}

/// `a + b` with broadcasting.
pub fn add(a: &Tensor, b: &Tensor) -> Tensor {
    binary("add", a, b, |x, y| x + y)
}

/// `a − b` with broadcasting.
pub fn sub(a: &Tensor, b: &Tensor) -> Tensor {
    binary("sub", a, b, |x, y| x - y)
}

/// `a ⊙ b` with broadcasting.
pub fn mul(a: &Tensor, b: &Tensor) -> Tensor {
    binary("mul", a, b, |x, y| x * y)
}

/// `a / b` with broadcasting.
pub fn div(a: &Tensor, b: &Tensor) -> Tensor {
    binary("div", a, b, |x, y| x / y)
}

/// `t` expanded (materialized) to `shape`, which `t` must broadcast to.
pub fn broadcast_to(t: &Tensor, shape: &[usize]) -> Tensor {
    if broadcast_shape(t.shape(), shape).as_deref() != Some(shape) {
        panic!(
            "broadcast_to: {:?} does not broadcast to {shape:?}",
            t.shape()
        );
    }
    let n: usize = shape.iter().product();
    if n == 0 {
        return Tensor::zeros(shape);
    }
    if t.shape() == shape {
        return t.clone();
    }
    let st = broadcast_strides(t.shape(), shape);
    let r = shape.len();
    let (inner, it) = (shape[r - 1], st[r - 1]);
    let td = t.data();
    let mut data = Vec::with_capacity(n);
    for_rows(shape, &st, &st, |_, o, _| {
        data.extend((0..inner).map(|j| td[o + j * it]));
    });
    Tensor::from_vec(data, shape)
}

/// Sums `grad` (of a broadcast result) back to `shape`, which must broadcast to `grad`'s shape.
pub fn reduce_to_shape(grad: &Tensor, shape: &[usize]) -> Tensor {
    if broadcast_shape(shape, grad.shape()).as_deref() != Some(grad.shape()) {
        panic!(
            "reduce_to_shape: {shape:?} does not broadcast to gradient shape {:?}",
            grad.shape()
        );
    }
    if grad.shape() == shape {
        return grad.clone();
    }
    let mut out = Tensor::zeros(shape);
    let n = out.numel();
    if n == 0 || grad.numel() == 0 {
        return out;
    }
    let gd = grad.data();
    if is_trailing(shape, grad.shape()) {
        // Sum the rows of grad viewed as [-1, numel(shape)].
        let od = out.data_mut();
        for row in gd.chunks_exact(n) {
            od.iter_mut().zip(row).for_each(|(o, &g)| *o += g);
        }
        return out;
    }
    let gs = grad.shape();
    let st = broadcast_strides(shape, gs);
    let r = gs.len();
    let (inner, it) = (gs[r - 1], st[r - 1]);
    let od = out.data_mut();
    for_rows(gs, &st, &st, |row, o, _| {
        let g = &gd[row * inner..(row + 1) * inner];
        if it == 0 {
            od[o] += g.iter().sum::<f32>();
        } else {
            od[o..o + inner]
                .iter_mut()
                .zip(g)
                .for_each(|(d, &x)| *d += x);
        }
    });
    out
}

/// Elements per task of the parallel maps; tensors under two chunks stay on one thread.
const PAR_CHUNK: usize = 1 << 15;

/// True when a map over `n` elements should be split over the rayon pool.
fn go_parallel(n: usize) -> bool {
    n >= 2 * PAR_CHUNK && !threads::in_worker() && threads::num_threads() > 1
}

/// `f` applied to every element, split over the rayon pool for large tensors (for costly `f`
/// such as GELU; results are identical to the sequential map).
pub fn map_par(t: &Tensor, f: impl Fn(f32) -> f32 + Sync + Send) -> Tensor {
    let n = t.numel();
    // Written once by the loop (no zero fill first).
    let mut out = Vec::with_capacity(n);
    let run = |o: &mut [MaybeUninit<f32>], x: &[f32]| map_loop(o, x, &f);
    let spare = &mut out.spare_capacity_mut()[..n];
    if go_parallel(n) {
        spare
            .par_chunks_mut(PAR_CHUNK)
            .zip(t.data().par_chunks(PAR_CHUNK))
            .for_each(|(o, x)| run(o, x));
    } else {
        run(spare, t.data());
    }
    // SAFETY: the loops above wrote all n elements.
    unsafe { out.set_len(n) };
    Tensor::from_vec(out, t.shape())
}

/// `o[i] = f(x[i])`, compiled at the active SIMD width (`crate::cpu::simd`): maps built on
/// `fastmath` (exp, erf: GELU and its gradient) then vectorize 8 or 16 wide with native
/// rounding instead of calling libm's `floorf` per element.
#[inline(always)]
fn map_loop<F: Fn(f32) -> f32>(o: &mut [MaybeUninit<f32>], x: &[f32], f: &F) {
    assert_eq!(o.len(), x.len());
    crate::cpu::simd::simd(|| {
        o.iter_mut().zip(x).for_each(|(o, &x)| {
            o.write(f(x));
        })
    })
}

/// `o[i] = f(x[i], y[i])`, compiled as [`map_loop`].
#[inline(always)]
fn zip_loop<F: Fn(f32, f32) -> f32>(o: &mut [MaybeUninit<f32>], x: &[f32], y: &[f32], f: &F) {
    assert!(o.len() == x.len() && o.len() == y.len());
    crate::cpu::simd::simd(|| {
        for ((o, &x), &y) in o.iter_mut().zip(x).zip(y) {
            o.write(f(x, y));
        }
    })
}

/// `f(a, b)` over two equal-shaped tensors (no broadcasting), parallel as [`map_par`].
pub fn zip_map_par(a: &Tensor, b: &Tensor, f: impl Fn(f32, f32) -> f32 + Sync + Send) -> Tensor {
    assert_eq!(
        a.shape(),
        b.shape(),
        "zip_map_par: shapes {:?} and {:?} differ",
        a.shape(),
        b.shape()
    );
    let n = a.numel();
    // Written once by the loop (no zero fill first).
    let mut out = Vec::with_capacity(n);
    let run = |o: &mut [MaybeUninit<f32>], x: &[f32], y: &[f32]| zip_loop(o, x, y, &f);
    let spare = &mut out.spare_capacity_mut()[..n];
    if go_parallel(n) {
        spare
            .par_chunks_mut(PAR_CHUNK)
            .zip(a.data().par_chunks(PAR_CHUNK))
            .zip(b.data().par_chunks(PAR_CHUNK))
            .for_each(|((o, x), y)| run(o, x, y));
    } else {
        run(spare, a.data(), b.data());
    }
    // SAFETY: the loops above wrote all n elements.
    unsafe { out.set_len(n) };
    Tensor::from_vec(out, a.shape())
}

/// `s · t`.
pub fn scale(t: &Tensor, s: f32) -> Tensor {
    t.map(|x| x * s)
}

/// `t + s`.
pub fn add_scalar(t: &Tensor, s: f32) -> Tensor {
    t.map(|x| x + s)
}

/// `−t`.
pub fn neg(t: &Tensor) -> Tensor {
    t.map(|x| -x)
}

/// `eᵗ` elementwise.
pub fn exp(t: &Tensor) -> Tensor {
    t.map(f32::exp)
}

/// Natural log elementwise (−inf at 0, NaN below).
pub fn log(t: &Tensor) -> Tensor {
    t.map(f32::ln)
}

/// Square root elementwise.
pub fn sqrt(t: &Tensor) -> Tensor {
    t.map(f32::sqrt)
}

/// `t²` elementwise.
pub fn square(t: &Tensor) -> Tensor {
    t.map(|x| x * x)
}

/// `|t|` elementwise.
pub fn abs(t: &Tensor) -> Tensor {
    t.map(f32::abs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal_tensor, Rng};

    /// Naive oracle: index every output element through a full multi-index.
    fn naive(a: &Tensor, b: &Tensor, f: impl Fn(f32, f32) -> f32) -> Tensor {
        let out = broadcast_shape(a.shape(), b.shape()).unwrap();
        let r = out.len();
        let pick = |t: &Tensor, idx: &[usize]| {
            let off = r - t.rank();
            let i: Vec<usize> = (0..t.rank())
                .map(|k| if t.shape()[k] == 1 { 0 } else { idx[off + k] })
                .collect();
            t.at(&i)
        };
        let mut idx = vec![0usize; r];
        let n: usize = out.iter().product();
        let mut data = Vec::with_capacity(n);
        for flat in 0..n {
            let mut rem = flat;
            for k in (0..r).rev() {
                idx[k] = rem % out[k];
                rem /= out[k];
            }
            data.push(f(pick(a, &idx), pick(b, &idx)));
        }
        Tensor::from_vec(data, &out)
    }

    fn cases() -> Vec<(Vec<usize>, Vec<usize>)> {
        vec![
            (vec![3, 4], vec![3, 4]),
            (vec![2, 1, 4], vec![3, 1]),
            (vec![5, 4], vec![4]),
            (vec![4], vec![5, 4]),
            (vec![2, 3, 4], vec![]),
            (vec![], vec![2, 3]),
            (vec![], vec![]),
            (vec![2, 3, 1], vec![2, 3, 5]),
            (vec![1, 3, 1, 2], vec![4, 1, 5, 1]),
            (vec![2, 3, 4], vec![1, 3, 4]),
            (vec![2, 3, 4], vec![2, 1, 4]),
            (vec![6, 1], vec![1, 7]),
            (vec![0, 3], vec![3]),
        ]
    }

    #[test]
    fn broadcast_shapes() {
        assert_eq!(broadcast_shape(&[2, 1, 4], &[3, 1]), Some(vec![2, 3, 4]));
        assert_eq!(broadcast_shape(&[], &[3]), Some(vec![3]));
        assert_eq!(broadcast_shape(&[2, 3], &[4]), None);
        assert_eq!(broadcast_shape(&[0, 3], &[1, 3]), Some(vec![0, 3]));
    }

    #[test]
    fn binary_ops_match_naive_oracle() {
        let mut rng = Rng::new(11);
        for (sa, sb) in cases() {
            let a = normal_tensor(&mut rng, &sa, 0.0, 1.0);
            // Keep the divisor away from 0.
            let b = normal_tensor(&mut rng, &sb, 0.0, 1.0).map(|x| x.signum() * (x.abs() + 0.5));
            type Kernel = fn(&Tensor, &Tensor) -> Tensor;
            type Oracle = fn(f32, f32) -> f32;
            let checks: [(Kernel, Oracle); 4] = [
                (add, |x, y| x + y),
                (sub, |x, y| x - y),
                (mul, |x, y| x * y),
                (div, |x, y| x / y),
            ];
            for (op, f) in checks {
                let got = op(&a, &b);
                let want = naive(&a, &b, f);
                assert_eq!(got.shape(), want.shape(), "{sa:?} ∘ {sb:?}");
                assert!(got.max_abs_diff(&want) == 0.0, "{sa:?} ∘ {sb:?}");
            }
        }
    }

    #[test]
    #[should_panic(expected = "add: shapes [2, 3] and [4] do not broadcast")]
    fn incompatible_shapes_panic() {
        add(&Tensor::zeros(&[2, 3]), &Tensor::zeros(&[4]));
    }

    #[test]
    fn reduce_to_shape_inverts_broadcast() {
        let mut rng = Rng::new(12);
        for (sa, sb) in cases() {
            let out = broadcast_shape(&sa, &sb).unwrap();
            let g = normal_tensor(&mut rng, &out, 0.0, 1.0);
            for s in [&sa, &sb] {
                // Oracle: Σ g ⊙ broadcast(x) == Σ reduce(g) ⊙ x for any x of shape s.
                let x = normal_tensor(&mut rng, s, 0.0, 1.0);
                let red = reduce_to_shape(&g, s);
                assert_eq!(red.shape(), &s[..]);
                let lhs: f64 = mul(&g, &broadcast_to(&x, &out))
                    .data()
                    .iter()
                    .map(|&v| v as f64)
                    .sum();
                let rhs: f64 = mul(&red, &x).data().iter().map(|&v| v as f64).sum();
                assert!(
                    (lhs - rhs).abs() < 1e-4,
                    "{s:?} from {out:?}: {lhs} vs {rhs}"
                );
            }
        }
        // Direct check on a small case: [2, 3] → [3] and → [2, 1].
        let g = Tensor::from_fn(&[2, 3], |i| i as f32);
        assert_eq!(reduce_to_shape(&g, &[3]).data(), &[3.0, 5.0, 7.0]);
        assert_eq!(reduce_to_shape(&g, &[2, 1]).data(), &[3.0, 12.0]);
        assert_eq!(reduce_to_shape(&g, &[]).item(), 15.0);
    }

    #[test]
    fn broadcast_to_matches_oracle() {
        let mut rng = Rng::new(13);
        let x = normal_tensor(&mut rng, &[3, 1], 0.0, 1.0);
        let b = broadcast_to(&x, &[2, 3, 4]);
        assert_eq!(b, naive(&x, &Tensor::zeros(&[2, 3, 4]), |x, _| x));
    }

    #[test]
    fn parallel_maps_match_sequential() {
        let mut rng = Rng::new(14);
        for n in [10, 3 * PAR_CHUNK + 7] {
            let a = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            let b = normal_tensor(&mut rng, &[n], 0.0, 1.0);
            assert_eq!(map_par(&a, |x| x.exp() - 1.0), a.map(|x| x.exp() - 1.0));
            assert_eq!(
                zip_map_par(&a, &b, |x, y| x * y + 1.0),
                naive(&a, &b, |x, y| x * y + 1.0)
            );
        }
    }

    #[test]
    fn unary_ops() {
        let t = Tensor::from_vec(vec![-2.0, 0.5, 4.0], &[3]);
        assert_eq!(scale(&t, 2.0).data(), &[-4.0, 1.0, 8.0]);
        assert_eq!(add_scalar(&t, 1.0).data(), &[-1.0, 1.5, 5.0]);
        assert_eq!(neg(&t).data(), &[2.0, -0.5, -4.0]);
        assert_eq!(square(&t).data(), &[4.0, 0.25, 16.0]);
        assert_eq!(abs(&t).data(), &[2.0, 0.5, 4.0]);
        let p = Tensor::from_vec(vec![0.25, 1.0, 4.0], &[3]);
        assert_eq!(sqrt(&p).data(), &[0.5, 1.0, 2.0]);
        assert!(log(&exp(&t)).max_abs_diff(&t) < 1e-6);
        assert!((exp(&t).data()[0] - (-2.0f32).exp()).abs() < 1e-7);
    }
}
