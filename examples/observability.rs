//! The observability diagnostic of one run: for each window variant of an experiment, the
//! information its linearised system holds along the unobservable global rotation and
//! translation (fractions of the largest eigenvalue), and the spurious rotation information
//! as the standard deviation of an equivalent direct measurement of the global rotation,
//! next to the latest pose's own heading standard deviation.
//!
//! `cargo run --release --example observability -- experiments/consistency.toml`

use std::path::Path;
use swslam::{load_source, run_variant, Experiment, Snapshot, StepMetrics};

fn main() -> Result<(), swslam::Error> {
    let Some(path) = std::env::args().nth(1) else {
        eprintln!("usage: observability EXPERIMENT.toml");
        std::process::exit(2);
    };
    let mut e = Experiment::load(Path::new(&path))?;
    e.config.metrics.observability = true;
    let (source, _) = load_source(&mut e, true)?;
    // Steps before the first priors have been made and remade are left out.
    let skip = 2 * e.config.backend.window;
    println!("variant: rotation / λ_max (mean, max), translation / λ_max (max), σ of the spurious rotation information (median) vs the latest pose's heading σ (median), over steps {skip}..");
    for v in e.variants()? {
        let mut rows = Vec::new();
        run_variant(&e, &v, &source, &mut |s: &Snapshot, _: &StepMetrics| {
            if let (Some(o), true) = (s.observability, s.step >= skip) {
                let heading = s.covariance.map_or(f64::NAN, |c| c[(2, 2)].sqrt());
                rows.push((o.rotation, o.translation(), o.rotation_information, heading));
            }
        });
        if rows.is_empty() {
            println!("{}: no marginalisation prior, nothing to measure", v.name);
            continue;
        }
        let n = rows.len() as f64;
        let max = |f: fn(&(f64, f64, f64, f64)) -> f64| rows.iter().map(f).fold(0.0, f64::max);
        let median = |f: fn(&(f64, f64, f64, f64)) -> f64| {
            let mut v: Vec<f64> = rows.iter().map(f).collect();
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        println!(
            "{}: rotation {:.2e} (max {:.2e}), translation {:.2e}, spurious σ {:.3e} rad vs heading σ {:.4} rad",
            v.name,
            rows.iter().map(|r| r.0).sum::<f64>() / n,
            max(|r| r.0),
            max(|r| r.1),
            median(|r| 1.0 / r.2.sqrt()),
            median(|r| r.3),
        );
    }
    Ok(())
}
