//! The command line: one module per subcommand over the library. Flags are parsed by clap
//! into plain arguments, and an experiment's command-line overrides (`--seed`, `--steps`)
//! are applied and re-validated in one place, [`ExperimentArgs::load_with`], which also refuses
//! a run that cannot fit in memory.

mod bench;
mod calibrate;
mod export;
mod merge;
mod montecarlo;
mod run;
mod shard;
mod solve;
mod sweep;

use crate::config::Experiment;
use crate::error::{Error, Result};
use clap::{Args, Parser, Subcommand};
use std::num::NonZeroUsize;
use std::path::PathBuf;

#[derive(Debug, Parser)]
#[command(
    name = "swslam",
    version,
    about = "Sliding-window 2D landmark SLAM experiments, recorded for Rerun"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run one variant (or each variant of the experiment) and write its recording.
    Run(run::RunArgs),
    /// Run every variant; write one recording each, `compare.rrd` and `summary.csv`.
    Ablate(run::AblateArgs),
    /// Run every variant over many seeds in parallel; write `montecarlo.csv`,
    /// `montecarlo_summary.csv` and `montecarlo.rrd`.
    Montecarlo(montecarlo::MontecarloArgs),
    /// Write a run's trajectories (TUM) or its whole measurement graph (g2o).
    Export(export::ExportArgs),
    /// Solve a g2o file (VERTEX_SE2, VERTEX_XY, EDGE_SE2, EDGE_SE2_XY, FIX), or the whole
    /// source of an experiment from the odometry initial guess, with the batch solver.
    Solve(solve::SolveArgs),
    /// Time a variant per step with no recording: median, p99, the first and last tenth of
    /// the run, memory growth; optionally across window sizes and with a recording.
    Bench(bench::BenchArgs),
    /// Plan a grid of settings × seeds as shards (`DIR/sweep.toml`) and run them here
    /// (`--local`) or write them for GNU parallel or a Slurm array job (`--emit`).
    Sweep(Box<sweep::SweepArgs>),
    /// Run one shard of a planned sweep into `DIR/shards/ID/` (skipped when complete).
    Shard(shard::ShardArgs),
    /// Aggregate a sweep's complete shards into `sweep.csv` and `sweep.rrd`.
    Merge(merge::MergeArgs),
    /// Fit the experiment's noise parameters to the residuals at the true states (a
    /// simulation, or MRCLAM's Vicon and surveyed landmarks); prints the TOML to paste.
    Calibrate(calibrate::CalibrateArgs),
}

/// The experiment and its command-line overrides.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// Experiment file (TOML).
    pub experiment: PathBuf,
    /// Override the experiment's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override the number of steps: a simulation's `motion.steps`, or for a dataset
    /// `dataset.max_steps` (its first N steps).
    #[arg(long)]
    pub steps: Option<usize>,
}

/// `--set KEY=VALUE` overrides of single keys (a sweep has its own `--set`, of lists).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SetArgs {
    /// Override a key of the experiment file, `KEY=VALUE` (e.g. `dataset.robot=3`,
    /// `backend.window=10`, `variants.define.w5.window=5`); repeat for several. The value is
    /// TOML and the result is validated like the file.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl SetArgs {
    /// The overrides, each `KEY=VALUE` split and its value parsed as TOML.
    pub fn parse(&self) -> Result<Vec<crate::config::Set>> {
        self.set
            .iter()
            .map(|text| match text.split_once('=') {
                Some((key, value)) if !key.trim().is_empty() => {
                    Ok((key.trim().to_string(), crate::config::parse_value(value)))
                }
                _ => Err(Error::Usage(format!(
                    "--set {text}: expected KEY=VALUE, e.g. --set dataset.robot=3"
                ))),
            })
            .collect()
    }
}

impl ExperimentArgs {
    /// Loads the experiment with the overrides applied (`--set` written into the file's
    /// TOML first, then `--seed` and `--steps`), validated again, and refused if one run of
    /// it cannot fit in memory.
    pub fn load_with(&self, set: &SetArgs) -> Result<Experiment> {
        let sets = set.parse()?;
        let mut e = if sets.is_empty() {
            Experiment::load(&self.experiment)?
        } else {
            let text = std::fs::read_to_string(&self.experiment).map_err(|source| Error::Read {
                path: self.experiment.clone(),
                source,
            })?;
            Experiment::with_overrides(&self.experiment, &text, &sets)?
        };
        if let Some(seed) = self.seed {
            e.config.seed = seed;
        }
        if let Some(steps) = self.steps {
            match e.config.dataset.as_mut() {
                Some(d) => d.max_steps = Some(steps),
                None => e.config.motion.steps = steps,
            }
        }
        e.validate()?;
        self.check_memory(&e, 1)?;
        Ok(e)
    }

    /// Refuses `parallel` runs of `e` at once when their memory estimate
    /// ([`Experiment::memory_estimate`]) exceeds the memory available, before anything is
    /// allocated for them.
    pub fn check_memory(&self, e: &Experiment, parallel: usize) -> Result<()> {
        let (Some(estimate), Some(available)) = (e.memory_estimate(), available_memory()) else {
            return Ok(());
        };
        let per_run = Footprint {
            steps: estimate.steps,
            observations_per_step: estimate.observations_per_step,
            bytes_per_step: estimate.bytes_per_step,
        };
        let Some(detail) = memory_refusal(&per_run, parallel, available) else {
            return Ok(());
        };
        Err(match self.steps {
            Some(steps) => Error::Usage(format!("--steps {steps}: {detail}")),
            None => Error::Invalid {
                path: e.path.clone(),
                key: "motion.steps".into(),
                reason: detail,
            },
        })
    }
}

/// What one run holds in memory, from [`Experiment::memory_estimate`].
struct Footprint {
    steps: usize,
    observations_per_step: f64,
    bytes_per_step: f64,
}

/// Why `parallel` runs of the `estimate` do not fit in `available` bytes, if they do not.
fn memory_refusal(estimate: &Footprint, parallel: usize, available: u64) -> Option<String> {
    let needed = estimate.steps as f64 * estimate.bytes_per_step * parallel as f64;
    if needed <= available as f64 {
        return None;
    }
    let runs = if parallel > 1 {
        format!(", {parallel} runs at once")
    } else {
        String::new()
    };
    Some(format!(
        "a run of {} steps needs about {} of memory ({}/step: the steps with their ~{:.0} observations, the trajectory, the metrics{runs}), more than the {} available; use fewer steps",
        estimate.steps,
        crate::output::human_bytes(needed),
        crate::output::human_bytes(estimate.bytes_per_step),
        estimate.observations_per_step,
        crate::output::human_bytes(available as f64),
    ))
}

/// Bytes this process can still allocate: available memory and free swap, within the
/// limit of its control group (cgroup v2) if it has one. `None` where the system does not
/// say (no `/proc/meminfo`).
fn available_memory() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = meminfo.lines().find(|l| l.starts_with(name))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024)
    };
    let mut available = field("MemAvailable:")? + field("SwapFree:").unwrap_or(0);
    let cgroup = |file: &str| -> Option<u64> {
        std::fs::read_to_string(format!("/sys/fs/cgroup/{file}"))
            .ok()?
            .trim()
            .parse()
            .ok()
    };
    if let (Some(max), Some(current)) = (cgroup("memory.max"), cgroup("memory.current")) {
        available = available.min(max.saturating_sub(current));
    }
    Some(available)
}

/// Where outputs go.
#[derive(Debug, Args)]
pub struct OutputArgs {
    /// Output directory (default: `runs/<experiment name>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Overwrite existing outputs.
    #[arg(long)]
    pub force: bool,
}

impl OutputArgs {
    fn dir(&self, e: &Experiment) -> PathBuf {
        self.out.clone().unwrap_or_else(|| e.output_dir())
    }
}

/// How a run reports while it runs.
#[derive(Debug, Args)]
pub struct RunFlags {
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// Leave wall-clock timings out of the outputs, so that two runs with the same seed
    /// give equal recordings.
    #[arg(long)]
    pub no_timing: bool,
}

/// What `run` and `ablate` write into their recordings.
#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Log the map, the window and the metric curves only every K-th step (and the last);
    /// trajectories, the final trajectory and the summary stay complete. For long runs.
    #[arg(long, value_name = "K", default_value = "1", value_parser = record_every)]
    pub record_every: NonZeroUsize,
    /// Write no recordings; `ablate` still writes `summary.csv`.
    #[arg(long)]
    pub no_record: bool,
}

fn record_every(s: &str) -> std::result::Result<NonZeroUsize, String> {
    let n: usize = s.parse().map_err(|e| format!("{e}"))?;
    NonZeroUsize::new(n).ok_or_else(|| {
        "must be at least 1 (1 records every step; use --no-record to write no recording)".into()
    })
}

/// A count that must be at least 1 (`--runs`, `--jobs`, `--max-iterations`, `--chunk`).
fn at_least_one(s: &str) -> std::result::Result<NonZeroUsize, String> {
    let n: usize = s.parse().map_err(|e| format!("{e}"))?;
    NonZeroUsize::new(n).ok_or_else(|| "must be at least 1".into())
}

/// Runs the command line; the caller maps errors to exit codes. SIGINT and SIGTERM end it
/// with nothing half-written left behind (see [`crate::output::interrupt`]).
pub fn main_with(cli: Cli) -> Result<()> {
    crate::output::interrupt::install()
        .map_err(|e| Error::Threads(format!("cannot handle signals: {e}")))?;
    match cli.command {
        Command::Run(args) => run::run(args),
        Command::Ablate(args) => run::ablate(args),
        Command::Montecarlo(args) => montecarlo::montecarlo(args),
        Command::Export(args) => export::export(args),
        Command::Solve(args) => solve::solve(args),
        Command::Bench(args) => bench::bench(args),
        Command::Sweep(args) => sweep::sweep(*args),
        Command::Shard(args) => shard::shard(args),
        Command::Merge(args) => merge::merge(args),
        Command::Calibrate(args) => calibrate::calibrate(args),
    }
}

/// A progress bar over `len` units with a `template` (hidden when `quiet`).
fn progress(quiet: bool, len: u64, template: &str) -> indicatif::ProgressBar {
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(len)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(template)
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_that_do_not_fit_are_refused_with_the_estimate() {
        let e = Footprint {
            steps: 1000,
            observations_per_step: 28.0,
            bytes_per_step: 1024.0,
        };
        assert_eq!(memory_refusal(&e, 1, 1024 * 1000), None);
        let one = memory_refusal(&e, 1, 1024 * 999).unwrap();
        assert_eq!(
            one,
            "a run of 1000 steps needs about 1000 KiB of memory (1.00 KiB/step: the steps with their ~28 observations, the trajectory, the metrics), more than the 999 KiB available; use fewer steps"
        );
        // Parallel runs each hold their own.
        assert_eq!(memory_refusal(&e, 4, 1024 * 4000), None);
        let four = memory_refusal(&e, 4, 1024 * 3999).unwrap();
        assert!(
            four.contains("3.91 MiB of memory") && four.contains("4 runs at once"),
            "{four}"
        );
    }

    #[test]
    fn steps_override_a_simulation_s_motion_and_a_dataset_s_length() {
        let args = |file: &str| ExperimentArgs {
            experiment: PathBuf::from(file),
            seed: None,
            steps: Some(120),
        };
        let sim = args("experiments/seed.toml")
            .load_with(&SetArgs::default())
            .unwrap();
        assert_eq!(sim.config.motion.steps, 120);
        let data = args("experiments/victoria_park.toml")
            .load_with(&SetArgs::default())
            .unwrap();
        assert_eq!(data.config.dataset.unwrap().max_steps, Some(120));
    }

    #[test]
    fn the_memory_estimate_counts_the_steps_and_their_observations() {
        let mut e = crate::config::Experiment::from_str(
            std::path::Path::new("seed.toml"),
            crate::config::SEED_TOML,
        )
        .unwrap();
        let m = e.memory_estimate().unwrap();
        // 441 landmarks over 20 m x 20 m, a sensor ring of radius 3 m.
        let ring = std::f64::consts::PI * (9.0 - 0.01);
        assert!((m.observations_per_step - 441.0 / 400.0 * ring).abs() < 1e-9);
        assert!(m.bytes_per_step > 24.0 * m.observations_per_step);
        e.config.motion.steps *= 10;
        assert_eq!(e.memory_estimate().unwrap().total(), 10.0 * m.total());
        assert!(available_memory().is_some_and(|b| b > 0));
    }
}
