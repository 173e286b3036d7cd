//! The plan of a sweep, `DIR/sweep.toml`: the grid of settings, the experiment every point
//! starts from, and the shard table.
//!
//! Points are the Cartesian product of the axes in the order given, the first axis varying
//! slowest. Each point's seeds `base_seed .. base_seed + runs` are cut into consecutive
//! ranges of `runs_per_shard`; shard ids count those ranges point by point from 0, so the
//! same command gives the same table on every machine and every rerun.

use crate::config::{describe_sets, display_value, parse_value, split_values, Experiment, Set};
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use toml::Value;

/// Version of the `sweep.toml` format.
const FORMAT: u32 = 1;

/// Most grid points one sweep may hold (a guard against a mistyped list).
const MAX_POINTS: usize = 100_000;

/// Most shards one sweep may hold.
const MAX_SHARDS: usize = 1_000_000;

/// The plan file's name in a sweep directory.
pub const PLAN_FILE: &str = "sweep.toml";

/// One swept key and the values it takes, as given by `--set KEY=V1,V2,…`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    pub key: String,
    pub values: Vec<Value>,
}

impl Axis {
    /// Parses `KEY=V1,V2,…` (values split at commas outside brackets and quotes).
    pub fn parse(arg: &str) -> Result<Self> {
        let usage = |why: &str| Error::Usage(format!("--set {arg}: {why}"));
        let (key, values) = arg
            .split_once('=')
            .ok_or_else(|| usage("expected KEY=V1,V2,…"))?;
        let key = key.trim();
        if key.is_empty() {
            return Err(usage("the key is empty"));
        }
        let values: Vec<Value> = split_values(values)
            .into_iter()
            .map(|v| {
                if v.trim().is_empty() {
                    Err(usage("a value is empty"))
                } else {
                    Ok(parse_value(v))
                }
            })
            .collect::<Result<_>>()?;
        for (i, v) in values.iter().enumerate() {
            if values[..i].contains(v) {
                return Err(usage(&format!("{} is listed twice", display_value(v))));
            }
        }
        Ok(Self {
            key: key.to_string(),
            values,
        })
    }
}

/// A fixed override applied to every point (`--steps N` is `motion.steps = N`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fixed {
    pub key: String,
    pub value: Value,
}

/// One grid point: a value of every axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Point {
    pub index: usize,
    /// `key=value, …`, for people.
    pub label: String,
    /// One value per axis, in the axes' order.
    pub values: Vec<Value>,
    /// The variants the point runs.
    pub variants: Vec<String>,
    /// FNV-1a hash of the point's resolved configuration: a shard holds it, so results of
    /// another configuration are never taken for this point's.
    pub fingerprint: String,
}

/// One shard: a range of seeds of one point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    pub id: usize,
    pub point: usize,
    pub first_seed: u64,
    /// Inclusive.
    pub last_seed: u64,
}

impl Shard {
    /// Number of seeds.
    pub fn runs(&self) -> usize {
        (self.last_seed - self.first_seed) as usize + 1
    }
}

/// What `swslam sweep` was asked, resolved: `DIR/sweep.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    pub format: u32,
    /// The experiment's name (its file stem).
    pub name: String,
    pub base_seed: u64,
    /// Runs (seeds) per point.
    pub runs: usize,
    pub runs_per_shard: usize,
    pub fixed: Vec<Fixed>,
    pub axes: Vec<Axis>,
    pub points: Vec<Point>,
    pub shards: Vec<Shard>,
    /// Last, as it is long.
    pub experiment: Source,
}

/// The experiment every point starts from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Source {
    /// The file, absolute (a CSV world is read relative to it).
    pub path: PathBuf,
    /// Its text when the sweep was planned: shards run this, so editing the file later
    /// does not change a sweep under way.
    pub text: String,
}

/// What a plan is built from.
pub struct PlanRequest<'a> {
    pub experiment: &'a Path,
    /// The first seed (default: the experiment's).
    pub base_seed: Option<u64>,
    pub runs: usize,
    pub runs_per_shard: usize,
    pub fixed: Vec<Fixed>,
    pub axes: Vec<Axis>,
}

/// 64-bit FNV-1a of `text` in hex: a small hash that is the same on every machine and
/// release (the standard library's hasher promises neither).
pub fn digest(text: &str) -> String {
    let h = text.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    });
    format!("{h:016x}")
}

/// The fingerprint of an experiment's resolved configuration.
pub fn fingerprint(e: &Experiment) -> String {
    digest(&e.resolved_toml())
}

/// Refuses a grid that cannot be planned (no axis, the seed or a key set twice, no runs,
/// too many points or shards); its number of points and of shards per point.
fn check_grid(req: &PlanRequest<'_>) -> Result<(usize, usize)> {
    let usage = |m: String| Error::Usage(m);
    if req.axes.is_empty() {
        return Err(usage("a sweep needs at least one --set KEY=V1,V2,…".into()));
    }
    for (i, a) in req.axes.iter().enumerate() {
        if a.key == "seed" {
            return Err(usage(
                "--set seed: the seeds are the Monte Carlo runs of every point (--seed BASE --runs N)"
                    .into(),
            ));
        }
        if req.axes[..i].iter().any(|b| b.key == a.key) || req.fixed.iter().any(|f| f.key == a.key)
        {
            return Err(usage(format!("--set {}: the key is set twice", a.key)));
        }
    }
    if req.runs == 0 || req.runs_per_shard == 0 {
        return Err(usage("--runs and --shard-runs must be at least 1".into()));
    }
    let points = req
        .axes
        .iter()
        .try_fold(1usize, |n, a| n.checked_mul(a.values.len()))
        .filter(|&n| n <= MAX_POINTS)
        .ok_or_else(|| usage(format!("the grid has more than {MAX_POINTS} points")))?;
    let per_point = req.runs.div_ceil(req.runs_per_shard);
    if points.saturating_mul(per_point) > MAX_SHARDS {
        return Err(usage(format!(
            "{points} points × {per_point} shards is more than {MAX_SHARDS} shards; raise --shard-runs"
        )));
    }
    Ok((points, per_point))
}

/// The experiment file at `path`: its canonical path and its text, kept in the plan.
fn read_experiment(path: &Path) -> Result<Source> {
    let read_error = |source| Error::Read {
        path: path.to_path_buf(),
        source,
    };
    let canonical = std::fs::canonicalize(path).map_err(read_error)?;
    let text = std::fs::read_to_string(&canonical).map_err(read_error)?;
    Ok(Source {
        path: canonical,
        text,
    })
}

impl Plan {
    /// Expands the grid, validates every point's experiment and cuts the seeds into shards.
    pub fn build(req: PlanRequest<'_>) -> Result<Self> {
        let (points, per_point) = check_grid(&req)?;
        let experiment = read_experiment(req.experiment)?;
        // The file alone first: its own mistakes are reported with their line and column.
        let base =
            Experiment::with_overrides(req.experiment, &experiment.text, &fixed_sets(&req.fixed))?;
        if base.config.dataset.is_some() {
            return Err(Error::Usage(
                "a sweep draws new noise per seed; a dataset experiment has one draw (use run or ablate)"
                    .into(),
            ));
        }
        let base_seed = req.base_seed.unwrap_or(base.config.seed);
        let last = base_seed.checked_add(req.runs as u64 - 1);
        if last.is_none_or(|l| l > i64::MAX as u64) {
            return Err(Error::Usage(format!(
                "--seed {base_seed} --runs {}: seeds must stay below 2^63",
                req.runs
            )));
        }
        let mut plan = Plan {
            format: FORMAT,
            name: base.name.clone(),
            base_seed,
            runs: req.runs,
            runs_per_shard: req.runs_per_shard,
            experiment,
            fixed: req.fixed,
            axes: req.axes,
            points: Vec::with_capacity(points),
            shards: Vec::new(),
        };
        for index in 0..points {
            let point = plan.point(index, req.experiment)?;
            plan.points.push(point);
        }
        plan.cut_shards(per_point);
        Ok(plan)
    }

    /// Grid point `index` (mixed radix over the axes, the last fastest), with its label,
    /// its variants and the fingerprint of its experiment; `experiment` is the path as the
    /// user gave it, for messages.
    fn point(&self, index: usize, experiment: &Path) -> Result<Point> {
        let mut rest = index;
        let mut values = vec![Value::Boolean(false); self.axes.len()];
        for (slot, axis) in values.iter_mut().zip(&self.axes).rev() {
            *slot = axis.values[rest % axis.values.len()].clone();
            rest /= axis.values.len();
        }
        let mut point = Point {
            index,
            label: String::new(),
            values,
            variants: Vec::new(),
            fingerprint: String::new(),
        };
        point.label = describe_sets(&self.point_sets(&point)[self.fixed.len()..]);
        let e = self.experiment_of(&point, experiment)?;
        if e.config.dataset.is_some() {
            return Err(Error::Usage(format!(
                "point {}: a sweep cannot run a dataset experiment",
                point.label
            )));
        }
        point.variants = e.config.variants.run.clone();
        point.fingerprint = fingerprint(&e);
        Ok(point)
    }

    /// Cuts each point's seeds into `per_point` shards of up to `runs_per_shard` seeds,
    /// numbered point by point.
    fn cut_shards(&mut self, per_point: usize) {
        for point in 0..self.points.len() {
            for c in 0..per_point {
                let first = c * self.runs_per_shard;
                let last = (first + self.runs_per_shard).min(self.runs) - 1;
                self.shards.push(Shard {
                    id: self.shards.len(),
                    point,
                    first_seed: self.base_seed + first as u64,
                    last_seed: self.base_seed + last as u64,
                });
            }
        }
    }

    /// Every override of a point: the fixed ones, then one per axis.
    pub fn point_sets(&self, point: &Point) -> Vec<Set> {
        fixed_sets(&self.fixed)
            .into_iter()
            .chain(
                self.axes
                    .iter()
                    .zip(&point.values)
                    .map(|(a, v)| (a.key.clone(), v.clone())),
            )
            .collect()
    }

    /// The experiment a point runs, validated; `shown` names the file in messages.
    fn experiment_of(&self, point: &Point, shown: &Path) -> Result<Experiment> {
        Experiment::with_overrides(shown, &self.experiment.text, &self.point_sets(point))
    }

    /// The experiment of point `index`, rebuilt from the plan and checked against the
    /// fingerprint taken when the sweep was planned.
    pub fn experiment(&self, index: usize) -> Result<Experiment> {
        let point = self
            .points
            .get(index)
            .ok_or_else(|| Error::Usage(format!("the sweep has no point {index}")))?;
        let e = self.experiment_of(point, &self.experiment.path)?;
        if fingerprint(&e) != point.fingerprint {
            return Err(Error::Usage(format!(
                "point {} ({}) no longer resolves to the configuration it was planned with; \
                 this swslam differs from the one that planned the sweep (plan it again)",
                point.index, point.label
            )));
        }
        Ok(e)
    }

    /// The plan as `sweep.toml`.
    pub fn to_toml(&self) -> Result<String> {
        let body = toml::to_string(self)
            .map_err(|e| Error::Usage(format!("the sweep cannot be written as TOML: {e}")))?;
        Ok(format!(
            "# A sweep planned by `swslam sweep`: the grid, the experiment every point starts from,\n\
             # and the shard table. `swslam shard DIR ID` runs shard ID; `swslam merge DIR` merges.\n\
             {body}"
        ))
    }

    /// Reads `DIR/sweep.toml`.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(PLAN_FILE);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::Usage(format!(
                    "{} holds no {PLAN_FILE}; plan a sweep there first with `swslam sweep … --out {}`",
                    dir.display(),
                    dir.display()
                )))
            }
            Err(source) => return Err(Error::Read { path, source }),
        };
        let plan: Plan = toml::from_str(&text).map_err(|e| Error::Parse {
            path: path.clone(),
            line: e.span().map_or(1, |s| {
                text[..s.start.min(text.len())].matches('\n').count() + 1
            }),
            column: 1,
            message: e.message().trim().to_string(),
        })?;
        if plan.format != FORMAT {
            return Err(Error::Usage(format!(
                "{}: format {} is not the format {FORMAT} this swslam reads",
                path.display(),
                plan.format
            )));
        }
        plan.check(&path)?;
        Ok(plan)
    }

    /// The invariants every reader relies on: ids in order, points and seeds in range.
    fn check(&self, path: &Path) -> Result<()> {
        let bad = |m: String| Error::Usage(format!("{}: {m}", path.display()));
        if self.axes.is_empty() || self.axes.iter().any(|a| a.values.is_empty()) {
            return Err(bad(
                "every sweep has at least one key with at least one value".into(),
            ));
        }
        for (i, p) in self.points.iter().enumerate() {
            let in_axes = p
                .values
                .iter()
                .zip(&self.axes)
                .all(|(v, a)| a.values.contains(v));
            if p.index != i || p.values.len() != self.axes.len() || !in_axes {
                return Err(bad(format!("point {i} is malformed")));
            }
        }
        for (i, s) in self.shards.iter().enumerate() {
            if s.id != i || s.point >= self.points.len() || s.last_seed < s.first_seed {
                return Err(bad(format!("shard {i} is malformed")));
            }
        }
        Ok(())
    }
}

fn fixed_sets(fixed: &[Fixed]) -> Vec<Set> {
    fixed
        .iter()
        .map(|f| (f.key.clone(), f.value.clone()))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(dir: &Path, runs: usize, per_shard: usize, axes: &[&str]) -> Plan {
        let exp = dir.join("seed.toml");
        std::fs::write(&exp, crate::config::SEED_TOML).unwrap();
        Plan::build(PlanRequest {
            experiment: &exp,
            base_seed: Some(5),
            runs,
            runs_per_shard: per_shard,
            fixed: vec![Fixed {
                key: "motion.steps".into(),
                value: Value::Integer(20),
            }],
            axes: axes.iter().map(|a| Axis::parse(a).unwrap()).collect(),
        })
        .unwrap()
    }

    #[test]
    fn shards_cover_every_seed_of_every_point_once_in_a_fixed_order() {
        let dir = tempfile::tempdir().unwrap();
        let plan = request(
            dir.path(),
            7,
            3,
            &["backend.window=5,10", "sensor.noise_sigma=0.03,0.05,0.1"],
        );
        assert_eq!(plan.points.len(), 6);
        // First axis slowest.
        let labels: Vec<&str> = plan.points.iter().map(|p| p.label.as_str()).collect();
        assert_eq!(labels[0], "backend.window=5, sensor.noise_sigma=0.03");
        assert_eq!(labels[1], "backend.window=5, sensor.noise_sigma=0.05");
        assert_eq!(labels[3], "backend.window=10, sensor.noise_sigma=0.03");
        // 7 seeds in shards of 3: [5, 7], [8, 10], [11, 11] for every point.
        assert_eq!(plan.shards.len(), 18);
        for p in 0..6 {
            let mine: Vec<(u64, u64)> = plan
                .shards
                .iter()
                .filter(|s| s.point == p)
                .map(|s| (s.first_seed, s.last_seed))
                .collect();
            assert_eq!(mine, [(5, 7), (8, 10), (11, 11)]);
        }
        assert!(plan.shards.iter().enumerate().all(|(i, s)| s.id == i));
        // Points differ, so do their fingerprints.
        let mut prints: Vec<&str> = plan.points.iter().map(|p| p.fingerprint.as_str()).collect();
        prints.dedup();
        assert_eq!(prints.len(), 6);
        // The point's experiment holds its values.
        let e = plan.experiment(4).unwrap();
        assert_eq!(e.config.backend.window, 10);
        assert_eq!(e.config.sensor.noise_sigma, 0.05);
        assert_eq!(e.config.motion.steps, 20);
    }

    #[test]
    fn the_plan_is_stable_and_reads_back() {
        let dir = tempfile::tempdir().unwrap();
        let axes = ["backend.window=5,10", "world.kind=grid"];
        let a = request(dir.path(), 4, 2, &axes);
        let b = request(dir.path(), 4, 2, &axes);
        assert_eq!(a.to_toml().unwrap(), b.to_toml().unwrap());
        std::fs::write(dir.path().join(PLAN_FILE), a.to_toml().unwrap()).unwrap();
        assert_eq!(Plan::load(dir.path()).unwrap(), a);
    }

    #[test]
    fn a_plan_whose_point_resolves_differently_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let mut plan = request(dir.path(), 2, 2, &["backend.window=5,10"]);
        plan.experiment.text =
            plan.experiment
                .text
                .replacen("noise_sigma = 0.05", "noise_sigma = 0.06", 1);
        let msg = plan.experiment(1).unwrap_err().to_string();
        assert!(msg.contains("no longer resolves"), "{msg}");
    }

    #[test]
    fn sweeping_the_seed_or_a_key_twice_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let exp = dir.path().join("seed.toml");
        std::fs::write(&exp, crate::config::SEED_TOML).unwrap();
        for axes in [
            vec!["seed=1,2"],
            vec!["backend.window=5", "backend.window=10"],
        ] {
            let r = Plan::build(PlanRequest {
                experiment: &exp,
                base_seed: Some(0),
                runs: 2,
                runs_per_shard: 1,
                fixed: Vec::new(),
                axes: axes.iter().map(|a| Axis::parse(a).unwrap()).collect(),
            });
            assert!(r.is_err_and(|e| e.is_input()), "{axes:?}");
        }
        assert!(Axis::parse("backend.window=5,5").is_err());
        assert!(Axis::parse("backend.window").is_err());
        assert!(Axis::parse("backend.window=5,").is_err());
    }
}
