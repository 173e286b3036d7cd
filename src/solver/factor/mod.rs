//! The factors of the least-squares problem, each defined once: its whitened residual
//! `r = S (h(x) ⊟ z)` (`SᵀS = Σ⁻¹`, so `χ² = Σ ‖rᵢ‖²` needs no further weighting) and its
//! Jacobians. The solver's inner loops, the χ², the marginalisation, the map prior and the
//! batch all evaluate a factor through its kind's two functions in its own file.
//!
//! The linear prior that marginalisation leaves ([`LinearPrior`]) is not among them: it is
//! already linear, holds its information matrix, and every problem takes it beside its
//! factors.

mod linear_prior;
mod observation;
mod odometry;
mod pose_prior;

pub use linear_prior::{LinearPrior, SquareRootWorkspace};
pub use observation::ObservationFactor;
pub use odometry::OdometryFactor;
pub use pose_prior::{diagonal_sqrt_info, PosePriorFactor};

use super::states::{Key, Value};
use crate::geometry::{Heading, Pose2};
use nalgebra::{Matrix3, Vector2, Vector3};

/// A factor of a window's or a batch's objective.
#[derive(Debug, Clone, PartialEq)]
pub enum Factor {
    Observation(ObservationFactor),
    Odometry(OdometryFactor),
    PosePrior(PosePriorFactor),
}

/// Which kind of information a factor carries (for the χ² by kind).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FactorKind {
    Observation,
    Odometry,
    Gauge,
    Prior,
}

/// χ² by factor kind: one sum per kind, zero for a kind without factors.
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

    pub fn add(&mut self, kind: FactorKind, chi2: f64) {
        self.0[kind as usize] += chi2;
    }

    /// The sum over the kinds.
    pub fn total(&self) -> f64 {
        self.0.iter().sum()
    }
}

/// A factor linearised: its whitened residual and the Jacobian block of each key it touches,
/// held in the top-left corner of a 3-vector and of 3 × 3 matrices (`rows × key.dim()`).
#[derive(Debug, Clone, PartialEq)]
pub struct Linearized {
    pub rows: usize,
    pub residual: Vector3<f64>,
    pub jacobians: [Option<(Key, Matrix3<f64>)>; 2],
}

/// A pose with the sine and cosine of its heading.
fn oriented(v: Value) -> (Pose2, Heading) {
    match v {
        Value::Pose(p) => (p, Heading::of(p.theta)),
        Value::Landmark(_) => panic!("a pose key holds a landmark value"),
    }
}

fn point(v: Value) -> Vector2<f64> {
    match v {
        Value::Landmark(l) => l,
        Value::Pose(_) => panic!("a landmark key holds a pose value"),
    }
}

/// A small matrix in the top-left corner of a 3 × 3 one.
fn padded<const R: usize, const C: usize>(m: &nalgebra::SMatrix<f64, R, C>) -> Matrix3<f64> {
    let mut out = Matrix3::zeros();
    out.fixed_view_mut::<R, C>(0, 0).copy_from(m);
    out
}

impl Factor {
    /// The kind its χ² is counted under.
    pub fn kind(&self) -> FactorKind {
        match self {
            Factor::Observation(_) => FactorKind::Observation,
            Factor::Odometry(_) => FactorKind::Odometry,
            Factor::PosePrior(_) => FactorKind::Gauge,
        }
    }

    /// The states the factor touches: pose before landmark, `from` before `to`.
    pub fn keys(&self) -> [Option<Key>; 2] {
        match self {
            Factor::Observation(f) => [Some(Key::Pose(f.pose)), Some(Key::Landmark(f.landmark))],
            Factor::Odometry(f) => [Some(Key::Pose(f.from)), Some(Key::Pose(f.to))],
            Factor::PosePrior(f) => [Some(Key::Pose(f.pose)), None],
        }
    }

    /// Whether the factor touches `key`.
    pub fn touches(&self, key: Key) -> bool {
        self.keys().contains(&Some(key))
    }

    /// The residual at the values `value` gives and the Jacobians at the values `point`
    /// gives (first-estimate Jacobians: a state with a linearisation point keeps it).
    pub fn linearize(
        &self,
        value: impl Fn(Key) -> Value,
        point_of: impl Fn(Key) -> Value,
    ) -> Linearized {
        match self {
            Factor::Observation(f) => {
                let (pk, lk) = (Key::Pose(f.pose), Key::Landmark(f.landmark));
                let (p, h) = oriented(value(pk));
                let r = f.residual(&p, h, &point(value(lk)));
                let (pa, ha) = oriented(point_of(pk));
                let (jp, jl) = f.jacobians(&pa, ha, &point(point_of(lk)));
                Linearized {
                    rows: 2,
                    residual: Vector3::new(r.x, r.y, 0.0),
                    jacobians: [Some((pk, padded(&jp))), Some((lk, padded(&jl)))],
                }
            }
            Factor::Odometry(f) => {
                let (ak, bk) = (Key::Pose(f.from), Key::Pose(f.to));
                let ((a, h), (b, _)) = (oriented(value(ak)), oriented(value(bk)));
                let ((pa, ha), (pb, _)) = (oriented(point_of(ak)), oriented(point_of(bk)));
                let (ja, jb) = f.jacobians(&pa, ha, &pb);
                Linearized {
                    rows: 3,
                    residual: f.residual(&a, h, &b),
                    jacobians: [Some((ak, ja)), Some((bk, jb))],
                }
            }
            Factor::PosePrior(f) => {
                let (p, _) = oriented(value(Key::Pose(f.pose)));
                Linearized {
                    rows: 3,
                    residual: f.residual(&p),
                    jacobians: [Some((Key::Pose(f.pose), f.jacobian())), None],
                }
            }
        }
    }

    /// `‖r‖²` at the values `value` gives.
    pub fn chi2(&self, value: impl Fn(Key) -> Value) -> f64 {
        self.linearize(&value, &value).residual.norm_squared()
    }
}

/// The factors of one problem, kept elsewhere and taken in order as one list: groups of
/// them (a window's, pose by pose), then a slice (a window's gauge, or a whole problem's).
#[derive(Debug, Clone, Copy)]
pub struct FactorList<'a> {
    groups: &'a [Vec<Factor>],
    tail: &'a [Factor],
}

impl<'a> FactorList<'a> {
    pub fn new(factors: &'a [Factor]) -> Self {
        Self {
            groups: &[],
            tail: factors,
        }
    }

    /// The factors of `groups`, group after group, then `tail`.
    pub fn grouped(groups: &'a [Vec<Factor>], tail: &'a [Factor]) -> Self {
        Self { groups, tail }
    }

    /// Every factor, in order.
    pub fn iter(&self) -> impl Iterator<Item = &'a Factor> + Clone + 'a {
        self.groups.iter().flatten().chain(self.tail)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::geometry::SensorModel;
    use crate::solver::States;
    use nalgebra::Matrix2;

    pub(crate) fn states() -> States {
        let mut s = States::default();
        s.poses.insert(0, Pose2::new(0.5, -0.2, 0.7));
        s.poses.insert(1, Pose2::new(1.5, 0.3, 3.1));
        s.landmarks.insert(0, Vector2::new(2.0, 1.0));
        s
    }

    fn at(s: &States) -> impl Fn(Key) -> Value + '_ {
        move |k| s.value(k).unwrap()
    }

    /// Every Jacobian block against central differences of the residual.
    fn check_jacobians(f: &Factor, s: &States) {
        let lin = f.linearize(at(s), at(s));
        let h = 1e-6;
        for (key, jac) in lin.jacobians.iter().flatten() {
            for c in 0..key.dim() {
                let shifted = |sign: f64| {
                    let mut d = [0.0; 3];
                    d[c] = sign * h;
                    let mut moved = s.clone();
                    moved.set(*key, s.value(*key).unwrap().boxplus(&d[..key.dim()]));
                    f.linearize(at(&moved), at(&moved)).residual
                };
                let numeric = (shifted(1.0) - shifted(-1.0)) / (2.0 * h);
                for r in 0..lin.rows {
                    assert!(
                        (jac[(r, c)] - numeric[r]).abs() < 1e-6,
                        "{f:?} {key:?} ({r}, {c})"
                    );
                }
            }
            for c in key.dim()..3 {
                assert!(jac.column(c).iter().all(|&v| v == 0.0), "padding");
            }
        }
    }

    #[test]
    fn every_factors_jacobians_match_central_differences() {
        let factors = [
            Factor::Observation(ObservationFactor {
                pose: 1,
                landmark: 0,
                z: Vector2::new(0.3, -0.4),
                sqrt_info: Matrix2::new(20.0, 3.0, 0.0, 15.0),
                model: SensorModel::Xy,
            }),
            Factor::Observation(ObservationFactor {
                pose: 0,
                landmark: 0,
                z: Vector2::new(1.5, 3.1),
                sqrt_info: Matrix2::new(10.0, 0.0, 0.0, 50.0),
                model: SensorModel::RangeBearing,
            }),
            Factor::Odometry(OdometryFactor {
                from: 0,
                to: 1,
                z: Vector3::new(0.9, 0.4, 2.3),
                sqrt_info: Matrix3::new(10.0, 1.0, 0.0, 0.0, 8.0, 2.0, 0.0, 0.0, 30.0),
            }),
            Factor::PosePrior(PosePriorFactor {
                pose: 1,
                mean: Pose2::new(1.0, 0.0, -3.0),
                sqrt_info: diagonal_sqrt_info([0.1, 0.2, 0.05]),
            }),
        ];
        for f in &factors {
            check_jacobians(f, &states());
        }
    }

    #[test]
    fn jacobians_are_taken_at_the_points_and_residuals_at_the_values() {
        let f = Factor::Observation(ObservationFactor {
            pose: 1,
            landmark: 0,
            z: Vector2::new(0.3, -0.4),
            sqrt_info: Matrix2::identity(),
            model: SensorModel::Xy,
        });
        let s = states();
        let mut moved = s.clone();
        moved.poses.insert(1, Pose2::new(0.0, 0.0, 0.2));
        let now = f.linearize(|k| s.value(k).unwrap(), |k| s.value(k).unwrap());
        let fej = f.linearize(|k| s.value(k).unwrap(), |k| moved.value(k).unwrap());
        assert_eq!(now.residual, fej.residual);
        assert_ne!(now.jacobians, fej.jacobians);
    }

    #[test]
    fn whitening_scales_chi2_by_information() {
        let s = states();
        let f = |sigma: f64| {
            Factor::Observation(ObservationFactor {
                pose: 1,
                landmark: 0,
                z: Vector2::new(0.1, 0.0),
                sqrt_info: Matrix2::identity() / sigma,
                model: SensorModel::Xy,
            })
        };
        let chi2 = |f: Factor| f.chi2(|k| s.value(k).unwrap());
        assert!((chi2(f(0.05)) - 4.0 * chi2(f(0.1))).abs() < 1e-9 * chi2(f(0.05)));
    }
}
