//! g2o graphs.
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
//! * `EDGE_SE2 i j` measures pose `j` in the frame of pose `i`. Its error is g2o's,
//!   the pose of `delta⁻¹ (x_i⁻¹ x_j)`: the translation residual rotated into the
//!   measurement's frame, `R(δθ)ᵀ (Rᵢᵀ(tⱼ − tᵢ) − δt)` ([`OdometryResidual::G2o`]). A graph
//!   read from g2o keeps that convention, so it is minimised as g2o defines it; a graph in
//!   the `between ⊟ z` convention is written with its information converted, which is the
//!   same objective exactly ([`OdometryEdge::information_as`]).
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
//! structural checks that a line-by-line parser cannot make. types_slam2d has no
//! range-bearing edge, so a range-bearing graph is refused rather than written as
//! something it is not.

use super::non_finite;
use crate::geometry::{wrap_angle, Pose2, SensorModel};
use crate::graph::{all_finite, Graph, ObservationEdge, OdometryEdge, OdometryResidual};
use crate::text::{self, Separator, TextError};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::io::{self, Write};
use std::path::Path;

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

/// Writes the graph in the g2o format: pose vertices, landmark vertices, `FIX` lines,
/// odometry edges, observation edges, each in stored order.
///
/// Numbers use the shortest representation that reads back to the same `f64`, so
/// [`parse_g2o`] reproduces a graph read from g2o exactly (only the upper triangle of each
/// information matrix is written). Odometry information in the `between ⊟ z` convention is
/// converted to g2o's, so g2o minimises the same objective. A range-bearing graph, which
/// `EDGE_SE2_XY` cannot hold, and a non-finite value are [`io::ErrorKind::InvalidInput`]
/// errors. Each line is a separate write, so pass a buffered writer.
pub fn write_g2o(graph: &Graph, out: &mut impl Write) -> io::Result<()> {
    if graph.sensor != SensorModel::Xy {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "g2o's types_slam2d has no range-bearing edge (EDGE_SE2_XY holds x/y measurements); \
             only experiments with sensor.model = \"xy\" can be exported",
        ));
    }
    for (id, p) in &graph.poses {
        if !p.is_finite() {
            return Err(non_finite(format!("{VERTEX_SE2} {id}")));
        }
        writeln!(out, "{VERTEX_SE2} {id} {} {} {}", p.x, p.y, p.theta)?;
    }
    for (id, l) in &graph.landmarks {
        if !all_finite(l.iter()) {
            return Err(non_finite(format!("{VERTEX_XY} {id}")));
        }
        writeln!(out, "{VERTEX_XY} {id} {} {}", l.x, l.y)?;
    }
    for id in &graph.fixed {
        writeln!(out, "{FIX} {id}")?;
    }
    for e in &graph.odometry {
        let d = &e.delta;
        let m = e.information_as(graph.odometry_residual, OdometryResidual::G2o);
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
    for e in &graph.observations {
        let (z, m) = (&e.z, &e.information);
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
/// The graph keeps g2o's odometry error ([`OdometryResidual::G2o`]).
pub fn parse_g2o(path: &Path, text: &str) -> Result<Graph, TextError> {
    let mut graph = Graph {
        sensor: SensorModel::Xy,
        odometry_residual: OdometryResidual::G2o,
        ..Graph::default()
    };
    for line in text::lines(path, text, Separator::Blanks) {
        let Some((tag, record)) = line.split_tag() else {
            continue;
        };
        match tag {
            VERTEX_SE2 => {
                record.expect_fields(tag, &VERTEX_SE2_FIELDS)?;
                let id = record.id(0, "id")?;
                let [x, y, theta] = record.numbers::<3>(1, &VERTEX_SE2_FIELDS)?;
                graph.poses.push((id, Pose2::new(x, y, wrap_angle(theta))));
            }
            VERTEX_XY => {
                record.expect_fields(tag, &VERTEX_XY_FIELDS)?;
                let id = record.id(0, "id")?;
                let [x, y] = record.numbers::<2>(1, &VERTEX_XY_FIELDS)?;
                graph.landmarks.push((id, Vector2::new(x, y)));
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
                record.expect_fields(tag, &EDGE_SE2_FIELDS)?;
                let from = record.id(0, "i")?;
                let to = record.id(1, "j")?;
                let [dx, dy, dth, i11, i12, i13, i22, i23, i33] =
                    record.numbers::<9>(2, &EDGE_SE2_FIELDS)?;
                graph.odometry.push(OdometryEdge {
                    from,
                    to,
                    delta: Vector3::new(dx, dy, wrap_angle(dth)),
                    information: Matrix3::new(i11, i12, i13, i12, i22, i23, i13, i23, i33),
                });
            }
            EDGE_SE2_XY => {
                record.expect_fields(tag, &EDGE_SE2_XY_FIELDS)?;
                let pose = record.id(0, "i")?;
                let landmark = record.id(1, "j")?;
                let [x, y, i11, i12, i22] = record.numbers::<5>(2, &EDGE_SE2_XY_FIELDS)?;
                graph.observations.push(ObservationEdge {
                    pose,
                    landmark,
                    z: Vector2::new(x, y),
                    information: Matrix2::new(i11, i12, i12, i22),
                });
            }
            _ => {
                return Err(record.error(format!(
                    "unknown tag {}; expected one of {VERTEX_SE2}, {VERTEX_XY}, {FIX}, \
                     {EDGE_SE2}, {EDGE_SE2_XY}",
                    text::quote(tag)
                )));
            }
        }
    }
    Ok(graph)
}

/// Reads and parses a g2o file.
pub fn load_g2o(path: &Path) -> Result<Graph, TextError> {
    parse_g2o(path, &text::read(path)?)
}

#[cfg(test)]
mod tests {
    use super::super::testing::{corruptions, malformed_line, noise, path};
    use super::*;
    use crate::geometry::observe;
    use std::f64::consts::PI;

    /// A graph with interleaved pose and landmark ids, awkward values and PD information.
    fn sample_graph() -> Graph {
        let mut graph = Graph {
            odometry_residual: OdometryResidual::G2o,
            ..Graph::default()
        };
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
                    z: observe(p, &l) + Vector2::new(0.1 * rnd(), 0.1 * rnd()),
                    information: a * a.transpose() + Matrix2::identity() * 1e-3,
                });
            }
        }
        graph
    }

    fn g2o_text(graph: &Graph) -> String {
        let mut buf = Vec::new();
        write_g2o(graph, &mut buf).unwrap();
        String::from_utf8(buf).unwrap()
    }

    #[test]
    fn g2o_round_trip_is_exact() {
        let graph = sample_graph();
        graph.validate().unwrap();
        let text = g2o_text(&graph);
        let back = parse_g2o(path(), &text).unwrap();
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
        let graph = parse_g2o(path(), text).unwrap();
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
                "VERTEX_SE2: expected 4 columns (id x y theta), found 3",
            ),
            ("VERTEX_XY 3 0 0 0", "VERTEX_XY: expected 3 columns"),
            (
                "EDGE_SE2 0 1 0 0 0 1 0 0 1 0",
                "EDGE_SE2: expected 11 columns",
            ),
            ("EDGE_SE2_XY 0 1 0 0 1 0", "EDGE_SE2_XY: expected 7 columns"),
            ("FIX", "FIX expects at least one vertex id"),
            (
                "VERTEX_SE2 3 nan 0 0",
                "column `x`: expected a finite number, found NaN (`nan`)",
            ),
            (
                "VERTEX_XY 3 0 1e400",
                "column `y`: expected a finite number",
            ),
            (
                "EDGE_SE2 0 1 0 0 0 1 0 0 1 0 -inf",
                "column `I33`: expected a finite number",
            ),
            (
                "EDGE_SE2_XY 0 1 0 0 1 x 1",
                "column `I12`: expected a number, found `x`",
            ),
            ("VERTEX_SE2 -3 0 0 0", "found `-3` (negative)"),
            ("VERTEX_XY 1.5 0 0", "found `1.5` (not an integer)"),
            (
                "EDGE_SE2_XY 0 1e3 0 0 1 0 1",
                "column `j`: expected a non-negative integer id",
            ),
            ("FIX 0 -1", "found `-1` (negative)"),
            ("FIX 99999999999999999999999", "too large"),
            (
                "EDGE_SE2 0 one 0 0 0 1 0 0 1 0 1",
                "column `j`: expected a non-negative integer id",
            ),
        ];
        let prefix = "# header\nVERTEX_SE2 0 0 0 0\n\nVERTEX_SE2 1 1 0 0\n";
        for (bad, expected) in cases {
            let text = format!("{prefix}{bad}\nVERTEX_XY 2 0 0\n");
            let err = parse_g2o(path(), &text).unwrap_err();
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
        let err = load_g2o(missing).unwrap_err();
        assert!(matches!(err, TextError::Io { .. }));
        assert!(err
            .to_string()
            .starts_with("cannot read /nonexistent/swslam/graph.g2o: "));
    }

    #[test]
    fn load_reads_written_files() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("graph.g2o");
        let graph = sample_graph();
        std::fs::write(&file, g2o_text(&graph)).unwrap();
        assert_eq!(load_g2o(&file).unwrap(), graph);
    }

    fn small_graph() -> Graph {
        parse_g2o(
            path(),
            "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_XY 2 1 1\nFIX 0\n\
             EDGE_SE2 0 1 1 0 0 10 0 0 10 0 100\nEDGE_SE2_XY 1 2 0 1 5 1 5\n",
        )
        .unwrap()
    }

    #[test]
    fn bad_information_read_from_a_file_is_caught_by_validate() {
        let text = g2o_text(&small_graph())
            .replace("EDGE_SE2_XY 1 2 0 1 5 1 5", "EDGE_SE2_XY 1 2 0 1 1 2 1");
        let parsed = parse_g2o(path(), &text).unwrap();
        let message = parsed.validate().unwrap_err().0;
        assert!(
            message.contains("EDGE_SE2_XY 1 2") && message.contains("not positive definite"),
            "{message}"
        );
    }

    #[test]
    fn write_g2o_rejects_non_finite_values() {
        let mut g = small_graph();
        g.odometry[0].delta.z = f64::NAN;
        let err = write_g2o(&g, &mut Vec::new()).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert!(err.to_string().contains("EDGE_SE2 0 1"));
    }

    /// Every way of corrupting one line: truncation at each byte, and each token replaced.

    #[test]
    fn between_information_is_written_as_the_same_g2o_objective() {
        // A graph in the `between ⊟ z` convention with a rotated measurement and anisotropic
        // information: g2o's error with the written information has the same χ².
        let mut g = small_graph();
        g.odometry_residual = OdometryResidual::Between;
        g.odometry[0].delta = Vector3::new(0.9, 0.2, 0.7);
        g.odometry[0].information = Matrix3::from_diagonal(&Vector3::new(400.0, 2500.0, 900.0));
        let back = parse_g2o(path(), &g2o_text(&g)).unwrap();
        let (a, b) = (Pose2::new(0.1, -0.2, 0.3), Pose2::new(1.2, 0.4, 0.8));
        let d = a.between(&b);
        let z = g.odometry[0].delta;
        let e = Vector3::new(d.x - z.x, d.y - z.y, wrap_angle(d.z - z.z));
        let t = crate::geometry::rotation(z.z).transpose() * Vector2::new(e.x, e.y);
        let e_g2o = Vector3::new(t.x, t.y, e.z);
        let between = (e.transpose() * g.odometry[0].information * e)[0];
        let g2o = (e_g2o.transpose() * back.odometry[0].information * e_g2o)[0];
        assert!((between - g2o).abs() < 1e-9 * between, "{between} vs {g2o}");
        assert!((back.odometry[0].information - g.odometry[0].information).amax() > 1.0);
    }

    #[test]
    fn range_bearing_graphs_are_refused() {
        let mut g = small_graph();
        g.sensor = SensorModel::RangeBearing;
        let err = write_g2o(&g, &mut Vec::new()).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert!(err.to_string().contains("range-bearing"), "{err}");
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
            match parse_g2o(path(), &variant) {
                Ok(graph) => {
                    // Whatever parses writes back and re-parses identically; validate runs.
                    let _ = graph.validate();
                    let again = parse_g2o(path(), &g2o_text(&graph)).unwrap();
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
}
