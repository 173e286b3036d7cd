//! The command line: `swslam run` and `swslam ablate`.

use crate::config::{Experiment, Variant};
use crate::error::{Error, Result};
use crate::metrics::RunSummary;
use crate::record::{self, OpenOptions, Recorder, Recording, Target};
use crate::runner::{run_variant, Observer};
use crate::sim::Simulation;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write as _;
use std::path::{Path, PathBuf};

#[derive(Debug, Parser)]
#[command(name = "swslam", version, about = "Sliding-window 2D landmark SLAM experiments, recorded for Rerun")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run one variant (or each variant of the experiment) and write its recording.
    Run {
        #[command(flatten)]
        common: Common,
        /// Variant to run (default: every variant listed in the experiment).
        #[arg(long)]
        variant: Option<String>,
        /// Also stream live to a running Rerun viewer.
        #[arg(long, num_args = 0..=1, default_missing_value = record::DEFAULT_CONNECT_URL, value_name = "URL")]
        connect: Option<String>,
    },
    /// Run every variant; write one recording each, `compare.rrd` and `summary.csv`.
    Ablate {
        #[command(flatten)]
        common: Common,
    },
}

#[derive(Debug, Args)]
pub struct Common {
    /// Experiment file (TOML).
    pub experiment: PathBuf,
    /// Output directory (default: `runs/<experiment name>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Override the experiment's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override the number of steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Overwrite existing outputs.
    #[arg(long)]
    pub force: bool,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Leave wall-clock timings out of the recordings, so that two runs with the same seed
    /// give equal recordings.
    #[arg(long)]
    pub no_timing: bool,
}

impl Common {
    fn load(&self) -> Result<Experiment> {
        let mut e = Experiment::load(&self.experiment)?;
        if let Some(seed) = self.seed {
            e.config.seed = seed;
        }
        if let Some(steps) = self.steps {
            e.config.motion.steps = steps;
        }
        e.validate()?;
        Ok(e)
    }

    fn out_dir(&self, e: &Experiment) -> PathBuf {
        self.out.clone().unwrap_or_else(|| e.output_dir())
    }
}

/// Runs the command line; the caller maps errors to exit codes.
pub fn main_with(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Run {
            common,
            variant,
            connect,
        } => {
            let e = common.load()?;
            let variants = match variant {
                Some(name) => vec![e.variant(&name).map_err(|_| {
                    let known: Vec<String> = e.variants().unwrap_or_default().into_iter().map(|v| v.name).collect();
                    Error::Usage(format!(
                        "--variant {name}: no such variant (built-in: frontend_only, full_batch, window_no_prior, window_prior; this experiment lists: {})",
                        known.join(", ")
                    ))
                })?],
                None => e.variants()?,
            };
            let summaries = execute(&e, &common, &variants, false, connect.as_deref())?;
            print_summary(&summaries);
            Ok(())
        }
        Command::Ablate { common } => {
            let e = common.load()?;
            let variants = e.variants()?;
            let summaries = execute(&e, &common, &variants, true, None)?;
            print_summary(&summaries);
            Ok(())
        }
    }
}

fn check_free(paths: &[PathBuf], force: bool) -> Result<()> {
    if force {
        return Ok(());
    }
    match paths.iter().find(|p| p.exists()) {
        Some(p) => Err(Error::OutputExists { path: p.clone() }),
        None => Ok(()),
    }
}

/// Runs `variants`, writing `<variant>.rrd` each, plus `compare.rrd` and `summary.csv` when
/// `compare` is set.
fn execute(
    e: &Experiment,
    common: &Common,
    variants: &[Variant],
    compare: bool,
    connect: Option<&str>,
) -> Result<Vec<RunSummary>> {
    let dir = common.out_dir(e);
    let file = |v: &Variant| dir.join(format!("{}.rrd", v.name));
    let mut outputs: Vec<PathBuf> = variants.iter().map(file).collect();
    let compare_path = dir.join("compare.rrd");
    let csv_path = dir.join("summary.csv");
    if compare {
        outputs.push(compare_path.clone());
        outputs.push(csv_path.clone());
    }
    check_free(&outputs, common.force)?;
    std::fs::create_dir_all(&dir).map_err(|source| Error::Write {
        path: dir.clone(),
        source,
    })?;

    let sim = Simulation::new(&e.config);
    let config_toml = e.resolved_toml();
    let names: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
    let seed = e.config.seed;
    let id = |what: &str| format!("swslam-{}-{what}-seed{seed}", e.name);

    let steps = sim.steps.len() as u64;
    let bar = if common.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(steps * variants.len() as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{prefix:>16} [{bar:30}] {pos}/{len} steps {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );

    let comparison = if compare {
        let r = Recording::create(
            &compare_path,
            OpenOptions {
                recording_id: id("compare"),
                connect: None,
                blueprint: record::comparison_blueprint(&names),
            },
        )?;
        record::log_properties(&r.stream, &e.name, &config_toml, &names, seed)
            .map_err(|err| Error::Record { path: compare_path.clone(), message: err.to_string() })?;
        Some(r)
    } else {
        None
    };

    let mut summaries = Vec::new();
    let mut finished = Vec::new();
    for (i, v) in variants.iter().enumerate() {
        let path = file(v);
        let rec = Recording::create(
            &path,
            OpenOptions {
                recording_id: id(&v.name),
                connect,
                blueprint: record::variant_blueprint(),
            },
        )?;
        record::log_properties(&rec.stream, &e.name, &config_toml, std::slice::from_ref(&v.name), seed)
            .map_err(|err| Error::Record { path: path.clone(), message: err.to_string() })?;
        let mut targets = vec![Target {
            stream: rec.stream.clone(),
            prefix: String::new(),
            series: None,
        }];
        if let Some(c) = &comparison {
            targets.push(Target {
                stream: c.stream.clone(),
                prefix: format!("{}/", v.name),
                series: Some((v.name.clone(), record::variant_color(i))),
            });
        }
        let mut recorder = Recorder::new(targets, !common.no_timing);
        recorder.log_static(&sim.landmarks);
        bar.set_prefix(v.name.clone());
        let mut observer = Progress {
            recorder: &mut recorder,
            bar: &bar,
        };
        let summary = run_variant(e, v, &sim, &mut observer);
        if let Some(err) = recorder.errors.first() {
            return Err(Error::Record {
                path,
                message: err.clone(),
            });
        }
        drop(recorder);
        finished.push(rec.finish()?);
        summaries.push(summary);
    }
    bar.finish_and_clear();
    if let Some(c) = comparison {
        finished.push(c.finish()?);
        write_csv(&csv_path, &summaries)?;
        finished.push(csv_path);
    }
    for p in finished {
        eprintln!("wrote {}", p.display());
    }
    Ok(summaries)
}

struct Progress<'a> {
    recorder: &'a mut Recorder,
    bar: &'a ProgressBar,
}

impl Observer for Progress<'_> {
    fn on_step(&mut self, snapshot: &crate::estimator::Snapshot, metrics: &crate::metrics::StepMetrics) {
        self.recorder.on_step(snapshot, metrics);
        self.bar.inc(1);
    }

    fn on_finish(&mut self, estimator: &crate::estimator::Estimator, summary: &RunSummary) {
        self.recorder.on_finish(estimator, summary);
    }
}

/// Header of the summary table and CSV.
pub const SUMMARY_COLUMNS: [&str; 9] = [
    "variant",
    "online_position_rmse_m",
    "online_heading_rmse_rad",
    "final_trajectory_rmse_m",
    "mean_pose_nees",
    "mean_step_ms",
    "max_step_ms",
    "final_cost",
    "tracking_losses",
];

fn row(s: &RunSummary) -> [String; 9] {
    [
        s.variant.clone(),
        format!("{:.4}", s.online_position_rmse),
        format!("{:.4}", s.online_heading_rmse),
        format!("{:.4}", s.final_position_rmse),
        format!("{:.2}", s.mean_pose_nees),
        format!("{:.3}", s.mean_step_ms),
        format!("{:.3}", s.max_step_ms),
        format!("{:.2}", s.final_cost),
        s.tracking_losses.to_string(),
    ]
}

/// Writes the summary as CSV.
pub fn write_csv(path: &Path, summaries: &[RunSummary]) -> Result<()> {
    let mut text = SUMMARY_COLUMNS.join(",") + "\n";
    for s in summaries {
        text += &(row(s).join(",") + "\n");
    }
    write_atomic(path, text.as_bytes())
}

/// Writes through a temporary file and renames it into place.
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

/// Prints the summary as an aligned table on stdout.
pub fn print_summary(summaries: &[RunSummary]) {
    let rows: Vec<[String; 9]> = summaries.iter().map(row).collect();
    let headers = [
        "variant",
        "online pos RMSE [m]",
        "online hdg RMSE [rad]",
        "final traj RMSE [m]",
        "mean NEES",
        "mean step [ms]",
        "max step [ms]",
        "final cost",
        "losses",
    ];
    let widths: Vec<usize> = (0..headers.len())
        .map(|c| rows.iter().map(|r| r[c].len()).chain([headers[c].len()]).max().unwrap_or(0))
        .collect();
    let line = |cells: &[String]| {
        cells
            .iter()
            .zip(&widths)
            .enumerate()
            .map(|(i, (c, w))| if i == 0 { format!("{c:<w$}") } else { format!("{c:>w$}") })
            .collect::<Vec<_>>()
            .join("  ")
    };
    println!("{}", line(&headers.map(String::from)));
    for r in &rows {
        println!("{}", line(r));
    }
}
