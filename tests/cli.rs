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
        "window_map.rrd",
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
    assert_eq!(rows.len(), 5);
    for r in rows {
        let cells: Vec<&str> = r.split(',').collect();
        let rmse: f64 = cells[1].parse().unwrap();
        assert!(rmse.is_finite() && rmse > 0.0 && rmse < 1.0, "{r}");
    }
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("window_prior") && table.contains("online pos RMSE"));
}

/// The rows of a `summary.csv` without its wall-clock columns, which differ between any
/// two runs.
fn summary_without_timing(csv: &str) -> Vec<Vec<String>> {
    let mut lines = csv.lines().map(|l| l.split(',').collect::<Vec<_>>());
    let header = lines.next().unwrap();
    let keep: Vec<usize> = (0..header.len())
        .filter(|&i| !header[i].ends_with("_step_ms"))
        .collect();
    assert_eq!(keep.len(), header.len() - 2, "{header:?}");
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
    assert_eq!(names, ["summary.csv", "window_prior.rrd"]);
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

    // `run --no-record` writes nothing at all, not even the output directory.
    let nothing = dir.path().join("nothing");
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
        nothing.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("frontend_only"));
    assert!(!nothing.exists());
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
