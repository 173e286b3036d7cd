//! What the command line writes: files written whole or not at all, the summary table and
//! its CSV, and sizes a reader can compare.
//!
//! An output directory is written as one [`OutputSet`] ([`staging`]): locked against a
//! second writer ([`lock`]), its files staged and published together, and on SIGINT or
//! SIGTERM nothing left behind ([`interrupt`]). A single file (`solve --out`, `bench
//! --csv`) is written by [`write_atomic`].

pub mod interrupt;
mod lock;
mod provenance;
mod staging;

pub use provenance::{RunInfo, RUN_JSON};
pub use staging::OutputSet;

use crate::error::{Error, Result};
use crate::metrics::{RunSummary, StepMetrics};
use crate::stats::anees_bounds;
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

/// A number with `digits` decimals for a printed table: [`UNDEFINED`] when it is NaN, and
/// never `-0.00` (a value that rounds to zero prints as zero, whatever its sign).
pub fn rounded(value: f64, digits: usize) -> String {
    match metric(value, digits) {
        c if c.is_empty() => UNDEFINED.to_string(),
        c if c.starts_with('-') && c[1..].chars().all(|ch| ch == '0' || ch == '.') => {
            c[1..].to_string()
        }
        c => c,
    }
}

/// A number in shortest round-trip form (it reads back as the same `f64`), or an empty field
/// when it is undefined (NaN). `-0.0` is written as `0.0`.
pub fn exact(value: f64) -> String {
    if value.is_nan() {
        String::new()
    } else {
        format!("{:?}", value + 0.0)
    }
}

/// Counts, over a run, the steps that have a pose NEES and a landmark NEES: the `K` of a
/// single run's ANEES bounds. Fed the same step metrics as the run's summary.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NeesSteps {
    pub pose: usize,
    pub landmarks: usize,
}

impl NeesSteps {
    pub fn push(&mut self, m: &StepMetrics) {
        self.pose += usize::from(m.pose_nees.is_some());
        self.landmarks += usize::from(m.landmark_nees.is_some());
    }
}

/// One run's average NEES against its 95 % bounds: the mean of the `steps` per-step NEES
/// values of a `d`-dimensional error, inside `[χ²_{dK}(0.025)/K, χ²_{dK}(0.975)/K]` for a
/// consistent estimator whose per-step errors were independent ([`anees_bounds`] with
/// `K` in place of the number of runs). Every field is undefined (NaN, `None`, 0 steps)
/// when the run has no mean NEES (none at all, or only the first pose's, see
/// [`crate::runner`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunAnees {
    pub anees: f64,
    pub steps: usize,
    pub lower: f64,
    pub upper: f64,
    pub inside: Option<bool>,
}

impl RunAnees {
    /// The ANEES `mean` over `steps` steps of a `dof`-dimensional error.
    pub fn new(mean: f64, steps: usize, dof: usize) -> Self {
        if steps == 0 || !mean.is_finite() {
            return Self {
                anees: f64::NAN,
                steps: 0,
                lower: f64::NAN,
                upper: f64::NAN,
                inside: None,
            };
        }
        let (lower, upper) = anees_bounds(dof, steps, 0.95);
        Self {
            anees: mean,
            steps,
            lower,
            upper,
            inside: Some((lower..=upper).contains(&mean)),
        }
    }
}

/// A variant's row of `summary.csv` and of the printed table: its run summary and the
/// consistency of its pose (3 dof) and landmark (2 dof) NEES.
#[derive(Debug, Clone, PartialEq)]
pub struct SummaryRow {
    pub summary: RunSummary,
    pub pose: RunAnees,
    pub landmarks: RunAnees,
}

impl SummaryRow {
    pub fn new(summary: RunSummary, steps: NeesSteps) -> Self {
        Self {
            pose: RunAnees::new(summary.mean_pose_nees, steps.pose, 3),
            landmarks: RunAnees::new(summary.mean_landmark_nees, steps.landmarks, 2),
            summary,
        }
    }
}

/// A cell of the summary: a measured number (printed with so many decimals, written in
/// full), a count, a flag or text.
enum Cell {
    Number(f64, usize),
    Count(usize),
    Flag(Option<bool>),
    Text(String),
}

impl Cell {
    /// The CSV field: numbers in shortest round-trip form, undefined ones empty.
    fn csv(&self) -> String {
        match self {
            Cell::Number(v, _) => exact(*v),
            Cell::Count(n) => n.to_string(),
            Cell::Flag(f) => f.map(|b| b.to_string()).unwrap_or_default(),
            Cell::Text(t) => t.clone(),
        }
    }
}

/// A column of the summary: table header (`None`: CSV only), CSV name, whether it is a
/// wall-clock timing (left out under `--no-timing`), the cell.
type Column = (
    Option<&'static str>,
    &'static str,
    bool,
    fn(&SummaryRow) -> Cell,
);

/// The summary's columns, shared by the printed table and `summary.csv` (whose column
/// dictionary is in the README, "Metrics"): those of earlier versions first, in their
/// order, then the ones added since.
const SUMMARY_COLUMNS: [Column; 24] = [
    (Some("variant"), "variant", false, |r| {
        Cell::Text(r.summary.variant.clone())
    }),
    (
        Some("online pos RMSE [m]"),
        "online_position_rmse_m",
        false,
        |r| Cell::Number(r.summary.online_position_rmse, 4),
    ),
    (
        Some("online hdg RMSE [rad]"),
        "online_heading_rmse_rad",
        false,
        |r| Cell::Number(r.summary.online_heading_rmse, 4),
    ),
    (
        Some("final traj RMSE [m]"),
        "final_trajectory_rmse_m",
        false,
        |r| Cell::Number(r.summary.final_position_rmse, 4),
    ),
    (Some("RPE pos [m]"), "rpe_position_rmse_m", false, |r| {
        Cell::Number(r.summary.rpe_position_rmse, 4)
    }),
    (Some("RPE hdg [rad]"), "rpe_heading_rmse_rad", false, |r| {
        Cell::Number(r.summary.rpe_heading_rmse, 4)
    }),
    (Some("pose NEES"), "mean_pose_nees", false, |r| {
        Cell::Number(r.summary.mean_pose_nees, 2)
    }),
    (Some("landmark NEES"), "mean_landmark_nees", false, |r| {
        Cell::Number(r.summary.mean_landmark_nees, 2)
    }),
    (Some("mean step [ms]"), "mean_step_ms", true, |r| {
        Cell::Number(r.summary.mean_step_ms, 3)
    }),
    (Some("max step [ms]"), "max_step_ms", true, |r| {
        Cell::Number(r.summary.max_step_ms, 3)
    }),
    (Some("LM iters"), "mean_iterations", false, |r| {
        Cell::Number(r.summary.mean_iterations, 2)
    }),
    (Some("final χ²"), "final_cost", false, |r| {
        Cell::Number(r.summary.final_cost, 2)
    }),
    (
        Some("aligned map RMSE [m]"),
        "aligned_map_rmse_m",
        false,
        |r| Cell::Number(r.summary.aligned_map_rmse, 4),
    ),
    (Some("losses"), "tracking_losses", false, |r| {
        Cell::Count(r.summary.tracking_losses)
    }),
    (Some("loop closures"), "loop_closures", false, |r| {
        Cell::Count(r.summary.loop_closures)
    }),
    (None, "steps", false, |r| Cell::Count(r.summary.steps)),
    (None, "pose_nees_steps", false, |r| {
        Cell::Count(r.pose.steps)
    }),
    (None, "pose_anees_lower", false, |r| {
        Cell::Number(r.pose.lower, 2)
    }),
    (None, "pose_anees_upper", false, |r| {
        Cell::Number(r.pose.upper, 2)
    }),
    (Some("pose 95 %"), "pose_anees_inside", false, |r| {
        Cell::Flag(r.pose.inside)
    }),
    (None, "landmark_nees_steps", false, |r| {
        Cell::Count(r.landmarks.steps)
    }),
    (None, "landmark_anees_lower", false, |r| {
        Cell::Number(r.landmarks.lower, 2)
    }),
    (None, "landmark_anees_upper", false, |r| {
        Cell::Number(r.landmarks.upper, 2)
    }),
    (Some("landmark 95 %"), "landmark_anees_inside", false, |r| {
        Cell::Flag(r.landmarks.inside)
    }),
];

/// The columns written, in order: every one, or every one but the timings.
fn columns(timing: bool) -> impl Iterator<Item = &'static Column> {
    SUMMARY_COLUMNS.iter().filter(move |c| timing || !c.2)
}

/// `summary.csv`: a row per variant, numbers at full precision, undefined metrics as empty
/// fields; without `timing` (`--no-timing`) the wall-clock columns are left out.
pub fn summary_csv(rows: &[SummaryRow], timing: bool) -> String {
    let mut text = columns(timing).map(|c| c.1).collect::<Vec<_>>().join(",") + "\n";
    for r in rows {
        text += &(columns(timing)
            .map(|c| (c.3)(r).csv())
            .collect::<Vec<_>>()
            .join(",")
            + "\n");
    }
    text
}

/// Prints the summary as an aligned table on stdout, numbers rounded, undefined metrics as
/// [`UNDEFINED`]; without `timing`, no timing columns.
pub fn print_summary(rows: &[SummaryRow], timing: bool) {
    let (headers, cells) = summary_cells(rows, timing);
    print_rows(&headers, &cells);
}

/// The printed summary as a markdown table (the recordings' `summary` document).
pub fn summary_markdown(rows: &[SummaryRow], timing: bool) -> String {
    let (mut headers, mut cells) = summary_cells(rows, timing);
    if let [one] = cells.as_slice() {
        // One variant: a metric per line reads better than one wide row.
        cells = headers
            .iter()
            .zip(one)
            .map(|(h, v)| vec![h.clone(), v.clone()])
            .collect();
        headers = vec!["metric".into(), "value".into()];
    }
    let line = |cells: &[String]| format!("| {} |\n", cells.join(" | "));
    let mut text = line(&headers);
    let rule: Vec<String> = (0..headers.len())
        .map(|i| if i == 0 { ":--" } else { "--:" }.to_string())
        .collect();
    text += &line(&rule);
    for r in &cells {
        text += &line(r);
    }
    text
}

/// The printed summary's headers and cells, numbers rounded.
fn summary_cells(rows: &[SummaryRow], timing: bool) -> (Vec<String>, Vec<Vec<String>>) {
    let shown: Vec<&Column> = columns(timing).filter(|c| c.0.is_some()).collect();
    let headers: Vec<String> = shown.iter().filter_map(|c| c.0).map(String::from).collect();
    let cells: Vec<Vec<String>> = rows
        .iter()
        .map(|r| {
            shown
                .iter()
                .map(|c| match (c.3)(r) {
                    Cell::Number(v, digits) => rounded(v, digits),
                    Cell::Count(n) => n.to_string(),
                    Cell::Flag(None) => UNDEFINED.to_string(),
                    Cell::Flag(Some(inside)) => {
                        if inside { "inside" } else { "outside" }.to_string()
                    }
                    Cell::Text(t) => t,
                })
                .collect()
        })
        .collect();
    (headers, cells)
}

/// Prints rows under headers, the first column left-aligned and the others right-aligned.
pub fn print_table<const N: usize>(headers: &[String; N], rows: &[[String; N]]) {
    let rows: Vec<Vec<String>> = rows.iter().map(|r| r.to_vec()).collect();
    print_rows(headers, &rows);
}

/// [`print_table`] for rows of any width (each as wide as `headers`).
fn print_rows(headers: &[String], rows: &[Vec<String>]) {
    let n = headers.len();
    let widths: Vec<usize> = (0..n)
        .map(|c| {
            rows.iter()
                .map(|r| r.get(c).map_or(0, |s| s.chars().count()))
                .chain([headers[c].chars().count()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |cells: &[String]| {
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
