//! swslam: an experiment runner for sliding-window 2D landmark SLAM.
//!
//! A robot with pose `xₖ = (tₖ, θₖ)` observes point landmarks `lⱼ` with known IDs, as
//! `h(x, l) = R(θ)ᵀ(l − t)` in its sensor frame (or as range and bearing), with Gaussian noise,
//! and may measure its motion between poses (odometry). The estimator tracks each new pose
//! with a front-end and refines recent poses and landmarks with Levenberg–Marquardt,
//! minimising the whitened objective
//!
//! ```text
//! χ²(x) = Σ_obs ‖S (h(xᵢ, lⱼ) ⊟ z)‖² + Σ_odo ‖S_u (between(xᵢ, xⱼ) ⊟ u)‖²
//!       + ‖S₀ (x₀ ⊟ x̄₀)‖² + ‖r₀ + J (x ⊟ x_lin)‖²
//! ```
//!
//! (observations, odometry, the gauge prior on the first pose, and the linear prior left by
//! marginalisation, which keeps its linearisation point `x_lin`: first-estimate Jacobians).
//! A *variant* is one configuration of that estimator: the front-end alone, the full batch,
//! or a sliding window of `W` poses whose oldest pose is dropped or marginalised.
//!
//! # Map of the crate
//!
//! ```text
//! source: simulate | dataset  ──▶  Step { odometry, observations, truth? }
//!   ──▶ Estimator = front-end (tracking, landmark initialisation)
//!                 + back-end (window | full batch), all built on the solver core
//!                   (factors, normal equations and Cholesky, LM, marginalisation)
//!   ──▶ Snapshot per step ──▶ record (Rerun)  and  metrics (errors, NEES, timing)
//! runner: experiment → source → variant → observers → RunSummary
//! graph: the measurement graph that the batch solves, datasets build and export writes
//! ```
//!
//! # Running an experiment from code
//!
//! The command line is a thin layer over this library; an experiment runs without it:
//!
//! ```
//! use swslam::{load_source, run_variant, Experiment, Snapshot, StepMetrics};
//! use std::path::Path;
//!
//! let text = r#"
//!     seed = 3
//!     [world]
//!     kind = "grid"
//!     x_range = [0.0, 10.0]
//!     y_range = [0.0, 10.0]
//!     spacing = 1.0
//!     [motion]
//!     initial_pose = [5.0, 2.0, 0.0]
//!     control = [0.5, 0.0, 0.15]
//!     steps = 30
//!     [sensor]
//!     range = 3.0
//!     min_range = 0.1
//!     noise_sigma = 0.05
//!     [frontend]
//!     tracked = 5
//!     [backend]
//!     window = 10
//!     gauge_sigma = [0.001, 0.001, 0.001]
//!     [variants]
//!     run = ["frontend_only", "window_prior"]
//! "#;
//! let mut experiment = Experiment::from_str(Path::new("circle.toml"), text)?;
//! let (source, _notes) = load_source(&mut experiment, true)?;
//! let mut rmse = Vec::new();
//! for variant in experiment.variants()? {
//!     let mut steps = 0;
//!     let summary = run_variant(&experiment, &variant, &source, &mut |_: &Snapshot, m: &StepMetrics| {
//!         assert!(m.position_error.is_some()); // simulated: every step has its truth
//!         steps += 1;
//!     });
//!     assert_eq!((summary.steps, steps), (30, 30));
//!     rmse.push(summary.online_position_rmse);
//! }
//! // The window with its prior tracks the truth more closely than the front-end alone.
//! assert!(rmse[1] < rmse[0], "{rmse:?}");
//! # Ok::<(), swslam::Error>(())
//! ```
//!
//! With the default feature `record`, the `swslam` command line writes every run as a Rerun
//! recording; without it the library builds without the Rerun SDK.

mod backend;
#[cfg(feature = "record")]
mod bench;
mod calibrate;
#[cfg(feature = "record")]
mod cli;
mod config;
mod dataset;
mod error;
mod estimator;
mod export;
mod frontend;
mod geometry;
mod graph;
mod id_map;
mod metrics;
mod montecarlo;
#[cfg(feature = "record")]
mod output;
#[cfg(feature = "record")]
mod record;
mod runner;
mod sim;
mod solver;
mod sorted_map;
mod stats;
mod step;
#[cfg(feature = "record")]
mod sweep;
mod text;

pub use backend::batch::{
    graph_chi2, solve_graph, solve_graph_incremental, BatchSolution, SolveError,
};
pub use backend::Observability;
pub use calibrate::{calibrate, CalibrateError, Calibration, Fit};
#[cfg(feature = "record")]
pub use cli::{main_with, Cli};
pub use config::{parse_value, split_values, Config, Experiment, LmConfig, Mode, Set, Variant};
pub use dataset::mrclam::{integrate_odometry, Mrclam, ROBOTS as MRCLAM_ROBOTS};
pub use dataset::source::odometry_graph;
pub use dataset::victoria::VictoriaPark;
pub use dataset::{data_dir, require_data_dir, DatasetError};
pub use error::{Error, Result};
pub use estimator::{Detail, Estimator, Event, LandmarkEstimate, PoseEstimate, Snapshot, Timing};
pub use export::{
    load_g2o, load_tum, parse_g2o, parse_tum, quaternion_to_yaw, write_g2o, write_tum,
    yaw_to_quaternion,
};
pub use geometry::{wrap_angle, Pose2, SensorModel};
pub use graph::{
    dead_reckoning, Graph, GraphError, ObservationEdge, OdometryEdge, OdometryResidual,
};
pub use metrics::{RunSummary, StepMetrics};
pub use montecarlo::{
    aggregate, is_timing, run as monte_carlo, run_metrics, runs_csv, step_stats, step_stats_of,
    summarize, summary_csv, Aggregate, Consistency, RunRecord, RunValues, Spread, StepStats,
    VariantSummary,
};
pub use runner::{
    frontend_estimates, load_source, run_variant, tracking_warning, try_run_variant, Observer,
    MOST_STEPS_LOST,
};
pub use sim::simulate;
pub use solver::{Chi2ByKind, FactorKind, SolveReport, Stop};
pub use stats::anees_bounds;
pub use step::{Landmark, Observation, Source, Step};
#[cfg(feature = "record")]
pub use sweep::{
    merge as merge_sweep, run_local as run_sweep_locally, run_shard, sweep_csv, write_plan, Axis,
    Fixed, Merged, Outcome, Plan, PlanRequest, Progress, Row as SweepRow,
};
pub use text::TextError;
