//! `swslam bench`: per-step wall time of a variant, across window sizes, and the cost of
//! writing a recording.

use super::{ExperimentArgs, SetArgs};
use crate::bench as b;
use crate::error::{Error, Result};
use crate::output::interrupt::{self, Temporary};
use crate::output::{check_free, create_dir, write_atomic};
use clap::Args;
use std::path::PathBuf;

#[derive(Debug, Args)]
pub struct BenchArgs {
    #[command(flatten)]
    experiment: ExperimentArgs,
    #[command(flatten)]
    set: SetArgs,
    /// Variant to time.
    #[arg(long, default_value = "window_prior")]
    variant: String,
    /// Window sizes to time, comma separated (default: the variant's window).
    #[arg(long, value_delimiter = ',')]
    windows: Vec<usize>,
    /// Also time whole runs with and without a `.rrd` written, alternating this many
    /// times, and report the ratio.
    #[arg(long)]
    recording: Option<usize>,
    /// Write every step's time (seconds) as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
    /// Overwrite an existing `--csv`.
    #[arg(long)]
    force: bool,
}

pub fn bench(args: BenchArgs) -> Result<()> {
    let mut e = args.experiment.load_with(&args.set)?;
    let v = e.variant(&args.variant)?;
    if args.windows.iter().any(|&w| w < 2) {
        return Err(Error::Usage(
            "--windows: a window holds at least 2 poses".into(),
        ));
    }
    if let Some(path) = &args.csv {
        check_free(std::slice::from_ref(path), args.force)?;
    }
    let t = std::time::Instant::now();
    let (sim, _) = crate::runner::load_source(&mut e, true)?;
    eprintln!(
        "{}: {} steps prepared in {:.2} s; timing {} ({} cores available)",
        args.experiment.experiment.display(),
        sim.steps.len(),
        t.elapsed().as_secs_f64(),
        v.name,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let sizes: Vec<usize> = if args.windows.is_empty() {
        vec![v.window]
    } else {
        args.windows.clone()
    };
    let mut rows = Vec::new();
    b::print_header();
    for &w in &sizes {
        let vw = b::with_window(&v, w);
        let times = b::time_steps(&e, &vw, &sim);
        let stats = b::TimeStats::of(&times.seconds);
        b::print_row(
            &format!("{} W={}", vw.name, vw.window),
            &stats,
            times.iterations_first_last(),
            times.rss_growth.last().copied(),
        );
        rows.push((vw, times));
    }
    if let Some(path) = &args.csv {
        let mut out = String::from("variant,window,step,seconds,iterations\n");
        for (vw, times) in &rows {
            for (k, (s, i)) in times.seconds.iter().zip(&times.iterations).enumerate() {
                out.push_str(&format!("{},{},{k},{s:.9},{i}\n", vw.name, vw.window));
            }
        }
        write_atomic(path, out.as_bytes())?;
        eprintln!("wrote {}", path.display());
    }
    if let Some(repeat) = args.recording {
        let dir = std::env::temp_dir().join(format!("swslam-bench-{}", std::process::id()));
        let _temporary = interrupt::register("", vec![Temporary::Tree(dir.clone())]);
        create_dir(&dir)?;
        let overhead = b::recording_overhead(&e, &v, &sim, repeat, &dir);
        let _ = std::fs::remove_dir_all(&dir);
        let (without, with, size) = overhead?;
        println!(
            "recording overhead ({} W={}, median of {} runs each): {:.3} s without, {:.3} s with a .rrd ({:.2} MiB, {:.1} KiB/step): ratio {:.3}",
            v.name,
            v.window,
            repeat.max(1),
            without,
            with,
            size as f64 / (1024.0 * 1024.0),
            size as f64 / 1024.0 / sim.steps.len().max(1) as f64,
            with / without
        );
    }
    Ok(())
}
