//! The tables of the whole dataset: who wears which barcode (`Barcodes.dat`) and where the
//! landmarks are (`Landmark_Groundtruth.dat`).

use std::collections::{HashMap, HashSet};
use std::path::Path;

use super::table::{integer, malformed, parse_named};
use super::{Barcode, LandmarkTruth, Mrclam, ROBOTS};
use crate::dataset::{check_magnitude, DatasetError};
use crate::text::{read as read_text, TextError};

pub(super) const BARCODES: &str = "Barcodes.dat";
const LANDMARKS: &str = "Landmark_Groundtruth.dat";

impl Mrclam {
    /// Reads `Barcodes.dat` and `Landmark_Groundtruth.dat` from `dir`.
    pub fn load(dir: &Path) -> Result<Self, DatasetError> {
        let barcodes = dir.join(BARCODES);
        let landmarks = dir.join(LANDMARKS);
        Self::parse(
            (&barcodes, &read_text(&barcodes)?),
            (&landmarks, &read_text(&landmarks)?),
        )
    }

    /// Parses the two shared tables from `(path, text)` pairs. Checks: integer subjects and
    /// barcodes, each subject and each barcode listed once, landmarks are not robots and
    /// have a barcode, standard deviations are non-negative.
    pub(super) fn parse(
        barcodes: (&Path, &str),
        landmarks: (&Path, &str),
    ) -> Result<Self, DatasetError> {
        let (barcodes, by_subject) = parse_barcodes(barcodes.0, barcodes.1)?;
        let landmarks = parse_landmarks(landmarks.0, landmarks.1, &by_subject)?;
        Ok(Self {
            barcodes,
            landmarks,
        })
    }
}

/// `Barcodes.dat`: its rows, and each subject's barcode.
fn parse_barcodes(
    path: &Path,
    text: &str,
) -> Result<(Vec<Barcode>, HashMap<u32, u32>), DatasetError> {
    let mut by_subject = HashMap::new();
    let mut by_barcode = HashMap::new();
    let mut table = Vec::new();
    for (line, row) in parse_named(path, text, &["subject", "barcode"])? {
        let subject = integer(path, line, "subject", row[0])?;
        let barcode = integer(path, line, "barcode", row[1])?;
        if let Some(other) = by_subject.insert(subject, barcode) {
            return Err(malformed(
                path,
                line,
                format!("subject {subject} is listed again (it already has barcode {other})"),
            ));
        }
        if let Some(other) = by_barcode.insert(barcode, subject) {
            return Err(malformed(
                path,
                line,
                format!(
                    "barcode {barcode} is listed again (it already belongs to subject {other})"
                ),
            ));
        }
        table.push(Barcode { subject, barcode });
    }
    if table.is_empty() {
        return Err(TextError::invalid(
            path,
            "holds no barcodes (expected `subject barcode` rows)",
        )
        .into());
    }
    Ok((table, by_subject))
}

/// `Landmark_Groundtruth.dat`: landmarks that are not robots, each once, each with a
/// barcode in `by_subject`, at positions the estimator can hold.
fn parse_landmarks(
    path: &Path,
    text: &str,
    by_subject: &HashMap<u32, u32>,
) -> Result<Vec<LandmarkTruth>, DatasetError> {
    let names = ["subject", "x", "y", "x_std", "y_std"];
    let mut seen = HashSet::new();
    let mut truth = Vec::new();
    for (line, row) in parse_named(path, text, &names)? {
        let subject = integer(path, line, "subject", row[0])?;
        let refuse = |message: String| Err(malformed(path, line, message));
        if ROBOTS.contains(&subject) {
            return refuse(format!(
                "subject {subject} is a robot (1-5), expected a landmark"
            ));
        }
        if !seen.insert(subject) {
            return refuse(format!("landmark {subject} is listed again"));
        }
        if !by_subject.contains_key(&subject) {
            return refuse(format!("landmark {subject} has no barcode in {BARCODES}"));
        }
        for (k, name) in names.iter().enumerate().skip(3) {
            if row[k] < 0.0 {
                return refuse(format!(
                    "column `{name}`: expected a non-negative standard deviation, found {}",
                    row[k]
                ));
            }
        }
        check_magnitude(path, line, "x", row[1], "m")?;
        check_magnitude(path, line, "y", row[2], "m")?;
        truth.push(LandmarkTruth {
            subject,
            x: row[1],
            y: row[2],
            x_std: row[3],
            y_std: row[4],
        });
    }
    if truth.is_empty() {
        return Err(TextError::invalid(
            path,
            "holds no landmarks (expected `subject x y x_std y_std` rows): there is no map to observe",
        )
        .into());
    }
    Ok(truth)
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::*;
    use super::*;
    use crate::dataset::assert_line_error;

    #[test]
    fn shared_tables_parse() {
        let m = shared();
        assert_eq!(m.barcodes.len(), 4);
        assert_eq!(
            m.barcodes[2],
            Barcode {
                subject: 6,
                barcode: 63
            }
        );
        assert_eq!(m.landmarks.len(), 2);
        assert_eq!(
            m.landmarks[0],
            LandmarkTruth {
                subject: 6,
                x: 0.58831396,
                y: -4.28264845,
                x_std: 0.00004570,
                y_std: 0.00027395
            }
        );
    }

    #[test]
    fn shared_tables_reject_bad_rows() {
        let barcodes = |text: &str| Mrclam::parse((p("B"), text), (p("L"), ""));
        assert_line_error(
            barcodes("1 5\n2 -14\n"),
            "B",
            2,
            "column `barcode`: expected a non-negative integer, found -14",
        );
        assert_line_error(barcodes("1 5\n2.5 14\n"), "B", 2, "column `subject`");
        assert_line_error(barcodes("1 5\n1 14\n"), "B", 2, "subject 1 is listed again");
        assert_line_error(barcodes("1 5\n2 5\n"), "B", 2, "barcode 5 is listed again");
        assert_line_error(barcodes("1 5\n2 1e12\n"), "B", 2, "column `barcode`");
        assert_line_error(
            barcodes("1 5 7\n"),
            "B",
            1,
            "expected 2 columns (subject barcode)",
        );

        let landmarks = |text: &str| Mrclam::parse((p("B"), BARCODES_TXT), (p("L"), text));
        assert_line_error(
            landmarks("6 0 0 0 0\n2 0 0 0 0\n"),
            "L",
            2,
            "subject 2 is a robot",
        );
        assert_line_error(
            landmarks("6 0 0 0 0\n6 0 0 0 0\n"),
            "L",
            2,
            "landmark 6 is listed again",
        );
        assert_line_error(
            landmarks("9 0 0 0 0\n"),
            "L",
            1,
            "landmark 9 has no barcode",
        );
        assert_line_error(
            landmarks("6 0 0 -1 0\n"),
            "L",
            1,
            "column `x_std`: expected a non-negative",
        );
        assert_line_error(landmarks("6 0 0 0\n"), "L", 1, "expected 5 columns");
    }
}
