//! Whole measurement graphs solved in one go: [`solve_graph`] minimises a [`Graph`] with the
//! LM of [`crate::solver`] from its vertices' values, holding its fixed vertices;
//! [`solve_graph_incremental`] grows it pose by pose in chunks, which is how a long
//! dead-reckoned drive reaches the right minimum. With the first pose fixed, the graph of a
//! run ([`Graph::of_steps`]) is the problem `full_batch` solves at its last step.

use crate::geometry::Pose2;
use crate::graph::{Graph, GraphError, OdometryResidual};
use crate::solver::{
    levenberg_marquardt, Factor, FactorList, FactorProblem, Key, LinearizationPoints,
    ObservationFactor, OdometryFactor, SolveReport, SolverWorkspace, States,
};
use nalgebra::{Cholesky, Matrix3, Vector2};
use std::collections::{BTreeMap, BTreeSet};

/// Why a graph could not be solved.
#[derive(Debug, thiserror::Error)]
pub enum SolveError {
    /// The graph is not a well-posed problem (see [`Graph::validate`]).
    #[error("{0}")]
    Invalid(#[from] GraphError),
    /// LM gave up.
    #[error("{0}")]
    Failed(String),
}

/// Outcome of a batch solve.
#[derive(Debug, Clone)]
pub struct BatchSolution {
    pub report: SolveReport,
    pub states: States,
    pub seconds: f64,
}

fn sqrt_info<const N: usize>(
    info: &nalgebra::SMatrix<f64, N, N>,
) -> Option<nalgebra::SMatrix<f64, N, N>> {
    // S with SᵀS = Ω: the transposed Cholesky factor.
    Cholesky::new(*info).map(|c| c.l().transpose())
}

/// The states, factors and fixed keys of a graph; vertex ids are used as state ids.
///
/// An odometry factor's residual is `S (between(xᵢ, xⱼ) ⊟ z)`. For an edge in g2o's
/// convention, whose error is `e_g2o = Bᵀ e_between` with `B = blockdiag(R(z_θ), 1)`, the
/// square root information is taken as `S = chol(Ω)ᵀ Bᵀ`: the same χ² as g2o's for every
/// state, with one kind of factor.
fn problem_of(graph: &Graph) -> Result<(States, Vec<Factor>, Vec<Key>), GraphError> {
    let mut states = States::default();
    for &(id, p) in &graph.poses {
        states.poses.insert(id, p);
    }
    for &(id, l) in &graph.landmarks {
        states.landmarks.insert(id, l);
    }
    let mut factors = Vec::with_capacity(graph.observations.len() + graph.odometry.len());
    for e in &graph.observations {
        factors.push(Factor::Observation(ObservationFactor {
            pose: e.pose,
            landmark: e.landmark,
            z: e.z,
            model: graph.sensor,
            sqrt_info: sqrt_info(&e.information).ok_or_else(|| {
                GraphError("observation information is not positive definite".into())
            })?,
        }));
    }
    for e in &graph.odometry {
        let sqrt = sqrt_info(&e.information)
            .ok_or_else(|| GraphError("odometry information is not positive definite".into()))?;
        let sqrt_info = match graph.odometry_residual {
            OdometryResidual::Between => sqrt,
            OdometryResidual::G2o => {
                let mut bt = Matrix3::identity();
                bt.fixed_view_mut::<2, 2>(0, 0)
                    .copy_from(&crate::geometry::rotation(e.delta.z).transpose());
                sqrt * bt
            }
        };
        factors.push(Factor::Odometry(OdometryFactor {
            from: e.from,
            to: e.to,
            z: e.delta,
            sqrt_info,
        }));
    }
    let landmark_ids: BTreeSet<usize> = graph.landmarks.iter().map(|(id, _)| *id).collect();
    let fixed: Vec<Key> = graph
        .fixed
        .iter()
        .map(|&id| {
            if landmark_ids.contains(&id) {
                Key::Landmark(id)
            } else {
                Key::Pose(id)
            }
        })
        .collect();
    Ok((states, factors, fixed))
}

/// χ² of a graph at its vertices' values.
pub fn graph_chi2(graph: &Graph) -> Result<f64, GraphError> {
    let (states, factors, _) = problem_of(graph)?;
    Ok(factors
        .iter()
        .map(|f| f.chi2(|k| states.value(k).expect("a vertex")))
        .sum())
}

/// Solves a graph with LM in one shot from its vertices' values; vertex ids are used as
/// state ids.
pub fn solve_graph(
    graph: &Graph,
    lm: &crate::config::LmConfig,
) -> Result<BatchSolution, SolveError> {
    graph.validate()?;
    let (mut states, factors, fixed) = problem_of(graph)?;
    let t = std::time::Instant::now();
    let points = LinearizationPoints::new();
    let p = FactorProblem {
        factors: FactorList::new(&factors),
        prior: None,
        fixed: &fixed,
        points: &points,
        eliminate: true,
    };
    let report = levenberg_marquardt(&p, &mut states, lm, &mut SolverWorkspace::default());
    Ok(BatchSolution {
        report,
        states,
        seconds: t.elapsed().as_secs_f64(),
    })
}

/// Solves a graph by growing it: the poses in id order, `chunk` at a time, each prefix
/// solved from the previous solution with the new poses and landmarks carried along by the
/// correction of the pose before them, then the whole graph solved to convergence with
/// `lm`. The starting values are the graph's own (the odometry initial guess).
///
/// A one-shot solve of a long drive from dead reckoning can settle in a wrong local
/// minimum: its first Gauss–Newton steps move thousands of poses at once on the strength of
/// landmarks initialised far from where revisits see them. Growing the problem keeps every
/// solve close to its minimum, which is how incremental smoothers reach the right one.
pub fn solve_graph_incremental(
    graph: &Graph,
    lm: &crate::config::LmConfig,
    chunk: std::num::NonZeroUsize,
) -> Result<BatchSolution, SolveError> {
    graph.validate()?;
    let t = std::time::Instant::now();
    let mut growth = Growth::new(graph);
    let stage_lm = crate::config::LmConfig {
        max_iterations: lm.max_iterations.min(5),
        relative_cost_tolerance: lm.relative_cost_tolerance.max(1e-3),
        ..lm.clone()
    };
    let (mut iterations, mut end) = (0, 0);
    let mut last = None;
    while end < growth.order.len() {
        end = (end + chunk.get()).min(growth.order.len());
        let whole = end == growth.order.len();
        let sub = growth.prefix(end);
        let sol = solve_graph(&sub, if whole { lm } else { &stage_lm })?;
        iterations += sol.report.iterations;
        if sol.report.stop.is_failure() {
            let stop = &sol.report.stop;
            return Err(SolveError::Failed(format!(
                "the solve of the first {end} poses failed: {stop:?}"
            )));
        }
        growth.keep(&sub, &sol.states);
        last = Some(sol);
    }
    let mut sol = last.ok_or_else(|| SolveError::Failed("the graph has no poses".into()))?;
    sol.report.chi2_before = graph_chi2(graph)?;
    sol.report.iterations = iterations;
    sol.seconds = t.elapsed().as_secs_f64();
    Ok(sol)
}

/// A graph grown pose by pose: its poses in id order, their initial values, each landmark's
/// first observer, and what the prefixes solved so far.
struct Growth<'g> {
    graph: &'g Graph,
    order: Vec<(usize, Pose2)>,
    initial: BTreeMap<usize, Pose2>,
    landmark_initial: BTreeMap<usize, Vector2<f64>>,
    /// Each landmark's first observer, by its rank in `order`: it carries the landmark's
    /// correction.
    first: BTreeMap<usize, usize>,
    solved: BTreeMap<usize, Pose2>,
    solved_landmarks: BTreeMap<usize, Vector2<f64>>,
}

impl<'g> Growth<'g> {
    fn new(graph: &'g Graph) -> Self {
        let mut order = graph.poses.clone();
        order.sort_by_key(|p| p.0);
        let rank: BTreeMap<usize, usize> =
            order.iter().enumerate().map(|(i, p)| (p.0, i)).collect();
        let mut first: BTreeMap<usize, usize> = BTreeMap::new();
        for e in &graph.observations {
            let r = rank[&e.pose];
            first
                .entry(e.landmark)
                .and_modify(|p| *p = (*p).min(r))
                .or_insert(r);
        }
        Self {
            graph,
            initial: order.iter().copied().collect(),
            landmark_initial: graph.landmarks.iter().copied().collect(),
            order,
            first,
            solved: BTreeMap::new(),
            solved_landmarks: BTreeMap::new(),
        }
    }

    /// The graph of the first `end` poses: solved values where there are, the rest moved by
    /// the correction of the last solved pose before them.
    fn prefix(&self, end: usize) -> Graph {
        let mut correction = Correction::default();
        let mut values: BTreeMap<usize, Pose2> = BTreeMap::new();
        for &(id, p0) in &self.order[..end] {
            match self.solved.get(&id) {
                Some(&p) => {
                    correction = Correction::between(&p0, &p);
                    values.insert(id, p);
                }
                None => {
                    values.insert(id, correction.apply_pose(&p0));
                }
            }
        }
        let g = self.graph;
        let mut sub = Graph {
            poses: self.order[..end]
                .iter()
                .map(|&(id, _)| (id, values[&id]))
                .collect(),
            fixed: g.fixed.clone(),
            sensor: g.sensor,
            odometry_residual: g.odometry_residual,
            ..Graph::default()
        };
        let known = |id: &usize| values.contains_key(id);
        sub.odometry = g
            .odometry
            .iter()
            .filter(|e| known(&e.from) && known(&e.to))
            .cloned()
            .collect();
        sub.observations = g
            .observations
            .iter()
            .filter(|e| known(&e.pose))
            .cloned()
            .collect();
        let seen: BTreeSet<usize> = sub.observations.iter().map(|e| e.landmark).collect();
        sub.landmarks = seen
            .iter()
            .map(|&l| (l, self.landmark_start(l, &values)))
            .collect();
        sub.fixed
            .retain(|id| values.contains_key(id) || seen.contains(id));
        sub
    }

    /// Landmark `l`'s starting value: its solved one, or its initial one moved with its first
    /// observer.
    fn landmark_start(&self, l: usize, values: &BTreeMap<usize, Pose2>) -> Vector2<f64> {
        self.solved_landmarks.get(&l).copied().unwrap_or_else(|| {
            let observer = self.order[self.first[&l]].0;
            Correction::between(&self.initial[&observer], &values[&observer])
                .apply_point(&self.landmark_initial[&l])
        })
    }

    /// Keeps the solution of the prefix `sub`.
    fn keep(&mut self, sub: &Graph, states: &States) {
        for &(id, _) in &sub.poses {
            self.solved.insert(id, states.pose(id));
        }
        for &(id, _) in &sub.landmarks {
            self.solved_landmarks.insert(id, states.landmark(id));
        }
    }
}

/// The rigid motion that takes one pose onto another, applied to the states that follow it.
#[derive(Debug, Clone, Copy, Default)]
struct Correction {
    angle: f64,
    translation: Vector2<f64>,
}

impl Correction {
    /// The motion `T` with `T(from) = to`.
    fn between(from: &Pose2, to: &Pose2) -> Self {
        let angle = to.theta - from.theta;
        Self {
            angle,
            translation: to.translation() - crate::geometry::rotation(angle) * from.translation(),
        }
    }

    fn apply_point(&self, p: &Vector2<f64>) -> Vector2<f64> {
        crate::geometry::rotation(self.angle) * p + self.translation
    }

    fn apply_pose(&self, p: &Pose2) -> Pose2 {
        let t = self.apply_point(&p.translation());
        Pose2::new(t.x, t.y, crate::geometry::wrap_angle(p.theta + self.angle))
    }
}
