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
//! It stops when an accepted step lowers the cost by less than a relative tolerance, when
//! the step is small against the state, or after a maximum number of iterations.

use super::factors::{Factor, FactorKind, Key, LinearizationPoints, States};
use super::linear::{NormalEquations, SymbolicCache};
use crate::config::LmConfig;
use crate::geometry::Pose2;
use nalgebra::Vector2;
use std::collections::{BTreeMap, BTreeSet};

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
    pub chi2_by_kind: BTreeMap<FactorKind, f64>,
    /// Linear solves performed.
    pub iterations: usize,
    pub stop: Stop,
}

/// Position of every free state in the stacked tangent vector.
///
/// Keys are ordered poses first, landmarks last; `structured` records whether the landmarks
/// can be eliminated by the Schur complement (no factor couples two of them).
#[derive(Debug, Clone, Default)]
pub struct Ordering {
    pub offsets: BTreeMap<Key, usize>,
    pub dim: usize,
    /// Dimension of the leading run of poses.
    pub pose_dim: usize,
    pub structured: bool,
}

impl Ordering {
    /// Free keys touched by `factors`, in key order (poses, then landmarks).
    pub fn new(factors: &[&Factor], fixed: &BTreeSet<Key>) -> Self {
        let mut keys: Vec<Key> = Vec::with_capacity(2 * factors.len());
        for f in factors {
            match f {
                // The common case, without the allocation of `keys()`.
                Factor::Observation(o) => {
                    keys.push(Key::Pose(o.pose));
                    keys.push(Key::Landmark(o.landmark));
                }
                _ => keys.extend(f.keys()),
            }
        }
        keys.sort_unstable();
        keys.dedup();
        keys.retain(|k| !fixed.contains(k));
        Self::from_keys(keys, factors)
    }

    /// The given keys in the given order.
    pub fn from_keys(keys: impl IntoIterator<Item = Key>, factors: &[&Factor]) -> Self {
        let mut offsets = BTreeMap::new();
        let mut dim = 0;
        let mut pose_dim = 0;
        let mut in_prefix = true;
        let mut structured = true;
        for k in keys {
            match k {
                Key::Pose(_) if in_prefix => pose_dim += 3,
                Key::Pose(_) => structured = false,
                Key::Landmark(_) => in_prefix = false,
            }
            offsets.insert(k, dim);
            dim += k.dim();
        }
        // An observation touches one landmark; only the other factors can couple two.
        structured &= factors.iter().all(|f| {
            matches!(f, Factor::Observation(_))
                || f.keys()
                    .iter()
                    .filter(|k| matches!(k, Key::Landmark(_)) && offsets.contains_key(k))
                    .count()
                    <= 1
        });
        Self {
            offsets,
            dim,
            pose_dim,
            structured,
        }
    }
}

/// χ² of all factors.
pub fn chi2(states: &States, factors: &[&Factor]) -> f64 {
    factors.iter().map(|f| f.chi2(states)).sum()
}

/// χ² by factor kind.
pub fn chi2_by_kind(states: &States, factors: &[&Factor]) -> BTreeMap<FactorKind, f64> {
    let mut out = BTreeMap::new();
    for f in factors {
        *out.entry(f.kind()).or_insert(0.0) += f.chi2(states);
    }
    out
}

/// Accumulates `H` and `g` of `factors` at `states` over the free keys of `ordering`.
pub fn normal_equations(
    states: &States,
    factors: &[&Factor],
    ordering: &Ordering,
) -> NormalEquations {
    normal_equations_fej(states, factors, ordering, &LinearizationPoints::new())
}

/// As [`normal_equations`], with the Jacobians of the keys in `points` evaluated there
/// (first-estimate Jacobians) while residuals use the current values.
pub fn normal_equations_fej(
    states: &States,
    factors: &[&Factor],
    ordering: &Ordering,
    points: &LinearizationPoints,
) -> NormalEquations {
    let mut ne = NormalEquations::new(ordering.dim, ordering.pose_dim, ordering.structured);
    for f in factors {
        if let Factor::Observation(o) = f {
            let po = ordering.offsets.get(&Key::Pose(o.pose)).copied();
            let lo = ordering.offsets.get(&Key::Landmark(o.landmark)).copied();
            if po.is_none() && lo.is_none() {
                continue;
            }
            let (pose, l) = (states.pose(o.pose), states.landmark(o.landmark));
            let r = o.residual_at(&pose, &l);
            let (jp, jl) = o.jacobians_at(
                &jacobian_pose(points, o.pose, pose),
                &jacobian_landmark(points, o.landmark, l),
            );
            ne.add_observation(po, lo, &jp, &jl, &r);
            continue;
        }
        if let Factor::Odometry(o) = f {
            let oa = ordering.offsets.get(&Key::Pose(o.from)).copied();
            let ob = ordering.offsets.get(&Key::Pose(o.to)).copied();
            if oa.is_none() && ob.is_none() {
                continue;
            }
            let (a, b) = (states.pose(o.from), states.pose(o.to));
            let r = o.residual_at(&a, &b);
            let (ja, jb) = o.whitened_jacobians_at(
                &jacobian_pose(points, o.from, a),
                &jacobian_pose(points, o.to, b),
            );
            ne.add_pose_pair(oa, ob, &ja, &jb, &r);
            continue;
        }
        // The few other factors (priors): Jacobians at the linearisation points of their own
        // keys.
        let own;
        let js = if points.is_empty() {
            states
        } else {
            own = states.restricted(&f.keys()).with_points(points);
            &own
        };
        let lin = f.linearize_at(states, js);
        let free: Vec<_> = lin
            .jacobians
            .iter()
            .filter_map(|(k, j)| ordering.offsets.get(k).map(|&o| (o, j)))
            .collect();
        for (a, &(oa, ja)) in free.iter().enumerate() {
            ne.add_gradient(oa, (ja.transpose() * &lin.residual).as_slice());
            for &(ob, jb) in &free[a..] {
                ne.add_hessian_block(oa, ob, &(ja.transpose() * jb));
            }
        }
    }
    ne
}

/// Where the Jacobians of pose `id` are evaluated: its first-estimate point if it has one,
/// else its current value.
fn jacobian_pose(points: &LinearizationPoints, id: usize, current: Pose2) -> Pose2 {
    points
        .get(&Key::Pose(id))
        .map_or(current, |v| Pose2::new(v[0], v[1], v[2]))
}

/// As [`jacobian_pose`], for landmark `id`.
fn jacobian_landmark(
    points: &LinearizationPoints,
    id: usize,
    current: Vector2<f64>,
) -> Vector2<f64> {
    points
        .get(&Key::Landmark(id))
        .map_or(current, |v| Vector2::new(v[0], v[1]))
}

fn apply_step(states: &mut States, ordering: &Ordering, delta: &[f64]) {
    for (&k, &o) in &ordering.offsets {
        states.retract(k, &delta[o..o + k.dim()]);
    }
}

fn state_norm(states: &States, ordering: &Ordering) -> f64 {
    ordering
        .offsets
        .keys()
        .map(|&k| states.value(k).norm_squared())
        .sum::<f64>()
        .sqrt()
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

/// As [`levenberg_marquardt`], with first-estimate Jacobians for the keys in `points`.
pub fn levenberg_marquardt_fej(
    states: &mut States,
    factors: &[&Factor],
    fixed: &BTreeSet<Key>,
    cfg: &LmConfig,
    points: &LinearizationPoints,
) -> SolveReport {
    let ordering = Ordering::new(factors, fixed);
    let chi2_before = chi2(states, factors);
    let finish = |states: &States, iterations: usize, stop: Stop| {
        let by_kind = chi2_by_kind(states, factors);
        SolveReport {
            chi2_before,
            chi2_after: by_kind.values().sum(),
            chi2_by_kind: by_kind,
            iterations,
            stop,
        }
    };
    if ordering.dim == 0 {
        return finish(states, 0, Stop::NoVariables);
    }
    if !chi2_before.is_finite() {
        return finish(
            states,
            0,
            Stop::Failed("the initial cost is not finite".into()),
        );
    }

    let mut ne = normal_equations_fej(states, factors, &ordering, points);
    let mut cache = SymbolicCache::default();
    let mut cost = 0.5 * chi2_before;
    let mut mu = cfg.initial_damping;
    let mut nu = 2.0;
    let mut iterations = 0;
    while iterations < cfg.max_iterations {
        iterations += 1;
        let Some(delta) = ne.solve_damped(mu, &mut cache) else {
            mu *= nu;
            nu *= 2.0;
            if !mu.is_finite() || mu > 1e30 {
                return finish(
                    states,
                    iterations,
                    Stop::Failed("the damped system is singular".into()),
                );
            }
            continue;
        };
        let step_norm = delta.norm();
        let x_norm = state_norm(states, &ordering);
        if step_norm <= cfg.step_tolerance * (x_norm + cfg.step_tolerance) {
            return finish(states, iterations, Stop::StepConverged);
        }
        let mut candidate = states.clone();
        apply_step(&mut candidate, &ordering, delta.as_slice());
        let new_cost = 0.5 * chi2(&candidate, factors);
        let d = nalgebra::DVector::from_vec(ne.damping_diagonal());
        let predicted = 0.5 * delta.dot(&(mu * delta.component_mul(&d) - ne.gradient()));
        let rho = if predicted > 0.0 {
            (cost - new_cost) / predicted
        } else {
            -1.0
        };
        if new_cost.is_finite() && rho > 0.0 {
            let decrease = cost - new_cost;
            *states = candidate;
            cost = new_cost;
            mu *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
            nu = 2.0;
            if decrease <= cfg.relative_cost_tolerance * (cost + decrease) {
                return finish(states, iterations, Stop::CostConverged);
            }
            ne = normal_equations_fej(states, factors, &ordering, points);
        } else {
            mu *= nu;
            nu *= 2.0;
            if !mu.is_finite() || mu > 1e30 {
                return finish(
                    states,
                    iterations,
                    Stop::Failed("no step lowers the cost".into()),
                );
            }
        }
    }
    finish(states, iterations, Stop::MaxIterations)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::factors::{isotropic_sqrt_info2, ObservationFactor, PosePriorFactor};
    use crate::geometry::{observe, Pose2};
    use approx::assert_relative_eq;
    use nalgebra::{Matrix3, Vector2};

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
    fn fast_paths_build_the_same_system_as_the_generic_linearisation() {
        // Observations and odometry take allocation-free paths in `normal_equations_fej`;
        // they must give the H and g of the generic `linearize_at`, with first-estimate
        // points for some keys and a fixed pose, in the Schur and the general storage.
        use crate::backend::factors::{LinearizationPoints, OdometryFactor};
        use nalgebra::{DMatrix, DVector, Vector3};
        let mut states = States::default();
        let mut factors = Vec::new();
        for i in 0..6 {
            let t = i as f64;
            states
                .poses
                .insert(i, Pose2::new(t, 0.3 * t.sin(), 0.2 * t - 0.4));
            states
                .landmarks
                .insert(i, Vector2::new(t + 0.5, 2.0 - 0.1 * t));
            if i > 0 {
                factors.push(Factor::Odometry(OdometryFactor {
                    from: i - 1,
                    to: i,
                    z: Vector3::new(1.0, 0.1, 0.15),
                    sqrt_info: Matrix3::new(10.0, 1.0, 0.0, 0.0, 12.0, 2.0, 0.0, 0.0, 30.0),
                }));
            }
            for l in [i, (i + 2) % 6] {
                factors.push(Factor::Observation(ObservationFactor {
                    pose: i,
                    landmark: l,
                    z: Vector2::new(0.4, -0.2 * t),
                    sqrt_info: isotropic_sqrt_info2(0.1),
                    model: crate::geometry::SensorModel::Xy,
                }));
            }
        }
        let mut points = LinearizationPoints::new();
        points.insert(Key::Pose(2), DVector::from_vec(vec![2.1, 0.2, 0.05]));
        points.insert(Key::Landmark(3), DVector::from_vec(vec![3.4, 1.8]));
        let fixed: BTreeSet<Key> = [Key::Pose(0)].into_iter().collect();
        let refs: Vec<&Factor> = factors.iter().collect();
        for order_landmarks_first in [false, true] {
            let ordering = if order_landmarks_first {
                // Landmarks before poses: no Schur structure, the general storage.
                let mut keys: Vec<Key> = Ordering::new(&refs, &fixed).offsets.into_keys().collect();
                keys.sort_by_key(|k| matches!(k, Key::Pose(_)));
                Ordering::from_keys(keys, &refs)
            } else {
                Ordering::new(&refs, &fixed)
            };
            assert_eq!(ordering.structured, !order_landmarks_first);
            let ne = normal_equations_fej(&states, &refs, &ordering, &points);
            let mut h = DMatrix::zeros(ordering.dim, ordering.dim);
            let mut g = DVector::zeros(ordering.dim);
            for f in &refs {
                let js = states.restricted(&f.keys()).with_points(&points);
                let lin = f.linearize_at(&states, &js);
                let mut j = DMatrix::zeros(lin.residual.len(), ordering.dim);
                for (k, jk) in &lin.jacobians {
                    if let Some(&o) = ordering.offsets.get(k) {
                        j.view_mut((0, o), (jk.nrows(), jk.ncols())).copy_from(jk);
                    }
                }
                h += j.transpose() * &j;
                g += j.transpose() * &lin.residual;
            }
            assert_relative_eq!(ne.to_dense(), h, epsilon = 1e-9);
            assert_relative_eq!(*ne.gradient(), g, epsilon = 1e-9);
        }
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
}
