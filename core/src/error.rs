//! The error type of `crosta-core`: what can go wrong when building tensors from outside data.
//! Shape mismatches inside kernels are programming errors and panic with a message instead.

/// Errors from `crosta-core`.
#[derive(Debug, thiserror::Error)]
pub enum CoreError {
    /// A shape of more than `MAX_RANK` dimensions.
    #[error("tensor rank {rank} exceeds the maximum of 6")]
    RankTooLarge { rank: usize },
    /// Data whose length does not fit the shape.
    #[error("data of length {got} does not fit shape {shape:?} ({} elements expected)", shape.iter().product::<usize>())]
    DataLength { shape: Vec<usize>, got: usize },
    /// Shapes that do not fit an operation.
    #[error("{op}: {detail}")]
    ShapeMismatch { op: &'static str, detail: String },
    /// Any other invalid argument.
    #[error("{0}")]
    Invalid(String),
}

/// Result with [`CoreError`].
pub type Result<T, E = CoreError> = std::result::Result<T, E>;
