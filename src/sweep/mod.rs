//! Sweeps: a grid of settings × Monte Carlo seeds, cut into shards that any scheduler can
//! run, and merged into one table and one recording.
//!
//! ```text
//! swslam sweep EXP --set KEY=V1,V2 … --runs N --out DIR   → DIR/sweep.toml (plan::Plan)
//!   --local                 every shard here                (run_local)
//!   --emit parallel         DIR/jobs.txt                    (emit::jobs_txt)
//!   --emit slurm            DIR/sweep.sbatch                (emit::sbatch)
//! swslam shard DIR ID       DIR/shards/ID/ whole or not at all (shard::run_shard)
//! swslam merge DIR          DIR/sweep.csv, DIR/sweep.rrd    (merge::merge)
//! ```
//!
//! A shard is a fixed range of seeds of one grid point; its id is its place in the plan's
//! table, the same on every machine and every rerun. A shard directory appears only when
//! complete (it is built under a hidden name and renamed), and a complete shard is not run
//! again, so every backend resumes by running the same commands again. Merging recomputes
//! every statistic from the per-run values in a fixed order, so its result is the same bit
//! for bit whatever ran the shards, in whatever order, cut however.

mod emit;
mod merge;
mod plan;
mod shard;

pub use emit::{
    jobs_txt, sbatch, shell_quote, Slurm, JOBS_FILE, SBATCH_FILE, SLURM_DEFAULT_MAX_ARRAY_SIZE,
};
pub use merge::{id_ranges, merge, sweep_csv, Merged, Row};
pub use plan::{digest, Axis, Fixed, Plan, PlanRequest, PLAN_FILE};
pub use shard::{find, run_shard, shard_dir, Outcome};

use crate::error::{Error, Result};
use rayon::prelude::*;
use std::path::Path;

/// Writes `plan` as `DIR/sweep.toml`. The same plan already there is kept (a rerun
/// resumes); a different one is refused unless `force`, and then replaced (shards of the
/// old plan no longer count as complete: their receipts do not match).
pub fn write_plan(dir: &Path, plan: &Plan, force: bool) -> Result<()> {
    let path = dir.join(PLAN_FILE);
    let text = plan.to_toml()?;
    match std::fs::read_to_string(&path) {
        Ok(old) if old == text => return Ok(()),
        Ok(_) if !force => {
            return Err(Error::Usage(format!(
                "{} holds a different sweep; pass --force to replace it, or choose another --out",
                path.display()
            )))
        }
        _ => {}
    }
    crate::output::create_dir(dir)?;
    crate::output::write_atomic(&path, text.as_bytes())
}

/// How many shards ran and how many were complete already.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Progress {
    pub ran: usize,
    pub skipped: usize,
}

/// Runs every shard of the sweep in `dir` here, `jobs` shards at a time (each on one
/// thread); complete shards are skipped. `on_done` is called once per shard.
pub fn run_local(
    dir: &Path,
    plan: &Plan,
    jobs: usize,
    on_done: &(dyn Fn() + Sync),
) -> Result<Progress> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.max(1))
        .build()
        .map_err(|e| Error::Threads(e.to_string()))?;
    let outcomes: Vec<Result<Outcome>> = pool.install(|| {
        plan.shards
            .par_iter()
            .map(|s| {
                let r = run_shard(dir, plan, s.id, 1);
                on_done();
                r
            })
            .collect()
    });
    let mut progress = Progress::default();
    for o in outcomes {
        match o? {
            Outcome::Ran => progress.ran += 1,
            Outcome::AlreadyComplete => progress.skipped += 1,
        }
    }
    Ok(progress)
}
