//! Embedding lookup (rows of a `[V, D]` table gathered by id) and its backward scatter-add.

use crate::Tensor;

fn table_dims(op: &str, table: &Tensor) -> (usize, usize) {
    assert_eq!(
        table.rank(),
        2,
        "{op}: table must be [V, D], got {:?}",
        table.shape()
    );
    (table.dim(0), table.dim(1))
}

fn check_id(op: &str, id: usize, pos: usize, v: usize) {
    assert!(
        id < v,
        "{op}: id {id} at position {pos} out of range for a table of {v} rows"
    );
}

/// Rows `ids` of `table` `[V, D]`, as `[ids.len(), D]`; panics naming any id ≥ V.
pub fn embedding(table: &Tensor, ids: &[usize]) -> Tensor {
    let (v, d) = table_dims("embedding", table);
    let mut data = Vec::with_capacity(ids.len() * d);
    for (pos, &id) in ids.iter().enumerate() {
        check_id("embedding", id, pos, v);
        data.extend_from_slice(&table.data()[id * d..(id + 1) * d]);
    }
    Tensor::from_vec(data, &[ids.len(), d])
}

/// Gradient of [`embedding`] w.r.t. the table: row i of `grad` `[ids.len(), D]` (any shape with
/// that many elements) is added into row `ids[i]` of a zero `[v, D]` tensor.
pub fn embedding_backward(grad: &Tensor, ids: &[usize], v: usize) -> Tensor {
    let d = if ids.is_empty() {
        grad.shape().last().copied().unwrap_or(0)
    } else {
        grad.numel() / ids.len()
    };
    assert_eq!(
        grad.numel(),
        ids.len() * d,
        "embedding_backward: gradient {:?} does not hold {} rows",
        grad.shape(),
        ids.len()
    );
    let mut out = Tensor::zeros(&[v, d]);
    if d == 0 {
        return out;
    }
    let od = out.data_mut();
    for (pos, (&id, g)) in ids.iter().zip(grad.data().chunks_exact(d)).enumerate() {
        check_id("embedding_backward", id, pos, v);
        od[id * d..(id + 1) * d]
            .iter_mut()
            .zip(g)
            .for_each(|(o, &x)| *o += x);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal_tensor, Rng};

    #[test]
    fn gathers_rows_and_scatters_back() {
        let mut rng = Rng::new(61);
        let table = normal_tensor(&mut rng, &[5, 3], 0.0, 1.0);
        let ids = [4, 0, 4, 2];
        let e = embedding(&table, &ids);
        assert_eq!(e.shape(), &[4, 3]);
        for (i, &id) in ids.iter().enumerate() {
            for j in 0..3 {
                assert_eq!(e.at(&[i, j]), table.at(&[id, j]));
            }
        }
        let g = normal_tensor(&mut rng, &[4, 3], 0.0, 1.0);
        let dt = embedding_backward(&g, &ids, 5);
        // Oracle: row r of dt is the sum of the gradient rows whose id is r.
        for r in 0..5 {
            for j in 0..3 {
                let want: f32 = (0..4).filter(|&i| ids[i] == r).map(|i| g.at(&[i, j])).sum();
                assert!((dt.at(&[r, j]) - want).abs() < 1e-6);
            }
        }
        assert_eq!(embedding(&table, &[]).shape(), &[0, 3]);
    }

    #[test]
    #[should_panic(expected = "embedding: id 7 at position 1 out of range for a table of 5 rows")]
    fn bad_id_panics() {
        embedding(&Tensor::zeros(&[5, 2]), &[0, 7]);
    }
}
