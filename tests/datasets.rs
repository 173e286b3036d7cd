//! The dataset parsers on the real files (never copied into the repository; they are read
//! from `SWSLAM_DATA_DIR`, by default `../shared/datasets`).
//!
//! Without the data these tests cannot check anything. They must not pass silently in CI:
//! when `CI` is set they fail with the "directory not found" message; elsewhere they print
//! how to get the data and return.

use std::collections::HashSet;
use std::path::PathBuf;

use swslam::VictoriaPark;
use swslam::{integrate_odometry, Mrclam, MRCLAM_ROBOTS as ROBOTS};
use swslam::{require_data_dir, DatasetError};

/// The data directory, or `None` (after telling why) when it is missing outside CI.
fn data_dir(test: &str) -> Option<PathBuf> {
    match require_data_dir() {
        Ok(dir) => Some(dir),
        Err(err) => {
            let in_ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "false");
            if in_ci {
                panic!("{err}");
            }
            eprintln!(
                "skipping {test}: {err}. The data are in the project's shared/datasets folder \
                 (Victoria Park from GTSAM's examples/Data, UTIAS MRCLAM dataset 6); \
                 point SWSLAM_DATA_DIR at it."
            );
            None
        }
    }
}

fn mrclam_dir(dir: PathBuf) -> PathBuf {
    dir.join("mrclam6")
}

#[test]
fn victoria_park_has_the_documented_structure() {
    let Some(dir) = data_dir("victoria_park_has_the_documented_structure") else {
        return;
    };
    let data = VictoriaPark::load(&dir.join("victoria_park/victoria_park.txt")).unwrap();
    assert_eq!(data.odometry.len(), 6968);
    assert_eq!(data.observations.len(), 3640);
    let chain = data.pose_chain().unwrap();
    assert_eq!(chain.len(), 6969);
    assert_eq!(chain.first(), Some(&0));
    let landmarks: HashSet<_> = data.observations.iter().map(|o| o.landmark).collect();
    assert_eq!(landmarks.len(), 151);
    // Shared id space: the chain skips exactly one id per landmark, so together they cover
    // 0..=last without holes.
    assert_eq!(chain.len() + landmarks.len(), chain[chain.len() - 1] + 1);
    // The noise is the same on every line.
    assert!(data
        .odometry
        .iter()
        .all(|o| o.covariance == [[1e-4, 0.0, 0.0], [0.0, 4e-6, 0.0], [0.0, 0.0, 4e-6]]));
    assert!(data
        .observations
        .iter()
        .all(|o| o.covariance == [[0.4, 0.0], [0.0, 0.4]]));
}

#[test]
fn mrclam_shared_tables() {
    let Some(dir) = data_dir("mrclam_shared_tables") else {
        return;
    };
    let m = Mrclam::load(&mrclam_dir(dir)).unwrap();
    assert_eq!(m.barcodes.len(), 20);
    assert_eq!(m.landmarks.len(), 15);
    let subjects: Vec<u32> = m.landmarks.iter().map(|l| l.subject).collect();
    assert_eq!(subjects, (6..=20).collect::<Vec<_>>());
    let robot_barcodes: Vec<u32> = m
        .barcodes
        .iter()
        .filter(|b| ROBOTS.contains(&b.subject))
        .map(|b| b.barcode)
        .collect();
    assert_eq!(robot_barcodes, vec![5, 14, 41, 32, 23]);
}

#[test]
fn mrclam_robot_1() {
    let Some(dir) = data_dir("mrclam_robot_1") else {
        return;
    };
    let dir = mrclam_dir(dir);
    let m = Mrclam::load(&dir).unwrap();
    let r = m.load_robot(&dir, 1).unwrap();
    assert_eq!(r.robot, 1);
    assert_eq!(r.groundtruth.len(), 49241);
    assert_eq!(r.odometry.len(), 61785);
    let total = r.measurements.len() + r.dropped.other_robots + r.dropped.unknown_barcodes;
    assert_eq!(total, 1942);
    eprintln!(
        "robot 1: {} landmark measurements, dropped {:?}",
        r.measurements.len(),
        r.dropped
    );
    assert!(r.dropped.other_robots > 0);
    assert_eq!(r.dropped.unknown_barcodes, 1, "barcode 43");
    assert!(r.measurements.iter().all(|z| (6..=20).contains(&z.subject)));
    // The documented trap: ground truth stops about 128 s before the odometry.
    let gt_end = r.groundtruth.last().unwrap().t;
    let odo_end = r.odometry.last().unwrap().t;
    assert!(
        (odo_end - gt_end - 128.0).abs() < 1.0,
        "{}",
        odo_end - gt_end
    );
    // Dead reckoning over the first 10 s moves the robot a plausible distance.
    let t0 = r.odometry[0].t;
    let (d, cov) = integrate_odometry(&r.odometry, t0, t0 + 10.0, 0.01, 0.01);
    let dist = d[0].hypot(d[1]);
    assert!(dist > 0.1 && dist < 3.0, "{d:?}");
    assert!(cov[0][0] > 0.0 && cov[2][2] > 0.0);
}

#[test]
fn mrclam_all_robots_load() {
    let Some(dir) = data_dir("mrclam_all_robots_load") else {
        return;
    };
    let dir = mrclam_dir(dir);
    let m = Mrclam::load(&dir).unwrap();
    for robot in ROBOTS {
        let r = m.load_robot(&dir, robot).unwrap();
        assert!(!r.groundtruth.is_empty() && !r.odometry.is_empty() && !r.measurements.is_empty());
        eprintln!(
            "robot {robot}: {} ground-truth poses, {} commands, {} landmark measurements, dropped {:?}",
            r.groundtruth.len(),
            r.odometry.len(),
            r.measurements.len(),
            r.dropped
        );
    }
    assert!(matches!(
        m.load_robot(&dir, 6),
        Err(DatasetError::Text(swslam::TextError::Invalid { .. }))
    ));
}

/// Runs a dataset experiment with `max_steps` through the estimator.
fn run_dataset(file: &str, max_steps: usize, mode: swslam::Mode) -> swslam::RunSummary {
    let mut e = swslam::Experiment::load(std::path::Path::new(file)).unwrap();
    if let Some(d) = e.config.dataset.as_mut() {
        d.max_steps = Some(max_steps);
    }
    let (source, notes) = swslam::load_source(&mut e, true).unwrap();
    assert!(!notes.is_empty());
    assert_eq!(source.steps.len(), max_steps);
    let v = swslam::Variant::builtin(mode, e.config.backend.window);
    swslam::run_variant(
        &e,
        &v,
        &source,
        &mut |s: &swslam::Snapshot, _: &swslam::StepMetrics| {
            assert!(s.estimate.is_finite());
        },
    )
}

#[test]
fn victoria_park_runs_as_a_step_source_against_the_batch_reference() {
    if data_dir("victoria_park_runs_as_a_step_source_against_the_batch_reference").is_none() {
        return;
    }
    // The reference is the batch solution of these steps; the full batch run ends on it.
    let batch = run_dataset(
        "experiments/victoria_park.toml",
        300,
        swslam::Mode::FullBatch,
    );
    assert!(batch.final_position_rmse < 0.05, "{batch:?}");
    let window = run_dataset(
        "experiments/victoria_park.toml",
        300,
        swslam::Mode::WindowPrior,
    );
    assert!(window.online_position_rmse.is_finite());
}

#[test]
fn mrclam_runs_as_a_step_source_against_vicon() {
    if data_dir("mrclam_runs_as_a_step_source_against_vicon").is_none() {
        return;
    }
    let batch = run_dataset("experiments/mrclam.toml", 300, swslam::Mode::FullBatch);
    // Range-bearing SLAM on the real data stays within a metre of Vicon.
    assert!(batch.final_position_rmse < 1.0, "{batch:?}");
    assert!(batch.mean_pose_nees.is_finite());
}

#[test]
fn victoria_park_grown_batch_solve_reaches_the_optimum() {
    if data_dir("victoria_park_grown_batch_solve_reaches_the_optimum").is_none() {
        return;
    }
    let mut e =
        swslam::Experiment::load(std::path::Path::new("experiments/victoria_park.toml")).unwrap();
    let (source, _) = swslam::load_source(&mut e, false).unwrap();
    assert!(source.steps.iter().all(|s| s.truth.is_none()));
    let graph = swslam::odometry_graph(&e.config, &source, swslam::Pose2::new(0.0, 0.0, 0.0));
    let lm = swslam::LmConfig {
        max_iterations: 100,
        ..swslam::LmConfig::default()
    };
    let grown =
        swslam::solve_graph_incremental(&graph, &lm, std::num::NonZeroUsize::new(500).unwrap())
            .unwrap();
    // 28184 residuals, 21206 unknowns: chi2 near its 6978 degrees of freedom.
    let chi2 = grown.report.chi2_after;
    assert!((5000.0..8000.0).contains(&chi2), "{:?}", grown.report);
    assert!(grown.report.chi2_before > 1e8);
}

/// `solve EXPERIMENT` (the dataset's graph from the odometry initial guess, one LM or grown
/// `chunk` poses at a time) and the online full batch, run pose by pose from the front-end,
/// minimise the same objective: the same sensor model, noise and odometry information. They
/// must end at the same χ².
fn solve_and_online_full_batch_agree(file: &str, chunk: Option<usize>) {
    let path = std::path::Path::new(file);
    let mut e = swslam::Experiment::load(path).unwrap();
    let (source, _) = swslam::load_source(&mut e, false).unwrap();
    let p = e.config.motion.initial_pose;
    let graph = swslam::odometry_graph(&e.config, &source, swslam::Pose2::new(p[0], p[1], p[2]));
    let lm = swslam::LmConfig {
        max_iterations: 100,
        ..swslam::LmConfig::default()
    };
    let solved = match chunk {
        None => swslam::solve_graph(&graph, &lm),
        Some(c) => swslam::solve_graph_incremental(&graph, &lm, c.try_into().unwrap()),
    }
    .unwrap();
    let v = swslam::Variant::builtin(swslam::Mode::FullBatch, e.config.backend.window);
    let online = swslam::run_variant(
        &e,
        &v,
        &source,
        &mut |_: &swslam::Snapshot, _: &swslam::StepMetrics| {},
    );
    let (a, b) = (solved.report.chi2_after, online.final_cost);
    assert!(
        (a - b).abs() <= 1e-6 * a,
        "{file}: solve ends at χ² {a}, the online full batch at {b}"
    );
}

#[test]
fn mrclam_solve_and_the_online_full_batch_end_at_the_same_chi2() {
    if data_dir("mrclam_solve_and_the_online_full_batch_end_at_the_same_chi2").is_some() {
        solve_and_online_full_batch_agree("experiments/mrclam.toml", None);
    }
}

#[test]
fn victoria_park_solve_and_the_online_full_batch_end_at_the_same_chi2() {
    if data_dir("victoria_park_solve_and_the_online_full_batch_end_at_the_same_chi2").is_some() {
        solve_and_online_full_batch_agree("experiments/victoria_park.toml", Some(500));
    }
}
