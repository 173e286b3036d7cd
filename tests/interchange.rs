//! Interchange: g2o export → solve equals `full_batch`; a g2o file is minimised under g2o's
//! own error; TUM export round-trips; `bench --csv` has every step's time, and bench's rows
//! summarise those times.

mod common;

use std::num::NonZeroUsize;
use std::path::Path;
use std::process::Command;
use swslam::{
    frontend_estimates, load_tum, parse_g2o, quaternion_to_yaw, run_variant, simulate, solve_graph,
    solve_graph_incremental, write_g2o, yaw_to_quaternion, Experiment, Graph, LmConfig, Mode,
    Observer, Snapshot, Source, StepMetrics, Variant,
};

/// Keeps the final trajectory of a run.
struct Final(Vec<(usize, swslam::Pose2)>);

impl Observer for Final {
    fn on_step(&mut self, _: &Snapshot, _: &StepMetrics) {}
    fn on_finish(&mut self, e: &swslam::Estimator, _: &swslam::RunSummary) {
        self.0 = e.trajectory();
    }
}

/// The measurement graph of a simulated run, from the front-end's estimates.
fn run_graph(e: &Experiment, sim: &Source) -> Graph {
    Graph::of_steps(&e.config, &sim.steps, &frontend_estimates(e, sim))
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
        let sim = simulate(&e.config);
        let mut batch = Final(Vec::new());
        run_variant(&e, &Variant::builtin(Mode::FullBatch, 20), &sim, &mut batch);

        let graph = run_graph(&e, &sim);
        let mut text = Vec::new();
        write_g2o(&graph, &mut text).unwrap();
        let parsed = parse_g2o(Path::new("run.g2o"), std::str::from_utf8(&text).unwrap()).unwrap();
        assert_eq!(parsed.poses, graph.poses);
        assert_eq!(parsed.observations, graph.observations);
        // Written in g2o's convention, read back as g2o: the same objective.
        let (a, b) = (
            swslam::graph_chi2(&graph).unwrap(),
            swslam::graph_chi2(&parsed).unwrap(),
        );
        assert!(
            (a - b).abs() <= 1e-9 * a,
            "{file}: χ² {a} written, {b} read"
        );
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
        let expected = swslam::wrap_angle(0.1 * k as f64);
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
    let sim = simulate(&e.config);
    let graph = run_graph(&e, &sim);
    let lm = LmConfig {
        max_iterations: 100,
        relative_cost_tolerance: 1e-12,
        step_tolerance: 1e-14,
        ..LmConfig::default()
    };
    let one_shot = solve_graph(&graph, &lm).unwrap();
    assert!(!one_shot.report.stop.is_failure(), "{:?}", one_shot.report);
    for chunk in [37, 300, 1000] {
        let grown =
            solve_graph_incremental(&graph, &lm, NonZeroUsize::new(chunk).unwrap()).unwrap();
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
}

/// g2o's EDGE_SE2 error written out by hand: the translation residual rotated into the
/// measurement's frame, `R(zθ)ᵀ (R(θᵢ)ᵀ (tⱼ − tᵢ) − z_t)`, the heading residual wrapped.
fn g2o_edge_se2_error(xi: [f64; 3], xj: [f64; 3], z: [f64; 3]) -> [f64; 3] {
    let (si, ci) = xi[2].sin_cos();
    let (dx, dy) = (xj[0] - xi[0], xj[1] - xi[1]);
    // R(θᵢ)ᵀ (tⱼ − tᵢ) − z_t
    let (ux, uy) = (ci * dx + si * dy - z[0], -si * dx + ci * dy - z[1]);
    let (sz, cz) = z[2].sin_cos();
    let mut a = xj[2] - xi[2] - z[2];
    while a > std::f64::consts::PI {
        a -= 2.0 * std::f64::consts::PI;
    }
    while a <= -std::f64::consts::PI {
        a += 2.0 * std::f64::consts::PI;
    }
    [cz * ux + sz * uy, -sz * ux + cz * uy, a]
}

/// g2o's EDGE_SE2_XY error: `R(θᵢ)ᵀ (l − tᵢ) − z`.
fn g2o_edge_se2_xy_error(xi: [f64; 3], l: [f64; 2], z: [f64; 2]) -> [f64; 2] {
    let (s, c) = xi[2].sin_cos();
    let (dx, dy) = (l[0] - xi[0], l[1] - xi[1]);
    [c * dx + s * dy - z[0], -s * dx + c * dy - z[1]]
}

fn quadratic<const N: usize>(e: [f64; N], info: [[f64; N]; N]) -> f64 {
    (0..N)
        .map(|i| (0..N).map(|j| e[i] * info[i][j] * e[j]).sum::<f64>())
        .sum()
}

/// The χ² g2o computes for the small file below, at `poses` (ids 0, 1, 2) and `l` (id 3).
fn hand_chi2(poses: [[f64; 3]; 3], l: [f64; 2]) -> f64 {
    let odo_info = [[400.0, 30.0, 0.0], [30.0, 2500.0, 0.0], [0.0, 0.0, 900.0]];
    let xy_info = [[50.0, 10.0], [10.0, 200.0]];
    quadratic(
        g2o_edge_se2_error(poses[0], poses[1], [1.0, 0.2, 0.9]),
        odo_info,
    ) + quadratic(
        g2o_edge_se2_error(poses[1], poses[2], [0.8, -0.1, 1.3]),
        odo_info,
    ) + quadratic(g2o_edge_se2_xy_error(poses[0], l, [1.5, 1.1]), xy_info)
        + quadratic(g2o_edge_se2_xy_error(poses[1], l, [0.9, 0.3]), xy_info)
        + quadratic(g2o_edge_se2_xy_error(poses[2], l, [-0.2, -0.6]), xy_info)
}

const SMALL_G2O: &str = "\
VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1.1 0.1 0.8
VERTEX_SE2 2 1.5 1.0 2.3
VERTEX_XY 3 1.6 1.0
FIX 0
EDGE_SE2 0 1 1.0 0.2 0.9 400 30 0 2500 0 900
EDGE_SE2 1 2 0.8 -0.1 1.3 400 30 0 2500 0 900
EDGE_SE2_XY 0 3 1.5 1.1 50 10 200
EDGE_SE2_XY 1 3 0.9 0.3 50 10 200
EDGE_SE2_XY 2 3 -0.2 -0.6 50 10 200
";

#[test]
fn a_g2o_file_is_minimised_under_g2os_own_error() {
    // Rotated odometry measurements (0.9 and 1.3 rad) and anisotropic, correlated
    // information: g2o's error and the component-wise `between ⊟ z` differ here.
    let graph = parse_g2o(Path::new("small.g2o"), SMALL_G2O).unwrap();
    let initial = [[0.0, 0.0, 0.0], [1.1, 0.1, 0.8], [1.5, 1.0, 2.3]];
    let expected = hand_chi2(initial, [1.6, 1.0]);
    let chi2 = swslam::graph_chi2(&graph).unwrap();
    assert!(
        (chi2 - expected).abs() <= 1e-9 * expected,
        "{chi2} vs {expected}"
    );

    let lm = LmConfig {
        max_iterations: 100,
        relative_cost_tolerance: 1e-15,
        step_tolerance: 1e-15,
        ..LmConfig::default()
    };
    let sol = solve_graph(&graph, &lm).unwrap();
    let at = |k: usize| {
        let p = sol.states.pose(k);
        [p.x, p.y, p.theta]
    };
    let l = sol.states.landmark(3);
    let poses = [at(0), at(1), at(2)];
    let l = [l.x, l.y];
    let best = hand_chi2(poses, l);
    assert!(
        (sol.report.chi2_after - best).abs() <= 1e-9 * best.max(1e-12),
        "reported {} vs by hand {best}",
        sol.report.chi2_after
    );
    assert_eq!(poses[0], initial[0], "FIX 0 holds the first pose");
    // The solution is a minimum of g2o's objective: no free coordinate lowers it.
    let h = 1e-5;
    for k in 1..3 {
        for c in 0..3 {
            for d in [-h, h] {
                let mut moved = poses;
                moved[k][c] += d;
                assert!(
                    hand_chi2(moved, l) >= best - 1e-9,
                    "pose {k} coordinate {c}"
                );
            }
        }
    }
    for c in 0..2 {
        for d in [-h, h] {
            let mut moved = l;
            moved[c] += d;
            assert!(
                hand_chi2(poses, moved) >= best - 1e-9,
                "landmark coordinate {c}"
            );
        }
    }
    // Minimising the component-wise error instead lands elsewhere on this file.
    let mut between = graph.clone();
    between.odometry_residual = swslam::OdometryResidual::Between;
    let other = solve_graph(&between, &lm).unwrap();
    let p = other.states.pose(2);
    let q = other.states.landmark(3);
    let theirs = hand_chi2(
        [
            at(0),
            [
                other.states.pose(1).x,
                other.states.pose(1).y,
                other.states.pose(1).theta,
            ],
            [p.x, p.y, p.theta],
        ],
        [q.x, q.y],
    );
    assert!(
        theirs > best + 1e-6,
        "g2o's objective {best} vs {theirs} at the other minimum"
    );
}

/// The nearest-rank `q`-quantile of `v`, in microseconds, as `swslam bench` reports it.
fn quantile_us(v: &[f64], q: f64) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1] * 1e6
}

#[test]
fn cli_bench_writes_each_steps_time_to_its_csv_and_their_quantiles_to_its_rows() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("times.csv");
    let o = common::swslam(
        &[
            "bench",
            "experiments/seed.toml",
            "--variant",
            "window_prior_rt",
            "--steps",
            "40",
            "--windows",
            "5,10",
            "--csv",
            csv.to_str().unwrap(),
        ],
        common::LIMIT,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("variant,window,step,seconds,iterations"));
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), 80);
    for (i, r) in rows.iter().enumerate() {
        assert_eq!(r.len(), 5, "{r:?}");
        assert_eq!(r[0], "window_prior_rt");
        assert_eq!(r[1], if i < 40 { "5" } else { "10" });
        assert_eq!(r[2].parse::<usize>().unwrap(), i % 40);
        assert!(r[3].parse::<f64>().unwrap() > 0.0, "{r:?}");
        assert!(r[4].parse::<usize>().is_ok(), "{r:?}");
    }
    // The header names median, p10 and p90 in that order, and each window's row reports
    // those quantiles of the steps the CSV holds (to the 0.1 us printed).
    let header: Vec<&str> = stdout
        .lines()
        .find(|l| l.starts_with("run"))
        .unwrap_or_else(|| panic!("{stdout}"))
        .split("  ")
        .map(str::trim)
        .filter(|c| !c.is_empty())
        .collect();
    assert_eq!(&header[1..5], ["steps", "median us", "p10 us", "p90 us"]);
    for (w, steps) in [("5", &rows[..40]), ("10", &rows[40..])] {
        let label = format!("window_prior_rt W={w} ");
        let row = stdout
            .lines()
            .find(|l| l.starts_with(&label))
            .unwrap_or_else(|| panic!("no row {label}: {stdout}"));
        let cells: Vec<f64> = row
            .split_whitespace()
            .skip(2)
            .take(4)
            .map(|c| c.parse().unwrap())
            .collect();
        assert_eq!(cells[0], 40.0, "{row}");
        let seconds: Vec<f64> = steps.iter().map(|r| r[3].parse().unwrap()).collect();
        for (cell, q) in cells[1..].iter().zip([0.5, 0.1, 0.9]) {
            let expected = quantile_us(&seconds, q);
            assert!(
                (cell - expected).abs() <= 0.1,
                "{row}: q {q} is {expected} us"
            );
        }
        assert!(cells[2] <= cells[1] && cells[1] <= cells[3], "{row}");
    }
    assert!(!stdout.contains("core"), "{stdout}");
}
