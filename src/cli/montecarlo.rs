//! `swslam montecarlo`: every variant over many seeds, in parallel; per-run and per-variant
//! CSVs, the ANEES curves against their bounds in `montecarlo.rrd`, and `run.json`.

use super::{at_least_one, ExperimentArgs, OutputArgs, RunFlags, SetArgs};
use crate::config::Experiment;
use crate::error::{Error, Result};
use crate::montecarlo as mc;
use crate::output::{
    check_free, describe_recording, print_table, rounded, OutputSet, RunInfo, RUN_JSON, UNDEFINED,
};
use crate::record::{self, OpenOptions, Recording};
use clap::Args;
use std::num::NonZeroUsize;

#[derive(Debug, Args)]
pub struct MontecarloArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    set: SetArgs,
    #[command(flatten)]
    output: OutputArgs,
    #[command(flatten)]
    flags: RunFlags,
    /// Number of runs (seeds `seed .. seed + runs`).
    #[arg(long, default_value = "50", value_parser = at_least_one)]
    runs: NonZeroUsize,
    /// Parallel jobs (default: the number of cores).
    #[arg(long, value_parser = at_least_one)]
    jobs: Option<NonZeroUsize>,
}

pub fn montecarlo(args: MontecarloArgs) -> Result<()> {
    let e = args.experiment.load_with(&args.set)?;
    if e.config.dataset.is_some() {
        return Err(Error::Usage(
            "montecarlo draws new noise per seed; a dataset experiment has one draw (use run or ablate)".into(),
        ));
    }
    let runs = args.runs.get();
    let jobs = args.jobs.map_or_else(
        || std::thread::available_parallelism().map_or(1, |n| n.get()),
        |j| j.get(),
    );
    let variants = e.variants()?;
    args.experiment.check_memory(&e, jobs.min(runs))?;
    let dir = args.output.dir(&e);
    let names = [CSV, SUMMARY_CSV, RRD, RUN_JSON].map(String::from);
    let existing: Vec<_> = names.iter().map(|n| dir.join(n)).collect();
    check_free(&existing, args.output.force)?;
    let out = OutputSet::create(&dir, &names, args.output.force)?;
    let bar = super::progress(
        args.flags.quiet,
        runs as u64,
        "montecarlo [{bar:30}] {pos}/{len} runs {elapsed}",
    );
    let all = mc::run(&e, &variants, e.config.seed, runs, jobs, &|| bar.inc(1))?;
    bar.finish_and_clear();
    check_runs(&all)?;
    warn_lost_tracking(&all, runs);

    out.write(CSV, mc::runs_csv(&all).as_bytes())?;
    let summaries: Vec<mc::VariantSummary> = all.iter().map(|r| mc::summarize(r)).collect();
    out.write(SUMMARY_CSV, mc::summary_csv(&summaries).as_bytes())?;
    let labels: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
    write_recording(&out, &e, &labels, &all, &summaries, runs)?;
    let mut info = RunInfo::new("montecarlo", &e, &labels);
    info.runs = Some(runs);
    info.no_timing = args.flags.no_timing;
    info.outputs = names.to_vec();
    out.write(RUN_JSON, info.to_json().as_bytes())?;
    for p in out.publish()? {
        if p.extension().is_some_and(|x| x == "rrd") {
            eprintln!("wrote {}", describe_recording(&p, e.config.motion.steps));
        } else {
            eprintln!("wrote {}", p.display());
        }
    }
    println!(
        "{runs} runs, {jobs} jobs, seeds {}..{}",
        e.config.seed,
        e.config.seed + runs as u64 - 1
    );
    print_summary_table(&summaries);
    Ok(())
}

/// Refuses runs whose summaries are not finite: the library's Monte Carlo runs do not stop
/// at a non-finite state as a single run does, so an overflow shows here.
fn check_runs(all: &[Vec<mc::RunRecord>]) -> Result<()> {
    for r in all.iter().flatten() {
        let run = format!("{} (seed {})", r.summary.variant, r.seed);
        crate::runner::check_summary(&r.summary, &run)?;
    }
    Ok(())
}

/// Warns on stderr, once per variant, when some of its `runs` lost tracking on most steps,
/// with the first such run as an example.
fn warn_lost_tracking(all: &[Vec<mc::RunRecord>], runs: usize) {
    for records in all {
        let warnings: Vec<(u64, String)> = records
            .iter()
            .filter_map(|r| crate::runner::tracking_warning(&r.summary).map(|w| (r.seed, w)))
            .collect();
        if let (Some(first), Some((seed, w))) = (records.first(), warnings.first()) {
            eprintln!(
                "warning: {} lost tracking on most steps in {} of {runs} runs (e.g. seed {seed}: {w})",
                first.summary.variant,
                warnings.len(),
            );
        }
    }
}

/// Writes `montecarlo.rrd`: each variant's per-step statistics over its `runs` against their
/// bounds, in a blueprint told which variants have a landmark ANEES.
fn write_recording(
    out: &OutputSet,
    e: &Experiment,
    labels: &[String],
    all: &[Vec<mc::RunRecord>],
    summaries: &[mc::VariantSummary],
    runs: usize,
) -> Result<()> {
    let has_landmarks: Vec<bool> = summaries
        .iter()
        .map(|s| !s.landmarks.anees.is_nan())
        .collect();
    let rec = Recording::create_at(
        &out.staged(RRD),
        &out.destination(RRD),
        OpenOptions {
            recording_id: format!(
                "swslam-{}-montecarlo-seed{}-runs{runs}",
                e.name, e.config.seed
            ),
            connect: None,
            blueprint: record::montecarlo_blueprint_with(labels, &has_landmarks),
        },
    )?;
    let err = |m: rerun::RecordingStreamError| Error::Record {
        path: out.destination(RRD),
        message: m.to_string(),
    };
    record::log_properties(
        &rec.stream,
        &e.name,
        &e.resolved_toml(),
        labels,
        e.config.seed,
        NonZeroUsize::MIN,
    )
    .map_err(err)?;
    for (label, records) in labels.iter().zip(all) {
        let stats = mc::step_stats(records);
        record::log_montecarlo(
            &rec.stream,
            label,
            record::variant_color(label),
            &stats,
            runs,
        )
        .map_err(err)?;
    }
    rec.finish()?;
    Ok(())
}

const CSV: &str = "montecarlo.csv";
const SUMMARY_CSV: &str = "montecarlo_summary.csv";
const RRD: &str = "montecarlo.rrd";

/// The per-variant table: mean ± std over runs, the pose, heading and landmark ANEES with
/// their bounds; undefined values as [`UNDEFINED`].
fn print_summary_table(summaries: &[mc::VariantSummary]) {
    let cell = rounded;
    let pm = |s: &mc::Spread, digits: usize| {
        if s.mean.is_nan() {
            UNDEFINED.to_string()
        } else {
            format!("{} ± {}", cell(s.mean, digits), cell(s.std, digits))
        }
    };
    let consistency = |c: &mc::Consistency| {
        if c.anees.is_nan() {
            return UNDEFINED.to_string();
        }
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
        "heading ANEES [95 % bounds]",
        "landmark ANEES [95 % bounds]",
        "mean step [ms]",
    ]
    .map(String::from);
    let rows: Vec<[String; 9]> = summaries
        .iter()
        .map(|s| {
            [
                s.variant.clone(),
                pm(&s.online_position_rmse, 4),
                pm(&s.online_heading_rmse, 4),
                pm(&s.final_position_rmse, 4),
                pm(&s.rpe_position_rmse, 4),
                consistency(&s.pose),
                consistency(&s.heading),
                consistency(&s.landmarks),
                pm(&s.mean_step_ms, 3),
            ]
        })
        .collect();
    print_table(&headers, &rows);
}
