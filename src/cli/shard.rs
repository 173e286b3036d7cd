//! `swslam shard DIR ID`: runs one shard of a planned sweep (skipped when complete).

use super::at_least_one;
use crate::error::Result;
use crate::sweep::{self, Outcome, Plan};
use clap::Args;
use std::num::NonZeroUsize;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct ShardArgs {
    /// The sweep directory (holding `sweep.toml`).
    dir: PathBuf,
    /// The shard's id (0 to shards − 1; Slurm passes `$SLURM_ARRAY_TASK_ID`).
    id: usize,
    /// Threads for the shard's seeds.
    #[arg(long, default_value = "1", value_parser = at_least_one)]
    jobs: NonZeroUsize,
    /// Say nothing when done.
    #[arg(long)]
    quiet: bool,
}

pub fn shard(args: ShardArgs) -> Result<()> {
    let plan = Plan::load(&args.dir)?;
    let shard = sweep::find(&plan, args.id)?;
    let point = &plan.points[shard.point];
    let outcome = sweep::run_shard(&args.dir, &plan, args.id, args.jobs.get())?;
    if !args.quiet {
        let what = match outcome {
            Outcome::Ran => "done",
            Outcome::AlreadyComplete => "already complete, skipped",
        };
        eprintln!(
            "shard {} (point {}: {}; seeds {}..{}): {what}: {}",
            shard.id,
            point.index,
            point.label,
            shard.first_seed,
            shard.last_seed,
            sweep::shard_dir(&args.dir, shard.id).display()
        );
    }
    Ok(())
}
