//! Heap allocations per estimator step, counted by a global allocator: what a step costs
//! beyond arithmetic. `cargo bench --bench allocations`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn main() {
    // (experiment, variant, steps): the second half of each run is measured.
    for (file, variant, steps) in [
        ("experiments/seed.toml", "frontend_only", None),
        ("experiments/seed.toml", "window_prior", None),
        ("experiments/seed.toml", "window_prior_it1", None),
        ("experiments/seed.toml", "window_prior_rt", None),
        ("experiments/seed.toml", "window_map", None),
        // Once every landmark it sees has joined its map prior (about step 85).
        ("experiments/seed.toml", "window_map", Some(200)),
        ("experiments/victoria_park.toml", "window_prior", Some(2000)),
        (
            "experiments/victoria_park.toml",
            "window_prior_rt",
            Some(2000),
        ),
        ("experiments/victoria_park.toml", "window_map", Some(2000)),
    ] {
        let mut e = swslam::Experiment::load(Path::new(file)).unwrap();
        if let Some(n) = steps {
            match e.config.dataset.as_mut() {
                Some(d) => d.max_steps = Some(n),
                None => e.config.motion.steps = n,
            }
        }
        let (source, _) = swslam::load_source(&mut e, true).unwrap();
        let v = e.variant(variant).unwrap();
        let n = source.steps.len();
        let warm = n / 2;
        // Per step over the second half of the run, into one snapshot kept for the run: with
        // the latest pose's covariance only (what `swslam bench` times), and with the
        // window's (what a recorded run computes).
        let per_step = |detail: swslam::Detail| {
            let mut estimator = swslam::Estimator::new(&e.config, &v);
            let mut snapshot = swslam::Snapshot::default();
            for s in &source.steps[..warm] {
                estimator.step(s, detail, &mut snapshot);
            }
            let before = ALLOCATIONS.load(Ordering::Relaxed);
            for s in &source.steps[warm..] {
                estimator.step(s, detail, &mut snapshot);
                std::hint::black_box(&snapshot);
            }
            (ALLOCATIONS.load(Ordering::Relaxed) - before) as f64 / (n - warm) as f64
        };
        let (latest, window) = (
            per_step(swslam::Detail::Latest),
            per_step(swslam::Detail::Window),
        );
        println!(
            "{file} {variant}: {latest:.1} allocations per step with the latest pose's covariance, {window:.1} with the window's, over steps {warm}..{n}"
        );
    }
}
