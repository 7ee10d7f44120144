//! The error type of `crosta-autograd`: parameter files and optimizer state that do not fit.

/// Errors from `crosta-autograd`.
#[derive(Debug, thiserror::Error)]
pub enum AutogradError {
    /// A file that cannot be read or written, or a safetensors file that is malformed or
    /// holds a tensor with another dtype ([`crosta_core::io`]); it names the file itself.
    #[error(transparent)]
    File(#[from] crosta_core::io::FileError),
    /// A tensor the model needs is missing from the file.
    #[error("{path}: tensor '{name}' is missing")]
    MissingTensor { path: String, name: String },
    /// A tensor in the file is not known to the model.
    #[error("{path}: unexpected tensor '{name}' (not a parameter of this model)")]
    UnexpectedTensor { path: String, name: String },
    /// A tensor whose shape differs from the parameter's.
    #[error("{path}: tensor '{name}' has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        path: String,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// Metadata that is missing or malformed.
    #[error("{path}: metadata: {detail}")]
    Metadata { path: String, detail: String },
    /// Optimizer state that does not fit the optimizer or the parameters.
    #[error("{path}: optimizer state: {detail}")]
    OptimState { path: String, detail: String },
}

/// Result with [`AutogradError`].
pub type Result<T, E = AutogradError> = std::result::Result<T, E>;
