//! One-shot batch problems: the full measurement graph of a run, and its solution.
//!
//! [`graph_of_run`] collects every observation and odometry measurement of a simulated run
//! into a [`Graph`] (g2o vertices and edges with information matrices), initialised with
//! the front-end's estimates; [`solve_graph`] minimises it with the back-end's LM, holding
//! `FIX` vertices fixed. With the first pose fixed this is the problem `full_batch` solves at
//! its last step.

use super::factors::{Factor, Key, ObservationFactor, OdometryFactor, States};
use super::solver::{levenberg_marquardt, SolveReport};
use crate::config::{Experiment, Mode, Variant};
use crate::estimator::Estimator;
use crate::export::{Graph, ObservationEdge, OdometryEdge};
use crate::geometry::Pose2;
use crate::sim::Simulation;
use nalgebra::{Cholesky, Matrix2, Matrix3, Vector2};
use std::collections::{BTreeMap, BTreeSet};

/// The graph of a run: pose `k` is vertex `k`; landmark ID `i` is vertex `poses + i`. The
/// first pose is fixed (the known initial pose). g2o's `EDGE_SE2_XY` holds x/y measurements,
/// so only the x/y sensor model can be exported.
pub fn graph_of_run(experiment: &Experiment, sim: &Simulation) -> Result<Graph, String> {
    let config = &experiment.config;
    if config.sensor.model != crate::geometry::SensorModel::Xy {
        return Err(
            "g2o export needs sensor.model = \"xy\" (EDGE_SE2_XY holds x/y measurements)".into(),
        );
    }
    let frontend = Variant::builtin(Mode::FrontendOnly, config.backend.window);
    let mut estimator = Estimator::new(config, &frontend);
    let mut poses = Vec::with_capacity(sim.steps.len());
    for step in &sim.steps {
        poses.push((step.index, estimator.step(step).estimate));
    }
    let offset = sim.steps.len();
    let obs_info = Matrix2::identity() / config.sensor.noise_sigma.powi(2);
    let odo_info = Matrix3::from_diagonal(&nalgebra::Vector3::from(
        config.odometry.sigma.map(|s| 1.0 / (s * s)),
    ));
    let mut graph = Graph {
        fixed: vec![0],
        ..Graph::default()
    };
    let mut landmarks: BTreeMap<u32, Vector2<f64>> = BTreeMap::new();
    for (step, &(k, pose)) in sim.steps.iter().zip(&poses) {
        for o in &step.observations {
            landmarks
                .entry(o.id)
                .or_insert_with(|| pose.transform_point(&o.z));
            graph.observations.push(ObservationEdge {
                pose: k,
                landmark: offset + o.id as usize,
                xy: o.z,
                information: obs_info,
            });
        }
        if let (Some(u), true) = (step.odometry, k > 0) {
            graph.odometry.push(OdometryEdge {
                from: k - 1,
                to: k,
                delta: u,
                information: odo_info,
            });
        }
    }
    graph.poses = poses;
    graph.landmarks = landmarks
        .into_iter()
        .map(|(id, l)| (offset + id as usize, l))
        .collect();
    Ok(graph)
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
fn problem_of(graph: &Graph) -> Result<(States, Vec<Factor>, BTreeSet<Key>), String> {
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
            z: e.xy,
            model: crate::geometry::SensorModel::Xy,
            sqrt_info: sqrt_info(&e.information)
                .ok_or("observation information is not positive definite")?,
        }));
    }
    for e in &graph.odometry {
        factors.push(Factor::Odometry(OdometryFactor {
            from: e.from,
            to: e.to,
            z: e.delta,
            sqrt_info: sqrt_info(&e.information)
                .ok_or("odometry information is not positive definite")?,
        }));
    }
    let landmark_ids: BTreeSet<usize> = graph.landmarks.iter().map(|(id, _)| *id).collect();
    let fixed: BTreeSet<Key> = graph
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
pub fn initial_chi2(graph: &Graph) -> Result<f64, String> {
    let (states, factors, _) = problem_of(graph)?;
    Ok(factors.iter().map(|f| f.chi2(&states)).sum())
}

/// Solves a graph with LM in one shot from its vertices' values; vertex ids are used as
/// state ids.
pub fn solve_graph(graph: &Graph, lm: &crate::config::LmConfig) -> Result<BatchSolution, String> {
    graph.validate()?;
    let (mut states, factors, fixed) = problem_of(graph)?;
    let refs: Vec<&Factor> = factors.iter().collect();
    let t = std::time::Instant::now();
    let report = levenberg_marquardt(&mut states, &refs, &fixed, lm);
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
    chunk: usize,
) -> Result<BatchSolution, String> {
    graph.validate()?;
    if chunk == 0 {
        return Err("the chunk size must be at least 1".into());
    }
    let t = std::time::Instant::now();
    let mut order: Vec<(usize, Pose2)> = graph.poses.clone();
    order.sort_by_key(|p| p.0);
    let initial: BTreeMap<usize, Pose2> = order.iter().copied().collect();
    let landmark_initial: BTreeMap<usize, Vector2<f64>> = graph.landmarks.iter().copied().collect();
    // First observer of each landmark (in pose order): it carries the landmark's correction.
    let rank: BTreeMap<usize, usize> = order.iter().enumerate().map(|(i, p)| (p.0, i)).collect();
    let mut first: BTreeMap<usize, usize> = BTreeMap::new();
    for e in &graph.observations {
        let r = rank[&e.pose];
        first
            .entry(e.landmark)
            .and_modify(|p| *p = (*p).min(r))
            .or_insert(r);
    }
    let stage_lm = crate::config::LmConfig {
        max_iterations: lm.max_iterations.min(5),
        relative_cost_tolerance: lm.relative_cost_tolerance.max(1e-3),
        ..lm.clone()
    };
    let mut solved: BTreeMap<usize, Pose2> = BTreeMap::new();
    let mut solved_landmarks: BTreeMap<usize, Vector2<f64>> = BTreeMap::new();
    let mut iterations = 0;
    let mut end = 0;
    let mut report = None;
    while end < order.len() {
        end = (end + chunk).min(order.len());
        let last = end == order.len();
        // Starting values: solved ones, and the rest moved by the correction of the last
        // solved pose before them.
        let mut correction = Correction::default();
        let mut values: BTreeMap<usize, Pose2> = BTreeMap::new();
        for &(id, p0) in &order[..end] {
            match solved.get(&id) {
                Some(&p) => {
                    correction = Correction::between(&p0, &p);
                    values.insert(id, p);
                }
                None => {
                    values.insert(id, correction.apply_pose(&p0));
                }
            }
        }
        let mut sub = Graph {
            poses: order[..end]
                .iter()
                .map(|&(id, _)| (id, values[&id]))
                .collect(),
            fixed: graph.fixed.clone(),
            ..Graph::default()
        };
        sub.odometry = graph
            .odometry
            .iter()
            .filter(|e| values.contains_key(&e.from) && values.contains_key(&e.to))
            .cloned()
            .collect();
        sub.observations = graph
            .observations
            .iter()
            .filter(|e| values.contains_key(&e.pose))
            .cloned()
            .collect();
        let seen: BTreeSet<usize> = sub.observations.iter().map(|e| e.landmark).collect();
        sub.landmarks = seen
            .iter()
            .map(|&l| {
                let v = solved_landmarks.get(&l).copied().unwrap_or_else(|| {
                    let observer = order[first[&l]];
                    Correction::between(&initial[&observer.0], &values[&observer.0])
                        .apply_point(&landmark_initial[&l])
                });
                (l, v)
            })
            .collect();
        sub.fixed
            .retain(|id| values.contains_key(id) || seen.contains(id));
        let sol = solve_graph(&sub, if last { lm } else { &stage_lm })?;
        iterations += sol.report.iterations;
        if sol.report.stop.is_failure() {
            return Err(format!(
                "the solve of the first {end} poses failed: {:?}",
                sol.report.stop
            ));
        }
        for &(id, _) in &sub.poses {
            solved.insert(id, sol.states.pose(id));
        }
        for &(id, _) in &sub.landmarks {
            solved_landmarks.insert(id, sol.states.landmark(id));
        }
        if last {
            report = Some(sol);
        }
    }
    let mut sol = report.ok_or("the graph has no poses")?;
    sol.report.chi2_before = initial_chi2(graph)?;
    sol.report.iterations = iterations;
    sol.seconds = t.elapsed().as_secs_f64();
    Ok(sol)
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
