//! The error type of `crosta-autograd`: parameter files and optimizer state that do not fit.

/// Errors from `crosta-autograd`.
#[derive(Debug, thiserror::Error)]
pub enum AutogradError {
    /// A file could not be read or written.
    #[error("{path}: {cause}")]
    Io {
        path: String,
        /// The underlying error (in the message, deliberately not a `source()`: `anyhow`'s
        /// `{:#}` would print it twice).
        cause: std::io::Error,
    },
    /// A safetensors file that cannot be parsed (truncated, corrupt header, …).
    #[error("{path}: not a valid safetensors file: {detail}")]
    Corrupt { path: String, detail: String },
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
    /// A tensor stored with another dtype.
    #[error("{path}: tensor '{name}' has dtype {found}, expected {expected}")]
    DtypeMismatch {
        path: String,
        name: String,
        expected: String,
        found: String,
    },
    /// Metadata that is missing or malformed.
    #[error("{path}: metadata: {detail}")]
    Metadata { path: String, detail: String },
    /// The same tensor name given twice to one writer.
    #[error("{path}: tensor '{name}' given twice")]
    DuplicateTensor { path: String, name: String },
    /// A tensor name the format reserves or that cannot be stored.
    #[error("{path}: invalid tensor name '{name}': {detail}")]
    InvalidName {
        path: String,
        name: String,
        detail: String,
    },
    /// Optimizer state that does not fit the optimizer or the parameters.
    #[error("{path}: optimizer state: {detail}")]
    OptimState { path: String, detail: String },
}

/// Result with [`AutogradError`].
pub type Result<T, E = AutogradError> = std::result::Result<T, E>;
