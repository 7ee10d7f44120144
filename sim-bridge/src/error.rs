//! The error type of `crosta-sim`: bad task ids, malformed actions and misuse of environments.
//! Environments never panic on outside input; they return one of these instead.

/// Errors from environments, the registry, experts and data collection.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A task id the registry does not know.
    #[error("unknown task id `{id}` (known: {known})")]
    UnknownTask {
        /// The id asked for.
        id: String,
        /// Comma-separated known ids.
        known: String,
    },
    /// An action of the wrong length.
    #[error("action has length {got}, expected {expected}")]
    ActionLength {
        /// The action dimension of the spec.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// An action containing NaN or infinity.
    #[error("action contains a non-finite value at index {index}")]
    NonFiniteAction {
        /// Index of the first bad value.
        index: usize,
    },
    /// `step` called after the episode terminated or was truncated, without a `reset`.
    #[error("step called on a finished episode; call reset first")]
    EpisodeOver,
    /// An option or configuration value out of range.
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// A batch whose size does not match the vectorized runner.
    #[error("batch of {got} values, expected {expected}")]
    BatchSize {
        /// Batch size times action dimension.
        expected: usize,
        /// The length given.
        got: usize,
    },
    /// An environment without privileged state was handed to an expert.
    #[error("environment `{0}` exposes no privileged world view for an expert")]
    NoWorldView(String),
    /// An external simulator failed (ManiSkill through Python: missing venv, a Python
    /// exception with the last lines of its traceback).
    #[error("{0}")]
    External(String),
}

/// Result with [`SimError`].
pub type Result<T, E = SimError> = std::result::Result<T, E>;
