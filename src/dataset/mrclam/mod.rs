//! UTIAS Multi-Robot Cooperative Localization and Mapping dataset (MRCLAM), dataset 6.
//!
//! Five robots in a 15 m × 8 m room with 15 barcoded landmarks; Vicon ground truth for the
//! robots ([`RobotData::groundtruth`]) and the landmarks ([`Mrclam::landmarks`]), velocity
//! commands as odometry, and range/bearing detections of barcodes from a monocular camera.
//!
//! Every file is a table of blank-separated numbers (tabs and spaces mixed, CRLF endings,
//! trailing blanks) after four `#` header lines; `table.rs` reads them all. The traps of
//! the dataset, handled here:
//!
//! - the measurement files name what was seen by its **barcode**, not its subject number:
//!   it is mapped through `Barcodes.dat`;
//! - subjects 1–5 are the robots themselves: detections of them are not landmark
//!   observations and are dropped (counted in [`Dropped::other_robots`]);
//! - a few detections carry barcodes that are in no table (e.g. 43): spurious, dropped and
//!   counted in [`Dropped::unknown_barcodes`];
//! - Robot 1's ground truth ends about 128 s before its odometry and measurements do; the
//!   tables are returned as they are, so users must not assume they cover the same span.
//!
//! Times must be finite and non-decreasing within each file (the published files are);
//! anything else is reported as a malformed line.
//!
//! The files: `shared.rs` reads the tables of the whole dataset (barcodes, landmarks),
//! `robot.rs` one robot's (ground truth, velocity commands, detections), `table.rs` the
//! format they share, and `odometry.rs` integrates the velocity commands into odometry with
//! its covariance.

#[cfg(test)]
mod fixtures;
mod odometry;
mod robot;
mod shared;
mod table;

pub use odometry::integrate_odometry;

/// Subject numbers of the robots; the landmarks are the other subjects (6–20).
pub const ROBOTS: std::ops::RangeInclusive<u32> = 1..=5;

/// One row of `Barcodes.dat`: the barcode worn by a subject (robot or landmark).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Barcode {
    pub subject: u32,
    pub barcode: u32,
}

/// One row of `Landmark_Groundtruth.dat`: a landmark's position (m) measured by Vicon,
/// with the standard deviations of that measurement (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkTruth {
    pub subject: u32,
    pub x: f64,
    pub y: f64,
    pub x_std: f64,
    pub y_std: f64,
}

/// A ground-truth pose at time `t` (s): position (m) and heading (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    pub t: f64,
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

/// A velocity command issued at time `t` (s): forward speed `v` (m/s) and turn rate
/// `omega` (rad/s). It holds until the next command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocityCommand {
    pub t: f64,
    pub v: f64,
    pub omega: f64,
}

/// A landmark detection at time `t` (s): range (m) and bearing (rad) in the robot frame.
/// `subject` is the landmark's subject number (6–20), already mapped from the barcode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeBearing {
    pub t: f64,
    pub subject: u32,
    pub range: f64,
    pub bearing: f64,
}

/// Detections that are not landmark observations and were left out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Dropped {
    /// Detections of a robot (subjects 1–5).
    pub other_robots: usize,
    /// Detections whose barcode maps to no robot and no landmark with ground truth.
    pub unknown_barcodes: usize,
}

/// The three tables of one robot, in file (= time) order.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotData {
    /// Robot number, 1–5.
    pub robot: u32,
    /// Vicon poses. For robot 1 these end about 128 s before the odometry does.
    pub groundtruth: Vec<TimedPose>,
    /// Velocity commands, see [`integrate_odometry`].
    pub odometry: Vec<VelocityCommand>,
    /// Landmark detections only (robots and spurious barcodes removed).
    pub measurements: Vec<RangeBearing>,
    /// What was removed from the measurement file.
    pub dropped: Dropped,
}

/// The shared tables of the dataset: who wears which barcode, and where the landmarks are.
#[derive(Debug, Clone, PartialEq)]
pub struct Mrclam {
    pub barcodes: Vec<Barcode>,
    pub landmarks: Vec<LandmarkTruth>,
}
