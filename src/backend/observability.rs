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

use crate::solver::{normal_equations_fej, Factor, Key, LinearizationPoints, Ordering, States};
use nalgebra::{DVector, SymmetricEigen};
use std::collections::BTreeSet;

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

/// The three generators at a key's value `v` (a pose `(x, y, θ)` or a landmark `(x, y)`).
fn generators(key: Key, v: &DVector<f64>) -> [DVector<f64>; 3] {
    match key {
        Key::Pose(_) => [
            DVector::from_vec(vec![1.0, 0.0, 0.0]),
            DVector::from_vec(vec![0.0, 1.0, 0.0]),
            DVector::from_vec(vec![-v[1], v[0], 1.0]),
        ],
        Key::Landmark(_) => [
            DVector::from_vec(vec![1.0, 0.0]),
            DVector::from_vec(vec![0.0, 1.0]),
            DVector::from_vec(vec![-v[1], v[0]]),
        ],
    }
}

/// [`Observability`] of the system of `factors` (which must not include the gauge prior)
/// at `states`, the Jacobians of the keys in `points` taken there (FEJ), every other
/// Jacobian at `states`, and every linear prior's generators at its own `x_lin`. `None`
/// when the system is empty or has no positive eigenvalue.
pub fn observability(
    states: &States,
    factors: &[&Factor],
    points: &LinearizationPoints,
) -> Option<Observability> {
    let ordering = Ordering::new(factors, &BTreeSet::new());
    if ordering.dim == 0 {
        return None;
    }
    let h = normal_equations_fej(states, factors, &ordering, points).to_dense();
    let h = 0.5 * (&h + h.transpose());
    let lambda_max = SymmetricEigen::new(h).eigenvalues.max();
    if lambda_max.is_nan() || lambda_max <= 0.0 {
        return None;
    }
    // ‖n‖² over every state of the system, each generator at the solver's Jacobian point.
    let at = states.with_points(points);
    let mut norm2 = [0.0; 3];
    for &key in ordering.offsets.keys() {
        for (n2, g) in norm2.iter_mut().zip(generators(key, &at.value(key))) {
            *n2 += g.norm_squared();
        }
    }
    let mut info = [0.0; 3];
    for f in factors {
        let keys = f.keys();
        let js = states.restricted(&keys).with_points(points);
        let lin = f.linearize_at(states, &js);
        // The generators at the point this factor's Jacobian was taken.
        let value = |k: Key, i: usize| match f {
            Factor::Linear(p) => p.x_lin[i].clone(),
            _ => js.value(k),
        };
        let rows = lin.residual.len();
        let mut jn = [
            DVector::zeros(rows),
            DVector::zeros(rows),
            DVector::zeros(rows),
        ];
        for (i, (k, j)) in lin.jacobians.iter().enumerate() {
            for (acc, g) in jn.iter_mut().zip(generators(*k, &value(*k, i))) {
                *acc += j * g;
            }
        }
        for (total, v) in info.iter_mut().zip(&jn) {
            *total += v.norm_squared();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Pose2, SensorModel};
    use crate::solver::{diagonal_sqrt_info3, marginalize_fej, ObservationFactor, OdometryFactor};
    use nalgebra::{Matrix2, Vector2, Vector3};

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
                    sqrt_info: diagonal_sqrt_info3([0.1, 0.1, 0.05]),
                }));
            }
        }
        (states, factors)
    }

    #[test]
    fn factors_at_one_point_have_the_rigid_motions_as_nullspace() {
        let (states, factors) = problem();
        let refs: Vec<&Factor> = factors.iter().collect();
        let none = LinearizationPoints::new();
        let o = observability(&states, &refs, &none).unwrap();
        for v in [o.translation_x, o.translation_y, o.rotation] {
            assert!(v.abs() < 1e-12, "{o:?}");
        }
        // Pose 0 marginalised where everything else is linearised: still no information
        // along any rigid motion.
        let remove: BTreeSet<Key> = [Key::Pose(0)].into_iter().collect();
        let prior_at = |at: &States| {
            let touching: Vec<&Factor> = refs
                .iter()
                .copied()
                .filter(|f| f.touches(Key::Pose(0)))
                .collect();
            Factor::Linear(marginalize_fej(at, &touching, &remove, &none).unwrap())
        };
        let rest: Vec<Factor> = factors
            .iter()
            .filter(|f| !f.touches(Key::Pose(0)))
            .cloned()
            .collect();
        let mut kept = states.clone();
        kept.poses.remove(&0);
        let with = |prior: Factor| {
            let mut all = rest.clone();
            all.push(prior);
            let refs: Vec<&Factor> = all.iter().collect();
            observability(&kept, &refs, &none).unwrap()
        };
        let o = with(prior_at(&states));
        assert!(o.rotation.abs() < 1e-12 && o.translation() < 1e-12, "{o:?}");
        // A prior whose Jacobians were taken away from its recorded linearisation point
        // (the estimate moved and was marginalised again): the rotation is observed, the
        // translation is not.
        let mut moved = states.clone();
        for p in moved.poses.values_mut() {
            p.x += 0.3;
            p.y -= 0.2;
        }
        let Factor::Linear(mut stale) = prior_at(&moved) else {
            unreachable!()
        };
        stale.x_lin = stale.keys.iter().map(|&k| states.value(k)).collect();
        let o = with(Factor::Linear(stale));
        assert!(o.rotation > 1e-6, "{o:?}");
        assert!(o.translation() < 1e-12, "{o:?}");
    }
}
