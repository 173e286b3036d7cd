//! `swslam export`: a run's trajectories as TUM files (for evo), or its whole measurement
//! graph as g2o with the front-end's estimates as initial values.

use super::{ExperimentArgs, OutputArgs, SetArgs};
use crate::error::{Error, Result};
use crate::export::{write_g2o, write_tum};
use crate::graph::Graph;
use crate::output::{check_free, OutputSet};
use crate::runner::{frontend_estimates, try_run_variant, Observer};
use clap::Args;

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ExportFormat {
    /// `t x y z qx qy qz qw` per pose, for evo (`evo_ape tum truth.tum v.final.tum`); a
    /// dataset without ground truth (Victoria Park) writes its batch reference as
    /// `reference.tum` instead of `truth.tum`.
    Tum,
    /// The full measurement graph with front-end initial values.
    G2o,
}

#[derive(Debug, Args)]
pub struct ExportArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    set: SetArgs,
    #[command(flatten)]
    output: OutputArgs,
    /// Variant whose estimates to write (TUM).
    #[arg(long)]
    variant: Option<String>,
    #[arg(long, value_enum)]
    format: ExportFormat,
}

pub fn export(args: ExportArgs) -> Result<()> {
    let mut e = args.experiment.load_with(&args.set)?;
    let dir = args.output.dir(&e);
    let force = args.output.force;
    // The files to write and their bytes, all computed before anything is written.
    let files: Vec<(String, Vec<u8>)> = match args.format {
        ExportFormat::G2o => {
            let name = format!("{}.g2o", e.name);
            check_free(&[dir.join(&name)], force)?;
            let (source, _) = crate::runner::load_source(&mut e, true)?;
            let graph = Graph::of_steps(&e.config, &source.steps, &frontend_estimates(&e, &source));
            let mut bytes = Vec::new();
            write_g2o(&graph, &mut bytes).map_err(|source| match source.kind() {
                std::io::ErrorKind::InvalidInput => Error::Usage(format!(
                    "{}: cannot export as g2o: {source}",
                    e.path.display()
                )),
                _ => Error::Write {
                    path: dir.join(&name),
                    source,
                },
            })?;
            vec![(name, bytes)]
        }
        ExportFormat::Tum => {
            let name = args
                .variant
                .as_deref()
                .ok_or_else(|| Error::Usage("--format tum needs --variant NAME".into()))?;
            let v = e.variant(name)?;
            let names = [
                format!("{name}.online.tum"),
                format!("{name}.final.tum"),
                reference_name(&e).to_string(),
            ];
            let existing: Vec<_> = names.iter().map(|n| dir.join(n)).collect();
            check_free(&existing, force)?;
            let (sim, _) = crate::runner::load_source(&mut e, true)?;
            let mut collect = Collect::default();
            try_run_variant(&e, &v, &sim, &mut collect)?;
            let time_of = |k: usize| sim.steps.get(k).map_or(0.0, |s| s.time);
            let final_traj: Vec<_> = collect
                .final_trajectory
                .into_iter()
                .map(|(k, p)| (time_of(k), p))
                .collect();
            let truth: Vec<_> = sim
                .steps
                .iter()
                .filter_map(|s| s.truth.map(|t| (s.time, t)))
                .collect();
            let mut files = Vec::new();
            for (name, poses) in names
                .into_iter()
                .zip([&collect.online, &final_traj, &truth])
            {
                let mut bytes = Vec::new();
                write_tum(&mut bytes, poses).map_err(|source| Error::Write {
                    path: dir.join(&name),
                    source,
                })?;
                files.push((name, bytes));
            }
            files
        }
    };
    let names: Vec<String> = files.iter().map(|(n, _)| n.clone()).collect();
    let out = OutputSet::create(&dir, &names, force)?;
    for (name, bytes) in &files {
        out.write(name, bytes)?;
    }
    for p in out.publish()? {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

/// The file of the poses the errors are measured against: `truth.tum` where there is a
/// ground truth (simulation, MRCLAM's Vicon), `reference.tum` for Victoria Park, whose
/// "truth" is the batch solution of its own measurements.
fn reference_name(e: &crate::config::Experiment) -> &'static str {
    match e.config.dataset.as_ref().map(|d| d.kind) {
        Some(crate::config::DatasetKind::VictoriaPark) => "reference.tum",
        _ => "truth.tum",
    }
}

/// The online estimates with their times, and the final trajectory.
#[derive(Default)]
struct Collect {
    online: Vec<(f64, crate::geometry::Pose2)>,
    final_trajectory: Vec<(usize, crate::geometry::Pose2)>,
}

impl Observer for Collect {
    fn on_step(&mut self, s: &crate::estimator::Snapshot, _: &crate::metrics::StepMetrics) {
        self.online.push((s.time, s.estimate));
    }

    fn on_finish(
        &mut self,
        estimator: &crate::estimator::Estimator,
        _: &crate::metrics::RunSummary,
    ) {
        self.final_trajectory = estimator.trajectory();
    }
}
