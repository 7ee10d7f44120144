//! The parameter store: named tensors (PyTorch `state_dict` names such as
//! `blocks.0.cross.q.weight`) with their accumulated gradients.

use crate::graph::{Gradients, Graph, Var};
use crosta_core::Tensor;
use std::collections::BTreeMap;
use std::sync::Arc;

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
        assert_eq!(
            p.value.shape(),
            g.shape(),
            "gradient for '{}' has shape {:?}, parameter is {:?}",
            p.name,
            g.shape(),
            p.value.shape()
        );
        match &mut p.grad {
            Some(acc) => acc
                .data_mut()
                .iter_mut()
                .zip(g.data())
                .for_each(|(a, b)| *a += b),
            None => p.grad = Some(g.clone()),
        }
    }

    /// Clears every gradient accumulator.
    pub fn zero_grad(&mut self) {
        for p in &mut self.params {
            p.grad = None;
        }
    }
}
