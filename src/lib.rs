//! swslam: an experiment runner for sliding-window 2D landmark SLAM.
//!
//! A robot with pose `(x, y, θ)` observes point landmarks as `(x, y)` in its sensor frame,
//! `z = R(θ)ᵀ(l − p) + v`, `v ~ N(0, σ²I)`. The estimator tracks each new pose with a
//! front-end and refines a window of recent poses and landmarks with Levenberg–Marquardt,
//! minimising the whitened objective
//!
//! ```text
//! χ²(x) = Σ_obs ‖S (h(p, l) − z)‖² + ‖S₀ (p₀ ⊟ p̄₀)‖² + ‖r₀ + J (x ⊟ x_lin)‖²
//! ```
//!
//! (observations, the gauge prior on the first pose, and the prior left by marginalisation).
//!
//! The pipeline, one module per stage:
//! `sim` → [`estimator`] (`frontend`, `backend`) → `record` and `metrics`, wired by `runner`.

pub mod backend;
pub mod bench;
pub mod cli;
pub mod config;
pub mod dataset;
pub mod error;
pub mod estimator;
pub mod export;
pub mod frontend;
pub mod geometry;
pub mod metrics;
pub mod montecarlo;
pub mod record;
pub mod runner;
pub mod sim;
pub mod stats;

pub use error::{Error, Result};
