//! One error type for every reader and writer of the crate. Each variant names the file, and
//! parse errors also name the 1-based line, so a user can open the offending row directly.

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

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

/// A parameter or config value outside its allowed range. `field` is the dotted path of the
/// config key (`ida.random.resize_lim`, `head.tasks`), `allowed` says what would be accepted.
/// The one field error of every config section: the augmentations' (`ParamError`) and the
/// model's (`cobev_model::vocabulary::ConfigError`, the same type).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid `{field}` = {value}: expected {allowed}")]
pub struct ParamError {
    pub field: String,
    pub value: String,
    pub allowed: String,
}

impl ParamError {
    pub fn new(
        field: impl Into<String>,
        value: impl std::fmt::Display,
        allowed: impl Into<String>,
    ) -> Self {
        ParamError {
            field: field.into(),
            value: value.to_string(),
            allowed: allowed.into(),
        }
    }

    /// Prepends a config section to the field path (`resize_lim` → `ida.resize_lim`).
    pub fn within(mut self, section: &str) -> Self {
        self.field = format!("{section}.{}", self.field);
        self
    }

    /// The same error as a [`DataError`] about the config file it came from.
    pub fn in_file(self, path: impl AsRef<Path>) -> DataError {
        DataError::invalid(path, self.to_string())
    }
}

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

/// Default cap of [`read_text`]: label, calibration, JSON, YAML and config files (64 MiB; the
/// largest real one, a DAIR split JSON, is about 100 KB).
pub const DEFAULT_MAX_TEXT_BYTES: u64 = 64 << 20;
/// Default cap of [`read_bytes`]: images, point clouds and other binary files read whole
/// (256 MiB; a 1920×1080 PNG is a few MB, a DAIR-V2X-I PCD about 2 MB).
pub const DEFAULT_MAX_BINARY_BYTES: u64 = 256 << 20;

static MAX_TEXT_BYTES: AtomicU64 = AtomicU64::new(DEFAULT_MAX_TEXT_BYTES);
static MAX_BINARY_BYTES: AtomicU64 = AtomicU64::new(DEFAULT_MAX_BINARY_BYTES);

/// The size caps of files read whole, process-wide. A file over its cap is an error naming it,
/// its size and the cap, never an out-of-memory abort (`/dev/zero` included).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLimits {
    /// Cap of text files ([`read_text`]), bytes.
    pub max_text_bytes: u64,
    /// Cap of binary files ([`read_bytes`]: images, point clouds), bytes.
    pub max_binary_bytes: u64,
}

impl Default for ReadLimits {
    fn default() -> Self {
        ReadLimits {
            max_text_bytes: DEFAULT_MAX_TEXT_BYTES,
            max_binary_bytes: DEFAULT_MAX_BINARY_BYTES,
        }
    }
}

impl ReadLimits {
    /// The caps in force.
    pub fn current() -> ReadLimits {
        ReadLimits {
            max_text_bytes: MAX_TEXT_BYTES.load(Ordering::Relaxed),
            max_binary_bytes: MAX_BINARY_BYTES.load(Ordering::Relaxed),
        }
    }

    /// Makes these caps the process-wide ones (e.g. a tool reading unusually large files).
    pub fn install(self) {
        MAX_TEXT_BYTES.store(self.max_text_bytes, Ordering::Relaxed);
        MAX_BINARY_BYTES.store(self.max_binary_bytes, Ordering::Relaxed);
    }
}

/// Checks, before anything opens it, that `path` is a regular file (symlinks followed; a loop
/// is an error). Every input is read through this: opening a FIFO blocks until some writer
/// comes, and a device such as `/dev/zero` never ends, so a folder, FIFO, socket or device in
/// place of an input file is refused with an error that names it.
pub fn check_regular_file(path: impl AsRef<Path>) -> Result<std::fs::Metadata> {
    let path = path.as_ref();
    let meta = std::fs::metadata(path).map_err(|e| DataError::io(path, e))?;
    if meta.is_file() {
        return Ok(meta);
    }
    let kind = if meta.is_dir() {
        "a folder"
    } else {
        special_file_kind(&meta.file_type())
    };
    Err(DataError::invalid(
        path,
        format!("is {kind}, expected a regular file"),
    ))
}

#[cfg(unix)]
fn special_file_kind(t: &std::fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if t.is_fifo() {
        "a FIFO (named pipe)"
    } else if t.is_socket() {
        "a socket"
    } else if t.is_char_device() {
        "a character device"
    } else if t.is_block_device() {
        "a block device"
    } else {
        "not a regular file"
    }
}

#[cfg(not(unix))]
fn special_file_kind(_: &std::fs::FileType) -> &'static str {
    "not a regular file"
}

/// Reads at most `cap` bytes of a regular file ([`check_regular_file`]); a larger file (by its
/// metadata, or by what it delivers if it grows meanwhile) is an error naming the file, the size
/// and the cap.
pub fn read_capped(path: impl AsRef<Path>, cap: u64) -> Result<Vec<u8>> {
    let path = path.as_ref();
    check_regular_file(path)?;
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let meta = file.metadata().map_err(|e| DataError::io(path, e))?;
    let too_big = |size: String| {
        DataError::invalid(
            path,
            format!("file is {size} bytes, over the {cap}-byte cap on files read whole"),
        )
    };
    if meta.is_file() && meta.len() > cap {
        return Err(too_big(meta.len().to_string()));
    }
    let mut bytes = Vec::new();
    if meta.is_file() {
        // The file may still grow between the check and the read: `take` bounds it anyway.
        bytes.try_reserve_exact(meta.len() as usize).map_err(|e| {
            DataError::invalid(path, format!("cannot allocate {} bytes: {e}", meta.len()))
        })?;
    }
    file.take(cap.saturating_add(1))
        .read_to_end(&mut bytes)
        .map_err(|e| DataError::io(path, e))?;
    if bytes.len() as u64 > cap {
        return Err(too_big(format!("more than {cap}")));
    }
    Ok(bytes)
}

/// Reads a whole binary file (image, point cloud) under the binary cap ([`ReadLimits`]).
pub fn read_bytes(path: impl AsRef<Path>) -> Result<Vec<u8>> {
    read_capped(path, ReadLimits::current().max_binary_bytes)
}

/// Reads a whole UTF-8 text file under the text cap ([`ReadLimits`]), mapping every failure to
/// an error that names the file.
pub fn read_text(path: impl AsRef<Path>) -> Result<String> {
    let path = path.as_ref();
    let bytes = read_capped(path, ReadLimits::current().max_text_bytes)?;
    String::from_utf8(bytes).map_err(|e| {
        DataError::invalid(
            path,
            format!(
                "not UTF-8 text (invalid byte at offset {})",
                e.utf8_error().valid_up_to()
            ),
        )
    })
}

/// Parses a JSON config file's text as `T`. The text must be one JSON object: serde reads a
/// struct from an array too, so `[]` would otherwise pass as a config of all defaults. Syntax
/// and type errors name the file and the line.
pub fn parse_json_object<T: serde::de::DeserializeOwned>(text: &str, path: &Path) -> Result<T> {
    let syntax = |e: serde_json::Error| DataError::parse(path, e.line(), e.to_string());
    let value: serde_json::Value = serde_json::from_str(text).map_err(syntax)?;
    if !value.is_object() {
        let found = match value {
            serde_json::Value::Null => "null",
            serde_json::Value::Bool(_) => "a boolean",
            serde_json::Value::Number(_) => "a number",
            serde_json::Value::String(_) => "a string",
            serde_json::Value::Array(_) => "an array",
            serde_json::Value::Object(_) => unreachable!(),
        };
        return Err(DataError::invalid(
            path,
            format!("expected a JSON object {{…}}, found {found}"),
        ));
    }
    serde_json::from_str(text).map_err(syntax)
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
