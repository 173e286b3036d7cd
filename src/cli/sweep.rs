//! `swslam sweep`: plans a grid × seeds sweep as shards in `DIR/sweep.toml`, then runs them
//! here (`--local`) or writes them for GNU parallel or Slurm (`--emit`).

use super::{at_least_one, ExperimentArgs};
use crate::error::{Error, Result};
use crate::sweep::{self, Axis, Fixed, Plan, PlanRequest, Slurm};
use clap::{Args, ValueEnum};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// `DIR/jobs.txt`, one `swslam shard DIR ID` a line, for GNU parallel.
    Parallel,
    /// `DIR/sweep.sbatch`, a Slurm array job with one task per shard.
    Slurm,
}

#[derive(Debug, Args)]
pub struct SweepArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    /// A swept key and its values, `KEY=V1,V2,…` (any key of the experiment file, e.g.
    /// `backend.window=5,10,20`, `motion.noise_sigma[2]=0.01,0.02`). Repeat for a grid;
    /// the first key varies slowest.
    #[arg(long = "set", value_name = "KEY=V1,V2,…", required = true)]
    set: Vec<String>,
    /// Runs per grid point (seeds `seed .. seed + runs`).
    #[arg(long, default_value = "50", value_parser = at_least_one)]
    runs: NonZeroUsize,
    /// Seeds per shard (the unit a scheduler runs).
    #[arg(long, value_name = "R", default_value = "25", value_parser = at_least_one)]
    shard_runs: NonZeroUsize,
    /// The sweep directory: plan, shards, merged results.
    #[arg(long)]
    out: PathBuf,
    /// Replace a different sweep planned in the same directory.
    #[arg(long)]
    force: bool,
    /// Run every shard here (complete shards are skipped).
    #[arg(long, conflicts_with = "emit")]
    local: bool,
    /// Write the shards as work for a scheduler.
    #[arg(long, value_enum)]
    emit: Option<Backend>,
    /// With --local: shards run at once (default: the number of cores).
    #[arg(long, requires = "local", value_parser = at_least_one)]
    jobs: Option<NonZeroUsize>,
    /// With --local: no progress bar.
    #[arg(long)]
    quiet: bool,
    /// The swslam executable the emitted jobs run (default: this one).
    #[arg(long, value_name = "PATH")]
    swslam: Option<PathBuf>,
    /// Slurm: the partition.
    #[arg(long)]
    partition: Option<String>,
    /// Slurm: the time limit per task (e.g. 30, 2:00:00).
    #[arg(long)]
    time: Option<String>,
    /// Slurm: memory per task (e.g. 2G).
    #[arg(long)]
    mem: Option<String>,
    /// Slurm: at most this many tasks running at once.
    #[arg(long, value_name = "K", value_parser = at_least_one)]
    max_running: Option<NonZeroUsize>,
    /// Slurm: cores per task; a shard runs its seeds on that many threads.
    #[arg(long, value_name = "C", default_value = "1", value_parser = at_least_one)]
    cpus_per_task: NonZeroUsize,
}

impl SweepArgs {
    /// The Slurm settings, validated; refused when given without `--emit slurm`.
    fn slurm(&self) -> Result<Slurm> {
        let given = self.partition.is_some()
            || self.time.is_some()
            || self.mem.is_some()
            || self.max_running.is_some()
            || self.cpus_per_task.get() != 1;
        if given && self.emit != Some(Backend::Slurm) {
            return Err(Error::Usage(
                "--partition, --time, --mem, --max-running and --cpus-per-task go with --emit slurm"
                    .into(),
            ));
        }
        let slurm = Slurm {
            partition: self.partition.clone(),
            time: self.time.clone(),
            mem: self.mem.clone(),
            max_running: self.max_running.map(NonZeroUsize::get),
            cpus_per_task: self.cpus_per_task.get(),
        };
        slurm.validate()?;
        Ok(slurm)
    }

    /// The keys every point shares that the command line fixes: `--steps`.
    fn fixed(&self) -> Vec<Fixed> {
        self.experiment
            .steps
            .map(|n| Fixed {
                key: "motion.steps".into(),
                value: toml::Value::Integer(i64::try_from(n).unwrap_or(i64::MAX)),
            })
            .into_iter()
            .collect()
    }

    /// The swslam the emitted jobs run: `--swslam`, or this executable.
    fn executable(&self) -> Result<PathBuf> {
        match &self.swslam {
            Some(p) => Ok(p.clone()),
            None => std::env::current_exe().map_err(|e| {
                Error::Usage(format!(
                    "cannot tell where this swslam is ({e}); pass --swslam PATH"
                ))
            }),
        }
    }
}

/// Plans the sweep into `--out`, then runs its shards here, emits them for a scheduler, or
/// says how to run them.
pub fn sweep(args: SweepArgs) -> Result<()> {
    let axes = args
        .set
        .iter()
        .map(|s| Axis::parse(s))
        .collect::<Result<Vec<_>>>()?;
    let slurm = args.slurm()?;
    if args.swslam.is_some() && args.emit.is_none() {
        return Err(Error::Usage("--swslam goes with --emit".into()));
    }
    let plan = Plan::build(PlanRequest {
        experiment: &args.experiment.experiment,
        base_seed: args.experiment.seed,
        runs: args.runs.get(),
        runs_per_shard: args.shard_runs.get(),
        fixed: args.fixed(),
        axes,
    })?;
    crate::output::create_dir(&args.out)?;
    let dir = std::fs::canonicalize(&args.out).map_err(|source| Error::Read {
        path: args.out.clone(),
        source,
    })?;
    sweep::write_plan(&dir, &plan, args.force)?;
    eprintln!(
        "sweep {}: {} points × {} runs in {} shards of up to {} seeds; plan {}",
        plan.name,
        plan.points.len(),
        plan.runs,
        plan.shards.len(),
        plan.runs_per_shard,
        dir.join(sweep::PLAN_FILE).display()
    );
    let exe = args.executable()?;
    match (args.local, args.emit) {
        (true, _) => run_local(&args, &dir, &plan),
        (false, Some(Backend::Parallel)) => emit_parallel(&exe, &dir, &plan),
        (false, Some(Backend::Slurm)) => emit_slurm(&exe, &dir, &plan, &slurm),
        (false, None) => {
            let show = shown(&dir);
            eprintln!(
                "run each shard with: swslam shard {show} ID   (ID 0 to {})",
                plan.shards.len() - 1
            );
            eprintln!(
                "or plan again with --local or --emit parallel|slurm; then: swslam merge {show}"
            );
            Ok(())
        }
    }
}

/// `--local`: every shard of `plan` run here, `--jobs` at once; complete ones are skipped.
fn run_local(args: &SweepArgs, dir: &Path, plan: &Plan) -> Result<()> {
    let jobs = args.jobs.map_or_else(
        || std::thread::available_parallelism().map_or(1, |n| n.get()),
        |j| j.get(),
    );
    let bar = super::progress(
        args.quiet,
        plan.shards.len() as u64,
        "sweep [{bar:30}] {pos}/{len} shards {elapsed}",
    );
    let done = sweep::run_local(dir, plan, jobs, &|| bar.inc(1))?;
    bar.finish_and_clear();
    eprintln!(
        "{} shards ran, {} were complete already; merge with: swslam merge {}",
        done.ran,
        done.skipped,
        shown(dir)
    );
    Ok(())
}

/// `--emit parallel`: `DIR/jobs.txt`, and how to run and merge it.
fn emit_parallel(exe: &Path, dir: &Path, plan: &Plan) -> Result<()> {
    let path = dir.join(sweep::JOBS_FILE);
    crate::output::write_atomic(&path, sweep::jobs_txt(exe, dir, plan).as_bytes())?;
    let show = shown(dir);
    eprintln!("wrote {}", path.display());
    eprintln!("run:   parallel --joblog {show}/joblog --resume -a {show}/jobs.txt");
    eprintln!("merge: swslam merge {show}");
    Ok(())
}

/// `--emit slurm`: `DIR/sweep.sbatch` (its logs under `DIR/slurm`), and how to submit it.
fn emit_slurm(exe: &Path, dir: &Path, plan: &Plan, slurm: &Slurm) -> Result<()> {
    let path = dir.join(sweep::SBATCH_FILE);
    crate::output::create_dir(&dir.join("slurm"))?;
    let script = sweep::sbatch(exe, dir, plan, slurm)?;
    crate::output::write_atomic(&path, script.as_bytes())?;
    eprintln!("wrote {}", path.display());
    if plan.shards.len() > sweep::SLURM_DEFAULT_MAX_ARRAY_SIZE {
        eprintln!(
            "warning: {} array tasks; Slurm's default MaxArraySize allows {} (raise --shard-runs, or ask for a larger MaxArraySize)",
            plan.shards.len(),
            sweep::SLURM_DEFAULT_MAX_ARRAY_SIZE
        );
    }
    let show = shown(dir);
    eprintln!("run:   sbatch {show}/{}", sweep::SBATCH_FILE);
    eprintln!("merge: swslam merge {show}");
    Ok(())
}

/// A path for a command line a person copies.
fn shown(path: &Path) -> String {
    sweep::shell_quote(&path.to_string_lossy())
}
