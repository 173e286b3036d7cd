//! A prior on one pose, `r = S (x ⊟ mean)`: the gauge that anchors the first pose.

use crate::geometry::Pose2;
use nalgebra::{Matrix3, Vector3};

/// The pose `pose` drawn towards `mean` with square-root information `sqrt_info`.
#[derive(Debug, Clone, PartialEq)]
pub struct PosePriorFactor {
    pub pose: usize,
    pub mean: Pose2,
    pub sqrt_info: Matrix3<f64>,
}

impl PosePriorFactor {
    /// The whitened residual at `x`.
    #[inline]
    pub fn residual(&self, x: &Pose2) -> Vector3<f64> {
        self.sqrt_info * x.boxminus(&self.mean)
    }

    /// The whitened Jacobian: `S` itself (the wrap in `⊟` has unit derivative away from ±π).
    #[inline]
    pub fn jacobian(&self) -> Matrix3<f64> {
        self.sqrt_info
    }
}

/// `S = diag(1/σ)` for a pose prior or odometry of standard deviations `σ`.
pub fn diagonal_sqrt_info(sigma: [f64; 3]) -> Matrix3<f64> {
    Matrix3::from_diagonal(&Vector3::new(
        1.0 / sigma[0],
        1.0 / sigma[1],
        1.0 / sigma[2],
    ))
}
