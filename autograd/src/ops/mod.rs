//! Differentiable ops: inherent methods on [`crate::Graph`], one family per file, each with a
//! finite-difference gradient check in its tests.

mod activation;
mod attention;
mod conv;
mod elementwise;
mod embedding;
mod loss;
mod lstm;
mod matmul;
mod norm;
mod reduce;
mod shape;
mod softmax;
