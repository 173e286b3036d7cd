//! Experiment files: the TOML schema, its defaults and its validation.
//!
//! Every number of an experiment lives here, never in code. Unknown keys are errors; so are
//! values that parse but make no sense (negative noise, a window shorter than 2, NaN), and
//! each error names the key and the reason.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Seed of the measurement noise; every variant of a run sees the same draws.
    pub seed: u64,
    pub world: WorldConfig,
    pub motion: MotionConfig,
    pub sensor: SensorConfig,
    pub frontend: FrontendConfig,
    pub backend: BackendConfig,
    pub variants: VariantsConfig,
    #[serde(default)]
    pub output: OutputConfig,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    /// Landmarks on a regular grid; the landmark at grid index (i, j) has ID `i * ny + j`.
    Grid,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorldConfig {
    pub kind: WorldKind,
    /// `[min, max]` of the grid along x, metres.
    pub x_range: [f64; 2],
    /// `[min, max]` of the grid along y, metres.
    pub y_range: [f64; 2],
    /// Grid spacing, metres.
    pub spacing: f64,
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
}

fn default_dt() -> f64 {
    1.0
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// Landmarks farther than this are not observed, metres.
    pub range: f64,
    /// Landmarks closer than this are not observed, metres.
    pub min_range: f64,
    /// Standard deviation of each measured coordinate, metres.
    pub noise_sigma: f64,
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
    /// Initial damping, as a fraction of the largest diagonal entry of the Hessian.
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
}

impl Mode {
    pub const ALL: [Mode; 4] = [
        Mode::FrontendOnly,
        Mode::FullBatch,
        Mode::WindowNoPrior,
        Mode::WindowPrior,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Mode::FrontendOnly => "frontend_only",
            Mode::FullBatch => "full_batch",
            Mode::WindowNoPrior => "window_no_prior",
            Mode::WindowPrior => "window_prior",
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
        let experiment = Self {
            name,
            path: path.to_path_buf(),
            config,
        };
        experiment.validate()?;
        Ok(experiment)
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

        let w = &c.world;
        finite("world.x_range", &w.x_range)?;
        finite("world.y_range", &w.y_range)?;
        for (key, r) in [("world.x_range", w.x_range), ("world.y_range", w.y_range)] {
            if r[0] > r[1] {
                return Err(self.invalid(key, format!("min {} is greater than max {}", r[0], r[1])));
            }
        }
        positive("world.spacing", w.spacing)?;
        let cells = ((w.x_range[1] - w.x_range[0]) / w.spacing + 1.0)
            * ((w.y_range[1] - w.y_range[0]) / w.spacing + 1.0);
        if cells > 1e7 {
            return Err(self.invalid(
                "world.spacing",
                format!("the grid would hold {cells:.0} landmarks (limit 10 000 000)"),
            ));
        }

        let m = &c.motion;
        finite("motion.initial_pose", &m.initial_pose)?;
        finite("motion.control", &m.control)?;
        if m.steps == 0 {
            return Err(self.invalid("motion.steps", "must be at least 1"));
        }
        positive("motion.dt", m.dt)?;

        let s = &c.sensor;
        positive("sensor.range", s.range)?;
        non_negative("sensor.min_range", s.min_range)?;
        if s.min_range >= s.range {
            return Err(self.invalid(
                "sensor.min_range",
                format!("{} must be smaller than sensor.range = {}", s.min_range, s.range),
            ));
        }
        positive("sensor.noise_sigma", s.noise_sigma)?;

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
        parse(text).expect_err("config should be rejected").to_string()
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
            ["frontend_only", "full_batch", "window_no_prior", "window_prior"]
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
        let text = SEED.replacen("[sensor]\n", "[sensor]\nfov = 1.0\n", 1);
        let line = text.lines().position(|l| l == "fov = 1.0").unwrap() + 1;
        let msg = err(&text);
        assert!(msg.starts_with(&format!("exp/test.toml:{line}:1:")), "{msg}");
        assert!(msg.contains("unknown field `fov`"), "{msg}");
    }

    #[test]
    fn unknown_section_is_rejected() {
        let msg = err(&format!("{SEED}\n[odometry]\nsigma = 1.0\n"));
        assert!(msg.contains("unknown field `odometry`"), "{msg}");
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
