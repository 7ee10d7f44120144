//! Differentiable shape ops: reshape, permute/transpose, slice/select, cat/stack, broadcast_to
//! and index_rows (row gather with scatter-add gradient). Values come from `crosta_core::Tensor`.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::{Tensor, MAX_RANK};
use std::ops::Range;

struct ReshapeBackward;

impl BackwardOp for ReshapeBackward {
    fn name(&self) -> &'static str {
        "reshape"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        g: &Tensor,
        _: &[bool],
    ) -> Vec<Option<Tensor>> {
        vec![Some(g.reshaped(inputs[0].shape()))]
    }
}

struct PermuteBackward {
    /// The inverse permutation.
    inv: Vec<usize>,
}

impl BackwardOp for PermuteBackward {
    fn name(&self) -> &'static str {
        "permute"
    }
    fn backward(&self, _: &[&Tensor], _: &Tensor, g: &Tensor, _: &[bool]) -> Vec<Option<Tensor>> {
        vec![Some(g.permute(&self.inv))]
    }
}

struct SliceBackward {
    axis: usize,
    start: usize,
}

impl BackwardOp for SliceBackward {
    fn name(&self) -> &'static str {
        "slice"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        g: &Tensor,
        _: &[bool],
    ) -> Vec<Option<Tensor>> {
        // Zeros everywhere but the sliced range, which receives the output gradient.
        let x = inputs[0];
        let (outer, n, inner) = x.split_at_axis(self.axis);
        let len = g.shape()[self.axis];
        let mut dx = Tensor::zeros(x.shape());
        for o in 0..outer {
            let dst = (o * n + self.start) * inner;
            dx.data_mut()[dst..dst + len * inner]
                .copy_from_slice(&g.data()[o * len * inner..(o + 1) * len * inner]);
        }
        vec![Some(dx)]
    }
}

struct CatBackward {
    axis: usize,
}

impl BackwardOp for CatBackward {
    fn name(&self) -> &'static str {
        "cat"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let mut start = 0;
        inputs
            .iter()
            .zip(needs)
            .map(|(x, &need)| {
                let n = x.shape()[self.axis];
                let part = need.then(|| g.slice(self.axis, start..start + n));
                start += n;
                part
            })
            .collect()
    }
}

/// Calls `f(out_flat, in_offset)` for every element of a broadcast from `in_dims` to `out_dims`
/// (in_dims right-aligned; a size-1 or missing axis has input stride 0).
fn for_each_broadcast(in_dims: &[usize], out_dims: &[usize], mut f: impl FnMut(usize, usize)) {
    let (r, lead) = (out_dims.len(), out_dims.len() - in_dims.len());
    let mut strides = [0usize; MAX_RANK];
    let mut acc = 1;
    for k in (0..in_dims.len()).rev() {
        if in_dims[k] != 1 {
            strides[lead + k] = acc;
        }
        acc *= in_dims[k];
    }
    let n: usize = out_dims.iter().product();
    let mut idx = [0usize; MAX_RANK];
    let mut off = 0usize;
    for flat in 0..n {
        f(flat, off);
        // Odometer increment, keeping `off` in step.
        let mut ax = r;
        while ax > 0 {
            ax -= 1;
            idx[ax] += 1;
            off += strides[ax];
            if idx[ax] < out_dims[ax] {
                break;
            }
            off -= strides[ax] * idx[ax];
            idx[ax] = 0;
        }
    }
}

struct BroadcastBackward;

impl BackwardOp for BroadcastBackward {
    fn name(&self) -> &'static str {
        "broadcast_to"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        g: &Tensor,
        _: &[bool],
    ) -> Vec<Option<Tensor>> {
        let x = inputs[0];
        let mut dx = vec![0.0f64; x.numel()];
        let gd = g.data();
        for_each_broadcast(x.shape(), g.shape(), |o, i| dx[i] += gd[o] as f64);
        let dx = dx.into_iter().map(|v| v as f32).collect();
        vec![Some(Tensor::from_vec(dx, x.shape()))]
    }
}

struct IndexRowsBackward {
    rows: Vec<usize>,
}

impl BackwardOp for IndexRowsBackward {
    fn name(&self) -> &'static str {
        "index_rows"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        g: &Tensor,
        _: &[bool],
    ) -> Vec<Option<Tensor>> {
        // Scatter-add: a row gathered several times collects every copy's gradient.
        let x = inputs[0];
        let d = x.dim(1);
        let mut dx = Tensor::zeros(x.shape());
        for (k, &r) in self.rows.iter().enumerate() {
            let src = &g.data()[k * d..(k + 1) * d];
            dx.data_mut()[r * d..(r + 1) * d]
                .iter_mut()
                .zip(src)
                .for_each(|(a, &b)| *a += b);
        }
        vec![Some(dx)]
    }
}

impl Graph {
    /// Same elements, new shape (element counts must agree).
    pub fn reshape(&self, v: Var, shape: &[usize]) -> Var {
        let out = self.value(v).reshaped(shape);
        self.apply(&[v], out, ReshapeBackward)
    }

    /// Permutation of axes: output axis `i` is input axis `axes[i]`.
    pub fn permute(&self, v: Var, axes: &[usize]) -> Var {
        let out = self.value(v).permute(axes);
        let mut inv = vec![0; axes.len()];
        for (i, &a) in axes.iter().enumerate() {
            inv[a] = i;
        }
        self.apply(&[v], out, PermuteBackward { inv })
    }

    /// Swap of axes `a` and `b`.
    pub fn transpose(&self, v: Var, a: usize, b: usize) -> Var {
        let mut axes: Vec<usize> = (0..self.shape(v).len()).collect();
        axes.swap(a, b);
        self.permute(v, &axes)
    }

    /// The range `range` along `axis`.
    pub fn slice(&self, v: Var, axis: usize, range: Range<usize>) -> Var {
        let start = range.start;
        let out = self.value(v).slice(axis, range);
        self.apply(&[v], out, SliceBackward { axis, start })
    }

    /// Index `i` along `axis`, removing that axis.
    pub fn select(&self, v: Var, axis: usize, i: usize) -> Var {
        let mut dims = self.shape(v);
        let s = self.slice(v, axis, i..i + 1);
        dims.remove(axis);
        self.reshape(s, &dims)
    }

    /// Concatenation along `axis` (other dimensions must agree).
    pub fn cat(&self, parts: &[Var], axis: usize) -> Var {
        let values: Vec<_> = parts.iter().map(|&p| self.value(p)).collect();
        let refs: Vec<&Tensor> = values.iter().map(|v| &**v).collect();
        let out = Tensor::cat(&refs, axis);
        self.apply(parts, out, CatBackward { axis })
    }

    /// Stacks equal-shaped values along a new axis `axis`.
    pub fn stack(&self, parts: &[Var], axis: usize) -> Var {
        assert!(!parts.is_empty(), "stack: no tensors given");
        let base = self.shape(parts[0]);
        assert!(
            axis <= base.len(),
            "stack: axis {axis} out of range for rank {}",
            base.len()
        );
        let mut dims = base.clone();
        dims.insert(axis, 1);
        let expanded: Vec<Var> = parts
            .iter()
            .map(|&p| {
                let s = self.shape(p);
                assert_eq!(s, base, "stack: shapes {base:?} and {s:?} differ");
                self.reshape(p, &dims)
            })
            .collect();
        self.cat(&expanded, axis)
    }

    /// Broadcast to `shape` (NumPy rules: dims right-aligned, size-1 or missing leading dims
    /// expanded); the gradient sums over the expanded dims.
    pub fn broadcast_to(&self, v: Var, shape: &[usize]) -> Var {
        let x = self.value(v);
        let ok = x.rank() <= shape.len()
            && shape.len() <= MAX_RANK
            && x.shape()
                .iter()
                .zip(&shape[shape.len() - x.rank().min(shape.len())..])
                .all(|(&a, &b)| a == b || a == 1);
        assert!(
            ok,
            "broadcast_to: cannot broadcast {:?} to {shape:?}",
            x.shape()
        );
        let xd = x.data();
        let mut out = vec![0.0f32; shape.iter().product()];
        for_each_broadcast(x.shape(), shape, |o, i| out[o] = xd[i]);
        self.apply(&[v], Tensor::from_vec(out, shape), BroadcastBackward)
    }

    /// Gathers rows of `v` `[R, D]` into `[rows.len(), D]` (repeats allowed); the gradient
    /// scatter-adds back.
    pub fn index_rows(&self, v: Var, rows: &[usize]) -> Var {
        let x = self.value(v);
        assert_eq!(
            x.rank(),
            2,
            "index_rows: input {:?} must be [R, D]",
            x.shape()
        );
        let (r, d) = (x.dim(0), x.dim(1));
        let mut out = Vec::with_capacity(rows.len() * d);
        for &i in rows {
            assert!(
                i < r,
                "index_rows: row {i} out of range for {:?}",
                x.shape()
            );
            out.extend_from_slice(&x.data()[i * d..(i + 1) * d]);
        }
        let out = Tensor::from_vec(out, &[rows.len(), d]);
        self.apply(
            &[v],
            out,
            IndexRowsBackward {
                rows: rows.to_vec(),
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crate::Graph;
    use crosta_core::Tensor;

    /// Tiny deterministic generator (xorshift64*), values in [-1, 1).
    fn t(shape: &[usize], seed: u64) -> Tensor {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Tensor::from_fn(shape, |_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let z = s.wrapping_mul(0x2545_F491_4F6C_DD1D);
            (z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
    }

    #[test]
    fn reshape_permute_transpose_gradients() {
        assert_gradcheck(&[t(&[2, 3, 4], 1)], |g, v| g.reshape(v[0], &[4, 6]));
        assert_gradcheck(&[t(&[2, 3, 4], 2)], |g, v| g.permute(v[0], &[2, 0, 1]));
        assert_gradcheck(&[t(&[2, 3, 4, 2], 3)], |g, v| g.transpose(v[0], 1, 3));
        let g = Graph::new();
        let x = t(&[2, 3, 4], 4);
        let v = g.variable(x.clone());
        assert_eq!(*g.value(g.permute(v, &[1, 2, 0])), x.permute(&[1, 2, 0]));
    }

    #[test]
    fn slice_select_gradients() {
        assert_gradcheck(&[t(&[3, 5, 2], 5)], |g, v| g.slice(v[0], 1, 1..4));
        assert_gradcheck(&[t(&[3, 5, 2], 6)], |g, v| g.slice(v[0], 0, 2..3));
        assert_gradcheck(&[t(&[3, 5, 2], 7)], |g, v| g.select(v[0], 2, 1));
        let g = Graph::new();
        let v = g.variable(t(&[3, 5, 2], 8));
        assert_eq!(g.shape(g.select(v, 1, 4)), vec![3, 2]);
    }

    #[test]
    fn cat_stack_gradients() {
        let parts = [t(&[2, 1, 3], 9), t(&[2, 4, 3], 10), t(&[2, 2, 3], 11)];
        assert_gradcheck(&parts, |g, v| g.cat(v, 1));
        let parts0 = [t(&[1, 3], 12), t(&[3, 3], 13), t(&[2, 3], 14)];
        assert_gradcheck(&parts0, |g, v| g.cat(v, 0));
        let parts2 = [t(&[2, 2], 15), t(&[2, 1], 16), t(&[2, 3], 17)];
        assert_gradcheck(&parts2, |g, v| g.cat(v, 1));
        let eq = [t(&[2, 3], 18), t(&[2, 3], 19), t(&[2, 3], 20)];
        for axis in 0..3 {
            assert_gradcheck(&eq, |g, v| g.stack(v, axis));
        }
        // Gradient only for the parts that need one.
        let g = Graph::new();
        let a = g.variable(t(&[2, 2], 21));
        let b = g.constant(t(&[2, 3], 22));
        let y = g.cat(&[a, b], 1);
        let grads = g.backward_with(y, Tensor::ones(&[2, 5]));
        assert_eq!(grads.get(a).unwrap(), &Tensor::ones(&[2, 2]));
        assert!(grads.get(b).is_none());
    }

    #[test]
    fn broadcast_to_values_and_gradients() {
        let g = Graph::new();
        let x = t(&[3, 1], 23);
        let v = g.variable(x.clone());
        let y = g.value(g.broadcast_to(v, &[2, 3, 4]));
        for a in 0..2 {
            for b in 0..3 {
                for c in 0..4 {
                    assert_eq!(y.at(&[a, b, c]), x.at(&[b, 0]));
                }
            }
        }
        assert_gradcheck(&[t(&[3, 1], 24)], |g, v| g.broadcast_to(v[0], &[2, 3, 4]));
        assert_gradcheck(&[t(&[1, 4], 25)], |g, v| g.broadcast_to(v[0], &[3, 4]));
        assert_gradcheck(&[t(&[2, 1, 3], 26)], |g, v| {
            g.broadcast_to(v[0], &[2, 4, 3])
        });
        assert_gradcheck(&[t(&[5], 27)], |g, v| g.broadcast_to(v[0], &[2, 2, 5]));
        assert_gradcheck(&[t(&[], 28)], |g, v| g.broadcast_to(v[0], &[2, 3]));
        assert_gradcheck(&[t(&[2, 3], 29)], |g, v| g.broadcast_to(v[0], &[2, 3]));
    }

    #[test]
    #[should_panic(expected = "broadcast_to")]
    fn broadcast_to_rejects_incompatible() {
        let g = Graph::new();
        let v = g.variable(t(&[3, 2], 30));
        g.broadcast_to(v, &[3, 4]);
    }

    #[test]
    fn index_rows_gathers_and_scatter_adds() {
        let g = Graph::new();
        let x = t(&[4, 3], 31);
        let v = g.variable(x.clone());
        let y = g.index_rows(v, &[2, 0, 2, 3]);
        assert_eq!(g.shape(y), vec![4, 3]);
        assert_eq!(g.value(y).at(&[2, 1]), x.at(&[2, 1]));
        let grads = g.backward_with(y, Tensor::ones(&[4, 3]));
        let dx = grads.get(v).unwrap();
        assert_eq!(dx.at(&[2, 0]), 2.0);
        assert_eq!(dx.at(&[1, 0]), 0.0);
        assert_gradcheck(&[t(&[5, 3], 32)], |g, v| {
            g.index_rows(v[0], &[4, 1, 1, 0, 4, 4])
        });
    }
}
