//! Typed errors of the library. The CLI maps [`Error::is_input`] errors to exit code 2.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The experiment file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    /// TOML syntax error or unknown/mistyped key, with its position.
    #[error("{path}:{line}:{column}: {message}")]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    /// A value that parses but makes no sense.
    #[error("{path}: invalid value for `{key}`: {reason}")]
    Invalid {
        path: PathBuf,
        key: String,
        reason: String,
    },
    /// A command-line request that the experiment cannot satisfy.
    #[error("{0}")]
    Usage(String),
    /// An output file exists and `--force` was not given.
    #[error("{path} already exists; pass --force to overwrite it")]
    OutputExists { path: PathBuf },
    /// Writing outputs failed.
    #[error("cannot write {path}: {source}")]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The recording stream failed.
    #[error("recording {path}: {message}")]
    Record { path: PathBuf, message: String },
}

impl Error {
    /// True for errors caused by the user's input (exit code 2).
    pub fn is_input(&self) -> bool {
        matches!(
            self,
            Error::Read { .. }
                | Error::Parse { .. }
                | Error::Invalid { .. }
                | Error::Usage(_)
                | Error::OutputExists { .. }
        )
    }
}

pub type Result<T> = std::result::Result<T, Error>;
