//! One error type for every reader and writer of the crate. Each variant names the file, and
//! parse errors also name the 1-based line, so a user can open the offending row directly.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file could not be opened, read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A row of a text file is malformed (wrong field count, non-numeric or non-finite value).
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        msg: String,
    },
    /// The file parsed but its content is unusable (missing key, wrong shape, corrupt image, …).
    #[error("{}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
}

pub type Result<T> = std::result::Result<T, DataError>;

impl DataError {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    pub fn parse(path: impl AsRef<Path>, line: usize, msg: impl Into<String>) -> Self {
        DataError::Parse {
            path: path.as_ref().to_path_buf(),
            line,
            msg: msg.into(),
        }
    }

    pub fn invalid(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        DataError::Invalid {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }

    /// The file this error is about.
    pub fn path(&self) -> &Path {
        match self {
            DataError::Io { path, .. }
            | DataError::Parse { path, .. }
            | DataError::Invalid { path, .. } => path,
        }
    }
}

/// Reads a whole text file, mapping the I/O error to one that names the file.
pub fn read_text(path: impl AsRef<Path>) -> Result<String> {
    let path = path.as_ref();
    std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))
}

/// Writes a file atomically: the content goes to a sibling temporary file that is renamed over
/// the target, so a crash or a full disk never leaves a half-written file behind.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    let path = path.as_ref();
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        }
    }
    let file_name = path
        .file_name()
        .ok_or_else(|| DataError::invalid(path, "not a file path"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    std::fs::write(&tmp, bytes).map_err(|e| DataError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        DataError::io(path, e)
    })
}

/// Parses one numeric token of a text row; NaN and infinities are rejected because no field of
/// any supported format may hold them and they would poison every downstream computation.
pub fn parse_f64(tok: &str, path: &Path, line: usize, field: &str) -> Result<f64> {
    let v: f64 = tok.parse().map_err(|_| {
        DataError::parse(
            path,
            line,
            format!("field `{field}`: `{tok}` is not a number"),
        )
    })?;
    if !v.is_finite() {
        return Err(DataError::parse(
            path,
            line,
            format!("field `{field}`: `{tok}` is not finite"),
        ));
    }
    Ok(v)
}
