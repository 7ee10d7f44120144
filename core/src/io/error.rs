//! The error type of file I/O ([`super::safetensors`]): every variant names the file, and the
//! tensor where there is one.

/// Errors reading or writing a file.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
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
    /// A tensor asked for is not in the file.
    #[error("{path}: tensor '{name}' is missing")]
    MissingTensor { path: String, name: String },
    /// A tensor stored with another dtype.
    #[error("{path}: tensor '{name}' has dtype {found}, expected {expected}")]
    DtypeMismatch {
        path: String,
        name: String,
        expected: String,
        found: String,
    },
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
}
