//! Wires a source, an estimator variant, the metrics and any number of snapshot consumers.
//!
//! A run's numbers must stay finite: validation bounds every input magnitude, the source is
//! checked once loaded ([`load_source`]), and [`try_run_variant`] ends a run at the first
//! step whose state is not finite, with an error rather than a summary of infinities.

use crate::config::{Config, Experiment, Mode, Variant};
use crate::error::{Error, Result};
use crate::estimator::{Detail, Estimator, Snapshot};
use crate::geometry::Pose2;
use crate::metrics::{Accumulator, LandmarkTruth, RunSummary, StepMetrics};
use crate::sim::simulate;
use crate::step::Source;
use std::convert::Infallible;

/// Receives every snapshot of a run (the recorder, a progress bar, a test).
pub trait Observer {
    fn on_step(&mut self, snapshot: &Snapshot, metrics: &StepMetrics);
    /// Called once after the last step with the estimator in its final state.
    fn on_finish(&mut self, _estimator: &Estimator, _summary: &RunSummary) {}
    /// Called after each step by [`try_run_variant`]: an error ends the run (a recording
    /// that cannot be written, say).
    fn check(&mut self) -> Result<()> {
        Ok(())
    }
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
        let source = simulate(&experiment.config);
        check_simulated(experiment, &source)?;
        return Ok((source, Vec::new()));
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
    let mut snapshot = Snapshot::default();
    source
        .steps
        .iter()
        .map(|step| {
            estimator.step(step, Detail::Window, &mut snapshot);
            snapshot.estimate
        })
        .collect()
}

/// The simulated trajectory composes every step's motion: with validated magnitudes it
/// stays finite, but a long run can still drive it beyond [`Config::MAX_COORDINATE`].
fn check_simulated(experiment: &Experiment, source: &Source) -> Result<()> {
    let far = source.steps.iter().find_map(|s| {
        let t = s.truth?;
        let beyond = !(t.x.abs() <= Config::MAX_COORDINATE && t.y.abs() <= Config::MAX_COORDINATE);
        beyond.then_some((s.index, t))
    });
    match far {
        None => Ok(()),
        Some((k, t)) => Err(Error::Invalid {
            path: experiment.path.clone(),
            key: "motion".into(),
            reason: format!(
                "the simulated robot reaches ({:e}, {:e}) m at step {k}, beyond ±{:e} m (check motion.control, motion.noise_sigma and motion.steps)",
                t.x, t.y, Config::MAX_COORDINATE
            ),
        }),
    }
}

/// Runs one variant over a source.
pub fn run_variant(
    experiment: &Experiment,
    variant: &Variant,
    sim: &Source,
    observer: &mut dyn Observer,
) -> RunSummary {
    let Ok(summary) = drive::<Infallible>(experiment, variant, sim, observer, |_, _| Ok(()));
    summary
}

/// Runs one variant over a source, ending with [`Error::NonFinite`] at the first step whose
/// estimate, covariance or cost is not finite (or a summary metric that overflowed), and
/// with the observer's error when its [`Observer::check`] fails.
pub fn try_run_variant(
    experiment: &Experiment,
    variant: &Variant,
    sim: &Source,
    observer: &mut dyn Observer,
) -> Result<RunSummary> {
    let summary = drive(experiment, variant, sim, observer, |snapshot, observer| {
        if let Some((what, value)) = non_finite(snapshot) {
            return Err(Error::NonFinite {
                variant: variant.name.clone(),
                step: snapshot.step,
                what,
                value,
            });
        }
        observer.check()
    })?;
    check_summary(&summary, &variant.name)?;
    Ok(summary)
}

/// [`Error::NonFinite`] for the first summary metric that overflowed (is infinite; NaN is
/// an undefined metric, with nothing to average); `run` names the run in the error.
pub(crate) fn check_summary(summary: &RunSummary, run: &str) -> Result<()> {
    let s = summary;
    for (what, value) in [
        ("the online position RMSE", s.online_position_rmse),
        ("the online heading RMSE", s.online_heading_rmse),
        ("the final trajectory RMSE", s.final_position_rmse),
        ("the relative pose error", s.rpe_position_rmse),
        ("the mean pose NEES", s.mean_pose_nees),
        ("the mean landmark NEES", s.mean_landmark_nees),
        ("the final cost", s.final_cost),
        ("the aligned map RMSE", s.aligned_map_rmse),
    ] {
        if value.is_infinite() {
            return Err(Error::NonFinite {
                variant: run.to_string(),
                step: s.steps.saturating_sub(1),
                what: what.into(),
                value,
            });
        }
    }
    Ok(())
}

/// The first part of a snapshot that is not finite, with its value.
fn non_finite(s: &Snapshot) -> Option<(String, f64)> {
    let pose = |p: &Pose2| [p.x, p.y, p.theta].into_iter().find(|v| !v.is_finite());
    if let Some(v) = pose(&s.estimate) {
        return Some(("the pose estimate".into(), v));
    }
    if let Some(v) = s
        .covariance
        .and_then(|c| c.iter().copied().find(|v| !v.is_finite()))
    {
        return Some(("the pose covariance".into(), v));
    }
    for p in &s.window_poses {
        if let Some(v) = pose(&p.pose) {
            return Some((format!("the estimate of pose {}", p.step), v));
        }
    }
    for l in &s.window_landmarks {
        if let Some(v) = l.position.iter().copied().find(|v| !v.is_finite()) {
            return Some((format!("the estimate of landmark {}", l.id), v));
        }
    }
    for (stage, report) in [("front-end", &s.frontend), ("back-end", &s.backend)] {
        if let Some(r) = report.as_ref().filter(|r| !r.chi2_after.is_finite()) {
            return Some((format!("the {stage} cost"), r.chi2_after));
        }
    }
    None
}

/// The loop of a run; `check` may end it after any step.
fn drive<E>(
    experiment: &Experiment,
    variant: &Variant,
    sim: &Source,
    observer: &mut dyn Observer,
    mut check: impl FnMut(&Snapshot, &mut dyn Observer) -> std::result::Result<(), E>,
) -> std::result::Result<RunSummary, E> {
    let mut estimator = Estimator::new(&experiment.config, variant);
    let mut acc = Accumulator::default();
    let truth_map: LandmarkTruth = sim.landmarks.iter().map(|l| (l.id, l.position)).collect();
    // Whether a pose NEES stood on more than the gauge prior of the known first pose.
    let mut estimated_nees = false;
    // One snapshot for the run, refilled every step.
    let mut snapshot = Snapshot::default();
    for step in &sim.steps {
        estimator.step(step, Detail::Window, &mut snapshot);
        let m = StepMetrics::of(&snapshot, &truth_map);
        estimated_nees |= snapshot.step > 0 && m.pose_nees.is_some();
        acc.push(&snapshot, &m);
        observer.on_step(&snapshot, &m);
        check(&snapshot, observer)?;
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
    if !estimated_nees {
        // The first pose is known and held by the gauge prior: its error is zero by
        // construction, so a NEES from it alone says nothing about the estimator.
        summary.mean_pose_nees = f64::NAN;
    }
    observer.on_finish(&estimator, &summary);
    Ok(summary)
}

/// Share of steps lost to tracking above which a run warns: on those steps the front-end
/// kept its prediction (dead reckoning, or the last pose held still).
pub const MOST_STEPS_LOST: f64 = 0.5;

/// A one-line warning when `summary`'s run lost tracking on most of its steps (more than
/// [`MOST_STEPS_LOST`]): the robot saw too few landmarks to track with. Expected on sparse
/// real data (MRCLAM, Victoria Park), where odometry carries the front-end; in a simulated
/// world usually a mistake (a world the trajectory never comes near).
pub fn tracking_warning(summary: &RunSummary) -> Option<String> {
    let (lost, steps) = (summary.tracking_losses, summary.steps);
    (steps > 0 && lost as f64 > MOST_STEPS_LOST * steps as f64).then(|| {
        format!(
            "{} lost tracking on {lost} of {steps} steps: the robot saw fewer than `frontend.min_tracked` known landmarks there and the front-end kept its prediction (if that is not expected, check the world against the trajectory and `sensor.range`)",
            summary.variant
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::step::Step;
    use nalgebra::Vector3;
    use std::path::Path;

    /// The reference experiment with odometry, over a hand-made source: no observations (so
    /// the front-end keeps its odometry prediction), the truth at the origin, and the given
    /// odometry every step.
    fn blind_run(odometry: f64) -> (Experiment, Source) {
        let mut e = Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML).unwrap();
        e.config.odometry.enabled = true;
        e.config.odometry.sigma = [0.1; 3];
        let steps = (0..5)
            .map(|k| Step {
                index: k,
                time: k as f64,
                odometry: (k > 0).then(|| Vector3::new(odometry, 0.0, 0.0)),
                odometry_sqrt_info: None,
                observations: Vec::new(),
                truth: Some(Pose2::new(0.0, 0.0, 0.0)),
            })
            .collect();
        let source = Source {
            landmarks: Vec::new(),
            steps,
        };
        (e, source)
    }

    #[test]
    fn a_state_that_overflows_ends_the_run_with_an_error() {
        let (e, source) = blind_run(1e308);
        let v = Variant::builtin(Mode::FrontendOnly, 20);
        let mut steps = 0;
        let err = try_run_variant(&e, &v, &source, &mut |_: &Snapshot, _: &StepMetrics| {
            steps += 1
        })
        .unwrap_err();
        // 1e308 after one step, infinite after two: the run stops there.
        match err {
            Error::NonFinite { step, ref what, .. } => {
                assert_eq!((step, what.as_str()), (2, "the pose estimate"), "{err}")
            }
            other => panic!("expected NonFinite, got {other}"),
        }
        assert_eq!(steps, 3);
        assert!(err.is_input());
    }

    #[test]
    fn a_metric_that_overflows_ends_the_run_with_an_error() {
        // Finite states, 1e200 m from the truth: the squared errors overflow.
        let (e, source) = blind_run(1e200);
        let v = Variant::builtin(Mode::FrontendOnly, 20);
        let err = try_run_variant(&e, &v, &source, &mut |_: &Snapshot, _: &StepMetrics| {})
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("the online position RMSE is not finite (inf)"),
            "{err}"
        );
        // The unchecked run gives the same run its infinite summary.
        let s = run_variant(&e, &v, &source, &mut |_: &Snapshot, _: &StepMetrics| {});
        assert!(s.online_position_rmse.is_infinite());
        let (e, source) = blind_run(1.0);
        assert!(try_run_variant(&e, &v, &source, &mut |_: &Snapshot, _: &StepMetrics| {}).is_ok());
    }

    #[test]
    fn a_simulated_trajectory_beyond_the_coordinate_limit_is_refused() {
        let mut e = Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML).unwrap();
        // 9e6 m per step, within the per-step bound: the second step is beyond it.
        e.config.motion.control = [9e6, 0.0, 0.0];
        e.config.motion.steps = 3;
        let err = load_source(&mut e, true).unwrap_err().to_string();
        assert!(err.contains("invalid value for `motion`"), "{err}");
        assert!(err.contains("at step 2, beyond ±1e7 m"), "{err}");
    }
}
