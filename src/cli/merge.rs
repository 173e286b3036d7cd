//! `swslam merge DIR`: the complete shards of a sweep aggregated into `sweep.csv` and
//! plotted against the swept keys in `sweep.rrd`.

use crate::error::{Error, Result};
use crate::output::{print_table, write_atomic};
use crate::record::{self, OpenOptions, Recording, SweepRow, SweptKey};
use crate::sweep::{self, Plan};
use clap::Args;
use std::num::NonZeroUsize;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct MergeArgs {
    /// The sweep directory (holding `sweep.toml` and `shards/`).
    dir: PathBuf,
    /// Merge the complete shards even when some are missing (a point then counts the runs
    /// that are there).
    #[arg(long)]
    partial: bool,
}

pub fn merge(args: MergeArgs) -> Result<()> {
    let plan = Plan::load(&args.dir)?;
    let merged = sweep::merge(&args.dir, &plan, args.partial)?;
    if !merged.missing.is_empty() {
        eprintln!(
            "warning: merging without {} of {} shards: {}",
            merged.missing.len(),
            plan.shards.len(),
            sweep::id_ranges(&merged.missing)
        );
    }
    let leftovers = std::fs::read_dir(args.dir.join("shards"))
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.starts_with('.') && name.contains(".partial-")
        })
        .count();
    if leftovers > 0 {
        eprintln!(
            "note: {leftovers} hidden shards/.ID.partial-… directories: shards being written now, \
             or left by killed jobs (never read; delete them when no job runs)"
        );
    }
    let csv = args.dir.join("sweep.csv");
    let text = sweep::sweep_csv(&plan, &merged);
    write_atomic(&csv, text.as_bytes())?;
    eprintln!("wrote {}", csv.display());

    // Variants in the order they first appear; each keeps its colour in every plot.
    let mut variants: Vec<String> = Vec::new();
    for r in &merged.rows {
        if !variants.contains(&r.variant) {
            variants.push(r.variant.clone());
        }
    }
    let keys: Vec<SweptKey> = plan
        .axes
        .iter()
        .map(|a| SweptKey {
            key: &a.key,
            values: &a.values,
        })
        .collect();
    let rows: Vec<SweepRow> = merged
        .rows
        .iter()
        .map(|r| SweepRow {
            values: &plan.points[r.point].values,
            variant: &r.variant,
            stats: &r.stats,
        })
        .collect();
    let metrics: Vec<String> = merged
        .rows
        .first()
        .map(|r| r.stats.metrics.iter().map(|m| m.0.clone()).collect())
        .unwrap_or_default();
    let rrd = args.dir.join("sweep.rrd");
    let rec = Recording::create(
        &rrd,
        OpenOptions {
            // Named by what it shows, so equal merges give equal recordings.
            recording_id: format!("swslam-{}-sweep-{}", plan.name, sweep::digest(&text)),
            connect: None,
            blueprint: record::sweep_blueprint(&keys, &metrics),
        },
    )?;
    let err = |m: rerun::RecordingStreamError| Error::Record {
        path: rrd.clone(),
        message: m.to_string(),
    };
    record::log_properties(
        &rec.stream,
        &plan.name,
        &plan.experiment.text,
        &variants,
        plan.base_seed,
        NonZeroUsize::MIN,
    )
    .map_err(err)?;
    record::log_sweep(&rec.stream, &keys, &rows).map_err(err)?;
    rec.finish()?;
    eprintln!("wrote {}", rrd.display());
    print_rows(&plan, &merged);
    Ok(())
}

/// The headline of every row: online position RMSE and the pose ANEES with its verdict.
fn print_rows(plan: &Plan, merged: &sweep::Merged) {
    let metric = |r: &sweep::Row, name: &str| {
        r.stats.metrics.iter().find(|m| m.0 == name).map_or_else(
            || "—".into(),
            |m| format!("{:.4} ± {:.4}", m.1.mean, m.1.std),
        )
    };
    let headers = [
        "point",
        "variant",
        "runs",
        "online pos RMSE [m]",
        "pose ANEES [95 % bounds]",
    ]
    .map(String::from);
    let rows: Vec<[String; 5]> = merged
        .rows
        .iter()
        .map(|r| {
            let c = &r.stats.pose;
            [
                plan.points[r.point].label.clone(),
                r.variant.clone(),
                r.stats.runs.to_string(),
                metric(r, "online_position_rmse"),
                format!(
                    "{:.2} [{:.2}, {:.2}] {}",
                    c.anees,
                    c.lower,
                    c.upper,
                    if c.inside { "inside" } else { "outside" }
                ),
            ]
        })
        .collect();
    print_table(&headers, &rows);
}
