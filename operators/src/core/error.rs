//! The one error type of wksp stages.
//!
//! Expected failures name what was wrong and where: the file, the column and, where it
//! applies, the episode and frame ([`Location`]). [`Error::Internal`] is reserved for broken
//! invariants, that is for bugs in wksp itself.

use std::fmt;
use std::path::PathBuf;

/// Where in a dataset a problem was found. Every part is optional; [`fmt::Display`] prints the
/// parts that are known, as `file: column 'c', episode 3, frame 17`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Location {
    /// File the data came from.
    pub file: Option<PathBuf>,
    /// Column (feature) name.
    pub column: Option<String>,
    /// Episode index.
    pub episode: Option<i64>,
    /// Frame index within the episode.
    pub frame: Option<i64>,
}

impl Location {
    /// A location in a file.
    pub fn file(path: impl Into<PathBuf>) -> Self {
        Self { file: Some(path.into()), ..Self::default() }
    }
    /// The same location, narrowed to a column.
    pub fn column(mut self, column: impl Into<String>) -> Self {
        self.column = Some(column.into());
        self
    }
    /// The same location, narrowed to an episode.
    pub fn episode(mut self, episode: i64) -> Self {
        self.episode = Some(episode);
        self
    }
    /// The same location, narrowed to a frame.
    pub fn frame(mut self, frame: i64) -> Self {
        self.frame = Some(frame);
        self
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        if let Some(c) = &self.column {
            parts.push(format!("column '{c}'"));
        }
        if let Some(e) = self.episode {
            parts.push(format!("episode {e}"));
        }
        if let Some(fr) = self.frame {
            parts.push(format!("frame {fr}"));
        }
        match (&self.file, parts.is_empty()) {
            (Some(p), true) => write!(f, "{}", p.display()),
            (Some(p), false) => write!(f, "{}: {}", p.display(), parts.join(", ")),
            (None, _) => write!(f, "{}", parts.join(", ")),
        }
    }
}

/// `"LOCATION: "`, or nothing for an empty location (an error about bytes with no file yet).
fn located(location: &Location) -> String {
    let text = location.to_string();
    if text.is_empty() { text } else { format!("{text}: ") }
}

/// Errors of wksp stages, by category.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The data does not have the columns or types a stage or the dataset metadata requires.
    #[error("schema error: {}{message}", located(.location))]
    Schema {
        /// Where.
        location: Location,
        /// What.
        message: String,
    },
    /// A value in the data is invalid (NaN, out of range, out of order).
    #[error("invalid data: {}{message}", located(.location))]
    Data {
        /// Where.
        location: Location,
        /// What.
        message: String,
    },
    /// A configuration value is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// Reading or writing a file failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A Parquet file could not be read or written.
    #[error("{}: {source}", path.display())]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: parquet::errors::ParquetError,
    },
    /// A JSON metadata file could not be parsed.
    #[error("{}: {source}", path.display())]
    Json {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: serde_json::Error,
    },
    /// A model or checkpoint file could not be read or written (missing, damaged, a full disk).
    #[error("{}: {message}", path.display())]
    Model {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A remote service (a VLM server) failed or refused; the endpoint, never its credentials.
    #[error("{endpoint}: {message}")]
    Remote {
        /// The endpoint URL.
        endpoint: String,
        /// What failed.
        message: String,
    },
    /// A directory another process is writing (it holds the directory's lock,
    /// [`crate::core::lock`]): wait for it to finish, or write elsewhere.
    #[error("{}: the {what} is in use by pid {pid} (lock {}); wait for it to finish or choose another directory", dir.display(), lock.display())]
    Busy {
        /// The directory.
        dir: PathBuf,
        /// What it is (`output`, `training run`).
        what: String,
        /// The holder's pid, as its lock file gives it (`?` where unreadable).
        pid: String,
        /// The lock file.
        lock: PathBuf,
    },
    /// An Arrow kernel failed.
    #[error("arrow: {0}")]
    Arrow(#[from] arrow::error::ArrowError),
    /// The dataflow runtime failed.
    #[error("dataflow: {0}")]
    Dataflow(String),
    /// A broken invariant: a bug in wksp, never a problem with the input.
    #[error("internal error (a bug in wksp): {0}")]
    Internal(String),
}

/// `Result` with [`Error`] as the default error.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// A batch helper's schema error placed at `column` of the episode at `at`, its message
    /// prefixed by `what` needed the column; other errors as they are.
    pub fn in_column(self, at: &Location, column: &str, what: &str) -> Self {
        match self {
            Error::Schema { message, .. } => Error::schema(at.clone().column(column), format!("{what}: {message}")),
            other => other,
        }
    }
    /// A schema error at `location`.
    pub fn schema(location: Location, message: impl Into<String>) -> Self {
        Self::Schema { location, message: message.into() }
    }
    /// A data error at `location`.
    pub fn data(location: Location, message: impl Into<String>) -> Self {
        Self::Data { location, message: message.into() }
    }
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }
    /// A model or checkpoint file error on `path`.
    pub fn model(path: impl Into<PathBuf>, message: impl ToString) -> Self {
        Self::Model { path: path.into(), message: message.to_string() }
    }
    /// A Parquet error on `path`.
    pub fn parquet(path: impl Into<PathBuf>, source: parquet::errors::ParquetError) -> Self {
        Self::Parquet { path: path.into(), source }
    }
}

/// Builds an [`Error::Config`] from a format string and returns it.
#[macro_export]
macro_rules! config_err {
    ($($arg:tt)*) => { return Err($crate::Error::Config(format!($($arg)*))) };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_location_prefixes_the_message_only_when_it_names_something() {
        assert_eq!(Error::data(Location::default(), "bad PNG").to_string(), "invalid data: bad PNG");
        assert_eq!(Error::data(Location::default().episode(3).frame(7), "bad PNG").to_string(), "invalid data: episode 3, frame 7: bad PNG");
    }
}
