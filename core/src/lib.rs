//! `crosta-core`: the tensor type and the CPU kernels every other crate builds on, and the
//! file I/O (atomic writes, safetensors) they all share.
//!
//! Conventions: constructors from outside data return `Result`; kernels assume shapes were
//! validated by their caller and panic with a message naming the op and both shapes otherwise.
//! Every kernel has a naive oracle in its tests.

pub mod attention;
pub mod block_cache;
pub mod cpu;
pub mod error;
pub mod io;
pub mod ops;
pub mod rng;
pub mod spec;
pub mod team;
pub mod tensor;
#[doc(hidden)]
pub mod testing;
pub mod threads;

pub use error::{CoreError, Result};
pub use spec::{CameraSpec, EnvSpec};
pub use tensor::{Shape, Tensor, TensorOf, TensorU8, MAX_RANK};
