//! The error type of `crosta-models`: datasets now; models, trainer and checkpoints add
//! their variants here. Every variant names the file/tensor/field, what was expected and found.

use crosta_autograd::AutogradError;

/// Errors from `crosta-models`.
///
/// Marked `#[non_exhaustive]` so later parts of the crate (models, trainer) can add variants
/// without breaking matches elsewhere; callers outside the crate need a wildcard arm.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// A file or directory could not be read, written, created or removed.
    #[error("{path}: {cause}")]
    Io {
        /// The file or directory.
        path: String,
        /// The underlying error (shown in the message, deliberately not a `source()`, so
        /// `anyhow`'s `{:#}` does not print it twice).
        cause: std::io::Error,
    },
    /// A file-level error (unreadable or corrupt safetensors file, wrong dtype, …); it names
    /// the file itself.
    #[error(transparent)]
    File(#[from] crosta_core::io::FileError),
    /// A parameter-store or optimizer-state error; it names the file itself.
    #[error(transparent)]
    Autograd(#[from] AutogradError),
    /// A `manifest.json` that cannot be parsed or is inconsistent with itself.
    #[error("{path}: invalid manifest: {detail}")]
    Manifest {
        /// The manifest file.
        path: String,
        /// What is wrong.
        detail: String,
    },
    /// A shard file listed in the manifest does not exist.
    #[error("{path}: shard listed in {manifest} is missing")]
    MissingShard {
        /// The missing shard file.
        path: String,
        /// The manifest that lists it.
        manifest: String,
    },
    /// A shard that disagrees with the manifest (episode range, step count, metadata).
    #[error("{path}: {detail}")]
    ShardMismatch {
        /// The shard file.
        path: String,
        /// What differs: expected and found.
        detail: String,
    },
    /// A tensor the format requires is missing from a file.
    #[error("{path}: tensor '{name}' is missing")]
    MissingTensor {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
    },
    /// A tensor whose shape is not what the spec requires.
    #[error("{path}: tensor '{name}' has shape {found:?}, expected {expected:?}")]
    TensorShape {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
        /// The required shape.
        expected: Vec<usize>,
        /// The stored shape.
        found: Vec<usize>,
    },
    /// A tensor stored with another dtype than the format requires.
    #[error("{path}: tensor '{name}' has dtype {found}, expected {expected}")]
    TensorDtype {
        /// The file.
        path: String,
        /// The tensor name.
        name: String,
        /// The required dtype (`F32`, `U8`).
        expected: String,
        /// The stored dtype.
        found: String,
    },
    /// An episode record (handed to a writer, or read back) whose field does not fit the spec.
    #[error("episode {episode}: field '{field}': expected {expected}, found {found}")]
    InvalidEpisode {
        /// Global episode index.
        episode: usize,
        /// Field name (`proprio`, `rgb.front`, `clean`, `meta.perturbations`, …).
        field: String,
        /// What the spec requires.
        expected: String,
        /// What was given.
        found: String,
    },
    /// Two environment specs that cannot be used together; lists every difference.
    #[error("{context}: incompatible environment spec: {}", differences.join("; "))]
    SpecMismatch {
        /// Where the mismatch was found (a file, or `dataset <dir> vs model`).
        context: String,
        /// One line per difference, as given by `EnvSpec::incompatibilities`.
        differences: Vec<String>,
    },
    /// `DatasetWriter::create` on a directory that already holds a dataset.
    #[error("{path}: already holds a dataset (manifest.json exists); use DatasetWriter::resume to continue it")]
    AlreadyExists {
        /// The dataset directory.
        path: String,
    },
    /// An index past the end of a collection.
    #[error("{what} {index} out of range (have {len})")]
    OutOfRange {
        /// What was indexed (`episode`, `step of episode 3`, …).
        what: String,
        /// The index given.
        index: usize,
        /// The number of elements.
        len: usize,
    },
    /// A model configuration (preset, TOML file or checkpoint metadata) that is invalid.
    #[error("{context}: model config field '{field}': {detail}")]
    Config {
        /// Where the config came from (preset name, file path, checkpoint).
        context: String,
        /// The offending field.
        field: String,
        /// What was expected and found.
        detail: String,
    },
    /// A policy checkpoint that cannot be used (wrong format, version, metadata).
    #[error("{path}: policy checkpoint: {detail}")]
    Checkpoint {
        /// The checkpoint file.
        path: String,
        /// What is wrong: expected and found.
        detail: String,
    },
    /// Observations handed to a policy that do not fit its spec (shapes, missing inputs).
    #[error("policy input '{field}': expected {expected}, found {found}")]
    PolicyInput {
        /// The input field (`proprio`, `extero`, `rgb[0]`, `extero_present`, …).
        field: String,
        /// What the policy's spec requires.
        expected: String,
        /// What was given.
        found: String,
    },
    /// An argument outside its valid range.
    #[error("invalid argument '{name}': {detail}")]
    InvalidArgument {
        /// The argument name.
        name: String,
        /// What was expected and found.
        detail: String,
    },
    /// Training stopped at a step (non-finite loss or gradients, a failed validation).
    #[error("training step {step}: {detail}")]
    Training {
        /// The 1-based optimizer step that failed.
        step: usize,
        /// What went wrong.
        detail: String,
    },
}

/// Result with [`ModelError`].
pub type Result<T, E = ModelError> = std::result::Result<T, E>;

/// A path rendered for an error message.
pub(crate) fn pstr(path: &std::path::Path) -> String {
    path.display().to_string()
}

/// An I/O error naming `path`.
pub(crate) fn io_err(path: &std::path::Path, cause: std::io::Error) -> ModelError {
    ModelError::Io {
        path: pstr(path),
        cause,
    }
}
