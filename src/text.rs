//! Line-oriented text files, read the one way every parser of the project reads them: the
//! datasets (Victoria Park, MRCLAM), the interchange formats (g2o, TUM) and CSV worlds.
//!
//! A file is a sequence of *data lines*: blank lines and lines whose first non-blank
//! character is `#` are skipped, CRLF endings and trailing blanks are accepted, and fields
//! are separated by any mix of blanks and tabs (or by commas, for CSV). Every problem is a
//! [`TextError`] that names the file, the 1-based line and what was expected, or the file
//! alone when the problem is the file as a whole. No input makes these helpers panic.

use std::path::{Path, PathBuf};

/// Why a text file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TextError {
    /// The file could not be read (missing, unreadable).
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A line that does not follow the format; `line` is 1-based.
    #[error("{path}:{line}: {message}")]
    Malformed {
        path: PathBuf,
        line: usize,
        message: String,
    },
    /// The file as a whole is wrong (its structure, or it holds no data), with no single
    /// line to blame.
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
}

impl TextError {
    /// A whole-file problem of `path`.
    pub fn invalid(path: &Path, message: impl Into<String>) -> Self {
        TextError::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// A problem on `line` of `path`.
    pub fn malformed(path: &Path, line: usize, message: impl Into<String>) -> Self {
        TextError::Malformed {
            path: path.to_path_buf(),
            line,
            message: message.into(),
        }
    }
}

/// Reads a whole text file. Invalid UTF-8 is reported as a malformed line (with its number)
/// rather than as an I/O error, because it is a defect of the content.
pub fn read(path: &Path) -> Result<String, TextError> {
    let bytes = std::fs::read(path).map_err(|source| TextError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    String::from_utf8(bytes).map_err(|err| {
        let valid = &err.as_bytes()[..err.utf8_error().valid_up_to()];
        let line = 1 + valid.iter().filter(|&&b| b == b'\n').count();
        TextError::malformed(path, line, "invalid UTF-8 (expected a text file)")
    })
}

/// How the fields of a line are separated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Separator {
    /// Any run of blanks and tabs.
    Blanks,
    /// Commas, each field trimmed of blanks.
    Comma,
}

/// The data lines of `text` (from the file `path`, named in errors).
pub fn lines<'a>(
    path: &'a Path,
    text: &'a str,
    separator: Separator,
) -> impl Iterator<Item = Line<'a>> {
    text.lines().enumerate().filter_map(move |(index, raw)| {
        let trimmed = raw.trim();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            return None;
        }
        let fields = match separator {
            Separator::Blanks => trimmed.split_whitespace().collect(),
            Separator::Comma => trimmed.split(',').map(str::trim).collect(),
        };
        Some(Line {
            path,
            number: index + 1,
            fields,
        })
    })
}

/// Longest token quoted verbatim in an error message.
const MAX_QUOTED_CHARS: usize = 40;

/// Quotes a token for an error message, shortening very long ones.
pub(crate) fn quote(token: &str) -> String {
    if token.chars().count() <= MAX_QUOTED_CHARS {
        format!("`{token}`")
    } else {
        let head: String = token.chars().take(MAX_QUOTED_CHARS).collect();
        format!("`{head}…`")
    }
}

/// One data line: where it is and its fields.
#[derive(Debug, Clone, PartialEq)]
pub struct Line<'a> {
    pub path: &'a Path,
    /// 1-based line number.
    pub number: usize,
    pub fields: Vec<&'a str>,
}

impl<'a> Line<'a> {
    /// An error on this line.
    pub fn error(&self, message: impl Into<String>) -> TextError {
        TextError::malformed(self.path, self.number, message)
    }

    /// The line without its first field (a record's tag), which is returned too.
    pub fn split_tag(mut self) -> Option<(&'a str, Line<'a>)> {
        if self.fields.is_empty() {
            return None;
        }
        let tag = self.fields.remove(0);
        Some((tag, self))
    }

    /// Requires exactly `names.len()` fields; `what` names the record in the message
    /// (empty for a plain table row).
    pub fn expect_fields(&self, what: &str, names: &[&str]) -> Result<(), TextError> {
        if self.fields.len() == names.len() {
            return Ok(());
        }
        let what = if what.is_empty() {
            String::new()
        } else {
            format!("{what}: ")
        };
        Err(self.error(format!(
            "{what}expected {} columns ({}), found {}",
            names.len(),
            names.join(" "),
            self.fields.len()
        )))
    }

    /// Field `index` (0-based), named `name` in messages, as a finite `f64`. Rust's parser
    /// accepts `nan`, `inf` and overflowing literals such as `1e400` (which become
    /// infinite), so these are rejected explicitly.
    pub fn number(&self, index: usize, name: &str) -> Result<f64, TextError> {
        let token = self.field(index, name)?;
        let value: f64 = token.parse().map_err(|_| {
            self.error(format!(
                "column `{name}`: expected a number, found {}",
                quote(token)
            ))
        })?;
        if value.is_nan() {
            Err(self.error(format!(
                "column `{name}`: expected a finite number, found NaN ({})",
                quote(token)
            )))
        } else if value.is_infinite() {
            Err(self.error(format!(
                "column `{name}`: expected a finite number, found {} (infinite or out of the f64 range)",
                quote(token)
            )))
        } else {
            Ok(value)
        }
    }

    /// Fields `start..start + N` as finite numbers named by `names[start..]`.
    pub fn numbers<const N: usize>(
        &self,
        start: usize,
        names: &[&str],
    ) -> Result<[f64; N], TextError> {
        let mut out = [0.0; N];
        for (k, slot) in out.iter_mut().enumerate() {
            let name = names.get(start + k).copied().unwrap_or("?");
            *slot = self.number(start + k, name)?;
        }
        Ok(out)
    }

    /// Field `index` as a non-negative integer id.
    pub fn id(&self, index: usize, name: &str) -> Result<usize, TextError> {
        let token = self.field(index, name)?;
        token.parse::<usize>().map_err(|err| {
            let what = if token.starts_with('-') {
                "negative".to_string()
            } else if token.bytes().all(|b| b.is_ascii_digit()) {
                format!("{err}")
            } else {
                "not an integer".to_string()
            };
            self.error(format!(
                "column `{name}`: expected a non-negative integer id, found {} ({what})",
                quote(token)
            ))
        })
    }

    fn field(&self, index: usize, name: &str) -> Result<&'a str, TextError> {
        self.fields
            .get(index)
            .copied()
            .ok_or_else(|| self.error(format!("column `{name}` is missing")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("f.txt")
    }

    fn one(text: &str) -> Line<'_> {
        lines(p(), text, Separator::Blanks).next().unwrap()
    }

    #[test]
    fn data_lines_skip_comments_blank_and_crlf() {
        let text = "# header\r\n\r\n  1 \t 2 \r\n\t# indented comment\n3\t4";
        let got: Vec<_> = lines(p(), text, Separator::Blanks)
            .map(|l| (l.number, l.fields))
            .collect();
        assert_eq!(got, vec![(3, vec!["1", "2"]), (5, vec!["3", "4"])]);
        let csv: Vec<_> = lines(p(), "id, x ,y\n", Separator::Comma)
            .map(|l| l.fields)
            .collect();
        assert_eq!(csv, vec![vec!["id", "x", "y"]]);
    }

    #[test]
    fn numbers_must_be_finite() {
        assert_eq!(one("-1.5e-3").number(0, "x").unwrap(), -1.5e-3);
        for bad in ["nan", "NaN", "inf", "-infinity", "1e400", "1,5", "0x10"] {
            let err = one(&format!("# c\n{bad}")).number(0, "x").unwrap_err();
            assert!(
                err.to_string()
                    .starts_with("f.txt:2: column `x`: expected a"),
                "{bad}: {err}"
            );
        }
        let err = one("1").number(3, "y").unwrap_err().to_string();
        assert!(err.contains("column `y` is missing"), "{err}");
    }

    #[test]
    fn ids_are_non_negative_integers() {
        assert_eq!(one("42").id(0, "i").unwrap(), 42);
        assert_eq!(one("+7").id(0, "i").unwrap(), 7);
        for (bad, why) in [
            ("-1", "negative"),
            ("1.0", "not an integer"),
            ("99999999999999999999999", "too large"),
            ("x", "not an integer"),
        ] {
            let err = one(bad).id(0, "i").unwrap_err().to_string();
            assert!(err.starts_with("f.txt:1: column `i`"), "{err}");
            assert!(err.contains(why), "{bad}: {err}");
        }
    }

    #[test]
    fn field_counts_and_long_tokens_are_reported() {
        let err = one("1 2")
            .expect_fields("EDGE", &["a", "b", "c"])
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "f.txt:1: EDGE: expected 3 columns (a b c), found 2"
        );
        let long = "9".repeat(30) + &"x".repeat(30);
        let err = one(&long).number(0, "x").unwrap_err().to_string();
        assert!(err.contains('…') && err.len() < 150, "{err}");
    }

    #[test]
    fn invalid_utf8_names_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.txt");
        std::fs::write(&path, b"ok\nok\n\xff\xfe\n").unwrap();
        match read(&path) {
            Err(TextError::Malformed { line, .. }) => assert_eq!(line, 3),
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn missing_file_is_an_io_error() {
        let err = read(Path::new("/nonexistent/swslam/file.txt")).unwrap_err();
        assert!(matches!(err, TextError::Io { .. }), "{err}");
        assert!(err
            .to_string()
            .starts_with("cannot read /nonexistent/swslam/file.txt"));
    }
}
