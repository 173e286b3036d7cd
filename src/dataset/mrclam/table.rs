//! The format every MRCLAM file shares: rows of blank-separated numbers after `#` header
//! lines, read through [`crate::text`] so that each error names its line and column.

use std::path::Path;

use crate::dataset::DatasetError;
use crate::text::{self, Separator, TextError};

#[cfg(test)]
/// Parses a table of `columns` numbers per line, returning each row with its 1-based line
/// number. Lines starting with `#` (the four header lines of every MRCLAM file) and blank
/// lines are skipped; CRLF endings, trailing blanks and mixed tabs/spaces are accepted.
/// Every value must be a finite number; the error names the 1-based column.
pub fn parse_table(
    path: &Path,
    text: &str,
    columns: usize,
) -> Result<Vec<(usize, Vec<f64>)>, DatasetError> {
    let names: Vec<String> = (1..=columns).map(|c| c.to_string()).collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    parse_named(path, text, &names)
}

/// [`parse_table`] with a name for each column, for clearer messages.
pub(super) fn parse_named(
    path: &Path,
    text: &str,
    names: &[&str],
) -> Result<Vec<(usize, Vec<f64>)>, DatasetError> {
    text::lines(path, text, Separator::Blanks)
        .map(|line| {
            line.expect_fields("", names)?;
            let row = (0..names.len())
                .map(|k| line.number(k, names[k]))
                .collect::<Result<Vec<_>, _>>()?;
            Ok((line.number, row))
        })
        .collect()
}

/// [`parse_named`] for a table whose first column is a time that must not decrease.
pub(super) fn parse_timed(
    path: &Path,
    text: &str,
    names: &[&str],
) -> Result<Vec<(usize, Vec<f64>)>, DatasetError> {
    let rows = parse_named(path, text, names)?;
    for pair in rows.windows(2) {
        let ((_, before), (line, after)) = (&pair[0], &pair[1]);
        if after[0] < before[0] {
            return Err(malformed(
                path,
                *line,
                format!(
                    "column `{}`: {} is earlier than the previous row's {} (expected non-decreasing times)",
                    names[0], after[0], before[0]
                ),
            ));
        }
    }
    Ok(rows)
}

/// A problem on `line` of `path`.
pub(super) fn malformed(path: &Path, line: usize, message: impl Into<String>) -> DatasetError {
    TextError::malformed(path, line, message).into()
}

/// A parsed value that must be a non-negative integer fitting in `u32` (subjects, barcodes).
pub(super) fn integer(
    path: &Path,
    line: usize,
    column: &str,
    value: f64,
) -> Result<u32, DatasetError> {
    if value.fract() == 0.0 && (0.0..=f64::from(u32::MAX)).contains(&value) {
        // Exact: an integral value within the u32 range.
        Ok(value as u32)
    } else {
        Err(malformed(
            path,
            line,
            format!("column `{column}`: expected a non-negative integer, found {value}"),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::assert_line_error;

    fn p(name: &str) -> &Path {
        Path::new(name)
    }

    #[test]
    fn table_tolerates_headers_crlf_tabs_and_trailing_blanks() {
        let rows = parse_table(p("t"), "# h\r\n# h\r\n 1\t 2  3 \r\n\r\n4 \t\t5\t6\n", 3).unwrap();
        assert_eq!(
            rows,
            vec![(3, vec![1.0, 2.0, 3.0]), (5, vec![4.0, 5.0, 6.0])]
        );
    }

    #[test]
    fn table_rejects_malformed_lines() {
        let head = "# 1\n# 2\n# 3\n# 4\n";
        let case = |bad: &str, needle: &str| {
            assert_line_error(
                parse_table(p("t"), &format!("{head}1 2 3\n{bad}\n7 8 9\n"), 3),
                "t",
                6,
                needle,
            )
        };
        case("1 2", "expected 3 columns (1 2 3), found 2");
        case("1 2 3 4", "found 4");
        case("1 x 3", "column `2`: expected a number, found `x`");
        case("1 2 nan", "column `3`: expected a finite number, found NaN");
        case("inf 2 3", "column `1`: expected a finite number");
        case("1 -1e400 3", "column `2`");
        case("1 2 3.0.0", "column `3`");
    }
}
