//! Odometry between two poses: `r = S (between(a, b) ⊟ z)` with
//! `between(a, b) = (R(θₐ)ᵀ(t_b − tₐ), θ_b − θₐ)`, the motion of `b` seen from `a`:
//!
//! ```text
//! ∂/∂tₐ = [−Rₐᵀ; 0],  ∂/∂θₐ = [(∂Rₐᵀ/∂θ)(t_b − tₐ); −1],  ∂/∂t_b = [Rₐᵀ; 0],  ∂/∂θ_b = [0; 1]
//! ```

use crate::geometry::{wrap_angle, Heading, Pose2};
use nalgebra::{Matrix3, Vector3};

/// A measured motion `z` from pose `from` to pose `to`, whitened by `sqrt_info`.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryFactor {
    pub from: usize,
    pub to: usize,
    pub z: Vector3<f64>,
    pub sqrt_info: Matrix3<f64>,
}

impl OdometryFactor {
    /// The whitened residual, `a`'s heading given as its sine and cosine.
    #[inline]
    pub fn residual(&self, a: &Pose2, heading: Heading, b: &Pose2) -> Vector3<f64> {
        let d = a.between_with(heading, b);
        let e = Vector3::new(d.x - self.z.x, d.y - self.z.y, wrap_angle(d.z - self.z.z));
        self.sqrt_info * e
    }

    /// The whitened Jacobians `(S ∂between/∂a, S ∂between/∂b)` at `(a, b)`.
    #[inline]
    pub fn jacobians(
        &self,
        a: &Pose2,
        heading: Heading,
        b: &Pose2,
    ) -> (Matrix3<f64>, Matrix3<f64>) {
        let (s, c) = (heading.sin, heading.cos);
        let d = b.translation() - a.translation();
        #[rustfmt::skip]
        let ja = Matrix3::new(
            -c, -s, -s * d.x + c * d.y,
             s, -c, -c * d.x - s * d.y,
            0.0, 0.0, -1.0,
        );
        #[rustfmt::skip]
        let jb = Matrix3::new(
             c, s, 0.0,
            -s, c, 0.0,
            0.0, 0.0, 1.0,
        );
        (self.sqrt_info * ja, self.sqrt_info * jb)
    }
}
