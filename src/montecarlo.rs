//! Monte Carlo evaluation: every variant over many seeds (noise draws, and worlds where the
//! world is random), run in parallel and aggregated per step and per variant.
//!
//! Consistency is judged by the average NEES over runs at each step,
//! `ANEESₖ = (1/N) Σᵢ eᵢₖᵀ Σᵢₖ⁻¹ eᵢₖ`, which for a consistent estimator of a `d`-dimensional
//! state is `χ²_{N d} / N` distributed; its two-sided 95 % bounds come from [`anees_bounds`].
//! Results are identical for any number of jobs: each run depends only on its seed, and
//! runs are collected in seed order.

use crate::config::{Experiment, Variant};
use crate::metrics::{RunSummary, StepMetrics};
use crate::runner::run_variant;
use crate::sim::simulate;
use crate::stats::{anees_bounds, MeanStd};
use rayon::prelude::*;

/// Confidence of the ANEES bounds.
pub const CONFIDENCE: f64 = 0.95;

/// One run of one variant.
#[derive(Debug, Clone)]
pub struct RunRecord {
    pub seed: u64,
    pub summary: RunSummary,
    pub position_error: Vec<f64>,
    pub pose_nees: Vec<Option<f64>>,
    pub landmark_nees: Vec<Option<f64>>,
    /// Heading NEES of the latest pose per step (1 dof).
    pub heading_nees: Vec<Option<f64>>,
}

/// Per-step statistics of one variant over the runs.
#[derive(Debug, Clone, Default)]
pub struct StepStats {
    pub position_error: Vec<MeanStd>,
    pub pose_nees: Vec<MeanStd>,
    pub landmark_nees: Vec<MeanStd>,
    /// Heading NEES per step (empty when the runs did not keep it: a sweep's shards).
    pub heading_nees: Vec<MeanStd>,
}

/// A statistic over runs.
#[derive(Debug, Clone, Copy)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
}

/// Consistency over the run: the mean of the per-step ANEES, the per-step bounds and the
/// share of steps whose ANEES lies inside them.
#[derive(Debug, Clone, Copy)]
pub struct Consistency {
    pub anees: f64,
    pub lower: f64,
    pub upper: f64,
    pub inside: bool,
    pub steps_inside: f64,
}

/// The aggregate of one variant.
#[derive(Debug, Clone)]
pub struct VariantSummary {
    pub variant: String,
    pub runs: usize,
    pub online_position_rmse: Spread,
    pub online_heading_rmse: Spread,
    pub final_position_rmse: Spread,
    pub rpe_position_rmse: Spread,
    pub mean_step_ms: Spread,
    pub pose: Consistency,
    pub landmarks: Consistency,
    /// Heading ANEES (1 dof) with its bounds.
    pub heading: Consistency,
}

/// Runs `variants` over seeds `base_seed + 0 .. base_seed + runs` on `jobs` threads.
/// `on_done` is called once per finished seed (for progress). Records come back grouped by
/// variant, each in seed order.
pub fn run(
    experiment: &Experiment,
    variants: &[Variant],
    base_seed: u64,
    runs: usize,
    jobs: usize,
    on_done: &(dyn Fn() + Sync),
) -> crate::Result<Vec<Vec<RunRecord>>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(jobs.max(1))
        .build()
        .map_err(|e| crate::Error::Threads(e.to_string()))?;
    let per_seed: Vec<Vec<RunRecord>> = pool.install(|| {
        (0..runs as u64)
            .into_par_iter()
            .map(|i| {
                let seed = base_seed.wrapping_add(i);
                let mut e = experiment.clone();
                e.config.seed = seed;
                let sim = simulate(&e.config);
                let records = variants
                    .iter()
                    .map(|v| {
                        let mut position_error = Vec::new();
                        let mut pose_nees = Vec::new();
                        let mut landmark_nees = Vec::new();
                        let mut heading_nees = Vec::new();
                        let summary = run_variant(
                            &e,
                            v,
                            &sim,
                            &mut |_: &crate::estimator::Snapshot, m: &StepMetrics| {
                                position_error.push(m.position_error.unwrap_or(f64::NAN));
                                pose_nees.push(m.pose_nees);
                                landmark_nees.push(m.landmark_nees);
                                heading_nees.push(m.heading_nees);
                            },
                        );
                        RunRecord {
                            seed,
                            summary,
                            position_error,
                            pose_nees,
                            landmark_nees,
                            heading_nees,
                        }
                    })
                    .collect();
                on_done();
                records
            })
            .collect()
    });
    Ok((0..variants.len())
        .map(|v| per_seed.iter().map(|r| r[v].clone()).collect())
        .collect())
}

/// Mean and standard deviation of the finite values, in the order given.
pub fn spread(values: impl Iterator<Item = f64>) -> Spread {
    let mut m = MeanStd::default();
    values.filter(|v| v.is_finite()).for_each(|v| m.push(v));
    Spread {
        mean: m.mean(),
        std: m.std(),
    }
}

/// Per-step statistics over the runs of one variant.
pub fn step_stats(records: &[RunRecord]) -> StepStats {
    let mut stats = step_stats_of(records.iter().map(|r| {
        (
            &r.position_error[..],
            &r.pose_nees[..],
            &r.landmark_nees[..],
        )
    }));
    stats.heading_nees = vec![MeanStd::default(); stats.position_error.len()];
    for r in records {
        for (v, m) in r.heading_nees.iter().zip(stats.heading_nees.iter_mut()) {
            if let Some(v) = v {
                m.push(*v);
            }
        }
    }
    stats
}

/// Per-step statistics over runs given as their per-step position error, pose NEES and
/// landmark NEES, taken in the order given.
pub fn step_stats_of<'a>(
    runs: impl IntoIterator<Item = (&'a [f64], &'a [Option<f64>], &'a [Option<f64>])> + Clone,
) -> StepStats {
    let steps = runs
        .clone()
        .into_iter()
        .map(|r| r.0.len())
        .max()
        .unwrap_or(0);
    let mut s = StepStats {
        position_error: vec![MeanStd::default(); steps],
        pose_nees: vec![MeanStd::default(); steps],
        landmark_nees: vec![MeanStd::default(); steps],
        heading_nees: Vec::new(),
    };
    for (position_error, pose_nees, landmark_nees) in runs {
        for (k, v) in position_error.iter().enumerate() {
            if v.is_finite() {
                s.position_error[k].push(*v);
            }
        }
        for (k, v) in pose_nees.iter().enumerate() {
            if let (Some(v), Some(m)) = (v, s.pose_nees.get_mut(k)) {
                m.push(*v);
            }
        }
        for (k, v) in landmark_nees.iter().enumerate() {
            if let (Some(v), Some(m)) = (v, s.landmark_nees.get_mut(k)) {
                m.push(*v);
            }
        }
    }
    s
}

impl StepStats {
    /// Pose (3 dof) and landmark consistency of `runs` runs.
    pub fn consistency(&self, runs: usize) -> (Consistency, Consistency) {
        (
            consistency(&self.pose_nees, 3, runs),
            // Landmark NEES is already a mean over the window's landmarks; its bounds are
            // those of one 2-dof error per run (conservative: wider than for many landmarks).
            consistency(&self.landmark_nees, 2, runs),
        )
    }

    /// Heading consistency (1 dof) of `runs` runs.
    pub fn heading_consistency(&self, runs: usize) -> Consistency {
        consistency(&self.heading_nees, 1, runs)
    }
}

fn consistency(per_step: &[MeanStd], dof: usize, runs: usize) -> Consistency {
    let (lower, upper) = anees_bounds(dof, runs, CONFIDENCE);
    let defined: Vec<f64> = per_step
        .iter()
        .filter(|m| m.count() == runs && runs > 0)
        .map(|m| m.mean())
        .collect();
    let anees = if defined.is_empty() {
        f64::NAN
    } else {
        defined.iter().sum::<f64>() / defined.len() as f64
    };
    let inside_steps = defined
        .iter()
        .filter(|&&a| a >= lower && a <= upper)
        .count();
    Consistency {
        anees,
        lower,
        upper,
        inside: anees >= lower && anees <= upper,
        steps_inside: if defined.is_empty() {
            f64::NAN
        } else {
            inside_steps as f64 / defined.len() as f64
        },
    }
}

/// Aggregates one variant's runs.
pub fn summarize(records: &[RunRecord]) -> VariantSummary {
    let runs = records.len();
    let stats = step_stats(records);
    let (pose, landmarks) = stats.consistency(runs);
    let by = |f: fn(&RunSummary) -> f64| spread(records.iter().map(|r| f(&r.summary)));
    VariantSummary {
        variant: records
            .first()
            .map(|r| r.summary.variant.clone())
            .unwrap_or_default(),
        runs,
        online_position_rmse: by(|s| s.online_position_rmse),
        online_heading_rmse: by(|s| s.online_heading_rmse),
        final_position_rmse: by(|s| s.final_position_rmse),
        rpe_position_rmse: by(|s| s.rpe_position_rmse),
        mean_step_ms: by(|s| s.mean_step_ms),
        pose,
        landmarks,
        heading: stats.heading_consistency(runs),
    }
}

/// Fields of [`RunSummary`] that say which run it was rather than how it went.
const IDENTITY_FIELDS: [&str; 2] = ["variant", "steps"];

/// Every per-run metric of a summary by name, in alphabetical order: each numeric field of
/// [`RunSummary`] except its identity (`variant`, `steps`). This is the one list of
/// metrics: a field added to the summary appears here, and so in every output built on it
/// (a sweep's shard CSVs and `sweep.csv`), without further code.
pub fn run_metrics(summary: &RunSummary) -> Vec<(String, f64)> {
    let Ok(toml::Value::Table(fields)) = toml::Value::try_from(summary) else {
        return Vec::new();
    };
    fields
        .into_iter()
        .filter(|(name, _)| !IDENTITY_FIELDS.contains(&name.as_str()))
        .filter_map(|(name, v)| match v {
            toml::Value::Float(x) => Some((name, x)),
            toml::Value::Integer(i) => Some((name, i as f64)),
            _ => None,
        })
        .collect()
}

/// True for a metric that is a wall-clock time (its name ends in `_ms`): it depends on the
/// machine and its load, so outputs meant to be reproducible leave it out.
pub fn is_timing(metric: &str) -> bool {
    metric.ends_with("_ms")
}

/// The aggregate of one variant's runs over every reproducible metric of [`run_metrics`]
/// (timings left out): the mean ± std of each, and the pose and landmark ANEES with their
/// bounds. For the same runs in the same order it gives values identical to [`summarize`]'s.
#[derive(Debug, Clone)]
pub struct Aggregate {
    pub runs: usize,
    pub metrics: Vec<(String, Spread)>,
    pub pose: Consistency,
    pub landmarks: Consistency,
}

/// One run's values as [`aggregate`] takes them.
#[derive(Debug, Clone, Copy)]
pub struct RunValues<'a> {
    /// The values of the metrics named in [`aggregate`]'s `names`, in that order.
    pub metrics: &'a [f64],
    pub position_error: &'a [f64],
    pub pose_nees: &'a [Option<f64>],
    pub landmark_nees: &'a [Option<f64>],
}

/// Aggregates runs (in the order given) whose metrics are named `names`.
pub fn aggregate(names: &[String], runs: &[RunValues<'_>]) -> Aggregate {
    let (pose, landmarks) = step_stats_of(
        runs.iter()
            .map(|r| (r.position_error, r.pose_nees, r.landmark_nees)),
    )
    .consistency(runs.len());
    let metrics = names
        .iter()
        .enumerate()
        .filter(|(_, name)| !is_timing(name))
        .map(|(k, name)| {
            let values = runs
                .iter()
                .map(|r| r.metrics.get(k).copied().unwrap_or(f64::NAN));
            (name.clone(), spread(values))
        })
        .collect();
    Aggregate {
        runs: runs.len(),
        metrics,
        pose,
        landmarks,
    }
}

/// A metric with `digits` decimals for a CSV file, or an empty field when it is undefined
/// (NaN: no step or run had what it needs), which CSV readers (pandas, polars) read as
/// missing.
pub(crate) fn csv_metric(value: f64, digits: usize) -> String {
    if value.is_nan() {
        String::new()
    } else {
        format!("{value:.digits$}")
    }
}

/// `montecarlo.csv`: one row per run and variant (no timings, so that the file does not
/// depend on the machine or the number of jobs); undefined metrics are empty fields.
pub fn runs_csv(all: &[Vec<RunRecord>]) -> String {
    let mut out = String::from(
        "variant,seed,online_position_rmse_m,online_heading_rmse_rad,final_trajectory_rmse_m,rpe_position_rmse_m,rpe_heading_rmse_rad,mean_pose_nees,mean_landmark_nees,mean_iterations,final_cost,tracking_losses\n",
    );
    for records in all {
        for r in records {
            let s = &r.summary;
            out += &format!(
                "{},{},{},{},{},{},{},{},{},{},{},{}\n",
                s.variant,
                r.seed,
                csv_metric(s.online_position_rmse, 6),
                csv_metric(s.online_heading_rmse, 6),
                csv_metric(s.final_position_rmse, 6),
                csv_metric(s.rpe_position_rmse, 6),
                csv_metric(s.rpe_heading_rmse, 6),
                csv_metric(s.mean_pose_nees, 4),
                csv_metric(s.mean_landmark_nees, 4),
                csv_metric(s.mean_iterations, 3),
                csv_metric(s.final_cost, 4),
                s.tracking_losses
            );
        }
    }
    out
}

/// `montecarlo_summary.csv`: one row per variant, the mean ± std over runs and the pose,
/// landmark and heading ANEES with their bounds and verdicts (heading last: its columns
/// were appended); undefined values (and the verdict on an undefined ANEES)
/// are empty fields.
pub fn summary_csv(summaries: &[VariantSummary]) -> String {
    let verdict = |c: &Consistency| {
        if c.anees.is_nan() {
            String::new()
        } else {
            c.inside.to_string()
        }
    };
    let mut text = String::from("variant,runs,online_position_rmse_mean,online_position_rmse_std,online_heading_rmse_mean,online_heading_rmse_std,final_trajectory_rmse_mean,final_trajectory_rmse_std,rpe_position_rmse_mean,rpe_position_rmse_std,pose_anees,pose_anees_lower,pose_anees_upper,pose_anees_inside,landmark_anees,landmark_anees_lower,landmark_anees_upper,landmark_anees_inside,heading_anees,heading_anees_lower,heading_anees_upper,heading_anees_inside\n");
    for s in summaries {
        text += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
            s.variant,
            s.runs,
            csv_metric(s.online_position_rmse.mean, 6),
            csv_metric(s.online_position_rmse.std, 6),
            csv_metric(s.online_heading_rmse.mean, 6),
            csv_metric(s.online_heading_rmse.std, 6),
            csv_metric(s.final_position_rmse.mean, 6),
            csv_metric(s.final_position_rmse.std, 6),
            csv_metric(s.rpe_position_rmse.mean, 6),
            csv_metric(s.rpe_position_rmse.std, 6),
            csv_metric(s.pose.anees, 4),
            csv_metric(s.pose.lower, 4),
            csv_metric(s.pose.upper, 4),
            verdict(&s.pose),
            csv_metric(s.landmarks.anees, 4),
            csv_metric(s.landmarks.lower, 4),
            csv_metric(s.landmarks.upper, 4),
            verdict(&s.landmarks),
            csv_metric(s.heading.anees, 4),
            csv_metric(s.heading.lower, 4),
            csv_metric(s.heading.upper, 4),
            verdict(&s.heading)
        );
    }
    text
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn results_do_not_depend_on_the_number_of_jobs() {
        let mut e = Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML).unwrap();
        e.config.motion.steps = 25;
        let variants = e.variants().unwrap();
        let one = run(&e, &variants, 3, 4, 1, &|| {}).unwrap();
        let two = run(&e, &variants, 3, 4, 2, &|| {}).unwrap();
        assert_eq!(runs_csv(&one), runs_csv(&two));
        assert_eq!(
            one[0].iter().map(|r| r.seed).collect::<Vec<_>>(),
            [3, 4, 5, 6]
        );
        let s = summarize(&one[3]);
        assert_eq!(s.runs, 4);
        assert!(s.pose.lower < 3.0 && s.pose.upper > 3.0);
        assert!(s.online_position_rmse.mean > 0.0 && s.online_position_rmse.std > 0.0);
    }

    #[test]
    fn undefined_metrics_are_empty_csv_fields() {
        let mut e = Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML).unwrap();
        e.config.motion.steps = 10;
        let variants = e.variants().unwrap();
        let all = run(&e, &variants, 0, 2, 1, &|| {}).unwrap();
        let runs = runs_csv(&all);
        let summaries: Vec<_> = all.iter().map(|r| summarize(r)).collect();
        let summary = summary_csv(&summaries);
        for text in [&runs, &summary] {
            assert!(!text.to_lowercase().contains("nan"), "{text}");
        }
        // The front-end has no landmark covariances: its landmark NEES and ANEES, and the
        // verdict on it, are undefined.
        let row = runs
            .lines()
            .find(|l| l.starts_with("frontend_only,"))
            .unwrap();
        let cells: Vec<&str> = row.split(',').collect();
        assert_eq!(cells[8], "", "{row}");
        assert!(
            cells[7].parse::<f64>().is_ok(),
            "its pose NEES is defined: {row}"
        );
        let row = summary
            .lines()
            .find(|l| l.starts_with("frontend_only,"))
            .unwrap();
        let cells: Vec<&str> = row.split(',').collect();
        assert_eq!((cells[14], cells[17]), ("", ""), "{row}");
        assert!(
            cells[15].parse::<f64>().is_ok(),
            "the bounds stay defined: {row}"
        );
    }

    #[test]
    fn run_metrics_are_every_numeric_summary_field_but_identity() {
        let mut e = Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML).unwrap();
        e.config.motion.steps = 15;
        let variants = e.variants().unwrap();
        let all = run(&e, &variants, 0, 1, 1, &|| {}).unwrap();
        let s = &all[3][0].summary;
        let metrics = run_metrics(s);
        let names: Vec<&str> = metrics.iter().map(|m| m.0.as_str()).collect();
        for (name, value) in [
            ("online_position_rmse", s.online_position_rmse),
            ("final_position_rmse", s.final_position_rmse),
            ("mean_pose_nees", s.mean_pose_nees),
            ("aligned_map_rmse", s.aligned_map_rmse),
            ("tracking_losses", s.tracking_losses as f64),
            ("mean_step_ms", s.mean_step_ms),
        ] {
            let found = metrics.iter().find(|m| m.0 == name);
            assert_eq!(
                found.map(|m| m.1.to_bits()),
                Some(value.to_bits()),
                "{name}"
            );
        }
        assert!(
            !names.contains(&"variant") && !names.contains(&"steps"),
            "{names:?}"
        );
        let mut sorted = names.clone();
        sorted.sort();
        assert_eq!(names, sorted);
        assert!(is_timing("mean_step_ms") && is_timing("max_step_ms"));
        assert!(!is_timing("mean_iterations"));
    }

    #[test]
    fn aggregate_equals_summarize_bit_for_bit() {
        let mut e = Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML).unwrap();
        e.config.motion.steps = 25;
        let variants = e.variants().unwrap();
        let all = run(&e, &variants, 11, 5, 2, &|| {}).unwrap();
        for records in &all {
            let metrics: Vec<Vec<(String, f64)>> =
                records.iter().map(|r| run_metrics(&r.summary)).collect();
            let names: Vec<String> = metrics[0].iter().map(|m| m.0.clone()).collect();
            let values: Vec<Vec<f64>> = metrics
                .iter()
                .map(|m| m.iter().map(|v| v.1).collect())
                .collect();
            let runs: Vec<RunValues> = records
                .iter()
                .zip(&values)
                .map(|(r, v)| RunValues {
                    metrics: v,
                    position_error: &r.position_error,
                    pose_nees: &r.pose_nees,
                    landmark_nees: &r.landmark_nees,
                })
                .collect();
            let a = aggregate(&names, &runs);
            let s = summarize(records);
            let bits = |x: &Spread| (x.mean.to_bits(), x.std.to_bits());
            let get = |n: &str| a.metrics.iter().find(|m| m.0 == n).map(|m| bits(&m.1));
            assert_eq!(
                get("online_position_rmse"),
                Some(bits(&s.online_position_rmse))
            );
            assert_eq!(
                get("online_heading_rmse"),
                Some(bits(&s.online_heading_rmse))
            );
            assert_eq!(
                get("final_position_rmse"),
                Some(bits(&s.final_position_rmse))
            );
            assert_eq!(get("rpe_position_rmse"), Some(bits(&s.rpe_position_rmse)));
            assert_eq!(get("mean_step_ms"), None, "timings are not aggregated");
            assert_eq!(a.runs, s.runs);
            for (x, y) in [(a.pose, s.pose), (a.landmarks, s.landmarks)] {
                assert_eq!(
                    [x.anees, x.lower, x.upper, x.steps_inside].map(|v| v.to_bits()),
                    [y.anees, y.lower, y.upper, y.steps_inside].map(|v| v.to_bits())
                );
                assert_eq!(x.inside, y.inside);
            }
        }
    }
}
