//! Real datasets as step sources.
//!
//! The data are never part of the repository: they are read at run time from the directory
//! named by the environment variable `SWSLAM_DATA_DIR` (see [`data_dir`]), which holds
//! `victoria_park/` ([`victoria`]) and `mrclam6/` ([`mrclam`]).
//!
//! The parsers are strict on purpose: a silently skipped or misread line in a real dataset
//! shows up much later as an estimator that "does not converge". Every malformed line is
//! therefore reported as [`DatasetError::Malformed`] with the file, the 1-based line number
//! and what was expected, and no input makes them panic.

use std::path::{Path, PathBuf};

pub mod mrclam;
pub mod source;
pub mod victoria;

/// Environment variable naming the folder that holds `victoria_park/` and `mrclam6/`.
pub const DATA_DIR_VAR: &str = "SWSLAM_DATA_DIR";

/// Where the data live when [`DATA_DIR_VAR`] is unset: next to the checkout, relative to
/// the current working directory (the repository root).
pub const DEFAULT_DATA_DIR: &str = "../shared/datasets";

/// Why a dataset could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A line that does not follow the format; `line` is 1-based.
    #[error("{path}:{line}: {message}")]
    Malformed {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// The file could not be read (missing, unreadable, or a request for a file that the
    /// dataset does not have).
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The data directory itself does not exist.
    #[error("dataset directory {dir} not found; set SWSLAM_DATA_DIR to the folder holding victoria_park/ and mrclam6/")]
    MissingDir { dir: PathBuf },
}

/// The dataset directory: `SWSLAM_DATA_DIR` if it is set and non-empty, otherwise
/// `../shared/datasets` (relative paths are resolved against the current directory when
/// the files are opened). The directory is not checked; see [`require_data_dir`].
pub fn data_dir() -> PathBuf {
    match std::env::var_os(DATA_DIR_VAR) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => PathBuf::from(DEFAULT_DATA_DIR),
    }
}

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

/// Reads a whole text file. Invalid UTF-8 is reported as a malformed line (with its
/// number) rather than as an I/O error, because it is a defect of the content.
fn read_text(path: &Path) -> Result<String, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    String::from_utf8(bytes).map_err(|err| {
        let valid = &err.as_bytes()[..err.utf8_error().valid_up_to()];
        let line = 1 + valid.iter().filter(|&&b| b == b'\n').count();
        malformed(path, line, "invalid UTF-8 (expected a text file)")
    })
}

/// Shorthand for [`DatasetError::Malformed`].
fn malformed(path: &Path, line: usize, message: impl Into<String>) -> DatasetError {
    DatasetError::Malformed {
        path: path.to_path_buf(),
        line,
        message: message.into(),
    }
}

/// The lines that carry data: 1-based number and whitespace-separated fields. Blank lines
/// and lines whose first non-blank character is `#` are skipped; CRLF endings, trailing
/// blanks and any mix of tabs and spaces are accepted.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().filter_map(|(index, line)| {
        let line = line.trim();
        (!line.is_empty() && !line.starts_with('#'))
            .then(|| (index + 1, line.split_whitespace().collect()))
    })
}

/// Parses a finite `f64`; `column` names the field in the error. Rust's parser accepts
/// `nan`, `inf` and overflowing literals such as `1e400` (which become infinite), so these
/// are rejected explicitly.
fn parse_f64(path: &Path, line: usize, column: &str, token: &str) -> Result<f64, DatasetError> {
    let value: f64 = token.parse().map_err(|_| {
        malformed(
            path,
            line,
            format!("column `{column}`: expected a number, found `{token}`"),
        )
    })?;
    if value.is_nan() {
        Err(malformed(
            path,
            line,
            format!("column `{column}`: expected a finite number, found NaN (`{token}`)"),
        ))
    } else if value.is_infinite() {
        Err(malformed(
            path,
            line,
            format!(
                "column `{column}`: expected a finite number, found `{token}` (infinite or out of the f64 range)"
            ),
        ))
    } else {
        Ok(value)
    }
}

/// Parses a non-negative integer id; `column` names the field in the error.
fn parse_id(path: &Path, line: usize, column: &str, token: &str) -> Result<usize, DatasetError> {
    token.parse::<usize>().map_err(|err| {
        let what = if token.starts_with('-') {
            "ids cannot be negative".to_string()
        } else if token.bytes().all(|b| b.is_ascii_digit()) {
            format!("{err}")
        } else {
            "not an integer".to_string()
        };
        malformed(
            path,
            line,
            format!(
                "column `{column}`: expected a non-negative integer id, found `{token}` ({what})"
            ),
        )
    })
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
        Err(err @ DatasetError::Malformed { line: l, .. }) => {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("f.txt")
    }

    #[test]
    fn data_lines_skip_comments_blank_and_crlf() {
        let text = "# header\r\n\r\n  1 \t 2 \r\n\t# indented comment\n3\t4";
        let lines: Vec<_> = data_lines(text).collect();
        assert_eq!(lines, vec![(3, vec!["1", "2"]), (5, vec!["3", "4"])]);
    }

    #[test]
    fn numbers_must_be_finite() {
        assert_eq!(parse_f64(p(), 1, "x", "-1.5e-3").unwrap(), -1.5e-3);
        for bad in ["nan", "NaN", "inf", "-infinity", "1e400", "1,5", "", "0x10"] {
            let err = parse_f64(p(), 7, "x", bad).unwrap_err().to_string();
            assert!(err.starts_with("f.txt:7: column `x`"), "{bad}: {err}");
        }
    }

    #[test]
    fn ids_are_non_negative_integers() {
        assert_eq!(parse_id(p(), 1, "i", "42").unwrap(), 42);
        for (bad, why) in [
            ("-1", "negative"),
            ("1.0", "not an integer"),
            ("99999999999999999999999", "too large"),
            ("x", "not an integer"),
        ] {
            let err = parse_id(p(), 3, "i", bad).unwrap_err().to_string();
            assert!(err.starts_with("f.txt:3: column `i`"), "{err}");
            assert!(err.contains(why), "{bad}: {err}");
        }
    }

    #[test]
    fn invalid_utf8_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.txt");
        std::fs::write(&path, b"ok\nok\n\xff\xfe\n").unwrap();
        match read_text(&path) {
            Err(DatasetError::Malformed { line, .. }) => assert_eq!(line, 3),
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn missing_file_is_an_io_error() {
        let err = read_text(Path::new("/nonexistent/swslam/file.txt")).unwrap_err();
        assert!(matches!(err, DatasetError::Io { .. }), "{err}");
        assert!(err
            .to_string()
            .starts_with("cannot read /nonexistent/swslam/file.txt"));
    }
}
