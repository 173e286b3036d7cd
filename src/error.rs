//! Typed errors of the library. The command line prints one and exits with code 2 for
//! [`Error::is_input`] errors (the user's input is wrong) and 1 otherwise (the run failed).

use crate::backend::batch::SolveError;
use crate::dataset::DatasetError;
use crate::graph::GraphError;
use crate::text::TextError;
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An input file could not be read.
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
    /// A line of a data file (dataset, g2o, TUM, CSV world) that does not follow its
    /// format, or a file whose structure is wrong.
    #[error(transparent)]
    Text(TextError),
    /// A value that parses but makes no sense.
    #[error("{path}: invalid value for `{key}`: {reason}")]
    Invalid {
        path: PathBuf,
        key: String,
        reason: String,
    },
    /// The dataset directory is missing.
    #[error("{0}")]
    MissingData(String),
    /// A graph that is not a well-posed problem.
    #[error("{path}: {source}")]
    Graph { path: PathBuf, source: GraphError },
    /// The solver gave up on a problem.
    #[error("{what}: the solve failed: {reason}")]
    Solve { what: String, reason: String },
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
    /// The worker threads could not be started.
    #[error("cannot start the worker threads: {0}")]
    Threads(String),
    /// Another process is writing the output directory (it holds its lock).
    #[error("{dir} is being written by {holder}; wait for it to finish or choose another --out")]
    Busy { dir: PathBuf, holder: String },
    /// An experiment whose noise cannot be fitted (no ground truth, too few residuals).
    #[error(transparent)]
    Calibrate(#[from] crate::calibrate::CalibrateError),
    /// A run whose state or metrics left the finite numbers: the experiment's magnitudes
    /// overflow `f64` (its validated values combine into more than it can hold).
    #[error("{variant}, step {step}: {what} is not finite ({value}); the experiment's magnitudes overflow f64 (check its noise, motion and dataset values)")]
    NonFinite {
        variant: String,
        step: usize,
        what: String,
        value: f64,
    },
}

impl Error {
    /// True for errors caused by the user's input (exit code 2).
    pub fn is_input(&self) -> bool {
        matches!(
            self,
            Error::Read { .. }
                | Error::Parse { .. }
                | Error::Text(_)
                | Error::Invalid { .. }
                | Error::MissingData(_)
                | Error::Graph { .. }
                | Error::Usage(_)
                | Error::OutputExists { .. }
                | Error::Busy { .. }
                | Error::NonFinite { .. }
                | Error::Calibrate(_)
        )
    }

    /// A solve of `what` (a file, a dataset) that failed: an invalid graph is the input's
    /// fault, a solver that gives up is not.
    pub fn solve(what: &std::path::Path, e: SolveError) -> Self {
        match e {
            SolveError::Invalid(source) => Error::Graph {
                path: what.to_path_buf(),
                source,
            },
            SolveError::Failed(reason) => Error::Solve {
                what: what.display().to_string(),
                reason,
            },
        }
    }
}

impl From<TextError> for Error {
    fn from(e: TextError) -> Self {
        match e {
            TextError::Io { path, source } => Error::Read { path, source },
            other => Error::Text(other),
        }
    }
}

impl From<DatasetError> for Error {
    fn from(e: DatasetError) -> Self {
        match e {
            DatasetError::Text(t) => t.into(),
            e @ DatasetError::MissingDir { .. } => Error::MissingData(e.to_string()),
            DatasetError::Reference { path, source } => Error::solve(&path, source),
        }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
