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

/// Solves a graph with LM; vertex ids are used as state ids.
pub fn solve_graph(graph: &Graph, lm: &crate::config::LmConfig) -> Result<BatchSolution, String> {
    graph.validate()?;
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
    let refs: Vec<&Factor> = factors.iter().collect();
    let t = std::time::Instant::now();
    let report = levenberg_marquardt(&mut states, &refs, &fixed, lm);
    Ok(BatchSolution {
        report,
        states,
        seconds: t.elapsed().as_secs_f64(),
    })
}
