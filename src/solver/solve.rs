//! A factor problem minimised with Levenberg–Marquardt ([`super::lm`]): compiled once per
//! solve ([`Problem`]), then linearised into normal equations and solved by the Schur
//! complement (or a sparse Cholesky) at each iteration, all in a [`SolverWorkspace`] that the
//! caller keeps from one solve to the next.

use super::covariance::CovarianceWorkspace;
use super::factor::{Chi2ByKind, FactorList, LinearPrior};
use super::factorization::Factorization;
use super::lm::{minimise, LmScratch, Objective, SolveReport};
use super::normal_equations::NormalEquations;
use super::problem::{Layout, Problem, Values};
use super::states::{Key, LinearizationPoints, States};
use crate::config::LmConfig;

/// What a problem is made of: its factors, the linear prior beside them, the states held
/// fixed, and the first-estimate points its Jacobians are taken at.
#[derive(Debug, Clone, Copy)]
pub struct FactorProblem<'f> {
    pub factors: FactorList<'f>,
    pub prior: Option<&'f LinearPrior>,
    pub fixed: &'f [Key],
    pub points: &'f LinearizationPoints,
    /// Eliminate the landmarks only observations touch (a solve's system); without, the
    /// system is dense and whole (a marginalisation's, read whole).
    pub eliminate: bool,
}

/// Everything a solve computes in. After [`levenberg_marquardt`] it holds the last
/// linearisation (`normal_equations`), the last factorisation of it and the problem's layout;
/// after [`linearize`], the normal equations at the given states.
#[derive(Debug, Clone, Default)]
pub struct SolverWorkspace {
    pub layout: Layout,
    pub values: Values,
    pub lm: LmScratch<Values>,
    pub normal_equations: NormalEquations,
    pub factorization: Factorization,
    pub covariance: CovarianceWorkspace,
    rhs: Vec<f64>,
}

/// Minimises the problem's `Σ ‖rᵢ‖²` over its free states, from and into `states`.
pub fn levenberg_marquardt(
    p: &FactorProblem<'_>,
    states: &mut States,
    cfg: &LmConfig,
    ws: &mut SolverWorkspace,
) -> SolveReport {
    let SolverWorkspace {
        layout,
        values,
        lm,
        normal_equations,
        factorization,
        rhs,
        ..
    } = ws;
    let mut problem = Problem::compile(
        p.factors,
        p.prior,
        states,
        (p.fixed, p.points),
        p.eliminate,
        layout,
    );
    problem.values_into(states, values);
    let mut objective = FactorObjective {
        problem: &mut problem,
        ne: normal_equations,
        factorization,
        rhs,
        last: Chi2ByKind::default(),
        kept: Chi2ByKind::default(),
    };
    let m = minimise(&mut objective, values, cfg, lm);
    let by_kind = objective.kept;
    problem.write_back(values, states);
    SolveReport {
        chi2_before: m.chi2_before,
        chi2_after: by_kind.total(),
        chi2_by_kind: by_kind,
        iterations: m.iterations,
        stop: m.stop,
    }
}

/// The normal equations of the problem at `states` into `ws.normal_equations`; false when
/// it has no free state.
pub fn linearize(p: &FactorProblem<'_>, states: &States, ws: &mut SolverWorkspace) -> bool {
    let mut problem = Problem::compile(
        p.factors,
        p.prior,
        states,
        (p.fixed, p.points),
        p.eliminate,
        &mut ws.layout,
    );
    problem.values_into(states, &mut ws.values);
    problem.linearize(&ws.values, &mut ws.normal_equations);
    problem.ordering().dim > 0
}

/// A compiled problem as LM's [`Objective`], with the χ² by kind of the solution's values.
struct FactorObjective<'a, 'f, 'w> {
    problem: &'a mut Problem<'f, 'w>,
    ne: &'a mut NormalEquations,
    factorization: &'a mut Factorization,
    rhs: &'a mut Vec<f64>,
    /// The χ² by kind of the last evaluation, and of the solution's values.
    last: Chi2ByKind,
    kept: Chi2ByKind,
}

impl Objective for FactorObjective<'_, '_, '_> {
    type Values = Values;

    fn dim(&self) -> usize {
        self.problem.ordering().dim
    }

    fn chi2(&mut self, v: &Values) -> f64 {
        let (total, by_kind) = self.problem.chi2(v);
        self.last = by_kind;
        total
    }

    fn keep_last_chi2(&mut self) {
        self.kept = self.last;
    }

    fn linearize(&mut self, v: &Values) {
        self.problem.linearize(v, self.ne);
    }

    fn chi2_and_linearize(&mut self, v: &Values) -> f64 {
        let (total, by_kind) = self.problem.linearize(v, self.ne);
        self.last = by_kind;
        self.kept = by_kind;
        total
    }

    fn solve_damped(&mut self, mu: f64, delta: &mut Vec<f64>) -> Option<f64> {
        if !self.factorization.factor(self.ne, mu) {
            return None;
        }
        let g = self.ne.gradient();
        self.rhs.clear();
        self.rhs.extend(g.iter().map(|g| -g));
        self.factorization.solve(self.ne, self.rhs, delta);
        if !delta.iter().all(|x| x.is_finite()) {
            return None;
        }
        // ½ δᵀ(μDδ − g): the decrease the damped model predicts.
        let d = self.factorization.damping();
        let predicted = delta
            .iter()
            .zip(d)
            .zip(g.iter())
            .map(|((x, d), g)| x * (mu * d * x - g))
            .sum::<f64>();
        Some(0.5 * predicted)
    }

    fn retract(&self, v: &Values, delta: &[f64], out: &mut Values) {
        self.problem.retract(v, delta, out);
    }

    fn state_norm(&self, v: &Values) -> f64 {
        self.problem.state_norm(v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{observe, Pose2, SensorModel};
    use crate::solver::factor::{Factor, ObservationFactor, PosePriorFactor};
    use crate::solver::lm::Stop;
    use nalgebra::{Matrix2, Matrix3, Vector2};

    fn solve(
        factors: &[Factor],
        fixed: &[Key],
        states: &mut States,
        cfg: &LmConfig,
    ) -> SolveReport {
        let points = LinearizationPoints::new();
        let p = FactorProblem {
            factors: FactorList::new(factors),
            prior: None,
            fixed,
            points: &points,
            eliminate: true,
        };
        levenberg_marquardt(&p, states, cfg, &mut SolverWorkspace::default())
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
                sqrt_info: Matrix2::identity() / 0.05,
                model: SensorModel::Xy,
            }));
        }
        let fixed: Vec<Key> = (0..lms.len()).map(Key::Landmark).collect();
        let report = solve(&factors, &fixed, &mut states, &LmConfig::default());
        assert!(!report.stop.is_failure(), "{report:?}");
        assert!(
            report.chi2_after < 1e-16 && report.chi2_after < report.chi2_before,
            "{report:?}"
        );
        assert!((states.pose(0).to_vector() - truth.to_vector()).amax() < 1e-9);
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
        let report = solve(&[f], &[Key::Pose(0)], &mut states, &LmConfig::default());
        assert_eq!(report.stop, Stop::NoVariables);
        assert!((report.chi2_after - 1.0).abs() < 1e-12);
    }

    /// A pose tracked from range-bearing readings of fixed landmarks, started `offset` away
    /// from the truth; the solve and the error left.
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
        let model = SensorModel::RangeBearing;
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
        let fixed: Vec<Key> = (0..lms.len()).map(Key::Landmark).collect();
        let report = solve(&factors, &fixed, &mut states, cfg);
        (report, states.pose(0).boxminus(&truth).amax())
    }

    #[test]
    fn damping_grows_until_a_step_lowers_the_cost() {
        // From 5 m and 2 rad off, the undamped Gauss–Newton steps of the bearings overshoot
        // and raise the cost: only a larger damping gives a step that is accepted. Started
        // with no damping at all, which cannot grow by a factor, a rejected step must be
        // followed by a damped one all the same.
        for initial_damping in [1e-9, 0.0] {
            let cfg = LmConfig {
                max_iterations: 100,
                relative_cost_tolerance: 1e-14,
                step_tolerance: 1e-14,
                initial_damping,
            };
            let (report, error) = track(Pose2::new(4.0, -3.0, 2.0), &cfg);
            assert!(
                !report.stop.is_failure() && report.stop != Stop::MaxIterations,
                "{report:?}"
            );
            assert!(
                report.chi2_after < 1e-12 && error < 1e-7,
                "{initial_damping}: {report:?} {error}"
            );
        }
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
