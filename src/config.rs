//! Experiment files: the TOML schema, its defaults and its validation.
//!
//! Every number of an experiment lives here, never in code. Unknown keys are errors; so are
//! values that parse but make no sense (negative noise, a window shorter than 2, NaN), and
//! each error names the key and the reason.

use crate::error::{Error, Result};
pub use crate::geometry::SensorModel;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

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
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self { rpe_delta: 10 }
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
    /// Standard deviations `[x, y, θ]` of the prior that anchors the first pose (the gauge).
    pub gauge_sigma: [f64; 3],
    #[serde(default)]
    pub lm: LmConfig,
}

/// Levenberg–Marquardt settings.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LmConfig {
    pub max_iterations: usize,
    /// Stop when the cost decreases by less than this fraction.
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
}

impl Mode {
    pub const ALL: [Mode; 5] = [
        Mode::FrontendOnly,
        Mode::FullBatch,
        Mode::WindowNoPrior,
        Mode::WindowPrior,
        Mode::WindowPriorNofej,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mode::FrontendOnly => "frontend_only",
            Mode::FullBatch => "full_batch",
            Mode::WindowNoPrior => "window_no_prior",
            Mode::WindowPrior => "window_prior",
            Mode::WindowPriorNofej => "window_prior_nofej",
        }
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
}

/// A variant resolved against the experiment: its name and estimator settings.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Variant {
    pub name: String,
    pub mode: Mode,
    pub window: usize,
    pub retire: Retire,
}

impl Variant {
    /// A built-in variant with the given window.
    pub fn builtin(mode: Mode, window: usize) -> Self {
        Self {
            name: mode.name().to_string(),
            mode,
            window,
            retire: mode.default_retire(),
        }
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OutputConfig {
    /// Output directory; default `runs/<experiment file stem>`.
    pub dir: Option<PathBuf>,
}

/// A loaded experiment: the configuration plus where it came from.
#[derive(Debug, Clone)]
pub struct Experiment {
    pub name: String,
    pub path: PathBuf,
    pub config: Config,
}

impl Experiment {
    /// Reads, parses and validates an experiment file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_str(path, &text)
    }

    /// Parses and validates experiment text; `path` is used for messages and the name.
    pub fn from_str(path: &Path, text: &str) -> Result<Self> {
        let config: Config = toml::from_str(text).map_err(|e| {
            let (line, column) = e
                .span()
                .map(|s| line_column(text, s.start))
                .unwrap_or((1, 1));
            Error::Parse {
                path: path.to_path_buf(),
                line,
                column,
                message: e.message().trim().to_string(),
            }
        })?;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "experiment".into());
        let mut experiment = Self {
            name,
            path: path.to_path_buf(),
            config,
        };
        experiment.load_world_file()?;
        experiment.validate()?;
        Ok(experiment)
    }

    /// Reads the landmarks of a CSV world (`id,x,y` per line; `#` comments and a header line
    /// starting with a letter are skipped), resolving the file against the experiment's
    /// directory.
    fn load_world_file(&mut self) -> Result<()> {
        let w = &mut self.config.world;
        let (WorldKind::Csv, Some(file)) = (w.kind, w.file.as_ref()) else {
            return Ok(());
        };
        let full = if file.is_absolute() {
            file.clone()
        } else {
            self.path.parent().unwrap_or(Path::new("")).join(file)
        };
        let text = std::fs::read_to_string(&full).map_err(|source| Error::Read {
            path: full.clone(),
            source,
        })?;
        let mut loaded = Vec::new();
        let mut ids = std::collections::BTreeSet::new();
        for (n, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty()
                || line.starts_with('#')
                || (n == 0 && line.starts_with(|c: char| c.is_ascii_alphabetic()))
            {
                continue;
            }
            let bad = |message: String| Error::Parse {
                path: full.clone(),
                line: n + 1,
                column: 1,
                message,
            };
            let cells: Vec<&str> = line.split(',').map(str::trim).collect();
            let [id, x, y] = cells[..] else {
                return Err(bad(format!(
                    "expected `id,x,y`, found {} fields",
                    cells.len()
                )));
            };
            let id: u32 = id
                .parse()
                .map_err(|_| bad(format!("landmark id `{id}` is not a non-negative integer")))?;
            let num = |v: &str| -> Result<f64> {
                v.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| bad(format!("`{v}` is not a finite number")))
            };
            let (x, y) = (num(x)?, num(y)?);
            if !ids.insert(id) {
                return Err(bad(format!("landmark id {id} appears twice")));
            }
            loaded.push((id, [x, y]));
        }
        if loaded.is_empty() {
            return Err(Error::Invalid {
                path: self.path.clone(),
                key: "world.file".into(),
                reason: format!("{} holds no landmarks", full.display()),
            });
        }
        w.loaded = loaded;
        Ok(())
    }

    /// Default output directory: `output.dir` or `runs/<name>`.
    pub fn output_dir(&self) -> PathBuf {
        self.config
            .output
            .dir
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&self.name))
    }

    /// The variants listed in `variants.run`, resolved.
    pub fn variants(&self) -> Result<Vec<Variant>> {
        self.config
            .variants
            .run
            .iter()
            .map(|n| self.variant(n))
            .collect()
    }

    /// Resolves one variant by name (defined ones first, then built-ins).
    pub fn variant(&self, name: &str) -> Result<Variant> {
        let backend = &self.config.backend;
        if let Some(def) = self.config.variants.define.get(name) {
            return Ok(Variant {
                name: name.to_string(),
                mode: def.mode,
                window: def.window.unwrap_or(backend.window),
                retire: def.retire.unwrap_or(def.mode.default_retire()),
            });
        }
        match Mode::ALL.iter().find(|m| m.name() == name) {
            Some(&mode) => Ok(Variant::builtin(mode, backend.window)),
            None => {
                let mut known: Vec<String> = Mode::ALL.iter().map(|m| m.name().into()).collect();
                known.extend(self.config.variants.define.keys().cloned());
                Err(self.invalid(
                    "variants.run",
                    format!("unknown variant `{name}`; known: {}", known.join(", ")),
                ))
            }
        }
    }

    fn invalid(&self, key: &str, reason: impl Into<String>) -> Error {
        Error::Invalid {
            path: self.path.clone(),
            key: key.to_string(),
            reason: reason.into(),
        }
    }

    /// Re-validates after command-line overrides.
    pub fn validate(&self) -> Result<()> {
        let c = &self.config;
        let positive = |key: &str, v: f64| -> Result<()> {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(self.invalid(key, format!("{v} must be a finite number greater than 0")))
            }
        };
        let non_negative = |key: &str, v: f64| -> Result<()> {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(self.invalid(key, format!("{v} must be a finite number >= 0")))
            }
        };
        let finite = |key: &str, vs: &[f64]| -> Result<()> {
            match vs.iter().find(|v| !v.is_finite()) {
                Some(v) => Err(self.invalid(key, format!("{v} is not a finite number"))),
                None => Ok(()),
            }
        };

        if let Some(d) = &c.dataset {
            if !(1..=5).contains(&d.robot) {
                return Err(self.invalid(
                    "dataset.robot",
                    format!("{} is not a robot of MRCLAM (1 to 5)", d.robot),
                ));
            }
            positive("dataset.sigma_v", d.sigma_v)?;
            positive("dataset.sigma_omega", d.sigma_omega)?;
            if d.max_steps == Some(0) {
                return Err(self.invalid("dataset.max_steps", "must be at least 1"));
            }
        }
        let simulated = c.dataset.is_none();
        let w = &c.world;
        let need = |key: &str, v: Option<()>| -> Result<()> {
            v.ok_or_else(|| {
                self.invalid(
                    key,
                    format!("is required for world.kind = \"{:?}\"", w.kind).to_lowercase(),
                )
            })
        };
        if simulated && matches!(w.kind, WorldKind::Grid | WorldKind::Random) {
            need("world.x_range", w.x_range.map(|_| ()))?;
            need("world.y_range", w.y_range.map(|_| ()))?;
            for (key, r) in [("world.x_range", w.x_range), ("world.y_range", w.y_range)] {
                let r = r.unwrap_or_default();
                finite(key, &r)?;
                if r[0] > r[1] {
                    return Err(
                        self.invalid(key, format!("min {} is greater than max {}", r[0], r[1]))
                    );
                }
            }
        }
        let area = match (w.x_range, w.y_range) {
            (Some(x), Some(y)) => (x[1] - x[0]) * (y[1] - y[0]),
            _ => 0.0,
        };
        let count = match w.kind {
            _ if !simulated => 0.0,
            WorldKind::Grid => {
                need("world.spacing", w.spacing.map(|_| ()))?;
                let spacing = w.spacing.unwrap_or_default();
                positive("world.spacing", spacing)?;
                let (x, y) = (w.x_range.unwrap_or_default(), w.y_range.unwrap_or_default());
                ((x[1] - x[0]) / spacing + 1.0) * ((y[1] - y[0]) / spacing + 1.0)
            }
            WorldKind::Random => {
                need("world.density", w.density.map(|_| ()))?;
                positive("world.density", w.density.unwrap_or_default())?;
                area * w.density.unwrap_or_default()
            }
            WorldKind::Csv => {
                need("world.file", w.file.as_ref().map(|_| ()))?;
                w.loaded.len() as f64
            }
        };
        if count > 1e7 {
            return Err(self.invalid(
                "world",
                format!("the world would hold {count:.0} landmarks (limit 10 000 000)"),
            ));
        }
        let m = &c.motion;
        finite("motion.initial_pose", &m.initial_pose)?;
        finite("motion.control", &m.control)?;
        if m.steps == 0 {
            return Err(self.invalid("motion.steps", "must be at least 1"));
        }
        positive("motion.dt", m.dt)?;
        for (k, v) in m.noise_sigma.iter().enumerate() {
            non_negative(&format!("motion.noise_sigma[{k}]"), *v)?;
        }
        if m.trajectory == TrajectoryKind::Waypoints {
            if m.waypoints.is_empty() {
                return Err(self.invalid(
                    "motion.waypoints",
                    "trajectory = \"waypoints\" needs at least one waypoint",
                ));
            }
            positive("motion.control[0]", m.control[0])?;
            positive("motion.control[2]", m.control[2].abs())?;
        }
        for (i, wp) in m.waypoints.iter().enumerate() {
            finite(&format!("motion.waypoints[{i}]"), wp)?;
        }
        if m.trajectory == TrajectoryKind::FigureEight && m.control[2] == 0.0 {
            return Err(self.invalid("motion.control[2]", "a figure eight needs a non-zero turn"));
        }
        if c.odometry.enabled {
            for (k, v) in c.odometry.sigma.iter().enumerate() {
                positive(&format!("odometry.sigma[{k}]"), *v)?;
            }
        }
        if c.metrics.rpe_delta == 0 {
            return Err(self.invalid("metrics.rpe_delta", "must be at least 1"));
        }

        let s = &c.sensor;
        positive("sensor.range", s.range)?;
        non_negative("sensor.min_range", s.min_range)?;
        if s.min_range >= s.range {
            return Err(self.invalid(
                "sensor.min_range",
                format!(
                    "{} must be smaller than sensor.range = {}",
                    s.min_range, s.range
                ),
            ));
        }
        match s.model {
            SensorModel::Xy => positive("sensor.noise_sigma", s.noise_sigma)?,
            SensorModel::RangeBearing => {
                positive("sensor.range_sigma", s.range_sigma)?;
                positive("sensor.bearing_sigma", s.bearing_sigma)?;
            }
        }
        positive("sensor.fov", s.fov)?;
        if !(0.0..1.0).contains(&s.p_miss) {
            return Err(self.invalid("sensor.p_miss", format!("{} must be in [0, 1)", s.p_miss)));
        }

        let f = &c.frontend;
        if f.tracked == 0 {
            return Err(self.invalid("frontend.tracked", "must be at least 1"));
        }
        if f.min_tracked == 0 {
            return Err(self.invalid("frontend.min_tracked", "must be at least 1"));
        }
        self.validate_lm("frontend.lm", &f.lm)?;

        let b = &c.backend;
        if b.window < 2 {
            return Err(self.invalid("backend.window", format!("{} must be at least 2", b.window)));
        }
        for (k, v) in b.gauge_sigma.iter().enumerate() {
            positive(&format!("backend.gauge_sigma[{k}]"), *v)?;
        }
        self.validate_lm("backend.lm", &b.lm)?;

        if c.variants.run.is_empty() {
            return Err(self.invalid("variants.run", "lists no variant"));
        }
        for (name, def) in &c.variants.define {
            if let Some(w) = def.window {
                if w < 2 {
                    return Err(self.invalid(
                        &format!("variants.define.{name}.window"),
                        format!("{w} must be at least 2"),
                    ));
                }
            }
            if def.retire.is_some() && def.mode != Mode::WindowNoPrior {
                return Err(self.invalid(
                    &format!("variants.define.{name}.retire"),
                    "only a `window_no_prior` variant may choose how landmarks retire",
                ));
            }
            if !name
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-')
            {
                return Err(self.invalid(
                    &format!("variants.define.{name}"),
                    "a variant name may hold only letters, digits, `_` and `-`",
                ));
            }
        }
        let mut seen = std::collections::BTreeSet::new();
        for name in &c.variants.run {
            if !seen.insert(name) {
                return Err(self.invalid("variants.run", format!("`{name}` is listed twice")));
            }
        }
        self.variants()?;
        Ok(())
    }

    fn validate_lm(&self, section: &str, lm: &LmConfig) -> Result<()> {
        if lm.max_iterations == 0 {
            return Err(self.invalid(&format!("{section}.max_iterations"), "must be at least 1"));
        }
        for (key, v) in [
            ("relative_cost_tolerance", lm.relative_cost_tolerance),
            ("step_tolerance", lm.step_tolerance),
            ("initial_damping", lm.initial_damping),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(self.invalid(
                    &format!("{section}.{key}"),
                    format!("{v} must be a finite number greater than 0"),
                ));
            }
        }
        Ok(())
    }

    /// The resolved configuration as TOML (stored in every recording).
    pub fn resolved_toml(&self) -> String {
        toml::to_string(&self.config).unwrap_or_default()
    }
}

/// 1-based line and column of a byte offset.
fn line_column(text: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(text.len());
    let before = &text[..offset];
    let line = before.matches('\n').count() + 1;
    let column = before
        .rfind('\n')
        .map_or(before.chars().count(), |i| before[i + 1..].chars().count())
        + 1;
    (line, column)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) const SEED: &str = include_str!("../experiments/seed.toml");

    fn parse(text: &str) -> Result<Experiment> {
        Experiment::from_str(Path::new("exp/test.toml"), text)
    }

    fn err(text: &str) -> String {
        parse(text)
            .expect_err("config should be rejected")
            .to_string()
    }

    #[test]
    fn seed_experiment_parses_with_the_reference_values() {
        let e = parse(SEED).unwrap();
        let c = &e.config;
        assert_eq!(e.name, "test");
        assert_eq!(c.motion.initial_pose, [12.0, 3.0, 0.0]);
        assert_eq!(c.motion.control, [0.6, 0.1, 0.1]);
        assert_eq!(c.motion.steps, 100);
        assert_eq!(c.sensor.range, 3.0);
        assert_eq!(c.sensor.min_range, 0.1);
        assert_eq!(c.sensor.noise_sigma, 0.05);
        assert_eq!(c.frontend.tracked, 5);
        assert_eq!(c.backend.window, 20);
        let names: Vec<_> = e.variants().unwrap().into_iter().map(|v| v.name).collect();
        assert_eq!(
            names,
            [
                "frontend_only",
                "full_batch",
                "window_no_prior",
                "window_prior"
            ]
        );
        assert_eq!(e.output_dir(), PathBuf::from("runs/test"));
    }

    #[test]
    fn syntax_error_names_file_line_and_column() {
        let text = SEED.replacen("range = 3.0", "range = = 3.0", 1);
        let line = text
            .lines()
            .position(|l| l.contains("range = = 3.0"))
            .unwrap()
            + 1;
        let msg = err(&text);
        assert!(msg.starts_with(&format!("exp/test.toml:{line}:")), "{msg}");
    }

    #[test]
    fn unknown_key_names_file_line_column_and_key() {
        let text = SEED.replacen("[sensor]\n", "[sensor]\nfoV = 1.0\n", 1);
        let line = text.lines().position(|l| l == "foV = 1.0").unwrap() + 1;
        let msg = err(&text);
        assert!(
            msg.starts_with(&format!("exp/test.toml:{line}:1:")),
            "{msg}"
        );
        assert!(msg.contains("unknown field `foV`"), "{msg}");
    }

    #[test]
    fn unknown_section_is_rejected() {
        let msg = err(&format!("{SEED}\n[lidar]\nsigma = 1.0\n"));
        assert!(msg.contains("unknown field `lidar`"), "{msg}");
    }

    #[test]
    fn negative_noise_names_the_key() {
        let msg = err(&SEED.replacen("noise_sigma = 0.05", "noise_sigma = -0.05", 1));
        assert!(msg.contains("`sensor.noise_sigma`"), "{msg}");
        assert!(msg.contains("greater than 0"), "{msg}");
    }

    #[test]
    fn nan_is_rejected() {
        let msg = err(&SEED.replacen("range = 3.0", "range = nan", 1));
        assert!(msg.contains("`sensor.range`"), "{msg}");
        assert!(msg.contains("finite"), "{msg}");
        let msg = err(&SEED.replacen("control = [0.6, 0.1, 0.1]", "control = [0.6, nan, 0.1]", 1));
        assert!(msg.contains("`motion.control`"), "{msg}");
    }

    #[test]
    fn short_window_is_rejected() {
        let msg = err(&SEED.replacen("window = 20", "window = 1", 1));
        assert!(msg.contains("`backend.window`"), "{msg}");
        assert!(msg.contains("at least 2"), "{msg}");
    }

    #[test]
    fn zero_steps_is_rejected() {
        let msg = err(&SEED.replacen("steps = 100", "steps = 0", 1));
        assert!(msg.contains("`motion.steps`"), "{msg}");
    }

    #[test]
    fn wrong_type_names_the_position() {
        let text = SEED.replacen("steps = 100", "steps = \"many\"", 1);
        let line = text.lines().position(|l| l.starts_with("steps =")).unwrap() + 1;
        let msg = err(&text);
        assert!(msg.starts_with(&format!("exp/test.toml:{line}:")), "{msg}");
    }

    #[test]
    fn unknown_variant_lists_the_known_ones() {
        let msg = err(&SEED.replacen("\"window_prior\"", "\"window_magic\"", 1));
        assert!(msg.contains("unknown variant `window_magic`"), "{msg}");
        assert!(msg.contains("full_batch"), "{msg}");
    }

    #[test]
    fn defined_variant_overrides_the_window() {
        let text = SEED.replacen(
            "run = [",
            "define.w5 = { mode = \"window_prior\", window = 5 }\nrun = [\"w5\", ",
            1,
        );
        let e = parse(&text).unwrap();
        let v = e.variant("w5").unwrap();
        assert_eq!((v.mode, v.window), (Mode::WindowPrior, 5));
    }

    #[test]
    fn line_column_counts_from_one() {
        assert_eq!(line_column("ab\ncd", 0), (1, 1));
        assert_eq!(line_column("ab\ncd", 4), (2, 2));
    }
}
