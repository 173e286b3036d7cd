//! Real datasets as step sources.
//!
//! The data are never part of the repository: they are read at run time from the directory
//! named by the environment variable `SWSLAM_DATA_DIR` (see [`data_dir`]), which holds
//! `victoria_park/` ([`victoria`]) and `mrclam6/` ([`mrclam`]).
//!
//! The parsers are strict on purpose: a silently skipped or misread line in a real dataset
//! shows up much later as an estimator that "does not converge". They read through
//! [`crate::text`], so every malformed line is reported with the file, the 1-based line
//! number and what was expected, and no input makes them panic.

use crate::text::TextError;
use std::path::PathBuf;

pub mod mrclam;
pub mod source;
pub mod victoria;

/// Checks that `value`, in column `column` of `line` of `path`, is a magnitude the
/// estimator can hold: a position, length or speed (`unit`) within
/// [`crate::config::Config::MAX_COORDINATE`].
pub(crate) fn check_magnitude(
    path: &std::path::Path,
    line: usize,
    column: &str,
    value: f64,
    unit: &str,
) -> Result<(), TextError> {
    let max = crate::config::Config::MAX_COORDINATE;
    if value.abs() <= max {
        Ok(())
    } else {
        Err(TextError::malformed(
            path,
            line,
            format!("column `{column}`: {value:e} {unit} is beyond ±{max:e} {unit}, more than the estimator can hold"),
        ))
    }
}

/// Environment variable naming the folder that holds `victoria_park/` and `mrclam6/`.
pub const DATA_DIR_VAR: &str = "SWSLAM_DATA_DIR";

/// Where the data live when [`DATA_DIR_VAR`] is unset: next to the checkout, relative to
/// the current working directory (the repository root).
pub const DEFAULT_DATA_DIR: &str = "../shared/datasets";

/// Why a dataset could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file is missing, unreadable, or does not follow its format (with the line).
    #[error(transparent)]
    Text(#[from] TextError),
    /// The data directory itself does not exist.
    #[error("dataset directory {dir} not found; set SWSLAM_DATA_DIR to the folder holding victoria_park/ and mrclam6/")]
    MissingDir { dir: PathBuf },
    /// The batch solve that stands in for the ground truth failed.
    #[error("the reference solution of {path} failed: {source}")]
    Reference {
        path: PathBuf,
        source: crate::backend::batch::SolveError,
    },
}

/// The dataset directory: `SWSLAM_DATA_DIR` if it is set and non-empty; otherwise
/// `../shared/datasets` relative to the current directory if that is a directory (the
/// layout of a checkout next to `shared/`, run from the checkout); otherwise the same path
/// relative to the checkout the binary was built from ([`BUILT_DATA_DIR`]), so that a run
/// from any other directory finds the same data; otherwise the first (for the message).
/// The result is not checked; see [`require_data_dir`].
pub fn data_dir() -> PathBuf {
    match std::env::var_os(DATA_DIR_VAR) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => [
            PathBuf::from(DEFAULT_DATA_DIR),
            PathBuf::from(BUILT_DATA_DIR),
        ]
        .into_iter()
        .find(|d| d.is_dir())
        .unwrap_or_else(|| PathBuf::from(DEFAULT_DATA_DIR)),
    }
}

/// `../shared/datasets` next to the checkout this crate was built from.
pub const BUILT_DATA_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/datasets");

/// [`data_dir`], or [`DatasetError::MissingDir`] if it is not an existing directory, so
/// that callers can tell "no data here" apart from a broken file.
pub fn require_data_dir() -> Result<PathBuf, DatasetError> {
    let dir = data_dir();
    if dir.is_dir() {
        Ok(dir)
    } else {
        Err(DatasetError::MissingDir { dir })
    }
}

/// Asserts a malformed-line error on `line` of `file` mentioning `needle` (for the parsers'
/// tests).
#[cfg(test)]
pub(crate) fn assert_line_error<T: std::fmt::Debug>(
    result: Result<T, DatasetError>,
    file: &str,
    line: usize,
    needle: &str,
) {
    match result {
        Err(DatasetError::Text(err @ TextError::Malformed { line: l, .. })) => {
            let msg = err.to_string();
            assert_eq!(l, line, "{msg}");
            assert!(msg.starts_with(&format!("{file}:{line}: ")), "{msg}");
            assert!(msg.contains(needle), "expected `{needle}` in `{msg}`");
        }
        other => panic!("expected an error on {file}:{line}, got {other:?}"),
    }
}

/// Applies one to five random byte edits (replace, insert, delete) to `text`, drawing new
/// bytes mostly from `alphabet` (for the parsers' no-panic tests).
#[cfg(test)]
pub(crate) fn mutate(rng: &mut rand::rngs::StdRng, text: &str, alphabet: &[u8]) -> String {
    use rand::Rng;
    let mut bytes = text.as_bytes().to_vec();
    for _ in 0..rng.random_range(1..6) {
        if bytes.is_empty() {
            break;
        }
        let at = rng.random_range(0..bytes.len());
        let byte = if rng.random_range(0..4) == 0 {
            rng.random::<u8>()
        } else {
            alphabet[rng.random_range(0..alphabet.len())]
        };
        match rng.random_range(0..3) {
            0 => bytes[at] = byte,
            1 => bytes.insert(at, byte),
            _ => {
                bytes.remove(at);
            }
        }
    }
    String::from_utf8_lossy(&bytes).into_owned()
}
