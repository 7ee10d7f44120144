//! The `Tensor` type: owned, contiguous, row-major storage with a shape of rank ≤ 6.
//! Shape operations (reshape, permute, slice, cat, stack) live here; math lives in `ops`.

use crate::error::{CoreError, Result};
use faer::{MatMut, MatRef};
use std::fmt;
use std::ops::Range;

/// The largest rank a tensor may have.
pub const MAX_RANK: usize = 6;

/// A tensor's shape: up to [`MAX_RANK`] dimensions, stored inline (no allocation).
#[derive(Clone, Copy, PartialEq, Eq, Hash)]
pub struct Shape {
    dims: [usize; MAX_RANK],
    rank: u8,
}

impl Shape {
    /// A shape from its dimensions; errors when the rank exceeds [`MAX_RANK`].
    pub fn new(dims: &[usize]) -> Result<Shape> {
        if dims.len() > MAX_RANK {
            return Err(CoreError::RankTooLarge { rank: dims.len() });
        }
        let mut d = [0usize; MAX_RANK];
        d[..dims.len()].copy_from_slice(dims);
        Ok(Shape {
            dims: d,
            rank: dims.len() as u8,
        })
    }

    /// The dimensions as a slice.
    pub fn dims(&self) -> &[usize] {
        &self.dims[..self.rank as usize]
    }

    /// The number of elements (1 for a scalar of rank 0).
    pub fn numel(&self) -> usize {
        self.dims().iter().product()
    }

    /// Row-major strides (in elements) for this shape.
    pub fn strides(&self) -> [usize; MAX_RANK] {
        let mut s = [0usize; MAX_RANK];
        let r = self.rank as usize;
        let mut acc = 1;
        for i in (0..r).rev() {
            s[i] = acc;
            acc *= self.dims[i];
        }
        s
    }
}

impl std::ops::Deref for Shape {
    type Target = [usize];
    fn deref(&self) -> &[usize] {
        self.dims()
    }
}

impl fmt::Debug for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.dims())
    }
}

/// An owned, contiguous, row-major tensor of `T` (f32 for math, u8 for images).
#[derive(Clone, PartialEq)]
pub struct TensorOf<T> {
    data: Vec<T>,
    shape: Shape,
}

/// The f32 tensor every kernel works on.
pub type Tensor = TensorOf<f32>;
/// A u8 tensor, used for RGB images `[.., H, W, 3]`.
pub type TensorU8 = TensorOf<u8>;

fn panic_shape(op: &str, msg: String) -> ! {
    panic!("{op}: {msg}")
}

impl<T: Copy + Default> TensorOf<T> {
    /// A tensor over `data` with `shape`; errors when the lengths disagree or the rank is too large.
    pub fn new(data: Vec<T>, shape: &[usize]) -> Result<Self> {
        let shape = Shape::new(shape)?;
        if data.len() != shape.numel() {
            return Err(CoreError::DataLength {
                shape: shape.dims().to_vec(),
                got: data.len(),
            });
        }
        Ok(TensorOf { data, shape })
    }

    /// Like [`TensorOf::new`] but panics on a length mismatch (for internal, already-checked data).
    pub fn from_vec(data: Vec<T>, shape: &[usize]) -> Self {
        match Self::new(data, shape) {
            Ok(t) => t,
            Err(e) => panic!("Tensor::from_vec: {e}"),
        }
    }

    /// A tensor filled with `value`.
    pub fn full(shape: &[usize], value: T) -> Self {
        let s = Shape::new(shape).unwrap_or_else(|e| panic!("Tensor::full: {e}"));
        TensorOf {
            data: vec![value; s.numel()],
            shape: s,
        }
    }

    /// A tensor whose element at flat (row-major) index `i` is `f(i)`.
    pub fn from_fn(shape: &[usize], f: impl FnMut(usize) -> T) -> Self {
        let s = Shape::new(shape).unwrap_or_else(|e| panic!("Tensor::from_fn: {e}"));
        TensorOf {
            data: (0..s.numel()).map(f).collect(),
            shape: s,
        }
    }

    /// The shape's dimensions.
    pub fn shape(&self) -> &[usize] {
        self.shape.dims()
    }

    /// The shape as a [`Shape`] value.
    pub fn shape_obj(&self) -> Shape {
        self.shape
    }

    /// The number of dimensions.
    pub fn rank(&self) -> usize {
        self.shape.rank as usize
    }

    /// Size of dimension `axis`.
    pub fn dim(&self, axis: usize) -> usize {
        self.shape()[axis]
    }

    /// Total number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    /// The elements, row-major.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The elements, row-major, mutable.
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Gives up the storage.
    pub fn into_data(self) -> Vec<T> {
        self.data
    }

    /// The element at a multi-index (for tests and small lookups).
    pub fn at(&self, idx: &[usize]) -> T {
        assert_eq!(
            idx.len(),
            self.rank(),
            "Tensor::at: index rank {} vs tensor rank {}",
            idx.len(),
            self.rank()
        );
        let strides = self.shape.strides();
        let mut off = 0;
        for (i, (&ix, &d)) in idx.iter().zip(self.shape()).enumerate() {
            assert!(
                ix < d,
                "Tensor::at: index {ix} out of range for axis {i} of size {d}"
            );
            off += ix * strides[i];
        }
        self.data[off]
    }

    /// Same data, new shape (free). Errors when the element counts differ.
    pub fn try_reshape(self, shape: &[usize]) -> Result<Self> {
        let s = Shape::new(shape)?;
        if s.numel() != self.data.len() {
            return Err(CoreError::ShapeMismatch {
                op: "reshape",
                detail: format!(
                    "cannot view {:?} ({} elements) as {:?}",
                    self.shape,
                    self.data.len(),
                    shape
                ),
            });
        }
        Ok(TensorOf {
            data: self.data,
            shape: s,
        })
    }

    /// Same data, new shape (free). Panics when the element counts differ.
    pub fn reshape(self, shape: &[usize]) -> Self {
        self.try_reshape(shape).unwrap_or_else(|e| panic!("{e}"))
    }

    /// A copy with a new shape.
    pub fn reshaped(&self, shape: &[usize]) -> Self {
        self.clone().reshape(shape)
    }

    /// Materialized permutation of axes: output axis `i` is input axis `axes[i]`.
    pub fn permute(&self, axes: &[usize]) -> Self {
        let r = self.rank();
        if axes.len() != r {
            panic_shape(
                "permute",
                format!("{} axes given for rank {}", axes.len(), r),
            );
        }
        let mut seen = [false; MAX_RANK];
        for &a in axes {
            if a >= r || seen[a] {
                panic_shape(
                    "permute",
                    format!("{axes:?} is not a permutation of 0..{r}"),
                );
            }
            seen[a] = true;
        }
        let in_strides = self.shape.strides();
        let mut out_dims = [0usize; MAX_RANK];
        let mut src_strides = [0usize; MAX_RANK];
        for (i, &a) in axes.iter().enumerate() {
            out_dims[i] = self.shape()[a];
            src_strides[i] = in_strides[a];
        }
        let n = self.numel();
        let mut out = Vec::with_capacity(n);
        if n > 0 {
            // Odometer over the output index; the innermost axis is copied as a strided run.
            let mut idx = [0usize; MAX_RANK];
            let inner = if r == 0 { 1 } else { out_dims[r - 1] };
            let inner_stride = if r == 0 { 0 } else { src_strides[r - 1] };
            let outer = n / inner.max(1);
            for _ in 0..outer {
                let mut base = 0;
                for ax in 0..r.saturating_sub(1) {
                    base += idx[ax] * src_strides[ax];
                }
                for j in 0..inner {
                    out.push(self.data[base + j * inner_stride]);
                }
                // increment idx over axes 0..r-1
                let mut ax = r.saturating_sub(1);
                while ax > 0 {
                    ax -= 1;
                    idx[ax] += 1;
                    if idx[ax] < out_dims[ax] {
                        break;
                    }
                    idx[ax] = 0;
                }
            }
        }
        TensorOf {
            data: out,
            shape: Shape::new(&out_dims[..r]).unwrap(),
        }
    }

    /// Materialized swap of two axes.
    pub fn transpose(&self, a: usize, b: usize) -> Self {
        let mut axes: Vec<usize> = (0..self.rank()).collect();
        axes.swap(a, b);
        self.permute(&axes)
    }

    /// Materialized transpose of the last two axes.
    pub fn t(&self) -> Self {
        let r = self.rank();
        assert!(r >= 2, "t: needs rank ≥ 2, got {:?}", self.shape);
        self.transpose(r - 2, r - 1)
    }

    /// Splits the shape around `axis` into (outer, axis size, inner) element counts.
    pub fn split_at_axis(&self, axis: usize) -> (usize, usize, usize) {
        assert!(
            axis < self.rank(),
            "axis {axis} out of range for shape {:?}",
            self.shape
        );
        let d = self.shape();
        (
            d[..axis].iter().product(),
            d[axis],
            d[axis + 1..].iter().product(),
        )
    }

    /// Copy of the range `range` along `axis`.
    pub fn slice(&self, axis: usize, range: Range<usize>) -> Self {
        let (outer, n, inner) = self.split_at_axis(axis);
        if range.start > range.end || range.end > n {
            panic_shape(
                "slice",
                format!(
                    "range {range:?} out of bounds for axis {axis} of {:?}",
                    self.shape
                ),
            );
        }
        let len = range.end - range.start;
        let mut out = Vec::with_capacity(outer * len * inner);
        for o in 0..outer {
            let base = (o * n + range.start) * inner;
            out.extend_from_slice(&self.data[base..base + len * inner]);
        }
        let mut dims = self.shape;
        dims.dims[axis] = len;
        TensorOf {
            data: out,
            shape: dims,
        }
    }

    /// Index `i` along `axis`, removing that axis.
    pub fn select(&self, axis: usize, i: usize) -> Self {
        let s = self.slice(axis, i..i + 1);
        let mut dims = self.shape().to_vec();
        dims.remove(axis);
        s.reshape(&dims)
    }

    /// Concatenation along `axis`; all other dimensions must agree.
    pub fn cat(parts: &[&Self], axis: usize) -> Self {
        assert!(!parts.is_empty(), "cat: no tensors given");
        let first = parts[0];
        let r = first.rank();
        assert!(axis < r, "cat: axis {axis} out of range for rank {r}");
        let mut total = 0;
        for p in parts {
            let ok = p.rank() == r && (0..r).all(|a| a == axis || p.shape()[a] == first.shape()[a]);
            if !ok {
                panic_shape(
                    "cat",
                    format!(
                        "shapes {:?} and {:?} differ off axis {axis}",
                        first.shape, p.shape
                    ),
                );
            }
            total += p.shape()[axis];
        }
        let (outer, _, inner) = first.split_at_axis(axis);
        let mut out = Vec::with_capacity(outer * total * inner);
        for o in 0..outer {
            for p in parts {
                let n = p.shape()[axis] * inner;
                out.extend_from_slice(&p.data[o * n..(o + 1) * n]);
            }
        }
        let mut dims = first.shape;
        dims.dims[axis] = total;
        TensorOf {
            data: out,
            shape: dims,
        }
    }

    /// Stacks equal-shaped tensors along a new axis `axis`.
    pub fn stack(parts: &[&Self], axis: usize) -> Self {
        assert!(!parts.is_empty(), "stack: no tensors given");
        let base = parts[0].shape();
        assert!(
            axis <= base.len(),
            "stack: axis {axis} out of range for rank {}",
            base.len()
        );
        let mut dims = base.to_vec();
        dims.insert(axis, 1);
        let expanded: Vec<Self> = parts
            .iter()
            .map(|p| {
                if p.shape() != base {
                    panic_shape(
                        "stack",
                        format!("shapes {:?} and {:?} differ", base, p.shape),
                    );
                }
                p.reshaped(&dims)
            })
            .collect();
        let refs: Vec<&Self> = expanded.iter().collect();
        Self::cat(&refs, axis)
    }

    /// Applies `f` to every element, producing a tensor of another element type.
    pub fn map<U: Copy + Default>(&self, f: impl Fn(T) -> U) -> TensorOf<U> {
        TensorOf {
            data: self.data.iter().map(|&x| f(x)).collect(),
            shape: self.shape,
        }
    }
}

/// `n` zero floats whose pages are already written.
///
/// `vec![0.0; n]` is `calloc`, whose fresh pages the kernel maps to the shared zero page on
/// the first read; a kernel that then accumulates (`+=`) into them takes a second,
/// copy-on-write fault per page, and that one flushes the TLB of every CPU running the
/// process (an IPI per page). Measured: ~6% of a paper-config training step, in the STA
/// backward's gradient buffers. Writing one float per page first maps each page once.
pub fn zeroed_vec(n: usize) -> Vec<f32> {
    let mut v = vec![0.0f32; n];
    let p = v.as_mut_ptr();
    // 1024 floats = one 4 KiB page; the last element covers the final partial page.
    for i in (0..n).step_by(1024).chain(n.checked_sub(1)) {
        // SAFETY: i < n; volatile so the store to known-zero memory is not elided.
        unsafe { std::ptr::write_volatile(p.add(i), 0.0) };
    }
    v
}

impl Tensor {
    /// A tensor of zeros (pages pre-faulted for writing: see [`zeroed_vec`]).
    pub fn zeros(shape: &[usize]) -> Tensor {
        let s = Shape::new(shape).unwrap_or_else(|e| panic!("Tensor::zeros: {e}"));
        TensorOf {
            data: zeroed_vec(s.numel()),
            shape: s,
        }
    }

    /// A tensor of ones.
    pub fn ones(shape: &[usize]) -> Tensor {
        Tensor::full(shape, 1.0)
    }

    /// A rank-0 tensor holding `v`.
    pub fn scalar(v: f32) -> Tensor {
        Tensor::from_vec(vec![v], &[])
    }

    /// The single value of a one-element tensor.
    pub fn item(&self) -> f32 {
        assert_eq!(
            self.numel(),
            1,
            "item: tensor of shape {:?} has {} elements",
            self.shape,
            self.numel()
        );
        self.data()[0]
    }

    /// The tensor seen as a matrix: rows = product of leading dims, cols = last dim.
    pub fn as_mat(&self) -> MatRef<'_, f32> {
        let (r, c) = self.mat_dims();
        MatRef::from_row_major_slice(self.data(), r, c)
    }

    /// Mutable matrix view, as [`Tensor::as_mat`].
    pub fn as_mat_mut(&mut self) -> MatMut<'_, f32> {
        let (r, c) = self.mat_dims();
        MatMut::from_row_major_slice_mut(self.data_mut(), r, c)
    }

    /// Matrix `b` of a `[B, R, C]`-like tensor (leading dims flattened into the batch).
    pub fn mat_at(&self, b: usize) -> MatRef<'_, f32> {
        let r = self.rank();
        assert!(r >= 2, "mat_at: needs rank ≥ 2, got {:?}", self.shape);
        let (rows, cols) = (self.shape()[r - 2], self.shape()[r - 1]);
        let sz = rows * cols;
        MatRef::from_row_major_slice(&self.data()[b * sz..(b + 1) * sz], rows, cols)
    }

    fn mat_dims(&self) -> (usize, usize) {
        match self.rank() {
            0 => (1, 1),
            r => {
                let c = self.shape()[r - 1];
                (self.numel().checked_div(c).unwrap_or(0), c)
            }
        }
    }

    /// Largest absolute elementwise difference to `other` (same shape required).
    pub fn max_abs_diff(&self, other: &Tensor) -> f32 {
        assert_eq!(self.shape(), other.shape(), "max_abs_diff: shapes differ");
        self.data()
            .iter()
            .zip(other.data())
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()))
    }
}

impl TensorU8 {
    /// Converts to f32, multiplying each byte by `scale` (e.g. 1/255).
    pub fn to_f32(&self, scale: f32) -> Tensor {
        self.map(|x| x as f32 * scale)
    }
}

impl<T: fmt::Debug> fmt::Debug for TensorOf<T> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.data.len();
        let show = &self.data[..n.min(8)];
        write!(
            f,
            "Tensor{:?} {:?}{}",
            self.shape,
            show,
            if n > 8 { " …" } else { "" }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arange(shape: &[usize]) -> Tensor {
        Tensor::from_fn(shape, |i| i as f32)
    }

    #[test]
    fn permute_matches_index_formula() {
        let t = arange(&[2, 3, 4]);
        let p = t.permute(&[2, 0, 1]);
        assert_eq!(p.shape(), &[4, 2, 3]);
        for a in 0..2 {
            for b in 0..3 {
                for c in 0..4 {
                    assert_eq!(p.at(&[c, a, b]), t.at(&[a, b, c]));
                }
            }
        }
    }

    #[test]
    fn slice_cat_roundtrip() {
        let t = arange(&[3, 5, 2]);
        let a = t.slice(1, 0..2);
        let b = t.slice(1, 2..5);
        assert_eq!(Tensor::cat(&[&a, &b], 1), t);
        assert_eq!(t.select(0, 1).shape(), &[5, 2]);
        assert_eq!(t.select(0, 1).at(&[4, 1]), t.at(&[1, 4, 1]));
    }

    #[test]
    fn stack_adds_axis() {
        let a = arange(&[2, 3]);
        let b = a.map(|x| x + 100.0);
        let s = Tensor::stack(&[&a, &b], 1);
        assert_eq!(s.shape(), &[2, 2, 3]);
        assert_eq!(s.at(&[1, 1, 2]), b.at(&[1, 2]));
    }

    #[test]
    fn reshape_checks_count() {
        assert!(arange(&[2, 3]).try_reshape(&[7]).is_err());
        assert!(Tensor::new(vec![0.0; 5], &[2, 3]).is_err());
        assert!(Shape::new(&[1; 7]).is_err());
        assert_eq!(arange(&[2, 3]).reshape(&[3, 2]).shape(), &[3, 2]);
    }

    #[test]
    fn mat_view_and_u8() {
        let t = arange(&[2, 2, 3]);
        assert_eq!(t.as_mat().nrows(), 4);
        assert_eq!(t.mat_at(1)[(1, 2)], 11.0);
        let img = TensorU8::from_vec(vec![0, 255, 51], &[1, 1, 3]);
        let f = img.to_f32(1.0 / 255.0);
        assert!(f.max_abs_diff(&Tensor::from_vec(vec![0.0, 1.0, 0.2], &[1, 1, 3])) < 1e-6);
    }
}
