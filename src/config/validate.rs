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
    Config, CovarianceFrom, Experiment, LmConfig, Mode, SensorModel, TrajectoryKind, WorldKind,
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

    /// Re-validates after command-line overrides.
    pub fn validate(&self) -> Result<()> {
        self.check_ignored()?;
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
        // A standard deviation, after the check that it is positive.
        let sigma = |key: &str, v: f64| -> Result<()> {
            if Config::SIGMA_RANGE.contains(&v) {
                Ok(())
            } else {
                Err(self.invalid(
                    key,
                    format!(
                        "{v:e} is outside [{:e}, {:e}], where the estimator's numbers stay finite",
                        Config::SIGMA_RANGE.start(),
                        Config::SIGMA_RANGE.end()
                    ),
                ))
            }
        };
        // Positions, lengths and per-step motions, after the check that they are finite.
        let coordinate = |key: &str, vs: &[f64]| -> Result<()> {
            match vs.iter().find(|v| v.abs() > Config::MAX_COORDINATE) {
                Some(v) => Err(self.invalid(
                    key,
                    format!(
                        "{v:e} m is beyond ±{:e} m, where the estimator's numbers stay finite",
                        Config::MAX_COORDINATE
                    ),
                )),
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
            sigma("dataset.sigma_v", d.sigma_v)?;
            positive("dataset.sigma_omega", d.sigma_omega)?;
            sigma("dataset.sigma_omega", d.sigma_omega)?;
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
                coordinate(key, &r)?;
                if r[0] > r[1] {
                    return Err(
                        self.invalid(key, format!("min {} is greater than max {}", r[0], r[1]))
                    );
                }
            }
        }
        match w.kind {
            _ if !simulated => {}
            WorldKind::Grid => {
                need("world.spacing", w.spacing.map(|_| ()))?;
                positive("world.spacing", w.spacing.unwrap_or_default())?;
            }
            WorldKind::Random => {
                need("world.density", w.density.map(|_| ()))?;
                positive("world.density", w.density.unwrap_or_default())?;
            }
            WorldKind::Csv => need("world.file", w.file.as_ref().map(|_| ()))?,
        }
        let count = if simulated {
            self.landmark_count()
        } else {
            0.0
        };
        if count > 1e7 {
            return Err(self.invalid(
                "world",
                format!("the world would hold {count:.0} landmarks (limit 10 000 000)"),
            ));
        }
        let m = &c.motion;
        finite("motion.initial_pose", &m.initial_pose)?;
        coordinate("motion.initial_pose", &m.initial_pose[..2])?;
        finite("motion.control", &m.control)?;
        coordinate("motion.control", &m.control[..2])?;
        if m.steps == 0 {
            return Err(self.invalid("motion.steps", "must be at least 1"));
        }
        positive("motion.dt", m.dt)?;
        for (k, v) in m.noise_sigma.iter().enumerate() {
            let key = format!("motion.noise_sigma[{k}]");
            non_negative(&key, *v)?;
            if *v > 0.0 {
                sigma(&key, *v)?;
            }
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
            coordinate(&format!("motion.waypoints[{i}]"), wp)?;
        }
        if m.trajectory == TrajectoryKind::FigureEight && m.control[2] == 0.0 {
            return Err(self.invalid("motion.control[2]", "a figure eight needs a non-zero turn"));
        }
        if c.odometry.enabled {
            for (k, v) in c.odometry.sigma.iter().enumerate() {
                positive(&format!("odometry.sigma[{k}]"), *v)?;
                sigma(&format!("odometry.sigma[{k}]"), *v)?;
            }
        }
        if c.metrics.rpe_delta == 0 {
            return Err(self.invalid("metrics.rpe_delta", "must be at least 1"));
        }

        let s = &c.sensor;
        positive("sensor.range", s.range)?;
        coordinate("sensor.range", &[s.range])?;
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
            SensorModel::Xy => {
                positive("sensor.noise_sigma", s.noise_sigma)?;
                sigma("sensor.noise_sigma", s.noise_sigma)?;
            }
            SensorModel::RangeBearing => {
                positive("sensor.range_sigma", s.range_sigma)?;
                sigma("sensor.range_sigma", s.range_sigma)?;
                positive("sensor.bearing_sigma", s.bearing_sigma)?;
                sigma("sensor.bearing_sigma", s.bearing_sigma)?;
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
        if f.min_tracked > f.tracked {
            return Err(self.invalid(
                "frontend.min_tracked",
                format!(
                    "{} is more than frontend.tracked = {}: the front-end tracks with at most `tracked` landmarks, so every step would be a tracking loss",
                    f.min_tracked, f.tracked
                ),
            ));
        }
        self.validate_lm("frontend.lm", &f.lm)?;

        let b = &c.backend;
        if b.window < 2 {
            return Err(self.invalid("backend.window", format!("{} must be at least 2", b.window)));
        }
        if b.max_landmarks == Some(0) {
            return Err(self.invalid("backend.max_landmarks", "must be at least 1"));
        }
        for (k, v) in b.gauge_sigma.iter().enumerate() {
            positive(&format!("backend.gauge_sigma[{k}]"), *v)?;
            sigma(&format!("backend.gauge_sigma[{k}]"), *v)?;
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
            if def.max_landmarks.is_some() && !def.mode.keeps_map() {
                return Err(self.invalid(
                    &format!("variants.define.{name}.max_landmarks"),
                    "only a map-keeping variant (`window_map`, `window_map_nofej`) has a map budget",
                ));
            }
            if def.max_landmarks == Some(0) {
                return Err(self.invalid(
                    &format!("variants.define.{name}.max_landmarks"),
                    "must be at least 1",
                ));
            }
            if def.max_iterations == Some(0) {
                return Err(self.invalid(
                    &format!("variants.define.{name}.max_iterations"),
                    "must be at least 1",
                ));
            }
            if def.max_iterations.is_some() && def.mode == Mode::FrontendOnly {
                return Err(self.invalid(
                    &format!("variants.define.{name}.max_iterations"),
                    "budgets the back-end's iterations; `frontend_only` has no back-end",
                ));
            }
            if let Some(d) = def.initial_damping {
                if !(d.is_finite() && d >= 0.0) {
                    return Err(self.invalid(
                        &format!("variants.define.{name}.initial_damping"),
                        format!("{d} must be a finite number, 0 or more"),
                    ));
                }
                if def.mode == Mode::FrontendOnly {
                    return Err(self.invalid(
                        &format!("variants.define.{name}.initial_damping"),
                        "damps the back-end's iterations; `frontend_only` has no back-end",
                    ));
                }
            }
            if def.covariance == Some(CovarianceFrom::Solve)
                && !matches!(def.mode, Mode::WindowPrior | Mode::WindowPriorNofej)
            {
                return Err(self.invalid(
                    &format!("variants.define.{name}.covariance"),
                    "only a window with a prior (`window_prior`, `window_prior_nofej`) takes its covariances from its solve",
                ));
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

    /// Refuses a key that the rest of the configuration makes meaningless, naming it and
    /// why: a value that would be silently ignored is a mistake in the file (the noise of
    /// the other sensor model, the spacing of a random world). A key counts as given when
    /// it differs from its default (an `Option` that is set, a number that is not 0).
    fn check_ignored(&self) -> Result<()> {
        let c = &self.config;
        let ignored =
            |key: &str, why: &str| Err(self.invalid(key, format!("is ignored: {why}; remove it")));
        let s = &c.sensor;
        match s.model {
            SensorModel::Xy if s.range_sigma != 0.0 || s.bearing_sigma != 0.0 => {
                let key = if s.range_sigma != 0.0 {
                    "sensor.range_sigma"
                } else {
                    "sensor.bearing_sigma"
                };
                return ignored(
                    key,
                    "sensor.model = \"xy\" (the default) uses sensor.noise_sigma; set sensor.model = \"range_bearing\" to use it",
                );
            }
            SensorModel::RangeBearing if s.noise_sigma != 0.0 => {
                return ignored(
                    "sensor.noise_sigma",
                    "sensor.model = \"range_bearing\" uses sensor.range_sigma and sensor.bearing_sigma",
                );
            }
            _ => {}
        }
        let w = &c.world;
        let world_keys = [
            ("world.x_range", w.x_range.is_some()),
            ("world.y_range", w.y_range.is_some()),
            ("world.spacing", w.spacing.is_some()),
            ("world.density", w.density.is_some()),
            ("world.seed", w.seed.is_some()),
            ("world.file", w.file.is_some()),
        ];
        if c.dataset.is_some() {
            if let Some((key, _)) = world_keys.iter().find(|(_, given)| *given) {
                return ignored(
                    key,
                    "a dataset experiment takes its landmarks from the data",
                );
            }
        } else {
            let kind = format!("{:?}", w.kind).to_lowercase();
            let used_by = |key: &str| match key {
                "world.x_range" | "world.y_range" => w.kind != WorldKind::Csv,
                "world.spacing" => w.kind == WorldKind::Grid,
                "world.density" | "world.seed" => w.kind == WorldKind::Random,
                _ => w.kind == WorldKind::Csv,
            };
            if let Some((key, _)) = world_keys.iter().find(|(k, given)| *given && !used_by(k)) {
                return ignored(key, &format!("world.kind = \"{kind}\" does not use it"));
            }
            if !c.motion.waypoints.is_empty() && c.motion.trajectory != TrajectoryKind::Waypoints {
                return ignored(
                    "motion.waypoints",
                    "only trajectory = \"waypoints\" steers through waypoints",
                );
            }
        }
        if !c.odometry.enabled && c.odometry.sigma != [0.0; 3] {
            return ignored(
                "odometry.sigma",
                "odometry.enabled is false, so there is no odometry to weigh",
            );
        }
        Ok(())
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
