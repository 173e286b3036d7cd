//! How much information a window's linearised system holds along the directions that the
//! measurements cannot see: the observability diagnostic of first-estimate Jacobians.
//!
//! Observations `R(θ)ᵀ(l − t)` (or range and bearing) and odometry `between(xᵢ, xⱼ)` are
//! unchanged when the whole world moves rigidly, so without the gauge prior the true problem
//! has a 3-dimensional nullspace. In the additive tangent coordinates of the states
//! (`x ⊞ δ = x + δ`), its generators at a point are
//!
//! ```text
//!             pose (x, y, θ)    landmark (x, y)
//! n_x       = (1, 0, 0)         (1, 0)
//! n_y       = (0, 1, 0)         (0, 1)
//! n_θ       = (−y, x, 1)        (−y, x)          (rotation about the origin)
//! ```
//!
//! Every factor's whitened Jacobian `Jᵢ`, taken at the point `x̂ᵢ` its key values were
//! linearised at, annihilates the generators evaluated at that same point: `Jᵢ n(x̂ᵢ) = 0`.
//! A marginalisation prior made from such factors inherits the property at its own
//! linearisation point `x_lin`. The information of the system along a generator is
//!
//! ```text
//! I(n) = Σᵢ ‖Jᵢ n(x̂ᵢ)‖² / (‖n‖² λ_max(H)),      H = Σᵢ JᵢᵀJᵢ (the solver's system)
//! ```
//!
//! with `x̂ᵢ` the solver's Jacobian point for each factor (the first estimates of the prior's
//! keys under FEJ, the current estimate otherwise) and, for a prior, its own `x_lin`. With
//! FEJ every state has one linearisation point shared by all factors and the prior, so `I`
//! is zero to rounding. Without FEJ a state's factors and its prior were linearised at
//! different estimates, the generators no longer agree, and `I(n_θ) > 0`: information along
//! the global rotation that no measurement provides (Huang, Mourikis, Roumeliotis 2010).
//! Translation is linear in the states, so its generator is the same everywhere and stays
//! unobservable in both schemes.

use crate::solver::dense::{symmetric_eigenvalues, Stack};
use crate::solver::{
    linearize, FactorList, FactorProblem, Key, LinearPrior, LinearizationPoints, SolverWorkspace,
    States, Value,
};
use nalgebra::{DMatrix, DVector, Vector3};

/// Information along the unobservable directions, each as a fraction of the largest
/// eigenvalue of the system (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observability {
    pub translation_x: f64,
    pub translation_y: f64,
    /// Rotation about the origin.
    pub rotation: f64,
    /// `n_θᵀ H n_θ` itself, for `n_θ` the rotation of the whole window by one radian: the
    /// information (rad⁻²) the system holds about the global rotation. `1/√` of it is the
    /// standard deviation of an equivalent direct measurement of that rotation.
    pub rotation_information: f64,
}

impl Observability {
    /// The larger of the two translation ratios.
    pub fn translation(&self) -> f64 {
        self.translation_x.max(self.translation_y)
    }
}

/// The three generators at a state's value `v`, each padded to three entries (a landmark's
/// third is zero).
fn generators(v: &Value) -> [Vector3<f64>; 3] {
    let [x, y, _] = v.coordinates();
    match v {
        Value::Pose(_) => [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(-y, x, 1.0),
        ],
        Value::Landmark(_) => [
            Vector3::new(1.0, 0.0, 0.0),
            Vector3::new(0.0, 1.0, 0.0),
            Vector3::new(-y, x, 0.0),
        ],
    }
}

/// [`Observability`] of the system of `factors` (which must not include the gauge prior) and
/// `prior` at `states`, the Jacobians of the keys in `points` taken there (FEJ), every other
/// Jacobian at `states`, and the prior's generators at its own `x_lin`. `None` when the system
/// is empty or has no positive eigenvalue.
pub fn observability(
    states: &States,
    factors: FactorList<'_>,
    prior: Option<&LinearPrior>,
    points: &LinearizationPoints,
) -> Option<Observability> {
    let p = FactorProblem {
        factors,
        prior,
        fixed: &[],
        points,
        eliminate: false,
    };
    let mut ws = SolverWorkspace::default();
    if !linearize(&p, states, &mut ws) {
        return None;
    }
    let mut h = DMatrix::zeros(0, 0);
    ws.normal_equations.to_dense_into(&mut h);
    let mut eigenvalues = DVector::zeros(0);
    if !symmetric_eigenvalues(&h, &mut eigenvalues, &mut Stack::default()) {
        return None;
    }
    let lambda_max = eigenvalues.max();
    if lambda_max.is_nan() || lambda_max <= 0.0 {
        return None;
    }
    let point = |k: Key| states.jacobian_point(k, points).expect("a factor's state");
    // ‖n‖² over every free state, each generator at the solver's Jacobian point.
    let mut norm2 = [0.0; 3];
    let free = factors
        .iter()
        .flat_map(|f| f.keys())
        .flatten()
        .chain(prior.into_iter().flat_map(|p| p.keys.iter().copied()));
    let mut keys: Vec<Key> = free.collect();
    keys.sort_unstable();
    keys.dedup();
    for &k in &keys {
        for (n2, g) in norm2.iter_mut().zip(generators(&point(k))) {
            *n2 += g.rows(0, k.dim()).norm_squared();
        }
    }
    let mut info = factor_information(states, factors, &point);
    if let Some(p) = prior {
        for (i, v) in prior_information(p).into_iter().enumerate() {
            info[i] += v;
        }
    }
    let ratio = |i: usize| info[i] / (norm2[i] * lambda_max);
    Some(Observability {
        translation_x: ratio(0),
        translation_y: ratio(1),
        rotation: ratio(2),
        rotation_information: info[2],
    })
}

/// `Σᵢ ‖Jᵢ n(x̂ᵢ)‖²` over the factors, each generator at the point its Jacobian was taken.
fn factor_information(
    states: &States,
    factors: FactorList<'_>,
    point: &dyn Fn(Key) -> Value,
) -> [f64; 3] {
    let value = |k: Key| states.value(k).expect("a factor's state");
    let mut info = [0.0; 3];
    for f in factors.iter() {
        let lin = f.linearize(value, point);
        let mut jn = [Vector3::zeros(); 3];
        for (k, j) in lin.jacobians.iter().flatten() {
            for (acc, g) in jn.iter_mut().zip(generators(&point(*k))) {
                let padded = Vector3::new(g[0], g[1], if k.dim() == 3 { g[2] } else { 0.0 });
                *acc += j * padded;
            }
        }
        for (total, v) in info.iter_mut().zip(&jn) {
            *total += v.rows(0, lin.rows).norm_squared();
        }
    }
    info
}

/// `‖J n(x_lin)‖²` of a linear prior, its generators at its own linearisation point.
fn prior_information(p: &LinearPrior) -> [f64; 3] {
    let mut info = [0.0; 3];
    for (i, total) in info.iter_mut().enumerate() {
        let mut n = DVector::zeros(p.dim());
        let mut o = 0;
        for (k, x) in p.keys.iter().zip(&p.x_lin) {
            n.rows_mut(o, k.dim())
                .copy_from(&generators(x)[i].rows(0, k.dim()));
            o += k.dim();
        }
        *total = (&p.jacobian * n).norm_squared();
    }
    info
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Pose2, SensorModel};
    use crate::solver::{
        diagonal_sqrt_info, marginalize, Factor, MarginalWorkspace, ObservationFactor,
        OdometryFactor,
    };
    use nalgebra::{Matrix2, Vector2};

    /// Three poses observing four landmarks, with odometry.
    fn problem() -> (States, Vec<Factor>) {
        let mut states = States::default();
        for k in 0..3 {
            let t = k as f64;
            states
                .poses
                .insert(k, Pose2::new(2.0 + t, 1.0 + 0.5 * t, 0.3 * t));
        }
        for l in 0..4 {
            let t = l as f64;
            states
                .landmarks
                .insert(l, Vector2::new(1.0 + 1.5 * t, 4.0 - t));
        }
        let mut factors = Vec::new();
        for k in 0..3 {
            for l in 0..4 {
                factors.push(Factor::Observation(ObservationFactor {
                    pose: k,
                    landmark: l,
                    z: Vector2::new(0.1, -0.2),
                    sqrt_info: Matrix2::identity() * 10.0,
                    model: SensorModel::RangeBearing,
                }));
            }
            if k > 0 {
                factors.push(Factor::Odometry(OdometryFactor {
                    from: k - 1,
                    to: k,
                    z: Vector3::new(1.0, 0.0, 0.3),
                    sqrt_info: diagonal_sqrt_info([0.1, 0.1, 0.05]),
                }));
            }
        }
        (states, factors)
    }

    #[test]
    fn factors_at_one_point_have_the_rigid_motions_as_nullspace() {
        let (states, factors) = problem();
        let none = LinearizationPoints::new();
        let o = observability(&states, FactorList::new(&factors), None, &none).unwrap();
        for v in [o.translation_x, o.translation_y, o.rotation] {
            assert!(v.abs() < 1e-12, "{o:?}");
        }
        // Pose 0 marginalised where everything else is linearised: still no information
        // along any rigid motion.
        let touching: Vec<Factor> = factors
            .iter()
            .filter(|f| f.touches(Key::Pose(0)))
            .cloned()
            .collect();
        let prior_at = |at: &States| {
            let p = FactorProblem {
                factors: FactorList::new(&touching),
                prior: None,
                fixed: &[],
                points: &none,
                eliminate: false,
            };
            let mut prior = LinearPrior::default();
            assert!(marginalize(
                &p,
                at,
                &[Key::Pose(0)],
                &mut MarginalWorkspace::default(),
                &mut prior
            ));
            prior
        };
        let rest: Vec<Factor> = factors
            .iter()
            .filter(|f| !f.touches(Key::Pose(0)))
            .cloned()
            .collect();
        let mut kept = states.clone();
        kept.poses.remove(&0);
        let with = |prior: &LinearPrior| {
            observability(&kept, FactorList::new(&rest), Some(prior), &none).unwrap()
        };
        let o = with(&prior_at(&states));
        assert!(o.rotation.abs() < 1e-12 && o.translation() < 1e-12, "{o:?}");
        // A prior whose Jacobians were taken away from its recorded linearisation point
        // (the estimate moved and was marginalised again): the rotation is observed, the
        // translation is not.
        let mut moved = states.clone();
        for p in moved.poses.values_mut() {
            p.x += 0.3;
            p.y -= 0.2;
        }
        let mut stale = prior_at(&moved);
        stale.x_lin = stale
            .keys
            .iter()
            .map(|&k| states.value(k).unwrap())
            .collect();
        let o = with(&stale);
        assert!(o.rotation > 1e-6, "{o:?}");
        assert!(o.translation() < 1e-12, "{o:?}");
    }
}
