//! Heap allocations of the solver's iterations, counted per thread by a global allocator:
//! an LM iteration of the window (linearisation, Schur complement, factorisation,
//! back-substitution, retraction, χ²) refills the storage of the one before it, so a solve
//! allocates the same whether it runs one iteration or several. `cargo bench --bench
//! allocations` counts whole steps.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::Path;

struct Counting;

thread_local! {
    /// Allocations (and reallocations) made by this thread.
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    // A constant-initialised `Cell` has no destructor: it is there until the thread ends.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_of<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let before = ALLOCATIONS.with(Cell::get);
    let out = f();
    (out, ALLOCATIONS.with(Cell::get) - before)
}

/// `seed.toml`'s first `steps` steps and an estimator of its `variant`.
fn reference_run(variant: &str, steps: usize) -> (swslam::Source, swslam::Estimator) {
    let mut e = swslam::Experiment::load(Path::new("experiments/seed.toml")).unwrap();
    e.config.motion.steps = steps;
    let (source, _) = swslam::load_source(&mut e, true).unwrap();
    let v = e.variant(variant).unwrap();
    let estimator = swslam::Estimator::new(&e.config, &v);
    (source, estimator)
}

#[test]
fn a_front_end_step_allocates_only_when_the_map_or_the_trajectory_grows() {
    // The front-end alone, into one kept snapshot: a step allocates only for a landmark ID
    // it has not seen (the map grows) or when the run's trajectory outgrows its storage
    // (at a power of two).
    let (source, mut estimator) = reference_run("frontend_only", 400);
    let mut snapshot = swslam::Snapshot::default();
    let mut seen = std::collections::BTreeSet::new();
    let (mut quiet, mut growing) = (0, 0);
    for (k, step) in source.steps.iter().enumerate() {
        let new_id = step.observations.iter().any(|o| !seen.contains(&o.id));
        seen.extend(step.observations.iter().map(|o| o.id));
        let ((), a) =
            allocations_of(|| estimator.step(step, swslam::Detail::Latest, &mut snapshot));
        // The first steps fill the kept lists; the trajectory holds k + 1 poses after step k.
        if k < 10 || new_id || (k + 1).is_power_of_two() || k.is_power_of_two() {
            growing += 1;
            continue;
        }
        quiet += 1;
        assert_eq!(a, 0, "step {k} allocated {a} times");
    }
    assert!(
        quiet > growing,
        "most steps neither grow the map nor the trajectory: {quiet} of {}",
        quiet + growing
    );
}

#[test]
fn a_full_window_step_allocates_nothing_but_to_grow_its_storage() {
    // The reference window into one kept snapshot, over steps 100..300 (full since step 20).
    // The solve, the shrink and the covariance refill the last step's storage: normal
    // equations, compiled problems, factor lists, the shrink's lists, the states and the
    // landmarks' bookkeeping in sorted vectors, the prior's points, the removal event's list
    // and the marginalisation's matrix products. What allocates is storage growing to a new
    // largest size: when this was written, 5 allocations in the 200 steps, each when the
    // prior first held that many landmarks (31.4 per step before the session that kept the
    // rest).
    // The real-time variant (its covariances from its solve, into storage of their own)
    // likewise, both when only the latest pose's covariance is wanted and when every
    // state's is (a recorded run's).
    for (variant, detail) in [
        ("window_prior", swslam::Detail::Latest),
        ("window_prior_rt", swslam::Detail::Latest),
        ("window_prior_rt", swslam::Detail::Window),
    ] {
        let (source, mut estimator) = reference_run(variant, 300);
        let mut snapshot = swslam::Snapshot::default();
        let (mut total, mut quiet) = (0, 0);
        for (k, step) in source.steps.iter().enumerate() {
            let ((), a) = allocations_of(|| estimator.step(step, detail, &mut snapshot));
            if k >= 100 {
                total += a;
                quiet += usize::from(a == 0);
            }
        }
        assert!(
            total <= 10 && quiet >= 190,
            "{variant}, {detail:?}: {total} allocations over 200 full-window steps, {quiet} \
             steps without any (5 and 195 expected)"
        );
    }
}

#[test]
fn a_map_keeping_window_allocates_only_while_its_map_grows() {
    // `seed.toml`'s window_map over 200 steps, every state's covariance wanted (a recorded
    // run's). The circle closes its first loop at about step 63, and by about step 85 every
    // landmark it sees has joined the map prior. Until then each step allocates as the map
    // grows: first-estimate points of the landmarks that join the prior and the window's
    // marginal over it, and storage growing to a new largest size (6.1 per step over steps
    // 50..100 when this was written; 1954.2 before the map prior's algebra kept its storage,
    // 11.5 while a marginalisation's projection took an eigendecomposition). Afterwards a
    // step allocates nothing (1 allocation in steps 100..200 when this was written).
    let (source, mut estimator) = reference_run("window_map", 200);
    let mut snapshot = swslam::Snapshot::default();
    let (mut growing, mut grown) = (0, 0);
    for (k, step) in source.steps.iter().enumerate() {
        let ((), a) =
            allocations_of(|| estimator.step(step, swslam::Detail::Window, &mut snapshot));
        match k {
            50..100 => growing += a,
            100.. => grown += a,
            _ => {}
        }
    }
    let per_step = growing as f64 / 50.0;
    assert!(
        per_step <= 7.0,
        "window_map allocated {per_step:.1} times per step while its map grew (6.1 expected)"
    );
    assert!(
        grown <= 2,
        "window_map allocated {grown} times in 100 steps over a map that no longer grows (1 expected)"
    );
}
