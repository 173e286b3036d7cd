//! States, keys and the factors of the least-squares problem.
//!
//! Every factor returns a *whitened* residual `r = S (h(x) − z)` and its Jacobians, where
//! `S` is the square root of the information matrix (`SᵀS = Σ⁻¹`), so the objective is
//! `χ² = Σ ‖rᵢ‖²` with no further weighting.

use crate::geometry::{Heading, Pose2, SensorModel};
use crate::sorted_map::SortedMap;
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Vector2, Vector3};

/// A state variable: a pose (by step index) or a landmark (by state id).
///
/// Landmark state ids are distinct from landmark IDs: a landmark seen again after it was
/// marginalised gets a new state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Key {
    Pose(usize),
    Landmark(usize),
}

impl Key {
    /// Tangent-space dimension.
    pub fn dim(self) -> usize {
        match self {
            Key::Pose(_) => 3,
            Key::Landmark(_) => 2,
        }
    }
}

/// The values of all states of a problem.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct States {
    pub poses: SortedMap<usize, Pose2>,
    pub landmarks: SortedMap<usize, Vector2<f64>>,
}

/// Linearisation points that Jacobians must use instead of the current values.
pub type LinearizationPoints = SortedMap<Key, DVector<f64>>;

impl States {
    /// Only the given keys' states.
    pub fn restricted(&self, keys: &[Key]) -> States {
        let mut s = States::default();
        for &k in keys {
            match k {
                Key::Pose(p) => {
                    if let Some(x) = self.poses.get(&p) {
                        s.poses.insert(p, *x);
                    }
                }
                Key::Landmark(l) => {
                    if let Some(x) = self.landmarks.get(&l) {
                        s.landmarks.insert(l, *x);
                    }
                }
            }
        }
        s
    }

    /// These states with the given keys set to their linearisation points.
    pub fn with_points(&self, points: &LinearizationPoints) -> States {
        let mut s = self.clone();
        for (&k, v) in points {
            match k {
                Key::Pose(p) => {
                    if let Some(x) = s.poses.get_mut(&p) {
                        *x = Pose2::new(v[0], v[1], v[2]);
                    }
                }
                Key::Landmark(l) => {
                    if let Some(x) = s.landmarks.get_mut(&l) {
                        *x = Vector2::new(v[0], v[1]);
                    }
                }
            }
        }
        s
    }

    pub fn pose(&self, k: usize) -> Pose2 {
        self.poses[&k]
    }

    pub fn landmark(&self, k: usize) -> Vector2<f64> {
        self.landmarks[&k]
    }

    /// Sets one state from a flat value (see [`States::value`]); a key without a state is
    /// ignored.
    pub fn set_value(&mut self, key: Key, v: &DVector<f64>) {
        match key {
            Key::Pose(k) => {
                if let Some(p) = self.poses.get_mut(&k) {
                    *p = Pose2::new(v[0], v[1], v[2]);
                }
            }
            Key::Landmark(k) => {
                if let Some(l) = self.landmarks.get_mut(&k) {
                    *l = Vector2::new(v[0], v[1]);
                }
            }
        }
    }

    /// `x ⊞ δ` for one state, `delta` holding `key.dim()` values.
    pub fn retract(&mut self, key: Key, delta: &[f64]) {
        match key {
            Key::Pose(k) => {
                if let Some(p) = self.poses.get_mut(&k) {
                    *p = p.boxplus(&Vector3::new(delta[0], delta[1], delta[2]));
                }
            }
            Key::Landmark(k) => {
                if let Some(l) = self.landmarks.get_mut(&k) {
                    *l += Vector2::new(delta[0], delta[1]);
                }
            }
        }
    }

    /// The value of a state as a flat vector (pose: x, y, θ; landmark: x, y).
    pub fn value(&self, key: Key) -> DVector<f64> {
        let mut x = DVector::zeros(key.dim());
        self.value_into(key, &mut x);
        x
    }

    /// [`Self::value`] into `x` (`key.dim()` long).
    pub fn value_into(&self, key: Key, x: &mut DVector<f64>) {
        match key {
            Key::Pose(k) => x.copy_from(&self.pose(k).to_vector()),
            Key::Landmark(k) => x.copy_from(&self.landmark(k)),
        }
    }

    /// `x ⊟ x0` for one state, `x0` a flat value from [`States::value`].
    pub fn difference(&self, key: Key, x0: &DVector<f64>) -> DVector<f64> {
        let mut d = DVector::zeros(key.dim());
        self.difference_into(key, x0, d.as_mut_slice());
        d
    }

    /// [`Self::difference`] into `out` (`key.dim()` long).
    pub fn difference_into(&self, key: Key, x0: &DVector<f64>, out: &mut [f64]) {
        match key {
            Key::Pose(k) => {
                let d = self.pose(k).boxminus(&Pose2::new(x0[0], x0[1], x0[2]));
                out.copy_from_slice(d.as_slice());
            }
            Key::Landmark(k) => {
                out.copy_from_slice((self.landmark(k) - Vector2::new(x0[0], x0[1])).as_slice())
            }
        }
    }
}

/// Which kind of information a factor carries (for χ² by type).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FactorKind {
    Observation,
    Odometry,
    Gauge,
    Prior,
}

/// χ² by factor kind: one sum per kind, zero for a kind without factors. A fixed array, so
/// that a solve's report holds it without an allocation.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Chi2ByKind([f64; 4]);

impl Chi2ByKind {
    /// `chi2` for `kind` alone.
    pub fn of(kind: FactorKind, chi2: f64) -> Self {
        let mut out = Self::default();
        out.add(kind, chi2);
        out
    }

    /// The χ² of `kind`'s factors.
    pub fn get(&self, kind: FactorKind) -> f64 {
        self.0[kind as usize]
    }

    /// Adds `chi2` to `kind`'s sum.
    pub fn add(&mut self, kind: FactorKind, chi2: f64) {
        self.0[kind as usize] += chi2;
    }

    /// The sum over the kinds, in their order.
    pub fn total(&self) -> f64 {
        self.0.iter().sum()
    }
}

/// A landmark measured from a pose: `r = S (h(p, l) ⊟ z)` with the sensor model's `h`
/// (x/y in the sensor frame, or range and bearing).
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationFactor {
    pub pose: usize,
    pub landmark: usize,
    pub z: Vector2<f64>,
    pub sqrt_info: Matrix2<f64>,
    pub model: SensorModel,
}

impl ObservationFactor {
    /// Whitened residual at `(pose, l)`.
    pub fn residual_at(&self, pose: &Pose2, l: &Vector2<f64>) -> Vector2<f64> {
        self.residual_with(pose, Heading::of(pose.theta), l, None)
    }

    /// Whitened Jacobians at `(pose, l)`.
    pub fn jacobians_at(
        &self,
        pose: &Pose2,
        l: &Vector2<f64>,
    ) -> (nalgebra::Matrix2x3<f64>, Matrix2<f64>) {
        self.jacobians_with(pose, Heading::of(pose.theta), l, None)
    }

    /// `S = s I` when the square root information is isotropic: whitening is then a scalar
    /// product (the same numbers as the matrix product, whose off-diagonal terms are zeros).
    pub fn isotropic(&self) -> Option<f64> {
        let m = &self.sqrt_info;
        (m[(0, 1)] == 0.0 && m[(1, 0)] == 0.0 && m[(0, 0)] == m[(1, 1)]).then_some(m[(0, 0)])
    }

    /// [`Self::residual_at`] with the pose's heading given, and `iso` from
    /// [`Self::isotropic`] when known.
    pub fn residual_with(
        &self,
        pose: &Pose2,
        heading: Heading,
        l: &Vector2<f64>,
        iso: Option<f64>,
    ) -> Vector2<f64> {
        let e = self
            .model
            .error(&self.model.measure_with(pose, heading, l), &self.z);
        match iso {
            Some(s) => e * s,
            None => self.sqrt_info * e,
        }
    }

    /// [`Self::jacobians_at`] with the pose's heading given, and `iso` as in
    /// [`Self::residual_with`].
    pub fn jacobians_with(
        &self,
        pose: &Pose2,
        heading: Heading,
        l: &Vector2<f64>,
        iso: Option<f64>,
    ) -> (nalgebra::Matrix2x3<f64>, Matrix2<f64>) {
        let (jp, jl) = self.model.jacobians_with(pose, heading, l);
        match iso {
            Some(s) => (jp * s, jl * s),
            None => (self.sqrt_info * jp, self.sqrt_info * jl),
        }
    }
}

/// Odometry between consecutive poses: `r = S (between(xᵢ, xⱼ) ⊟ z)` with
/// `between(a, b) = (R(θₐ)ᵀ(t_b − tₐ), θ_b − θₐ)`, the motion of `b` seen from `a`.
///
/// ```text
/// ∂/∂tₐ = [−Rₐᵀ; 0],  ∂/∂θₐ = [(∂Rₐᵀ/∂θ)(t_b − tₐ); −1],  ∂/∂t_b = [Rₐᵀ; 0],  ∂/∂θ_b = [0; 1]
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryFactor {
    pub from: usize,
    pub to: usize,
    pub z: Vector3<f64>,
    pub sqrt_info: Matrix3<f64>,
}

impl OdometryFactor {
    /// Whitened residual with the poses at `a` and `b`.
    pub fn residual_at(&self, a: &Pose2, b: &Pose2) -> Vector3<f64> {
        self.residual_with(a, Heading::of(a.theta), b)
    }

    /// [`Self::residual_at`] with `a`'s heading given.
    pub fn residual_with(&self, a: &Pose2, heading: Heading, b: &Pose2) -> Vector3<f64> {
        let d = a.between_with(heading, b);
        let e = Vector3::new(
            d.x - self.z.x,
            d.y - self.z.y,
            crate::geometry::wrap_angle(d.z - self.z.z),
        );
        self.sqrt_info * e
    }

    /// Whitened Jacobians `S ∂between/∂a`, `S ∂between/∂b` at `a` and `b`.
    pub fn whitened_jacobians_at(&self, a: &Pose2, b: &Pose2) -> (Matrix3<f64>, Matrix3<f64>) {
        self.whitened_jacobians_with(a, Heading::of(a.theta), b)
    }

    /// [`Self::whitened_jacobians_at`] with `a`'s heading given.
    pub fn whitened_jacobians_with(
        &self,
        a: &Pose2,
        heading: Heading,
        b: &Pose2,
    ) -> (Matrix3<f64>, Matrix3<f64>) {
        let (ja, jb) = Self::jacobians_with(a, heading, b);
        (self.sqrt_info * ja, self.sqrt_info * jb)
    }

    /// Jacobians of `between(a, b)` with respect to `a` and `b`, with `a`'s heading given.
    pub fn jacobians_with(a: &Pose2, heading: Heading, b: &Pose2) -> (Matrix3<f64>, Matrix3<f64>) {
        let (s, c) = (heading.sin, heading.cos);
        let d = b.translation() - a.translation();
        let ja = Matrix3::new(
            -c,
            -s,
            -s * d.x + c * d.y,
            s,
            -c,
            -c * d.x - s * d.y,
            0.0,
            0.0,
            -1.0,
        );
        let jb = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
        (ja, jb)
    }
}

/// A prior on one pose: `r = S (x ⊟ mean)`. Anchors the gauge.
#[derive(Debug, Clone, PartialEq)]
pub struct PosePriorFactor {
    pub pose: usize,
    pub mean: Pose2,
    pub sqrt_info: Matrix3<f64>,
}

/// A linear factor left by marginalisation: `r = r₀ + J (x ⊟ x_lin)` over `keys`.
///
/// Its Hessian `JᵀJ` and its gradient `Jᵀ r₀` are the Schur complement's `(H_p, −b_p)`.
/// It keeps `x_lin`, its linearisation point, for the rest of its life (first-estimate
/// Jacobians), so in later solves its gradient moves to first order:
/// `b_p(x) = b_p − H_p (x ⊟ x_lin)`.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearPrior {
    pub keys: Vec<Key>,
    pub x_lin: Vec<DVector<f64>>,
    pub jacobian: DMatrix<f64>,
    pub r0: DVector<f64>,
    /// `(H, Jᵀr₀)` with `H = JᵀJ` when kept: the normal equations then take the information
    /// matrix as it is instead of multiplying the Jacobian out block by block at every
    /// iteration, which is what a prior over hundreds of landmarks needs. A marginalisation
    /// keeps the Schur complement it computed as `H` (equal to `JᵀJ` to rounding).
    pub information: Option<(DMatrix<f64>, DVector<f64>)>,
}

impl LinearPrior {
    /// Computes `(JᵀJ, Jᵀr₀)` for the normal equations, in the storage of those it held
    /// (`jt`: storage for `Jᵀ`).
    pub fn keep_information(&mut self, jt: &mut DMatrix<f64>) {
        use super::normal_equations::{reshape, reshape_vector, symmetrize};
        let (mut h, mut g) = self.information.take().unwrap_or_default();
        let j = &self.jacobian;
        reshape(jt, j.ncols(), j.nrows());
        j.transpose_to(jt);
        // The same numbers as `gemm`, without allocating; a lower triangular `J` (a map
        // prior's marginal, `L⁻¹`) at a sixth of the multiplications.
        if super::product::is_lower_triangular(j) {
            super::product::gram_of_lower_triangular_into(&mut h, jt, j);
        } else {
            super::product::product_into(&mut h, jt, j);
        }
        symmetrize(&mut h);
        reshape_vector(&mut g, j.ncols());
        g.gemv(1.0, jt, &self.r0, 0.0);
        self.information = Some((h, g));
    }

    pub fn dim(&self) -> usize {
        self.keys.iter().map(|k| k.dim()).sum()
    }

    /// Stacked `x ⊟ x_lin` over the prior's keys.
    pub fn delta(&self, states: &States) -> DVector<f64> {
        let mut d = DVector::zeros(0);
        self.delta_into(states, &mut d);
        d
    }

    /// [`Self::delta`] into `d` (in its storage when it is of the prior's dimension).
    pub fn delta_into(&self, states: &States, d: &mut DVector<f64>) {
        super::normal_equations::reshape_vector(d, self.dim());
        let mut off = 0;
        for (key, x0) in self.keys.iter().zip(&self.x_lin) {
            let n = key.dim();
            states.difference_into(*key, x0, &mut d.as_mut_slice()[off..off + n]);
            off += n;
        }
    }
}

/// A factor of the window or batch objective.
#[derive(Debug, Clone, PartialEq)]
pub enum Factor {
    Observation(ObservationFactor),
    Odometry(OdometryFactor),
    PosePrior(PosePriorFactor),
    Linear(LinearPrior),
}

/// A factor's whitened residual and its Jacobian block for each of its keys.
#[derive(Debug, Clone)]
pub struct Linearized {
    pub residual: DVector<f64>,
    pub jacobians: Vec<(Key, DMatrix<f64>)>,
}

impl Factor {
    /// The states the factor touches, in its order (pose before landmark, `from` before `to`,
    /// a linear prior's in its own).
    pub fn keys(&self) -> Vec<Key> {
        self.key_iter().collect()
    }

    /// The keys of [`Self::keys`], in the same order, without allocating.
    pub fn key_iter(&self) -> impl Iterator<Item = Key> + '_ {
        let (a, b, rest): (Option<Key>, Option<Key>, &[Key]) = match self {
            Factor::Observation(f) => (
                Some(Key::Pose(f.pose)),
                Some(Key::Landmark(f.landmark)),
                &[],
            ),
            Factor::Odometry(f) => (Some(Key::Pose(f.from)), Some(Key::Pose(f.to)), &[]),
            Factor::PosePrior(f) => (Some(Key::Pose(f.pose)), None, &[]),
            Factor::Linear(f) => (None, None, &f.keys),
        };
        a.into_iter().chain(b).chain(rest.iter().copied())
    }

    /// Whether the factor touches `key`: [`Self::key_iter`]'s keys compared in place (a
    /// search of the iterator made the window's retirement of a pose a third dearer).
    #[inline]
    pub fn touches(&self, key: Key) -> bool {
        match self {
            Factor::Observation(f) => key == Key::Pose(f.pose) || key == Key::Landmark(f.landmark),
            Factor::Odometry(f) => key == Key::Pose(f.from) || key == Key::Pose(f.to),
            Factor::PosePrior(f) => key == Key::Pose(f.pose),
            Factor::Linear(f) => f.keys.contains(&key),
        }
    }

    /// Whitened residual only.
    pub fn residual(&self, states: &States) -> DVector<f64> {
        match self {
            Factor::Observation(f) => {
                let r = f.residual_at(&states.pose(f.pose), &states.landmark(f.landmark));
                DVector::from_column_slice(r.as_slice())
            }
            Factor::Odometry(f) => {
                let r = f.residual_at(&states.pose(f.from), &states.pose(f.to));
                DVector::from_column_slice(r.as_slice())
            }
            Factor::PosePrior(f) => {
                let r = f.sqrt_info * states.pose(f.pose).boxminus(&f.mean);
                DVector::from_column_slice(r.as_slice())
            }
            Factor::Linear(f) => &f.r0 + &f.jacobian * f.delta(states),
        }
    }

    /// χ² of this factor.
    pub fn chi2(&self, states: &States) -> f64 {
        match self {
            // The common factors without the allocation of `residual`.
            Factor::Observation(f) => f
                .residual_at(&states.pose(f.pose), &states.landmark(f.landmark))
                .norm_squared(),
            Factor::Odometry(f) => f
                .residual_at(&states.pose(f.from), &states.pose(f.to))
                .norm_squared(),
            _ => self.residual(states).norm_squared(),
        }
    }

    #[cfg(test)]
    /// Whitened residual and Jacobians at `states`.
    pub fn linearize(&self, states: &States) -> Linearized {
        self.linearize_at(states, states)
    }

    /// Residual at `states`, Jacobians at `jacobian_states` (first-estimate Jacobians: the
    /// states that a prior depends on keep the prior's linearisation point).
    pub fn linearize_at(&self, states: &States, jacobian_states: &States) -> Linearized {
        let residual = self.residual(states);
        let states = jacobian_states;
        let jacobians = match self {
            Factor::Observation(f) => {
                let (jp, jl) = f.jacobians_at(&states.pose(f.pose), &states.landmark(f.landmark));
                vec![
                    (
                        Key::Pose(f.pose),
                        DMatrix::from_column_slice(2, 3, jp.as_slice()),
                    ),
                    (
                        Key::Landmark(f.landmark),
                        DMatrix::from_column_slice(2, 2, jl.as_slice()),
                    ),
                ]
            }
            Factor::Odometry(f) => {
                let (ja, jb) = f.whitened_jacobians_at(&states.pose(f.from), &states.pose(f.to));
                vec![
                    (
                        Key::Pose(f.from),
                        DMatrix::from_column_slice(3, 3, ja.as_slice()),
                    ),
                    (
                        Key::Pose(f.to),
                        DMatrix::from_column_slice(3, 3, jb.as_slice()),
                    ),
                ]
            }
            // The wrap in ⊟ has unit derivative away from ±π.
            Factor::PosePrior(f) => vec![(
                Key::Pose(f.pose),
                DMatrix::from_column_slice(3, 3, f.sqrt_info.as_slice()),
            )],
            Factor::Linear(f) => {
                let mut off = 0;
                f.keys
                    .iter()
                    .map(|&k| {
                        let block = f.jacobian.columns(off, k.dim()).into_owned();
                        off += k.dim();
                        (k, block)
                    })
                    .collect()
            }
        };
        Linearized {
            residual,
            jacobians,
        }
    }
}

#[cfg(test)]
/// Square root of the information of an isotropic Gaussian: `S = I/σ`.
pub fn isotropic_sqrt_info2(sigma: f64) -> Matrix2<f64> {
    Matrix2::identity() / sigma
}

/// `S = diag(1/σ)` for a pose prior.
pub fn diagonal_sqrt_info3(sigma: [f64; 3]) -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(
        1.0 / sigma[0],
        1.0 / sigma[1],
        1.0 / sigma[2],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn keys_come_in_the_factors_order() {
        let factors = [
            Factor::Observation(ObservationFactor {
                pose: 4,
                landmark: 9,
                z: Vector2::new(1.0, 0.5),
                sqrt_info: isotropic_sqrt_info2(0.1),
                model: crate::geometry::SensorModel::Xy,
            }),
            Factor::Odometry(OdometryFactor {
                from: 3,
                to: 4,
                z: Vector3::new(1.0, 0.0, 0.1),
                sqrt_info: Matrix3::identity(),
            }),
            Factor::PosePrior(PosePriorFactor {
                pose: 2,
                mean: Pose2::new(0.0, 0.0, 0.0),
                sqrt_info: Matrix3::identity(),
            }),
            Factor::Linear(LinearPrior {
                keys: vec![Key::Pose(5), Key::Landmark(1), Key::Landmark(0)],
                x_lin: vec![DVector::zeros(3), DVector::zeros(2), DVector::zeros(2)],
                jacobian: DMatrix::identity(7, 7),
                r0: DVector::zeros(7),
                information: None,
            }),
        ];
        let expected = [
            vec![Key::Pose(4), Key::Landmark(9)],
            vec![Key::Pose(3), Key::Pose(4)],
            vec![Key::Pose(2)],
            vec![Key::Pose(5), Key::Landmark(1), Key::Landmark(0)],
        ];
        for (f, keys) in factors.iter().zip(expected) {
            assert_eq!(f.key_iter().collect::<Vec<_>>(), keys);
            assert_eq!(f.keys(), keys);
        }
    }

    fn states() -> States {
        let mut s = States::default();
        s.poses.insert(0, Pose2::new(0.5, -0.2, 0.7));
        s.poses.insert(1, Pose2::new(1.5, 0.3, 3.1));
        s.landmarks.insert(0, Vector2::new(2.0, 1.0));
        s
    }

    /// Compares every Jacobian block with central differences of the residual.
    fn check_jacobians(f: &Factor, s: &States) {
        let lin = f.linearize(s);
        let h = 1e-6;
        for (key, jac) in &lin.jacobians {
            for c in 0..key.dim() {
                let mut delta = vec![0.0; key.dim()];
                delta[c] = h;
                let mut plus = s.clone();
                plus.retract(*key, &delta);
                delta[c] = -h;
                let mut minus = s.clone();
                minus.retract(*key, &delta);
                let num = (f.residual(&plus) - f.residual(&minus)) / (2.0 * h);
                assert_relative_eq!(jac.column(c).into_owned(), num, epsilon = 1e-6);
            }
        }
    }

    #[test]
    fn observation_jacobians_match_central_differences() {
        let f = Factor::Observation(ObservationFactor {
            pose: 1,
            landmark: 0,
            z: Vector2::new(0.3, -0.4),
            sqrt_info: Matrix2::new(20.0, 3.0, 0.0, 15.0),
            model: SensorModel::Xy,
        });
        check_jacobians(&f, &states());
    }

    #[test]
    fn odometry_jacobians_match_central_differences() {
        let f = Factor::Odometry(OdometryFactor {
            from: 0,
            to: 1,
            z: Vector3::new(0.9, 0.4, 2.3),
            sqrt_info: Matrix3::new(10.0, 1.0, 0.0, 0.0, 8.0, 2.0, 0.0, 0.0, 30.0),
        });
        check_jacobians(&f, &states());
    }

    #[test]
    fn range_bearing_observation_jacobians_match_central_differences() {
        let f = Factor::Observation(ObservationFactor {
            pose: 0,
            landmark: 0,
            z: Vector2::new(1.5, 3.1),
            sqrt_info: Matrix2::new(10.0, 0.0, 0.0, 50.0),
            model: SensorModel::RangeBearing,
        });
        check_jacobians(&f, &states());
    }

    #[test]
    fn pose_prior_jacobian_matches_central_differences() {
        let f = Factor::PosePrior(PosePriorFactor {
            pose: 1,
            mean: Pose2::new(1.0, 0.0, -3.0),
            sqrt_info: diagonal_sqrt_info3([0.1, 0.2, 0.05]),
        });
        check_jacobians(&f, &states());
    }

    #[test]
    fn linear_prior_jacobian_matches_central_differences() {
        let s = states();
        let keys = vec![Key::Pose(1), Key::Landmark(0)];
        let x_lin = vec![
            DVector::from_vec(vec![1.4, 0.2, -3.1]),
            DVector::from_vec(vec![2.1, 0.9]),
        ];
        let jacobian = DMatrix::from_fn(5, 5, |i, j| ((i * 5 + j) as f64 * 0.37).sin());
        let r0 = DVector::from_vec(vec![0.1, -0.2, 0.3, 0.0, 0.5]);
        let f = Factor::Linear(LinearPrior {
            information: None,
            keys,
            x_lin,
            jacobian,
            r0,
        });
        check_jacobians(&f, &s);
        // The heading difference wraps: 3.1 − (−3.1) is −0.083, not 6.2.
        let d = match &f {
            Factor::Linear(p) => p.delta(&s),
            _ => unreachable!(),
        };
        assert!(d[2].abs() < 0.1, "{d}");
    }

    #[test]
    fn whitening_scales_chi2_by_information() {
        let mut s = states();
        s.landmarks.insert(0, Vector2::new(1.5, 0.3));
        let f = |sigma: f64| {
            Factor::Observation(ObservationFactor {
                pose: 1,
                landmark: 0,
                z: Vector2::new(0.1, 0.0),
                sqrt_info: isotropic_sqrt_info2(sigma),
                model: SensorModel::Xy,
            })
        };
        assert_relative_eq!(f(0.05).chi2(&s), f(0.1).chi2(&s) * 4.0, epsilon = 1e-12);
        assert_relative_eq!(f(0.1).chi2(&s), 1.0, epsilon = 1e-12);
    }
}
