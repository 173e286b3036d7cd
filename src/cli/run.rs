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
use crate::step::Source;
use clap::Args;
use indicatif::ProgressBar;
use std::path::Path;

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
        let names = self.output_names(variants);
        let dir = self.output.dir(self.experiment);
        // Before any work; checked again under the directory's lock.
        let existing: Vec<_> = names.iter().map(|n| dir.join(n)).collect();
        check_free(&existing, self.output.force)?;

        let mut e = self.experiment.clone();
        let (sim, notes) = crate::runner::load_source(&mut e, true)?;
        let out = OutputSet::create(&dir, &names, self.output.force)?;
        let connect = match self.connect {
            Some(url) => record::reachable_viewer(url)?,
            None => None,
        };
        let session = Session {
            job: self,
            dir: &dir,
            e: &e,
            sim: &sim,
            notes: &notes,
            out: &out,
            connect: connect.as_deref(),
            config_toml: e.resolved_toml(),
            labels: variants.iter().map(|v| v.name.clone()).collect(),
            cadence: Cadence::new(self.record.record_every, sim.steps.len()),
            bar: super::progress(
                self.flags.quiet,
                sim.steps.len() as u64 * variants.len() as u64,
                "{prefix:>16} [{bar:30}] {pos}/{len} steps {elapsed}",
            ),
        };
        let summaries = session.run_all(variants)?;
        for r in &summaries {
            warn_tracking(&r.summary);
        }
        session.write_summaries(&summaries, &names)?;
        for p in out.publish()? {
            if p.extension().is_some_and(|x| x == "rrd") {
                eprintln!("wrote {}", describe_recording(&p, sim.steps.len()));
            } else {
                eprintln!("wrote {}", p.display());
            }
        }
        Ok(summaries)
    }

    /// Whether each variant gets a recording (not `--no-record`).
    fn recording(&self) -> bool {
        !self.record.no_record
    }

    /// The files the job writes: a recording per variant and `compare.rrd` when recording,
    /// then `summary.csv` and `run.json`.
    fn output_names(&self, variants: &[Variant]) -> Vec<String> {
        let mut names: Vec<String> = Vec::new();
        if self.recording() {
            names.extend(variants.iter().map(recording_name));
            if self.compare {
                names.push(COMPARE.into());
            }
        }
        names.push(SUMMARY.into());
        names.push(RUN_JSON.into());
        names
    }
}

/// The recording of variant `v`.
fn recording_name(v: &Variant) -> String {
    format!("{}.rrd", v.name)
}

/// A job with its source loaded and its outputs staged: what each variant's run uses.
struct Session<'a> {
    job: &'a Job<'a>,
    /// The output directory, as the user named it.
    dir: &'a Path,
    e: &'a Experiment,
    sim: &'a Source,
    notes: &'a [String],
    out: &'a OutputSet,
    connect: Option<&'a str>,
    config_toml: String,
    /// The variants' names, in order.
    labels: Vec<String>,
    cadence: Cadence,
    bar: ProgressBar,
}

impl Session<'_> {
    /// Every variant in turn, with `compare.rrd` around them when comparing.
    fn run_all(&self, variants: &[Variant]) -> Result<Vec<SummaryRow>> {
        let comparison = self.open_comparison()?;
        let mut summaries = Vec::new();
        for v in variants {
            self.bar.set_prefix(v.name.clone());
            let row = if self.job.recording() {
                self.run_recorded(v, comparison.as_ref())?
            } else {
                self.run_unrecorded(v)?
            };
            summaries.push(row);
        }
        self.bar.finish_and_clear();
        if let Some(c) = comparison {
            self.log_table(&c, COMPARE, &summaries)?;
            c.finish()?;
        }
        Ok(summaries)
    }

    /// A variant's run with no recording: its summary and NEES steps only.
    fn run_unrecorded(&self, v: &Variant) -> Result<SummaryRow> {
        let mut observer = Progress {
            recorder: None,
            recordings: Vec::new(),
            bar: &self.bar,
            nees: NeesSteps::default(),
        };
        let summary = try_run_variant(self.e, v, self.sim, &mut observer)?;
        Ok(SummaryRow::new(summary, observer.nees))
    }

    /// A variant's run written to its recording, and to `comparison` under its name.
    fn run_recorded(&self, v: &Variant, comparison: Option<&Recording>) -> Result<SummaryRow> {
        let name = recording_name(v);
        let rec = self.open(
            &name,
            OpenOptions {
                recording_id: self.id(&v.name),
                connect: self.connect,
                blueprint: record::variant_blueprint(self.e.config.metrics.observability),
            },
        )?;
        self.log_properties(&rec, &name, std::slice::from_ref(&v.name))?;
        let mut targets = vec![Target {
            stream: rec.stream.clone(),
            prefix: String::new(),
            series: None,
        }];
        if let Some(c) = comparison {
            targets.push(Target {
                stream: c.stream.clone(),
                prefix: format!("{}/", v.name),
                series: Some((v.name.clone(), record::variant_color(&v.name))),
            });
        }
        let mut recorder = Recorder::new(targets, self.timing(), self.cadence)
            .with_estimate_color(record::variant_color(&v.name));
        recorder.log_static(&self.sim.landmarks);
        recorder.log_notes(self.notes);
        let mut observer = Progress {
            recorder: Some(&mut recorder),
            recordings: std::iter::once(&rec).chain(comparison).collect(),
            bar: &self.bar,
            nees: NeesSteps::default(),
        };
        let summary = try_run_variant(self.e, v, self.sim, &mut observer)?;
        let nees = observer.nees;
        if let Some(err) = recorder.errors.first() {
            return Err(Error::Record {
                path: self.out.destination(&name),
                message: err.clone(),
            });
        }
        drop(recorder);
        let row = SummaryRow::new(summary, nees);
        self.log_table(&rec, &name, std::slice::from_ref(&row))?;
        rec.finish()?;
        Ok(row)
    }

    /// `compare.rrd`, open with its properties, when comparing and recording.
    fn open_comparison(&self) -> Result<Option<Recording>> {
        if !(self.job.compare && self.job.recording()) {
            return Ok(None);
        }
        let r = self.open(
            COMPARE,
            OpenOptions {
                recording_id: self.id("compare"),
                connect: None,
                blueprint: record::comparison_blueprint(&self.labels),
            },
        )?;
        self.log_properties(&r, COMPARE, &self.labels)?;
        Ok(Some(r))
    }

    /// Whether timings are kept (not `--no-timing`).
    fn timing(&self) -> bool {
        !self.job.flags.no_timing
    }

    /// The recording id of `what` (a variant or the comparison): experiment, what and seed.
    fn id(&self, what: &str) -> String {
        format!("swslam-{}-{what}-seed{}", self.e.name, self.e.config.seed)
    }

    /// Opens the staged recording `name`, to be published at its destination.
    fn open(&self, name: &str, opts: OpenOptions<'_>) -> Result<Recording> {
        Recording::create_at(&self.out.staged(name), &self.out.destination(name), opts)
    }

    /// Logs the run's properties (experiment, configuration, variants shown) to `r`.
    fn log_properties(&self, r: &Recording, name: &str, shown: &[String]) -> Result<()> {
        let every = self.job.record.record_every;
        let (e, seed) = (self.e, self.e.config.seed);
        record::log_properties(&r.stream, &e.name, &self.config_toml, shown, seed, every).map_err(
            |err| Error::Record {
                path: self.dir.join(name),
                message: err.to_string(),
            },
        )
    }

    /// Logs the summary table of `rows` to the recording `r`, published as `name`.
    fn log_table(&self, r: &Recording, name: &str, rows: &[SummaryRow]) -> Result<()> {
        let table = summary_markdown(rows, self.timing());
        record::log_summary_table(&r.stream, &table).map_err(|err| Error::Record {
            path: self.out.destination(name),
            message: err.to_string(),
        })
    }

    /// Writes `summary.csv` and `run.json` (listing `names`) into the staged outputs.
    fn write_summaries(&self, summaries: &[SummaryRow], names: &[String]) -> Result<()> {
        let timing = self.timing();
        self.out
            .write(SUMMARY, summary_csv(summaries, timing).as_bytes())?;
        let command = if self.job.compare { "ablate" } else { "run" };
        let mut info = RunInfo::new(command, self.e, &self.labels);
        info.no_timing = !timing;
        info.outputs = names.to_vec();
        self.out.write(RUN_JSON, info.to_json().as_bytes())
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
