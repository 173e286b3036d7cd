//! `swslam montecarlo`: every variant over many seeds, in parallel; per-run and per-variant
//! CSVs and the ANEES curves against their bounds in `montecarlo.rrd`.

use super::{at_least_one, ExperimentArgs, OutputArgs, RunFlags};
use crate::error::{Error, Result};
use crate::montecarlo as mc;
use crate::output::{check_free, create_dir, describe_recording, print_table, write_atomic};
use crate::record::{self, OpenOptions, Recording};
use clap::Args;
use std::num::NonZeroUsize;

#[derive(Debug, Args)]
pub struct MontecarloArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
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
    let e = args.experiment.load()?;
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
    let dir = args.output.dir(&e);
    let csv = dir.join("montecarlo.csv");
    let summary_csv = dir.join("montecarlo_summary.csv");
    let rrd = dir.join("montecarlo.rrd");
    check_free(
        &[csv.clone(), summary_csv.clone(), rrd.clone()],
        args.output.force,
    )?;
    create_dir(&dir)?;
    let bar = super::progress(
        args.flags.quiet,
        runs as u64,
        "montecarlo [{bar:30}] {pos}/{len} runs {elapsed}",
    );
    let all = mc::run(&e, &variants, e.config.seed, runs, jobs, &|| bar.inc(1))?;
    bar.finish_and_clear();

    write_atomic(&csv, mc::runs_csv(&all).as_bytes())?;
    let summaries: Vec<mc::VariantSummary> = all.iter().map(|r| mc::summarize(r)).collect();
    write_atomic(&summary_csv, mc::summary_csv(&summaries).as_bytes())?;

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
    print_summary_table(&summaries);
    Ok(())
}

/// The per-variant table: mean ± std over runs, ANEES with bounds.
fn print_summary_table(summaries: &[mc::VariantSummary]) {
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
    print_table(&headers, &rows);
}
