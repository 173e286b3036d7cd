//! Validation of an experiment: values that parse but make no sense (negative noise, a
//! window shorter than 2, NaN) are errors that name the key and the reason.

use super::{Experiment, LmConfig, Mode, SensorModel, TrajectoryKind, WorldKind};
use crate::error::Result;

impl Experiment {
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
        if b.max_landmarks == Some(0) {
            return Err(self.invalid("backend.max_landmarks", "must be at least 1"));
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
}
