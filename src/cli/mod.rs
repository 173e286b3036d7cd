//! The command line: one module per subcommand over the library. Flags are parsed by clap
//! into plain arguments, and an experiment's command-line overrides (`--seed`, `--steps`)
//! are applied and re-validated in one place, [`ExperimentArgs::load`].

mod bench;
mod export;
mod merge;
mod montecarlo;
mod run;
mod shard;
mod solve;
mod sweep;

use crate::config::Experiment;
use crate::error::Result;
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
}

/// The experiment and its command-line overrides.
#[derive(Debug, Args)]
pub struct ExperimentArgs {
    /// Experiment file (TOML).
    pub experiment: PathBuf,
    /// Override the experiment's seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Override the number of steps.
    #[arg(long)]
    pub steps: Option<usize>,
}

impl ExperimentArgs {
    /// Loads the experiment with the overrides applied, validated again.
    pub fn load(&self) -> Result<Experiment> {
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

/// Runs the command line; the caller maps errors to exit codes.
pub fn main_with(cli: Cli) -> Result<()> {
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
