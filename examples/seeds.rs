use std::path::Path;
use swslam::config::Experiment;
use swslam::runner::run_variant;
use swslam::sim::Simulation;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mut e = Experiment::load(Path::new(&args[1])).unwrap();
    let n: u64 = args[2].parse().unwrap();
    let vs = e.variants().unwrap();
    let mut sums = vec![0.0; vs.len()];
    let mut wins = 0;
    for seed in 0..n {
        e.config.seed = seed;
        let sim = Simulation::new(&e.config);
        let r: Vec<f64> = vs.iter().map(|v| run_variant(&e, v, &sim, &mut |_: &swslam::estimator::Snapshot, _: &swslam::metrics::StepMetrics| {}).online_position_rmse).collect();
        println!("seed {seed}: {}", r.iter().map(|x| format!("{x:.4}")).collect::<Vec<_>>().join(" "));
        if r.windows(2).all(|w| w[0] < w[1]) { wins += 1; }
        for i in 0..r.len() { sums[i] += r[i]; }
    }
    println!("mean: {}  ordered seeds {wins}/{n}", sums.iter().map(|x| format!("{:.4}", x / n as f64)).collect::<Vec<_>>().join(" "));
}
