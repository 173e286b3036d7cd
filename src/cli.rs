//! The command line: `swslam run` and `swslam ablate`.

use crate::config::{Experiment, Variant};
use crate::error::{Error, Result};
use crate::metrics::RunSummary;
use crate::record::{self, Cadence, OpenOptions, Recorder, Recording, Target};
use crate::runner::{run_variant, Observer};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write as _;
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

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
    Run {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        record: RecordArgs,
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
        #[command(flatten)]
        record: RecordArgs,
    },
    /// Write a run's trajectories (TUM) or its whole measurement graph (g2o).
    Export {
        #[command(flatten)]
        common: Common,
        /// Variant whose estimates to write (TUM).
        #[arg(long)]
        variant: Option<String>,
        #[arg(long, value_enum)]
        format: ExportFormat,
    },
    /// Solve a g2o file (VERTEX_SE2, VERTEX_XY, EDGE_SE2, EDGE_SE2_XY, FIX), or the whole
    /// source of an experiment from the odometry initial guess, with the batch solver.
    Solve {
        /// A g2o file, or an experiment (.toml).
        file: PathBuf,
        /// LM iteration limit.
        #[arg(long, default_value_t = 100)]
        max_iterations: usize,
        /// Write the solution as g2o here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Grow the graph this many poses at a time, each prefix solved from the last
        /// (0: one LM over the whole graph from its initial values).
        #[arg(long, default_value_t = 0)]
        chunk: usize,
    },
    /// Time a variant per step with no recording: median, p99, the first and last tenth of
    /// the run, memory growth; optionally across window sizes and with a recording.
    Bench {
        /// Experiment file (TOML).
        experiment: PathBuf,
        /// Variant to time.
        #[arg(long, default_value = "window_prior")]
        variant: String,
        /// Override the number of steps.
        #[arg(long)]
        steps: Option<usize>,
        /// Override the experiment's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Window sizes to time, comma separated (default: the variant's window).
        #[arg(long, value_delimiter = ',')]
        windows: Vec<usize>,
        /// Also time whole runs with and without a `.rrd` written, alternating this many
        /// times, and report the ratio.
        #[arg(long)]
        recording: Option<usize>,
        /// Write every step's time (seconds) as CSV here.
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// Run every variant over many seeds in parallel; write `montecarlo.csv`,
    /// `montecarlo_summary.csv` and `montecarlo.rrd`.
    Montecarlo {
        #[command(flatten)]
        common: Common,
        /// Number of runs (seeds `seed .. seed + runs`).
        #[arg(long, default_value_t = 50)]
        runs: usize,
        /// Parallel jobs (default: the number of cores).
        #[arg(long)]
        jobs: Option<usize>,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum ExportFormat {
    /// `t x y z qx qy qz qw` per pose, for evo (`evo_ape tum truth.tum v.final.tum`).
    Tum,
    /// The full measurement graph with front-end initial values.
    G2o,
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

/// What `run` and `ablate` write into their recordings.
#[derive(Debug, Args)]
pub struct RecordArgs {
    /// Log the map, the window and the metric curves only every K-th step (and the last);
    /// trajectories, the final trajectory and the summary stay complete. For long runs.
    #[arg(long, value_name = "K", default_value_t = 1)]
    pub record_every: usize,
    /// Write no recordings; `ablate` still writes `summary.csv`.
    #[arg(long)]
    pub no_record: bool,
}

impl RecordArgs {
    /// `--record-every`, checked.
    fn every(&self) -> Result<NonZeroUsize> {
        NonZeroUsize::new(self.record_every).ok_or_else(|| {
            Error::Usage(
                "--record-every must be at least 1 (1 records every step; use --no-record to write no recording)".into(),
            )
        })
    }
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
            record,
            variant,
            connect,
        } => {
            record.every()?;
            if record.no_record && connect.is_some() {
                return Err(Error::Usage(
                    "--no-record writes no recording, so there is nothing to --connect; drop one of them".into(),
                ));
            }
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
            let summaries = execute(&e, &common, &record, &variants, false, connect.as_deref())?;
            print_summary(&summaries);
            Ok(())
        }
        Command::Ablate { common, record } => {
            record.every()?;
            let e = common.load()?;
            let variants = e.variants()?;
            let summaries = execute(&e, &common, &record, &variants, true, None)?;
            print_summary(&summaries);
            Ok(())
        }
        Command::Export {
            common,
            variant,
            format,
        } => export(&common, variant.as_deref(), format),
        Command::Solve {
            file,
            max_iterations,
            out,
            chunk,
        } => solve(&file, max_iterations, out.as_deref(), chunk),
        Command::Bench {
            experiment,
            variant,
            steps,
            seed,
            windows,
            recording,
            csv,
        } => bench(
            &experiment,
            &variant,
            steps,
            seed,
            &windows,
            recording,
            csv.as_deref(),
        ),
        Command::Montecarlo { common, runs, jobs } => {
            let e = common.load()?;
            if e.config.dataset.is_some() {
                return Err(Error::Usage(
                    "montecarlo draws new noise per seed; a dataset experiment has one draw (use run or ablate)".into(),
                ));
            }
            if runs == 0 {
                return Err(Error::Usage("--runs must be at least 1".into()));
            }
            if jobs == Some(0) {
                return Err(Error::Usage("--jobs must be at least 1".into()));
            }
            let jobs =
                jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            montecarlo(&e, &common, runs, jobs)
        }
    }
}

fn export(common: &Common, variant: Option<&str>, format: ExportFormat) -> Result<()> {
    use crate::export::write_tum;
    let mut e = common.load()?;
    let dir = common.out_dir(&e);
    let (sim, _) = crate::runner::load_source(&mut e)?;
    let mut written = Vec::new();
    match format {
        ExportFormat::G2o => {
            let path = dir.join(format!("{}.g2o", e.name));
            check_free(std::slice::from_ref(&path), common.force)?;
            create_dir(&dir)?;
            let graph = crate::backend::batch::graph_of_run(&e, &sim).map_err(Error::Usage)?;
            let mut bytes = Vec::new();
            graph.write_g2o(&mut bytes).map_err(|source| Error::Write {
                path: path.clone(),
                source,
            })?;
            write_atomic(&path, &bytes)?;
            written.push(path);
        }
        ExportFormat::Tum => {
            let name =
                variant.ok_or_else(|| Error::Usage("--format tum needs --variant NAME".into()))?;
            let v = e.variant(name)?;
            let paths = [
                dir.join(format!("{name}.online.tum")),
                dir.join(format!("{name}.final.tum")),
                dir.join("truth.tum"),
            ];
            check_free(&paths, common.force)?;
            create_dir(&dir)?;
            let mut online = Vec::new();
            let mut final_traj = Vec::new();
            let observer = &mut |s: &crate::estimator::Snapshot,
                                 _: &crate::metrics::StepMetrics| {
                online.push((s.time, s.estimate))
            };
            struct Collect<'a, F> {
                f: F,
                final_traj: &'a mut Vec<(usize, crate::geometry::Pose2)>,
            }
            impl<F: FnMut(&crate::estimator::Snapshot, &crate::metrics::StepMetrics)> Observer
                for Collect<'_, F>
            {
                fn on_step(
                    &mut self,
                    s: &crate::estimator::Snapshot,
                    m: &crate::metrics::StepMetrics,
                ) {
                    (self.f)(s, m)
                }
                fn on_finish(&mut self, estimator: &crate::estimator::Estimator, _: &RunSummary) {
                    *self.final_traj = estimator.trajectory();
                }
            }
            run_variant(
                &e,
                &v,
                &sim,
                &mut Collect {
                    f: observer,
                    final_traj: &mut final_traj,
                },
            );
            let time_of = |k: usize| sim.steps.get(k).map_or(0.0, |s| s.time);
            let final_traj: Vec<_> = final_traj
                .into_iter()
                .map(|(k, p)| (time_of(k), p))
                .collect();
            let truth: Vec<_> = sim
                .steps
                .iter()
                .filter_map(|s| s.truth.map(|t| (s.time, t)))
                .collect();
            for (path, poses) in paths.iter().zip([&online, &final_traj, &truth]) {
                let mut bytes = Vec::new();
                write_tum(&mut bytes, poses).map_err(|source| Error::Write {
                    path: path.clone(),
                    source,
                })?;
                write_atomic(path, &bytes)?;
                written.push(path.clone());
            }
        }
    }
    for p in written {
        eprintln!("wrote {}", p.display());
    }
    Ok(())
}

fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| Error::Write {
        path: dir.to_path_buf(),
        source,
    })
}

fn solve(file: &Path, max_iterations: usize, out: Option<&Path>, chunk: usize) -> Result<()> {
    use crate::export::{FormatError, Graph};
    let graph = if file.extension().is_some_and(|x| x == "toml") {
        // An experiment: the graph of its source with the odometry initial guess.
        let mut e = Experiment::load(file)?;
        let (source, _) = crate::runner::load_source_with(&mut e, false)?;
        let p = e.config.motion.initial_pose;
        crate::dataset::source::odometry_graph(
            &e.config,
            &source,
            crate::geometry::Pose2::new(p[0], p[1], p[2]),
        )
    } else {
        Graph::load_g2o(file).map_err(|e| match e {
            FormatError::Malformed {
                path,
                line,
                message,
            } => Error::Parse {
                path,
                line,
                column: 1,
                message,
            },
            FormatError::Io { path, source } => Error::Read { path, source },
        })?
    };
    if max_iterations == 0 {
        return Err(Error::Usage("--max-iterations must be at least 1".into()));
    }
    let lm = crate::config::LmConfig {
        max_iterations,
        ..crate::config::LmConfig::default()
    };
    let sol = if chunk == 0 {
        crate::backend::batch::solve_graph(&graph, &lm)
    } else {
        crate::backend::batch::solve_graph_incremental(&graph, &lm, chunk)
    }
    .map_err(|reason| Error::Usage(format!("{}: {reason}", file.display())))?;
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
    if let Some(path) = out {
        let mut solved = graph.clone();
        for (id, p) in solved.poses.iter_mut() {
            *p = sol.states.pose(*id);
        }
        for (id, l) in solved.landmarks.iter_mut() {
            *l = sol.states.landmark(*id);
        }
        let mut bytes = Vec::new();
        solved
            .write_g2o(&mut bytes)
            .map_err(|source| Error::Write {
                path: path.to_path_buf(),
                source,
            })?;
        write_atomic(path, &bytes)?;
        eprintln!("wrote {}", path.display());
    }
    if r.stop.is_failure() {
        return Err(Error::Record {
            path: file.to_path_buf(),
            message: format!("the solve failed: {:?}", r.stop),
        });
    }
    Ok(())
}

fn bench(
    experiment: &Path,
    variant: &str,
    steps: Option<usize>,
    seed: Option<u64>,
    windows: &[usize],
    recording: Option<usize>,
    csv: Option<&Path>,
) -> Result<()> {
    use crate::bench as b;
    let mut e = Experiment::load(experiment)?;
    if let Some(seed) = seed {
        e.config.seed = seed;
    }
    if let Some(steps) = steps {
        e.config.motion.steps = steps;
    }
    e.validate()?;
    let v = e.variant(variant)?;
    if windows.contains(&0) {
        return Err(Error::Usage(
            "--windows: a window holds at least 1 pose".into(),
        ));
    }
    let t = std::time::Instant::now();
    let (sim, _) = crate::runner::load_source(&mut e)?;
    eprintln!(
        "{}: {} steps prepared in {:.2} s; timing {} ({} cores available)",
        experiment.display(),
        sim.steps.len(),
        t.elapsed().as_secs_f64(),
        v.name,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let sizes: Vec<usize> = if windows.is_empty() {
        vec![v.window]
    } else {
        windows.to_vec()
    };
    let mut rows = Vec::new();
    b::print_header();
    for &w in &sizes {
        let vw = b::with_window(&v, w);
        let times = b::time_steps(&e, &vw, &sim);
        let stats = b::TimeStats::of(&times.seconds);
        b::print_row(
            &format!("{} W={}", vw.name, vw.window),
            &stats,
            times.rss_growth.last().copied(),
        );
        rows.push((vw, times));
    }
    if let Some(path) = csv {
        let mut out = String::from("variant,window,step,seconds\n");
        for (vw, times) in &rows {
            for (k, s) in times.seconds.iter().enumerate() {
                out.push_str(&format!("{},{},{k},{s:.9}\n", vw.name, vw.window));
            }
        }
        write_atomic(path, out.as_bytes())?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(repeat) = recording {
        let dir = tempfile_dir()?;
        let (without, with, size) = b::recording_overhead(&e, &v, &sim, repeat, &dir)?;
        let _ = std::fs::remove_dir(&dir);
        println!(
            "recording overhead ({} W={}, median of {} runs each): {:.3} s without, {:.3} s with a .rrd ({:.2} MiB, {:.1} KiB/step): ratio {:.3}",
            v.name,
            v.window,
            repeat.max(1),
            without,
            with,
            size as f64 / (1024.0 * 1024.0),
            size as f64 / 1024.0 / sim.steps.len().max(1) as f64,
            with / without
        );
    }
    Ok(())
}

/// A fresh directory under the system's temporary directory.
fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("swslam-bench-{}", std::process::id()));
    create_dir(&dir)?;
    Ok(dir)
}

fn montecarlo(e: &Experiment, common: &Common, runs: usize, jobs: usize) -> Result<()> {
    use crate::montecarlo as mc;
    let variants = e.variants()?;
    let dir = common.out_dir(e);
    let csv = dir.join("montecarlo.csv");
    let summary_csv = dir.join("montecarlo_summary.csv");
    let rrd = dir.join("montecarlo.rrd");
    check_free(
        &[csv.clone(), summary_csv.clone(), rrd.clone()],
        common.force,
    )?;
    create_dir(&dir)?;
    let bar = if common.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(runs as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("montecarlo [{bar:30}] {pos}/{len} runs {elapsed}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let all =
        mc::run(e, &variants, e.config.seed, runs, jobs, &|| bar.inc(1)).map_err(Error::Usage)?;
    bar.finish_and_clear();

    write_atomic(&csv, mc::runs_csv(&all).as_bytes())?;
    let summaries: Vec<mc::VariantSummary> = all.iter().map(|r| mc::summarize(r)).collect();
    let pm = |s: &mc::Spread, digits: usize| format!("{:.digits$} ± {:.digits$}", s.mean, s.std);
    let consistency = |c: &mc::Consistency| {
        format!(
            "{:.2} [{:.2}, {:.2}] {} ({:.0} % of steps)",
            c.anees,
            c.lower,
            c.upper,
            if c.inside { "inside" } else { "outside" },
            100.0 * c.steps_inside
        )
    };
    let headers = [
        "variant",
        "online pos RMSE [m]",
        "online hdg RMSE [rad]",
        "final traj RMSE [m]",
        "RPE pos [m]",
        "pose ANEES [95 % bounds]",
        "landmark ANEES [95 % bounds]",
        "mean step [ms]",
    ]
    .map(String::from);
    let rows: Vec<[String; 8]> = summaries
        .iter()
        .map(|s| {
            [
                s.variant.clone(),
                pm(&s.online_position_rmse, 4),
                pm(&s.online_heading_rmse, 4),
                pm(&s.final_position_rmse, 4),
                pm(&s.rpe_position_rmse, 4),
                consistency(&s.pose),
                consistency(&s.landmarks),
                pm(&s.mean_step_ms, 3),
            ]
        })
        .collect();
    let mut text = String::from("variant,runs,online_position_rmse_mean,online_position_rmse_std,online_heading_rmse_mean,online_heading_rmse_std,final_trajectory_rmse_mean,final_trajectory_rmse_std,rpe_position_rmse_mean,rpe_position_rmse_std,pose_anees,pose_anees_lower,pose_anees_upper,pose_anees_inside,landmark_anees,landmark_anees_lower,landmark_anees_upper,landmark_anees_inside\n");
    for s in &summaries {
        text += &format!(
            "{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.4},{:.4},{:.4},{},{:.4},{:.4},{:.4},{}\n",
            s.variant,
            s.runs,
            s.online_position_rmse.mean,
            s.online_position_rmse.std,
            s.online_heading_rmse.mean,
            s.online_heading_rmse.std,
            s.final_position_rmse.mean,
            s.final_position_rmse.std,
            s.rpe_position_rmse.mean,
            s.rpe_position_rmse.std,
            s.pose.anees,
            s.pose.lower,
            s.pose.upper,
            s.pose.inside,
            s.landmarks.anees,
            s.landmarks.lower,
            s.landmarks.upper,
            s.landmarks.inside
        );
    }
    write_atomic(&summary_csv, text.as_bytes())?;

    let names: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
    let rec = Recording::create(
        &rrd,
        OpenOptions {
            recording_id: format!(
                "swslam-{}-montecarlo-seed{}-runs{runs}",
                e.name, e.config.seed
            ),
            connect: None,
            blueprint: record::montecarlo_blueprint(&names),
        },
    )?;
    let err = |m: rerun::RecordingStreamError| Error::Record {
        path: rrd.clone(),
        message: m.to_string(),
    };
    record::log_properties(
        &rec.stream,
        &e.name,
        &e.resolved_toml(),
        &names,
        e.config.seed,
        NonZeroUsize::MIN,
    )
    .map_err(err)?;
    for (i, records) in all.iter().enumerate() {
        record::log_montecarlo(
            &rec.stream,
            &names[i],
            record::variant_color(i),
            &mc::step_stats(records),
            runs,
        )
        .map_err(err)?;
    }
    rec.finish()?;
    for p in [&csv, &summary_csv] {
        eprintln!("wrote {}", p.display());
    }
    eprintln!("wrote {}", describe_recording(&rrd, e.config.motion.steps));
    println!(
        "{runs} runs, {jobs} jobs, seeds {}..{}",
        e.config.seed,
        e.config.seed + runs as u64 - 1
    );
    print_table(&headers, &rows);
    Ok(())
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
/// `compare` is set; with `--no-record`, only `summary.csv`.
fn execute(
    e: &Experiment,
    common: &Common,
    record: &RecordArgs,
    variants: &[Variant],
    compare: bool,
    connect: Option<&str>,
) -> Result<Vec<RunSummary>> {
    let every = record.every()?;
    let recording = !record.no_record;
    let dir = common.out_dir(e);
    let file = |v: &Variant| dir.join(format!("{}.rrd", v.name));
    let compare_path = dir.join("compare.rrd");
    let csv_path = dir.join("summary.csv");
    let mut outputs: Vec<PathBuf> = Vec::new();
    if recording {
        outputs.extend(variants.iter().map(file));
        if compare {
            outputs.push(compare_path.clone());
        }
    }
    if compare {
        outputs.push(csv_path.clone());
    }
    check_free(&outputs, common.force)?;
    if !outputs.is_empty() {
        create_dir(&dir)?;
    }

    let mut e = e.clone();
    let (sim, notes) = crate::runner::load_source(&mut e)?;
    let e = &e;
    let config_toml = e.resolved_toml();
    let names: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
    let seed = e.config.seed;
    let id = |what: &str| format!("swslam-{}-{what}-seed{seed}", e.name);
    let cadence = Cadence::new(every, sim.steps.len());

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

    let comparison = if compare && recording {
        let r = Recording::create(
            &compare_path,
            OpenOptions {
                recording_id: id("compare"),
                connect: None,
                blueprint: record::comparison_blueprint(&names),
            },
        )?;
        record::log_properties(&r.stream, &e.name, &config_toml, &names, seed, every).map_err(
            |err| Error::Record {
                path: compare_path.clone(),
                message: err.to_string(),
            },
        )?;
        Some(r)
    } else {
        None
    };

    let mut summaries = Vec::new();
    // Written files, with the number of steps of those that are recordings.
    let mut finished: Vec<(PathBuf, Option<usize>)> = Vec::new();
    for (i, v) in variants.iter().enumerate() {
        bar.set_prefix(v.name.clone());
        if !recording {
            let mut observer = Progress {
                recorder: None,
                bar: &bar,
            };
            summaries.push(run_variant(e, v, &sim, &mut observer));
            continue;
        }
        let path = file(v);
        let rec = Recording::create(
            &path,
            OpenOptions {
                recording_id: id(&v.name),
                connect,
                blueprint: record::variant_blueprint(),
            },
        )?;
        record::log_properties(
            &rec.stream,
            &e.name,
            &config_toml,
            std::slice::from_ref(&v.name),
            seed,
            every,
        )
        .map_err(|err| Error::Record {
            path: path.clone(),
            message: err.to_string(),
        })?;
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
        let mut recorder = Recorder::new(targets, !common.no_timing, cadence);
        recorder.log_static(&sim.landmarks);
        recorder.log_notes(&notes);
        let mut observer = Progress {
            recorder: Some(&mut recorder),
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
        finished.push((rec.finish()?, Some(sim.steps.len())));
        summaries.push(summary);
    }
    bar.finish_and_clear();
    if let Some(c) = comparison {
        finished.push((c.finish()?, Some(sim.steps.len())));
    }
    if compare {
        write_csv(&csv_path, &summaries)?;
        finished.push((csv_path, None));
    }
    for (p, steps) in finished {
        match steps {
            Some(steps) => eprintln!("wrote {}", describe_recording(&p, steps)),
            None => eprintln!("wrote {}", p.display()),
        }
    }
    Ok(summaries)
}

/// `PATH (SIZE, SIZE/step over N steps)`: what a recording costs, to choose `--record-every`.
fn describe_recording(path: &Path, steps: usize) -> String {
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
fn human_bytes(bytes: f64) -> String {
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

/// Passes each step to the recorder, if any, and advances the progress bar.
struct Progress<'a> {
    recorder: Option<&'a mut Recorder>,
    bar: &'a ProgressBar,
}

impl Observer for Progress<'_> {
    fn on_step(
        &mut self,
        snapshot: &crate::estimator::Snapshot,
        metrics: &crate::metrics::StepMetrics,
    ) {
        if let Some(r) = self.recorder.as_mut() {
            r.on_step(snapshot, metrics);
        }
        self.bar.inc(1);
    }

    fn on_finish(&mut self, estimator: &crate::estimator::Estimator, summary: &RunSummary) {
        if let Some(r) = self.recorder.as_mut() {
            r.on_finish(estimator, summary);
        }
    }
}

/// A column of the summary: table header, CSV name, formatter.
type Column = (&'static str, &'static str, fn(&RunSummary) -> String);

/// The summary's columns, shared by the printed table and `summary.csv`.
pub const SUMMARY_COLUMNS: [Column; 14] = [
    ("variant", "variant", |s| s.variant.clone()),
    ("online pos RMSE [m]", "online_position_rmse_m", |s| {
        format!("{:.4}", s.online_position_rmse)
    }),
    ("online hdg RMSE [rad]", "online_heading_rmse_rad", |s| {
        format!("{:.4}", s.online_heading_rmse)
    }),
    ("final traj RMSE [m]", "final_trajectory_rmse_m", |s| {
        format!("{:.4}", s.final_position_rmse)
    }),
    ("RPE pos [m]", "rpe_position_rmse_m", |s| {
        format!("{:.4}", s.rpe_position_rmse)
    }),
    ("RPE hdg [rad]", "rpe_heading_rmse_rad", |s| {
        format!("{:.4}", s.rpe_heading_rmse)
    }),
    ("pose NEES", "mean_pose_nees", |s| {
        format!("{:.2}", s.mean_pose_nees)
    }),
    ("landmark NEES", "mean_landmark_nees", |s| {
        format!("{:.2}", s.mean_landmark_nees)
    }),
    ("mean step [ms]", "mean_step_ms", |s| {
        format!("{:.3}", s.mean_step_ms)
    }),
    ("max step [ms]", "max_step_ms", |s| {
        format!("{:.3}", s.max_step_ms)
    }),
    ("LM iters", "mean_iterations", |s| {
        format!("{:.2}", s.mean_iterations)
    }),
    ("final cost", "final_cost", |s| {
        format!("{:.2}", s.final_cost)
    }),
    ("aligned map RMSE [m]", "aligned_map_rmse_m", |s| {
        format!("{:.4}", s.aligned_map_rmse)
    }),
    ("losses", "tracking_losses", |s| {
        s.tracking_losses.to_string()
    }),
];

/// Writes the summary as CSV.
pub fn write_csv(path: &Path, summaries: &[RunSummary]) -> Result<()> {
    let mut text = SUMMARY_COLUMNS.map(|c| c.1).join(",") + "\n";
    for s in summaries {
        text += &(SUMMARY_COLUMNS.map(|c| (c.2)(s)).join(",") + "\n");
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
    let headers = SUMMARY_COLUMNS.map(|c| c.0.to_string());
    let rows: Vec<[String; 14]> = summaries
        .iter()
        .map(|s| SUMMARY_COLUMNS.map(|c| (c.2)(s)))
        .collect();
    print_table(&headers, &rows);
}

/// Prints rows under headers, the first column left-aligned and the others right-aligned.
pub fn print_table<const N: usize>(headers: &[String; N], rows: &[[String; N]]) {
    let widths: Vec<usize> = (0..N)
        .map(|c| {
            rows.iter()
                .map(|r| r[c].chars().count())
                .chain([headers[c].chars().count()])
                .max()
                .unwrap_or(0)
        })
        .collect();
    let line = |cells: &[String; N]| {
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

#[cfg(test)]
mod tests {
    use super::human_bytes;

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
