//! `swslam solve`: a g2o file, or an experiment's whole source from the odometry initial
//! guess, minimised by the batch solver in one shot or grown in chunks.

use super::at_least_one;
use crate::backend::batch::{solve_graph, solve_graph_incremental};
use crate::config::{Experiment, LmConfig};
use crate::error::{Error, Result};
use crate::export::{load_g2o, write_g2o};
use crate::geometry::Pose2;
use crate::output::{check_free, write_atomic};
use crate::text::TextError;
use clap::Args;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

#[derive(Debug, Args)]
pub struct SolveArgs {
    /// A g2o file, or an experiment (.toml).
    file: PathBuf,
    /// LM iteration limit.
    #[arg(long, default_value = "100", value_parser = at_least_one)]
    max_iterations: NonZeroUsize,
    /// Write the solution as g2o here (not over the input).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Overwrite an existing `--out`.
    #[arg(long)]
    force: bool,
    /// Grow the graph this many poses at a time, each prefix solved from the last
    /// (default: one LM over the whole graph from its initial values).
    #[arg(long, value_parser = at_least_one)]
    chunk: Option<NonZeroUsize>,
}

pub fn solve(args: SolveArgs) -> Result<()> {
    let file = &args.file;
    if let Some(out) = &args.out {
        if same_file(file, out) {
            return Err(Error::Usage(format!(
                "--out {}: that is the input file; write the solution to another path",
                out.display()
            )));
        }
        check_free(std::slice::from_ref(out), args.force)?;
    }
    let graph = if file.extension().is_some_and(|x| x == "toml") {
        // An experiment: the graph of its source with the odometry initial guess.
        let mut e = Experiment::load(file)?;
        let (source, _) = crate::runner::load_source(&mut e, false)?;
        let p = e.config.motion.initial_pose;
        crate::dataset::source::odometry_graph(&e.config, &source, Pose2::new(p[0], p[1], p[2]))
    } else {
        load_g2o(file)?
    };
    if graph.poses.is_empty() {
        return Err(TextError::invalid(
            file,
            "holds no poses (VERTEX_SE2): there is nothing to solve",
        )
        .into());
    }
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
    if r.stop.is_failure() {
        // Nothing is written for a failed solve.
        return Err(Error::Solve {
            what: file.display().to_string(),
            reason: format!("{:?}", r.stop),
        });
    }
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
    Ok(())
}

/// True when `a` and `b` name the same existing file (through any path or link).
fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt as _;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}
