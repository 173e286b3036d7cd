//! The solver's inner kernels on the reference window (seed.toml, `window_prior`, W = 20,
//! after 60 steps: 20 poses, about 70 landmarks, 560 observations), one Criterion benchmark
//! each: `cargo bench --bench kernels`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use std::path::Path;
use swslam::{Kernels, Step};

fn window() -> Kernels {
    let mut e = swslam::Experiment::load(Path::new("experiments/seed.toml")).unwrap();
    let (source, _) = swslam::load_source(&mut e, true).unwrap();
    let v = e.variant("window_prior").unwrap();
    let mut estimator = swslam::Estimator::new(&e.config, &v);
    let steps: &[Step] = &source.steps[..60];
    for s in steps {
        estimator.step(s);
    }
    estimator.kernels().expect("a back-end variant")
}

fn kernels(c: &mut Criterion) {
    let k = window();
    let (poses, landmarks, factors) = k.size();
    eprintln!("window: {poses} poses, {landmarks} landmarks, {factors} factors");
    let ne = k.normal_equations();
    let reduced = Kernels::schur(&ne, 1e-6).expect("a reduced system");
    c.bench_function("compile", |b| b.iter(|| black_box(k.compile())));
    let mut lin = k.linearizer();
    c.bench_function("linearise", |b| b.iter(|| black_box(lin.run())));
    c.bench_function("chi2", |b| b.iter(|| black_box(lin.chi2())));
    c.bench_function("schur", |b| b.iter(|| black_box(Kernels::schur(&ne, 1e-6))));
    c.bench_function("factorise", |b| {
        b.iter(|| black_box(Kernels::factorize(&reduced)))
    });
    c.bench_function("solve", |b| b.iter(|| black_box(Kernels::solve(&ne, 1e-6))));
    let mut again = Kernels::repeated_solve(&ne);
    c.bench_function("solve_again", |b| b.iter(|| black_box(again.run(1e-6))));
    c.bench_function("marginalise", |b| b.iter(|| black_box(k.marginalize())));
    c.bench_function("covariance", |b| b.iter(|| black_box(k.covariance(&ne))));
}

criterion_group!(benches, kernels);
criterion_main!(benches);
