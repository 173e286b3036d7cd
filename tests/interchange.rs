//! Interchange: g2o export → solve equals `full_batch`; TUM export round-trips.

use std::path::Path;
use std::process::Command;
use swslam::backend::batch::{graph_of_run, solve_graph, solve_graph_incremental};
use swslam::config::{Experiment, LmConfig, Mode, Variant};
use swslam::estimator::Snapshot;
use swslam::export::{load_tum, quaternion_to_yaw, yaw_to_quaternion, Graph};
use swslam::metrics::StepMetrics;
use swslam::runner::{run_variant, Observer};
use swslam::sim::Simulation;

/// Keeps the final trajectory of a run.
struct Final(Vec<(usize, swslam::geometry::Pose2)>);

impl Observer for Final {
    fn on_step(&mut self, _: &Snapshot, _: &StepMetrics) {}
    fn on_finish(&mut self, e: &swslam::estimator::Estimator, _: &swslam::metrics::RunSummary) {
        self.0 = e.trajectory();
    }
}

fn experiment(file: &str, steps: usize) -> Experiment {
    let mut e = Experiment::load(Path::new(file)).unwrap();
    e.config.motion.steps = steps;
    // A practically hard gauge, as `FIX` in g2o.
    e.config.backend.gauge_sigma = [1e-7; 3];
    e
}

#[test]
fn g2o_export_then_solve_gives_the_full_batch_optimum() {
    for file in ["experiments/seed.toml", "experiments/odometry.toml"] {
        let e = experiment(file, 40);
        let sim = Simulation::new(&e.config);
        let mut batch = Final(Vec::new());
        run_variant(&e, &Variant::builtin(Mode::FullBatch, 20), &sim, &mut batch);

        let graph = graph_of_run(&e, &sim).unwrap();
        let mut text = Vec::new();
        graph.write_g2o(&mut text).unwrap();
        let parsed =
            Graph::parse_g2o(Path::new("run.g2o"), std::str::from_utf8(&text).unwrap()).unwrap();
        assert_eq!(parsed, graph);
        let lm = LmConfig {
            max_iterations: 100,
            relative_cost_tolerance: 1e-12,
            step_tolerance: 1e-14,
            ..LmConfig::default()
        };
        let sol = solve_graph(&parsed, &lm).unwrap();
        assert!(!sol.report.stop.is_failure(), "{:?}", sol.report.stop);
        assert!(sol.report.chi2_after < sol.report.chi2_before);
        let worst = batch
            .0
            .iter()
            .map(|(k, p)| p.boxminus(&sol.states.pose(*k)).amax())
            .fold(0.0, f64::max);
        assert!(worst < 1e-5, "{file}: largest difference {worst}");
    }
}

#[test]
fn cli_exports_tum_that_gives_back_the_headings() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_swslam"))
        .args([
            "export",
            "experiments/seed.toml",
            "--variant",
            "window_prior",
            "--format",
            "tum",
            "--steps",
            "30",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let truth = load_tum(&out.join("truth.tum")).unwrap();
    let online = load_tum(&out.join("window_prior.online.tum")).unwrap();
    let final_traj = load_tum(&out.join("window_prior.final.tum")).unwrap();
    assert_eq!((truth.len(), online.len(), final_traj.len()), (30, 30, 30));
    // The reference trajectory turns 0.1 rad per step; the quaternions give it back.
    for (k, (t, p)) in truth.iter().enumerate() {
        assert_eq!(*t, k as f64);
        let expected = swslam::geometry::wrap_angle(0.1 * k as f64);
        assert!(
            (p.theta - expected).abs() < 1e-9,
            "{k}: {} vs {expected}",
            p.theta
        );
        assert!((quaternion_to_yaw(yaw_to_quaternion(p.theta)) - p.theta).abs() < 1e-12);
    }
    let text = std::fs::read_to_string(out.join("truth.tum")).unwrap();
    let first = text.lines().find(|l| !l.starts_with('#')).unwrap();
    assert_eq!(first.split_whitespace().count(), 8);
}

#[test]
fn cli_exports_g2o_and_solves_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let exp = Command::new(env!("CARGO_BIN_EXE_swslam"))
        .args([
            "export",
            "experiments/odometry.toml",
            "--format",
            "g2o",
            "--steps",
            "30",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        exp.status.success(),
        "{}",
        String::from_utf8_lossy(&exp.stderr)
    );
    let file = out.join("odometry.g2o");
    let text = std::fs::read_to_string(&file).unwrap();
    for tag in [
        "VERTEX_SE2 ",
        "VERTEX_XY ",
        "EDGE_SE2 ",
        "EDGE_SE2_XY ",
        "FIX 0",
    ] {
        assert!(text.contains(tag), "{tag}");
    }
    let o = Command::new(env!("CARGO_BIN_EXE_swslam"))
        .arg("solve")
        .arg(&file)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("initial chi2") && stdout.contains("final chi2"),
        "{stdout}"
    );
    // A malformed file is an input error naming the line.
    let bad = dir.path().join("bad.g2o");
    std::fs::write(&bad, "VERTEX_SE2 0 0 0\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_swslam"))
        .arg("solve")
        .arg(&bad)
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.g2o:1"));
}

#[test]
fn growing_the_graph_reaches_the_one_shot_optimum_of_a_large_problem() {
    // 300 poses: 900 pose dimensions, so the whole system goes to the sparse Cholesky.
    let e = experiment("experiments/odometry.toml", 300);
    let sim = Simulation::new(&e.config);
    let graph = graph_of_run(&e, &sim).unwrap();
    let lm = LmConfig {
        max_iterations: 100,
        relative_cost_tolerance: 1e-12,
        step_tolerance: 1e-14,
        ..LmConfig::default()
    };
    let one_shot = solve_graph(&graph, &lm).unwrap();
    assert!(!one_shot.report.stop.is_failure(), "{:?}", one_shot.report);
    for chunk in [37, 300, 1000] {
        let grown = solve_graph_incremental(&graph, &lm, chunk).unwrap();
        assert!(!grown.report.stop.is_failure(), "{:?}", grown.report);
        assert!(
            (grown.report.chi2_before - one_shot.report.chi2_before).abs()
                <= 1e-9 * one_shot.report.chi2_before,
            "both start from the graph's values"
        );
        let rel = (grown.report.chi2_after - one_shot.report.chi2_after).abs()
            / one_shot.report.chi2_after;
        assert!(
            rel < 1e-8,
            "chunk {chunk}: {:?} vs {:?}",
            grown.report,
            one_shot.report
        );
        let worst = graph
            .poses
            .iter()
            .map(|(k, _)| {
                grown
                    .states
                    .pose(*k)
                    .boxminus(&one_shot.states.pose(*k))
                    .amax()
            })
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "chunk {chunk}: largest difference {worst}");
    }
    assert!(solve_graph_incremental(&graph, &lm, 0).is_err());
}
