//! A landmark measured from a pose: `r = S (h(p, l) ⊟ z)`, with the sensor model's `h`
//! (x/y in the sensor frame, or range and bearing; see [`SensorModel`]).

use crate::geometry::{Heading, Pose2, SensorModel};
use nalgebra::{Matrix2, Matrix2x3, Vector2};

/// An observation of landmark state `landmark` from pose `pose`, whitened by `sqrt_info`
/// (`SᵀS = Σ⁻¹`).
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationFactor {
    pub pose: usize,
    pub landmark: usize,
    pub z: Vector2<f64>,
    pub sqrt_info: Matrix2<f64>,
    pub model: SensorModel,
}

impl ObservationFactor {
    /// The whitened residual `S (h(p, l) ⊟ z)`, the pose's heading given as its sine and
    /// cosine.
    #[inline]
    pub fn residual(
        &self,
        pose: &Pose2,
        heading: Heading,
        landmark: &Vector2<f64>,
    ) -> Vector2<f64> {
        let predicted = self.model.measure_with(pose, heading, landmark);
        self.sqrt_info * self.model.error(&predicted, &self.z)
    }

    /// The whitened Jacobians `(S ∂h/∂p, S ∂h/∂l)` at `(pose, landmark)` (the wrap of a
    /// bearing error has unit derivative).
    #[inline]
    pub fn jacobians(
        &self,
        pose: &Pose2,
        heading: Heading,
        landmark: &Vector2<f64>,
    ) -> (Matrix2x3<f64>, Matrix2<f64>) {
        let (jp, jl) = self.model.jacobians_with(pose, heading, landmark);
        (self.sqrt_info * jp, self.sqrt_info * jl)
    }
}
