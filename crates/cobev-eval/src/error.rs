//! The crate's error type. Input errors name the file (and line, through [`DataError`]); config
//! errors name the field and the allowed values; in-memory inputs name the frame and the object.

use cobev_data::DataError;

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A label, calibration, denorm or mask file is missing or malformed.
    #[error(transparent)]
    Data(#[from] DataError),
    /// A configuration value is out of range or inconsistent.
    #[error("config field `{field}`: {msg}")]
    Config { field: String, msg: String },
    /// An in-memory input is unusable (non-finite number, prediction without score, …).
    #[error("frame `{frame}`: {msg}")]
    Input { frame: String, msg: String },
    /// A metric needs data the input does not carry (e.g. a denorm for the Rope3D similarity).
    #[error("{0}")]
    Missing(String),
}

pub type Result<T> = std::result::Result<T, EvalError>;

impl EvalError {
    pub fn config(field: impl Into<String>, msg: impl Into<String>) -> Self {
        EvalError::Config {
            field: field.into(),
            msg: msg.into(),
        }
    }

    pub fn input(frame: impl Into<String>, msg: impl Into<String>) -> Self {
        EvalError::Input {
            frame: frame.into(),
            msg: msg.into(),
        }
    }
}
