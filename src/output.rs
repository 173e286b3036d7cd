//! What the command line writes: files written whole or not at all, the summary table and
//! its CSV, and sizes a reader can compare.
//!
//! An output directory is written as one [`OutputSet`] ([`staging`]): locked against a
//! second writer ([`lock`]), its files staged and published together, and on SIGINT or
//! SIGTERM nothing left behind ([`interrupt`]). A single file (`solve --out`, `bench
//! --csv`) is written by [`write_atomic`].

pub mod interrupt;
mod lock;
mod staging;

pub use staging::OutputSet;

use crate::error::{Error, Result};
use crate::metrics::RunSummary;
use interrupt::Temporary;
use std::io::Write as _;
use std::path::{Path, PathBuf};

/// Refuses to overwrite any of `paths` unless `force`.
pub fn check_free(paths: &[PathBuf], force: bool) -> Result<()> {
    if force {
        return Ok(());
    }
    match paths.iter().find(|p| p.exists()) {
        Some(p) => Err(Error::OutputExists { path: p.clone() }),
        None => Ok(()),
    }
}

/// Creates a directory and its parents.
pub fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Write {
        path: dir.to_path_buf(),
        source,
    })
}

/// Writes through a hidden temporary file beside `path` and renames it into place, so that
/// `path` never holds a partial file. On failure, and on a signal meanwhile, the temporary
/// file is removed.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = path.with_file_name(format!(".{name}.partial-{}", std::process::id()));
    let err = |source| Error::Write {
        path: path.to_path_buf(),
        source,
    };
    let registration = interrupt::register(
        path.display().to_string(),
        vec![Temporary::File(tmp.clone())],
    );
    let written = std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .map_err(err);
    let result = written.and_then(|()| {
        interrupt::publish(&registration, || std::fs::rename(&tmp, path)).map_err(err)
    });
    if result.is_err() {
        interrupt::quietly(|| {
            let _ = std::fs::remove_file(&tmp);
        });
    }
    result
}

/// A metric with `digits` decimals, or an empty field when it is undefined (NaN).
pub(crate) use crate::montecarlo::csv_metric as metric;

/// How the printed tables show an undefined metric.
pub const UNDEFINED: &str = "—";

/// A column of the summary: table header, CSV name, formatter.
type Column = (&'static str, &'static str, fn(&RunSummary) -> String);

/// The summary's columns, shared by the printed table and `summary.csv`.
pub const SUMMARY_COLUMNS: [Column; 15] = [
    ("variant", "variant", |s| s.variant.clone()),
    ("online pos RMSE [m]", "online_position_rmse_m", |s| {
        metric(s.online_position_rmse, 4)
    }),
    ("online hdg RMSE [rad]", "online_heading_rmse_rad", |s| {
        metric(s.online_heading_rmse, 4)
    }),
    ("final traj RMSE [m]", "final_trajectory_rmse_m", |s| {
        metric(s.final_position_rmse, 4)
    }),
    ("RPE pos [m]", "rpe_position_rmse_m", |s| {
        metric(s.rpe_position_rmse, 4)
    }),
    ("RPE hdg [rad]", "rpe_heading_rmse_rad", |s| {
        metric(s.rpe_heading_rmse, 4)
    }),
    ("pose NEES", "mean_pose_nees", |s| {
        metric(s.mean_pose_nees, 2)
    }),
    ("landmark NEES", "mean_landmark_nees", |s| {
        metric(s.mean_landmark_nees, 2)
    }),
    ("mean step [ms]", "mean_step_ms", |s| {
        metric(s.mean_step_ms, 3)
    }),
    ("max step [ms]", "max_step_ms", |s| metric(s.max_step_ms, 3)),
    ("LM iters", "mean_iterations", |s| {
        metric(s.mean_iterations, 2)
    }),
    ("final cost", "final_cost", |s| metric(s.final_cost, 2)),
    ("aligned map RMSE [m]", "aligned_map_rmse_m", |s| {
        metric(s.aligned_map_rmse, 4)
    }),
    ("losses", "tracking_losses", |s| {
        s.tracking_losses.to_string()
    }),
    ("loop closures", "loop_closures", |s| {
        s.loop_closures.to_string()
    }),
];

/// The summary as CSV; undefined metrics are empty fields.
pub fn summary_csv(summaries: &[RunSummary]) -> String {
    let mut text = SUMMARY_COLUMNS.map(|c| c.1).join(",") + "\n";
    for s in summaries {
        text += &(SUMMARY_COLUMNS.map(|c| (c.2)(s)).join(",") + "\n");
    }
    text
}

/// Prints the summary as an aligned table on stdout, undefined metrics as [`UNDEFINED`].
pub fn print_summary(summaries: &[RunSummary]) {
    let headers = SUMMARY_COLUMNS.map(|c| c.0.to_string());
    let rows: Vec<[String; 15]> = summaries
        .iter()
        .map(|s| {
            SUMMARY_COLUMNS.map(|c| match (c.2)(s) {
                cell if cell.is_empty() => UNDEFINED.to_string(),
                cell => cell,
            })
        })
        .collect();
    print_table(&headers, &rows);
}

/// Prints rows under headers, the first column left-aligned and the others right-aligned.
pub fn print_table<const N: usize>(headers: &[String; N], rows: &[[String; N]]) {
    let widths: Vec<usize> = (0..N)
        .map(|c| {
            rows.iter()
                .map(|r| r[c].chars().count())
                .chain([headers[c].chars().count()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |cells: &[String; N]| {
        cells
            .iter()
            .zip(&widths)
            .enumerate()
            .map(|(i, (c, w))| {
                if i == 0 {
                    format!("{c:<w$}")
                } else {
                    format!("{c:>w$}")
                }
            })
            .collect::<Vec<_>>()
            .join("  ")
    };
    println!("{}", line(headers));
    for r in rows {
        println!("{}", line(r));
    }
}

/// `PATH (SIZE, SIZE/step over N steps)`: what a recording costs, to choose `--record-every`.
pub fn describe_recording(path: &Path, steps: usize) -> String {
    let Ok(meta) = std::fs::metadata(path) else {
        return path.display().to_string();
    };
    let bytes = meta.len() as f64;
    format!(
        "{} ({}, {}/step over {steps} step{})",
        path.display(),
        human_bytes(bytes),
        human_bytes(bytes / steps.max(1) as f64),
        if steps == 1 { "" } else { "s" }
    )
}

/// A byte count in B, KiB, MiB or GiB with three significant digits.
pub fn human_bytes(bytes: f64) -> String {
    const UNITS: [&str; 4] = ["B", "KiB", "MiB", "GiB"];
    let mut value = bytes;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    let digits = match value {
        _ if unit == 0 => 0,
        v if v < 10.0 => 2,
        v if v < 100.0 => 1,
        _ => 0,
    };
    format!("{value:.digits$} {}", UNITS[unit])
}

#[cfg(test)]
mod tests {
    use super::{human_bytes, metric, write_atomic};

    #[test]
    fn undefined_metrics_are_empty_fields() {
        assert_eq!(metric(f64::NAN, 2), "");
        assert_eq!(metric(1.23456, 2), "1.23");
        assert_eq!(metric(0.0, 4), "0.0000");
    }

    #[test]
    fn an_atomic_write_that_fails_leaves_no_temporary_file() {
        let dir = tempfile::tempdir().unwrap();
        // The rename onto a non-empty directory fails after the temporary file is written.
        let target = dir.path().join("out.g2o");
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("inside"), "").unwrap();
        assert!(write_atomic(&target, b"data").is_err());
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, ["out.g2o"]);
        write_atomic(&dir.path().join("ok.txt"), b"data").unwrap();
        assert_eq!(std::fs::read(dir.path().join("ok.txt")).unwrap(), b"data");
    }

    #[test]
    fn byte_counts_read_with_three_digits() {
        assert_eq!(human_bytes(0.0), "0 B");
        assert_eq!(human_bytes(1023.0), "1023 B");
        assert_eq!(human_bytes(1024.0), "1.00 KiB");
        assert_eq!(human_bytes(13209.6), "12.9 KiB");
        assert_eq!(human_bytes(1.23 * 1024.0 * 1024.0), "1.23 MiB");
        assert_eq!(human_bytes(150.0 * 1024.0 * 1024.0), "150 MiB");
        assert_eq!(human_bytes(5000.0 * 1024.0 * 1024.0 * 1024.0), "5000 GiB");
    }
}
