//! The reverse-mode tape: a [`Graph`] records one forward pass as nodes, `backward` walks it in
//! reverse. Build a new graph per training step; dropping it frees every intermediate.
//!
//! Ops are inherent methods on `Graph` (one family per file in `ops/`), each pairing a core
//! kernel with a [`BackwardOp`]. Custom fused ops (attention, STA) use [`Graph::apply`].

use crate::params::ParamId;
use crosta_core::Tensor;
use std::cell::RefCell;
use std::sync::Arc;

/// A handle to a node in a [`Graph`] (cheap to copy; only valid for the graph that made it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Var(pub(crate) usize);

impl Var {
    /// The node's position on the tape.
    pub fn index(self) -> usize {
        self.0
    }
}

/// The backward rule of one op: given the gradient of the output, the gradients of its inputs.
///
/// `inputs` are the values of the op's input nodes (in the order given to [`Graph::apply`]),
/// `output` the value it produced. Return one entry per input; `None` where `needs[i]` is false
/// (or the input has no gradient). Anything else the rule needs it keeps in `self`.
pub trait BackwardOp: Send + Sync {
    /// A short name for error messages and debugging.
    fn name(&self) -> &'static str;
    /// Gradients of the inputs.
    fn backward(
        &self,
        inputs: &[&Tensor],
        output: &Tensor,
        grad_out: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>>;
}

struct Node {
    value: Arc<Tensor>,
    parents: Vec<Var>,
    op: Option<Box<dyn BackwardOp>>,
    requires_grad: bool,
    param: Option<ParamId>,
}

/// One forward pass, recorded for reverse-mode differentiation.
#[derive(Default)]
pub struct Graph {
    nodes: RefCell<Vec<Node>>,
    no_grad: bool,
}

impl Graph {
    /// An empty graph that records backward rules.
    pub fn new() -> Graph {
        Graph::default()
    }

    /// A graph that records no backward rules (inference): ops only compute values.
    pub fn inference() -> Graph {
        Graph {
            nodes: RefCell::new(Vec::new()),
            no_grad: true,
        }
    }

    /// True when this graph records no backward rules.
    pub fn is_inference(&self) -> bool {
        self.no_grad
    }

    /// Number of nodes recorded so far.
    pub fn len(&self) -> usize {
        self.nodes.borrow().len()
    }

    /// True when nothing has been recorded.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn push(&self, node: Node) -> Var {
        let mut nodes = self.nodes.borrow_mut();
        nodes.push(node);
        Var(nodes.len() - 1)
    }

    /// A value that needs no gradient (data, masks).
    pub fn constant(&self, t: Tensor) -> Var {
        self.push(Node {
            value: Arc::new(t),
            parents: vec![],
            op: None,
            requires_grad: false,
            param: None,
        })
    }

    /// A leaf whose gradient is wanted (an input to differentiate with respect to).
    pub fn variable(&self, t: Tensor) -> Var {
        self.push(Node {
            value: Arc::new(t),
            parents: vec![],
            op: None,
            requires_grad: !self.no_grad,
            param: None,
        })
    }

    /// A leaf for parameter `id` sharing its storage (no copy); its gradient lands in
    /// [`Gradients::param_grads`].
    pub fn param_leaf(&self, id: ParamId, value: Arc<Tensor>) -> Var {
        self.push(Node {
            value,
            parents: vec![],
            op: None,
            requires_grad: !self.no_grad,
            param: Some(id),
        })
    }

    /// The value of `v` (shared, no copy).
    pub fn value(&self, v: Var) -> Arc<Tensor> {
        self.nodes.borrow()[v.0].value.clone()
    }

    /// The shape of `v`'s value.
    pub fn shape(&self, v: Var) -> Vec<usize> {
        self.nodes.borrow()[v.0].value.shape().to_vec()
    }

    /// True when a gradient flows to `v`.
    pub fn requires_grad(&self, v: Var) -> bool {
        self.nodes.borrow()[v.0].requires_grad
    }

    /// Records `output = op(inputs)`. The rule is kept only if some input needs a gradient.
    pub fn apply(&self, inputs: &[Var], output: Tensor, op: impl BackwardOp + 'static) -> Var {
        let requires_grad = !self.no_grad && inputs.iter().any(|&v| self.requires_grad(v));
        let (parents, op): (Vec<Var>, Option<Box<dyn BackwardOp>>) = if requires_grad {
            (inputs.to_vec(), Some(Box::new(op)))
        } else {
            (vec![], None)
        };
        self.push(Node {
            value: Arc::new(output),
            parents,
            op,
            requires_grad,
            param: None,
        })
    }

    /// Reverse pass from `loss` (which must hold one element), seeding its gradient with 1.
    pub fn backward(&self, loss: Var) -> Gradients {
        let shape = self.shape(loss);
        assert_eq!(
            shape.iter().product::<usize>(),
            1,
            "backward: loss must be a scalar, got shape {shape:?}"
        );
        self.backward_with(loss, Tensor::ones(&shape))
    }

    /// Reverse pass from `out` with an explicit output gradient `seed` (same shape as `out`).
    pub fn backward_with(&self, out: Var, seed: Tensor) -> Gradients {
        let nodes = self.nodes.borrow();
        assert_eq!(
            nodes[out.0].value.shape(),
            seed.shape(),
            "backward_with: seed shape differs from output"
        );
        let mut grads: Vec<Option<Tensor>> = (0..nodes.len()).map(|_| None).collect();
        grads[out.0] = Some(seed);
        for i in (0..=out.0).rev() {
            let node = &nodes[i];
            let Some(op) = node.op.as_ref() else { continue };
            let Some(g) = grads[i].take() else { continue };
            let inputs: Vec<&Tensor> = node.parents.iter().map(|p| &*nodes[p.0].value).collect();
            let needs: Vec<bool> = node
                .parents
                .iter()
                .map(|p| nodes[p.0].requires_grad)
                .collect();
            let input_grads = op.backward(&inputs, &node.value, &g, &needs);
            assert_eq!(
                input_grads.len(),
                node.parents.len(),
                "backward of {}: wrong number of gradients",
                op.name()
            );
            for ((p, ig), need) in node.parents.iter().zip(input_grads).zip(needs) {
                let Some(ig) = ig else { continue };
                if !need {
                    continue;
                }
                assert_eq!(
                    ig.shape(),
                    nodes[p.0].value.shape(),
                    "backward of {}: gradient shape {:?} differs from input shape {:?}",
                    op.name(),
                    ig.shape(),
                    nodes[p.0].value.shape()
                );
                accumulate(&mut grads[p.0], ig);
            }
            // Intermediate gradients are not kept: only leaves' survive (memory stays flat).
            grads[i] = if node.op.is_some() && node.param.is_none() {
                None
            } else {
                Some(g)
            };
        }
        // Parameter leaves' gradients move to `param_grads` (no copy: they are the size of
        // the model); `Gradients::get` still finds them by leaf.
        let mut param_grads = Vec::new();
        for (i, node) in nodes.iter().enumerate() {
            if let Some(id) = node.param {
                if let Some(g) = grads[i].take() {
                    param_grads.push((id, i, g));
                }
            }
        }
        Gradients {
            by_node: grads,
            param_grads,
        }
    }
}

fn accumulate(slot: &mut Option<Tensor>, g: Tensor) {
    match slot {
        Some(acc) => {
            for (a, b) in acc.data_mut().iter_mut().zip(g.data()) {
                *a += b;
            }
        }
        None => *slot = Some(g),
    }
}

/// The result of a backward pass: gradients of leaves and of parameters.
pub struct Gradients {
    /// Gradients of the non-parameter leaves, by node.
    by_node: Vec<Option<Tensor>>,
    /// Gradients of the parameter leaves: parameter, leaf node, gradient.
    param_grads: Vec<(ParamId, usize, Tensor)>,
}

impl Gradients {
    /// The gradient of leaf `v` (None when no gradient reached it).
    pub fn get(&self, v: Var) -> Option<&Tensor> {
        self.by_node.get(v.0).and_then(|g| g.as_ref()).or_else(|| {
            self.param_grads
                .iter()
                .find(|(_, node, _)| *node == v.0)
                .map(|(_, _, g)| g)
        })
    }

    /// Gradients of the parameter leaves, one entry per leaf (a parameter used through several
    /// leaves appears several times; [`crate::ParamStore::accumulate`] sums them).
    pub fn param_grads(&self) -> Vec<(ParamId, &Tensor)> {
        self.param_grads.iter().map(|(id, _, g)| (*id, g)).collect()
    }

    /// [`Gradients::param_grads`], owned (the rest of the pass is dropped).
    pub fn into_param_grads(self) -> Vec<(ParamId, Tensor)> {
        self.param_grads
            .into_iter()
            .map(|(id, _, g)| (id, g))
            .collect()
    }
}
