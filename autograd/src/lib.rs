//! `crosta-autograd`: reverse-mode automatic differentiation over `crosta-core` tensors,
//! plus the parameter store, safetensors I/O, optimizers and the gradient checker.

pub mod atomic_file;
pub mod error;
pub mod gradcheck;
pub mod graph;
pub mod io;
pub mod ops;
pub mod optim;
pub mod params;

pub use error::{AutogradError, Result};
pub use gradcheck::{assert_gradcheck, gradcheck, GradcheckOpts};
pub use graph::{BackwardOp, Gradients, Graph, Var};
pub use io::{save_safetensors, SafeFile, SafeWriter, TensorEntry, OPTIM_PREFIX};
pub use optim::{
    clip_coefficient, clip_grad_norm, grad_norm, load_checkpoint, save_checkpoint, AdamW,
    Optimizer, Sgd, WarmupCosine,
};
pub use params::{Param, ParamId, ParamStore};
