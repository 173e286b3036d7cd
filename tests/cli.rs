//! Bad input: a clear message, exit code 2, and nothing left behind. Every run has a time
//! limit.

mod common;

use std::path::Path;
use std::process::Output;

const SEED: &str = include_str!("../experiments/seed.toml");

fn swslam(args: &[&str]) -> Output {
    common::swslam(args, common::LIMIT)
}

/// Writes `text` as an experiment, runs `ablate` on it, returns (stderr, exit code) and
/// checks that no output directory was created.
fn ablate_rejects(text: &str) -> (String, i32) {
    let dir = tempfile::tempdir().unwrap();
    let exp = dir.path().join("bad.toml");
    std::fs::write(&exp, text).unwrap();
    let out = dir.path().join("out");
    let o = swslam(&[
        "ablate",
        exp.to_str().unwrap(),
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!out.exists(), "bad input left {} behind", out.display());
    (
        String::from_utf8_lossy(&o.stderr).into_owned(),
        o.status.code().unwrap_or(-1),
    )
}

#[test]
fn syntax_error_names_file_line_and_column() {
    let (err, code) = ablate_rejects(&SEED.replacen("window = 20", "window = = 20", 1));
    let line = SEED
        .lines()
        .position(|l| l.starts_with("window = 20"))
        .unwrap()
        + 1;
    assert_eq!(code, 2);
    assert!(err.contains(&format!("bad.toml:{line}:")), "{err}");
}

#[test]
fn unknown_key_names_the_key_and_line() {
    let (err, code) = ablate_rejects(&SEED.replacen("[backend]\n", "[backend]\nwindwo = 3\n", 1));
    assert_eq!(code, 2);
    assert!(err.contains("unknown field `windwo`"), "{err}");
}

#[test]
fn invalid_values_name_the_key() {
    for (from, to, key) in [
        (
            "noise_sigma = 0.05",
            "noise_sigma = -0.05",
            "sensor.noise_sigma",
        ),
        ("window = 20", "window = 1", "backend.window"),
        ("steps = 100", "steps = 0", "motion.steps"),
        ("range = 3.0", "range = nan", "sensor.range"),
        // Magnitudes whose χ² or trajectory would overflow.
        (
            "noise_sigma = 0.05",
            "noise_sigma = 1e-300",
            "sensor.noise_sigma",
        ),
        (
            "noise_sigma = 0.05",
            "noise_sigma = 1e300",
            "sensor.noise_sigma",
        ),
        (
            "control = [0.6, 0.1, 0.1]",
            "control = [1e308, 0.1, 0.1]",
            "motion.control",
        ),
        // Every step would be a tracking loss.
        ("min_tracked = 2", "min_tracked = 6", "frontend.min_tracked"),
    ] {
        let (err, code) = ablate_rejects(&SEED.replacen(from, to, 1));
        assert_eq!(code, 2, "{to}");
        assert!(err.contains(&format!("`{key}`")), "{to}: {err}");
    }
}

#[test]
fn missing_experiment_file_is_an_input_error() {
    let o = swslam(&["run", "no/such/file.toml", "--quiet"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no/such/file.toml"));
}

#[test]
fn unknown_variant_is_an_input_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = swslam(&[
        "run",
        "experiments/seed.toml",
        "--variant",
        "magic",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--variant magic"));
    // Every built-in variant is offered, then the experiment's own.
    for m in swslam::Mode::ALL {
        assert!(err.contains(m.name()), "{} missing: {err}", m.name());
    }
    assert!(err.contains("window_no_prior_anchored"), "{err}");
    assert!(!out.exists());
}

#[test]
fn existing_output_needs_force() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let args = |force: bool| {
        let mut a = vec![
            "run",
            "experiments/seed.toml",
            "--variant",
            "frontend_only",
            "--steps",
            "5",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ];
        if force {
            a.push("--force");
        }
        a.into_iter().map(String::from).collect::<Vec<_>>()
    };
    let run = |force| {
        let a = args(force);
        swslam(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    assert!(run(false).status.success());
    let file = out.join("frontend_only.rrd");
    let before = std::fs::metadata(&file).unwrap().modified().unwrap();
    let o = run(false);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--force"));
    assert_eq!(
        std::fs::metadata(&file).unwrap().modified().unwrap(),
        before
    );
    assert!(run(true).status.success());
    // No temporary files are left beside the outputs.
    let mut names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["frontend_only.rrd", "run.json", "summary.csv"]);
}

#[test]
fn ablate_writes_every_variant_compare_and_summary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = swslam(&[
        "ablate",
        "experiments/seed.toml",
        "--steps",
        "8",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "frontend_only.rrd",
        "full_batch.rrd",
        "window_no_prior.rrd",
        "window_prior.rrd",
        "window_map.rrd",
        "compare.rrd",
        "summary.csv",
    ] {
        assert!(Path::new(&out.join(f)).exists(), "{f}");
    }
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    // Undefined metrics are empty fields: the front-end has no landmark covariance, so no
    // landmark NEES.
    assert!(!csv.contains("NaN"), "{csv}");
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let column = header
        .iter()
        .position(|h| *h == "mean_landmark_nees")
        .unwrap();
    let frontend = csv
        .lines()
        .find(|l| l.starts_with("frontend_only,"))
        .unwrap();
    assert_eq!(frontend.split(',').nth(column), Some(""), "{frontend}");
    let mut lines = csv.lines();
    assert!(lines
        .next()
        .unwrap()
        .starts_with("variant,online_position_rmse_m,"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 5);
    for r in rows {
        let cells: Vec<&str> = r.split(',').collect();
        let rmse: f64 = cells[1].parse().unwrap();
        assert!(rmse.is_finite() && rmse > 0.0 && rmse < 1.0, "{r}");
    }
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("window_prior") && table.contains("online pos RMSE"));
}

/// The rows of a `summary.csv` without its wall-clock columns (if any), which differ
/// between any two runs.
fn summary_without_timing(csv: &str) -> Vec<Vec<String>> {
    let mut lines = csv.lines().map(|l| l.split(',').collect::<Vec<_>>());
    let header = lines.next().unwrap();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].ends_with("_step_ms"))
        .collect();
    std::iter::once(header)
        .chain(lines)
        .map(|cells| keep.iter().map(|&i| cells[i].to_string()).collect())
        .collect()
}

/// The size and bytes per step `swslam` reported for `file` on stderr (`wrote PATH
/// (1.23 MiB, 12.9 KiB/step over N steps)`).
fn reported_size(stderr: &str, file: &Path, steps: usize) -> (f64, f64) {
    let prefix = format!("wrote {} (", file.display());
    let line = stderr
        .lines()
        .find(|l| l.starts_with(&prefix))
        .unwrap_or_else(|| panic!("no size reported for {}: {stderr}", file.display()));
    assert!(
        line.ends_with(&format!("/step over {steps} steps)")),
        "{line}"
    );
    let bytes = |text: &str| {
        let (value, unit) = text.trim().split_once(' ').unwrap();
        let scale = match unit {
            "B" => 1.0,
            "KiB" => 1024.0,
            "MiB" => 1024.0 * 1024.0,
            _ => panic!("{line}"),
        };
        value.parse::<f64>().unwrap() * scale
    };
    let (size, rest) = line[prefix.len()..].split_once(',').unwrap();
    let (per_step, _) = rest.split_once("/step").unwrap();
    (bytes(size), bytes(per_step))
}

#[test]
fn record_every_thins_the_recordings_but_not_the_summary() {
    let dir = tempfile::tempdir().unwrap();
    let ablate = |name: &str, every: &str| {
        let out = dir.path().join(name);
        let o = swslam(&[
            "ablate",
            "experiments/seed.toml",
            "--steps",
            "20",
            "--quiet",
            "--no-timing",
            "--record-every",
            every,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (out, String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (full, full_err) = ablate("full", "1");
    let (thin, thin_err) = ablate("thin", "5");
    for f in [
        "frontend_only.rrd",
        "full_batch.rrd",
        "window_no_prior.rrd",
        "window_prior.rrd",
        "compare.rrd",
    ] {
        let size = |dir: &Path| std::fs::metadata(dir.join(f)).unwrap().len() as f64;
        // 5 of 20 steps in full (0, 5, 10, 15, 19). Every recording also holds about
        // 160 KiB that do not grow with the steps, which dominate for the front-end's
        // small maps; the window variants' maps (and so compare.rrd) shrink by half.
        let most = if f.starts_with("window") || f == "compare.rrd" {
            0.6
        } else {
            0.95
        };
        assert!(
            size(&thin) < most * size(&full),
            "{f}: {} B with K = 5, {} B with K = 1",
            size(&thin),
            size(&full)
        );
        // The reported size is the file's, to three digits.
        for (dir, err) in [(&full, &full_err), (&thin, &thin_err)] {
            let (total, per_step) = reported_size(err, &dir.join(f), 20);
            let close = |a: f64, b: f64| (a - b).abs() <= 0.01 * b;
            assert!(
                close(total, size(dir)) && close(per_step, size(dir) / 20.0),
                "{f}: reported {total} B, {per_step} B/step; file {} B",
                size(dir)
            );
        }
    }
    let summary = |dir: &Path| {
        summary_without_timing(&std::fs::read_to_string(dir.join("summary.csv")).unwrap())
    };
    assert_eq!(summary(&full).len(), 6);
    assert_eq!(summary(&thin), summary(&full));
    // Under --no-timing the summary has no timing columns at all.
    let header = std::fs::read_to_string(full.join("summary.csv")).unwrap();
    let header = header.lines().next().unwrap();
    assert!(
        header.contains("mean_iterations") && !header.contains("_ms"),
        "{header}"
    );
}

#[test]
fn no_record_writes_the_summary_and_no_recording() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    // A recording from an earlier run: not written, so not in the way and left alone.
    std::fs::write(out.join("window_prior.rrd"), "earlier").unwrap();
    let ablate = || {
        swslam(&[
            "ablate",
            "experiments/seed.toml",
            "--steps",
            "8",
            "--quiet",
            "--no-record",
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let o = ablate();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["run.json", "summary.csv", "window_prior.rrd"]);
    assert_eq!(
        std::fs::read_to_string(out.join("window_prior.rrd")).unwrap(),
        "earlier"
    );
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    assert_eq!(csv.lines().count(), 6, "{csv}");
    assert!(String::from_utf8_lossy(&o.stdout).contains("window_prior"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains(".rrd"), "{err}");
    // summary.csv is still written, so it still needs --force.
    let again = ablate();
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("summary.csv"));

    // `run --no-record` writes the summary and its sidecar too, and no recording.
    let summary_only = dir.path().join("summary-only");
    let o = swslam(&[
        "run",
        "experiments/seed.toml",
        "--variant",
        "frontend_only",
        "--steps",
        "5",
        "--quiet",
        "--no-record",
        "--out",
        summary_only.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("frontend_only"));
    let mut names: Vec<_> = std::fs::read_dir(&summary_only)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["run.json", "summary.csv"]);
}

/// The value of `column` in the row of `variant` of a `summary.csv`.
fn summary_cell(csv: &str, variant: &str, column: &str) -> String {
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let i = header
        .iter()
        .position(|h| *h == column)
        .unwrap_or_else(|| panic!("no column {column} in {header:?}"));
    let row = csv
        .lines()
        .find(|l| l.starts_with(&format!("{variant},")))
        .unwrap_or_else(|| panic!("no row {variant}: {csv}"));
    row.split(',').nth(i).unwrap().to_string()
}

#[test]
fn the_summary_is_written_at_full_precision_with_its_anees_verdict_and_a_sidecar() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = swslam(&[
        "run",
        "experiments/seed.toml",
        "--variant",
        "window_prior",
        "--steps",
        "30",
        "--seed",
        "3",
        "--quiet",
        "--no-record",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    // Shortest round-trip numbers: more digits than the printed table's four.
    let rmse = summary_cell(&csv, "window_prior", "online_position_rmse_m");
    assert!(rmse.len() > 8, "{rmse}");
    let rmse: f64 = rmse.parse().unwrap();
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains(&format!("{rmse:.4}")), "{table}");
    // The single run's ANEES: the mean of K per-step NEES, bounds χ²_{3K}(0.025)/K and
    // χ²_{3K}(0.975)/K, and whether the mean lies between them.
    let k: usize = summary_cell(&csv, "window_prior", "pose_nees_steps")
        .parse()
        .unwrap();
    assert_eq!(k, 30);
    let (lower, upper) = swslam::anees_bounds(3, k, 0.95);
    let cell = |c: &str| summary_cell(&csv, "window_prior", c);
    assert_eq!(cell("pose_anees_lower").parse::<f64>().unwrap(), lower);
    assert_eq!(cell("pose_anees_upper").parse::<f64>().unwrap(), upper);
    let nees: f64 = cell("mean_pose_nees").parse().unwrap();
    assert_eq!(
        cell("pose_anees_inside"),
        (lower <= nees && nees <= upper).to_string()
    );
    let lk: usize = cell("landmark_nees_steps").parse().unwrap();
    assert!(lk > 0);
    assert_eq!(
        cell("landmark_anees_upper").parse::<f64>().unwrap(),
        swslam::anees_bounds(2, lk, 0.95).1
    );
    // run.json: the build, the seed, the command line and the configuration.
    let json = std::fs::read_to_string(out.join("run.json")).unwrap();
    for needle in [
        "\"version\": \"",
        "\"commit\": \"",
        "\"seed\": 3,",
        "\"command\": \"run\"",
        "\"--steps\",",
        "steps = 30",
        "\"summary.csv\"",
    ] {
        assert!(json.contains(needle), "{needle} not in {json}");
    }
}

#[test]
fn montecarlo_prints_the_pose_heading_and_landmark_anees_of_its_summary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mc");
    let o = swslam(&[
        "montecarlo",
        "experiments/seed.toml",
        "--runs",
        "2",
        "--steps",
        "20",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let csv = std::fs::read_to_string(out.join("montecarlo_summary.csv")).unwrap();
    let table = String::from_utf8_lossy(&o.stdout);
    let header = table
        .lines()
        .find(|l| l.starts_with("variant"))
        .unwrap_or_else(|| panic!("no table header: {table}"));
    let at = |name: &str| {
        header
            .find(name)
            .unwrap_or_else(|| panic!("no {name} column: {header}"))
    };
    // In this order, each as "ANEES [lower, upper] verdict".
    assert!(at("pose ANEES") < at("heading ANEES"), "{header}");
    assert!(at("heading ANEES") < at("landmark ANEES"), "{header}");
    for variant in ["full_batch", "window_prior"] {
        let row = table
            .lines()
            .find(|l| l.starts_with(&format!("{variant} ")))
            .unwrap_or_else(|| panic!("no row {variant}: {table}"));
        let cell = |c: &str| summary_cell(&csv, variant, c).parse::<f64>().unwrap();
        let verdict = |c: &str| {
            if summary_cell(&csv, variant, &format!("{c}_inside")) == "true" {
                "inside"
            } else {
                "outside"
            }
        };
        let shown: Vec<String> = ["pose_anees", "heading_anees", "landmark_anees"]
            .iter()
            .map(|c| {
                format!(
                    "{:.2} [{:.2}, {:.2}] {}",
                    cell(c),
                    cell(&format!("{c}_lower")),
                    cell(&format!("{c}_upper")),
                    verdict(c)
                )
            })
            .collect();
        let mut from = 0;
        for s in &shown {
            let i = row[from..]
                .find(s.as_str())
                .unwrap_or_else(|| panic!("{s} not after column {from} of {row}"));
            from += i + s.len();
        }
        // Heading has 1 degree of freedom, the pose 3: their bounds differ.
        assert_ne!(shown[0], shown[1], "{row}");
    }
}

#[test]
fn a_world_the_robot_never_sees_warns_and_reports_no_nees() {
    let dir = tempfile::tempdir().unwrap();
    let exp = dir.path().join("unseen.toml");
    // The grid 100 m away from the circle.
    let text = SEED
        .replacen("x_range = [0.0, 20.0]", "x_range = [100.0, 120.0]", 1)
        .replacen("y_range = [0.0, 20.0]", "y_range = [100.0, 120.0]", 1);
    std::fs::write(&exp, text).unwrap();
    let out = dir.path().join("out");
    let o = swslam(&[
        "ablate",
        exp.to_str().unwrap(),
        "--steps",
        "40",
        "--quiet",
        "--no-record",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    for v in ["frontend_only", "full_batch", "window_prior", "window_map"] {
        assert!(
            err.contains(&format!("warning: {v} lost tracking on 39 of 40 steps")),
            "{err}"
        );
    }
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    for v in [
        "full_batch",
        "window_no_prior",
        "window_prior",
        "window_map",
    ] {
        // Only the known first pose had a covariance: no NEES, no verdict.
        assert_eq!(summary_cell(&csv, v, "mean_pose_nees"), "", "{csv}");
        assert_eq!(summary_cell(&csv, v, "pose_anees_inside"), "", "{csv}");
        assert!(
            !summary_cell(&csv, v, "final_cost").starts_with('-'),
            "{csv}"
        );
    }
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(!table.contains("-0.00"), "{table}");
}

#[test]
fn a_seeing_robot_gets_no_tracking_warning() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = swslam(&[
        "run",
        "experiments/seed.toml",
        "--variant",
        "window_prior",
        "--steps",
        "20",
        "--quiet",
        "--no-record",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success() && !err.contains("warning"), "{err}");
}

#[test]
fn a_key_the_sensor_model_ignores_is_refused() {
    let rb = SEED.replacen(
        "[sensor]\n",
        "[sensor]\nmodel = \"range_bearing\"\nrange_sigma = 0.1\nbearing_sigma = 0.05\n",
        1,
    );
    let (err, code) = ablate_rejects(&rb);
    assert_eq!(code, 2);
    assert!(
        err.contains("`sensor.noise_sigma`: is ignored")
            && err.contains("range_bearing")
            && err.contains("range_sigma and sensor.bearing_sigma"),
        "{err}"
    );
    let xy = SEED.replacen("[sensor]\n", "[sensor]\nrange_sigma = 0.1\n", 1);
    let (err, code) = ablate_rejects(&xy);
    assert_eq!(code, 2);
    assert!(err.contains("`sensor.range_sigma`: is ignored"), "{err}");
    let random = SEED.replacen("kind = \"grid\"", "kind = \"random\"\ndensity = 0.5", 1);
    let (err, code) = ablate_rejects(&random);
    assert_eq!(code, 2);
    assert!(
        err.contains("`world.spacing`: is ignored: world.kind = \"random\" does not use it"),
        "{err}"
    );
}

#[test]
fn bad_recording_options_are_usage_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let out = out.to_str().unwrap();
    for (args, message) in [
        (
            vec!["run", "--record-every", "0"],
            "'--record-every <K>': must be at least 1",
        ),
        (
            vec!["ablate", "--record-every", "0"],
            "'--record-every <K>': must be at least 1",
        ),
        (vec!["run", "--no-record", "--connect"], "--no-record"),
    ] {
        let mut a = args.clone();
        a.extend([
            "experiments/seed.toml",
            "--steps",
            "5",
            "--quiet",
            "--out",
            out,
        ]);
        let o = swslam(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(message), "{args:?}: {err}");
        assert!(!Path::new(out).exists(), "{args:?} left {out} behind");
    }
}

/// Runs `args` and checks that it failed as bad input (exit code 2) with one line
/// containing every one of `needles`, leaving `out` uncreated; returns the line.
fn refused(args: &[&str], out: &Path, needles: &[&str]) -> String {
    let o = swslam(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    for n in needles {
        assert!(err.contains(n), "expected `{n}` in: {err}");
    }
    assert!(!out.exists(), "{args:?} left {} behind", out.display());
    err
}

#[test]
fn steps_that_cannot_fit_in_memory_are_refused_up_front() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let err = refused(
        &[
            "run",
            "experiments/seed.toml",
            "--steps",
            "100000000000",
            "--quiet",
            "--out",
            o,
        ],
        &out,
        &[
            "--steps 100000000000: a run of 100000000000 steps needs about",
            "GiB of memory",
            "available; use fewer steps",
        ],
    );
    assert!(err.contains("/step"), "{err}");
    // The same from the experiment file names its key.
    let exp = dir.path().join("huge.toml");
    std::fs::write(
        &exp,
        SEED.replacen("steps = 100", "steps = 100000000000", 1),
    )
    .unwrap();
    refused(
        &["ablate", exp.to_str().unwrap(), "--quiet", "--out", o],
        &out,
        &["invalid value for `motion.steps`"],
    );
}

#[test]
fn a_bad_connect_url_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    refused(
        &[
            "run",
            "experiments/seed.toml",
            "--steps",
            "5",
            "--quiet",
            "--connect",
            "http://bad url",
            "--out",
            out.to_str().unwrap(),
        ],
        &out,
        &["--connect http://bad url: not a Rerun proxy URL"],
    );
}

/// Writes an experiment on a dataset in `data` (a folder with `victoria_park/` or
/// `mrclam6/`), from the repository's experiment `base`.
fn dataset_experiment(dir: &Path, base: &str, kind: &str, data: &Path) -> std::path::PathBuf {
    let text = std::fs::read_to_string(format!("experiments/{base}")).unwrap();
    let line = format!("kind = \"{kind}\"");
    let text = text.replacen(&line, &format!("{line}\ndir = \"{}\"", data.display()), 1);
    let exp = dir.join(base);
    std::fs::write(&exp, text).unwrap();
    exp
}

/// A small Victoria Park file: `odometry` lines (dx per step) between observed landmarks.
fn victoria_park(data: &Path, dx: &[&str]) {
    let mut text = String::new();
    let mut id = 0;
    for d in dx {
        text += &format!("LANDMARK {id} {} 5.0 1.0 0.4 0 0.4\n", id + 1);
        text += &format!(
            "ODOMETRY {id} {} {d} 0 0 0.0001 0 0 4e-06 0 4e-06\n",
            id + 2
        );
        id += 2;
    }
    std::fs::create_dir_all(data.join("victoria_park")).unwrap();
    std::fs::write(data.join("victoria_park/victoria_park.txt"), text).unwrap();
}

#[test]
fn a_dataset_error_writes_nothing_and_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let exp = dataset_experiment(dir.path(), "victoria_park.toml", "victoria_park", &data);
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let file = data.join("victoria_park/victoria_park.txt");
    let file = file.display().to_string();
    victoria_park(&data, &[]);
    let err = refused(
        &["run", exp.to_str().unwrap(), "--quiet", "--out", o],
        &out,
        &[&format!("error: {file}: no ODOMETRY records")],
    );
    assert!(!err.contains(":0:"), "{err}");
    // A line beyond what the estimator can hold, and lines that compose beyond it.
    victoria_park(&data, &["1.0", "1e300"]);
    refused(
        &["run", exp.to_str().unwrap(), "--quiet", "--out", o],
        &out,
        &[&format!("{file}:4: column `dx`: 1e300 m is beyond")],
    );
    victoria_park(&data, &["9e6", "9e6", "9e6"]);
    refused(
        &["run", exp.to_str().unwrap(), "--quiet", "--out", o],
        &out,
        &[&format!(
            "{file}: the odometry, composed from the first pose, reaches (1.8e7"
        )],
    );
}

/// A small MRCLAM folder for robot 1: two landmarks, ground truth, commands and
/// detections; `edit(file, text)` changes a table before it is written.
fn mrclam(data: &Path, edit: impl Fn(&str, String) -> String) {
    let head = "# 1\n# 2\n# 3\n# 4\n";
    let dir = data.join("mrclam6");
    std::fs::create_dir_all(&dir).unwrap();
    let mut tables = vec![
        ("Barcodes.dat", "1 5\n6 63\n7 81\n".to_string()),
        (
            "Landmark_Groundtruth.dat",
            "6 1.0 0.0 0.001 0.001\n7 0.0 1.0 0.001 0.001\n".to_string(),
        ),
        ("Robot1_Groundtruth.dat", String::new()),
        ("Robot1_Odometry.dat", String::new()),
        ("Robot1_Measurement.dat", String::new()),
    ];
    for k in 0..40 {
        let t = 100.0 + 0.5 * k as f64;
        tables[2].1 += &format!("{t} {} 0 0\n", 0.05 * k as f64);
        tables[3].1 += &format!("{t} 0.1 0\n");
        let x = 0.05 * k as f64;
        tables[4].1 += &format!("{t} 63 {} 0\n", (1.0 - x).abs());
        tables[4].1 += &format!("{t} 81 {} {}\n", (1.0 + x * x).sqrt(), (1.0f64).atan2(-x));
    }
    for (name, body) in tables {
        std::fs::write(dir.join(name), edit(name, format!("{head}{body}"))).unwrap();
    }
}

#[test]
fn empty_and_overflowing_mrclam_tables_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let exp = dataset_experiment(dir.path(), "mrclam.toml", "mrclam", &data);
    let exp = exp.to_str().unwrap();
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    let file = |name: &str| data.join("mrclam6").join(name).display().to_string();
    // The small dataset itself runs (into its own directory: it writes its summary).
    mrclam(&data, |_, text| text);
    let ran = dir.path().join("ran");
    let ok = swslam(&[
        "run",
        exp,
        "--variant",
        "window_prior",
        "--no-record",
        "--quiet",
        "--out",
        ran.to_str().unwrap(),
    ]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );

    let only_header = |empty: &'static str| {
        move |name: &str, text: String| {
            if name == empty {
                "# only\n# the\n# header\n# lines\n".to_string()
            } else {
                text
            }
        }
    };
    mrclam(&data, only_header("Landmark_Groundtruth.dat"));
    let err = refused(
        &["ablate", exp, "--quiet", "--out", o],
        &out,
        &[&format!(
            "error: {}: holds no landmarks",
            file("Landmark_Groundtruth.dat")
        )],
    );
    assert!(!err.contains(":0:"), "{err}");
    mrclam(&data, only_header("Robot1_Measurement.dat"));
    refused(
        &["ablate", exp, "--quiet", "--out", o],
        &out,
        &[&format!(
            "error: {}: holds no detections",
            file("Robot1_Measurement.dat")
        )],
    );
    mrclam(&data, |name, text| {
        if name == "Robot1_Odometry.dat" {
            text.replacen("0.1 0\n", "1e300 0\n", 1)
        } else {
            text
        }
    });
    refused(
        &["ablate", exp, "--quiet", "--out", o],
        &out,
        &[&format!(
            "{}:5: column `v`: 1e300 m/s is beyond",
            file("Robot1_Odometry.dat")
        )],
    );
}

#[test]
fn solve_writes_only_a_new_file_and_refuses_an_empty_one() {
    let dir = tempfile::tempdir().unwrap();
    let exported = dir.path().join("g2o");
    let o = swslam(&[
        "export",
        "experiments/seed.toml",
        "--format",
        "g2o",
        "--steps",
        "20",
        "--out",
        exported.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g2o = exported.join("seed.g2o");
    let input = std::fs::read(&g2o).unwrap();
    let g = g2o.to_str().unwrap();
    let code = |args: &[&str]| {
        let o = swslam(args);
        (
            o.status.code(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        )
    };
    // Not over its own input, whichever way the path is spelled, even with --force.
    let same = exported.join(".").join("seed.g2o");
    let (c, err) = code(&["solve", g, "--out", same.to_str().unwrap(), "--force"]);
    assert_eq!(c, Some(2), "{err}");
    assert!(err.contains("that is the input file"), "{err}");
    assert_eq!(std::fs::read(&g2o).unwrap(), input);
    // Not over an existing file without --force.
    let solved = dir.path().join("solved.g2o");
    std::fs::write(&solved, "mine").unwrap();
    let (c, err) = code(&["solve", g, "--out", solved.to_str().unwrap()]);
    assert_eq!(c, Some(2), "{err}");
    assert!(err.contains("pass --force"), "{err}");
    assert_eq!(std::fs::read_to_string(&solved).unwrap(), "mine");
    let (c, err) = code(&["solve", g, "--out", solved.to_str().unwrap(), "--force"]);
    assert_eq!(c, Some(0), "{err}");
    assert!(std::fs::read_to_string(&solved)
        .unwrap()
        .starts_with("VERTEX_SE2"));
    // A failed solve writes nothing and says so (a pose at 1e300 m: an infinite cost).
    let far = dir.path().join("far.g2o");
    std::fs::write(
        &far,
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1e300 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nFIX 0\n",
    )
    .unwrap();
    let failed = dir.path().join("failed.g2o");
    let (c, err) = code(&[
        "solve",
        far.to_str().unwrap(),
        "--out",
        failed.to_str().unwrap(),
    ]);
    assert_eq!(c, Some(1), "{err}");
    assert!(
        err.starts_with(&format!("error: {}: the solve failed", far.display())),
        "{err}"
    );
    assert!(!failed.exists());
    // An empty file is not a problem solved.
    let empty = dir.path().join("empty.g2o");
    std::fs::write(&empty, "# nothing\n").unwrap();
    let (c, err) = code(&["solve", empty.to_str().unwrap()]);
    assert_eq!(c, Some(2), "{err}");
    assert!(err.contains("empty.g2o: holds no poses"), "{err}");
    // Nor does bench overwrite its CSV.
    let csv = dir.path().join("times.csv");
    std::fs::write(&csv, "mine").unwrap();
    let (c, err) = code(&[
        "bench",
        "experiments/seed.toml",
        "--steps",
        "5",
        "--csv",
        csv.to_str().unwrap(),
    ]);
    assert_eq!(c, Some(2), "{err}");
    assert_eq!(std::fs::read_to_string(&csv).unwrap(), "mine");
}

/// The flags of each `swslam SUBCOMMAND` line in the README's code blocks (continuation
/// lines included), and whether the block is a synopsis (a plain ``` block) rather than an
/// example (```sh).
fn readme_commands() -> Vec<(String, Vec<String>, bool)> {
    let readme = include_str!("../README.md");
    let flag = |word: &str| -> Option<String> {
        let f = word.trim_matches(|c: char| !(c.is_ascii_alphanumeric() || c == '-'));
        (f.starts_with("--") && f.len() > 2).then(|| f.to_string())
    };
    let mut out: Vec<(String, Vec<String>, bool)> = Vec::new();
    let (mut in_block, mut synopsis) = (false, false);
    // Whether the previous line belongs to a command, and whether it ended in `\`.
    let (mut in_command, mut backslash) = (false, false);
    for line in readme.lines() {
        if let Some(lang) = line.strip_prefix("```") {
            in_block = !in_block;
            synopsis = lang.is_empty();
            in_command = false;
            continue;
        }
        if !in_block {
            continue;
        }
        let code = line.split(" # ").next().unwrap_or("");
        let words: Vec<&str> = code.split_whitespace().collect();
        let flags = words.iter().filter_map(|w| flag(w));
        if words.first() == Some(&"swslam") && words.len() > 1 {
            out.push((words[1].to_string(), flags.collect(), synopsis));
        } else if in_command && (backslash || (synopsis && line.starts_with(' '))) {
            if let Some(last) = out.last_mut() {
                last.1.extend(flags);
            }
        } else {
            in_command = false;
            continue;
        }
        in_command = true;
        backslash = code.trim_end().ends_with('\\');
    }
    out
}

/// The flags `swslam SUBCOMMAND --help` lists (but `--help`).
fn help_flags(sub: &str) -> Vec<String> {
    let o = swslam(&[sub, "--help"]);
    assert!(o.status.success(), "{sub} --help");
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter_map(|l| {
            let l = l.trim_start();
            let l = l.strip_prefix("-h, ").unwrap_or(l);
            let l = if l.len() > 4 && l.as_bytes()[0] == b'-' && l.as_bytes()[1] != b'-' {
                &l[4..]
            } else {
                l
            };
            let f: String = l
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '-')
                .collect();
            (f.starts_with("--") && f != "--help").then_some(f)
        })
        .collect()
}

#[test]
fn the_readme_synopses_list_exactly_the_flags_of_help() {
    let commands = readme_commands();
    let subs: std::collections::BTreeSet<&str> =
        commands.iter().map(|(s, _, _)| s.as_str()).collect();
    for sub in [
        "run",
        "ablate",
        "montecarlo",
        "export",
        "solve",
        "bench",
        "sweep",
        "shard",
        "merge",
    ] {
        assert!(subs.contains(sub), "no synopsis of {sub}");
    }
    for sub in subs {
        let help = help_flags(sub);
        assert!(!help.is_empty() || sub == "merge", "{sub}: {help:?}");
        let mut in_synopsis = std::collections::BTreeSet::new();
        for (_, flags, synopsis) in commands.iter().filter(|(s, _, _)| s == sub) {
            for f in flags {
                assert!(
                    help.contains(f),
                    "the README gives `swslam {sub} {f}`, which `swslam {sub} --help` does not list"
                );
                if *synopsis {
                    in_synopsis.insert(f.clone());
                }
            }
        }
        for f in &help {
            assert!(
                in_synopsis.contains(f),
                "`swslam {sub} --help` lists {f}, which the README's synopsis leaves out"
            );
        }
    }
}

#[test]
fn set_overrides_a_key_for_one_run_and_is_validated_like_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut args = vec![
            "run",
            "experiments/seed.toml",
            "--variant",
            "window_prior",
            "--steps",
            "30",
            "--no-record",
            "--no-timing",
            "--quiet",
            "--out",
            out.to_str().unwrap(),
        ];
        args.extend_from_slice(extra);
        (swslam(&args), out)
    };
    let (o, plain) = run("plain", &[]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let (o, w5) = run("w5", &["--set", "backend.window=5"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let read = |d: &Path| std::fs::read_to_string(d.join("summary.csv")).unwrap();
    // A window of 5 poses solves a different problem from the file's 20.
    assert_ne!(
        summary_cell(&read(&plain), "window_prior", "online_position_rmse_m"),
        summary_cell(&read(&w5), "window_prior", "online_position_rmse_m")
    );
    // The same value as the file's gives the file's result, identical with one build.
    let (o, w20) = run("w20", &["--set", "backend.window=20"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(read(&plain), read(&w20));
    let json = std::fs::read_to_string(w5.join("run.json")).unwrap();
    assert!(json.contains("backend.window=5"), "{json}");

    for (set, needle) in [
        ("backend.windoww=5", "backend.windoww"),
        ("backend.window=1", "backend.window"),
        ("backend.window", "expected KEY=VALUE"),
    ] {
        let (o, out) = run("bad", &["--set", set]);
        assert_eq!(o.status.code(), Some(2), "{set}: {}", common::stderr(&o));
        assert!(
            common::stderr(&o).contains(needle),
            "{set}: {}",
            common::stderr(&o)
        );
        assert!(!out.exists(), "{set} left {} behind", out.display());
    }
}
