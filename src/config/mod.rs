//! Experiment files: the TOML schema and its defaults ([`Config`]), loading
//! ([`Experiment`]), command-line overrides of any key (`--set KEY=VALUE`) and validation.
//!
//! Every number of an experiment lives here, never in code. Unknown keys are errors; so are
//! values that parse but make no sense (negative noise, a window shorter than 2, NaN), and
//! each error names the key and the reason.

mod experiment;
mod overrides;
#[cfg(test)]
mod reference;
mod validate;

pub use crate::geometry::SensorModel;
pub use experiment::Experiment;
/// For the sweep's labels and tables.
#[cfg(feature = "record")]
pub use overrides::{describe_sets, display_value};
pub use overrides::{parse_value, split_values, Set};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Seed of the measurement noise; every variant of a run sees the same draws.
    pub seed: u64,
    #[serde(default)]
    pub world: WorldConfig,
    #[serde(default)]
    pub motion: MotionConfig,
    pub sensor: SensorConfig,
    pub frontend: FrontendConfig,
    pub backend: BackendConfig,
    pub variants: VariantsConfig,
    #[serde(default)]
    pub odometry: OdometryConfig,
    /// A real dataset as the source of steps, instead of the simulator (`[world]` and the
    /// motion model are then unused).
    pub dataset: Option<DatasetConfig>,
    #[serde(default)]
    pub metrics: MetricsConfig,
    #[serde(default)]
    pub output: OutputConfig,
}

/// Odometry between consecutive poses: measured motion `u + w + v`, `v ~ N(0, diag(σ²))`,
/// used to predict the front-end's initial pose and as factors in the back-end.
#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct OdometryConfig {
    pub enabled: bool,
    /// Standard deviations `[x, y, θ]` of the odometry measurement (and its factor).
    #[serde(default)]
    pub sigma: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DatasetKind {
    /// Victoria Park in iSAM's text format (x/y observations, odometry, no ground truth).
    VictoriaPark,
    /// UTIAS MRCLAM dataset 6 (range-bearing, velocity commands, Vicon ground truth).
    Mrclam,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    pub kind: DatasetKind,
    /// Folder holding `victoria_park/` and `mrclam6/` (default: `SWSLAM_DATA_DIR`, else
    /// `../shared/datasets`).
    pub dir: Option<PathBuf>,
    /// MRCLAM robot, 1 to 5.
    #[serde(default = "default_robot")]
    pub robot: u32,
    /// Use only the first steps.
    pub max_steps: Option<usize>,
    /// MRCLAM: standard deviations of the commanded speed (m/s) and turn rate (rad/s).
    #[serde(default = "default_sigma_v")]
    pub sigma_v: f64,
    #[serde(default = "default_sigma_omega")]
    pub sigma_omega: f64,
}

fn default_robot() -> u32 {
    1
}
fn default_sigma_v() -> f64 {
    0.05
}
fn default_sigma_omega() -> f64 {
    0.1
}

/// Evaluation settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MetricsConfig {
    /// Step delta of the relative pose error.
    pub rpe_delta: usize,
    /// Measure, at every step of a window with a prior, the information of its system along
    /// the unobservable global translation and rotation (`metrics/observability/*` in the
    /// recordings). Costs one more marginalisation and an eigenvalue problem per step, so it
    /// is off unless asked for.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub observability: bool,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self {
            rpe_delta: 10,
            observability: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    #[default]
    /// Landmarks on a regular grid; the landmark at grid index (i, j) has ID `i * ny + j`.
    Grid,
    /// Uniformly random landmarks over the area with a given density.
    Random,
    /// Landmarks from a CSV file of `id,x,y` lines.
    Csv,
}

#[derive(Debug, Clone, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    pub kind: WorldKind,
    /// `[min, max]` along x, metres (grid and random).
    pub x_range: Option<[f64; 2]>,
    /// `[min, max]` along y, metres (grid and random).
    pub y_range: Option<[f64; 2]>,
    /// Grid spacing, metres.
    pub spacing: Option<f64>,
    /// Random world: landmarks per square metre.
    pub density: Option<f64>,
    /// Random world: its own seed (default: the run's seed, so Monte Carlo varies worlds).
    pub seed: Option<u64>,
    /// CSV world: the file, relative to the experiment file.
    pub file: Option<PathBuf>,
    /// CSV world: the landmarks read from `file` at load time.
    #[serde(skip)]
    pub loaded: Vec<(u32, [f64; 2])>,
}

/// The shape of the commanded trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum TrajectoryKind {
    /// The constant control every step.
    #[default]
    Circle,
    /// The constant control, turning the other way after every full turn.
    FigureEight,
    /// Drive at `control[0]` per step towards each waypoint in turn, turning at most
    /// `|control[2]|` per step; the list repeats.
    Waypoints,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotionConfig {
    /// Initial pose `[x, y, θ]`, known to the estimator.
    pub initial_pose: [f64; 3],
    /// Control per step `[u1, u2, u3]`: translation in the robot frame, then rotation (rad).
    pub control: [f64; 3],
    /// Number of poses, including the initial one (step 0).
    pub steps: usize,
    /// Simulated seconds between steps (the `time` timeline).
    #[serde(default = "default_dt")]
    pub dt: f64,
    #[serde(default)]
    pub trajectory: TrajectoryKind,
    /// Waypoints `[x, y]` for `trajectory = "waypoints"`.
    #[serde(default)]
    pub waypoints: Vec<[f64; 2]>,
    /// Standard deviations `[u1, u2, u3]` of the noise on the executed control (process noise).
    #[serde(default)]
    pub noise_sigma: [f64; 3],
}

fn default_dt() -> f64 {
    1.0
}

impl Default for MotionConfig {
    /// Used by dataset experiments, whose motion comes from the data.
    fn default() -> Self {
        Self {
            initial_pose: [0.0; 3],
            control: [0.0; 3],
            steps: 1,
            dt: default_dt(),
            trajectory: TrajectoryKind::Circle,
            waypoints: Vec::new(),
            noise_sigma: [0.0; 3],
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Landmarks farther than this are not observed, metres.
    pub range: f64,
    /// Landmarks closer than this are not observed, metres.
    pub min_range: f64,
    /// What is measured: `xy` (the landmark in the sensor frame) or `range_bearing`.
    #[serde(default)]
    pub model: SensorModel,
    /// `xy`: standard deviation of each measured coordinate, metres.
    #[serde(default)]
    pub noise_sigma: f64,
    /// `range_bearing`: standard deviations of range (m) and bearing (rad).
    #[serde(default)]
    pub range_sigma: f64,
    #[serde(default)]
    pub bearing_sigma: f64,
    /// Full field of view centred on the heading, radians (default: all around).
    #[serde(default = "default_fov")]
    pub fov: f64,
    /// Probability that a visible landmark is not detected.
    #[serde(default)]
    pub p_miss: f64,
}

impl SensorConfig {
    /// Square root of the measurement information.
    pub fn sqrt_info(&self) -> nalgebra::Matrix2<f64> {
        match self.model {
            SensorModel::Xy => nalgebra::Matrix2::identity() / self.noise_sigma,
            SensorModel::RangeBearing => {
                nalgebra::Matrix2::new(1.0 / self.range_sigma, 0.0, 0.0, 1.0 / self.bearing_sigma)
            }
        }
    }

    /// Standard deviations of the two measured components.
    pub fn sigmas(&self) -> [f64; 2] {
        match self.model {
            SensorModel::Xy => [self.noise_sigma; 2],
            SensorModel::RangeBearing => [self.range_sigma, self.bearing_sigma],
        }
    }
}

fn default_fov() -> f64 {
    2.0 * std::f64::consts::PI
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontendConfig {
    /// Number of landmarks (seen by the previous frame and in the map) used to track a pose.
    pub tracked: usize,
    /// With fewer tracked landmarks than this the step is a tracking loss.
    #[serde(default = "default_min_tracked")]
    pub min_tracked: usize,
    #[serde(default)]
    pub lm: LmConfig,
}

fn default_min_tracked() -> usize {
    2
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackendConfig {
    /// Number of poses in the sliding window.
    pub window: usize,
    /// Map budget of the map-keeping windows: at most this many landmarks in the state;
    /// beyond it the landmarks unseen longest are marginalised (default: the whole map).
    #[serde(default)]
    pub max_landmarks: Option<usize>,
    /// Standard deviations `[x, y, θ]` of the prior that anchors the first pose (the gauge).
    pub gauge_sigma: [f64; 3],
    #[serde(default)]
    pub lm: LmConfig,
}

/// Levenberg–Marquardt settings. A key the table leaves out takes its default, as the
/// whole table does when it is left out.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LmConfig {
    pub max_iterations: usize,
    /// Stop when the cost decreases by less than this fraction, or when a rejected step
    /// was predicted to decrease it by less.
    pub relative_cost_tolerance: f64,
    /// Stop when the step norm is below this fraction of the state norm.
    pub step_tolerance: f64,
    /// Initial damping μ of `(H + μ diag(H)) δ = −g`.
    pub initial_damping: f64,
}

impl Default for LmConfig {
    fn default() -> Self {
        Self {
            max_iterations: 20,
            relative_cost_tolerance: 1e-8,
            step_tolerance: 1e-10,
            initial_damping: 1e-6,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantsConfig {
    /// Variants to run, in order: built-in names or names defined in `[variants.define]`.
    pub run: Vec<String>,
    /// Extra variants: a name mapped to an estimator configuration.
    #[serde(default)]
    pub define: BTreeMap<String, VariantDef>,
}

/// How a variant configures the estimator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Front-end only, no back-end.
    FrontendOnly,
    /// Every step re-optimises all states.
    FullBatch,
    /// Sliding window; information of dropped states is discarded.
    WindowNoPrior,
    /// Sliding window; dropped states are marginalised into a prior.
    WindowPrior,
    /// As `window_prior`, but the prior is re-linearised at the current estimate before
    /// every solve (no first-estimate Jacobians): the classic inconsistent scheme.
    WindowPriorNofej,
    /// Sliding window that keeps its map: only poses are marginalised, landmarks stay (up to
    /// `max_landmarks`), so revisits close loops.
    WindowMap,
    /// As `window_map`, every Jacobian at the current estimate (no FEJ).
    WindowMapNofej,
}

impl Mode {
    pub const ALL: [Mode; 7] = [
        Mode::FrontendOnly,
        Mode::FullBatch,
        Mode::WindowNoPrior,
        Mode::WindowPrior,
        Mode::WindowPriorNofej,
        Mode::WindowMap,
        Mode::WindowMapNofej,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mode::FrontendOnly => "frontend_only",
            Mode::FullBatch => "full_batch",
            Mode::WindowNoPrior => "window_no_prior",
            Mode::WindowPrior => "window_prior",
            Mode::WindowPriorNofej => "window_prior_nofej",
            Mode::WindowMap => "window_map",
            Mode::WindowMapNofej => "window_map_nofej",
        }
    }

    /// Whether the mode keeps its map (and so has a map budget).
    pub fn keeps_map(self) -> bool {
        matches!(self, Mode::WindowMap | Mode::WindowMapNofej)
    }
}

/// Which landmarks leave a window together with its oldest pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Retire {
    /// Every landmark the pose anchors (first observed). Required with a prior, whose
    /// marginalisation keeps their information.
    Anchored,
    /// Only anchored landmarks that no remaining pose observes (the default without a prior).
    Unobserved,
}

impl Mode {
    /// How the mode retires landmarks unless a variant says otherwise.
    pub fn default_retire(self) -> Retire {
        match self {
            Mode::WindowNoPrior => Retire::Unobserved,
            _ => Retire::Anchored,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VariantDef {
    pub mode: Mode,
    /// Overrides `backend.window` for this variant.
    pub window: Option<usize>,
    /// Overrides which landmarks leave with the oldest pose (`window_no_prior` only).
    pub retire: Option<Retire>,
    /// Overrides `backend.max_landmarks` (map-keeping modes only).
    pub max_landmarks: Option<usize>,
    /// Overrides `backend.lm.max_iterations`: a budget of LM iterations (damped solves) per
    /// step for the back-end (back-end modes only).
    pub max_iterations: Option<usize>,
    /// Overrides `backend.lm.initial_damping` (back-end modes only; 0 or more): 0 makes the
    /// first iteration an undamped Gauss–Newton step.
    pub initial_damping: Option<f64>,
    /// Where the window's marginal covariances come from (`window_prior` and
    /// `window_prior_nofej` only; default [`CovarianceFrom::Final`]).
    pub covariance: Option<CovarianceFrom>,
}

/// Where a window's marginal covariances (its NEES and ellipses) come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CovarianceFrom {
    /// The problem the marginalisation leaves, relinearised at the step's solution and
    /// factorised for the purpose.
    Final,
    /// The solve's last linearisation, at the values it linearised (with one iteration per
    /// step, those the step started from), before the marginalisation, factorised undamped:
    /// no linearisation of its own, and no factorisation either when that solve was
    /// undamped (`initial_damping = 0` and one iteration).
    Solve,
}

/// A variant resolved against the experiment: its name and estimator settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Variant {
    pub name: String,
    pub mode: Mode,
    pub window: usize,
    pub retire: Retire,
    /// Map budget of a map-keeping window (`None`: the whole map stays).
    pub max_landmarks: Option<usize>,
    /// The back-end's LM iterations per step when the variant sets its own budget (`None`:
    /// `backend.lm.max_iterations`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub max_iterations: Option<usize>,
    /// The back-end's first LM damping when the variant sets its own (`None`:
    /// `backend.lm.initial_damping`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub initial_damping: Option<f64>,
    /// Where the covariances come from when the variant says (`None`: the final problem's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub covariance: Option<CovarianceFrom>,
}

impl Variant {
    /// A built-in variant with the given window and no map budget.
    pub fn builtin(mode: Mode, window: usize) -> Self {
        Self {
            name: mode.name().to_string(),
            mode,
            window,
            retire: mode.default_retire(),
            max_landmarks: None,
            max_iterations: None,
            initial_damping: None,
            covariance: None,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// Output directory; default `runs/<experiment file stem>`.
    pub dir: Option<PathBuf>,
}

/// The reference experiment's text, for tests.
#[cfg(test)]
pub(crate) const SEED_TOML: &str = include_str!("../../experiments/seed.toml");
