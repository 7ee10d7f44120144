//! `crosta-autograd`: reverse-mode automatic differentiation over `crosta-core` tensors,
//! plus the parameter store (saved and loaded as safetensors through `crosta_core::io`),
//! optimizers and the gradient checker.

pub mod error;
pub mod gradcheck;
pub mod graph;
pub mod ops;
pub mod optim;
pub mod params;
pub mod params_io;

pub use error::{AutogradError, Result};
pub use gradcheck::{assert_gradcheck, gradcheck, GradcheckOpts};
pub use graph::{BackwardOp, Gradients, Graph, Var};
pub use optim::{
    clip_coefficient, clip_grad_norm, grad_norm, load_checkpoint, save_checkpoint, AdamW,
    Optimizer, Sgd, WarmupCosine,
};
pub use params::{Param, ParamId, ParamStore};
pub use params_io::OPTIM_PREFIX;
