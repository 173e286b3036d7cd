//! The measurement graph: poses and landmarks (vertices, with initial values) joined by
//! odometry and observation edges with information matrices. The batch solver minimises it,
//! datasets build it, and the interchange formats read and write it.
//!
//! Poses and landmarks share one vertex id space. An observation edge measures a landmark
//! from a pose with the graph's [`SensorModel`]; an odometry edge measures pose `j` in the
//! frame of pose `i`, with the error its source defines ([`OdometryResidual`]):
//!
//! ```text
//! Between:  e = between(xᵢ, xⱼ) ⊟ z   = (Rᵢᵀ(tⱼ − tᵢ) − z_t,             θⱼ − θᵢ − z_θ)
//! G2o:      e = log(z⁻¹ (xᵢ⁻¹ xⱼ))    = (R(z_θ)ᵀ (Rᵢᵀ(tⱼ − tᵢ) − z_t),   θⱼ − θᵢ − z_θ)
//! ```
//!
//! The two differ by the rotation `B = blockdiag(R(z_θ), 1)`: `e_between = B e_g2o`. `B`
//! depends on the measurement only, so an edge written in one convention is the same
//! objective in the other with the information `Ω_g2o = Bᵀ Ω_between B` — exactly, not to
//! first order ([`OdometryEdge::information_as`]).
//!
//! [`Graph::of_steps`] builds the graph of a source's steps from any initial values (the
//! front-end's estimates, dead reckoning): the same factors, with the same noise, as the
//! online estimator's full batch uses.

use crate::config::Config;
use crate::geometry::{rotation, Pose2, SensorModel};
use crate::step::Step;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::collections::{BTreeMap, HashMap};

/// How an odometry edge's error is defined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OdometryResidual {
    /// `between(xᵢ, xⱼ) ⊟ z`: the translation compared in pose `i`'s frame. iSAM's and
    /// Victoria Park's convention, and that of the estimator's own odometry factors.
    #[default]
    Between,
    /// g2o's `EDGE_SE2`: the pose of `z⁻¹ (xᵢ⁻¹ xⱼ)`, the translation residual rotated into
    /// the measurement's frame.
    G2o,
}

/// A 2D landmark graph.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Graph {
    /// Pose vertices: id and value.
    pub poses: Vec<(usize, Pose2)>,
    /// Landmark vertices: id and value.
    pub landmarks: Vec<(usize, Vector2<f64>)>,
    /// Vertices held constant by the optimiser.
    pub fixed: Vec<usize>,
    pub odometry: Vec<OdometryEdge>,
    pub observations: Vec<ObservationEdge>,
    /// What an observation measures.
    pub sensor: SensorModel,
    /// How every odometry edge's error is defined.
    pub odometry_residual: OdometryResidual,
}

/// Pose `to` measured in the frame of pose `from`.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryEdge {
    pub from: usize,
    pub to: usize,
    /// `(dx, dy, dθ)`.
    pub delta: Vector3<f64>,
    /// Inverse covariance of the error, in the graph's [`OdometryResidual`] convention
    /// (symmetric positive definite).
    pub information: Matrix3<f64>,
}

/// The rotation `B = blockdiag(R(θ), 1)` with `e_between = B e_g2o` for a measured heading
/// change `θ`.
fn between_from_g2o(theta: f64) -> Matrix3<f64> {
    let mut b = Matrix3::identity();
    b.fixed_view_mut::<2, 2>(0, 0).copy_from(&rotation(theta));
    b
}

impl OdometryEdge {
    /// The information of this edge, given in convention `from`, expressed in convention
    /// `to`: the same quadratic form of the same motion error, so the χ² of every state is
    /// unchanged.
    pub fn information_as(&self, from: OdometryResidual, to: OdometryResidual) -> Matrix3<f64> {
        let b = between_from_g2o(self.delta.z);
        match (from, to) {
            (OdometryResidual::Between, OdometryResidual::G2o) => {
                b.transpose() * self.information * b
            }
            (OdometryResidual::G2o, OdometryResidual::Between) => {
                b * self.information * b.transpose()
            }
            _ => self.information,
        }
    }
}

/// Landmark `landmark` measured from pose `pose` with the graph's sensor model.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationEdge {
    pub pose: usize,
    pub landmark: usize,
    /// The measurement: x/y in the sensor frame, or range and bearing.
    pub z: Vector2<f64>,
    /// Inverse covariance of `z` (symmetric positive definite).
    pub information: Matrix2<f64>,
}

/// Why a graph is not a problem the solver can take.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct GraphError(pub String);

/// Checks that every entry of a matrix or vector is finite.
pub(crate) fn all_finite<'a>(values: impl IntoIterator<Item = &'a f64>) -> bool {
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

/// Poses by composing each step's odometry onto the one before, from `start` (dead
/// reckoning); a step without odometry keeps the previous pose.
pub fn dead_reckoning(steps: &[Step], start: Pose2) -> Vec<Pose2> {
    let mut pose = start;
    steps
        .iter()
        .map(|s| {
            if let Some(u) = s.odometry.filter(|_| s.index > 0) {
                pose = pose.compose(&u);
            }
            pose
        })
        .collect()
}

impl Graph {
    /// The graph of `steps` with `initial[k]` as the value of pose `k` (pose `k` is vertex
    /// `k`; landmark ID `i` is vertex `steps.len() + i`, initialised from its first
    /// observation). Observation edges carry the experiment's sensor model and noise; an
    /// odometry edge joins consecutive poses when odometry is enabled, with the step's own
    /// information when the source gives one (MRCLAM's integrated commands), otherwise
    /// `odometry.sigma`. The first pose is fixed: the known initial pose.
    ///
    /// These are the factors the online full batch minimises, so the two end at the same
    /// χ² (it anchors the first pose with a stiff prior where this fixes it).
    pub fn of_steps(config: &Config, steps: &[Step], initial: &[Pose2]) -> Graph {
        debug_assert_eq!(steps.len(), initial.len());
        let offset = steps.len();
        let sensor = config.sensor.model;
        let observation_information = {
            let s = config.sensor.sqrt_info();
            s.transpose() * s
        };
        let default_odometry = config.odometry.sigma.map(|s| 1.0 / s);
        let mut graph = Graph {
            fixed: vec![0],
            sensor,
            ..Graph::default()
        };
        let mut landmarks: BTreeMap<u32, Vector2<f64>> = BTreeMap::new();
        for (s, &pose) in steps.iter().zip(initial) {
            if let Some(u) = s
                .odometry
                .filter(|_| s.index > 0 && config.odometry.enabled)
            {
                let sqrt = s
                    .odometry_sqrt_info
                    .unwrap_or_else(|| Matrix3::from_diagonal(&Vector3::from(default_odometry)));
                graph.odometry.push(OdometryEdge {
                    from: s.index - 1,
                    to: s.index,
                    delta: u,
                    information: sqrt.transpose() * sqrt,
                });
            }
            graph.poses.push((s.index, pose));
            for o in &s.observations {
                landmarks
                    .entry(o.id)
                    .or_insert_with(|| sensor.landmark(&pose, &o.z));
                graph.observations.push(ObservationEdge {
                    pose: s.index,
                    landmark: offset + o.id as usize,
                    z: o.z,
                    information: observation_information,
                });
            }
        }
        graph.landmarks = landmarks
            .into_iter()
            .map(|(id, l)| (offset + id as usize, l))
            .collect();
        graph
    }

    /// Structural checks: vertex ids are unique across poses and landmarks, every fixed id
    /// names a vertex, every edge joins existing vertices of the right kind (odometry: two
    /// distinct poses; observation: a pose and a landmark), all values are finite, and every
    /// information matrix is symmetric positive definite. The error names the first
    /// offending vertex or edge, with the g2o tag of its kind.
    pub fn validate(&self) -> Result<(), GraphError> {
        #[derive(Clone, Copy, PartialEq)]
        enum Kind {
            Pose,
            Landmark,
        }
        let tag = |kind: Kind| match kind {
            Kind::Pose => "VERTEX_SE2",
            Kind::Landmark => "VERTEX_XY",
        };
        let fail = |m: String| Err(GraphError(m));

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
                return fail(format!("vertex {} {id} has a non-finite value", tag(kind)));
            }
            if let Some(previous) = kinds.insert(id, kind) {
                return fail(format!(
                    "vertex id {id} is used twice ({} and {})",
                    tag(previous),
                    tag(kind)
                ));
            }
        }

        for id in &self.fixed {
            if !kinds.contains_key(id) {
                return fail(format!("FIX {id}: vertex {id} does not exist"));
            }
        }

        let check_endpoint = |edge: &str, id: usize, expected: Kind| match kinds.get(&id) {
            None => Err(GraphError(format!("{edge}: vertex {id} does not exist"))),
            Some(&kind) if kind != expected => Err(GraphError(format!(
                "{edge}: vertex {id} is a {}, expected a {}",
                tag(kind),
                tag(expected)
            ))),
            Some(_) => Ok(()),
        };

        for (k, e) in self.odometry.iter().enumerate() {
            let edge = format!("odometry edge {k} (EDGE_SE2 {} {})", e.from, e.to);
            check_endpoint(&edge, e.from, Kind::Pose)?;
            check_endpoint(&edge, e.to, Kind::Pose)?;
            if e.from == e.to {
                return fail(format!("{edge}: joins vertex {} to itself", e.from));
            }
            if !all_finite(e.delta.iter()) {
                return fail(format!("{edge}: measurement has a non-finite value"));
            }
            if let Some(problem) = information_problem(&e.information) {
                return fail(format!("{edge}: information matrix {problem}"));
            }
        }

        for (k, e) in self.observations.iter().enumerate() {
            let edge = format!(
                "observation edge {k} (EDGE_SE2_XY {} {})",
                e.pose, e.landmark
            );
            check_endpoint(&edge, e.pose, Kind::Pose)?;
            check_endpoint(&edge, e.landmark, Kind::Landmark)?;
            if !all_finite(e.z.iter()) {
                return fail(format!("{edge}: measurement has a non-finite value"));
            }
            if let Some(problem) = information_problem(&e.information) {
                return fail(format!("{edge}: information matrix {problem}"));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::wrap_angle;

    fn small_graph() -> Graph {
        Graph {
            poses: vec![
                (0, Pose2::new(0.0, 0.0, 0.0)),
                (1, Pose2::new(1.0, 0.0, 0.0)),
            ],
            landmarks: vec![(2, Vector2::new(1.0, 1.0))],
            fixed: vec![0],
            odometry: vec![OdometryEdge {
                from: 0,
                to: 1,
                delta: Vector3::new(1.0, 0.0, 0.0),
                information: Matrix3::from_diagonal(&Vector3::new(10.0, 10.0, 100.0)),
            }],
            observations: vec![ObservationEdge {
                pose: 1,
                landmark: 2,
                z: Vector2::new(0.0, 1.0),
                information: Matrix2::new(5.0, 1.0, 1.0, 5.0),
            }],
            ..Graph::default()
        }
    }

    fn assert_invalid(graph: &Graph, expected: &[&str]) {
        let message = graph.validate().unwrap_err().0;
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
    }

    #[test]
    fn conventions_are_the_same_objective() {
        // A rotated measurement and anisotropic, correlated information: the quadratic form
        // of the Between error with Ω equals that of the g2o error with Ω converted.
        let edge = OdometryEdge {
            from: 0,
            to: 1,
            delta: Vector3::new(0.8, -0.3, 1.1),
            information: Matrix3::new(400.0, 30.0, 5.0, 30.0, 2500.0, -8.0, 5.0, -8.0, 900.0),
        };
        let (a, b) = (Pose2::new(0.2, -0.4, 0.3), Pose2::new(1.0, 0.1, 1.5));
        let d = a.between(&b);
        let z = edge.delta;
        let e_between = Vector3::new(d.x - z.x, d.y - z.y, wrap_angle(d.z - z.z));
        let t = rotation(z.z).transpose() * Vector2::new(d.x - z.x, d.y - z.y);
        let e_g2o = Vector3::new(t.x, t.y, wrap_angle(d.z - z.z));
        let g2o = edge.information_as(OdometryResidual::Between, OdometryResidual::G2o);
        let q_between = (e_between.transpose() * edge.information * e_between)[0];
        let q_g2o = (e_g2o.transpose() * g2o * e_g2o)[0];
        assert!(
            (q_between - q_g2o).abs() < 1e-9 * q_between,
            "{q_between} {q_g2o}"
        );
        let back = OdometryEdge {
            information: g2o,
            ..edge.clone()
        }
        .information_as(OdometryResidual::G2o, OdometryResidual::Between);
        assert!((back - edge.information).amax() < 1e-9);
    }

    #[test]
    fn dead_reckoning_composes_the_odometry() {
        let step = |index, odometry| Step {
            index,
            time: index as f64,
            odometry,
            odometry_sqrt_info: None,
            observations: Vec::new(),
            truth: None,
        };
        let u = Vector3::new(1.0, 0.0, std::f64::consts::FRAC_PI_2);
        let steps = [
            step(0, Some(u)),
            step(1, Some(u)),
            step(2, None),
            step(3, Some(u)),
        ];
        let poses = dead_reckoning(&steps, Pose2::new(0.0, 0.0, 0.0));
        let expect = [(0.0, 0.0), (1.0, 0.0), (1.0, 0.0), (1.0, 1.0)];
        for (p, (x, y)) in poses.iter().zip(expect) {
            assert!((p.x - x).abs() < 1e-12 && (p.y - y).abs() < 1e-12, "{p:?}");
        }
    }
}
