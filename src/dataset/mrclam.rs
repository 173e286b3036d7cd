//! UTIAS Multi-Robot Cooperative Localization and Mapping dataset (MRCLAM), dataset 6.
//!
//! Five robots in a 15 m × 8 m room with 15 barcoded landmarks; Vicon ground truth for the
//! robots ([`RobotData::groundtruth`]) and the landmarks ([`Mrclam::landmarks`]), velocity
//! commands as odometry, and range/bearing detections of barcodes from a monocular camera.
//!
//! Every file is a table of blank-separated numbers (tabs and spaces mixed, CRLF endings,
//! trailing blanks) after four `#` header lines; [`parse_table`] reads them all. The traps of
//! the dataset, handled here:
//!
//! - the measurement files name what was seen by its **barcode**, not its subject number:
//!   it is mapped through `Barcodes.dat`;
//! - subjects 1–5 are the robots themselves: detections of them are not landmark
//!   observations and are dropped (counted in [`Dropped::other_robots`]);
//! - a few detections carry barcodes that are in no table (e.g. 43): spurious, dropped and
//!   counted in [`Dropped::unknown_barcodes`];
//! - Robot 1's ground truth ends about 128 s before its odometry and measurements do; the
//!   tables are returned as they are, so users must not assume they cover the same span.
//!
//! Times must be finite and non-decreasing within each file (the published files are);
//! anything else is reported as a malformed line.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use nalgebra::{Matrix2, Matrix3, Matrix3x2, Vector3};

use super::{check_magnitude, DatasetError};
use crate::text::{self, read as read_text, Separator, TextError};

/// Subject numbers of the robots; the landmarks are the other subjects (6–20).
pub const ROBOTS: std::ops::RangeInclusive<u32> = 1..=5;

/// One row of `Barcodes.dat`: the barcode worn by a subject (robot or landmark).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Barcode {
    pub subject: u32,
    pub barcode: u32,
}

/// One row of `Landmark_Groundtruth.dat`: a landmark's position (m) measured by Vicon,
/// with the standard deviations of that measurement (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkTruth {
    pub subject: u32,
    pub x: f64,
    pub y: f64,
    pub x_std: f64,
    pub y_std: f64,
}

/// A ground-truth pose at time `t` (s): position (m) and heading (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

/// A velocity command issued at time `t` (s): forward speed `v` (m/s) and turn rate
/// `omega` (rad/s). It holds until the next command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityCommand {
    pub t: f64,
    pub v: f64,
    pub omega: f64,
}

/// A landmark detection at time `t` (s): range (m) and bearing (rad) in the robot frame.
/// `subject` is the landmark's subject number (6–20), already mapped from the barcode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeBearing {
    pub t: f64,
    pub subject: u32,
    pub range: f64,
    pub bearing: f64,
}

/// Detections that are not landmark observations and were left out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Dropped {
    /// Detections of a robot (subjects 1–5).
    pub other_robots: usize,
    /// Detections whose barcode maps to no robot and no landmark with ground truth.
    pub unknown_barcodes: usize,
}

/// The three tables of one robot, in file (= time) order.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotData {
    /// Robot number, 1–5.
    pub robot: u32,
    /// Vicon poses. For robot 1 these end about 128 s before the odometry does.
    pub groundtruth: Vec<TimedPose>,
    /// Velocity commands, see [`integrate_odometry`].
    pub odometry: Vec<VelocityCommand>,
    /// Landmark detections only (robots and spurious barcodes removed).
    pub measurements: Vec<RangeBearing>,
    /// What was removed from the measurement file.
    pub dropped: Dropped,
}

/// The shared tables of the dataset: who wears which barcode, and where the landmarks are.
#[derive(Debug, Clone, PartialEq)]
pub struct Mrclam {
    pub barcodes: Vec<Barcode>,
    pub landmarks: Vec<LandmarkTruth>,
}

const BARCODES: &str = "Barcodes.dat";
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

    /// Reads `RobotN_Groundtruth.dat`, `RobotN_Odometry.dat` and `RobotN_Measurement.dat`
    /// for `robot` in 1..=5 from `dir`, mapping barcodes to subjects and dropping detections
    /// that are not landmarks (see [`Dropped`]). A robot number outside 1..=5 is reported
    /// as a whole-file error ([`TextError::Invalid`]) of the folder.
    pub fn load_robot(&self, dir: &Path, robot: u32) -> Result<RobotData, DatasetError> {
        let file = |table: &str| dir.join(format!("Robot{robot}_{table}.dat"));
        let (g, o, m) = (file("Groundtruth"), file("Odometry"), file("Measurement"));
        if !ROBOTS.contains(&robot) {
            return Err(
                TextError::invalid(dir, format!("MRCLAM has robots 1 to 5, not {robot}")).into(),
            );
        }
        self.parse_robot(
            robot,
            (&g, &read_text(&g)?),
            (&o, &read_text(&o)?),
            (&m, &read_text(&m)?),
        )
    }

    /// Parses the two shared tables from `(path, text)` pairs. Checks: integer subjects and
    /// barcodes, each subject and each barcode listed once, landmarks are not robots and
    /// have a barcode, standard deviations are non-negative.
    fn parse(barcodes: (&Path, &str), landmarks: (&Path, &str)) -> Result<Self, DatasetError> {
        let (path, text) = barcodes;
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

        let (path, text) = landmarks;
        let names = ["subject", "x", "y", "x_std", "y_std"];
        let mut seen = HashSet::new();
        let mut truth = Vec::new();
        for (line, row) in parse_named(path, text, &names)? {
            let subject = integer(path, line, "subject", row[0])?;
            if ROBOTS.contains(&subject) {
                return Err(malformed(
                    path,
                    line,
                    format!("subject {subject} is a robot (1-5), expected a landmark"),
                ));
            }
            if !seen.insert(subject) {
                return Err(malformed(
                    path,
                    line,
                    format!("landmark {subject} is listed again"),
                ));
            }
            if !by_subject.contains_key(&subject) {
                return Err(malformed(
                    path,
                    line,
                    format!("landmark {subject} has no barcode in {BARCODES}"),
                ));
            }
            for (k, name) in names.iter().enumerate().skip(3) {
                if row[k] < 0.0 {
                    return Err(malformed(
                        path,
                        line,
                        format!(
                            "column `{name}`: expected a non-negative standard deviation, found {}",
                            row[k]
                        ),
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
        Ok(Self {
            barcodes: table,
            landmarks: truth,
        })
    }

    /// Parses one robot's three tables from `(path, text)` pairs.
    fn parse_robot(
        &self,
        robot: u32,
        groundtruth: (&Path, &str),
        odometry: (&Path, &str),
        measurements: (&Path, &str),
    ) -> Result<RobotData, DatasetError> {
        let (path, text) = groundtruth;
        let mut poses = Vec::new();
        for (line, r) in parse_timed(path, text, &["time", "x", "y", "theta"])? {
            check_magnitude(path, line, "x", r[1], "m")?;
            check_magnitude(path, line, "y", r[2], "m")?;
            poses.push(TimedPose {
                t: r[0],
                x: r[1],
                y: r[2],
                theta: r[3],
            });
        }
        if poses.is_empty() {
            return Err(TextError::invalid(
                path,
                "holds no poses (expected `time x y theta` rows): there is no ground truth",
            )
            .into());
        }
        let groundtruth = poses;

        let (path, text) = odometry;
        let mut commands = Vec::new();
        for (line, r) in parse_timed(path, text, &["time", "v", "omega"])? {
            check_magnitude(path, line, "v", r[1], "m/s")?;
            commands.push(VelocityCommand {
                t: r[0],
                v: r[1],
                omega: r[2],
            });
        }
        if commands.is_empty() {
            return Err(TextError::invalid(
                path,
                "holds no velocity commands (expected `time v omega` rows)",
            )
            .into());
        }
        let odometry = commands;

        let subject_of: HashMap<u32, u32> = self
            .barcodes
            .iter()
            .map(|b| (b.barcode, b.subject))
            .collect();
        let landmarks: HashSet<u32> = self.landmarks.iter().map(|l| l.subject).collect();
        let (path, text) = measurements;
        let mut dropped = Dropped::default();
        let mut kept = Vec::new();
        for (line, r) in parse_timed(path, text, &["time", "barcode", "range", "bearing"])? {
            let barcode = integer(path, line, "barcode", r[1])?;
            check_magnitude(path, line, "range", r[2], "m")?;
            if r[2] < 0.0 {
                return Err(malformed(
                    path,
                    line,
                    format!(
                        "column `range`: expected a non-negative range, found {}",
                        r[2]
                    ),
                ));
            }
            match subject_of.get(&barcode) {
                Some(subject) if ROBOTS.contains(subject) => dropped.other_robots += 1,
                Some(&subject) if landmarks.contains(&subject) => kept.push(RangeBearing {
                    t: r[0],
                    subject,
                    range: r[2],
                    bearing: r[3],
                }),
                _ => dropped.unknown_barcodes += 1,
            }
        }
        Ok(RobotData {
            robot,
            groundtruth,
            odometry,
            measurements: kept,
            dropped,
        })
    }
}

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
fn parse_named(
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
fn parse_timed(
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
fn malformed(path: &Path, line: usize, message: impl Into<String>) -> DatasetError {
    TextError::malformed(path, line, message).into()
}

/// A parsed value that must be a non-negative integer fitting in `u32` (subjects, barcodes).
fn integer(path: &Path, line: usize, column: &str, value: f64) -> Result<u32, DatasetError> {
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

/// A stretch of time `dt` (s) inside the integration interval during which one command
/// `(v, omega)` holds.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    v: f64,
    omega: f64,
    dt: f64,
}

/// The pieces of `[t0, t1]` covered by each command, in time order. `commands` must be
/// sorted by time (as loaded). Before the first command the robot is taken to be at rest;
/// the last command holds indefinitely; of commands sharing a time stamp the last holds.
fn segments(commands: &[VelocityCommand], t0: f64, t1: f64) -> Vec<Segment> {
    let mut out = Vec::new();
    if !(t0.is_finite() && t1.is_finite()) || t1 <= t0 {
        return out;
    }
    // The command in force at t0 is the last one issued at or before it.
    let first = commands.partition_point(|c| c.t <= t0).saturating_sub(1);
    for (k, c) in commands.iter().enumerate().skip(first) {
        if c.t >= t1 {
            break;
        }
        let start = c.t.max(t0);
        let end = commands.get(k + 1).map_or(t1, |next| next.t.min(t1));
        if end > start {
            out.push(Segment {
                v: c.v,
                omega: c.omega,
                dt: end - start,
            });
        }
    }
    out
}

/// `sin(x) / x`, accurate near 0.
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        1.0 - x * x / 6.0
    } else {
        x.sin() / x
    }
}

/// Derivative of [`sinc`], accurate near 0.
fn sinc_derivative(x: f64) -> f64 {
    if x.abs() < 1e-3 {
        -x / 3.0 + x * x * x / 30.0
    } else {
        (x * x.cos() - x.sin()) / (x * x)
    }
}

/// Exact unicycle motion over one segment from `pose`, with the Jacobians of the new pose
/// with respect to the old pose (`F`) and to `(v, omega)` (`G`).
///
/// Driving at `(v, ω)` for `dt` moves along an arc whose chord has length
/// `v dt sinc(ω dt / 2)` and points at the mean heading `θ + ω dt / 2`; this form has no
/// singularity at `ω = 0`.
fn step(pose: Vector3<f64>, s: Segment) -> (Vector3<f64>, Matrix3<f64>, Matrix3x2<f64>) {
    let half = 0.5 * s.omega * s.dt;
    let chord_per_v = s.dt * sinc(half);
    let chord = s.v * chord_per_v;
    let chord_by_omega = s.v * s.dt * sinc_derivative(half) * 0.5 * s.dt;
    let (sin, cos) = (pose.z + half).sin_cos();
    let (dx, dy) = (chord * cos, chord * sin);
    let next = Vector3::new(pose.x + dx, pose.y + dy, pose.z + s.omega * s.dt);
    let f = Matrix3::new(1.0, 0.0, -dy, 0.0, 1.0, dx, 0.0, 0.0, 1.0);
    let g = Matrix3x2::new(
        chord_per_v * cos,
        chord_by_omega * cos - chord * sin * 0.5 * s.dt,
        chord_per_v * sin,
        chord_by_omega * sin + chord * cos * 0.5 * s.dt,
        0.0,
        s.dt,
    );
    (next, f, g)
}

/// Integrates the velocity commands between `t0 < t1` and returns the motion `(dx, dy, dθ)`
/// of the pose at `t1` in the frame of the pose at `t0`, with its covariance.
///
/// Motion model: unicycle; each command holds from its time until the next command's time
/// (the last one indefinitely; before the first one the robot is at rest), and every such
/// piece is integrated exactly along its arc. `dθ` is the integrated heading change, not
/// wrapped, so full turns are kept. `commands` must be sorted by time, as
/// [`Mrclam::load_robot`] returns them.
///
/// Noise model: the velocities actually driven on each piece (a command clipped to
/// `[t0, t1]`) differ from the commanded ones by errors that are constant over the piece,
/// independent between pieces and between `v` and `ω`, zero-mean, with standard deviations
/// `sigma_v` (m/s) and `sigma_omega` (rad/s). The covariance is propagated to first order,
/// `P ← F P Fᵀ + G diag(σ_v², σ_ω²) Gᵀ`, with `F` and `G` the Jacobians of one piece with
/// respect to the pose and to `(v, ω)`. A piece of length `dt` thus adds position variance of
/// order `σ² dt²`: the covariance grows with `t1 - t0` and depends on the command rate.
///
/// If `t1 <= t0` or either time is not finite, the motion and the covariance are zero.
pub fn integrate_odometry(
    commands: &[VelocityCommand],
    t0: f64,
    t1: f64,
    sigma_v: f64,
    sigma_omega: f64,
) -> ([f64; 3], [[f64; 3]; 3]) {
    let noise = Matrix2::new(sigma_v * sigma_v, 0.0, 0.0, sigma_omega * sigma_omega);
    let mut pose = Vector3::zeros();
    let mut cov = Matrix3::zeros();
    for s in segments(commands, t0, t1) {
        let (next, f, g) = step(pose, s);
        cov = f * cov * f.transpose() + g * noise * g.transpose();
        pose = next;
    }
    // Symmetric up to rounding; made exact, which also makes nalgebra's column-major
    // conversion to nested arrays equal to the row-major one.
    let cov = 0.5 * (cov + cov.transpose());
    (pose.into(), cov.into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::assert_line_error;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};
    use std::f64::consts::{FRAC_PI_2, PI};

    const BARCODES_TXT: &str = "# UTIAS\r\n# produced\r\n# Barcode Data Fomat:\r\n# Subject #    Barcode #\r\n  1 \t   5 \r\n  2 \t  14 \r\n  6 \t  63 \r\n  7 \t  81 \r\n";
    const LANDMARKS_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n  6 \t 0.58831396 \t -4.28264845 \t 0.00004570 \t 0.00027395 \r\n  7 \t 0.68214396 \t -4.44595833 \t 0.00005198 \t 0.00026762 \r\n";
    const GT_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n1248444175.103 \t 1.41277290 \t -3.89107760 \t 2.26960000 \r\n1248444175.115 \t 1.41278500 \t -3.89107880 \t 2.26960000 \r\n";
    const ODO_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n1248444187.156 \t  0.086 \t -0.398 \r\n1248444187.186 \t  0.086 \t -0.398 \r\n1248444187.186 \t  0.067 \t  0.000 \r\n";
    const MEAS_TXT: &str = "# a\r\n# b\r\n# c\r\n# d\r\n1248444189.599 \t  14 \t  3.787 \t -0.257 \r\n1248444189.599 \t  63 \t  6.758 \t -0.005 \r\n1248444190.000 \t  43 \t  1.000 \t  0.100 \r\n1248444191.000 \t  81 \t  2.500 \t  0.200 \r\n";

    fn p(name: &str) -> &Path {
        Path::new(name)
    }

    fn shared() -> Mrclam {
        Mrclam::parse((p("B.dat"), BARCODES_TXT), (p("L.dat"), LANDMARKS_TXT)).unwrap()
    }

    fn robot(gt: &str, odo: &str, meas: &str) -> Result<RobotData, DatasetError> {
        shared().parse_robot(1, (p("G.dat"), gt), (p("O.dat"), odo), (p("M.dat"), meas))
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

    #[test]
    fn robot_tables_map_barcodes_and_drop_non_landmarks() {
        let r = robot(GT_TXT, ODO_TXT, MEAS_TXT).unwrap();
        assert_eq!(r.robot, 1);
        assert_eq!(
            r.groundtruth[1],
            TimedPose {
                t: 1248444175.115,
                x: 1.41278500,
                y: -3.89107880,
                theta: 2.26960000
            }
        );
        assert_eq!(r.odometry.len(), 3);
        assert_eq!(
            r.odometry[2],
            VelocityCommand {
                t: 1248444187.186,
                v: 0.067,
                omega: 0.0
            }
        );
        assert_eq!(
            r.measurements,
            vec![
                RangeBearing {
                    t: 1248444189.599,
                    subject: 6,
                    range: 6.758,
                    bearing: -0.005
                },
                RangeBearing {
                    t: 1248444191.0,
                    subject: 7,
                    range: 2.5,
                    bearing: 0.2
                },
            ]
        );
        assert_eq!(
            r.dropped,
            Dropped {
                other_robots: 1,
                unknown_barcodes: 1
            }
        );
    }

    #[test]
    fn robot_tables_reject_bad_rows() {
        let meas = |bad: &str| robot(GT_TXT, ODO_TXT, &format!("{MEAS_TXT}{bad}\n"));
        assert_line_error(
            meas("1248444192 63.5 1 0"),
            "M.dat",
            9,
            "column `barcode`: expected a non-negative integer",
        );
        assert_line_error(meas("1248444192 -63 1 0"), "M.dat", 9, "column `barcode`");
        assert_line_error(
            meas("1248444192 63 -1 0"),
            "M.dat",
            9,
            "column `range`: expected a non-negative range",
        );
        assert_line_error(
            meas("1248444192 63 1"),
            "M.dat",
            9,
            "expected 4 columns (time barcode range bearing), found 3",
        );
        assert_line_error(meas("1248444192 63 1 nan"), "M.dat", 9, "column `bearing`");
        assert_line_error(
            meas("1248444100 63 1 0"),
            "M.dat",
            9,
            "column `time`: 1248444100 is earlier than the previous row's 1248444191",
        );
        let odo = |bad: &str| robot(GT_TXT, &format!("{ODO_TXT}{bad}\n"), MEAS_TXT);
        assert_line_error(odo("1248444188 0.1 inf"), "O.dat", 8, "column `omega`");
        assert_line_error(odo("1248444188 0.1"), "O.dat", 8, "expected 3 columns");
        assert_line_error(
            odo("1248444180 0.1 0"),
            "O.dat",
            8,
            "earlier than the previous",
        );
        let gt = |bad: &str| robot(&format!("{GT_TXT}{bad}\n"), ODO_TXT, MEAS_TXT);
        assert_line_error(gt("1e400 1 1 1"), "G.dat", 7, "column `time`");
        assert_line_error(gt("1248444176 1 1 1 1"), "G.dat", 7, "expected 4 columns");
    }

    #[test]
    fn tables_without_rows_and_magnitudes_beyond_the_estimator_are_errors() {
        fn whole_file<T: std::fmt::Debug>(
            result: Result<T, DatasetError>,
            file: &str,
            needle: &str,
        ) {
            match result {
                Err(DatasetError::Text(e @ TextError::Invalid { .. })) => {
                    let msg = e.to_string();
                    assert!(msg.starts_with(&format!("{file}: holds no")), "{msg}");
                    assert!(msg.contains(needle), "{msg}");
                }
                other => panic!("expected a whole-file error of {file}, got {other:?}"),
            }
        }
        let head = "# a\n# b\n# c\n# d\n";
        whole_file(
            Mrclam::parse((p("B"), head), (p("L"), LANDMARKS_TXT)),
            "B",
            "barcodes",
        );
        whole_file(
            Mrclam::parse((p("B"), BARCODES_TXT), (p("L"), head)),
            "L",
            "landmarks",
        );
        whole_file(robot(head, ODO_TXT, MEAS_TXT), "G.dat", "poses");
        whole_file(robot(GT_TXT, head, MEAS_TXT), "O.dat", "velocity commands");

        let odo = format!("{head}1248444187.156 0.086 -0.398\n1248444188.0 1e300 0.0\n");
        assert_line_error(
            robot(GT_TXT, &odo, MEAS_TXT),
            "O.dat",
            6,
            "column `v`: 1e300 m/s is beyond",
        );
        let gt = format!("{head}1248444175.103 -2e7 0 0\n");
        assert_line_error(robot(&gt, ODO_TXT, MEAS_TXT), "G.dat", 5, "column `x`");
        let meas = format!("{head}1248444189.599 63 1e8 0.1\n");
        assert_line_error(robot(GT_TXT, ODO_TXT, &meas), "M.dat", 5, "column `range`");
        let lm = format!("{head}6 0 1e300 0 0\n");
        assert_line_error(
            Mrclam::parse((p("B"), BARCODES_TXT), (p("L"), &lm)),
            "L",
            5,
            "column `y`",
        );
    }

    #[test]
    fn robot_number_out_of_range_is_an_error() {
        for bad in [0, 6] {
            let err = shared().load_robot(p("/nonexistent"), bad).unwrap_err();
            match &err {
                DatasetError::Text(TextError::Invalid { .. }) => {}
                other => panic!("{other:?}"),
            }
            assert!(err.to_string().contains("robots 1 to 5"), "{err}");
        }
    }

    fn mutate(rng: &mut StdRng, text: &str) -> String {
        crate::dataset::mutate(rng, text, b"0123456789.-+eE \t\r\n#naif")
    }

    /// Malformed inputs must give line errors inside the text (or say that a table holds
    /// no rows), never a panic.
    fn check<T>(result: Result<T, DatasetError>, text: &str) {
        match result {
            Ok(_) => {}
            Err(DatasetError::Text(TextError::Malformed { line, message, .. })) => {
                assert!(
                    (1..=text.lines().count().max(1)).contains(&line),
                    "{line}: {message}"
                )
            }
            Err(DatasetError::Text(TextError::Invalid { message, .. }))
                if message.starts_with("holds no") => {}
            Err(other) => panic!("unexpected {other}"),
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut rng = StdRng::seed_from_u64(0x5eed_0003);
        for _ in 0..3000 {
            let len = rng.random_range(0..200);
            let bytes: Vec<u8> = (0..len).map(|_| rng.random::<u8>()).collect();
            let text = String::from_utf8_lossy(&bytes);
            check(parse_table(p("t"), &text, rng.random_range(0..6)), &text);
            check(robot(&text, ODO_TXT, MEAS_TXT), &text);
        }
    }

    #[test]
    fn mutated_valid_files_never_panic() {
        let mut rng = StdRng::seed_from_u64(0x5eed_0004);
        for _ in 0..2000 {
            let b = mutate(&mut rng, BARCODES_TXT);
            let l = mutate(&mut rng, LANDMARKS_TXT);
            match Mrclam::parse((p("B"), &b), (p("L"), &l)) {
                Ok(m) => {
                    let _ =
                        m.parse_robot(1, (p("G"), GT_TXT), (p("O"), ODO_TXT), (p("M"), MEAS_TXT));
                }
                Err(DatasetError::Text(TextError::Malformed { line, .. })) => {
                    assert!(line >= 1 && line <= b.lines().count().max(l.lines().count()))
                }
                Err(other) => panic!("unexpected {other}"),
            }
            let g = mutate(&mut rng, GT_TXT);
            check(robot(&g, ODO_TXT, MEAS_TXT), &g);
            let o = mutate(&mut rng, ODO_TXT);
            check(robot(GT_TXT, &o, MEAS_TXT), &o);
            let m = mutate(&mut rng, MEAS_TXT);
            check(robot(GT_TXT, ODO_TXT, &m), &m);
        }
    }

    // ---- integrate_odometry ----

    fn cmd(t: f64, v: f64, omega: f64) -> VelocityCommand {
        VelocityCommand { t, v, omega }
    }

    fn assert_close(a: [f64; 3], b: [f64; 3], tol: f64) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= tol, "{a:?} vs {b:?}");
        }
    }

    /// Symmetric and positive semi-definite, up to rounding.
    fn assert_psd(cov: [[f64; 3]; 3]) {
        let m = Matrix3::from(cov);
        assert_eq!(m, m.transpose());
        let scale = m.abs().max().max(f64::MIN_POSITIVE);
        for e in m.symmetric_eigen().eigenvalues.iter() {
            assert!(*e >= -1e-12 * scale, "eigenvalue {e} of {m}");
        }
    }

    #[test]
    fn straight_line() {
        let (d, _) = integrate_odometry(&[cmd(0.0, 1.0, 0.0)], 0.0, 2.0, 0.1, 0.1);
        assert_close(d, [2.0, 0.0, 0.0], 1e-15);
    }

    #[test]
    fn pure_rotation() {
        let (d, _) = integrate_odometry(&[cmd(0.0, 0.0, 0.5)], 0.0, 2.0, 0.1, 0.1);
        assert_close(d, [0.0, 0.0, 1.0], 1e-15);
    }

    #[test]
    fn quarter_circle_matches_the_closed_form() {
        // v = 1, ω = π/2 for 1 s: radius 2/π, ending at (r, r) facing +y.
        let r = 2.0 / PI;
        let one = [cmd(0.0, 1.0, FRAC_PI_2)];
        let (d, _) = integrate_odometry(&one, 0.0, 1.0, 0.0, 0.0);
        assert_close(d, [r, r, FRAC_PI_2], 1e-14);
        // The same arc cut into 100 commands, integrated from the middle of one of them.
        let many: Vec<_> = (0..100)
            .map(|k| cmd(k as f64 * 0.01 - 0.005, 1.0, FRAC_PI_2))
            .collect();
        let (d, _) = integrate_odometry(&many, 0.0, 1.0, 0.0, 0.0);
        assert_close(d, [r, r, FRAC_PI_2], 1e-13);
        // A full circle comes back.
        let (d, _) = integrate_odometry(&one, 0.0, 4.0, 0.0, 0.0);
        assert_close(d, [0.0, 0.0, 2.0 * PI], 1e-14);
    }

    #[test]
    fn commands_hold_until_the_next_and_rest_before_the_first() {
        let cmds = [
            cmd(1.0, 1.0, 0.0),
            cmd(2.0, 3.0, 0.0),
            cmd(2.0, 2.0, 0.0),
            cmd(3.0, 0.0, 0.0),
        ];
        // Rest until 1, then 1 m/s for 1 s, then (of the two commands at t = 2) 2 m/s until 3.
        let (d, _) = integrate_odometry(&cmds, 0.0, 10.0, 0.0, 0.0);
        assert_close(d, [3.0, 0.0, 0.0], 1e-15);
        let (d, _) = integrate_odometry(&cmds, 1.5, 2.5, 0.0, 0.0);
        assert_close(d, [1.5, 0.0, 0.0], 1e-15);
        // The last command holds indefinitely.
        let (d, _) = integrate_odometry(&cmds[..3], 2.0, 5.0, 0.0, 0.0);
        assert_close(d, [6.0, 0.0, 0.0], 1e-15);
    }

    #[test]
    fn motion_is_expressed_in_the_frame_at_t0() {
        // Turn left 90° during [0, 1), then drive straight: seen from t0 = 1 it is along +x.
        let cmds = [cmd(0.0, 0.0, FRAC_PI_2), cmd(1.0, 1.0, 0.0)];
        let (d, _) = integrate_odometry(&cmds, 1.0, 3.0, 0.0, 0.0);
        assert_close(d, [2.0, 0.0, 0.0], 1e-15);
        let (d, _) = integrate_odometry(&cmds, 0.0, 3.0, 0.0, 0.0);
        assert_close(d, [0.0, 2.0, FRAC_PI_2], 1e-15);
    }

    #[test]
    fn degenerate_intervals_give_zero() {
        let cmds = [cmd(0.0, 1.0, 0.3)];
        let zero = ([0.0; 3], [[0.0; 3]; 3]);
        assert_eq!(integrate_odometry(&cmds, 2.0, 2.0, 0.1, 0.1), zero);
        assert_eq!(integrate_odometry(&cmds, 3.0, 2.0, 0.1, 0.1), zero);
        assert_eq!(integrate_odometry(&cmds, f64::NAN, 2.0, 0.1, 0.1), zero);
        assert_eq!(
            integrate_odometry(&cmds, 0.0, f64::INFINITY, 0.1, 0.1),
            zero
        );
        assert_eq!(integrate_odometry(&[], 0.0, 2.0, 0.1, 0.1), zero);
        // Non-finite command times or unsorted commands must not panic.
        let odd = [
            cmd(f64::NAN, 1.0, 0.0),
            cmd(5.0, 1.0, 0.0),
            cmd(1.0, 1.0, 1.0),
        ];
        let _ = integrate_odometry(&odd, 0.0, 10.0, 0.1, 0.1);
    }

    #[test]
    fn straight_line_covariance_matches_the_closed_form() {
        let (sv, sw, t) = (0.1, 0.05, 2.0);
        let (_, cov) = integrate_odometry(&[cmd(0.0, 1.0, 0.0)], 0.0, t, sv, sw);
        let (a, b) = (sv * sv, sw * sw);
        let expected = [
            [a * t * t, 0.0, 0.0],
            [0.0, b * t.powi(4) / 4.0, b * t.powi(3) / 2.0],
            [0.0, b * t.powi(3) / 2.0, b * t * t],
        ];
        for r in 0..3 {
            for c in 0..3 {
                assert!(
                    (cov[r][c] - expected[r][c]).abs() < 1e-15,
                    "{cov:?} vs {expected:?}"
                );
            }
        }
    }

    #[test]
    fn covariance_is_symmetric_psd_and_grows_with_time() {
        let cmds: Vec<_> = (0..200)
            .map(|k| {
                let t = k as f64 * 0.05;
                cmd(t, 0.5 + 0.3 * (0.7 * t).sin(), 0.8 * (0.3 * t).cos())
            })
            .collect();
        let mut last = Matrix3::zeros();
        for k in 1..=40 {
            let t1 = 0.013 + k as f64 * 0.25;
            let (_, cov) = integrate_odometry(&cmds, 0.013, t1, 0.05, 0.02);
            assert_psd(cov);
            let m = Matrix3::from(cov);
            assert!(m.trace() > last.trace(), "trace must grow: {t1}");
            assert!(m[(2, 2)] > last[(2, 2)], "heading variance must grow: {t1}");
            last = m;
        }
    }

    /// The propagated covariance is `J diag(σ²) Jᵀ` with `J` the Jacobian of the motion with
    /// respect to all per-piece velocity errors: checked against finite differences.
    #[test]
    fn covariance_matches_numerical_jacobian() {
        let cmds = [
            cmd(0.0, 0.4, 0.9),
            cmd(0.3, 1.2, -0.4),
            cmd(0.7, 0.0, 2.0),
            cmd(1.1, 0.8, 0.0),
        ];
        let (t0, t1, sv, sw) = (0.1, 1.6, 0.2, 0.1);
        let segs = segments(&cmds, t0, t1);
        assert_eq!(segs.len(), 4);
        let run = |segs: &[Segment]| {
            segs.iter()
                .fold(Vector3::zeros(), |pose, &s| step(pose, s).0)
        };
        let h = 1e-6;
        let mut expected = Matrix3::zeros();
        for k in 0..segs.len() {
            for (which, sigma) in [(0, sv), (1, sw)] {
                let mut plus = segs.clone();
                let mut minus = segs.clone();
                if which == 0 {
                    plus[k].v += h;
                    minus[k].v -= h;
                } else {
                    plus[k].omega += h;
                    minus[k].omega -= h;
                }
                let col = (run(&plus) - run(&minus)) / (2.0 * h);
                expected += sigma * sigma * col * col.transpose();
            }
        }
        let (d, cov) = integrate_odometry(&cmds, t0, t1, sv, sw);
        assert!((Vector3::from(d) - run(&segs)).norm() < 1e-15);
        let diff = (Matrix3::from(cov) - expected).abs().max();
        assert!(diff < 1e-9, "{diff}: {:?} vs {expected}", cov);
    }
}
