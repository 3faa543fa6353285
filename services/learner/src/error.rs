//! The learner's errors.

use crate::checkpoint::CheckpointError;

#[derive(Debug, thiserror::Error)]
pub enum LearnerError {
    /// A network computation failed (candle or the fused engine).
    #[error("compute: {0}")]
    Compute(#[from] candle_core::Error),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// The task sentence's embedding, or the adapters it starts, cannot be used.
    #[error("VLE instruction: {0}")]
    Instruction(String),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
}

impl LearnerError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        LearnerError::Io { path: path.display().to_string(), source }
    }
}
