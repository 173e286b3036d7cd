//! One shard: a range of seeds of one grid point, run with the Monte Carlo machinery and
//! written under `DIR/shards/ID/` all at once.
//!
//! A shard directory holds `runs.csv` (every metric of every run), `steps.csv` (the per-step
//! position error and NEES of every run, which the ANEES needs), `shard.rrd` (the shard's
//! Monte Carlo curves) and, written last, `shard.toml`, the receipt: which shard of which
//! point, which seeds, which variants, and the fingerprint of the configuration. All of it
//! is written into a hidden directory beside the final one and renamed into place, so a
//! process killed on the way leaves only a `.ID.partial-…` directory that nothing reads,
//! and `DIR/shards/ID/` with a receipt that matches the plan means the shard is complete.
//! Numbers are written in Rust's shortest round-trip form, so they read back as the same `f64`.

use super::plan::{Plan, Shard};
use crate::error::{Error, Result};
use crate::montecarlo::{self as mc, RunRecord};
use crate::output::write_atomic;
use crate::record::{self, OpenOptions, Recording};
use crate::text::{self, Line, Separator, TextError};
use serde::{Deserialize, Serialize};
use std::num::NonZeroUsize;
use std::path::{Path, PathBuf};

/// The folder of a sweep directory that holds the shards.
pub const SHARDS_DIR: &str = "shards";
const RUNS_CSV: &str = "runs.csv";
const STEPS_CSV: &str = "steps.csv";
const RECORDING: &str = "shard.rrd";
const RECEIPT: &str = "shard.toml";

/// The directory of shard `id`.
pub fn shard_dir(dir: &Path, id: usize) -> PathBuf {
    dir.join(SHARDS_DIR).join(id.to_string())
}

/// What a complete shard holds, written last into it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Receipt {
    id: usize,
    point: usize,
    label: String,
    first_seed: u64,
    last_seed: u64,
    variants: Vec<String>,
    fingerprint: String,
}

impl Receipt {
    fn of(plan: &Plan, shard: &Shard) -> Self {
        let point = &plan.points[shard.point];
        Self {
            id: shard.id,
            point: shard.point,
            label: point.label.clone(),
            first_seed: shard.first_seed,
            last_seed: shard.last_seed,
            variants: point.variants.clone(),
            fingerprint: point.fingerprint.clone(),
        }
    }
}

/// True when `path` holds a complete shard of this plan: its receipt is the one the plan
/// expects (a directory of another plan, or one without a receipt, is not).
fn holds(path: &Path, expected: &Receipt) -> bool {
    std::fs::read_to_string(path.join(RECEIPT))
        .ok()
        .and_then(|t| toml::from_str::<Receipt>(&t).ok())
        .is_some_and(|r| &r == expected)
}

/// True when shard `shard` of `plan` is complete in `dir`.
pub fn is_complete(dir: &Path, plan: &Plan, shard: &Shard) -> bool {
    holds(&shard_dir(dir, shard.id), &Receipt::of(plan, shard))
}

/// The shard of `plan` with id `id`, or a message that says which ids exist.
pub fn find(plan: &Plan, id: usize) -> Result<&Shard> {
    plan.shards.get(id).ok_or_else(|| {
        Error::Usage(format!(
            "the sweep has no shard {id}; its shards are 0 to {}",
            plan.shards.len().saturating_sub(1)
        ))
    })
}

/// What running a shard did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The shard ran and its directory is in place.
    Ran,
    /// The shard was complete already (from an earlier run, or another process that
    /// finished first); nothing was written.
    AlreadyComplete,
}

/// Runs shard `id` of the sweep in `dir` on `jobs` threads, unless it is complete.
pub fn run_shard(dir: &Path, plan: &Plan, id: usize, jobs: usize) -> Result<Outcome> {
    let shard = find(plan, id)?;
    let receipt = Receipt::of(plan, shard);
    let target = shard_dir(dir, id);
    if holds(&target, &receipt) {
        return Ok(Outcome::AlreadyComplete);
    }
    let e = plan.experiment(shard.point)?;
    let variants = e.variants()?;
    let all = mc::run(&e, &variants, shard.first_seed, shard.runs(), jobs, &|| {})?;

    let parent = dir.join(SHARDS_DIR);
    crate::output::create_dir(&parent)?;
    let staged = Staged::new(&parent, &id.to_string())?;
    write_atomic(&staged.path.join(RUNS_CSV), runs_csv(&all).as_bytes())?;
    write_atomic(&staged.path.join(STEPS_CSV), steps_csv(&all).as_bytes())?;
    write_recording(&staged.path.join(RECORDING), plan, shard, &e, &all)?;
    let receipt_text = toml::to_string(&receipt)
        .map_err(|err| Error::Usage(format!("shard {id}: cannot write its receipt: {err}")))?;
    write_atomic(&staged.path.join(RECEIPT), receipt_text.as_bytes())?;
    Ok(if staged.commit(&target, &receipt)? {
        Outcome::Ran
    } else {
        Outcome::AlreadyComplete
    })
}

/// `shard.rrd`: the shard's Monte Carlo curves, as `montecarlo.rrd` draws them.
fn write_recording(
    path: &Path,
    plan: &Plan,
    shard: &Shard,
    e: &crate::config::Experiment,
    all: &[Vec<RunRecord>],
) -> Result<()> {
    let names: Vec<String> = plan.points[shard.point].variants.clone();
    let rec = Recording::create(
        path,
        OpenOptions {
            recording_id: format!(
                "swslam-{}-sweep-shard{}-{}",
                plan.name, shard.id, plan.points[shard.point].fingerprint
            ),
            connect: None,
            blueprint: record::montecarlo_blueprint(&names),
        },
    )?;
    let err = |m: rerun::RecordingStreamError| Error::Record {
        path: path.to_path_buf(),
        message: m.to_string(),
    };
    record::log_properties(
        &rec.stream,
        &format!("{} ({})", plan.name, plan.points[shard.point].label),
        &e.resolved_toml(),
        &names,
        shard.first_seed,
        NonZeroUsize::MIN,
    )
    .map_err(err)?;
    for (i, records) in all.iter().enumerate() {
        record::log_montecarlo(
            &rec.stream,
            &names[i],
            record::variant_color(&names[i]),
            &mc::step_stats(records),
            records.len(),
        )
        .map_err(err)?;
    }
    rec.finish()?;
    Ok(())
}

/// A directory built under a hidden name beside its final place and renamed into it when
/// complete. Dropped without [`Staged::commit`], it is removed.
struct Staged {
    path: PathBuf,
    committed: bool,
}

impl Staged {
    fn new(parent: &Path, name: &str) -> Result<Self> {
        // Process ids repeat across the machines of a cluster; the random part does not.
        let path = parent.join(format!(
            ".{name}.partial-{}-{:016x}",
            std::process::id(),
            rand::random::<u64>()
        ));
        crate::output::create_dir(&path)?;
        Ok(Self {
            path,
            committed: false,
        })
    }

    /// Renames the directory to `target`. Returns false when another process completed the
    /// same shard first (this copy is then discarded). A `target` that is not a complete
    /// shard of this plan (left by another plan) is replaced.
    fn commit(mut self, target: &Path, receipt: &Receipt) -> Result<bool> {
        let write_err = |path: &Path| {
            let path = path.to_path_buf();
            move |source| Error::Write { path, source }
        };
        sync_dir(&self.path).map_err(write_err(&self.path))?;
        if std::fs::rename(&self.path, target).is_err() {
            if holds(target, receipt) {
                return Ok(false);
            }
            if target.exists() {
                let aside = PathBuf::from(format!("{}-stale", self.path.display()));
                std::fs::rename(target, &aside).map_err(write_err(target))?;
                std::fs::remove_dir_all(&aside).map_err(write_err(&aside))?;
            }
            std::fs::rename(&self.path, target).map_err(write_err(target))?;
        }
        self.committed = true;
        if let Some(parent) = target.parent() {
            sync_dir(parent).map_err(write_err(parent))?;
        }
        Ok(true)
    }
}

impl Drop for Staged {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// Makes a directory's entries durable (the files' own data are synced as they are written).
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// `runs.csv`: a row per variant and seed, every metric of [`mc::run_metrics`].
fn runs_csv(all: &[Vec<RunRecord>]) -> String {
    let names: Vec<String> = all
        .iter()
        .flatten()
        .next()
        .map(|r| {
            mc::run_metrics(&r.summary)
                .into_iter()
                .map(|m| m.0)
                .collect()
        })
        .unwrap_or_default();
    let mut out = format!("variant,seed,{}\n", names.join(","));
    for r in all.iter().flatten() {
        out += &format!("{},{}", r.summary.variant, r.seed);
        for (_, v) in mc::run_metrics(&r.summary) {
            out += &format!(",{v:?}");
        }
        out.push('\n');
    }
    out
}

/// `steps.csv`: a row per variant, seed and step; an empty field where a value is undefined.
fn steps_csv(all: &[Vec<RunRecord>]) -> String {
    let opt = |v: Option<f64>| v.map(|v| format!("{v:?}")).unwrap_or_default();
    let mut out = String::from("variant,seed,step,position_error,pose_nees,landmark_nees\n");
    for r in all.iter().flatten() {
        for (k, e) in r.position_error.iter().enumerate() {
            out += &format!(
                "{},{},{k},{e:?},{},{}\n",
                r.summary.variant,
                r.seed,
                opt(r.pose_nees.get(k).copied().flatten()),
                opt(r.landmark_nees.get(k).copied().flatten())
            );
        }
    }
    out
}

/// One run of a shard read back.
#[derive(Debug, Clone, PartialEq)]
pub struct RunData {
    /// Index into the point's variants.
    pub variant: usize,
    pub seed: u64,
    /// In the order of [`ShardData::metrics`].
    pub metrics: Vec<f64>,
    pub position_error: Vec<f64>,
    pub pose_nees: Vec<Option<f64>>,
    pub landmark_nees: Vec<Option<f64>>,
}

/// A complete shard read back.
#[derive(Debug, Clone, PartialEq)]
pub struct ShardData {
    /// The metric names of `runs.csv`.
    pub metrics: Vec<String>,
    /// Every variant and seed of the shard, in the order written.
    pub runs: Vec<RunData>,
}

fn float(line: &Line<'_>, index: usize, name: &str) -> std::result::Result<f64, TextError> {
    let token = line.fields.get(index).copied().unwrap_or("");
    token.parse::<f64>().map_err(|_| {
        line.error(format!(
            "column `{name}`: expected a number, found {}",
            text::quote(token)
        ))
    })
}

fn optional(
    line: &Line<'_>,
    index: usize,
    name: &str,
) -> std::result::Result<Option<f64>, TextError> {
    match line.fields.get(index) {
        Some(&"") => Ok(None),
        _ => float(line, index, name).map(Some),
    }
}

/// Reads a complete shard, checking that it holds every variant and seed of its range
/// exactly once, each with one row per step from 0.
pub fn read_shard(dir: &Path, plan: &Plan, shard: &Shard) -> Result<ShardData> {
    let base = shard_dir(dir, shard.id);
    let variants = &plan.points[shard.point].variants;
    let slot = |line: &Line<'_>| -> std::result::Result<usize, TextError> {
        let v = variants
            .iter()
            .position(|v| v == line.fields[0])
            .ok_or_else(|| {
                line.error(format!("unknown variant {}", text::quote(line.fields[0])))
            })?;
        let seed = line.id(1, "seed")? as u64;
        if !(shard.first_seed..=shard.last_seed).contains(&seed) {
            return Err(line.error(format!("seed {seed} is not one of this shard's")));
        }
        Ok(v * shard.runs() + (seed - shard.first_seed) as usize)
    };

    let path = base.join(RUNS_CSV);
    let body = text::read(&path)?;
    let mut lines = text::lines(&path, &body, Separator::Comma);
    let header = lines
        .next()
        .ok_or_else(|| TextError::invalid(&path, "empty file"))?;
    if header.fields.len() < 2 || header.fields[..2] != ["variant", "seed"] {
        return Err(header.error("expected the header `variant,seed,…`").into());
    }
    let metrics: Vec<String> = header.fields[2..].iter().map(|s| s.to_string()).collect();
    let mut runs: Vec<Option<RunData>> = vec![None; variants.len() * shard.runs()];
    for line in lines {
        if line.fields.len() != metrics.len() + 2 {
            return Err(line
                .error(format!(
                    "expected {} columns, found {}",
                    metrics.len() + 2,
                    line.fields.len()
                ))
                .into());
        }
        let i = slot(&line)?;
        if runs[i].is_some() {
            return Err(line.error("this variant and seed appear twice").into());
        }
        runs[i] = Some(RunData {
            variant: i / shard.runs(),
            seed: line.id(1, "seed")? as u64,
            metrics: (0..metrics.len())
                .map(|k| float(&line, k + 2, &metrics[k]))
                .collect::<std::result::Result<_, _>>()?,
            position_error: Vec::new(),
            pose_nees: Vec::new(),
            landmark_nees: Vec::new(),
        });
    }

    let path = base.join(STEPS_CSV);
    let body = text::read(&path)?;
    let names = [
        "variant",
        "seed",
        "step",
        "position_error",
        "pose_nees",
        "landmark_nees",
    ];
    for (n, line) in text::lines(&path, &body, Separator::Comma).enumerate() {
        line.expect_fields("", &names)?;
        if n == 0 {
            if line.fields != names {
                return Err(line
                    .error(format!("expected the header `{}`", names.join(",")))
                    .into());
            }
            continue;
        }
        let i = slot(&line)?;
        let run = runs[i]
            .as_mut()
            .ok_or_else(|| line.error("a run that runs.csv does not hold"))?;
        if line.id(2, "step")? != run.position_error.len() {
            return Err(line.error("steps must count from 0 in order").into());
        }
        run.position_error.push(float(&line, 3, names[3])?);
        run.pose_nees.push(optional(&line, 4, names[4])?);
        run.landmark_nees.push(optional(&line, 5, names[5])?);
    }
    let runs: Vec<RunData> = runs.into_iter().flatten().collect();
    if runs.len() != variants.len() * shard.runs() {
        return Err(TextError::invalid(
            &base.join(RUNS_CSV),
            format!(
                "holds {} of the {} runs of the shard",
                runs.len(),
                variants.len() * shard.runs()
            ),
        )
        .into());
    }
    Ok(ShardData { metrics, runs })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_staged_directory_appears_whole_or_not_at_all() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("3");
        let receipt = Receipt {
            id: 3,
            point: 1,
            label: "backend.window=5".into(),
            first_seed: 0,
            last_seed: 1,
            variants: vec!["window_prior".into()],
            fingerprint: "00".into(),
        };
        let entries = || std::fs::read_dir(dir.path()).unwrap().count();
        {
            // Abandoned half-way (an error, or the process dying): nothing is left.
            let s = Staged::new(dir.path(), "3").unwrap();
            std::fs::write(s.path.join(RUNS_CSV), "variant,seed\n").unwrap();
            assert!(!target.exists());
        }
        assert_eq!(entries(), 0);
        // A stale directory (no receipt) is replaced.
        std::fs::create_dir(&target).unwrap();
        std::fs::write(target.join("old"), "x").unwrap();
        let s = Staged::new(dir.path(), "3").unwrap();
        std::fs::write(s.path.join(RECEIPT), toml::to_string(&receipt).unwrap()).unwrap();
        assert!(!holds(&target, &receipt));
        assert!(s.commit(&target, &receipt).unwrap());
        assert!(holds(&target, &receipt));
        assert!(!target.join("old").exists());
        assert_eq!(entries(), 1);
        // A second copy of a complete shard is discarded, the first kept.
        let s = Staged::new(dir.path(), "3").unwrap();
        std::fs::write(s.path.join(RECEIPT), toml::to_string(&receipt).unwrap()).unwrap();
        std::fs::write(s.path.join("second"), "y").unwrap();
        assert!(!s.commit(&target, &receipt).unwrap());
        assert!(!target.join("second").exists());
        assert_eq!(entries(), 1);
    }
}
