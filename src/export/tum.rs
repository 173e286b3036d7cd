//! TUM trajectories.
//!
//! The TUM RGB-D trajectory format, as read by `evo_ape tum` / `evo_rpe tum`, stores one pose
//! per line as eight whitespace-separated numbers:
//!
//! ```text
//! # timestamp x y z qx qy qz qw
//! 0 1.5 -0.25 0 0 0 0.479425538604203 0.8775825618903728
//! ```
//!
//! A planar pose `(x, y, θ)` is written with `z = 0` and its heading as the unit quaternion of
//! the rotation by `θ` about the z axis, `(qx, qy, qz, qw) = (0, 0, sin(θ/2), cos(θ/2))`
//! ([`yaw_to_quaternion`]). Reading accepts any non-zero quaternion and keeps its yaw, the
//! heading of the rotated x axis ([`quaternion_to_yaw`]); `z` is ignored. Lines starting with
//! `#` and blank lines are skipped.

use super::non_finite;
use crate::geometry::{wrap_angle, Pose2};
use crate::text::{self, Separator, TextError};
use std::io::{self, Write};
use std::path::Path;

/// The unit quaternion `[qx, qy, qz, qw]` of the rotation by `theta` about the z axis.
///
/// The angle is wrapped into (−π, π] first, so `qw ≥ 0` (the canonical sign).
pub fn yaw_to_quaternion(theta: f64) -> [f64; 4] {
    let (s, c) = (0.5 * wrap_angle(theta)).sin_cos();
    [0.0, 0.0, s, c]
}

/// The yaw of a rotation quaternion `[qx, qy, qz, qw]`: the heading, in (−π, π], of the rotated
/// x axis projected onto the xy plane.
///
/// The quaternion need not be normalised, and `q` and `−q` give the same yaw. Returns NaN for a
/// zero or non-finite quaternion.
pub fn quaternion_to_yaw(q: [f64; 4]) -> f64 {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !(norm.is_finite() && norm > 0.0) {
        return f64::NAN;
    }
    let [x, y, z, w] = q.map(|v| v / norm);
    // First column of the rotation matrix: (1 − 2(y² + z²), 2(xy + wz), 2(xz − wy)).
    let r00 = 1.0 - 2.0 * (y * y + z * z);
    let r10 = 2.0 * (x * y + w * z);
    wrap_angle(r10.atan2(r00))
}

/// Writes `(timestamp, pose)` pairs in the TUM format, with a `#` header line.
///
/// Numbers use the shortest representation that reads back to the same `f64`. A non-finite
/// timestamp or pose is an [`io::ErrorKind::InvalidInput`] error. Each line is a separate
/// write, so pass a buffered writer.
pub fn write_tum(out: &mut impl Write, poses: &[(f64, Pose2)]) -> io::Result<()> {
    writeln!(out, "# timestamp x y z qx qy qz qw")?;
    for (k, (t, p)) in poses.iter().enumerate() {
        if !(t.is_finite() && p.is_finite()) {
            return Err(non_finite(format!("TUM pose {k} (t = {t})")));
        }
        let [qx, qy, qz, qw] = yaw_to_quaternion(p.theta);
        writeln!(out, "{t} {} {} 0 {qx} {qy} {qz} {qw}", p.x, p.y)?;
    }
    Ok(())
}

/// Parses a TUM trajectory; `path` is only used in error messages.
///
/// Every line that is neither blank nor a `#` comment must hold exactly eight finite numbers
/// `t x y z qx qy qz qw` with a non-zero quaternion. The heading is the quaternion's yaw
/// ([`quaternion_to_yaw`]); `z` is ignored.
pub fn parse_tum(path: &Path, text: &str) -> Result<Vec<(f64, Pose2)>, TextError> {
    const NAMES: [&str; 8] = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"];
    let mut poses = Vec::new();
    for line in text::lines(path, text, Separator::Blanks) {
        line.expect_fields("TUM pose", &NAMES)?;
        let v = line.numbers::<8>(0, &NAMES)?;
        let theta = quaternion_to_yaw([v[4], v[5], v[6], v[7]]);
        if !theta.is_finite() {
            return Err(line.error("TUM pose quaternion (qx qy qz qw) must not be zero"));
        }
        poses.push((v[0], Pose2::new(v[1], v[2], theta)));
    }
    Ok(poses)
}

/// Reads and parses a TUM trajectory file.
pub fn load_tum(path: &Path) -> Result<Vec<(f64, Pose2)>, TextError> {
    parse_tum(path, &text::read(path)?)
}

#[cfg(test)]
mod tests {
    use super::super::testing::{corruptions, malformed_line, noise, path};
    use super::*;
    use std::f64::consts::PI;

    /// Angular distance, robust to the ±π seam.
    fn angle_error(a: f64, b: f64) -> f64 {
        wrap_angle(a - b).abs()
    }

    fn test_angles() -> Vec<f64> {
        let mut angles: Vec<f64> = (0..=400)
            .map(|k| -PI + k as f64 * (2.0 * PI / 400.0))
            .collect();
        angles.extend((0..200).map(|k| 3.0 * PI * noise(k)));
        for edge in [PI, -PI, 0.0, -0.0, PI / 2.0, -PI / 2.0] {
            for ulps in [1e-15, 1e-12, 1e-9, 1e-6] {
                angles.extend([edge, edge + ulps, edge - ulps]);
            }
        }
        angles.extend([
            f64::from_bits(PI.to_bits() - 1),
            f64::from_bits(PI.to_bits() + 1),
        ]);
        angles
    }

    #[test]
    fn quaternion_round_trip_recovers_yaw() {
        for theta in test_angles() {
            let q = yaw_to_quaternion(theta);
            let norm: f64 = q.iter().map(|v| v * v).sum();
            assert!((norm - 1.0).abs() < 1e-15, "θ = {theta}: |q|² = {norm}");
            assert!(q[3] >= 0.0, "θ = {theta}: qw = {} < 0", q[3]);
            let back = quaternion_to_yaw(q);
            assert!(
                back > -PI && back <= PI,
                "θ = {theta} → {back} outside (−π, π]"
            );
            assert!(angle_error(back, theta) < 1e-15, "θ = {theta} → {back}");
        }
        assert_eq!(quaternion_to_yaw(yaw_to_quaternion(0.0)), 0.0);
        // The seam itself: −π and π are the same heading, reported as π.
        assert!(angle_error(quaternion_to_yaw(yaw_to_quaternion(-PI)), PI) < 1e-15);
        assert_eq!(quaternion_to_yaw([0.0, 0.0, 1.0, 0.0]), PI);
        assert_eq!(quaternion_to_yaw([0.0, 0.0, -1.0, 0.0]), PI);
    }

    #[test]
    fn quaternion_to_yaw_ignores_scale_and_sign() {
        for theta in test_angles() {
            let q = yaw_to_quaternion(theta);
            for scale in [-1.0, 3.7, -0.01, 1e-150, 1e150] {
                let back = quaternion_to_yaw(q.map(|v| v * scale));
                assert!(
                    angle_error(back, theta) < 1e-14,
                    "θ = {theta}, ×{scale} → {back}"
                );
            }
        }
        // A general rotation: yaw of 0.7 composed with a roll (about the rotated x axis) keeps
        // the heading of the x axis.
        let (s, c) = (0.35f64).sin_cos();
        let (sr, cr) = (0.4f64).sin_cos();
        // q_yaw ⊗ q_roll with q_yaw = (0, 0, s, c), q_roll = (sr, 0, 0, cr).
        let q = [c * sr, s * sr, s * cr, c * cr];
        assert!(angle_error(quaternion_to_yaw(q), 0.7) < 1e-15);
        assert!(quaternion_to_yaw([0.0; 4]).is_nan());
        assert!(quaternion_to_yaw([f64::NAN, 0.0, 0.0, 1.0]).is_nan());
        assert!(quaternion_to_yaw([f64::INFINITY, 0.0, 0.0, 1.0]).is_nan());
    }

    fn sample_trajectory() -> Vec<(f64, Pose2)> {
        let mut poses: Vec<(f64, Pose2)> = (0..100)
            .map(|k| {
                let t = 1.6e9 + k as f64 * 0.1 + 1e-7 * noise(3 * k);
                let theta = wrap_angle(PI * noise(3 * k + 1) * 1.01);
                (
                    t,
                    Pose2::new(50.0 * noise(3 * k + 2), noise(k + 1000), theta),
                )
            })
            .collect();
        poses.push((0.0, Pose2::new(-0.0, 1e-300, PI)));
        poses.push((1e300, Pose2::new(5e-324, -1e300, 0.0)));
        poses
    }

    #[test]
    fn tum_round_trip_is_exact_up_to_yaw_rounding() {
        let poses = sample_trajectory();
        let mut buf = Vec::new();
        write_tum(&mut buf, &poses).unwrap();
        let text = String::from_utf8(buf).unwrap();
        assert!(text.starts_with("# "));
        let back = parse_tum(path(), &text).unwrap();
        assert_eq!(back.len(), poses.len());
        for ((t0, p0), (t1, p1)) in poses.iter().zip(&back) {
            // Timestamps and positions are bit-exact; the heading goes through sin/cos/atan2.
            assert_eq!(t0.to_bits(), t1.to_bits());
            assert_eq!(p0.x, p1.x);
            assert_eq!(p0.y, p1.y);
            assert!(angle_error(p0.theta, p1.theta) < 1e-15, "{p0:?} vs {p1:?}");
        }
        // Writing what was read gives the same file: the representation is stable.
        let mut again = Vec::new();
        write_tum(&mut again, &back).unwrap();
        let back2 = parse_tum(path(), std::str::from_utf8(&again).unwrap()).unwrap();
        for (a, b) in back.iter().zip(&back2) {
            assert_eq!(a.0, b.0);
            assert_eq!((a.1.x, a.1.y), (b.1.x, b.1.y));
            assert!(angle_error(a.1.theta, b.1.theta) < 1e-15);
        }
    }

    #[test]
    fn tum_rejects_non_finite_output() {
        let mut buf = Vec::new();
        let err = write_tum(&mut buf, &[(f64::NAN, Pose2::new(0.0, 0.0, 0.0))]).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        let err = write_tum(&mut buf, &[(0.0, Pose2::new(0.0, f64::INFINITY, 0.0))]).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
    }

    #[test]
    fn tum_parses_evo_style_files() {
        let text = "# timestamp tx ty tz qx qy qz qw\n\n  \
                    1.0 2 3 0.5 0 0 0.7071067811865476 0.7071067811865476\r\n\
                    \t2.5  -1 -2 0 0 0 -2 0   \n";
        let poses = parse_tum(path(), text).unwrap();
        assert_eq!(poses.len(), 2);
        assert_eq!(poses[0].0, 1.0);
        assert_eq!((poses[0].1.x, poses[0].1.y), (2.0, 3.0));
        assert!(angle_error(poses[0].1.theta, PI / 2.0) < 1e-15);
        assert_eq!(poses[1].1.theta, PI);
        assert!(parse_tum(path(), "").unwrap().is_empty());
    }

    #[test]
    fn tum_malformed_lines_name_their_line() {
        let good = "0 0 0 0 0 0 0 1";
        let cases = [
            ("0 0 0 0 0 0 1", "TUM pose: expected 8 columns"),
            ("0 0 0 0 0 0 0 1 9", "TUM pose: expected 8 columns"),
            ("0 nan 0 0 0 0 0 1", "finite"),
            ("0 0 1e400 0 0 0 0 1", "finite"),
            ("0 0 0 0 0 0 0 inf", "finite"),
            ("0 0 0 zero 0 0 0 1", "column `z`: expected a number"),
            ("0 0 0 0 0 0 0 0", "must not be zero"),
            ("0,0 0 0 0 0 0 0 1", "column `t`: expected a number"),
        ];
        for (bad, expected) in cases {
            let text = format!("# header\n{good}\n\n{good}\n{bad}\n{good}\n");
            let err = parse_tum(path(), &text).unwrap_err();
            let display = err.to_string();
            let (line, message) = malformed_line(err);
            assert_eq!(line, 5, "{bad}: {message}");
            assert!(message.contains(expected), "{bad}: {message}");
            assert!(display.starts_with("test.txt:5: "), "{display}");
        }
    }

    /// A graph with interleaved pose and landmark ids, awkward values and PD information.

    #[test]
    fn tum_parser_never_panics_on_corrupted_input() {
        let mut buf = Vec::new();
        write_tum(&mut buf, &sample_trajectory()[..6]).unwrap();
        let text = String::from_utf8(buf).unwrap();
        let mut errors = 0;
        for variant in corruptions(&text) {
            match parse_tum(path(), &variant) {
                Ok(poses) => {
                    for (t, p) in &poses {
                        assert!(t.is_finite() && p.is_finite());
                        assert!(p.theta > -PI && p.theta <= PI);
                    }
                }
                Err(err) => {
                    let (line, _) = malformed_line(err);
                    assert!(line >= 1 && line <= variant.lines().count());
                    errors += 1;
                }
            }
        }
        assert!(errors > 100, "only {errors} corruptions were rejected");
    }
}
