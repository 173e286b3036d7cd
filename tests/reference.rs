//! Results agree with the committed reference outputs within a tolerance, not bit for bit.
//!
//! `tests/reference/` holds the `summary.csv` of `swslam ablate --no-record --no-timing` for
//! seed.toml, odometry.toml, mrclam.toml and consistency.toml, and the `montecarlo.csv` and
//! `montecarlo_summary.csv` of 20 runs of seed.toml. A fresh run must give the same columns
//! and rows, every count exactly, and every other number within [`RELATIVE`] of the
//! reference or within half a unit of the last digit the file prints, whichever is larger.
//!
//! A change that alters a result by design rewrites the files in the same commit
//! (`SWSLAM_UPDATE_REFERENCE=1 cargo test --release --test reference`) and says in its
//! message by how much and why.

mod common;

use std::path::{Path, PathBuf};

/// Relative tolerance of a floating-point value across code changes.
const RELATIVE: f64 = 1e-6;

fn reference(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/reference")
        .join(name)
}

/// The data directory holds MRCLAM, or (outside CI) the MRCLAM reference is skipped.
fn have_data() -> bool {
    match swslam::require_data_dir() {
        Ok(_) => true,
        Err(err) => {
            let in_ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "false");
            assert!(!in_ci, "{err}");
            eprintln!("skipping the MRCLAM reference: {err}");
            false
        }
    }
}

/// Runs `swslam args` (which writes into `out`), then compares `out/file` with the
/// reference `name`, or rewrites the reference when asked to.
fn check(args: &[&str], out: &Path, file: &str, name: &str) {
    let o = common::swslam(args, std::time::Duration::from_secs(600));
    assert!(o.status.success(), "{args:?}: {}", common::stderr(&o));
    let fresh = std::fs::read_to_string(out.join(file)).unwrap();
    if std::env::var_os("SWSLAM_UPDATE_REFERENCE").is_some() {
        std::fs::write(reference(name), &fresh).unwrap();
        return;
    }
    let expected = std::fs::read_to_string(reference(name)).unwrap();
    if let Err(e) = compare(&expected, &fresh) {
        panic!("{name}: {e}\n(run with SWSLAM_UPDATE_REFERENCE=1 after a change by design)");
    }
}

/// Whether `a` and `b`, as printed in a CSV cell, agree: equal text, or numbers within the
/// tolerance (an integer, a count, only exactly).
fn cells_agree(a: &str, b: &str) -> bool {
    if a == b {
        return true;
    }
    let (Ok(x), Ok(y)) = (a.parse::<f64>(), b.parse::<f64>()) else {
        return false;
    };
    let is_count = |s: &str| !s.contains(['.', 'e', 'E']);
    if is_count(a) && is_count(b) {
        return false;
    }
    let decimals = |s: &str| match s.find('.') {
        Some(i) if !s.contains(['e', 'E']) => s.len() - i - 1,
        _ => 17,
    };
    let printed = 0.5 * 10f64.powi(-(decimals(a).min(decimals(b)) as i32));
    (x - y).abs() <= RELATIVE * x.abs().max(y.abs()) + printed
}

/// Timing columns vary from run to run and are not compared.
fn is_timing(column: &str) -> bool {
    column.ends_with("_ms") || column.contains("seconds") || column.contains("time_")
}

/// Compares two CSV texts cell by cell; the first disagreement, named by row and column.
fn compare(expected: &str, fresh: &str) -> Result<(), String> {
    let rows = |t: &str| -> Vec<Vec<String>> {
        t.lines()
            .map(|l| l.split(',').map(str::to_string).collect())
            .collect()
    };
    let (e, f) = (rows(expected), rows(fresh));
    if e.first() != f.first() {
        return Err(format!("columns {:?} became {:?}", e.first(), f.first()));
    }
    if e.len() != f.len() {
        return Err(format!("{} rows became {}", e.len(), f.len()));
    }
    let header = &e[0];
    for (er, fr) in e.iter().zip(&f).skip(1) {
        if er.len() != fr.len() {
            return Err(format!("row {er:?} became {fr:?}"));
        }
        for ((column, a), b) in header.iter().zip(er).zip(fr) {
            if !is_timing(column) && !cells_agree(a, b) {
                return Err(format!("row {}, column {column}: {a} became {b}", er[0]));
            }
        }
    }
    Ok(())
}

/// `swslam ablate EXPERIMENT` without recordings or timings, against its reference.
fn ablate(experiment: &str) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let file = format!("experiments/{experiment}.toml");
    let args = [
        "ablate",
        &file,
        "--out",
        out.to_str().unwrap(),
        "--quiet",
        "--no-record",
        "--no-timing",
    ];
    check(
        &args,
        &out,
        "summary.csv",
        &format!("{experiment}_summary.csv"),
    );
}

#[test]
fn the_seed_ablation_agrees_with_its_reference() {
    ablate("seed");
}

#[test]
fn the_odometry_ablation_agrees_with_its_reference() {
    ablate("odometry");
}

#[test]
fn the_consistency_ablation_agrees_with_its_reference() {
    ablate("consistency");
}

#[test]
fn the_mrclam_ablation_agrees_with_its_reference() {
    if have_data() {
        ablate("mrclam");
    }
}

#[test]
fn twenty_monte_carlo_runs_of_the_seed_experiment_agree_with_their_reference() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let args = [
        "montecarlo",
        "experiments/seed.toml",
        "--runs",
        "20",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
        "--no-timing",
    ];
    check(&args, &out, "montecarlo.csv", "seed_montecarlo.csv");
    let expected = std::fs::read_to_string(reference("seed_montecarlo_summary.csv")).unwrap();
    let fresh = std::fs::read_to_string(out.join("montecarlo_summary.csv")).unwrap();
    if std::env::var_os("SWSLAM_UPDATE_REFERENCE").is_some() {
        std::fs::write(reference("seed_montecarlo_summary.csv"), &fresh).unwrap();
    } else if let Err(e) = compare(&expected, &fresh) {
        panic!("seed_montecarlo_summary.csv: {e}");
    }
}

#[test]
fn the_comparison_tolerates_rounding_and_nothing_more() {
    // Within 1e-6 relative, or half a unit of the printed last digit.
    assert!(cells_agree("0.10248701713900674", "0.10248701713900001"));
    assert!(cells_agree("0.217300", "0.2173004"));
    assert!(!cells_agree("0.10248701713900674", "0.1024880"));
    assert!(!cells_agree("0.217300", "0.217302"));
    // Counts exactly; text exactly; an empty cell stays empty.
    assert!(!cells_agree("160", "161"));
    assert!(!cells_agree("true", "false"));
    assert!(!cells_agree("", "0.0"));
    let a = "variant,x_m,steps\nw,0.5,10\n";
    assert!(compare(a, "variant,x_m,steps\nw,0.5000000001,10\n").is_ok());
    assert!(compare(a, "variant,x_m,steps\nw,0.5,11\n").is_err());
    assert!(compare(a, "variant,y_m,steps\nw,0.5,10\n").is_err());
    assert!(compare(a, "variant,x_m,steps\n").is_err());
}
