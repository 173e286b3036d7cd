//! Wires a source, an estimator variant, the metrics and any number of snapshot consumers.

use crate::config::{Experiment, Mode, Variant};
use crate::error::Result;
use crate::estimator::{Estimator, Snapshot};
use crate::geometry::Pose2;
use crate::metrics::{Accumulator, LandmarkTruth, RunSummary, StepMetrics};
use crate::sim::simulate;
use crate::step::Source;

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
/// known initial pose and the number of steps). Returns notes worth logging. Without
/// `reference`, a dataset without ground truth is not solved for a reference (its steps then
/// have no truth).
pub fn load_source(experiment: &mut Experiment, reference: bool) -> Result<(Source, Vec<String>)> {
    let Some(dataset) = experiment.config.dataset.clone() else {
        return Ok((simulate(&experiment.config), Vec::new()));
    };
    let loaded = crate::dataset::source::load(&experiment.config, &dataset, reference)?;
    let p = loaded.initial;
    experiment.config.motion.initial_pose = [p.x, p.y, p.theta];
    experiment.config.motion.steps = loaded.source.steps.len();
    Ok((loaded.source, loaded.notes))
}

/// The front-end's estimate of every pose: the initial values of an exported graph.
pub fn frontend_estimates(experiment: &Experiment, source: &Source) -> Vec<Pose2> {
    let frontend = Variant::builtin(Mode::FrontendOnly, experiment.config.backend.window);
    let mut estimator = Estimator::new(&experiment.config, &frontend);
    source
        .steps
        .iter()
        .map(|step| estimator.step(step).estimate)
        .collect()
}

/// Runs one variant over a source.
pub fn run_variant(
    experiment: &Experiment,
    variant: &Variant,
    sim: &Source,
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
