//! How much of its core a timed run had: a probe run between the steps `swslam bench` times.
//!
//! On a virtual machine a vCPU is often one hardware thread of a physical core whose other
//! thread belongs to another guest. When that thread is busy, the two share the core's
//! execution units: code that keeps several instructions in flight per cycle, as the
//! estimator's does, slows by up to about 2x, while the clock, and so any code bound by the
//! latency of one chain of instructions, does not change. A timing then says as much about
//! the neighbour as about the code.
//!
//! The probe times two loops of integer additions with the same count: one chain of
//! dependent additions, which retires one per cycle on every core and so measures the
//! clock, and eight independent chains, which retire as fast as the core's integer units
//! let this thread issue them. The ratio of their times is the additions per cycle this
//! thread was given: near the core's width (about 3.7 on a four-unit core) when the core is
//! the thread's alone, and lower when another thread issues on it. A change of clock
//! cancels in the ratio.
//!
//! The probe exists on x86-64 only; elsewhere [`issue_rate`] gives `None`.

/// A probed rate of at least this share of the reference ([`reference`]) counts as a core
/// the run had to itself. On the AMD EPYC development VM the core read 3.6–3.8 additions per
/// cycle alone and 2.1–3.0 while another thread shared it (docs/benchmarks.md, "The slow
/// state is a shared core").
pub const ALONE_SHARE: f64 = 0.9;

/// What a core with four integer units reads alone (3.7–3.8 on the development VM; every
/// x86-64 core since 2013 has at least four). The reference is never below it, so a run
/// whose every probe found the core shared is not measured against its own best.
pub const FOUR_UNITS_ALONE: f64 = 3.7;

/// Wall time between two probes: the probe itself takes about 70 µs.
pub const PROBE_EVERY_SECONDS: f64 = 0.002;

/// Rounds of the two loops per probe; each loop's shortest round is read.
const ROUNDS: usize = 4;

/// Loop iterations per loop and round (16 additions each).
const ITERATIONS: u64 = 2_500;

/// Additions per cycle this thread was given just now, or `None` where there is no probe.
#[cfg(target_arch = "x86_64")]
pub fn issue_rate() -> Option<f64> {
    // Interruptions only lengthen a loop, so each loop's shortest round is its reading.
    let (mut dependent, mut independent) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..ROUNDS {
        let t = std::time::Instant::now();
        dependent_adds(ITERATIONS);
        dependent = dependent.min(t.elapsed().as_secs_f64());
        let t = std::time::Instant::now();
        independent_adds(ITERATIONS);
        independent = independent.min(t.elapsed().as_secs_f64());
    }
    // Both loops make 16 additions per iteration: the dependent one takes a cycle for each,
    // so its time counts the cycles.
    Some(dependent / independent.max(f64::MIN_POSITIVE))
}

/// Sixteen additions per iteration, each waiting for the one before.
#[cfg(target_arch = "x86_64")]
fn dependent_adds(iterations: u64) {
    let mut x: u64 = 0;
    // SAFETY: register arithmetic and a counted loop; no memory is touched.
    unsafe {
        std::arch::asm!(
            "2:",
            "add {x}, 1", "add {x}, 1", "add {x}, 1", "add {x}, 1",
            "add {x}, 1", "add {x}, 1", "add {x}, 1", "add {x}, 1",
            "add {x}, 1", "add {x}, 1", "add {x}, 1", "add {x}, 1",
            "add {x}, 1", "add {x}, 1", "add {x}, 1", "add {x}, 1",
            "dec {n}",
            "jnz 2b",
            x = inout(reg) x,
            n = inout(reg) iterations.max(1) => _,
            options(nomem, nostack),
        );
    }
    std::hint::black_box(x);
}

/// Sixteen additions per iteration in eight independent chains.
#[cfg(target_arch = "x86_64")]
fn independent_adds(iterations: u64) {
    let mut r = [0u64; 8];
    // SAFETY: register arithmetic and a counted loop; no memory is touched.
    unsafe {
        std::arch::asm!(
            "2:",
            "add {a}, 1", "add {b}, 1", "add {c}, 1", "add {d}, 1",
            "add {e}, 1", "add {f}, 1", "add {g}, 1", "add {h}, 1",
            "add {a}, 1", "add {b}, 1", "add {c}, 1", "add {d}, 1",
            "add {e}, 1", "add {f}, 1", "add {g}, 1", "add {h}, 1",
            "dec {n}",
            "jnz 2b",
            a = inout(reg) r[0],
            b = inout(reg) r[1],
            c = inout(reg) r[2],
            d = inout(reg) r[3],
            e = inout(reg) r[4],
            f = inout(reg) r[5],
            g = inout(reg) r[6],
            h = inout(reg) r[7],
            n = inout(reg) iterations.max(1) => _,
            options(nomem, nostack),
        );
    }
    std::hint::black_box(r);
}

/// No probe: the loops are x86-64 assembly.
#[cfg(not(target_arch = "x86_64"))]
pub fn issue_rate() -> Option<f64> {
    None
}

/// Probes taken during a run: each is the index of the step it ran before (the run's
/// length for one after its last step) and the rate it read.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Probes {
    pub taken: Vec<(usize, f64)>,
}

impl Probes {
    /// The best rate probed.
    pub fn best(&self) -> Option<f64> {
        self.taken.iter().map(|&(_, r)| r).reduce(f64::max)
    }

    /// Each of `steps` steps' rate: the lower of the probes just before and just after it
    /// (a step counts as alone only if both say so). `None` without probes around it.
    pub fn per_step(&self, steps: usize) -> Vec<Option<f64>> {
        let mut out = Vec::with_capacity(steps);
        let taken = &self.taken;
        let mut next = 0;
        for k in 0..steps {
            // The first probe after step k (at index k + 1 or later).
            while next < taken.len() && taken[next].0 <= k {
                next += 1;
            }
            let before = next.checked_sub(1).map(|i| taken[i].1);
            let after = taken.get(next).map(|&(_, r)| r);
            out.push(match (before, after) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            });
        }
        out
    }
}

/// The rate a core alone reads, against which probes are judged: the best the invocation
/// saw, or [`FOUR_UNITS_ALONE`] if that is more.
pub fn reference(best: f64) -> f64 {
    best.max(FOUR_UNITS_ALONE)
}

/// Whether a step probed at `rate` had its core alone, given the `best` rate the invocation
/// saw: at least [`ALONE_SHARE`] of the [`reference`].
pub fn alone(rate: Option<f64>, best: Option<f64>) -> Option<bool> {
    Some(rate? >= ALONE_SHARE * reference(best?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_step_takes_the_lower_of_the_probes_around_it() {
        let p = Probes {
            taken: vec![(0, 3.7), (3, 2.4), (5, 3.6), (6, 3.8)],
        };
        assert_eq!(p.best(), Some(3.8));
        let r = p.per_step(6);
        assert_eq!(
            r,
            vec![
                Some(2.4),
                Some(2.4),
                Some(2.4),
                Some(2.4),
                Some(2.4),
                Some(3.6)
            ]
        );
        let sides: Vec<_> = r.iter().map(|&x| alone(x, p.best())).collect();
        assert_eq!(sides[5], Some(true));
        assert!(sides[..5].iter().all(|&a| a == Some(false)));
        // Steps past the last probe take the last one's rate; none without probes.
        assert_eq!(p.per_step(8)[7], Some(3.8));
        assert_eq!(Probes::default().per_step(2), vec![None, None]);
        assert_eq!(alone(None, Some(3.0)), None);
        assert_eq!(Probes::default().best(), None);
    }

    #[test]
    fn the_boundary_of_alone_is_a_share_of_the_best_or_of_four_units() {
        assert_eq!(alone(Some(ALONE_SHARE * 4.5), Some(4.5)), Some(true));
        assert_eq!(
            alone(Some((ALONE_SHARE - 0.01) * 4.5), Some(4.5)),
            Some(false)
        );
        // A run whose best probe is below four units' reading is judged against that.
        assert_eq!(reference(3.1), FOUR_UNITS_ALONE);
        assert_eq!(alone(Some(3.1), Some(3.1)), Some(false));
        assert_eq!(
            alone(Some(ALONE_SHARE * FOUR_UNITS_ALONE), Some(3.5)),
            Some(true)
        );
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn independent_chains_outrun_a_dependent_one() {
        // Eight independent chains outrun one dependent chain on any core that issues more
        // than one addition per cycle; a core shared with another thread read 2.0 here.
        let r = issue_rate().expect("a probe on x86-64");
        assert!(r.is_finite() && r > 1.0, "{r}");
    }
}
