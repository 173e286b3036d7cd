//! Merging a sweep: every complete shard read back and aggregated per grid point and
//! variant into `sweep.csv`.
//!
//! Nothing computed by a shard is combined: the per-run values are read back exactly and
//! aggregated from scratch in one fixed order (grid point, variant, seed) by the same code
//! as `swslam montecarlo` ([`mc::aggregate`]). The result therefore does not depend on the
//! backend, on the order shards finished in, or on how the seeds were cut into shards, and
//! a point equals `swslam montecarlo` on its configuration and seeds.

use super::plan::Plan;
use super::shard::{is_complete, read_shard, RunData};
use crate::config::display_value;
use crate::error::{Error, Result};
use crate::montecarlo::{self as mc, Aggregate, RunValues};

/// One row of `sweep.csv`: a grid point, a variant and its aggregate.
#[derive(Debug, Clone)]
pub struct Row {
    pub point: usize,
    pub variant: String,
    pub stats: Aggregate,
}

/// The merged sweep.
#[derive(Debug, Clone)]
pub struct Merged {
    /// Per grid point (in the plan's order) and variant (in the point's order); a point
    /// without a complete shard has no rows.
    pub rows: Vec<Row>,
    /// Shards that are not complete (merged only with `partial`).
    pub missing: Vec<usize>,
}

/// Ids as Slurm writes an array: `0-3,7,9-10`.
pub fn id_ranges(ids: &[usize]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < ids.len() {
        let mut j = i;
        while j + 1 < ids.len() && ids[j + 1] == ids[j] + 1 {
            j += 1;
        }
        out.push(if i == j {
            ids[i].to_string()
        } else {
            format!("{}-{}", ids[i], ids[j])
        });
        i = j + 1;
    }
    out.join(",")
}

/// Merges the complete shards of the sweep in `dir`. Incomplete shards are an error naming
/// them, unless `partial`, when the points are aggregated over the runs that are there.
pub fn merge(dir: &std::path::Path, plan: &Plan, partial: bool) -> Result<Merged> {
    let missing: Vec<usize> = plan
        .shards
        .iter()
        .filter(|s| !is_complete(dir, plan, s))
        .map(|s| s.id)
        .collect();
    if missing.len() == plan.shards.len() {
        return Err(Error::Usage(format!(
            "no shard of the sweep in {} is complete yet",
            dir.display()
        )));
    }
    if !missing.is_empty() && !partial {
        return Err(Error::Usage(format!(
            "{} of {} shards are not complete: {}. Run them (`swslam shard {} ID`, or the \
             backend again: it skips complete shards), or merge what is there with --partial",
            missing.len(),
            plan.shards.len(),
            id_ranges(&missing),
            dir.display()
        )));
    }
    let mut names: Option<(Vec<String>, usize)> = None;
    let mut rows = Vec::new();
    for point in &plan.points {
        let mut runs: Vec<RunData> = Vec::new();
        for shard in plan.shards.iter().filter(|s| s.point == point.index) {
            if missing.binary_search(&shard.id).is_ok() {
                continue;
            }
            let data = read_shard(dir, plan, shard).map_err(|e| {
                Error::Usage(format!(
                    "shard {} is damaged: {e}; delete {} and run the shard again",
                    shard.id,
                    super::shard::shard_dir(dir, shard.id).display()
                ))
            })?;
            match &names {
                None => names = Some((data.metrics.clone(), shard.id)),
                Some((n, first)) if *n != data.metrics => {
                    return Err(Error::Usage(format!(
                        "shards {first} and {} hold different metrics (written by different \
                         versions of swslam?): {} against {}",
                        shard.id,
                        n.join(","),
                        data.metrics.join(",")
                    )))
                }
                Some(_) => {}
            }
            runs.extend(data.runs);
        }
        let Some((names, _)) = &names else { continue };
        // The fixed order: variant, then seed.
        runs.sort_by_key(|r| (r.variant, r.seed));
        for (v, variant) in point.variants.iter().enumerate() {
            let values: Vec<RunValues> = runs
                .iter()
                .filter(|r| r.variant == v)
                .map(|r| RunValues {
                    metrics: &r.metrics,
                    position_error: &r.position_error,
                    pose_nees: &r.pose_nees,
                    landmark_nees: &r.landmark_nees,
                })
                .collect();
            if values.is_empty() {
                continue;
            }
            rows.push(Row {
                point: point.index,
                variant: variant.clone(),
                stats: mc::aggregate(names, &values),
            });
        }
    }
    Ok(Merged { rows, missing })
}

/// A CSV field, quoted when it holds a comma, a quote or a line break.
fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// A number in shortest round-trip form, or an empty field when it is undefined (NaN).
fn number(x: f64) -> String {
    if x.is_nan() {
        String::new()
    } else {
        format!("{x:?}")
    }
}

/// `sweep.csv`: a row per grid point and variant. Columns: `point`, one per swept key (its
/// value), `variant`, `runs`, `<metric>_mean` and `<metric>_std` for every metric, then for
/// `pose` and `landmark`: `_anees`, `_anees_lower`, `_anees_upper` (the 95 % bounds for
/// that many runs), `_anees_inside` and `_anees_steps_inside` (the share of steps whose
/// ANEES is inside). Numbers are in shortest round-trip form; an undefined one (no finite
/// value, a NEES without covariances) is an empty field, read as missing by CSV readers.
pub fn sweep_csv(plan: &Plan, merged: &Merged) -> String {
    let metric_names: Vec<&str> = merged
        .rows
        .first()
        .map(|r| r.stats.metrics.iter().map(|m| m.0.as_str()).collect())
        .unwrap_or_default();
    let mut header: Vec<String> = vec!["point".into()];
    header.extend(plan.axes.iter().map(|a| csv_field(&a.key)));
    header.extend(["variant".into(), "runs".into()]);
    for m in &metric_names {
        header.extend([format!("{m}_mean"), format!("{m}_std")]);
    }
    for kind in ["pose", "landmark"] {
        for suffix in ["", "_lower", "_upper", "_inside", "_steps_inside"] {
            header.push(format!("{kind}_anees{suffix}"));
        }
    }
    let mut out = header.join(",") + "\n";
    for row in &merged.rows {
        let mut cells: Vec<String> = vec![row.point.to_string()];
        cells.extend(
            plan.points[row.point]
                .values
                .iter()
                .map(|v| csv_field(&display_value(v))),
        );
        cells.extend([csv_field(&row.variant), row.stats.runs.to_string()]);
        for (_, s) in &row.stats.metrics {
            cells.extend([number(s.mean), number(s.std)]);
        }
        for c in [&row.stats.pose, &row.stats.landmarks] {
            cells.extend([
                number(c.anees),
                number(c.lower),
                number(c.upper),
                if c.anees.is_nan() {
                    String::new()
                } else {
                    c.inside.to_string()
                },
                number(c.steps_inside),
            ]);
        }
        out += &(cells.join(",") + "\n");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::plan::{Axis, Fixed, PlanRequest};
    use super::super::shard::run_shard;
    use super::*;
    use crate::config::Experiment;
    use toml::Value;

    #[test]
    fn id_ranges_read_like_a_slurm_array() {
        assert_eq!(id_ranges(&[]), "");
        assert_eq!(id_ranges(&[4]), "4");
        assert_eq!(id_ranges(&[0, 1, 2, 3, 7, 9, 10]), "0-3,7,9-10");
    }

    #[test]
    fn fields_with_commas_are_quoted() {
        assert_eq!(csv_field("0.05"), "0.05");
        assert_eq!(csv_field("[0.1, 0.2]"), "\"[0.1, 0.2]\"");
        assert_eq!(csv_field("a\"b"), "\"a\"\"b\"");
    }

    /// A point merged from shards is identical to `montecarlo` on the same configuration and
    /// seeds with the same build, whatever the shard size.
    #[test]
    fn a_merged_point_is_identical_to_montecarlo() {
        let dir = tempfile::tempdir().unwrap();
        let exp = dir.path().join("seed.toml");
        // One RPE pair per run (steps 0 and 19): `metrics::relative_pose_rmse` sums its
        // pairs in hash-map order, which changes the last bit from one run to the next.
        let text = format!("{}\n[metrics]\nrpe_delta = 19\n", crate::config::SEED_TOML);
        std::fs::write(&exp, &text).unwrap();
        let plan_for = |per_shard: usize| {
            Plan::build(PlanRequest {
                experiment: &exp,
                base_seed: Some(4),
                runs: 5,
                runs_per_shard: per_shard,
                fixed: vec![Fixed {
                    key: "motion.steps".into(),
                    value: Value::Integer(20),
                }],
                axes: vec![Axis::parse("sensor.noise_sigma=0.04,0.05").unwrap()],
            })
            .unwrap()
        };
        let mut e = Experiment::from_str(&exp, &text).unwrap();
        e.config.motion.steps = 20;
        let variants = e.variants().unwrap();
        let reference: Vec<mc::VariantSummary> = mc::run(&e, &variants, 4, 5, 2, &|| {})
            .unwrap()
            .iter()
            .map(|r| mc::summarize(r))
            .collect();
        let mut csvs = Vec::new();
        for per_shard in [2, 5] {
            let out = dir.path().join(format!("sweep{per_shard}"));
            let plan = plan_for(per_shard);
            // Shards in reverse order.
            for s in plan.shards.iter().rev() {
                run_shard(&out, &plan, s.id, 1).unwrap();
            }
            let merged = merge(&out, &plan, false).unwrap();
            assert!(merged.missing.is_empty());
            // Point 1 is noise 0.05: the file's own value.
            let rows: Vec<&Row> = merged.rows.iter().filter(|r| r.point == 1).collect();
            assert_eq!(rows.len(), reference.len());
            for (row, s) in rows.iter().zip(&reference) {
                assert_eq!(row.variant, s.variant);
                let get = |n: &str| {
                    let m = &row.stats.metrics.iter().find(|m| m.0 == n).unwrap().1;
                    (m.mean.to_bits(), m.std.to_bits())
                };
                let bits = |x: &mc::Spread| (x.mean.to_bits(), x.std.to_bits());
                assert_eq!(get("online_position_rmse"), bits(&s.online_position_rmse));
                assert_eq!(get("final_position_rmse"), bits(&s.final_position_rmse));
                assert_eq!(get("rpe_position_rmse"), bits(&s.rpe_position_rmse));
                assert_eq!(get("online_heading_rmse"), bits(&s.online_heading_rmse));
                for (x, y) in [(row.stats.pose, s.pose), (row.stats.landmarks, s.landmarks)] {
                    assert_eq!(x.anees.to_bits(), y.anees.to_bits(), "{}", s.variant);
                    assert_eq!((x.lower, x.upper, x.inside), (y.lower, y.upper, y.inside));
                    assert_eq!(x.steps_inside.to_bits(), y.steps_inside.to_bits());
                }
            }
            csvs.push(sweep_csv(&plan, &merged));
        }
        assert_eq!(csvs[0], csvs[1]);
    }
}
