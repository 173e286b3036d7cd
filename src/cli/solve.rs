//! `swslam solve`: a g2o file, or an experiment's whole source from the odometry initial
//! guess, minimised by the batch solver in one shot or grown in chunks.

use super::at_least_one;
use crate::backend::batch::{solve_graph, solve_graph_incremental};
use crate::config::{Experiment, LmConfig};
use crate::error::{Error, Result};
use crate::export::{load_g2o, write_g2o};
use crate::geometry::Pose2;
use crate::output::write_atomic;
use clap::Args;
use std::num::NonZeroUsize;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct SolveArgs {
    /// A g2o file, or an experiment (.toml).
    file: PathBuf,
    /// LM iteration limit.
    #[arg(long, default_value = "100", value_parser = at_least_one)]
    max_iterations: NonZeroUsize,
    /// Write the solution as g2o here.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Grow the graph this many poses at a time, each prefix solved from the last
    /// (default: one LM over the whole graph from its initial values).
    #[arg(long, value_parser = at_least_one)]
    chunk: Option<NonZeroUsize>,
}

pub fn solve(args: SolveArgs) -> Result<()> {
    let file = &args.file;
    let graph = if file.extension().is_some_and(|x| x == "toml") {
        // An experiment: the graph of its source with the odometry initial guess.
        let mut e = Experiment::load(file)?;
        let (source, _) = crate::runner::load_source(&mut e, false)?;
        let p = e.config.motion.initial_pose;
        crate::dataset::source::odometry_graph(&e.config, &source, Pose2::new(p[0], p[1], p[2]))
    } else {
        load_g2o(file)?
    };
    let lm = LmConfig {
        max_iterations: args.max_iterations.get(),
        ..LmConfig::default()
    };
    let sol = match args.chunk {
        None => solve_graph(&graph, &lm),
        Some(chunk) => solve_graph_incremental(&graph, &lm, chunk),
    }
    .map_err(|e| Error::solve(file, e))?;
    let r = &sol.report;
    println!(
        "{}: {} poses, {} landmarks, {} odometry and {} observation edges",
        file.display(),
        graph.poses.len(),
        graph.landmarks.len(),
        graph.odometry.len(),
        graph.observations.len()
    );
    println!(
        "initial chi2 {:.6}  final chi2 {:.6}  iterations {}  time {:.3} s  ({:?})",
        r.chi2_before, r.chi2_after, r.iterations, sol.seconds, r.stop
    );
    if let Some(path) = &args.out {
        let mut solved = graph.clone();
        for (id, p) in solved.poses.iter_mut() {
            *p = sol.states.pose(*id);
        }
        for (id, l) in solved.landmarks.iter_mut() {
            *l = sol.states.landmark(*id);
        }
        let mut bytes = Vec::new();
        write_g2o(&solved, &mut bytes).map_err(|source| Error::Write {
            path: path.to_path_buf(),
            source,
        })?;
        write_atomic(path, &bytes)?;
        eprintln!("wrote {}", path.display());
    }
    if r.stop.is_failure() {
        return Err(Error::Solve {
            what: file.display().to_string(),
            reason: format!("{:?}", r.stop),
        });
    }
    Ok(())
}
