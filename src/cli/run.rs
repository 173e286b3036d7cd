//! `swslam run` and `swslam ablate`: variants over one source, each written as a recording,
//! with `summary.csv` and `run.json`; `ablate` adds the side-by-side `compare.rrd`.

use super::{ExperimentArgs, OutputArgs, RecordArgs, RunFlags, SetArgs};
use crate::config::{Experiment, Mode, Variant};
use crate::error::{Error, Result};
use crate::metrics::RunSummary;
use crate::output::{
    check_free, describe_recording, print_summary, summary_csv, summary_markdown, NeesSteps,
    OutputSet, RunInfo, SummaryRow, RUN_JSON,
};
use crate::record::{self, Cadence, OpenOptions, Recorder, Recording, Target};
use crate::runner::{try_run_variant, Observer};
use clap::Args;
use indicatif::ProgressBar;

#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    set: SetArgs,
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
    set: SetArgs,
    #[command(flatten)]
    output: OutputArgs,
    #[command(flatten)]
    flags: RunFlags,
    #[command(flatten)]
    record: RecordArgs,
}

pub fn run(args: RunArgs) -> Result<()> {
    if let Some(url) = &args.connect {
        record::parse_connect_url(url)?;
    }
    let e = args.experiment.load_with(&args.set)?;
    let variants = match &args.variant {
        Some(name) => vec![e.variant(name).map_err(|_| {
            Error::Usage(format!(
                "--variant {name}: no such variant; known: {}",
                known_variants(&e).join(", ")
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
    print_summary(&job.execute(&variants)?, !args.flags.no_timing);
    Ok(())
}

pub fn ablate(args: AblateArgs) -> Result<()> {
    let e = args.experiment.load_with(&args.set)?;
    let variants = e.variants()?;
    let job = Job {
        experiment: &e,
        output: &args.output,
        flags: &args.flags,
        record: &args.record,
        compare: true,
        connect: None,
    };
    print_summary(&job.execute(&variants)?, !args.flags.no_timing);
    Ok(())
}

/// Every variant name `--variant` accepts: the built-in modes ([`Mode::ALL`]), then the
/// experiment's own definitions.
fn known_variants(e: &Experiment) -> Vec<String> {
    let mut known: Vec<String> = Mode::ALL.iter().map(|m| m.name().to_string()).collect();
    known.extend(e.config.variants.define.keys().cloned());
    known
}

/// Warns on stderr when a run lost tracking on most of its steps.
pub(super) fn warn_tracking(summary: &RunSummary) {
    if let Some(w) = crate::runner::tracking_warning(summary) {
        eprintln!("warning: {w}");
    }
}

/// What `run` and `ablate` share.
struct Job<'a> {
    experiment: &'a Experiment,
    output: &'a OutputArgs,
    flags: &'a RunFlags,
    record: &'a RecordArgs,
    /// Also `compare.rrd` (`ablate`).
    compare: bool,
    connect: Option<&'a str>,
}

impl Job<'_> {
    /// Runs `variants`, writing `<variant>.rrd` each (and `compare.rrd` when comparing),
    /// `summary.csv` and `run.json`; with `--no-record`, only the last two. The outputs are
    /// published together once all are written (an [`OutputSet`]), or not at all.
    fn execute(&self, variants: &[Variant]) -> Result<Vec<SummaryRow>> {
        let every = self.record.record_every;
        let recording = !self.record.no_record;
        let compare = self.compare;
        let dir = self.output.dir(self.experiment);
        let file = |v: &Variant| format!("{}.rrd", v.name);
        let mut names: Vec<String> = Vec::new();
        if recording {
            names.extend(variants.iter().map(file));
            if compare {
                names.push(COMPARE.into());
            }
        }
        names.push(SUMMARY.into());
        names.push(RUN_JSON.into());
        // Before any work; checked again under the directory's lock.
        let existing: Vec<_> = names.iter().map(|n| dir.join(n)).collect();
        check_free(&existing, self.output.force)?;

        let mut e = self.experiment.clone();
        let (sim, notes) = crate::runner::load_source(&mut e, true)?;
        let e = &e;
        let out = OutputSet::create(&dir, &names, self.output.force)?;
        let connect = match self.connect {
            Some(url) => record::reachable_viewer(url)?,
            None => None,
        };
        let config_toml = e.resolved_toml();
        let labels: Vec<String> = variants.iter().map(|v| v.name.clone()).collect();
        let seed = e.config.seed;
        let id = |what: &str| format!("swslam-{}-{what}-seed{seed}", e.name);
        let cadence = Cadence::new(every, sim.steps.len());
        let open = |out: &OutputSet, name: &str, opts: OpenOptions<'_>| {
            Recording::create_at(&out.staged(name), &out.destination(name), opts)
        };
        let properties = |r: &Recording, name: &str, shown: &[String]| {
            record::log_properties(&r.stream, &e.name, &config_toml, shown, seed, every).map_err(
                |err| Error::Record {
                    path: dir.join(name),
                    message: err.to_string(),
                },
            )
        };

        let steps = sim.steps.len() as u64;
        let bar = super::progress(
            self.flags.quiet,
            steps * variants.len() as u64,
            "{prefix:>16} [{bar:30}] {pos}/{len} steps {elapsed}",
        );

        let comparison = if compare && recording {
            let r = open(
                &out,
                COMPARE,
                OpenOptions {
                    recording_id: id("compare"),
                    connect: None,
                    blueprint: record::comparison_blueprint(&labels),
                },
            )?;
            properties(&r, COMPARE, &labels)?;
            Some(r)
        } else {
            None
        };

        let mut summaries = Vec::new();
        for v in variants {
            bar.set_prefix(v.name.clone());
            if !recording {
                let mut observer = Progress {
                    recorder: None,
                    recordings: Vec::new(),
                    bar: &bar,
                    nees: NeesSteps::default(),
                };
                let summary = try_run_variant(e, v, &sim, &mut observer)?;
                summaries.push(SummaryRow::new(summary, observer.nees));
                continue;
            }
            let name = file(v);
            let rec = open(
                &out,
                &name,
                OpenOptions {
                    recording_id: id(&v.name),
                    connect: connect.as_deref(),
                    blueprint: record::variant_blueprint(e.config.metrics.observability),
                },
            )?;
            properties(&rec, &name, std::slice::from_ref(&v.name))?;
            let mut targets = vec![Target {
                stream: rec.stream.clone(),
                prefix: String::new(),
                series: None,
            }];
            if let Some(c) = &comparison {
                targets.push(Target {
                    stream: c.stream.clone(),
                    prefix: format!("{}/", v.name),
                    series: Some((v.name.clone(), record::variant_color(&v.name))),
                });
            }
            let mut recorder = Recorder::new(targets, !self.flags.no_timing, cadence)
                .with_estimate_color(record::variant_color(&v.name));
            recorder.log_static(&sim.landmarks);
            recorder.log_notes(&notes);
            let mut observer = Progress {
                recorder: Some(&mut recorder),
                recordings: std::iter::once(&rec).chain(&comparison).collect(),
                bar: &bar,
                nees: NeesSteps::default(),
            };
            let summary = try_run_variant(e, v, &sim, &mut observer)?;
            let nees = observer.nees;
            if let Some(err) = recorder.errors.first() {
                return Err(Error::Record {
                    path: out.destination(&name),
                    message: err.clone(),
                });
            }
            drop(recorder);
            let row = SummaryRow::new(summary, nees);
            let table = summary_markdown(std::slice::from_ref(&row), !self.flags.no_timing);
            record::log_summary_table(&rec.stream, &table).map_err(|err| Error::Record {
                path: out.destination(&name),
                message: err.to_string(),
            })?;
            rec.finish()?;
            summaries.push(row);
        }
        bar.finish_and_clear();
        if let Some(c) = comparison {
            let table = summary_markdown(&summaries, !self.flags.no_timing);
            record::log_summary_table(&c.stream, &table).map_err(|err| Error::Record {
                path: out.destination(COMPARE),
                message: err.to_string(),
            })?;
            c.finish()?;
        }
        for r in &summaries {
            warn_tracking(&r.summary);
        }
        let timing = !self.flags.no_timing;
        out.write(SUMMARY, summary_csv(&summaries, timing).as_bytes())?;
        let mut info = RunInfo::new(if compare { "ablate" } else { "run" }, e, &labels);
        info.no_timing = !timing;
        info.outputs = names.clone();
        out.write(RUN_JSON, info.to_json().as_bytes())?;
        for p in out.publish()? {
            if p.extension().is_some_and(|x| x == "rrd") {
                eprintln!("wrote {}", describe_recording(&p, sim.steps.len()));
            } else {
                eprintln!("wrote {}", p.display());
            }
        }
        Ok(summaries)
    }
}

/// The side-by-side recording of `ablate`.
const COMPARE: &str = "compare.rrd";
/// The summary table of `run` and `ablate`.
const SUMMARY: &str = "summary.csv";

/// Passes each step to the recorder, if any, and advances the progress bar; stops the run
/// when one of its recordings cannot be written.
struct Progress<'a> {
    recorder: Option<&'a mut Recorder>,
    recordings: Vec<&'a Recording>,
    bar: &'a ProgressBar,
    /// The steps with a NEES, for the summary's ANEES bounds.
    nees: NeesSteps,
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
        self.nees.push(metrics);
        self.bar.inc(1);
    }

    fn on_finish(&mut self, estimator: &crate::estimator::Estimator, summary: &RunSummary) {
        if let Some(r) = self.recorder.as_mut() {
            r.on_finish(estimator, summary);
        }
    }

    fn check(&mut self) -> Result<()> {
        self.recordings.iter().try_for_each(|r| r.check())
    }
}
