//! Wires a source, an estimator variant, the metrics and any number of snapshot consumers.

use crate::config::{Experiment, Variant};
use crate::estimator::{Estimator, Snapshot};
use crate::metrics::{Accumulator, LandmarkTruth, RunSummary, StepMetrics};
use crate::sim::Simulation;

/// Receives every snapshot of a run (the recorder, a progress bar, a test).
pub trait Observer {
    fn on_step(&mut self, snapshot: &Snapshot, metrics: &StepMetrics);
    /// Called once after the last step with the estimator in its final state.
    fn on_finish(&mut self, _estimator: &Estimator, _summary: &RunSummary) {}
}

impl<F: FnMut(&Snapshot, &StepMetrics)> Observer for F {
    fn on_step(&mut self, snapshot: &Snapshot, metrics: &StepMetrics) {
        self(snapshot, metrics)
    }
}

/// The steps of an experiment: simulated, or read from its dataset (which also sets the
/// known initial pose). Returns notes worth logging.
pub fn load_source(experiment: &mut Experiment) -> crate::Result<(Simulation, Vec<String>)> {
    load_source_with(experiment, true)
}

/// As [`load_source`]; without `reference`, a dataset without ground truth is not solved
/// for a reference (its steps have no truth).
pub fn load_source_with(
    experiment: &mut Experiment,
    reference: bool,
) -> crate::Result<(Simulation, Vec<String>)> {
    if experiment.config.dataset.is_none() {
        return Ok((Simulation::new(&experiment.config), Vec::new()));
    }
    use crate::dataset::DatasetError;
    let loaded =
        crate::dataset::source::load_with(&experiment.config, reference).map_err(|e| match e {
            DatasetError::Malformed {
                path,
                line,
                message,
            } => crate::Error::Parse {
                path,
                line,
                column: 1,
                message,
            },
            DatasetError::Io { path, source } => crate::Error::Read { path, source },
            e @ DatasetError::MissingDir { .. } => crate::Error::Usage(e.to_string()),
        })?;
    let p = loaded.initial;
    experiment.config.motion.initial_pose = [p.x, p.y, p.theta];
    experiment.config.motion.steps = loaded.source.steps.len();
    Ok((loaded.source, loaded.notes))
}

/// Runs one variant over a simulation.
pub fn run_variant(
    experiment: &Experiment,
    variant: &Variant,
    sim: &Simulation,
    observer: &mut dyn Observer,
) -> RunSummary {
    let mut estimator = Estimator::new(&experiment.config, variant);
    let mut acc = Accumulator::default();
    let truth_map: LandmarkTruth = sim.landmarks.iter().map(|l| (l.id, l.position)).collect();
    for step in &sim.steps {
        let snapshot = estimator.step(step);
        let m = StepMetrics::of(&snapshot, &truth_map);
        acc.push(&snapshot, &m);
        observer.on_step(&snapshot, &m);
    }
    let truth: Vec<_> = sim.steps.iter().filter_map(|s| s.truth).collect();
    let mut summary = acc.finish(
        &variant.name,
        &estimator.trajectory(),
        &truth,
        experiment.config.metrics.rpe_delta,
    );
    let pairs: Vec<_> = estimator
        .map()
        .iter()
        .filter_map(|(id, l)| truth_map.get(id).map(|t| (*l, *t)))
        .collect();
    summary.aligned_map_rmse = crate::dataset::source::aligned_rmse(&pairs);
    observer.on_finish(&estimator, &summary);
    summary
}
