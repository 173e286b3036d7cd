//! Validation of an experiment: values that parse but make no sense (negative noise, a
//! window shorter than 2, NaN) are errors that name the key and the reason.
//!
//! Magnitudes are bounded too, so that what the estimator computes from them stays finite:
//! every standard deviation lies in [`Config::SIGMA_RANGE`] and every position, length and
//! per-step motion within [`Config::MAX_COORDINATE`]. With those bounds a whitened residual
//! is at most `2·10⁷ / 10⁻⁹ = 2·10¹⁶` and its square `4·10³²`, far from the `1.8·10³⁰⁸` of
//! `f64`, while a noise of `10⁻³⁰⁰` made χ² infinite and a control of `10³⁰⁸` the trajectory.
//! [`Experiment::memory_estimate`] says what a run holds in memory, for the command line to
//! refuse one that cannot fit.

use super::{
    Config, CovarianceFrom, Experiment, LmConfig, Mode, SensorModel, TrajectoryKind, VariantDef,
    WorldKind,
};
use crate::error::Result;
use std::ops::RangeInclusive;

impl Config {
    /// The range of every standard deviation (metres, radians, m/s, rad/s): below it the
    /// information `1/σ²` of an ordinary residual overflows χ², above it a measurement
    /// carries no information worth the name.
    pub const SIGMA_RANGE: RangeInclusive<f64> = 1e-9..=1e6;
    /// The largest coordinate of a position (metres, 10 000 km): the resolution of `f64`
    /// there (2·10⁻⁹ m) is that of the smallest noise allowed. Datasets are held to it as
    /// well.
    pub const MAX_COORDINATE: f64 = 1e7;
}

/// What a run holds in memory that grows with its steps, to refuse one that cannot fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MemoryEstimate {
    pub steps: usize,
    /// Expected observations per step (landmarks in the sensor's ring, seen and detected).
    pub observations_per_step: f64,
    pub bytes_per_step: f64,
}

impl MemoryEstimate {
    /// Bytes for all steps.
    pub fn total(&self) -> f64 {
        self.steps as f64 * self.bytes_per_step
    }
}

impl Experiment {
    /// The memory of a simulated run's largest structures, steps × their per-step cost: the
    /// source's steps (each a [`crate::step::Step`] with its observations), the true poses
    /// and motions the simulator composes them from, and per variant the front-end's
    /// trajectory and the per-step times of the metrics. Observations per step assume the
    /// robot among the landmarks: the world's density over the sensor's ring, its field of
    /// view and detection rate. `None` for a dataset, whose size is that of its files.
    pub fn memory_estimate(&self) -> Option<MemoryEstimate> {
        use std::mem::size_of;
        let c = &self.config;
        if c.dataset.is_some() {
            return None;
        }
        let landmarks = self.landmark_count();
        let area = self.world_area();
        let s = &c.sensor;
        let ring = std::f64::consts::PI * (s.range * s.range - s.min_range * s.min_range);
        let density = if area > 0.0 { landmarks / area } else { 0.0 };
        let seen = (density * ring).min(landmarks)
            * (s.fov / std::f64::consts::TAU).min(1.0)
            * (1.0 - s.p_miss);
        let per_variant = size_of::<(usize, crate::geometry::Pose2)>() + size_of::<f64>();
        let variants = c.variants.run.len();
        let fixed = size_of::<crate::step::Step>()
            + size_of::<crate::geometry::Pose2>()
            + size_of::<nalgebra::Vector3<f64>>()
            + variants * per_variant;
        Some(MemoryEstimate {
            steps: c.motion.steps,
            observations_per_step: seen,
            bytes_per_step: fixed as f64 + seen * size_of::<crate::step::Observation>() as f64,
        })
    }
}

impl Experiment {
    /// Re-validates after command-line overrides: each section in turn, the first broken
    /// value refused with its key and the reason.
    pub fn validate(&self) -> Result<()> {
        self.check_ignored()?;
        let check = Checks { experiment: self };
        self.validate_dataset(&check)?;
        self.validate_world(&check)?;
        self.validate_motion(&check)?;
        let c = &self.config;
        if c.odometry.enabled {
            for (k, v) in c.odometry.sigma.iter().enumerate() {
                check.sigma(&format!("odometry.sigma[{k}]"), *v)?;
            }
        }
        check.at_least_one("metrics.rpe_delta", c.metrics.rpe_delta)?;
        self.validate_sensor(&check)?;
        self.validate_frontend(&check)?;
        self.validate_backend(&check)?;
        self.validate_variants(&check)
    }

    /// `[dataset]`: an MRCLAM robot and the odometry noise the data does not carry.
    fn validate_dataset(&self, check: &Checks) -> Result<()> {
        let Some(d) = &self.config.dataset else {
            return Ok(());
        };
        if !(1..=5).contains(&d.robot) {
            return check.refuse(
                "dataset.robot",
                format!("{} is not a robot of MRCLAM (1 to 5)", d.robot),
            );
        }
        check.sigma("dataset.sigma_v", d.sigma_v)?;
        check.sigma("dataset.sigma_omega", d.sigma_omega)?;
        check.at_least_one("dataset.max_steps", d.max_steps.unwrap_or(1))
    }

    /// `[world]` of a simulation: the keys its kind needs, ranges that are ordered and
    /// within the coordinates allowed, and at most 10 million landmarks.
    fn validate_world(&self, check: &Checks) -> Result<()> {
        let c = &self.config;
        if c.dataset.is_some() {
            return Ok(());
        }
        let w = &c.world;
        let need = |key: &str, given: bool| {
            if given {
                return Ok(());
            }
            check.refuse(
                key,
                format!("is required for world.kind = \"{:?}\"", w.kind).to_lowercase(),
            )
        };
        if matches!(w.kind, WorldKind::Grid | WorldKind::Random) {
            need("world.x_range", w.x_range.is_some())?;
            need("world.y_range", w.y_range.is_some())?;
            for (key, r) in [("world.x_range", w.x_range), ("world.y_range", w.y_range)] {
                let r = r.unwrap_or_default();
                check.coordinates(key, &r)?;
                if r[0] > r[1] {
                    return check.refuse(key, format!("min {} is greater than max {}", r[0], r[1]));
                }
            }
        }
        match w.kind {
            WorldKind::Grid => {
                need("world.spacing", w.spacing.is_some())?;
                check.positive("world.spacing", w.spacing.unwrap_or_default())?;
            }
            WorldKind::Random => {
                need("world.density", w.density.is_some())?;
                check.positive("world.density", w.density.unwrap_or_default())?;
            }
            WorldKind::Csv => need("world.file", w.file.is_some())?,
        }
        let count = self.landmark_count();
        if count > 1e7 {
            return check.refuse(
                "world",
                format!("the world would hold {count:.0} landmarks (limit 10 000 000)"),
            );
        }
        Ok(())
    }

    /// `[motion]`: a finite start and control within the coordinates allowed, the noise, and
    /// what the trajectory kind needs (waypoints, a turn).
    fn validate_motion(&self, check: &Checks) -> Result<()> {
        let m = &self.config.motion;
        check.finite("motion.initial_pose", &m.initial_pose)?;
        check.coordinates("motion.initial_pose", &m.initial_pose[..2])?;
        check.finite("motion.control", &m.control)?;
        check.coordinates("motion.control", &m.control[..2])?;
        check.at_least_one("motion.steps", m.steps)?;
        check.positive("motion.dt", m.dt)?;
        for (k, v) in m.noise_sigma.iter().enumerate() {
            // 0 turns a component's noise off.
            let key = format!("motion.noise_sigma[{k}]");
            check.non_negative(&key, *v)?;
            if *v > 0.0 {
                check.sigma_in_range(&key, *v)?;
            }
        }
        if m.trajectory == TrajectoryKind::Waypoints {
            if m.waypoints.is_empty() {
                return check.refuse(
                    "motion.waypoints",
                    "trajectory = \"waypoints\" needs at least one waypoint",
                );
            }
            check.positive("motion.control[0]", m.control[0])?;
            check.positive("motion.control[2]", m.control[2].abs())?;
        }
        for (i, wp) in m.waypoints.iter().enumerate() {
            check.coordinates(&format!("motion.waypoints[{i}]"), wp)?;
        }
        if m.trajectory == TrajectoryKind::FigureEight && m.control[2] == 0.0 {
            return check.refuse("motion.control[2]", "a figure eight needs a non-zero turn");
        }
        Ok(())
    }

    /// `[sensor]`: a ring of positive width, the noise of the chosen model, a field of view
    /// and a miss rate below 1.
    fn validate_sensor(&self, check: &Checks) -> Result<()> {
        let s = &self.config.sensor;
        check.positive("sensor.range", s.range)?;
        check.coordinates("sensor.range", &[s.range])?;
        check.non_negative("sensor.min_range", s.min_range)?;
        if s.min_range >= s.range {
            return check.refuse(
                "sensor.min_range",
                format!(
                    "{} must be smaller than sensor.range = {}",
                    s.min_range, s.range
                ),
            );
        }
        match s.model {
            SensorModel::Xy => check.sigma("sensor.noise_sigma", s.noise_sigma)?,
            SensorModel::RangeBearing => {
                check.sigma("sensor.range_sigma", s.range_sigma)?;
                check.sigma("sensor.bearing_sigma", s.bearing_sigma)?;
            }
        }
        check.positive("sensor.fov", s.fov)?;
        if !(0.0..1.0).contains(&s.p_miss) {
            return check.refuse("sensor.p_miss", format!("{} must be in [0, 1)", s.p_miss));
        }
        Ok(())
    }

    /// `[frontend]`: how many landmarks it tracks, at least as many as it needs, and its LM.
    fn validate_frontend(&self, check: &Checks) -> Result<()> {
        let f = &self.config.frontend;
        check.at_least_one("frontend.tracked", f.tracked)?;
        check.at_least_one("frontend.min_tracked", f.min_tracked)?;
        if f.min_tracked > f.tracked {
            return check.refuse(
                "frontend.min_tracked",
                format!(
                    "{} is more than frontend.tracked = {}: the front-end tracks with at most `tracked` landmarks, so every step would be a tracking loss",
                    f.min_tracked, f.tracked
                ),
            );
        }
        self.validate_lm("frontend.lm", &f.lm)
    }

    /// `[backend]`: the window, the map budget, the gauge prior and its LM.
    fn validate_backend(&self, check: &Checks) -> Result<()> {
        let b = &self.config.backend;
        check.window("backend.window", b.window)?;
        check.at_least_one("backend.max_landmarks", b.max_landmarks.unwrap_or(1))?;
        for (k, v) in b.gauge_sigma.iter().enumerate() {
            check.sigma(&format!("backend.gauge_sigma[{k}]"), *v)?;
        }
        self.validate_lm("backend.lm", &b.lm)
    }

    /// `[variants]`: something to run, each definition's settings meaningful for its mode,
    /// no name listed twice, and every listed name defined.
    fn validate_variants(&self, check: &Checks) -> Result<()> {
        let v = &self.config.variants;
        if v.run.is_empty() {
            return check.refuse("variants.run", "lists no variant");
        }
        for (name, def) in &v.define {
            check_definition(check, name, def)?;
        }
        let mut seen = std::collections::BTreeSet::new();
        for name in &v.run {
            if !seen.insert(name) {
                return check.refuse("variants.run", format!("`{name}` is listed twice"));
            }
        }
        self.variants()?;
        Ok(())
    }
}

/// One `variants.define.NAME`: each setting valid, and one that the variant's mode uses.
fn check_definition(check: &Checks, name: &str, def: &VariantDef) -> Result<()> {
    let frontend_only = def.mode == Mode::FrontendOnly;
    let damping = def.initial_damping.unwrap_or(0.0);
    let rules = [
        (
            "window",
            def.window.is_some_and(|w| w < 2),
            format!("{} must be at least 2", def.window.unwrap_or(0)),
        ),
        (
            "max_landmarks",
            def.max_landmarks.is_some() && !def.mode.keeps_map(),
            "only a map-keeping variant (`window_map`, `window_map_nofej`) has a map budget".into(),
        ),
        ("max_landmarks", def.max_landmarks == Some(0), "must be at least 1".into()),
        ("max_iterations", def.max_iterations == Some(0), "must be at least 1".into()),
        (
            "max_iterations",
            def.max_iterations.is_some() && frontend_only,
            "budgets the back-end's iterations; `frontend_only` has no back-end".into(),
        ),
        (
            "initial_damping",
            !(damping.is_finite() && damping >= 0.0),
            format!("{damping} must be a finite number, 0 or more"),
        ),
        (
            "initial_damping",
            def.initial_damping.is_some() && frontend_only,
            "damps the back-end's iterations; `frontend_only` has no back-end".into(),
        ),
        (
            "covariance",
            def.covariance == Some(CovarianceFrom::Solve)
                && !matches!(def.mode, Mode::WindowPrior | Mode::WindowPriorNofej),
            "only a window with a prior (`window_prior`, `window_prior_nofej`) takes its covariances from its solve".into(),
        ),
        (
            "retire",
            def.retire.is_some() && def.mode != Mode::WindowNoPrior,
            "only a `window_no_prior` variant may choose how landmarks retire".into(),
        ),
        (
            "",
            !name
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || ch == '_' || ch == '-'),
            "a variant name may hold only letters, digits, `_` and `-`".into(),
        ),
    ];
    check.rules(&format!("variants.define.{name}"), &rules)
}

/// The checks every section applies to its values, each refusing with the key it was given
/// and the reason.
struct Checks<'a> {
    experiment: &'a Experiment,
}

impl Checks<'_> {
    fn refuse(&self, key: &str, reason: impl Into<String>) -> Result<()> {
        Err(self.experiment.invalid(key, reason))
    }

    fn positive(&self, key: &str, v: f64) -> Result<()> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            self.refuse(key, format!("{v} must be a finite number greater than 0"))
        }
    }

    fn non_negative(&self, key: &str, v: f64) -> Result<()> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            self.refuse(key, format!("{v} must be a finite number >= 0"))
        }
    }

    fn finite(&self, key: &str, vs: &[f64]) -> Result<()> {
        match vs.iter().find(|v| !v.is_finite()) {
            Some(v) => self.refuse(key, format!("{v} is not a finite number")),
            None => Ok(()),
        }
    }

    /// A standard deviation that must be given: positive and in [`Config::SIGMA_RANGE`].
    fn sigma(&self, key: &str, v: f64) -> Result<()> {
        self.positive(key, v)?;
        self.sigma_in_range(key, v)
    }

    /// A standard deviation within [`Config::SIGMA_RANGE`], where the estimator's numbers
    /// stay finite.
    fn sigma_in_range(&self, key: &str, v: f64) -> Result<()> {
        if Config::SIGMA_RANGE.contains(&v) {
            return Ok(());
        }
        self.refuse(
            key,
            format!(
                "{v:e} is outside [{:e}, {:e}], where the estimator's numbers stay finite",
                Config::SIGMA_RANGE.start(),
                Config::SIGMA_RANGE.end()
            ),
        )
    }

    /// Finite positions, lengths and per-step motions within [`Config::MAX_COORDINATE`].
    fn coordinates(&self, key: &str, vs: &[f64]) -> Result<()> {
        self.finite(key, vs)?;
        match vs.iter().find(|v| v.abs() > Config::MAX_COORDINATE) {
            Some(v) => self.refuse(
                key,
                format!(
                    "{v:e} m is beyond ±{:e} m, where the estimator's numbers stay finite",
                    Config::MAX_COORDINATE
                ),
            ),
            None => Ok(()),
        }
    }

    /// A count that must be at least 1.
    fn at_least_one(&self, key: &str, n: usize) -> Result<()> {
        if n == 0 {
            self.refuse(key, "must be at least 1")
        } else {
            Ok(())
        }
    }

    /// A window of at least 2 poses.
    fn window(&self, key: &str, w: usize) -> Result<()> {
        if w < 2 {
            self.refuse(key, format!("{w} must be at least 2"))
        } else {
            Ok(())
        }
    }

    /// The first rule of `rules` that `broken` is true for, as the error of `key`'s
    /// `field` (or of `key` itself when the field is empty).
    fn rules(&self, key: &str, rules: &[(&str, bool, String)]) -> Result<()> {
        match rules.iter().find(|(_, broken, _)| *broken) {
            Some(("", _, why)) => self.refuse(key, why.clone()),
            Some((field, _, why)) => self.refuse(&format!("{key}.{field}"), why.clone()),
            None => Ok(()),
        }
    }
}

impl Experiment {
    /// Refuses a key that the rest of the configuration makes meaningless, naming it and
    /// why: a value that would be silently ignored is a mistake in the file (the noise of
    /// the other sensor model, the spacing of a random world). A key counts as given when
    /// it differs from its default (an `Option` that is set, a number that is not 0).
    fn check_ignored(&self) -> Result<()> {
        let c = &self.config;
        let odometry = (!c.odometry.enabled && c.odometry.sigma != [0.0; 3]).then(|| {
            (
                "odometry.sigma",
                "odometry.enabled is false, so there is no odometry to weigh".to_string(),
            )
        });
        let ignored = self
            .ignored_sensor_key()
            .or_else(|| self.ignored_world_key())
            .or(odometry);
        match ignored {
            Some((key, why)) => Err(self.invalid(key, format!("is ignored: {why}; remove it"))),
            None => Ok(()),
        }
    }

    /// The noise key of the sensor model not chosen, if given, and why it is ignored.
    fn ignored_sensor_key(&self) -> Option<(&'static str, String)> {
        let s = &self.config.sensor;
        match s.model {
            SensorModel::Xy if s.range_sigma != 0.0 || s.bearing_sigma != 0.0 => {
                let key = if s.range_sigma != 0.0 {
                    "sensor.range_sigma"
                } else {
                    "sensor.bearing_sigma"
                };
                Some((
                    key,
                    "sensor.model = \"xy\" (the default) uses sensor.noise_sigma; set sensor.model = \"range_bearing\" to use it".into(),
                ))
            }
            SensorModel::RangeBearing if s.noise_sigma != 0.0 => Some((
                "sensor.noise_sigma",
                "sensor.model = \"range_bearing\" uses sensor.range_sigma and sensor.bearing_sigma"
                    .into(),
            )),
            _ => None,
        }
    }

    /// A `[world]` key the source or the world's kind does not use, or waypoints that the
    /// trajectory does not follow, if given, and why it is ignored.
    fn ignored_world_key(&self) -> Option<(&'static str, String)> {
        let c = &self.config;
        let w = &c.world;
        let world_keys = [
            ("world.x_range", w.x_range.is_some()),
            ("world.y_range", w.y_range.is_some()),
            ("world.spacing", w.spacing.is_some()),
            ("world.density", w.density.is_some()),
            ("world.seed", w.seed.is_some()),
            ("world.file", w.file.is_some()),
        ];
        let mut given = world_keys
            .iter()
            .filter(|(_, given)| *given)
            .map(|(k, _)| *k);
        if c.dataset.is_some() {
            let why = "a dataset experiment takes its landmarks from the data";
            return given.next().map(|key| (key, why.to_string()));
        }
        let used_by = |key: &str| match key {
            "world.x_range" | "world.y_range" => w.kind != WorldKind::Csv,
            "world.spacing" => w.kind == WorldKind::Grid,
            "world.density" | "world.seed" => w.kind == WorldKind::Random,
            _ => w.kind == WorldKind::Csv,
        };
        if let Some(key) = given.find(|k| !used_by(k)) {
            let kind = format!("{:?}", w.kind).to_lowercase();
            return Some((key, format!("world.kind = \"{kind}\" does not use it")));
        }
        let m = &c.motion;
        (!m.waypoints.is_empty() && m.trajectory != TrajectoryKind::Waypoints).then(|| {
            (
                "motion.waypoints",
                "only trajectory = \"waypoints\" steers through waypoints".to_string(),
            )
        })
    }

    /// The number of landmarks of a simulated world (its fields validated).
    fn landmark_count(&self) -> f64 {
        let w = &self.config.world;
        let (x, y) = (w.x_range.unwrap_or_default(), w.y_range.unwrap_or_default());
        match w.kind {
            WorldKind::Grid => {
                let spacing = w.spacing.unwrap_or(1.0);
                ((x[1] - x[0]) / spacing + 1.0) * ((y[1] - y[0]) / spacing + 1.0)
            }
            WorldKind::Random => self.world_area() * w.density.unwrap_or_default(),
            WorldKind::Csv => w.loaded.len() as f64,
        }
    }

    /// The area the landmarks of a simulated world spread over: its ranges, or the bounding
    /// box of a CSV world's landmarks.
    fn world_area(&self) -> f64 {
        let w = &self.config.world;
        match (w.kind, w.x_range, w.y_range) {
            (WorldKind::Csv, _, _) => {
                let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for (_, p) in &w.loaded {
                    for k in 0..2 {
                        lo[k] = lo[k].min(p[k]);
                        hi[k] = hi[k].max(p[k]);
                    }
                }
                let area = (hi[0] - lo[0]) * (hi[1] - lo[1]);
                if area.is_finite() {
                    area
                } else {
                    0.0
                }
            }
            (_, Some(x), Some(y)) => (x[1] - x[0]) * (y[1] - y[0]),
            _ => 0.0,
        }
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
}
