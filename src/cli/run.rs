//! `swslam run` and `swslam ablate`: variants over one source, each written as a recording;
//! `ablate` adds the side-by-side `compare.rrd` and `summary.csv`.

use super::{ExperimentArgs, OutputArgs, RecordArgs, RunFlags};
use crate::config::{Experiment, Mode, Variant};
use crate::error::{Error, Result};
use crate::metrics::RunSummary;
use crate::output::{self, check_free, create_dir, describe_recording, print_summary};
use crate::record::{self, Cadence, OpenOptions, Recorder, Recording, Target};
use crate::runner::{run_variant, Observer};
use clap::Args;
use indicatif::ProgressBar;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    output: OutputArgs,
    #[command(flatten)]
    flags: RunFlags,
    #[command(flatten)]
    record: RecordArgs,
    /// Variant to run (default: every variant listed in the experiment).
    #[arg(long)]
    variant: Option<String>,
    /// Also stream live to a running Rerun viewer.
    #[arg(long, num_args = 0..=1, default_missing_value = record::DEFAULT_CONNECT_URL,
          value_name = "URL", conflicts_with = "no_record")]
    connect: Option<String>,
}

#[derive(Debug, Args)]
pub struct AblateArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    output: OutputArgs,
    #[command(flatten)]
    flags: RunFlags,
    #[command(flatten)]
    record: RecordArgs,
}

pub fn run(args: RunArgs) -> Result<()> {
    let e = args.experiment.load()?;
    let variants = match &args.variant {
        Some(name) => vec![e.variant(name).map_err(|_| {
            // Every built-in mode, then the experiment's own definitions.
            let mut known: Vec<String> = Mode::ALL.iter().map(|m| m.name().to_string()).collect();
            known.extend(e.config.variants.define.keys().cloned());
            Error::Usage(format!(
                "--variant {name}: no such variant; known: {}",
                known.join(", ")
            ))
        })?],
        None => e.variants()?,
    };
    let job = Job {
        experiment: &e,
        output: &args.output,
        flags: &args.flags,
        record: &args.record,
        compare: false,
        connect: args.connect.as_deref(),
    };
    print_summary(&job.execute(&variants)?);
    Ok(())
}

pub fn ablate(args: AblateArgs) -> Result<()> {
    let e = args.experiment.load()?;
    let variants = e.variants()?;
    let job = Job {
        experiment: &e,
        output: &args.output,
        flags: &args.flags,
        record: &args.record,
        compare: true,
        connect: None,
    };
    print_summary(&job.execute(&variants)?);
    Ok(())
}

/// What `run` and `ablate` share.
struct Job<'a> {
    experiment: &'a Experiment,
    output: &'a OutputArgs,
    flags: &'a RunFlags,
    record: &'a RecordArgs,
    /// Also `compare.rrd` and `summary.csv`.
    compare: bool,
    connect: Option<&'a str>,
}

impl Job<'_> {
    /// Runs `variants`, writing `<variant>.rrd` each, plus `compare.rrd` and `summary.csv`
    /// when comparing; with `--no-record`, only `summary.csv`.
    fn execute(&self, variants: &[Variant]) -> Result<Vec<RunSummary>> {
        let every = self.record.record_every;
        let recording = !self.record.no_record;
        let compare = self.compare;
        let dir = self.output.dir(self.experiment);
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
        check_free(&outputs, self.output.force)?;
        if !outputs.is_empty() {
            create_dir(&dir)?;
        }

        let mut e = self.experiment.clone();
        let (sim, notes) = crate::runner::load_source(&mut e, true)?;
        let e = &e;
        let config_toml = e.resolved_toml();
        let names: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
        let seed = e.config.seed;
        let id = |what: &str| format!("swslam-{}-{what}-seed{seed}", e.name);
        let cadence = Cadence::new(every, sim.steps.len());

        let steps = sim.steps.len() as u64;
        let bar = super::progress(
            self.flags.quiet,
            steps * variants.len() as u64,
            "{prefix:>16} [{bar:30}] {pos}/{len} steps {elapsed}",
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
                    connect: self.connect,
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
            let mut recorder = Recorder::new(targets, !self.flags.no_timing, cadence);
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
            output::write_summary_csv(&csv_path, &summaries)?;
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
