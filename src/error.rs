//! The crate's one error type: every variant names the file and, where there is one, the
//! record (line, tag, frame) so that a user can find what is wrong without a debugger.

use std::path::{Path, PathBuf};

/// Result alias used throughout the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in arthrocut, with the file and record attached.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The operating system refused a read or write.
    #[error("{}: {source}", path.display())]
    Io {
        /// File or folder involved.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file's content violates the case contract (no finer record to point at).
    #[error("{}: {message}", path.display())]
    Invalid {
        /// File involved.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A text record is wrong; `line` is 1-based.
    #[error("{}:{line}: {message}", path.display())]
    AtLine {
        /// File involved.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
        /// What is wrong.
        message: String,
    },
    /// A non-text record (DICOM tag, MCAP message, image frame) is wrong.
    #[error("{}: {record}: {message}", path.display())]
    AtRecord {
        /// File involved.
        path: PathBuf,
        /// Which record, e.g. `tag (0020,0032)` or `frame 1234`.
        record: String,
        /// What is wrong.
        message: String,
    },
    /// A command-line option or configuration value is unusable.
    #[error("{0}")]
    Config(String),
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// `path` holds something the contract forbids.
    pub fn invalid(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Invalid {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    /// Line `line` (1-based) of `path` is wrong.
    pub fn at_line(path: impl AsRef<Path>, line: u64, message: impl Into<String>) -> Self {
        Error::AtLine {
            path: path.as_ref().to_path_buf(),
            line,
            message: message.into(),
        }
    }

    /// Record `record` of `path` is wrong.
    pub fn at_record(
        path: impl AsRef<Path>,
        record: impl Into<String>,
        message: impl Into<String>,
    ) -> Self {
        Error::AtRecord {
            path: path.as_ref().to_path_buf(),
            record: record.into(),
            message: message.into(),
        }
    }
}

/// Attach a path to `std::io::Result`s.
pub trait IoContext<T> {
    /// Convert an I/O error into [`Error::Io`] naming `path`.
    fn at(self, path: impl AsRef<Path>) -> Result<T>;
}

impl<T> IoContext<T> for std::io::Result<T> {
    fn at(self, path: impl AsRef<Path>) -> Result<T> {
        self.map_err(|e| Error::io(path, e))
    }
}
