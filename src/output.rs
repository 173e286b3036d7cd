//! What the command line writes: files written whole or not at all, the summary table and
//! its CSV, and sizes a reader can compare.

use crate::error::{Error, Result};
use crate::metrics::RunSummary;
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

/// Writes through a temporary file beside `path` and renames it into place, so that `path`
/// never holds a partial file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("partial-{}", std::process::id()));
    let err = |source| Error::Write {
        path: path.to_path_buf(),
        source,
    };
    std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .map_err(err)?;
    std::fs::rename(&tmp, path).map_err(err)
}

/// A column of the summary: table header, CSV name, formatter.
type Column = (&'static str, &'static str, fn(&RunSummary) -> String);

/// The summary's columns, shared by the printed table and `summary.csv`.
pub const SUMMARY_COLUMNS: [Column; 15] = [
    ("variant", "variant", |s| s.variant.clone()),
    ("online pos RMSE [m]", "online_position_rmse_m", |s| {
        format!("{:.4}", s.online_position_rmse)
    }),
    ("online hdg RMSE [rad]", "online_heading_rmse_rad", |s| {
        format!("{:.4}", s.online_heading_rmse)
    }),
    ("final traj RMSE [m]", "final_trajectory_rmse_m", |s| {
        format!("{:.4}", s.final_position_rmse)
    }),
    ("RPE pos [m]", "rpe_position_rmse_m", |s| {
        format!("{:.4}", s.rpe_position_rmse)
    }),
    ("RPE hdg [rad]", "rpe_heading_rmse_rad", |s| {
        format!("{:.4}", s.rpe_heading_rmse)
    }),
    ("pose NEES", "mean_pose_nees", |s| {
        format!("{:.2}", s.mean_pose_nees)
    }),
    ("landmark NEES", "mean_landmark_nees", |s| {
        format!("{:.2}", s.mean_landmark_nees)
    }),
    ("mean step [ms]", "mean_step_ms", |s| {
        format!("{:.3}", s.mean_step_ms)
    }),
    ("max step [ms]", "max_step_ms", |s| {
        format!("{:.3}", s.max_step_ms)
    }),
    ("LM iters", "mean_iterations", |s| {
        format!("{:.2}", s.mean_iterations)
    }),
    ("final cost", "final_cost", |s| {
        format!("{:.2}", s.final_cost)
    }),
    ("aligned map RMSE [m]", "aligned_map_rmse_m", |s| {
        format!("{:.4}", s.aligned_map_rmse)
    }),
    ("losses", "tracking_losses", |s| {
        s.tracking_losses.to_string()
    }),
    ("loop closures", "loop_closures", |s| {
        s.loop_closures.to_string()
    }),
];

/// Writes the summary as CSV.
pub fn write_summary_csv(path: &Path, summaries: &[RunSummary]) -> Result<()> {
    let mut text = SUMMARY_COLUMNS.map(|c| c.1).join(",") + "\n";
    for s in summaries {
        text += &(SUMMARY_COLUMNS.map(|c| (c.2)(s)).join(",") + "\n");
    }
    write_atomic(path, text.as_bytes())
}

/// Prints the summary as an aligned table on stdout.
pub fn print_summary(summaries: &[RunSummary]) {
    let headers = SUMMARY_COLUMNS.map(|c| c.0.to_string());
    let rows: Vec<[String; 15]> = summaries
        .iter()
        .map(|s| SUMMARY_COLUMNS.map(|c| (c.2)(s)))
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
fn human_bytes(bytes: f64) -> String {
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
    use super::human_bytes;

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
