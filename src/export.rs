//! Trajectory and graph interchange: TUM and g2o.
//!
//! # TUM trajectories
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
//!
//! # g2o graphs
//!
//! A 2D landmark graph in the g2o text format (`types_slam2d`). Poses and landmarks share one
//! vertex id space:
//!
//! ```text
//! VERTEX_SE2  id x y theta
//! VERTEX_XY   id x y
//! FIX         id [id ...]
//! EDGE_SE2    i j dx dy dtheta  I11 I12 I13 I22 I23 I33
//! EDGE_SE2_XY i j x y           I11 I12 I22
//! ```
//!
//! * `EDGE_SE2 i j` measures pose `j` in the frame of pose `i`:
//!   `delta = x_i⁻¹ ∘ x_j` = [`Pose2::between`]`(x_i, x_j)`, i.e. `Rᵢᵀ(tⱼ − tᵢ)` and
//!   `θⱼ − θᵢ`.
//! * `EDGE_SE2_XY i j` measures landmark `j` in the frame of pose `i`: `R(θᵢ)ᵀ(l_j − tᵢ)`.
//! * The trailing numbers of an edge are its *information* matrix (inverse covariance of the
//!   measurement), given as the upper triangle in row-major order; the lower triangle is implied
//!   by symmetry.
//!
//! Headings (vertex `theta`, edge `dtheta`) are wrapped into (−π, π] on reading. The writers
//! print every number with Rust's shortest round-trip `f64` formatting, so writing and reading
//! back reproduces a graph exactly. The parsers are strict: an unknown tag, a wrong number of
//! fields, a non-finite or malformed number, or an id that is not a non-negative integer is an
//! error naming the file, the line and what was expected. [`Graph::validate`] adds the
//! structural checks that a line-by-line parser cannot make.

use crate::geometry::{wrap_angle, Pose2};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::collections::HashMap;
use std::io::{self, Write};
use std::path::{Path, PathBuf};

/// A file in one of the interchange formats could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// A line does not follow the format.
    #[error("{path}:{line}: {message}")]
    Malformed {
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        message: String,
    },
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

// ---------------------------------------------------------------------------------------------
// Line-level parsing helpers shared by both formats.

/// Longest token quoted verbatim in an error message.
const MAX_QUOTED_CHARS: usize = 40;

/// Quotes a token for an error message, shortening very long ones.
fn quote(token: &str) -> String {
    if token.chars().count() <= MAX_QUOTED_CHARS {
        format!("`{token}`")
    } else {
        let head: String = token.chars().take(MAX_QUOTED_CHARS).collect();
        format!("`{head}…`")
    }
}

/// The fields of one data line (after its tag, if any), with what is needed to report errors.
struct Record<'a> {
    path: &'a Path,
    line: usize,
    /// What the line is, for messages: a g2o tag or "TUM pose".
    kind: &'a str,
    fields: Vec<&'a str>,
}

impl Record<'_> {
    fn error(&self, message: impl Into<String>) -> FormatError {
        FormatError::Malformed {
            path: self.path.to_path_buf(),
            line: self.line,
            message: message.into(),
        }
    }

    /// Requires exactly `names.len()` fields.
    fn expect_fields(&self, names: &[&str]) -> Result<(), FormatError> {
        if self.fields.len() == names.len() {
            Ok(())
        } else {
            Err(self.error(format!(
                "{} expects {} fields ({}), found {}",
                self.kind,
                names.len(),
                names.join(" "),
                self.fields.len()
            )))
        }
    }

    /// Field `index` (0-based) as a finite number.
    fn number(&self, index: usize, name: &str) -> Result<f64, FormatError> {
        let token = self.fields[index];
        match token.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(self.error(format!(
                "{} field {} (`{name}`) must be a finite number, found {}",
                self.kind,
                index + 1,
                quote(token)
            ))),
            Err(_) => Err(self.error(format!(
                "{} field {} (`{name}`) must be a number, found {}",
                self.kind,
                index + 1,
                quote(token)
            ))),
        }
    }

    /// Field `index` (0-based) as a vertex id: a non-negative integer.
    fn id(&self, index: usize, name: &str) -> Result<usize, FormatError> {
        let token = self.fields[index];
        let digits = token.strip_prefix('+').unwrap_or(token);
        if !digits.is_empty() && digits.bytes().all(|b| b.is_ascii_digit()) {
            return digits.parse::<usize>().map_err(|_| {
                self.error(format!(
                    "{} field {} (`{name}`): vertex id {} is too large",
                    self.kind,
                    index + 1,
                    quote(token)
                ))
            });
        }
        let negative = token
            .strip_prefix('-')
            .is_some_and(|rest| rest.parse::<f64>().is_ok());
        let what = if negative {
            "negative"
        } else {
            "not an integer"
        };
        Err(self.error(format!(
            "{} field {} (`{name}`) must be a non-negative integer vertex id, found {} ({what})",
            self.kind,
            index + 1,
            quote(token)
        )))
    }
}

/// The data lines of `text`: 1-based line number and whitespace-separated tokens, skipping
/// blank lines and lines whose first non-blank character is `#`.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, Vec<&str>)> {
    text.lines().enumerate().filter_map(|(k, line)| {
        let trimmed = line.trim_start();
        if trimmed.is_empty() || trimmed.starts_with('#') {
            None
        } else {
            Some((k + 1, trimmed.split_whitespace().collect()))
        }
    })
}

fn read_text(path: &Path) -> Result<String, FormatError> {
    std::fs::read_to_string(path).map_err(|source| FormatError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn non_finite(what: String) -> io::Error {
    io::Error::new(
        io::ErrorKind::InvalidInput,
        format!("{what} has a non-finite value and cannot be exported"),
    )
}

// ---------------------------------------------------------------------------------------------
// TUM.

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
pub fn parse_tum(path: &Path, text: &str) -> Result<Vec<(f64, Pose2)>, FormatError> {
    const NAMES: [&str; 8] = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"];
    let mut poses = Vec::new();
    for (line, fields) in data_lines(text) {
        let record = Record {
            path,
            line,
            kind: "TUM pose",
            fields,
        };
        record.expect_fields(&NAMES)?;
        let mut v = [0.0; 8];
        for (k, (slot, name)) in v.iter_mut().zip(NAMES).enumerate() {
            *slot = record.number(k, name)?;
        }
        let theta = quaternion_to_yaw([v[4], v[5], v[6], v[7]]);
        if !theta.is_finite() {
            return Err(record.error("TUM pose quaternion (qx qy qz qw) must not be zero"));
        }
        poses.push((v[0], Pose2::new(v[1], v[2], theta)));
    }
    Ok(poses)
}

/// Reads and parses a TUM trajectory file.
pub fn load_tum(path: &Path) -> Result<Vec<(f64, Pose2)>, FormatError> {
    parse_tum(path, &read_text(path)?)
}

// ---------------------------------------------------------------------------------------------
// g2o.

/// A 2D landmark graph as g2o stores it (ids are g2o vertex ids; poses and landmarks share one
/// id space).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Graph {
    /// `VERTEX_SE2 id x y theta`.
    pub poses: Vec<(usize, Pose2)>,
    /// `VERTEX_XY id x y`.
    pub landmarks: Vec<(usize, Vector2<f64>)>,
    /// `FIX id`: vertices held constant by the optimiser.
    pub fixed: Vec<usize>,
    /// `EDGE_SE2 i j dx dy dtheta I11 I12 I13 I22 I23 I33`.
    pub odometry: Vec<OdometryEdge>,
    /// `EDGE_SE2_XY i j x y I11 I12 I22`.
    pub observations: Vec<ObservationEdge>,
}

/// `EDGE_SE2`: pose `to` measured in the frame of pose `from`, `delta = between(x_from, x_to)`.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryEdge {
    pub from: usize,
    pub to: usize,
    /// `(dx, dy, dθ)`.
    pub delta: Vector3<f64>,
    /// Inverse covariance of `delta` (symmetric positive definite).
    pub information: Matrix3<f64>,
}

/// `EDGE_SE2_XY`: landmark `landmark` measured in the frame of pose `pose`, `R(θ)ᵀ(l − t)`.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationEdge {
    pub pose: usize,
    pub landmark: usize,
    pub xy: Vector2<f64>,
    /// Inverse covariance of `xy` (symmetric positive definite).
    pub information: Matrix2<f64>,
}

const VERTEX_SE2: &str = "VERTEX_SE2";
const VERTEX_XY: &str = "VERTEX_XY";
const FIX: &str = "FIX";
const EDGE_SE2: &str = "EDGE_SE2";
const EDGE_SE2_XY: &str = "EDGE_SE2_XY";

const VERTEX_SE2_FIELDS: [&str; 4] = ["id", "x", "y", "theta"];
const VERTEX_XY_FIELDS: [&str; 3] = ["id", "x", "y"];
const EDGE_SE2_FIELDS: [&str; 11] = [
    "i", "j", "dx", "dy", "dtheta", "I11", "I12", "I13", "I22", "I23", "I33",
];
const EDGE_SE2_XY_FIELDS: [&str; 7] = ["i", "j", "x", "y", "I11", "I12", "I22"];

/// Checks that every entry of a matrix or vector is finite.
fn all_finite<'a>(values: impl IntoIterator<Item = &'a f64>) -> bool {
    values.into_iter().all(|v| v.is_finite())
}

/// Why a square information matrix is unusable, if it is.
fn information_problem<const N: usize>(m: &nalgebra::SMatrix<f64, N, N>) -> Option<&'static str> {
    if !all_finite(m.iter()) {
        return Some("has a non-finite entry");
    }
    let scale = m.amax();
    for i in 0..N {
        for j in i + 1..N {
            if (m[(i, j)] - m[(j, i)]).abs() > 1e-9 * scale {
                return Some("is not symmetric");
            }
        }
    }
    if m.cholesky().is_none() {
        return Some("is not positive definite");
    }
    None
}

impl Graph {
    /// Writes the graph in the g2o format: pose vertices, landmark vertices, `FIX` lines,
    /// odometry edges, observation edges, each in stored order.
    ///
    /// Numbers use the shortest representation that reads back to the same `f64`, so
    /// [`Graph::parse_g2o`] reproduces the graph exactly (only the upper triangle of each
    /// information matrix is written). A non-finite value is an
    /// [`io::ErrorKind::InvalidInput`] error. Each line is a separate write, so pass a buffered
    /// writer.
    pub fn write_g2o(&self, out: &mut impl Write) -> io::Result<()> {
        for (id, p) in &self.poses {
            if !p.is_finite() {
                return Err(non_finite(format!("{VERTEX_SE2} {id}")));
            }
            writeln!(out, "{VERTEX_SE2} {id} {} {} {}", p.x, p.y, p.theta)?;
        }
        for (id, l) in &self.landmarks {
            if !all_finite(l.iter()) {
                return Err(non_finite(format!("{VERTEX_XY} {id}")));
            }
            writeln!(out, "{VERTEX_XY} {id} {} {}", l.x, l.y)?;
        }
        for id in &self.fixed {
            writeln!(out, "{FIX} {id}")?;
        }
        for e in &self.odometry {
            let (d, m) = (&e.delta, &e.information);
            if !(all_finite(d.iter()) && all_finite(m.iter())) {
                return Err(non_finite(format!("{EDGE_SE2} {} {}", e.from, e.to)));
            }
            writeln!(
                out,
                "{EDGE_SE2} {} {} {} {} {} {} {} {} {} {} {}",
                e.from,
                e.to,
                d.x,
                d.y,
                d.z,
                m[(0, 0)],
                m[(0, 1)],
                m[(0, 2)],
                m[(1, 1)],
                m[(1, 2)],
                m[(2, 2)]
            )?;
        }
        for e in &self.observations {
            let (z, m) = (&e.xy, &e.information);
            if !(all_finite(z.iter()) && all_finite(m.iter())) {
                return Err(non_finite(format!(
                    "{EDGE_SE2_XY} {} {}",
                    e.pose, e.landmark
                )));
            }
            writeln!(
                out,
                "{EDGE_SE2_XY} {} {} {} {} {} {} {}",
                e.pose,
                e.landmark,
                z.x,
                z.y,
                m[(0, 0)],
                m[(0, 1)],
                m[(1, 1)]
            )?;
        }
        Ok(())
    }

    /// Parses a 2D landmark graph in the g2o format; `path` is only used in error messages.
    ///
    /// Only the tags of the module documentation are accepted; blank lines and `#` comments are
    /// skipped. This checks each line on its own; call [`Graph::validate`] for the structure.
    pub fn parse_g2o(path: &Path, text: &str) -> Result<Graph, FormatError> {
        let mut graph = Graph::default();
        for (line, tokens) in data_lines(text) {
            let Some((&tag, fields)) = tokens.split_first() else {
                continue; // `data_lines` never yields an empty token list.
            };
            let record = Record {
                path,
                line,
                kind: tag,
                fields: fields.to_vec(),
            };
            match tag {
                VERTEX_SE2 => {
                    record.expect_fields(&VERTEX_SE2_FIELDS)?;
                    let id = record.id(0, "id")?;
                    let x = record.number(1, "x")?;
                    let y = record.number(2, "y")?;
                    let theta = wrap_angle(record.number(3, "theta")?);
                    graph.poses.push((id, Pose2::new(x, y, theta)));
                }
                VERTEX_XY => {
                    record.expect_fields(&VERTEX_XY_FIELDS)?;
                    let id = record.id(0, "id")?;
                    let xy = Vector2::new(record.number(1, "x")?, record.number(2, "y")?);
                    graph.landmarks.push((id, xy));
                }
                FIX => {
                    if record.fields.is_empty() {
                        return Err(record.error("FIX expects at least one vertex id (FIX id ...)"));
                    }
                    for k in 0..record.fields.len() {
                        graph.fixed.push(record.id(k, "id")?);
                    }
                }
                EDGE_SE2 => {
                    record.expect_fields(&EDGE_SE2_FIELDS)?;
                    let from = record.id(0, "i")?;
                    let to = record.id(1, "j")?;
                    let mut v = [0.0; 9];
                    for (k, slot) in v.iter_mut().enumerate() {
                        *slot = record.number(k + 2, EDGE_SE2_FIELDS[k + 2])?;
                    }
                    let [dx, dy, dth, i11, i12, i13, i22, i23, i33] = v;
                    graph.odometry.push(OdometryEdge {
                        from,
                        to,
                        delta: Vector3::new(dx, dy, wrap_angle(dth)),
                        information: Matrix3::new(i11, i12, i13, i12, i22, i23, i13, i23, i33),
                    });
                }
                EDGE_SE2_XY => {
                    record.expect_fields(&EDGE_SE2_XY_FIELDS)?;
                    let pose = record.id(0, "i")?;
                    let landmark = record.id(1, "j")?;
                    let mut v = [0.0; 5];
                    for (k, slot) in v.iter_mut().enumerate() {
                        *slot = record.number(k + 2, EDGE_SE2_XY_FIELDS[k + 2])?;
                    }
                    let [x, y, i11, i12, i22] = v;
                    graph.observations.push(ObservationEdge {
                        pose,
                        landmark,
                        xy: Vector2::new(x, y),
                        information: Matrix2::new(i11, i12, i12, i22),
                    });
                }
                _ => {
                    return Err(record.error(format!(
                        "unknown tag {}; expected one of {VERTEX_SE2}, {VERTEX_XY}, {FIX}, \
                         {EDGE_SE2}, {EDGE_SE2_XY}",
                        quote(tag)
                    )));
                }
            }
        }
        Ok(graph)
    }

    /// Reads and parses a g2o file.
    pub fn load_g2o(path: &Path) -> Result<Graph, FormatError> {
        Graph::parse_g2o(path, &read_text(path)?)
    }

    /// Structural checks: vertex ids are unique across poses and landmarks, every `FIX` names a
    /// vertex, every edge joins existing vertices of the right kind (odometry: two distinct
    /// poses; observation: a pose and a landmark), all values are finite, and every
    /// information matrix is symmetric positive definite. The error names the first offending
    /// vertex or edge.
    pub fn validate(&self) -> Result<(), String> {
        #[derive(Clone, Copy, PartialEq)]
        enum Kind {
            Pose,
            Landmark,
        }
        let tag = |kind: Kind| match kind {
            Kind::Pose => VERTEX_SE2,
            Kind::Landmark => VERTEX_XY,
        };

        let mut kinds: HashMap<usize, Kind> = HashMap::new();
        let vertices = (self
            .poses
            .iter()
            .map(|(id, p)| (*id, Kind::Pose, p.is_finite())))
        .chain(
            self.landmarks
                .iter()
                .map(|(id, l)| (*id, Kind::Landmark, all_finite(l.iter()))),
        );
        for (id, kind, finite) in vertices {
            if !finite {
                return Err(format!("vertex {} {id} has a non-finite value", tag(kind)));
            }
            if let Some(previous) = kinds.insert(id, kind) {
                return Err(format!(
                    "vertex id {id} is used twice ({} and {})",
                    tag(previous),
                    tag(kind)
                ));
            }
        }

        for id in &self.fixed {
            if !kinds.contains_key(id) {
                return Err(format!("{FIX} {id}: vertex {id} does not exist"));
            }
        }

        let check_endpoint = |edge: &str, id: usize, expected: Kind| match kinds.get(&id) {
            None => Err(format!("{edge}: vertex {id} does not exist")),
            Some(&kind) if kind != expected => Err(format!(
                "{edge}: vertex {id} is a {}, expected a {}",
                tag(kind),
                tag(expected)
            )),
            Some(_) => Ok(()),
        };

        for (k, e) in self.odometry.iter().enumerate() {
            let edge = format!("odometry edge {k} ({EDGE_SE2} {} {})", e.from, e.to);
            check_endpoint(&edge, e.from, Kind::Pose)?;
            check_endpoint(&edge, e.to, Kind::Pose)?;
            if e.from == e.to {
                return Err(format!("{edge}: joins vertex {} to itself", e.from));
            }
            if !all_finite(e.delta.iter()) {
                return Err(format!("{edge}: measurement has a non-finite value"));
            }
            if let Some(problem) = information_problem(&e.information) {
                return Err(format!("{edge}: information matrix {problem}"));
            }
        }

        for (k, e) in self.observations.iter().enumerate() {
            let edge = format!(
                "observation edge {k} ({EDGE_SE2_XY} {} {})",
                e.pose, e.landmark
            );
            check_endpoint(&edge, e.pose, Kind::Pose)?;
            check_endpoint(&edge, e.landmark, Kind::Landmark)?;
            if !all_finite(e.xy.iter()) {
                return Err(format!("{edge}: measurement has a non-finite value"));
            }
            if let Some(problem) = information_problem(&e.information) {
                return Err(format!("{edge}: information matrix {problem}"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::observe;
    use std::f64::consts::PI;

    fn path() -> &'static Path {
        Path::new("test.txt")
    }

    /// Angular distance, robust to the ±π seam.
    fn angle_error(a: f64, b: f64) -> f64 {
        wrap_angle(a - b).abs()
    }

    /// A deterministic pseudo-random number in [-1, 1) with a full mantissa.
    fn noise(k: usize) -> f64 {
        let v = ((k as f64) * 12.9898 + 78.233).sin() * 43758.5453;
        2.0 * (v - v.floor()) - 1.0
    }

    fn malformed_line(err: FormatError) -> (usize, String) {
        match err {
            FormatError::Malformed { line, message, .. } => (line, message),
            FormatError::Io { .. } => panic!("expected a malformed-line error, got {err}"),
        }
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
            ("0 0 0 0 0 0 1", "expects 8 fields"),
            ("0 0 0 0 0 0 0 1 9", "expects 8 fields"),
            ("0 nan 0 0 0 0 0 1", "finite"),
            ("0 0 1e400 0 0 0 0 1", "finite"),
            ("0 0 0 0 0 0 0 inf", "finite"),
            ("0 0 0 zero 0 0 0 1", "must be a number"),
            ("0 0 0 0 0 0 0 0", "must not be zero"),
            ("0,0 0 0 0 0 0 0 1", "must be a number"),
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
    fn sample_graph() -> Graph {
        let mut graph = Graph::default();
        let mut next_id = 0;
        let mut seed = 0;
        let mut rnd = || {
            seed += 1;
            noise(seed)
        };
        let mut landmark_ids = Vec::new();
        for k in 0..30 {
            if k % 3 == 2 {
                let l = Vector2::new(20.0 * rnd(), 20.0 * rnd());
                graph.landmarks.push((next_id, l));
                landmark_ids.push(next_id);
            } else {
                let p = Pose2::new(10.0 * rnd(), 10.0 * rnd(), wrap_angle(4.0 * rnd()));
                graph.poses.push((next_id, p));
            }
            next_id += 1;
        }
        graph
            .landmarks
            .push((next_id, Vector2::new(1e300, -1e-300)));
        graph
            .poses
            .push((next_id + 1, Pose2::new(5e-324, -0.0, PI)));
        graph
            .poses
            .push((1_000_000_007, Pose2::new(0.1, 0.2, -3.0)));
        graph.fixed = vec![graph.poses[0].0, graph.poses[1].0];

        for w in graph.poses.windows(2) {
            let ((i, pi), (j, pj)) = (w[0], w[1]);
            let a = Matrix3::from_fn(|_, _| rnd());
            graph.odometry.push(OdometryEdge {
                from: i,
                to: j,
                delta: pi.between(&pj) + Vector3::new(0.01 * rnd(), 0.01 * rnd(), 0.0),
                information: a * a.transpose() * 100.0 + Matrix3::identity(),
            });
        }
        for (k, (pose, p)) in graph.poses.iter().enumerate() {
            for m in 0..3 {
                let (landmark, l) = graph.landmarks[(k + 2 * m) % graph.landmarks.len()];
                let a = Matrix2::from_fn(|_, _| rnd());
                graph.observations.push(ObservationEdge {
                    pose: *pose,
                    landmark,
                    xy: observe(p, &l) + Vector2::new(0.1 * rnd(), 0.1 * rnd()),
                    information: a * a.transpose() + Matrix2::identity() * 1e-3,
                });
            }
        }
        graph
    }

    fn g2o_text(graph: &Graph) -> String {
        let mut buf = Vec::new();
        graph.write_g2o(&mut buf).unwrap();
        String::from_utf8(buf).unwrap()
    }

    #[test]
    fn g2o_round_trip_is_exact() {
        let graph = sample_graph();
        graph.validate().unwrap();
        let text = g2o_text(&graph);
        let back = Graph::parse_g2o(path(), &text).unwrap();
        assert_eq!(back, graph);
        // Bit-exact, not just numerically equal (PartialEq treats −0 and 0 as equal).
        let tiny = back.poses[back.poses.len() - 2].1;
        assert_eq!(tiny.x.to_bits(), (5e-324f64).to_bits());
        assert!(tiny.y.is_sign_negative());
        assert_eq!(g2o_text(&back), text);
    }

    #[test]
    fn g2o_parses_comments_blank_lines_and_multi_id_fix() {
        let text = "# a graph\n\nVERTEX_SE2 0 0 0 0\n  # indented comment\n\
                    VERTEX_SE2 +1 1 0 7.0\r\nVERTEX_XY 2 1 1\nFIX 0 1\n\
                    EDGE_SE2 0 1 1 0 0.5 10 0 0 10 0 100\n\
                    EDGE_SE2_XY 1 2 0 1 5 1 5\n";
        let graph = Graph::parse_g2o(path(), text).unwrap();
        assert_eq!(graph.fixed, vec![0, 1]);
        assert_eq!(graph.poses[1].0, 1);
        assert_eq!(graph.poses[1].1.theta, wrap_angle(7.0));
        let info = graph.odometry[0].information;
        assert_eq!(
            info,
            Matrix3::new(10.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 100.0)
        );
        assert_eq!(
            graph.observations[0].information,
            Matrix2::new(5.0, 1.0, 1.0, 5.0)
        );
        graph.validate().unwrap();
    }

    #[test]
    fn g2o_malformed_lines_name_their_line() {
        let cases = [
            ("VERTEX_SE3 0 0 0 0", "unknown tag `VERTEX_SE3`"),
            ("vertex_se2 0 0 0 0", "unknown tag"),
            (
                "VERTEX_SE2 3 0 0",
                "VERTEX_SE2 expects 4 fields (id x y theta), found 3",
            ),
            ("VERTEX_XY 3 0 0 0", "VERTEX_XY expects 3 fields"),
            ("EDGE_SE2 0 1 0 0 0 1 0 0 1 0", "EDGE_SE2 expects 11 fields"),
            ("EDGE_SE2_XY 0 1 0 0 1 0", "EDGE_SE2_XY expects 7 fields"),
            ("FIX", "FIX expects at least one vertex id"),
            (
                "VERTEX_SE2 3 nan 0 0",
                "field 2 (`x`) must be a finite number, found `nan`",
            ),
            (
                "VERTEX_XY 3 0 1e400",
                "field 3 (`y`) must be a finite number",
            ),
            (
                "EDGE_SE2 0 1 0 0 0 1 0 0 1 0 -inf",
                "(`I33`) must be a finite number",
            ),
            (
                "EDGE_SE2_XY 0 1 0 0 1 x 1",
                "(`I12`) must be a number, found `x`",
            ),
            ("VERTEX_SE2 -3 0 0 0", "found `-3` (negative)"),
            ("VERTEX_XY 1.5 0 0", "found `1.5` (not an integer)"),
            (
                "EDGE_SE2_XY 0 1e3 0 0 1 0 1",
                "(`j`) must be a non-negative integer",
            ),
            ("FIX 0 -1", "found `-1` (negative)"),
            ("FIX 99999999999999999999999", "too large"),
            (
                "EDGE_SE2 0 one 0 0 0 1 0 0 1 0 1",
                "(`j`) must be a non-negative integer",
            ),
        ];
        let prefix = "# header\nVERTEX_SE2 0 0 0 0\n\nVERTEX_SE2 1 1 0 0\n";
        for (bad, expected) in cases {
            let text = format!("{prefix}{bad}\nVERTEX_XY 2 0 0\n");
            let err = Graph::parse_g2o(path(), &text).unwrap_err();
            let display = err.to_string();
            let (line, message) = malformed_line(err);
            assert_eq!(line, 5, "{bad}: {message}");
            assert!(message.contains(expected), "{bad}: {message}");
            assert!(display.starts_with("test.txt:5: "), "{display}");
        }
    }

    #[test]
    fn load_reports_missing_files() {
        let missing = Path::new("/nonexistent/swslam/graph.g2o");
        let err = Graph::load_g2o(missing).unwrap_err();
        assert!(matches!(err, FormatError::Io { .. }));
        assert!(err
            .to_string()
            .starts_with("/nonexistent/swslam/graph.g2o: "));
        assert!(matches!(load_tum(missing), Err(FormatError::Io { .. })));
    }

    #[test]
    fn load_reads_written_files() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("graph.g2o");
        let graph = sample_graph();
        std::fs::write(&file, g2o_text(&graph)).unwrap();
        assert_eq!(Graph::load_g2o(&file).unwrap(), graph);
    }

    fn small_graph() -> Graph {
        Graph::parse_g2o(
            path(),
            "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_XY 2 1 1\nFIX 0\n\
             EDGE_SE2 0 1 1 0 0 10 0 0 10 0 100\nEDGE_SE2_XY 1 2 0 1 5 1 5\n",
        )
        .unwrap()
    }

    fn assert_invalid(graph: &Graph, expected: &[&str]) {
        let message = graph.validate().unwrap_err();
        for part in expected {
            assert!(message.contains(part), "`{message}` lacks `{part}`");
        }
    }

    #[test]
    fn validate_catches_structural_errors() {
        let good = small_graph();
        good.validate().unwrap();

        let mut g = good.clone();
        g.odometry[0].to = 7;
        assert_invalid(
            &g,
            &["odometry edge 0", "EDGE_SE2 0 7", "vertex 7 does not exist"],
        );

        let mut g = good.clone();
        g.observations[0].landmark = 9;
        assert_invalid(
            &g,
            &["observation edge 0", "EDGE_SE2_XY 1 9", "does not exist"],
        );

        let mut g = good.clone();
        g.observations[0].landmark = 0;
        assert_invalid(
            &g,
            &[
                "EDGE_SE2_XY 1 0",
                "vertex 0 is a VERTEX_SE2, expected a VERTEX_XY",
            ],
        );

        let mut g = good.clone();
        g.odometry[0].from = 2;
        assert_invalid(
            &g,
            &[
                "EDGE_SE2 2 1",
                "vertex 2 is a VERTEX_XY, expected a VERTEX_SE2",
            ],
        );

        let mut g = good.clone();
        g.odometry[0].to = 0;
        assert_invalid(&g, &["EDGE_SE2 0 0", "itself"]);

        let mut g = good.clone();
        g.landmarks[0].0 = 1;
        assert_invalid(
            &g,
            &["vertex id 1 is used twice (VERTEX_SE2 and VERTEX_XY)"],
        );

        let mut g = good.clone();
        g.fixed.push(5);
        assert_invalid(&g, &["FIX 5", "does not exist"]);

        let mut g = good.clone();
        g.poses[1].1.y = f64::NAN;
        assert_invalid(&g, &["VERTEX_SE2 1", "non-finite"]);
    }

    #[test]
    fn validate_catches_bad_information() {
        let good = small_graph();

        // Indefinite (eigenvalues 3 and −1).
        let mut g = good.clone();
        g.observations[0].information = Matrix2::new(1.0, 2.0, 2.0, 1.0);
        assert_invalid(&g, &["observation edge 0", "not positive definite"]);

        // Positive semi-definite only.
        let mut g = good.clone();
        g.odometry[0].information = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, 0.0));
        assert_invalid(
            &g,
            &["odometry edge 0 (EDGE_SE2 0 1)", "not positive definite"],
        );

        let mut g = good.clone();
        g.odometry[0].information[(0, 0)] = -1.0;
        assert_invalid(&g, &["odometry edge 0", "not positive definite"]);

        let mut g = good.clone();
        g.odometry[0].information[(0, 2)] = 0.5;
        assert_invalid(&g, &["odometry edge 0", "not symmetric"]);

        let mut g = good.clone();
        g.observations[0].information[(1, 1)] = f64::INFINITY;
        assert_invalid(&g, &["observation edge 0", "non-finite"]);

        // The same problem read from a file.
        let text =
            g2o_text(&good).replace("EDGE_SE2_XY 1 2 0 1 5 1 5", "EDGE_SE2_XY 1 2 0 1 1 2 1");
        let parsed = Graph::parse_g2o(path(), &text).unwrap();
        assert_invalid(&parsed, &["EDGE_SE2_XY 1 2", "not positive definite"]);
    }

    #[test]
    fn write_g2o_rejects_non_finite_values() {
        let mut g = small_graph();
        g.odometry[0].delta.z = f64::NAN;
        let err = g.write_g2o(&mut Vec::new()).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert!(err.to_string().contains("EDGE_SE2 0 1"));
    }

    /// Every way of corrupting one line: truncation at each byte, and each token replaced.
    fn corruptions(text: &str) -> Vec<String> {
        const REPLACEMENTS: [&str; 12] = [
            "nan", "NaN", "inf", "-inf", "1e400", "-3", "1.5", "abc", "", "é", "\0", "1 2",
        ];
        let lines: Vec<&str> = text.lines().collect();
        let rebuild = |k: usize, replacement: &str| {
            let mut out = lines.clone();
            out[k] = replacement;
            out.join("\n")
        };
        let mut variants = Vec::new();
        for (k, line) in lines.iter().enumerate() {
            for (cut, _) in line.char_indices() {
                variants.push(rebuild(k, &line[..cut]));
            }
            let tokens: Vec<&str> = line.split_whitespace().collect();
            for t in 0..tokens.len() {
                for replacement in REPLACEMENTS {
                    let mut changed = tokens.clone();
                    changed[t] = replacement;
                    variants.push(rebuild(k, &changed.join(" ")));
                }
                let mut dropped = tokens.clone();
                dropped.remove(t);
                variants.push(rebuild(k, &dropped.join(" ")));
            }
        }
        // Cut the whole file at every byte as well.
        variants.extend(text.char_indices().map(|(cut, _)| text[..cut].to_string()));
        variants
    }

    #[test]
    fn g2o_parser_never_panics_on_corrupted_input() {
        let text = g2o_text(&small_graph())
            + &g2o_text(&sample_graph())
                .lines()
                .take(12)
                .collect::<Vec<_>>()
                .join("\n");
        let mut errors = 0;
        for variant in corruptions(&text) {
            match Graph::parse_g2o(path(), &variant) {
                Ok(graph) => {
                    // Whatever parses writes back and re-parses identically; validate runs.
                    let _ = graph.validate();
                    let again = Graph::parse_g2o(path(), &g2o_text(&graph)).unwrap();
                    assert_eq!(again, graph);
                }
                Err(err) => {
                    let (line, message) = malformed_line(err);
                    assert!(
                        line >= 1 && line <= variant.lines().count(),
                        "{line}: {message}"
                    );
                    errors += 1;
                }
            }
        }
        assert!(errors > 100, "only {errors} corruptions were rejected");
    }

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
