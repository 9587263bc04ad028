//! The pipeline's error type. Every variant says what to do next: which file is bad, which
//! checkpoint is the last good one, which field of a config is out of range.

use std::path::{Path, PathBuf};

use cobev_data::DataError;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// A dataset, config or output file problem (names the file, and the line for parse errors).
    #[error(transparent)]
    Data(#[from] DataError),
    /// The evaluation rejected its inputs or config.
    #[error(transparent)]
    Eval(#[from] cobev_eval::EvalError),
    /// A tensor operation failed (shape mismatch, unsupported op…).
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// A checkpoint is missing, incomplete, corrupt or does not fit the model or config.
    #[error("checkpoint {}: {msg}", path.display())]
    Checkpoint { path: PathBuf, msg: String },
    /// The loss (or the gradient norm) became NaN or infinite: training stops before the
    /// optimizer step, so the parameters are those of the step before.
    #[error(
        "non-finite {what} ({value}) at step {step} (epoch {epoch}); training stopped. {}",
        match last_checkpoint {
            Some(p) => format!("Last good checkpoint: {}", p.display()),
            None => "No checkpoint was written before it.".to_string(),
        }
    )]
    NonFinite {
        what: String,
        value: f64,
        step: u64,
        epoch: usize,
        last_checkpoint: Option<PathBuf>,
    },
    /// Anything else the user has to fix (bad option combination, empty dataset, …).
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, PipelineError>;

impl PipelineError {
    pub fn checkpoint(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        PipelineError::Checkpoint {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }

    pub fn invalid(msg: impl Into<String>) -> Self {
        PipelineError::Invalid(msg.into())
    }
}
