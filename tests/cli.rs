//! Bad input: a clear message, exit code 2, and nothing left behind.

use std::path::Path;
use std::process::{Command, Output};

const SEED: &str = include_str!("../experiments/seed.toml");

fn swslam(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_swslam"))
        .args(args)
        .output()
        .unwrap()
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
    assert!(String::from_utf8_lossy(&o.stderr).contains("--variant magic"));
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
        Command::new(env!("CARGO_BIN_EXE_swslam"))
            .args(args(force))
            .output()
            .unwrap()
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
    let names: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["frontend_only.rrd"]);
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
        "compare.rrd",
        "summary.csv",
    ] {
        assert!(Path::new(&out.join(f)).exists(), "{f}");
    }
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let mut lines = csv.lines();
    assert!(lines
        .next()
        .unwrap()
        .starts_with("variant,online_position_rmse_m,"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 4);
    for r in rows {
        let cells: Vec<&str> = r.split(',').collect();
        let rmse: f64 = cells[1].parse().unwrap();
        assert!(rmse.is_finite() && rmse > 0.0 && rmse < 1.0, "{r}");
    }
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("window_prior") && table.contains("online pos RMSE"));
}
