//! `swslam bench`: what a step costs, measured the way a user pays for it.
//!
//! Every number is wall-clock time of one estimator step as an online user runs it
//! ([`Estimator::step`] with [`Detail::Latest`]: front-end, back-end solve,
//! marginalisation, the latest pose's covariance and the snapshot, refilled in one kept for
//! the run), on this machine, in
//! this process, with the source prepared beforehand. The window's other covariances (for a
//! recording's ellipses and the landmark NEES) are not in it.
//! Three measurements:
//!
//! - **per-step time** of a variant: median, p10, p90, p99 and maximum, and the median of
//!   the first and last tenth of the run with their ratio (flat cost means a ratio near 1),
//!   plus the resident memory the run added by the end (read from `/proc/self/status`);
//! - **scaling with the window size**: the same run for each `W` in `--windows`;
//! - **recording overhead**: the same run with and without a `.rrd` written, alternated
//!   `--repeat` times, as the ratio of the medians.
//!
//! A timing says as much about the machine as about the code: measure on a quiet core
//! (nothing else running, pinned with `taskset -c N`), and compare two builds by
//! alternating their runs (`scripts/bench_compare.sh`). The p10–p90 range shows how much
//! the steps of one run spread.

use crate::config::{Experiment, Mode, Variant};
use crate::error::{Error, Result};
use crate::estimator::{Detail, Estimator, Snapshot};
use crate::record::{self, Cadence, OpenOptions, Recorder, Recording, Target};
use crate::runner::{run_variant, Observer};
use crate::step::Source;
use std::num::NonZeroUsize;
use std::path::Path;
use std::time::Instant;

/// Per-step wall times of one run, in seconds, and the memory it added.
#[derive(Debug, Clone)]
pub struct StepTimes {
    pub seconds: Vec<f64>,
    /// LM iterations of each step: the back-end's, or the front-end's without a back-end.
    pub iterations: Vec<usize>,
    /// Resident memory added during the run (bytes), sampled at each tenth of the run.
    pub rss_growth: Vec<i64>,
}

/// Resident set size of this process in bytes, where `/proc` has it.
pub fn resident_bytes() -> Option<i64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: i64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Runs `variant` over `sim` with no recording, timing every step.
pub fn time_steps(e: &Experiment, variant: &Variant, sim: &Source) -> StepTimes {
    let mut estimator = Estimator::new(&e.config, variant);
    let n = sim.steps.len();
    let mut seconds = Vec::with_capacity(n);
    let mut iterations = Vec::with_capacity(n);
    let before = resident_bytes().unwrap_or(0);
    let mut rss_growth = Vec::new();
    // One snapshot for the run, refilled every step, as a real-time consumer would keep.
    let mut snapshot = Snapshot::default();
    for (k, step) in sim.steps.iter().enumerate() {
        let t = Instant::now();
        estimator.step(step, Detail::Latest, &mut snapshot);
        seconds.push(t.elapsed().as_secs_f64());
        let report = snapshot.backend.as_ref().or(snapshot.frontend.as_ref());
        iterations.push(report.map_or(0, |r| r.iterations));
        std::hint::black_box(&snapshot);
        if n >= 10 && (k + 1) % (n / 10) == 0 && rss_growth.len() < 10 {
            rss_growth.push(resident_bytes().unwrap_or(0) - before);
        }
    }
    StepTimes {
        seconds,
        iterations,
        rss_growth,
    }
}

impl StepTimes {
    /// Mean LM iterations per step over the first and the last tenth of the run: whether a
    /// growing step time comes from more iterations or from dearer ones.
    pub fn iterations_first_last(&self) -> (f64, f64) {
        let n = self.iterations.len();
        let tenth = tenth_len(n);
        let mean = |v: &[usize]| v.iter().sum::<usize>() as f64 / v.len().max(1) as f64;
        (
            mean(&self.iterations[..tenth]),
            mean(&self.iterations[n - tenth..]),
        )
    }
}

/// Steps in a tenth of a run of `n`: at least one, at most the run.
fn tenth_len(n: usize) -> usize {
    (n / 10).max(1).min(n)
}

/// Summary statistics of step times.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeStats {
    pub steps: usize,
    pub median: f64,
    pub p10: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
    pub first_tenth_median: f64,
    pub last_tenth_median: f64,
}

impl TimeStats {
    pub fn of(seconds: &[f64]) -> Self {
        let n = seconds.len();
        let tenth = tenth_len(n);
        Self {
            steps: n,
            median: quantile(seconds, 0.5),
            p10: quantile(seconds, 0.1),
            p90: quantile(seconds, 0.9),
            p99: quantile(seconds, 0.99),
            max: seconds.iter().copied().fold(f64::NAN, f64::max),
            first_tenth_median: quantile(&seconds[..tenth], 0.5),
            last_tenth_median: quantile(&seconds[n - tenth..], 0.5),
        }
    }

    /// Last tenth over first tenth: 1 when the cost per step does not grow.
    pub fn growth(&self) -> f64 {
        self.last_tenth_median / self.first_tenth_median
    }
}

/// The `q`-quantile (nearest rank) of `values`; NaN when empty.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let rank = ((q * v.len() as f64).ceil() as usize).clamp(1, v.len());
    v[rank - 1]
}

struct Nothing;

impl Observer for Nothing {
    fn on_step(&mut self, _: &crate::estimator::Snapshot, _: &crate::metrics::StepMetrics) {}
}

/// Wall time of one whole run of `variant`, with a recording written to `path` or none.
fn timed_run(e: &Experiment, variant: &Variant, sim: &Source, path: Option<&Path>) -> Result<f64> {
    let t = Instant::now();
    match path {
        None => {
            run_variant(e, variant, sim, &mut Nothing);
        }
        Some(path) => {
            let rec = Recording::create(
                path,
                OpenOptions {
                    recording_id: format!("swslam-bench-{}", variant.name),
                    connect: None,
                    blueprint: record::variant_blueprint(false),
                },
            )?;
            let steps = sim.steps.len();
            let mut recorder = Recorder::new(
                vec![Target {
                    stream: rec.stream.clone(),
                    prefix: String::new(),
                    series: None,
                }],
                true,
                Cadence::new(NonZeroUsize::MIN, steps),
            );
            recorder.log_static(&sim.landmarks);
            run_variant(e, variant, sim, &mut recorder);
            if let Some(err) = recorder.errors.first() {
                return Err(Error::Record {
                    path: path.to_path_buf(),
                    message: err.clone(),
                });
            }
            drop(recorder);
            rec.finish()?;
        }
    }
    Ok(t.elapsed().as_secs_f64())
}

/// Median run time without and with a recording (alternating, `repeat` times each), and
/// the size of the recording in bytes.
pub fn recording_overhead(
    e: &Experiment,
    variant: &Variant,
    sim: &Source,
    repeat: usize,
    dir: &Path,
) -> Result<(f64, f64, u64)> {
    let path = dir.join(format!("bench-{}.rrd", variant.name));
    let mut without = Vec::new();
    let mut with = Vec::new();
    for _ in 0..repeat.max(1) {
        without.push(timed_run(e, variant, sim, None)?);
        with.push(timed_run(e, variant, sim, Some(&path))?);
    }
    let size = std::fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
    let _ = std::fs::remove_file(&path);
    Ok((quantile(&without, 0.5), quantile(&with, 0.5), size))
}

/// The variant to benchmark with its window set to `w` (for the built-in windowed modes).
pub fn with_window(variant: &Variant, w: usize) -> Variant {
    let mut v = variant.clone();
    if v.mode != Mode::FrontendOnly && v.mode != Mode::FullBatch {
        v.window = w;
    }
    v
}

fn us(s: f64) -> String {
    format!("{:.1}", s * 1e6)
}

/// Prints one row of per-step statistics, with the mean LM iterations of the first and last
/// tenth.
pub fn print_row(label: &str, s: &TimeStats, iterations: (f64, f64), rss: Option<i64>) {
    println!(
        "{label:<28} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12} {:>12} {:>7.2} {:>13} {:>10}",
        s.steps,
        us(s.median),
        us(s.p10),
        us(s.p90),
        us(s.p99),
        us(s.max),
        us(s.first_tenth_median),
        us(s.last_tenth_median),
        s.growth(),
        format!("{:.2}/{:.2}", iterations.0, iterations.1),
        rss.map_or("-".into(), |b| format!(
            "{:.1}",
            b as f64 / (1024.0 * 1024.0)
        )),
    );
}

/// Prints the header over [`print_row`]'s columns.
pub fn print_header() {
    println!(
        "{:<28} {:>8} {:>10} {:>10} {:>10} {:>10} {:>10} {:>12} {:>12} {:>7} {:>13} {:>10}",
        "run",
        "steps",
        "median us",
        "p10 us",
        "p90 us",
        "p99 us",
        "max us",
        "first10% us",
        "last10% us",
        "last/1st",
        "LM it 1st/last",
        "+RSS MiB"
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::simulate;

    #[test]
    fn iterations_are_averaged_over_the_first_and_last_tenth() {
        let t = StepTimes {
            seconds: vec![0.0; 20],
            iterations: (1..=20).collect(),
            rss_growth: Vec::new(),
        };
        assert_eq!(t.iterations_first_last(), (1.5, 19.5));
        let short = StepTimes {
            seconds: vec![0.0; 3],
            iterations: vec![4, 5, 6],
            rss_growth: Vec::new(),
        };
        assert_eq!(short.iterations_first_last(), (4.0, 6.0));
    }

    #[test]
    fn quantiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.0);
        assert_eq!(quantile(&v, 0.99), 99.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[3.0], 0.99), 3.0);
        assert!(quantile(&[], 0.5).is_nan());
    }

    #[test]
    fn stats_give_the_spread_from_p10_to_p90() {
        let v: Vec<f64> = (1..=200).rev().map(f64::from).collect();
        let s = TimeStats::of(&v);
        assert_eq!((s.p10, s.median, s.p90), (20.0, 100.0, 180.0));
        assert_eq!((s.p99, s.max, s.steps), (198.0, 200.0, 200));
    }

    #[test]
    fn growth_compares_the_last_tenth_with_the_first() {
        let mut v = vec![1.0; 50];
        v.extend(vec![3.0; 50]);
        let s = TimeStats::of(&v);
        assert_eq!(s.first_tenth_median, 1.0);
        assert_eq!(s.last_tenth_median, 3.0);
        assert_eq!(s.growth(), 3.0);
        assert_eq!(s.median, 1.0);
        assert_eq!(s.max, 3.0);
    }

    #[test]
    fn timing_a_short_run_gives_one_time_per_step() {
        let mut e = Experiment::load(Path::new("experiments/seed.toml")).unwrap();
        e.config.motion.steps = 20;
        let sim = simulate(&e.config);
        let v = e.variant("window_prior").unwrap();
        let t = time_steps(&e, &with_window(&v, 5), &sim);
        assert_eq!(t.seconds.len(), 20);
        assert!(t.seconds.iter().all(|s| *s > 0.0));
        assert_eq!(t.rss_growth.len(), 10);
        assert_eq!(with_window(&v, 5).window, 5);
        let f = e.variant("frontend_only").unwrap();
        assert_eq!(with_window(&f, 5).window, f.window);
    }
}
