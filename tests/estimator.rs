//! Whole runs of the estimator variants on the reference experiment.

use std::path::Path;
use swslam::run_variant;
use swslam::simulate;
use swslam::Pose2;
use swslam::Snapshot;
use swslam::{Experiment, Mode, Variant};
use swslam::{RunSummary, StepMetrics};

fn experiment(steps: usize) -> Experiment {
    let mut e = Experiment::load(Path::new("experiments/seed.toml")).unwrap();
    e.config.motion.steps = steps;
    e
}

fn variant(mode: Mode, window: usize) -> Variant {
    Variant::builtin(mode, window)
}

/// Runs a variant, returning its summary and the online estimates.
fn run(e: &Experiment, v: &Variant) -> (RunSummary, Vec<Pose2>) {
    let sim = simulate(&e.config);
    let mut estimates = Vec::new();
    let summary = run_variant(e, v, &sim, &mut |s: &Snapshot, _: &StepMetrics| {
        assert!(s.estimate.is_finite());
        estimates.push(s.estimate)
    });
    (summary, estimates)
}

fn max_difference(a: &[Pose2], b: &[Pose2]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(p, q)| p.boxminus(q).amax())
        .fold(0.0, f64::max)
}

#[test]
fn a_window_as_long_as_the_run_is_the_full_batch() {
    let e = experiment(24);
    let (batch, b) = run(&e, &variant(Mode::FullBatch, 20));
    for mode in [Mode::WindowPrior, Mode::WindowNoPrior, Mode::WindowMap] {
        let (window, w) = run(&e, &variant(mode, 24));
        assert!(
            max_difference(&b, &w) < 1e-9,
            "{mode:?}: {}",
            max_difference(&b, &w)
        );
        assert!((batch.final_position_rmse - window.final_position_rmse).abs() < 1e-9);
    }
}

#[test]
fn same_seed_same_estimates_other_seed_other_estimates() {
    let mut e = experiment(30);
    let v = variant(Mode::WindowPrior, 10);
    let (_, a) = run(&e, &v);
    let (_, b) = run(&e, &v);
    assert_eq!(a, b);
    e.config.seed += 1;
    let (_, c) = run(&e, &v);
    assert!(max_difference(&a, &c) > 1e-6);
}

#[test]
fn marginalisation_keeps_the_window_close_to_the_batch() {
    // With W = 8 on 40 steps, the prior carries the dropped information: the window with a
    // prior tracks the batch far better than the one that drops it.
    let e = experiment(40);
    let (_, b) = run(&e, &variant(Mode::FullBatch, 8));
    let (p, wp) = run(&e, &variant(Mode::WindowPrior, 8));
    let (n, wn) = run(&e, &variant(Mode::WindowNoPrior, 8));
    let dp = max_difference(&b, &wp);
    let dn = max_difference(&b, &wn);
    assert!(dp < dn, "prior {dp} vs no prior {dn}");
    assert!(p.mean_pose_nees.is_finite() && n.mean_pose_nees.is_finite());
}

#[test]
fn the_final_map_keeps_landmarks_that_left_the_window() {
    let e = experiment(100);
    let sim = simulate(&e.config);
    let v = variant(Mode::WindowPrior, 10);
    let mut window_sizes = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    let mut map_size = 0;
    struct Watch<'a>(
        &'a mut Vec<usize>,
        &'a mut std::collections::BTreeSet<u32>,
        &'a mut usize,
    );
    impl swslam::Observer for Watch<'_> {
        fn on_step(&mut self, s: &Snapshot, _: &StepMetrics) {
            self.0.push(s.window_landmarks.len());
            self.1.extend(s.observations.iter().map(|o| o.id));
        }
        fn on_finish(&mut self, e: &swslam::Estimator, _: &RunSummary) {
            *self.2 = e.map().len();
        }
    }
    let summary = run_variant(
        &e,
        &v,
        &sim,
        &mut Watch(&mut window_sizes, &mut seen, &mut map_size),
    );
    // Every landmark ever observed has an estimate, far more than the last window holds.
    assert_eq!(map_size, seen.len());
    assert!(map_size > 2 * window_sizes.last().copied().unwrap());
    // And the map has the shape of the true one to within the sensor noise's order.
    assert!(
        summary.aligned_map_rmse.is_finite() && summary.aligned_map_rmse < 0.3,
        "{}",
        summary.aligned_map_rmse
    );
    let (front, _) = run(&e, &variant(Mode::FrontendOnly, 10));
    assert!(front.aligned_map_rmse > summary.aligned_map_rmse);
}

#[test]
fn the_window_that_keeps_its_map_closes_the_loop() {
    // The circle comes back to its first landmarks after about 60 steps: the map-keeping
    // window re-observes their states and logs the loop closures, ends close to the batch,
    // and far closer than the window that forgets its map.
    let e = experiment(100);
    let collect = |v: &Variant| {
        let sim = simulate(&e.config);
        let mut closures = Vec::new();
        let mut states = 0usize;
        let summary = run_variant(&e, v, &sim, &mut |s: &Snapshot, _: &StepMetrics| {
            for ev in &s.events {
                if let swslam::Event::LoopClosure { unseen_steps, .. } = ev {
                    assert!(*unseen_steps > v.window, "{ev:?}");
                    closures.push(s.step);
                }
            }
            states =
                states.max(s.window_landmarks.len() + s.map_landmarks.as_ref().map_or(0, Vec::len));
        });
        (summary, closures, states)
    };
    let (batch, batch_closures, _) = collect(&variant(Mode::FullBatch, 20));
    let (map, closures, _) = collect(&variant(Mode::WindowMap, 20));
    let (window, none, _) = collect(&variant(Mode::WindowPrior, 20));
    assert!(none.is_empty(), "window_prior cannot close a loop");
    assert_eq!(window.loop_closures, 0);
    assert!(!closures.is_empty());
    assert_eq!(closures, batch_closures, "the same revisits as the batch");
    assert_eq!(map.loop_closures, closures.len());
    assert!(
        map.online_position_rmse < 1.1 * batch.online_position_rmse,
        "{} vs {}",
        map.online_position_rmse,
        batch.online_position_rmse
    );
    assert!(map.online_position_rmse < 0.8 * window.online_position_rmse);

    // With a map budget the state never holds more landmarks than the budget (W = 5 keeps
    // fewer landmarks in view than the budget of 60).
    let budget = Variant {
        max_landmarks: Some(60),
        ..variant(Mode::WindowMap, 5)
    };
    let (bounded, _, most) = collect(&budget);
    assert!(most <= 60, "{most} landmarks held");
    let (_, _, unbounded) = collect(&variant(Mode::WindowMap, 5));
    assert!(unbounded > 60, "the budget binds: {unbounded} without it");
    assert!(bounded.online_position_rmse.is_finite());
}

/// Per step of a run of `mode` on the FEJ-regime experiment (the first `steps` steps): the
/// information along the global rotation and translation (fractions of `λ_max`), and the
/// online estimates.
fn observability(e: &Experiment, mode: Mode) -> (Vec<f64>, Vec<f64>, Vec<Pose2>) {
    let sim = simulate(&e.config);
    let (mut rotation, mut translation, mut estimates) = (Vec::new(), Vec::new(), Vec::new());
    run_variant(
        e,
        &variant(mode, e.config.backend.window),
        &sim,
        &mut |s: &Snapshot, _: &StepMetrics| {
            if let Some(o) = s.observability {
                rotation.push(o.rotation);
                translation.push(o.translation());
            }
            estimates.push(s.estimate);
        },
    );
    (rotation, translation, estimates)
}

fn consistency_experiment(steps: usize) -> Experiment {
    let mut e = Experiment::load(Path::new("experiments/consistency.toml")).unwrap();
    e.config.motion.steps = steps;
    e
}

#[test]
fn fej_keeps_the_global_rotation_unobservable_and_without_fej_it_is_observed() {
    let e = consistency_experiment(120);
    assert!(e.config.metrics.observability);
    for (fej, nofej) in [
        (Mode::WindowPrior, Mode::WindowPriorNofej),
        (Mode::WindowMap, Mode::WindowMapNofej),
    ] {
        let (rot_fej, tr_fej, _) = observability(&e, fej);
        let (rot_nofej, tr_nofej, _) = observability(&e, nofej);
        assert_eq!((rot_fej.len(), rot_nofej.len()), (120, 120), "{fej:?}");
        let max = |v: &[f64]| v.iter().cloned().fold(0.0, f64::max);
        // FEJ: every Jacobian of a state at one point, so the rigid motions stay in the
        // nullspace at every step.
        assert!(max(&rot_fej) < 1e-9, "{fej:?}: {}", max(&rot_fej));
        assert!(max(&tr_fej) < 1e-9, "{fej:?}: {}", max(&tr_fej));
        // Without FEJ the system gains information along the rotation once priors have
        // been made (after the first windows), and keeps it; translation stays
        // unobservable (its generator does not depend on the linearisation point).
        let window = e.config.backend.window;
        let late = &rot_nofej[2 * window..];
        let mean = late.iter().sum::<f64>() / late.len() as f64;
        assert!(mean > 1e-8, "{nofej:?}: {mean}");
        assert!(late.iter().all(|&r| r > 1e-10), "{nofej:?}: {late:?}");
        assert!(max(&tr_nofej) < 1e-9, "{nofej:?}: {}", max(&tr_nofej));
    }
}

#[test]
fn the_observability_diagnostic_runs_only_when_asked_and_changes_no_estimate() {
    let mut e = consistency_experiment(40);
    let (rot_on, _, on) = observability(&e, Mode::WindowPrior);
    e.config.metrics.observability = false;
    let (rot_off, _, off) = observability(&e, Mode::WindowPrior);
    assert_eq!(rot_on.len(), 40);
    assert!(rot_off.is_empty(), "off: no diagnostic");
    assert_eq!(on, off, "the diagnostic does not touch the estimate");
    // Variants without a marginalisation prior have nothing to measure.
    e.config.metrics.observability = true;
    assert!(observability(&e, Mode::FullBatch).0.is_empty());
}

#[test]
fn an_iteration_budget_caps_the_back_end_and_one_iteration_tracks_the_converged_window() {
    // The seed's window starts every step close to its optimum (the front-end's pose, the
    // previous solution): one damped solve per step lands within a percent of the window
    // solved to convergence, which takes several.
    let e = experiment(150);
    let converged = variant(Mode::WindowPrior, 20);
    let budget = e.variant("window_prior_it1").unwrap();
    assert_eq!(
        (budget.mode, budget.max_iterations),
        (Mode::WindowPrior, Some(1))
    );
    let sim = simulate(&e.config);
    let mut most = 0;
    let one = run_variant(&e, &budget, &sim, &mut |s: &Snapshot, _: &StepMetrics| {
        most = most.max(s.backend.as_ref().map_or(0, |r| r.iterations));
    });
    let (full, _) = run(&e, &converged);
    assert_eq!(most, 1, "the budget holds every step to one solve");
    assert!(full.mean_iterations > 2.0, "{}", full.mean_iterations);
    let ratio = one.online_position_rmse / full.online_position_rmse;
    assert!((ratio - 1.0).abs() < 0.01, "online RMSE ratio {ratio}");
    assert!(one.mean_pose_nees.is_finite());
}

/// A snapshot with its wall-clock timings zeroed: what two runs of the same step share.
fn untimed(mut s: Snapshot) -> Snapshot {
    s.timing = swslam::Timing::default();
    s
}

#[test]
fn a_kept_snapshot_refilled_every_step_equals_a_new_one_every_step() {
    // Refilling reuses the lists of the step before: nothing of it may show in the next
    // (a map list where the variant keeps none, an event, a landmark the window dropped).
    // window_map on a longer run also marginalises and closes loops.
    let e = experiment(120);
    let sim = simulate(&e.config);
    for mode in [
        Mode::FrontendOnly,
        Mode::WindowNoPrior,
        Mode::WindowPrior,
        Mode::WindowMap,
        Mode::FullBatch,
    ] {
        let v = variant(mode, 10);
        for detail in [swslam::Detail::Window, swslam::Detail::Latest] {
            let mut fresh = swslam::Estimator::new(&e.config, &v);
            let mut kept = swslam::Estimator::new(&e.config, &v);
            let mut snapshot = Snapshot::default();
            let mut events = 0;
            for step in &sim.steps {
                let mut own = Snapshot::default();
                fresh.step(step, detail, &mut own);
                let new = untimed(own);
                kept.step(step, detail, &mut snapshot);
                events += new.events.len();
                assert_eq!(
                    untimed(snapshot.clone()),
                    new,
                    "{mode:?} {detail:?}, step {}",
                    step.index
                );
            }
            if mode != Mode::FullBatch && mode != Mode::FrontendOnly {
                assert!(events > 0, "{mode:?}: the window logged its shrinks");
            }
        }
    }
}
