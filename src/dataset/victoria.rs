//! Victoria Park (Sydney) in iSAM's text format, as distributed with GTSAM.
//!
//! Two record types, one per line, fields separated by blanks:
//!
//! ```text
//! ODOMETRY i j dx dy dtheta  c_xx c_xy c_xt c_yy c_yt c_tt   pose j in the frame of pose i
//! LANDMARK i l x y  c_xx c_xy c_yy                           landmark l in the frame of pose i
//! ```
//!
//! The noise numbers are the upper triangle of a symmetric matrix, read as a covariance
//! (as GTSAM does). Poses and landmarks share one id space: the converter numbered them in
//! order of first appearance, so the odometry chain skips exactly the ids taken by
//! landmarks (`ODOMETRY 4 6` follows `LANDMARK 4 5`). [`VictoriaPark::pose_chain`] checks
//! this structure. Blank lines and lines starting with `#` are ignored.

use std::collections::HashSet;
use std::path::Path;

use super::{check_magnitude, DatasetError};
use crate::text::{self, Line, Separator, TextError};

/// Field names of an `ODOMETRY` record after the keyword, used in error messages.
const ODOMETRY_FIELDS: [&str; 11] = [
    "i", "j", "dx", "dy", "dtheta", "c_xx", "c_xy", "c_xt", "c_yy", "c_yt", "c_tt",
];
/// Field names of a `LANDMARK` record after the keyword, used in error messages.
const LANDMARK_FIELDS: [&str; 7] = ["i", "l", "x", "y", "c_xx", "c_xy", "c_yy"];

/// Relative motion between two consecutive poses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VictoriaOdometry {
    /// Pose the motion starts from.
    pub from: usize,
    /// Pose the motion ends at.
    pub to: usize,
    /// `(dx, dy, dθ)`: pose `to` in the frame of pose `from`.
    pub delta: [f64; 3],
    /// Covariance of `delta`, symmetric, positive definite.
    pub covariance: [[f64; 3]; 3],
}

/// A landmark seen from a pose, as Cartesian coordinates in the robot frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VictoriaObservation {
    /// Observing pose.
    pub pose: usize,
    /// Observed landmark.
    pub landmark: usize,
    /// Landmark position in the frame of `pose`.
    pub xy: [f64; 2],
    /// Covariance of `xy`, symmetric, positive definite.
    pub covariance: [[f64; 2]; 2],
}

/// The whole dataset, records in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct VictoriaPark {
    pub odometry: Vec<VictoriaOdometry>,
    pub observations: Vec<VictoriaObservation>,
}

impl VictoriaPark {
    /// Parses the text of a dataset file; `path` is only used in error messages. Pure, so
    /// that tests can run on strings.
    pub fn parse(path: &Path, text: &str) -> Result<Self, DatasetError> {
        let mut data = Self::default();
        for line in text::lines(path, text, Separator::Blanks) {
            let Some((kind, v)) = line.split_tag() else {
                continue;
            };
            match kind {
                "ODOMETRY" => {
                    v.expect_fields(kind, &ODOMETRY_FIELDS)?;
                    let [xx, xy, xt, yy, yt, tt] = v.numbers::<6>(5, &ODOMETRY_FIELDS)?;
                    let covariance = [[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]];
                    check_positive_definite(&v, kind, &covariance)?;
                    let delta = v.numbers::<3>(2, &ODOMETRY_FIELDS)?;
                    check_magnitude(path, v.number, "dx", delta[0], "m")?;
                    check_magnitude(path, v.number, "dy", delta[1], "m")?;
                    data.odometry.push(VictoriaOdometry {
                        from: v.id(0, "i")?,
                        to: v.id(1, "j")?,
                        delta,
                        covariance,
                    });
                }
                "LANDMARK" => {
                    v.expect_fields(kind, &LANDMARK_FIELDS)?;
                    let [xx, xy, yy] = v.numbers::<3>(4, &LANDMARK_FIELDS)?;
                    let covariance = [[xx, xy], [xy, yy]];
                    check_positive_definite(&v, kind, &covariance)?;
                    let xy = v.numbers::<2>(2, &LANDMARK_FIELDS)?;
                    check_magnitude(path, v.number, "x", xy[0], "m")?;
                    check_magnitude(path, v.number, "y", xy[1], "m")?;
                    data.observations.push(VictoriaObservation {
                        pose: v.id(0, "i")?,
                        landmark: v.id(1, "l")?,
                        xy,
                        covariance,
                    });
                }
                other => {
                    return Err(v
                        .error(format!(
                            "unknown record type `{other}`; expected ODOMETRY or LANDMARK"
                        ))
                        .into())
                }
            }
        }
        Ok(data)
    }

    /// Reads and parses a dataset file.
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        Self::parse(path, &text::read(path)?)
    }

    /// Checks the structure and returns the poses in chain order.
    ///
    /// Requirements: at least one `ODOMETRY` record; the records form a single unbroken
    /// chain in file order, each starting where the previous one ended, from the first
    /// record's `from`; ids increase along the chain, and the ids it skips (`to > from + 1`)
    /// are all landmark ids, since poses and landmarks share one id space numbered in order
    /// of appearance; no id is both a pose and a landmark; every observation is made from a
    /// pose on the chain. The message names the offending record by its position among the
    /// records of its type (1-based).
    pub fn pose_chain(&self) -> Result<Vec<usize>, String> {
        let first = self
            .odometry
            .first()
            .ok_or("no ODOMETRY records: there is no pose chain")?;
        let landmarks: HashSet<usize> = self.observations.iter().map(|o| o.landmark).collect();
        let mut chain = Vec::with_capacity(self.odometry.len() + 1);
        chain.push(first.from);
        for (k, edge) in self.odometry.iter().enumerate() {
            let last = chain[chain.len() - 1];
            let n = k + 1;
            if edge.from != last {
                return Err(format!(
                    "ODOMETRY record {n} ({} -> {}) does not continue the chain, which ends at pose {last}",
                    edge.from, edge.to
                ));
            }
            if edge.to <= edge.from {
                return Err(format!(
                    "ODOMETRY record {n} ({} -> {}): pose ids must increase along the chain",
                    edge.from, edge.to
                ));
            }
            let skipped = edge.to - edge.from - 1;
            if skipped > landmarks.len() {
                return Err(format!(
                    "ODOMETRY record {n} ({} -> {}) skips {skipped} ids, more than there are landmarks ({})",
                    edge.from, edge.to, landmarks.len()
                ));
            }
            if let Some(id) = (edge.from + 1..edge.to).find(|id| !landmarks.contains(id)) {
                return Err(format!(
                    "ODOMETRY record {n} ({} -> {}) skips id {id}, which is not a landmark",
                    edge.from, edge.to
                ));
            }
            chain.push(edge.to);
        }
        let poses: HashSet<usize> = chain.iter().copied().collect();
        if let Some(id) = self
            .observations
            .iter()
            .map(|o| o.landmark)
            .find(|l| poses.contains(l))
        {
            return Err(format!("id {id} is used both as a pose and as a landmark"));
        }
        if let Some((k, obs)) = self
            .observations
            .iter()
            .enumerate()
            .find(|(_, o)| !poses.contains(&o.pose))
        {
            return Err(format!(
                "LANDMARK record {} is observed from pose {}, which is not on the odometry chain",
                k + 1,
                obs.pose
            ));
        }
        Ok(chain)
    }
}

/// A covariance must be invertible to whiten residuals: checked by Cholesky.
fn check_positive_definite<const N: usize>(
    line: &Line<'_>,
    kind: &str,
    matrix: &[[f64; N]; N],
) -> Result<(), TextError> {
    let m = nalgebra::SMatrix::<f64, N, N>::from_fn(|r, c| matrix[r][c]);
    if m.cholesky().is_some() {
        Ok(())
    } else {
        Err(line.error(format!("{kind} covariance is not positive definite")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    const ODO: &str = "ODOMETRY 0 1 0.000985144 -3.63222e-10 -1.54136e-06 0.0001 0 0 4e-06 0 4e-06";
    const LM: &str = "LANDMARK 1 2 11.5387 -3.2007 0.4 0 0.4";

    fn parse(text: &str) -> Result<VictoriaPark, DatasetError> {
        VictoriaPark::parse(Path::new("vp.txt"), text)
    }

    /// Asserts that `text` fails on `line` with a message containing `needle`.
    fn assert_fails(text: &str, line: usize, needle: &str) {
        crate::dataset::assert_line_error(parse(text), "vp.txt", line, needle);
    }

    #[test]
    fn magnitudes_beyond_the_estimator_name_the_line() {
        assert_fails(
            &format!("{ODO}\nODOMETRY 1 3 1e300 0 0 1 0 0 1 0 1\n"),
            2,
            "column `dx`: 1e300 m is beyond ±1e7 m",
        );
        assert_fails(
            &format!("{LM}\nLANDMARK 1 2 0 -3e7 0.4 0 0.4\n"),
            2,
            "column `y`",
        );
    }

    #[test]
    fn good_lines_parse_to_the_right_values() {
        let text =
            format!("# comment\n\n{ODO}\r\n  {LM}  \nODOMETRY 1 3 1 2 0.5 1 0.1 0.2 2 0.3 3\n");
        let data = parse(&text).unwrap();
        assert_eq!(data.odometry.len(), 2);
        assert_eq!(data.observations.len(), 1);
        let o = data.odometry[0];
        assert_eq!((o.from, o.to), (0, 1));
        assert_eq!(o.delta, [0.000985144, -3.63222e-10, -1.54136e-06]);
        assert_eq!(
            o.covariance,
            [[1e-4, 0.0, 0.0], [0.0, 4e-6, 0.0], [0.0, 0.0, 4e-6]]
        );
        let o = data.odometry[1];
        assert_eq!(
            o.covariance,
            [[1.0, 0.1, 0.2], [0.1, 2.0, 0.3], [0.2, 0.3, 3.0]]
        );
        let l = data.observations[0];
        assert_eq!((l.pose, l.landmark), (1, 2));
        assert_eq!(l.xy, [11.5387, -3.2007]);
        assert_eq!(l.covariance, [[0.4, 0.0], [0.0, 0.4]]);
        assert_eq!(data.pose_chain().unwrap(), vec![0, 1, 3]);
    }

    #[test]
    fn empty_and_comment_only_files_parse_to_nothing() {
        assert_eq!(parse("").unwrap(), VictoriaPark::default());
        assert_eq!(parse("# x\n\n   \n").unwrap(), VictoriaPark::default());
    }

    #[test]
    fn malformed_lines_name_the_line() {
        let ok = format!("{ODO}\n# c\n");
        let case = |bad: &str, needle: &str| assert_fails(&format!("{ok}{bad}\n{LM}\n"), 3, needle);
        case(
            "ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0",
            "ODOMETRY: expected 11 columns",
        );
        case(
            "ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06 7",
            "found 12",
        );
        case(
            "LANDMARK 1 2 11.5 -3.2 0.4 0",
            "LANDMARK: expected 7 columns",
        );
        case("LANDMARK", "found 0");
        case(
            "ODOMETRY 0 1 abc 0 0 0.0001 0 0 4e-06 0 4e-06",
            "column `dx`: expected a number",
        );
        case(
            "ODOMETRY 0 1 0.1 NaN 0 0.0001 0 0 4e-06 0 4e-06",
            "column `dy`: expected a finite number, found NaN",
        );
        case(
            "ODOMETRY 0 1 0.1 0 inf 0.0001 0 0 4e-06 0 4e-06",
            "column `dtheta`: expected a finite",
        );
        case(
            "ODOMETRY 0 1 0.1 0 0 1e400 0 0 4e-06 0 4e-06",
            "column `c_xx`",
        );
        case("LANDMARK 1 2 11.5 -3.2 0.4 -inf 0.4", "column `c_xy`");
        case(
            "ODOMETRY -1 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06",
            "column `i`: expected a non-negative integer id, found `-1`",
        );
        case("LANDMARK 1 2.5 11.5 -3.2 0.4 0 0.4", "column `l`");
        case(
            "LANDMARK 1 2 11.5 -3.2 -0.4 0 0.4",
            "LANDMARK covariance is not positive definite",
        );
        case(
            "ODOMETRY 0 1 0.1 0 0 1 2 0 1 0 1",
            "ODOMETRY covariance is not positive definite",
        );
        case("POINT 1 2 3", "unknown record type `POINT`");
        case(
            "odometry 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-06",
            "unknown record type `odometry`",
        );
        // A line cut in the middle of a number still has the right count but a bad value.
        case(
            "ODOMETRY 0 1 0.1 0 0 0.0001 0 0 4e-06 0 4e-",
            "column `c_tt`",
        );
    }

    fn chain_of(text: &str) -> Result<Vec<usize>, String> {
        parse(text).unwrap().pose_chain()
    }

    #[test]
    fn chain_skips_landmark_ids_only() {
        let cov = "1 0 0 1 0 1";
        let good =
            format!("ODOMETRY 0 1 1 0 0 {cov}\nLANDMARK 1 2 1 1 1 0 1\nODOMETRY 1 3 1 0 0 {cov}\n");
        assert_eq!(chain_of(&good).unwrap(), vec![0, 1, 3]);

        let gap =
            format!("ODOMETRY 0 1 1 0 0 {cov}\nLANDMARK 1 5 1 1 1 0 1\nODOMETRY 1 3 1 0 0 {cov}\n");
        assert!(chain_of(&gap).unwrap_err().contains("skips id 2"));

        let broken = format!("ODOMETRY 0 1 1 0 0 {cov}\nODOMETRY 2 3 1 0 0 {cov}\n");
        assert!(chain_of(&broken)
            .unwrap_err()
            .contains("record 2 (2 -> 3) does not continue"));

        let backwards = format!("ODOMETRY 3 1 1 0 0 {cov}\n");
        assert!(chain_of(&backwards).unwrap_err().contains("must increase"));

        let huge = format!("ODOMETRY 0 18446744073709551615 1 0 0 {cov}\n");
        assert!(chain_of(&huge)
            .unwrap_err()
            .contains("more than there are landmarks"));

        let collide = format!("ODOMETRY 0 1 1 0 0 {cov}\nLANDMARK 0 1 1 1 1 0 1\n");
        assert!(chain_of(&collide)
            .unwrap_err()
            .contains("id 1 is used both"));

        let off = format!("ODOMETRY 0 1 1 0 0 {cov}\nLANDMARK 7 2 1 1 1 0 1\n");
        assert!(chain_of(&off)
            .unwrap_err()
            .contains("from pose 7, which is not on"));

        assert!(chain_of("").unwrap_err().contains("no ODOMETRY"));

        let start_later = format!("ODOMETRY 10 11 1 0 0 {cov}\n");
        assert_eq!(chain_of(&start_later).unwrap(), vec![10, 11]);
    }

    /// Errors, when there are any, must carry the path and a line inside the text.
    fn check_no_panic(text: &str) {
        let lines = text.lines().count().max(1);
        match parse(text) {
            Ok(data) => {
                let _ = data.pose_chain();
            }
            Err(DatasetError::Text(TextError::Malformed { line, message, .. })) => {
                assert!((1..=lines).contains(&line), "line {line}: {message}")
            }
            Err(other) => panic!("unexpected error kind {other}"),
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut rng = StdRng::seed_from_u64(0x5eed_0001);
        for _ in 0..3000 {
            let len = rng.random_range(0..200);
            let bytes: Vec<u8> = (0..len).map(|_| rng.random::<u8>()).collect();
            check_no_panic(&String::from_utf8_lossy(&bytes));
        }
    }

    #[test]
    fn mutated_valid_lines_never_panic() {
        let base = format!("{ODO}\n{LM}\nODOMETRY 1 3 1 2 0.5 1 0.1 0.2 2 0.3 3\n");
        let mut rng = StdRng::seed_from_u64(0x5eed_0002);
        for _ in 0..5000 {
            let text = crate::dataset::mutate(
                &mut rng,
                &base,
                b"0123456789.-+eE \t\r\n#ODOMETRYLANDMARKnaif",
            );
            check_no_panic(&text);
        }
    }
}
