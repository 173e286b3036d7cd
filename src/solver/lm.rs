//! Levenberg–Marquardt over a set of factors.
//!
//! The normal equations `H δ = −g` with `H = Σ JᵢᵀJᵢ`, `g = Σ Jᵢᵀrᵢ` are accumulated from
//! per-factor blocks (no Jacobian of the whole problem is ever formed) and solved with
//! Marquardt's scaled damping `(H + μD) δ = −g`, `D = diag(H)`, which does not depend on the
//! units of the states (a stiff gauge prior does not slow the landmarks down). The damping
//! follows Nielsen's gain-ratio rule:
//!
//! ```text
//! ρ = (F(x) − F(x ⊞ δ)) / (L(0) − L(δ)),   L(0) − L(δ) = ½ δᵀ(μDδ − g),   F = ½χ²
//! ρ > 0: accept, μ ← μ · max(1/3, 1 − (2ρ − 1)³), ν ← 2
//! else:  reject, μ ← μ · ν, ν ← 2ν
//! ```
//!
//! It stops when an accepted step lowers the cost by less than a relative tolerance, when a
//! rejected step's predicted decrease is below that tolerance (the model sees nothing left
//! to gain: with first-estimate Jacobians the model's gradient is not quite the cost's, and
//! near the solution the cost cannot follow it), when the step is small against the state,
//! or after a maximum number of iterations.

use super::factor::Chi2ByKind;
use crate::config::LmConfig;

/// Why a solve ended.
#[derive(Debug, Clone, PartialEq)]
pub enum Stop {
    /// Relative cost decrease below tolerance.
    CostConverged,
    /// Step norm below tolerance.
    StepConverged,
    /// Iteration limit reached.
    MaxIterations,
    /// Nothing to optimise.
    NoVariables,
    /// The damped system could not be solved even with large damping.
    Failed(String),
}

impl Stop {
    pub fn is_failure(&self) -> bool {
        matches!(self, Stop::Failed(_))
    }
}

/// Outcome of one solve.
#[derive(Debug, Clone, PartialEq)]
pub struct SolveReport {
    /// χ² at the start.
    pub chi2_before: f64,
    /// χ² at the end.
    pub chi2_after: f64,
    /// χ² at the end, by factor kind.
    pub chi2_by_kind: Chi2ByKind,
    /// Linear solves performed.
    pub iterations: usize,
    pub stop: Stop,
}

/// What Levenberg–Marquardt needs of a least-squares problem: its χ², its normal equations
/// at the current values, their damped solution, and how a step moves the values. The factor
/// graphs of the back-ends ([`super::solve::FactorObjective`]) and the front-end's single pose implement it; both
/// are minimised by the one loop in [`minimise`].
pub trait Objective {
    /// The unknowns' values.
    type Values: Clone;

    /// Number of unknowns (0: nothing to optimise).
    fn dim(&self) -> usize;

    /// `Σ ‖rᵢ‖²` at `v`.
    fn chi2(&mut self, v: &Self::Values) -> f64;

    /// The values of the last [`Self::chi2`] are the solution's from now on (the start, or
    /// an accepted step): an objective that keeps more of its cost than the total keeps
    /// that one's.
    fn keep_last_chi2(&mut self) {}

    /// Builds the normal equations `H`, `g` at `v`.
    fn linearize(&mut self, v: &Self::Values);

    /// [`Self::chi2`] and [`Self::linearize`] at the same `v`, the χ² kept as the solution's
    /// ([`Self::keep_last_chi2`]). An objective that evaluates its residuals while it
    /// linearises can sum the χ² there, in one pass instead of two.
    fn chi2_and_linearize(&mut self, v: &Self::Values) -> f64 {
        let chi2 = self.chi2(v);
        self.keep_last_chi2();
        self.linearize(v);
        chi2
    }

    /// Solves `(H + μD) δ = −g` with `D` the damping scale (the floored diagonal of `H`),
    /// writing `δ` into `delta`, a buffer `minimise` keeps across iterations (an objective
    /// may reuse its allocation); returns the predicted decrease `½ δᵀ(μDδ − g)`, or `None`
    /// if the damped system is not positive definite.
    fn solve_damped(&mut self, mu: f64, delta: &mut Vec<f64>) -> Option<f64>;

    /// `out = v ⊞ δ`.
    fn retract(&self, v: &Self::Values, delta: &[f64], out: &mut Self::Values);

    /// Norm of the unknowns' values (for the step tolerance).
    fn state_norm(&self, v: &Self::Values) -> f64;
}

/// Outcome of [`minimise`]: iterations, why it stopped, χ² before.
pub struct Minimised {
    pub iterations: usize,
    pub stop: Stop,
    pub chi2_before: f64,
}

/// The damping that follows an undamped (Gauss–Newton) step, `initial_damping = 0`, that
/// failed or was rejected (a damping of 0 cannot grow by a factor).
const DAMPING_AFTER_UNDAMPED: f64 = 1e-6;

/// What [`minimise`] writes on every iteration besides the values: the trial values and the
/// step. A caller that keeps it from one solve to the next saves their allocations; the
/// result does not depend on what it held.
#[derive(Debug, Clone)]
pub struct LmScratch<V> {
    candidate: Option<V>,
    delta: Vec<f64>,
}

impl<V> Default for LmScratch<V> {
    fn default() -> Self {
        Self {
            candidate: None,
            delta: Vec::new(),
        }
    }
}

/// Nielsen's damping: `μ` and its growth factor `ν`.
struct Damping {
    mu: f64,
    nu: f64,
}

impl Damping {
    /// After an accepted step of gain ratio `rho`.
    fn accept(&mut self, rho: f64) {
        self.mu *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
        self.nu = 2.0;
    }

    /// After a failed or rejected step; false once the damping is past any use.
    fn grow(&mut self) -> bool {
        self.mu = if self.mu > 0.0 {
            self.mu * self.nu
        } else {
            DAMPING_AFTER_UNDAMPED
        };
        self.nu *= 2.0;
        self.mu.is_finite() && self.mu <= 1e30
    }
}

/// Minimises `objective` from `values`, in place, with Nielsen's damping rule, the trial
/// values and the step in `scratch`'s storage. The objective is left linearised at the values
/// of its last solve, not necessarily at the result.
pub fn minimise<O: Objective>(
    objective: &mut O,
    values: &mut O::Values,
    cfg: &LmConfig,
    scratch: &mut LmScratch<O::Values>,
) -> Minimised {
    if objective.dim() == 0 {
        // Nothing to linearise.
        let chi2_before = objective.chi2(values);
        objective.keep_last_chi2();
        return Minimised {
            iterations: 0,
            stop: Stop::NoVariables,
            chi2_before,
        };
    }
    // The start's χ² with its linearisation (which a start of infinite cost does not use).
    let chi2_before = objective.chi2_and_linearize(values);
    let (iterations, stop) = if chi2_before.is_finite() {
        iterate(objective, values, cfg, scratch, 0.5 * chi2_before)
    } else {
        (0, Stop::Failed("the initial cost is not finite".into()))
    };
    Minimised {
        iterations,
        stop,
        chi2_before,
    }
}

/// The LM iterations from `values`, of cost `cost` (½χ²), the objective linearised there:
/// the number of linear solves and why they ended.
fn iterate<O: Objective>(
    objective: &mut O,
    values: &mut O::Values,
    cfg: &LmConfig,
    scratch: &mut LmScratch<O::Values>,
    mut cost: f64,
) -> (usize, Stop) {
    let candidate = match &mut scratch.candidate {
        Some(c) => {
            c.clone_from(values);
            c
        }
        empty => empty.insert(values.clone()),
    };
    let delta = &mut scratch.delta;
    let mut damping = Damping {
        mu: cfg.initial_damping,
        nu: 2.0,
    };
    for iterations in 1..=cfg.max_iterations {
        let Some(predicted) = objective.solve_damped(damping.mu, delta) else {
            if !damping.grow() {
                return (
                    iterations,
                    Stop::Failed("the damped system is singular".into()),
                );
            }
            continue;
        };
        let step_norm = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
        if step_norm <= cfg.step_tolerance * (objective.state_norm(values) + cfg.step_tolerance) {
            return (iterations, Stop::StepConverged);
        }
        objective.retract(values, delta, candidate);
        let new_cost = 0.5 * objective.chi2(candidate);
        let rho = if predicted > 0.0 {
            (cost - new_cost) / predicted
        } else {
            -1.0
        };
        if new_cost.is_finite() && rho > 0.0 {
            let decrease = cost - new_cost;
            std::mem::swap(values, candidate);
            objective.keep_last_chi2();
            cost = new_cost;
            damping.accept(rho);
            if decrease <= cfg.relative_cost_tolerance * (cost + decrease) {
                return (iterations, Stop::CostConverged);
            }
            if iterations < cfg.max_iterations {
                // The last solve of a budget is not followed by a linearisation it would not use.
                objective.linearize(values);
            }
        } else {
            // A rejected step whose model predicted a decrease below the tolerance: the model
            // sees nothing left to gain, so the values (which this step did not move) have
            // converged. Without this test LM raises the damping step after step, because near
            // the solution the cost does not follow the model: with first-estimate Jacobians
            // the model's gradient is not the cost's.
            if predicted > 0.0 && predicted <= cfg.relative_cost_tolerance * cost {
                return (iterations, Stop::CostConverged);
            }
            if !damping.grow() {
                return (iterations, Stop::Failed("no step lowers the cost".into()));
            }
        }
    }
    (cfg.max_iterations, Stop::MaxIterations)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `(x − 3)² + floor` in one unknown, counting its linearisations, with a model whose
    /// gradient is off by `bias` (as first-estimate Jacobians make it: the model's optimum
    /// is then at `3 + bias`, the cost's at 3).
    #[derive(Default)]
    struct Parabola {
        floor: f64,
        bias: f64,
        g: f64,
        linearizations: usize,
    }

    impl Objective for Parabola {
        type Values = f64;
        fn dim(&self) -> usize {
            1
        }
        fn chi2(&mut self, x: &f64) -> f64 {
            (x - 3.0).powi(2) + self.floor
        }
        fn linearize(&mut self, x: &f64) {
            self.g = x - 3.0 - self.bias;
            self.linearizations += 1;
        }
        fn solve_damped(&mut self, mu: f64, delta: &mut Vec<f64>) -> Option<f64> {
            let d = -self.g / (1.0 + mu);
            *delta = vec![d];
            Some(0.5 * d * (mu * d - self.g))
        }
        fn retract(&self, x: &f64, delta: &[f64], out: &mut f64) {
            *out = x + delta[0];
        }
        fn state_norm(&self, x: &f64) -> f64 {
            x.abs()
        }
    }

    #[test]
    fn the_last_solve_of_a_budget_is_not_followed_by_a_linearisation() {
        let cfg = |max_iterations| LmConfig {
            max_iterations,
            relative_cost_tolerance: 1e-30,
            step_tolerance: 1e-30,
            initial_damping: 1.0,
        };
        for budget in [1, 2, 4] {
            let mut p = Parabola::default();
            let mut x = 0.0;
            let m = minimise(&mut p, &mut x, &cfg(budget), &mut LmScratch::default());
            // Every solve is accepted (the damped step only shortens the exact one): one
            // linearisation before each, none after the last.
            assert_eq!(
                (m.iterations, m.stop.clone()),
                (budget, Stop::MaxIterations)
            );
            assert_eq!(p.linearizations, budget, "budget {budget}");
            assert!(x > 0.0 && x < 3.0, "{x}");
        }
    }

    #[test]
    fn a_rejected_step_below_the_cost_tolerance_ends_the_solve() {
        // At the cost's minimum the model still asks for a step of 1e-5, predicting a
        // decrease of 5e-11 (the cost rises by as much): below the tolerance (1e-8 of a cost
        // of 1), so the solve has converged and stops at its first solve, where it is.
        let cfg = |relative_cost_tolerance| LmConfig {
            max_iterations: 100,
            relative_cost_tolerance,
            step_tolerance: 1e-14,
            initial_damping: 1e-6,
        };
        let mut p = Parabola {
            floor: 2.0,
            bias: 1e-5,
            ..Parabola::default()
        };
        let mut x = 3.0;
        let m = minimise(&mut p, &mut x, &cfg(1e-8), &mut LmScratch::default());
        assert_eq!((m.iterations, m.stop), (1, Stop::CostConverged));
        assert_eq!(x, 3.0);
        // With a tolerance below that, the damping is raised step after step (each step
        // shorter, each rejected) until the model predicts less than the tolerance.
        let mut x = 3.0;
        let m = minimise(&mut p, &mut x, &cfg(1e-14), &mut LmScratch::default());
        assert_eq!(m.stop, Stop::CostConverged);
        assert!(m.iterations > 5, "{}", m.iterations);
        assert_eq!(x, 3.0);
        // Away from the optimum the steps are accepted and the bias is where it ends.
        let mut x = 0.0;
        let m = minimise(&mut p, &mut x, &cfg(1e-8), &mut LmScratch::default());
        assert!(!m.stop.is_failure());
        assert!((x - 3.0).abs() < 2e-5, "{x}");
    }
}
