//! `swslam montecarlo`: every variant over many seeds, in parallel; per-run and per-variant
//! CSVs, the ANEES curves against their bounds in `montecarlo.rrd`, and `run.json`.

use super::{at_least_one, ExperimentArgs, OutputArgs, RunFlags, SetArgs};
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
    // The library's Monte Carlo runs do not stop at a non-finite state as a single run
    // does; an overflow shows in the summaries.
    for r in all.iter().flatten() {
        let run = format!("{} (seed {})", r.summary.variant, r.seed);
        crate::runner::check_summary(&r.summary, &run)?;
    }
    for records in &all {
        let lost = records
            .iter()
            .filter(|r| crate::runner::tracking_warning(&r.summary).is_some())
            .count();
        if let (Some(first), true) = (records.first(), lost > 0) {
            eprintln!(
                "warning: {} lost tracking on most steps in {lost} of {runs} runs (e.g. {})",
                first.summary.variant,
                records
                    .iter()
                    .find_map(|r| crate::runner::tracking_warning(&r.summary)
                        .map(|w| format!("seed {}: {w}", r.seed)))
                    .unwrap_or_default()
            );
        }
    }

    out.write(CSV, mc::runs_csv(&all).as_bytes())?;
    let summaries: Vec<mc::VariantSummary> = all.iter().map(|r| mc::summarize(r)).collect();
    out.write(SUMMARY_CSV, mc::summary_csv(&summaries).as_bytes())?;

    let labels: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
    let rec = Recording::create_at(
        &out.staged(RRD),
        &out.destination(RRD),
        OpenOptions {
            recording_id: format!(
                "swslam-{}-montecarlo-seed{}-runs{runs}",
                e.name, e.config.seed
            ),
            connect: None,
            blueprint: record::montecarlo_blueprint_with(
                &labels,
                &summaries
                    .iter()
                    .map(|s| !s.landmarks.anees.is_nan())
                    .collect::<Vec<_>>(),
            ),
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
        &labels,
        e.config.seed,
        NonZeroUsize::MIN,
    )
    .map_err(err)?;
    for (i, records) in all.iter().enumerate() {
        record::log_montecarlo(
            &rec.stream,
            &labels[i],
            record::variant_color(&labels[i]),
            &mc::step_stats(records),
            runs,
        )
        .map_err(err)?;
    }
    rec.finish()?;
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
