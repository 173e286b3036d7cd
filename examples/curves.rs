use std::path::Path;
use swslam::config::Experiment;
use swslam::runner::run_variant;
use swslam::sim::Simulation;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let e = Experiment::load(Path::new(&args[1])).unwrap();
    let sim = Simulation::new(&e.config);
    let mut cols = Vec::new();
    for v in e.variants().unwrap() {
        let mut errs = Vec::new();
        let mut iters = Vec::new();
        let s = run_variant(&e, &v, &sim, &mut |s: &swslam::estimator::Snapshot, m: &swslam::metrics::StepMetrics| { errs.push(m.position_error.unwrap()); iters.push(s.backend.as_ref().map_or(0, |r| r.iterations)); });
        println!("{} {:.4} iters mean {:.2}", v.name, s.online_position_rmse, iters.iter().sum::<usize>() as f64 / iters.len() as f64);
        cols.push(errs);
    }
    for k in (0..cols[0].len()).step_by(4) {
        println!("{k:3} {}", cols.iter().map(|c| format!("{:.3}", c[k])).collect::<Vec<_>>().join(" "));
    }
}
