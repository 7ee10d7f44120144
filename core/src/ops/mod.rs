//! CPU kernels on [`crate::Tensor`], one family per file.

pub mod activation;
pub mod amx;
pub mod conv;
pub mod elementwise;
pub mod embedding;
pub mod fastmath;
pub mod lstm;
pub mod matmul;
pub mod norm;
pub mod packed;
pub mod reduce;
pub mod softmax;
pub mod step_linear;
