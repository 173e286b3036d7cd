//! One robot's tables: its Vicon ground truth (`RobotN_Groundtruth.dat`), its velocity
//! commands (`RobotN_Odometry.dat`) and its detections (`RobotN_Measurement.dat`), the
//! detections mapped from barcodes to landmarks.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use super::table::{integer, malformed, parse_timed};
use super::{Dropped, Mrclam, RangeBearing, RobotData, TimedPose, VelocityCommand, ROBOTS};
use crate::dataset::{check_magnitude, DatasetError};
use crate::text::{read as read_text, TextError};

impl Mrclam {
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

    /// Parses one robot's three tables from `(path, text)` pairs.
    pub(super) fn parse_robot(
        &self,
        robot: u32,
        groundtruth: (&Path, &str),
        odometry: (&Path, &str),
        measurements: (&Path, &str),
    ) -> Result<RobotData, DatasetError> {
        let groundtruth = parse_groundtruth(groundtruth.0, groundtruth.1)?;
        let odometry = parse_commands(odometry.0, odometry.1)?;
        let (measurements, dropped) = self.parse_detections(measurements.0, measurements.1)?;
        Ok(RobotData {
            robot,
            groundtruth,
            odometry,
            measurements,
            dropped,
        })
    }

    /// `RobotN_Measurement.dat`: the detections of landmarks, each barcode mapped to its
    /// subject; detections of robots and of unknown barcodes are counted and left out.
    fn parse_detections(
        &self,
        path: &Path,
        text: &str,
    ) -> Result<(Vec<RangeBearing>, Dropped), DatasetError> {
        let subject_of: HashMap<u32, u32> = self
            .barcodes
            .iter()
            .map(|b| (b.barcode, b.subject))
            .collect();
        let landmarks: HashSet<u32> = self.landmarks.iter().map(|l| l.subject).collect();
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
        Ok((kept, dropped))
    }
}

/// `RobotN_Groundtruth.dat`: the Vicon poses, at least one, at positions the estimator can
/// hold.
fn parse_groundtruth(path: &Path, text: &str) -> Result<Vec<TimedPose>, DatasetError> {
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
    Ok(poses)
}

/// `RobotN_Odometry.dat`: the velocity commands, at least one, at speeds the estimator can
/// hold.
fn parse_commands(path: &Path, text: &str) -> Result<Vec<VelocityCommand>, DatasetError> {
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
    Ok(commands)
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::*;
    use super::super::table::parse_table;
    use super::*;
    use crate::dataset::assert_line_error;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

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
}
