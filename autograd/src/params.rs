//! The parameter store: named tensors (PyTorch `state_dict` names such as
//! `blocks.0.cross.q.weight`) with their accumulated gradients.

use crate::graph::{Gradients, Graph, Var};
use crosta_core::Tensor;
use std::collections::BTreeMap;
use std::sync::Arc;

/// Work (elements) from which gradient sums and optimizer updates run on several threads.
pub(crate) const PAR_MIN_ELEMENTS: usize = 1 << 16;

/// Panics (a model bug) unless `g` has `p`'s shape.
fn check_grad_shape(p: &Param, g: &Tensor) {
    assert_eq!(
        p.value.shape(),
        g.shape(),
        "gradient for '{}' has shape {:?}, parameter is {:?}",
        p.name,
        g.shape(),
        p.value.shape()
    );
}

/// `acc += g`, element-wise.
fn add_into(acc: &mut Tensor, g: &Tensor) {
    acc.data_mut()
        .iter_mut()
        .zip(g.data())
        .for_each(|(a, b)| *a += b);
}

/// Index of a parameter in its [`ParamStore`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub usize);

/// One named parameter and its gradient accumulator.
#[derive(Clone, Debug)]
pub struct Param {
    /// Hierarchical name, PyTorch style.
    pub name: String,
    /// Current value (shared with graphs during a step; updated in place by optimizers).
    pub value: Arc<Tensor>,
    /// Gradient accumulated since the last `zero_grad` (None until a gradient arrives).
    pub grad: Option<Tensor>,
}

/// All parameters of a model, in registration order.
#[derive(Clone, Debug, Default)]
pub struct ParamStore {
    params: Vec<Param>,
    by_name: BTreeMap<String, ParamId>,
}

impl ParamStore {
    /// An empty store.
    pub fn new() -> ParamStore {
        ParamStore::default()
    }

    /// Registers a parameter; panics if the name is taken (model construction bug).
    pub fn add(&mut self, name: impl Into<String>, value: Tensor) -> ParamId {
        let name = name.into();
        assert!(
            !self.by_name.contains_key(&name),
            "parameter '{name}' registered twice"
        );
        let id = ParamId(self.params.len());
        self.by_name.insert(name.clone(), id);
        self.params.push(Param {
            name,
            value: Arc::new(value),
            grad: None,
        });
        id
    }

    /// Number of parameters (tensors).
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// True when no parameters are registered.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Total number of scalar elements.
    pub fn num_elements(&self) -> usize {
        self.params.iter().map(|p| p.value.numel()).sum()
    }

    /// The id of parameter `name`.
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.by_name.get(name).copied()
    }

    /// Parameter `id`.
    pub fn get(&self, id: ParamId) -> &Param {
        &self.params[id.0]
    }

    /// Parameter `id`, mutable.
    pub fn get_mut(&mut self, id: ParamId) -> &mut Param {
        &mut self.params[id.0]
    }

    /// The value of parameter `id`.
    pub fn value(&self, id: ParamId) -> &Tensor {
        &self.params[id.0].value
    }

    /// Mutable value of parameter `id` (copies only if a graph still shares it).
    pub fn value_mut(&mut self, id: ParamId) -> &mut Tensor {
        Arc::make_mut(&mut self.params[id.0].value)
    }

    /// All parameters in registration order.
    pub fn iter(&self) -> impl Iterator<Item = (ParamId, &Param)> {
        self.params.iter().enumerate().map(|(i, p)| (ParamId(i), p))
    }

    /// All parameters, mutable.
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (ParamId, &mut Param)> {
        self.params
            .iter_mut()
            .enumerate()
            .map(|(i, p)| (ParamId(i), p))
    }

    /// A graph leaf for parameter `id` (shares storage with the store).
    pub fn leaf(&self, g: &Graph, id: ParamId) -> Var {
        g.param_leaf(id, self.params[id.0].value.clone())
    }

    /// Adds a backward pass's parameter gradients into the accumulators.
    pub fn accumulate(&mut self, grads: &Gradients) {
        for (id, g) in grads.param_grads() {
            self.accumulate_one(id, g);
        }
    }

    /// Adds `g` into parameter `id`'s accumulator.
    pub fn accumulate_one(&mut self, id: ParamId, g: &Tensor) {
        let p = &mut self.params[id.0];
        check_grad_shape(p, g);
        match &mut p.grad {
            Some(acc) => add_into(acc, g),
            None => p.grad = Some(g.clone()),
        }
    }

    /// Adds the parameter gradients of several backward passes (data-parallel chunks) into
    /// the accumulators. The gradients are taken by value, so the first one of each parameter
    /// becomes its accumulator without a copy. Per parameter the additions run in list order
    /// (pass by pass, leaf by leaf), exactly as repeated [`ParamStore::accumulate`] calls, so
    /// the sums do not depend on how parameters are spread over the rayon pool.
    pub fn accumulate_passes(&mut self, passes: Vec<Gradients>) {
        let mut per_param: Vec<Vec<Tensor>> = self.params.iter().map(|_| Vec::new()).collect();
        for pass in passes {
            for (id, g) in pass.into_param_grads() {
                check_grad_shape(&self.params[id.0], &g);
                per_param[id.0].push(g);
            }
        }
        let mut work: Vec<(&mut Param, Vec<Tensor>)> = self
            .params
            .iter_mut()
            .zip(per_param)
            .filter(|(_, g)| !g.is_empty())
            .collect();
        let sum = |(p, grads): &mut (&mut Param, Vec<Tensor>)| {
            let mut grads = std::mem::take(grads).into_iter();
            let mut acc = match p.grad.take() {
                Some(acc) => acc,
                None => grads.next().expect("work items hold at least one gradient"),
            };
            for g in grads {
                add_into(&mut acc, &g);
            }
            p.grad = Some(acc);
        };
        let elements: usize = work.iter().map(|(p, g)| p.value.numel() * g.len()).sum();
        if elements >= PAR_MIN_ELEMENTS && !crosta_core::threads::in_worker() {
            use rayon::prelude::*;
            work.par_iter_mut().for_each(sum);
        } else {
            work.iter_mut().for_each(sum);
        }
    }

    /// Clears every gradient accumulator.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.grad = None;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Backward passes that each give parameter 0 two leaves and parameter 1 one.
    fn passes(store: &ParamStore, n: usize) -> Vec<Gradients> {
        (0..n)
            .map(|k| {
                let g = Graph::new();
                let a = store.leaf(&g, ParamId(0));
                let a2 = store.leaf(&g, ParamId(0));
                let b = store.leaf(&g, ParamId(1));
                let s = g.add(
                    g.sum_all(g.mul(a, a2)),
                    g.sum_all(g.scale(b, 0.5 + k as f32)),
                );
                let s = g.add(s, g.sum_all(g.mul(a, a)));
                g.backward(s)
            })
            .collect()
    }

    #[test]
    fn accumulate_passes_equals_repeated_accumulate_bit_for_bit() {
        // 2^17 + 3 elements: above the parallel threshold, with a ragged length.
        let mut store = ParamStore::new();
        store.add(
            "a",
            Tensor::from_fn(&[(1 << 17) + 3], |i| ((i % 89) as f32).sin()),
        );
        store.add("b", Tensor::from_fn(&[5, 3], |i| i as f32 * 0.25));
        store.add("unused", Tensor::from_fn(&[4], |i| i as f32));
        for preexisting in [false, true] {
            let mut want = store.clone();
            let mut got = store.clone();
            if preexisting {
                let g = Tensor::from_fn(&[5, 3], |i| 1.0 / (i as f32 + 1.0));
                want.accumulate_one(ParamId(1), &g);
                got.accumulate_one(ParamId(1), &g);
            }
            for p in passes(&store, 3) {
                want.accumulate(&p);
            }
            got.accumulate_passes(passes(&store, 3));
            for ((_, w), (_, g)) in want.iter().zip(got.iter()) {
                assert_eq!(
                    w.grad.as_ref().map(|t| t.data().to_vec()),
                    g.grad.as_ref().map(|t| t.data().to_vec()),
                    "{}",
                    w.name
                );
            }
            assert!(got.get(ParamId(2)).grad.is_none());
        }
    }
}
