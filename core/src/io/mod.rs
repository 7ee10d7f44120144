//! File I/O shared by every crate above core: atomic writes ([`atomic_file`]) and the
//! safetensors format ([`safetensors`]: [`SafeWriter`] / [`SafeFile`]) that parameters,
//! checkpoints and dataset shards are stored in. Every error is a [`FileError`] naming the
//! file (and the tensor, where there is one).

pub mod atomic_file;
pub mod error;
pub mod safetensors;

pub use self::safetensors::{save_safetensors, SafeFile, SafeWriter, TensorEntry};
pub use error::FileError;
