//! What flows from a source into the estimator: one [`Step`] per pose, with the odometry
//! since the previous pose, the observations made there and, when the source knows it, the
//! true pose. The simulator and the datasets both produce a [`Source`].

use crate::geometry::Pose2;
use nalgebra::{Vector2, Vector3};

/// A landmark with its ID.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    pub id: u32,
    pub position: Vector2<f64>,
}

/// One measurement: landmark `id` seen at `z` (x/y in the sensor frame, or range and
/// bearing, as the source's sensor model says).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub id: u32,
    pub z: Vector2<f64>,
}

/// Everything the estimator receives at one step, plus the truth for evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub index: usize,
    /// Seconds of simulated (or dataset) time.
    pub time: f64,
    /// Measured motion from the previous pose, in its frame (absent at step 0 and when
    /// odometry is off).
    pub odometry: Option<Vector3<f64>>,
    /// Square root of the odometry information, when the source knows it (otherwise the
    /// experiment's `odometry.sigma` applies).
    pub odometry_sqrt_info: Option<nalgebra::Matrix3<f64>>,
    pub observations: Vec<Observation>,
    pub truth: Option<Pose2>,
}

/// A run's input: its steps and, where known, the true landmarks (the simulated world, a
/// dataset's surveyed or reference map).
#[derive(Debug, Clone, Default)]
pub struct Source {
    pub landmarks: Vec<Landmark>,
    pub steps: Vec<Step>,
}
