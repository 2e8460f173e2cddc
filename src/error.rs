//! The library's error type. Every error names the file it concerns and, where there is one,
//! the field (pickle key, npz array, JSON member) that was wrong.

use std::path::{Path, PathBuf};

/// Errors from the readers, writers, metrics and generators of this crate.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// An operating-system error on a file or folder.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A field of a file is missing or holds something we cannot use.
    #[error("{}: field `{field}`: {msg}", path.display())]
    Field {
        path: PathBuf,
        field: String,
        msg: String,
    },
    /// A file is malformed as a whole (truncated, corrupt, not the format it claims).
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    /// A request that cannot be honoured (bad option values, inconsistent inputs).
    #[error("{0}")]
    Invalid(String),
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// A bad field `field` of `path`.
    pub fn field(path: impl AsRef<Path>, field: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Field {
            path: path.as_ref().to_path_buf(),
            field: field.into(),
            msg: msg.into(),
        }
    }

    /// A malformed file `path`.
    pub fn format(path: impl AsRef<Path>, msg: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            msg: msg.into(),
        }
    }
}

impl From<pointst3r_quantize::Error> for Error {
    fn from(e: pointst3r_quantize::Error) -> Self {
        use pointst3r_quantize::Error as Q;
        match e {
            Q::Io { path, source } => Error::Io { path, source },
            Q::Field { path, field, msg } => Error::Field { path, field, msg },
            Q::Format { path, msg } => Error::Format { path, msg },
            Q::Invalid(m) => Error::Invalid(m),
        }
    }
}
