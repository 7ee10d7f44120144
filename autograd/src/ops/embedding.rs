//! Differentiable embedding lookup: rows of a `[V, D]` table gathered by constant ids; the
//! gradient is scatter-added into the table rows (repeated ids accumulate).

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::embedding::{embedding, embedding_backward};
use crosta_core::Tensor;

struct EmbeddingBackward {
    ids: Vec<usize>,
}

impl BackwardOp for EmbeddingBackward {
    fn name(&self) -> &'static str {
        "embedding"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let v = inputs[0].dim(0);
        vec![needs[0].then(|| embedding_backward(g, &self.ids, v))]
    }
}

impl Graph {
    /// Rows `ids` of `table` `[V, D]` as `[ids.len(), D]` (panics naming an id ≥ V).
    pub fn embedding(&self, table: Var, ids: &[usize]) -> Var {
        let out = embedding(&self.value(table), ids);
        let ids = if self.requires_grad(table) {
            ids.to_vec()
        } else {
            Vec::new()
        };
        self.apply(&[table], out, EmbeddingBackward { ids })
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crate::ops::loss::testutil::randn;

    #[test]
    fn embedding_gradient_scatters_with_repeats() {
        let table = randn(&[5, 3], 800);
        assert_gradcheck(&[table], |g, v| g.embedding(v[0], &[4, 0, 4, 2, 4]));
    }
}
