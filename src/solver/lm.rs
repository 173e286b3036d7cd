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

use super::factors::{Chi2ByKind, Factor, Key, LinearizationPoints, States};
use super::normal_equations::{NormalEquations, Workspace};
use super::problem::{CompileStorage, Problem, Values};
use crate::config::LmConfig;
use std::cell::Cell;
use std::collections::BTreeSet;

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
/// graphs of the back-ends ([`Problem`]) and the front-end's single pose implement it; both
/// are minimised by the one loop in [`minimise_in`].
pub trait Objective {
    /// The unknowns' values.
    type Values: Clone;

    /// Number of unknowns (0: nothing to optimise).
    fn dim(&self) -> usize;

    /// `Σ ‖rᵢ‖²` at `v`.
    fn chi2(&self, v: &Self::Values) -> f64;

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

/// Outcome of [`minimise_in`]: iterations, why it stopped, χ² before.
pub struct Minimised {
    pub iterations: usize,
    pub stop: Stop,
    pub chi2_before: f64,
}

/// The damping that follows an undamped (Gauss–Newton) step, `initial_damping = 0`, that
/// failed or was rejected (a damping of 0 cannot grow by a factor).
const DAMPING_AFTER_UNDAMPED: f64 = 1e-6;

/// What [`minimise_in`] writes on every iteration besides the values: the trial values and the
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

/// Minimises `objective` from `values`, in place, with Nielsen's damping rule. The objective
/// is left linearised at the values of its last solve, not necessarily at the result.
#[cfg(test)]
pub fn minimise<O: Objective>(
    objective: &mut O,
    values: &mut O::Values,
    cfg: &LmConfig,
) -> Minimised {
    minimise_in(objective, values, cfg, &mut LmScratch::default())
}

/// Minimises `objective` from `values`, in place, with Nielsen's damping rule, with the trial
/// values and the step in `scratch`'s storage. The objective is left linearised at the values
/// of its last solve, not necessarily at the result.
pub fn minimise_in<O: Objective>(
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
    let done = |iterations, stop| Minimised {
        iterations,
        stop,
        chi2_before,
    };
    if !chi2_before.is_finite() {
        return done(0, Stop::Failed("the initial cost is not finite".into()));
    }
    let candidate = match &mut scratch.candidate {
        Some(c) => {
            c.clone_from(values);
            c
        }
        empty => empty.insert(values.clone()),
    };
    let delta = &mut scratch.delta;
    let mut cost = 0.5 * chi2_before;
    let mut mu = cfg.initial_damping;
    let mut nu = 2.0;
    let mut iterations = 0;
    while iterations < cfg.max_iterations {
        iterations += 1;
        let Some(predicted) = objective.solve_damped(mu, delta) else {
            mu = grown(mu, nu);
            nu *= 2.0;
            if !mu.is_finite() || mu > 1e30 {
                return done(
                    iterations,
                    Stop::Failed("the damped system is singular".into()),
                );
            }
            continue;
        };
        let step_norm = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
        let x_norm = objective.state_norm(values);
        if step_norm <= cfg.step_tolerance * (x_norm + cfg.step_tolerance) {
            return done(iterations, Stop::StepConverged);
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
            mu *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
            nu = 2.0;
            if decrease <= cfg.relative_cost_tolerance * (cost + decrease) {
                return done(iterations, Stop::CostConverged);
            }
            if iterations == cfg.max_iterations {
                // No solve follows: linearising at the new values would be wasted.
                break;
            }
            objective.linearize(values);
        } else {
            // A rejected step whose model predicted a decrease below the tolerance: the model
            // sees nothing left to gain at the tolerance, so the values (which this step did
            // not move) have converged. Without this test LM raises the damping step after
            // step, because near the solution the cost does not follow the model: with
            // first-estimate Jacobians the model's gradient is not the cost's, and the FEJ
            // solution is not the cost's minimum. (A larger damping only shortens the step
            // and its predicted decrease.)
            let tolerance = cfg.relative_cost_tolerance * cost;
            if predicted > 0.0 && predicted <= tolerance {
                return done(iterations, Stop::CostConverged);
            }
            mu = grown(mu, nu);
            nu *= 2.0;
            if !mu.is_finite() || mu > 1e30 {
                return done(iterations, Stop::Failed("no step lowers the cost".into()));
            }
        }
    }
    done(iterations, Stop::MaxIterations)
}

/// The damping after a failed or rejected step at `mu`.
fn grown(mu: f64, nu: f64) -> f64 {
    if mu > 0.0 {
        mu * nu
    } else {
        DAMPING_AFTER_UNDAMPED
    }
}

/// A compiled factor problem with its normal equations, as an [`Objective`].
struct FactorObjective<'p, 'a, 'w> {
    problem: &'p Problem<'a>,
    ne: NormalEquations,
    ws: &'w mut Workspace,
    /// The damping of the factorisation `ws` holds while it is one of `ne` as it stands
    /// (`None` after a linearisation or a failed solve).
    factorized_at: Option<f64>,
    /// The χ² by kind of the last [`Objective::chi2`], and of the solution's values.
    last_by_kind: Cell<Chi2ByKind>,
    by_kind: Chi2ByKind,
}

impl Objective for FactorObjective<'_, '_, '_> {
    type Values = Values;

    fn dim(&self) -> usize {
        self.problem.dim()
    }

    fn chi2(&self, v: &Values) -> f64 {
        let (total, by_kind) = self.problem.chi2_with_kinds(v);
        self.last_by_kind.set(by_kind);
        total
    }

    fn keep_last_chi2(&mut self) {
        self.by_kind = self.last_by_kind.get();
    }

    fn linearize(&mut self, v: &Values) {
        self.factorized_at = None;
        self.problem.normal_equations(v, &mut self.ne);
    }

    fn chi2_and_linearize(&mut self, v: &Values) -> f64 {
        self.factorized_at = None;
        let (total, by_kind) = self.problem.normal_equations_and_chi2(v, &mut self.ne);
        self.last_by_kind.set(by_kind);
        self.by_kind = by_kind;
        total
    }

    fn solve_damped(&mut self, mu: f64, out: &mut Vec<f64>) -> Option<f64> {
        self.factorized_at = None;
        if !self.ne.solve_damped_in(mu, self.ws) {
            return None;
        }
        self.factorized_at = Some(mu);
        let (delta, d, g) = (self.ws.delta(), self.ws.damping(), self.ne.gradient());
        // `δ · (μ D δ − g)`, in the workspace's vectors.
        out.clear();
        out.extend(
            delta
                .iter()
                .zip(d)
                .zip(g.as_slice())
                .map(|((x, d), g)| mu * (x * d) - g),
        );
        let n = delta.len();
        let predicted = 0.5
            * nalgebra::DVectorView::from_slice(delta, n)
                .dot(&nalgebra::DVectorView::from_slice(out, n));
        out.copy_from_slice(delta);
        Some(predicted)
    }

    fn retract(&self, v: &Values, delta: &[f64], out: &mut Values) {
        out.clone_from(v);
        self.problem.retract(out, delta);
    }

    fn state_norm(&self, v: &Values) -> f64 {
        self.problem.state_norm(v)
    }
}

/// Minimises `Σ ‖rᵢ‖²` over the states that are not `fixed`, in place.
pub fn levenberg_marquardt(
    states: &mut States,
    factors: &[&Factor],
    fixed: &BTreeSet<Key>,
    cfg: &LmConfig,
) -> SolveReport {
    levenberg_marquardt_fej(states, factors, fixed, cfg, &LinearizationPoints::new())
}

/// As [`levenberg_marquardt`], with first-estimate Jacobians for the keys in `points`. The
/// factors are compiled once ([`Problem`]); the iterations run on contiguous states.
pub fn levenberg_marquardt_fej(
    states: &mut States,
    factors: &[&Factor],
    fixed: &BTreeSet<Key>,
    cfg: &LmConfig,
    points: &LinearizationPoints,
) -> SolveReport {
    levenberg_marquardt_fej_in(
        states,
        factors,
        fixed,
        cfg,
        points,
        &mut Workspace::default(),
        &mut CompileStorage::default(),
        |_| {},
    )
}

/// What a solve leaves of its last iteration, for [`levenberg_marquardt_fej_in`]'s caller
/// to read before the compiled problem goes back to its storage.
pub struct LastSolve<'s, 'a> {
    pub problem: &'s Problem<'a>,
    /// The normal equations at the last linearisation (the values before the last step).
    pub ne: &'s NormalEquations,
    /// The workspace of the last damped solve, holding its factorisation.
    pub ws: &'s mut Workspace,
    /// The damping `μ` of that factorisation when it is one of `ne` (`None`: the solve
    /// failed, or nothing was solved).
    pub factorized_at: Option<f64>,
}

/// [`levenberg_marquardt_fej`] with its factorisations and solves in `ws` and its compiled
/// problem in `compile`, which a caller keeps from one solve to the next (a window's from
/// step to step): a problem like the last one is compiled, and a system of the last one's
/// shape factorised, in their storage. The result does not depend on what either held.
/// What the last iteration left ([`LastSolve`]) is handed to `then` once the values are
/// solved.
#[allow(clippy::too_many_arguments)]
pub fn levenberg_marquardt_fej_in(
    states: &mut States,
    factors: &[&Factor],
    fixed: &BTreeSet<Key>,
    cfg: &LmConfig,
    points: &LinearizationPoints,
    ws: &mut Workspace,
    compile: &mut CompileStorage,
    then: impl FnOnce(LastSolve<'_, '_>),
) -> SolveReport {
    let (problem, mut values) = Problem::new_in(states, factors, fixed, points, compile);
    let mut objective = FactorObjective {
        problem: &problem,
        ne: problem.new_normal_equations_in(compile.take_normal_equations()),
        ws,
        factorized_at: None,
        last_by_kind: Cell::default(),
        by_kind: Chi2ByKind::default(),
    };
    let m = minimise_in(&mut objective, &mut values, cfg, compile.lm_scratch());
    // The χ² by kind of the values it ends at, from the χ² pass that found them.
    let by_kind = objective.by_kind;
    then(LastSolve {
        problem: &problem,
        ne: &objective.ne,
        ws: objective.ws,
        factorized_at: objective.factorized_at,
    });
    compile.keep_normal_equations(objective.ne);
    problem.write_back(&values, states);
    problem.recycle(values, compile);
    SolveReport {
        chi2_before: m.chi2_before,
        chi2_after: by_kind.total(),
        chi2_by_kind: by_kind,
        iterations: m.iterations,
        stop: m.stop,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{observe, Pose2};
    use crate::solver::factors::{isotropic_sqrt_info2, ObservationFactor, PosePriorFactor};
    use approx::assert_relative_eq;
    use nalgebra::{Matrix2, Matrix3, Vector2};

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
        fn chi2(&self, x: &f64) -> f64 {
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
            let m = minimise(&mut p, &mut x, &cfg(budget));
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
        let m = minimise(&mut p, &mut x, &cfg(1e-8));
        assert_eq!((m.iterations, m.stop), (1, Stop::CostConverged));
        assert_eq!(x, 3.0);
        // With a tolerance below that, the damping is raised step after step (each step
        // shorter, each rejected) until the model predicts less than the tolerance.
        let mut x = 3.0;
        let m = minimise(&mut p, &mut x, &cfg(1e-14));
        assert_eq!(m.stop, Stop::CostConverged);
        assert!(m.iterations > 5, "{}", m.iterations);
        assert_eq!(x, 3.0);
        // Away from the optimum the steps are accepted and the bias is where it ends.
        let mut x = 0.0;
        let m = minimise(&mut p, &mut x, &cfg(1e-8));
        assert!(!m.stop.is_failure());
        assert!((x - 3.0).abs() < 2e-5, "{x}");
    }

    #[test]
    fn recovers_a_pose_from_exact_observations() {
        let truth = Pose2::new(1.0, 2.0, 0.8);
        let lms = [
            Vector2::new(3.0, 2.0),
            Vector2::new(1.0, 5.0),
            Vector2::new(-1.0, 0.0),
        ];
        let mut states = States::default();
        states.poses.insert(0, Pose2::new(0.6, 2.4, 0.4));
        let mut factors = Vec::new();
        for (i, l) in lms.iter().enumerate() {
            states.landmarks.insert(i, *l);
            factors.push(Factor::Observation(ObservationFactor {
                pose: 0,
                landmark: i,
                z: observe(&truth, l),
                sqrt_info: isotropic_sqrt_info2(0.05),
                model: crate::geometry::SensorModel::Xy,
            }));
        }
        let fixed = (0..lms.len()).map(Key::Landmark).collect();
        let refs: Vec<&Factor> = factors.iter().collect();
        let report = levenberg_marquardt(&mut states, &refs, &fixed, &LmConfig::default());
        assert!(!report.stop.is_failure(), "{report:?}");
        assert!(report.chi2_after < 1e-16, "{report:?}");
        assert!(report.chi2_after < report.chi2_before);
        let p = states.pose(0);
        assert_relative_eq!(p.to_vector(), truth.to_vector(), epsilon = 1e-9);
    }

    #[test]
    fn reports_no_variables_when_all_are_fixed() {
        let mut states = States::default();
        states.poses.insert(0, Pose2::new(0.0, 0.0, 0.0));
        let f = Factor::PosePrior(PosePriorFactor {
            pose: 0,
            mean: Pose2::new(1.0, 0.0, 0.0),
            sqrt_info: Matrix3::identity(),
        });
        let fixed = [Key::Pose(0)].into_iter().collect();
        let report = levenberg_marquardt(&mut states, &[&f], &fixed, &LmConfig::default());
        assert_eq!(report.stop, Stop::NoVariables);
        assert_relative_eq!(report.chi2_after, 1.0);
    }

    /// A pose tracked from range-bearing readings of fixed landmarks, started `offset` away
    /// from the truth; returns the solve and the error left.
    fn track(offset: Pose2, cfg: &LmConfig) -> (SolveReport, f64) {
        let truth = Pose2::new(1.0, 2.0, 0.3);
        let lms = [
            Vector2::new(4.0, 2.5),
            Vector2::new(0.5, 6.0),
            Vector2::new(-2.0, 1.0),
            Vector2::new(2.0, -1.5),
        ];
        let mut states = States::default();
        states.poses.insert(
            0,
            Pose2::new(
                truth.x + offset.x,
                truth.y + offset.y,
                truth.theta + offset.theta,
            ),
        );
        let model = crate::geometry::SensorModel::RangeBearing;
        let factors: Vec<Factor> = lms
            .iter()
            .enumerate()
            .map(|(i, l)| {
                states.landmarks.insert(i, *l);
                Factor::Observation(ObservationFactor {
                    pose: 0,
                    landmark: i,
                    z: model.measure(&truth, l),
                    sqrt_info: Matrix2::new(10.0, 0.0, 0.0, 50.0),
                    model,
                })
            })
            .collect();
        let fixed = (0..lms.len()).map(Key::Landmark).collect();
        let refs: Vec<&Factor> = factors.iter().collect();
        let report = levenberg_marquardt(&mut states, &refs, &fixed, cfg);
        let error = states.pose(0).boxminus(&truth).amax();
        (report, error)
    }

    #[test]
    fn damping_grows_until_a_step_lowers_the_cost() {
        // From 5 m and 2 rad off, the undamped Gauss–Newton steps of the bearings overshoot
        // and raise the cost (seven are rejected on the way): only a larger damping gives a
        // step that is accepted. Started with no damping at all, which cannot grow by a
        // factor, a rejected step must be followed by a damped one all the same.
        for initial_damping in [1e-9, 0.0] {
            let cfg = LmConfig {
                max_iterations: 100,
                relative_cost_tolerance: 1e-14,
                step_tolerance: 1e-14,
                initial_damping,
            };
            let (report, error) = track(Pose2::new(4.0, -3.0, 2.0), &cfg);
            assert!(!report.stop.is_failure(), "{initial_damping}: {report:?}");
            assert!(
                report.stop != Stop::MaxIterations,
                "{initial_damping}: {report:?}"
            );
            assert!(report.chi2_after < 1e-12, "{initial_damping}: {report:?}");
            assert!(error < 1e-7, "{initial_damping}: {error}");
        }
        assert_eq!(grown(0.0, 2.0), DAMPING_AFTER_UNDAMPED);
    }

    #[test]
    fn damping_shrinks_after_steps_that_work() {
        // Started with a huge damping, each step is a tiny gradient step until the damping
        // comes down; a solver that kept it would crawl and stop at the iteration limit.
        let cfg = LmConfig {
            max_iterations: 40,
            relative_cost_tolerance: 1e-14,
            step_tolerance: 1e-14,
            initial_damping: 1e4,
        };
        let (report, error) = track(Pose2::new(0.2, -0.1, 0.1), &cfg);
        assert!(report.stop != Stop::MaxIterations, "{report:?}");
        assert!(
            report.chi2_after < 1e-12 && error < 1e-7,
            "{report:?} {error}"
        );
    }
}
