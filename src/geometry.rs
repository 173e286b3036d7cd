//! Planar geometry: poses in SE(2), the landmark observation model and its Jacobians.
//!
//! A pose is `(x, y, θ)`. States are updated with the "box-plus" `x ⊞ δ = (x + δx, y + δy,
//! wrap(θ + δθ))` and compared with the "box-minus" `a ⊟ b = (a.x − b.x, a.y − b.y,
//! wrap(a.θ − b.θ))`, which keeps heading differences in (−π, π].
//!
//! The sensor measures a landmark `l` from pose `p = (t, θ)` in the sensor frame:
//!
//! ```text
//! h(p, l) = R(θ)ᵀ (l − t)
//! ∂h/∂t = −R(θ)ᵀ,   ∂h/∂θ = (∂R(θ)ᵀ/∂θ)(l − t),   ∂h/∂l = R(θ)ᵀ
//! ```

use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};
use std::f64::consts::PI;

/// Wraps an angle into (−π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let mut w = a % (2.0 * PI);
    if w > PI {
        w -= 2.0 * PI;
    } else if w <= -PI {
        w += 2.0 * PI;
    }
    w
}

/// Rotation matrix `R(θ)` mapping sensor-frame vectors to the world frame.
pub fn rotation(theta: f64) -> Matrix2<f64> {
    rotation_of(Heading::of(theta))
}

/// [`rotation`] from the angle's sine and cosine.
pub fn rotation_of(h: Heading) -> Matrix2<f64> {
    Matrix2::new(h.cos, -h.sin, h.sin, h.cos)
}

/// A robot pose in the plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose2 {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl Pose2 {
    pub fn new(x: f64, y: f64, theta: f64) -> Self {
        Self { x, y, theta }
    }

    pub fn from_vector(v: &Vector3<f64>) -> Self {
        Self::new(v.x, v.y, v.z)
    }

    pub fn to_vector(self) -> Vector3<f64> {
        Vector3::new(self.x, self.y, self.theta)
    }

    pub fn translation(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }

    /// `self ⊞ δ`.
    pub fn boxplus(&self, d: &Vector3<f64>) -> Self {
        Self::new(self.x + d.x, self.y + d.y, wrap_angle(self.theta + d.z))
    }

    /// `self ⊟ other`.
    pub fn boxminus(&self, other: &Pose2) -> Vector3<f64> {
        Vector3::new(
            self.x - other.x,
            self.y - other.y,
            wrap_angle(self.theta - other.theta),
        )
    }

    /// Composes a motion `u = (u1, u2, u3)` given in this pose's frame:
    /// `t' = t + R(θ)(u1, u2)`, `θ' = θ + u3`.
    pub fn compose(&self, u: &Vector3<f64>) -> Self {
        let t = self.translation() + rotation(self.theta) * Vector2::new(u.x, u.y);
        Self::new(t.x, t.y, wrap_angle(self.theta + u.z))
    }

    /// The motion `u` with `self.compose(u) == other`.
    pub fn between(&self, other: &Pose2) -> Vector3<f64> {
        self.between_with(Heading::of(self.theta), other)
    }

    /// [`Self::between`] with this pose's heading given.
    pub fn between_with(&self, heading: Heading, other: &Pose2) -> Vector3<f64> {
        let d = rotation_of(heading).transpose() * (other.translation() - self.translation());
        Vector3::new(d.x, d.y, wrap_angle(other.theta - self.theta))
    }

    /// Maps a sensor-frame point to the world: `t + R(θ) z`.
    pub fn transform_point(&self, z: &Vector2<f64>) -> Vector2<f64> {
        self.translation() + rotation(self.theta) * z
    }

    pub fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.theta.is_finite()
    }
}

/// The sine and cosine of a pose's heading, computed once for the many residuals and
/// Jacobians that use them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Heading {
    pub sin: f64,
    pub cos: f64,
}

impl Heading {
    pub fn of(theta: f64) -> Self {
        let (sin, cos) = theta.sin_cos();
        Self { sin, cos }
    }
}

/// `h(p, l) = R(θ)ᵀ (l − t)`, the landmark in the sensor frame.
pub fn observe(pose: &Pose2, landmark: &Vector2<f64>) -> Vector2<f64> {
    observe_with(pose, Heading::of(pose.theta), landmark)
}

/// [`observe`] with the heading's sine and cosine given.
pub fn observe_with(pose: &Pose2, h: Heading, landmark: &Vector2<f64>) -> Vector2<f64> {
    Matrix2::new(h.cos, h.sin, -h.sin, h.cos) * (landmark - pose.translation())
}

/// Jacobians of [`observe`] with respect to the pose `(x, y, θ)` and the landmark.
#[cfg(test)]
pub fn observe_jacobians(pose: &Pose2, landmark: &Vector2<f64>) -> (Matrix2x3<f64>, Matrix2<f64>) {
    observe_jacobians_with(pose, Heading::of(pose.theta), landmark)
}

/// [`observe_jacobians`] with the heading's sine and cosine given.
pub fn observe_jacobians_with(
    pose: &Pose2,
    h: Heading,
    landmark: &Vector2<f64>,
) -> (Matrix2x3<f64>, Matrix2<f64>) {
    let (s, c) = (h.sin, h.cos);
    let rt = Matrix2::new(c, s, -s, c);
    let d = landmark - pose.translation();
    // d/dθ of Rᵀ = [[-s, c], [-c, -s]].
    let dtheta = Vector2::new(-s * d.x + c * d.y, -c * d.x - s * d.y);
    let mut jp = Matrix2x3::zeros();
    jp.fixed_view_mut::<2, 2>(0, 0).copy_from(&(-rt));
    jp.set_column(2, &dtheta);
    (jp, rt)
}

/// How a landmark is measured from a pose.
///
/// - `xy`: `z = h = R(θ)ᵀ(l − t)`, the landmark in the sensor frame.
/// - `range_bearing`: `z = (‖h‖, atan2(h_y, h_x))`, with
///   `∂(r, b)/∂h = [h_x/r, h_y/r; −h_y/r², h_x/r²]` chained with `∂h/∂(pose, l)`; bearing
///   errors are wrapped into (−π, π].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorModel {
    #[default]
    Xy,
    RangeBearing,
}

impl SensorModel {
    /// The predicted measurement.
    pub fn measure(self, pose: &Pose2, landmark: &Vector2<f64>) -> Vector2<f64> {
        self.measure_with(pose, Heading::of(pose.theta), landmark)
    }

    /// [`Self::measure`] with the heading's sine and cosine given.
    #[inline]
    pub fn measure_with(
        self,
        pose: &Pose2,
        heading: Heading,
        landmark: &Vector2<f64>,
    ) -> Vector2<f64> {
        let h = observe_with(pose, heading, landmark);
        match self {
            SensorModel::Xy => h,
            SensorModel::RangeBearing => Vector2::new(h.norm(), h.y.atan2(h.x)),
        }
    }

    /// Jacobians of [`Self::measure`] with respect to the pose and the landmark.
    pub fn jacobians(
        self,
        pose: &Pose2,
        landmark: &Vector2<f64>,
    ) -> (Matrix2x3<f64>, Matrix2<f64>) {
        self.jacobians_with(pose, Heading::of(pose.theta), landmark)
    }

    /// [`Self::jacobians`] with the heading's sine and cosine given.
    #[inline]
    pub fn jacobians_with(
        self,
        pose: &Pose2,
        heading: Heading,
        landmark: &Vector2<f64>,
    ) -> (Matrix2x3<f64>, Matrix2<f64>) {
        let (jp, jl) = observe_jacobians_with(pose, heading, landmark);
        match self {
            SensorModel::Xy => (jp, jl),
            SensorModel::RangeBearing => {
                let h = observe_with(pose, heading, landmark);
                let r2 = h.norm_squared().max(1e-18);
                let r = r2.sqrt();
                let d = Matrix2::new(h.x / r, h.y / r, -h.y / r2, h.x / r2);
                (d * jp, d * jl)
            }
        }
    }

    /// `predicted − z`, with the bearing difference wrapped.
    pub fn error(self, predicted: &Vector2<f64>, z: &Vector2<f64>) -> Vector2<f64> {
        match self {
            SensorModel::Xy => predicted - z,
            SensorModel::RangeBearing => {
                Vector2::new(predicted.x - z.x, wrap_angle(predicted.y - z.y))
            }
        }
    }

    /// The landmark position that `z` measures from `pose` (landmark initialisation).
    pub fn landmark(self, pose: &Pose2, z: &Vector2<f64>) -> Vector2<f64> {
        match self {
            SensorModel::Xy => pose.transform_point(z),
            SensorModel::RangeBearing => {
                pose.transform_point(&Vector2::new(z.x * z.y.cos(), z.x * z.y.sin()))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn wrap_angle_stays_in_half_open_interval() {
        for k in -20..=20 {
            let a = k as f64 * 0.7;
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert_relative_eq!(w.sin(), a.sin(), epsilon = 1e-12);
            assert_relative_eq!(w.cos(), a.cos(), epsilon = 1e-12);
        }
        assert_relative_eq!(wrap_angle(PI), PI);
        assert_relative_eq!(wrap_angle(-PI), PI);
    }

    #[test]
    fn compose_and_between_are_inverse() {
        let a = Pose2::new(1.0, -2.0, 2.9);
        let u = Vector3::new(0.6, 0.1, 0.4);
        let b = a.compose(&u);
        assert_relative_eq!(a.between(&b), u, epsilon = 1e-12);
        assert!(b.theta <= PI);
    }

    #[test]
    fn observation_inverts_transform_point() {
        let p = Pose2::new(3.0, 1.0, -1.2);
        let l = Vector2::new(5.0, 4.0);
        let z = observe(&p, &l);
        assert_relative_eq!(p.transform_point(&z), l, epsilon = 1e-12);
    }

    #[test]
    fn range_bearing_jacobians_match_central_differences_and_wrap() {
        let m = SensorModel::RangeBearing;
        // A landmark behind the robot: bearing near ±π, where wrapping matters.
        let p = Pose2::new(1.0, 2.0, 0.3);
        let l = p.transform_point(&Vector2::new(-2.0, 0.01));
        let (jp, jl) = m.jacobians(&p, &l);
        let z = m.measure(&p, &l);
        let h = 1e-6;
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let num = m.error(&m.measure(&p.boxplus(&d), &l), &z)
                - m.error(&m.measure(&p.boxplus(&(-d)), &l), &z);
            assert_relative_eq!(jp.column(k).into_owned(), num / (2.0 * h), epsilon = 1e-7);
        }
        for k in 0..2 {
            let mut d = Vector2::zeros();
            d[k] = h;
            let num = m.error(&m.measure(&p, &(l + d)), &z) - m.error(&m.measure(&p, &(l - d)), &z);
            assert_relative_eq!(jl.column(k).into_owned(), num / (2.0 * h), epsilon = 1e-7);
        }
        // Bearings just either side of π differ by a small wrapped error.
        let e = m.error(
            &Vector2::new(1.0, PI - 0.01),
            &Vector2::new(1.0, -PI + 0.01),
        );
        assert_relative_eq!(e.y, -0.02, epsilon = 1e-12);
        // The inverse model gives the landmark back.
        assert_relative_eq!(m.landmark(&p, &z), l, epsilon = 1e-12);
        assert_relative_eq!(
            SensorModel::Xy.landmark(&p, &SensorModel::Xy.measure(&p, &l)),
            l,
            epsilon = 1e-12
        );
    }

    #[test]
    fn observation_jacobians_match_central_differences() {
        let p = Pose2::new(0.3, -1.7, 2.6);
        let l = Vector2::new(2.1, 0.4);
        let (jp, jl) = observe_jacobians(&p, &l);
        let h = 1e-6;
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = h;
            let num = (observe(&p.boxplus(&d), &l) - observe(&p.boxplus(&(-d)), &l)) / (2.0 * h);
            assert_relative_eq!(jp.column(k).into_owned(), num, epsilon = 1e-8);
        }
        for k in 0..2 {
            let mut d = Vector2::zeros();
            d[k] = h;
            let num = (observe(&p, &(l + d)) - observe(&p, &(l - d))) / (2.0 * h);
            assert_relative_eq!(jl.column(k).into_owned(), num, epsilon = 1e-8);
        }
    }
}
