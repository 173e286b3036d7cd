//! What one step logs: the map entities (truth, estimate, window, ellipses, tracked
//! landmarks, observations), the metric curves and the log lines, gathered per entity over
//! a block of steps.

use super::columns::{
    covariances, row_major, xy, Arrows, BlockChunk, Entity, Lines, Points, Series, Strips, Time,
};
use super::{COVARIANCE, MAP, MAP_COVARIANCE, OBSERVATION, TRACKED, TRUTH, WINDOW};
use crate::estimator::{Event, Snapshot};
use crate::metrics::StepMetrics;
use nalgebra::{Matrix2, SymmetricEigen};
use rerun::{SerializationResult, TextLogLevel};
use std::collections::BTreeMap;

/// χ² quantile for 95 % with 2 degrees of freedom: ellipses of `xᵀ P⁻¹ x = 5.991`.
pub(super) const CHI2_2DOF_95: f64 = 5.991_464_547_107_979;

/// Segments of an ellipse's polyline.
pub(super) const ELLIPSE_SEGMENTS: usize = 36;

/// `(cos a, sin a)` at the `ELLIPSE_SEGMENTS + 1` angles an ellipse's polyline passes
/// through, computed once.
pub(super) fn unit_circle() -> &'static [(f64, f64); ELLIPSE_SEGMENTS + 1] {
    static CIRCLE: std::sync::OnceLock<[(f64, f64); ELLIPSE_SEGMENTS + 1]> =
        std::sync::OnceLock::new();
    CIRCLE.get_or_init(|| {
        std::array::from_fn(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / ELLIPSE_SEGMENTS as f64;
            (a.cos(), a.sin())
        })
    })
}

/// The points of the 95 % confidence ellipse of a 2-D Gaussian, closed (the last is the
/// first); none unless the covariance is finite.
pub(super) fn ellipse_points(
    center: &nalgebra::Vector2<f64>,
    cov: &Matrix2<f64>,
) -> Option<impl Iterator<Item = [f32; 2]>> {
    if cov.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let eig = SymmetricEigen::new(*cov);
    let axes = eig.eigenvalues.map(|l| (CHI2_2DOF_95 * l.max(0.0)).sqrt());
    let center = *center;
    Some(unit_circle().iter().map(move |&(c, s)| {
        let local = nalgebra::Vector2::new(axes[0] * c, axes[1] * s);
        xy(&(center + eig.eigenvectors * local))
    }))
}

#[cfg(test)]
/// The 95 % confidence ellipse of a 2-D Gaussian as a closed polyline.
pub fn ellipse(center: &nalgebra::Vector2<f64>, cov: &Matrix2<f64>) -> Option<Vec<[f32; 2]>> {
    ellipse_points(center, cov).map(Iterator::collect)
}

/// What the recorder logs per step, gathered over a block of steps and sent as one chunk per
/// entity: a log call per entity and step (a message to the SDK's batching thread, a
/// serialisation per row) costs more than the data.
#[derive(Default)]
pub(super) struct Block {
    pub(super) truth_pose: Entity<Arrows>,
    pub(super) estimate_pose: Entity<Arrows>,
    pub(super) window_poses: Entity<Arrows>,
    pub(super) pose_covariance: Entity<Strips>,
    pub(super) window_landmarks: Entity<Points>,
    pub(super) landmark_covariance: Entity<Strips>,
    pub(super) map_landmarks: Entity<Points>,
    pub(super) map_covariance: Entity<Strips>,
    pub(super) tracked: Entity<Points>,
    pub(super) observations: Entity<Strips>,
    /// `metrics/<path>` by path.
    pub(super) metrics: BTreeMap<&'static str, Entity<Series>>,
    /// `world/<name>/trajectory/<chunk>` by name and chunk.
    pub(super) trajectories: BTreeMap<(&'static str, usize), Entity<Strips>>,
    pub(super) log: Entity<Lines>,
}

impl Block {
    /// The map entities of one step (trajectories are added by [`Recorder::log_step`]).
    /// Sizes (radii, arrow lengths) are in metres times `scale`, the scene's size; the
    /// estimate is drawn in `estimate`.
    pub(super) fn world(&mut self, t: Time, s: &Snapshot, scale: f64, estimate: [u8; 4]) {
        let r = |radius: f32| radius * scale as f32;
        if let Some(truth) = &s.truth {
            self.truth_pose
                .row(t)
                .poses(std::iter::once(truth), 0.6 * scale, TRUTH, r(0.025));
        }
        let est = &s.estimate;
        let row = self.estimate_pose.row(t);
        row.poses(std::iter::once(est), 0.6 * scale, estimate, r(0.06));
        row.pose.push([est.x, est.y, est.theta]);
        // Empty when there is none.
        row.covariance.push(s.covariance.iter().flat_map(row_major));

        // Window poses with their covariances (row-major 3x3 each).
        let wp = &s.window_poses;
        let row = self.window_poses.row(t);
        row.poses(wp.iter().map(|e| &e.pose), 0.35 * scale, WINDOW, r(0.025));
        row.steps.push(wp.iter().map(|e| e.step as u32));
        row.covariance.push_opt(covariances::<3, 9>(
            wp.iter().map(|e| e.covariance.as_ref()),
        ));
        self.pose_covariance.row(t).row(
            wp.iter().filter_map(|e| {
                let c = e.covariance?.fixed_view::<2, 2>(0, 0).into_owned();
                ellipse_points(&e.pose.translation(), &c)
            }),
            COVARIANCE,
            r(0.02),
        );

        let wl = &s.window_landmarks;
        let row = self.window_landmarks.row(t);
        row.labelled(
            wl.iter().map(|l| (l.id, &l.position)),
            WINDOW,
            r(0.08),
            false,
        );
        row.covariance.push_opt(covariances::<2, 4>(
            wl.iter().map(|l| l.covariance.as_ref()),
        ));
        self.landmark_covariance.row(t).row(
            wl.iter()
                .filter_map(|l| ellipse_points(&l.position, l.covariance.as_ref()?)),
            COVARIANCE,
            r(0.016),
        );

        if let Some(map) = &s.map_landmarks {
            let row = self.map_landmarks.row(t);
            row.labelled(map.iter().map(|l| (l.id, &l.position)), MAP, r(0.07), false);
            row.covariance.push_opt(covariances::<2, 4>(
                map.iter().map(|l| l.covariance.as_ref()),
            ));
            self.map_covariance.row(t).row(
                map.iter()
                    .filter_map(|l| ellipse_points(&l.position, l.covariance.as_ref()?)),
                MAP_COVARIANCE,
                r(0.012),
            );
        }

        // IDs on hover only: shown, the labels covered the robot.
        let row = self.tracked.row(t);
        row.labelled(
            s.tracked.iter().map(|(id, l)| (*id, l)),
            TRACKED,
            r(0.1),
            false,
        );
        row.draw_order.one(25.0f32);

        let origin = xy(&est.translation());
        let row = self.observations.row(t);
        row.row(
            s.observations
                .iter()
                .map(|o| [origin, xy(&s.sensor.landmark(est, &o.z))]),
            OBSERVATION,
            r(0.008),
        );
        row.ids.push(s.observations.iter().map(|o| o.id));
    }

    /// The curves of one step.
    pub(super) fn metrics(&mut self, t: Time, s: &Snapshot, m: &StepMetrics, timing: bool) {
        use crate::solver::FactorKind;
        let mut scalar = |path: &'static str, v: f64| {
            self.metrics.entry(path).or_default().row(t).scalars.one(v);
        };
        if let Some(e) = m.position_error {
            scalar("error/position", e);
        }
        if let Some(e) = m.heading_error {
            scalar("error/heading", e);
        }
        if let Some(n) = m.pose_nees {
            scalar("nees/pose", n);
        }
        if let Some(n) = m.landmark_nees {
            scalar("nees/landmarks", n);
        }
        if let Some(o) = &s.observability {
            scalar("observability/translation", o.translation());
            scalar("observability/rotation", o.rotation);
        }
        if let Some(r) = s.backend.as_ref().or(s.frontend.as_ref()) {
            scalar("residual/before", r.chi2_before.sqrt());
            scalar("residual/after", r.chi2_after.sqrt());
            let kind = |k| r.chi2_by_kind.get(k);
            scalar("residual/observation", kind(FactorKind::Observation));
            scalar(
                "residual/prior",
                kind(FactorKind::Prior) + kind(FactorKind::Gauge),
            );
            scalar("cost", r.chi2_after);
            scalar("iterations", r.iterations as f64);
        }
        if let Some(n) = s.loop_closures {
            scalar("loop_closures", n as f64);
        }
        if let Some(map) = &s.map_landmarks {
            scalar("window/map_landmarks", map.len() as f64);
        }
        scalar("window/poses", s.window_poses.len() as f64);
        scalar("window/landmarks", s.window_landmarks.len() as f64);
        if timing {
            scalar("time/step_ms", s.timing.step_ms());
            scalar("time/frontend_ms", s.timing.frontend_ms);
            scalar("time/backend_ms", s.timing.backend_ms);
            scalar("time/covariance_ms", s.timing.covariance_ms);
        }
    }

    /// The log lines of one step's events (its loop closures on one line).
    pub(super) fn events(&mut self, t: Time, s: &Snapshot) {
        let closures: Vec<(u32, usize)> = s
            .events
            .iter()
            .filter_map(|e| match e {
                Event::LoopClosure {
                    landmark,
                    unseen_steps,
                } => Some((*landmark, *unseen_steps)),
                _ => None,
            })
            .collect();
        if !closures.is_empty() {
            let list: Vec<String> = closures
                .iter()
                .map(|(id, gap)| format!("{id} ({gap} steps)"))
                .collect();
            let row = self.log.row(t);
            row.text.one(format!(
                "step {}: loop closure: {} landmark{} seen again after more than the window: {}",
                s.step,
                closures.len(),
                if closures.len() == 1 { "" } else { "s" },
                list.join(", ")
            ));
            row.level.one(TextLogLevel::INFO);
        }
        for e in &s.events {
            let (text, level) = match e {
                Event::LoopClosure { .. } => continue,
                Event::TrackingLost { tracked } => (
                    format!(
                        "step {}: tracking lost ({tracked} usable landmarks); kept the prediction",
                        s.step
                    ),
                    TextLogLevel::WARN,
                ),
                Event::Marginalized(r) => (
                    format!(
                        "step {}: marginalised pose {} and {} landmarks {:?}; prior now spans {} dims",
                        s.step,
                        r.pose,
                        r.landmarks.len(),
                        r.landmarks,
                        r.prior_dim
                    ),
                    TextLogLevel::DEBUG,
                ),
                Event::Dropped(r) => (
                    format!(
                        "step {}: dropped pose {} and {} landmarks {:?} without a prior",
                        s.step,
                        r.pose,
                        r.landmarks.len(),
                        r.landmarks
                    ),
                    TextLogLevel::DEBUG,
                ),
                Event::SolveFailed { stage, reason } => (
                    format!("step {}: {stage} LM failed: {reason}", s.step),
                    TextLogLevel::ERROR,
                ),
            };
            let row = self.log.row(t);
            row.text.one(text);
            row.level.one(level);
        }
    }

    /// Every entity's rows as chunks, in a fixed order, the metric curves' only if `series`;
    /// what is taken is empty afterwards.
    pub(super) fn take(&mut self, series: bool) -> SerializationResult<Vec<BlockChunk>> {
        let fixed = [
            self.truth_pose.take("world/truth/pose".into()),
            self.estimate_pose.take("world/estimate/pose".into()),
            self.window_poses.take("world/window/poses".into()),
            self.pose_covariance
                .take("world/window/pose_covariance".into()),
            self.window_landmarks.take("world/window/landmarks".into()),
            self.landmark_covariance
                .take("world/window/landmark_covariance".into()),
            self.map_landmarks.take("world/map/landmarks".into()),
            self.map_covariance
                .take("world/map/landmark_covariance".into()),
            self.tracked.take("world/frontend/tracked".into()),
            self.observations.take("world/observations".into()),
            self.log.take("log".into()),
        ];
        let metrics = self
            .metrics
            .iter_mut()
            .filter(|_| series)
            .map(|(path, e)| e.take(format!("metrics/{path}")));
        let trajectories = std::mem::take(&mut self.trajectories)
            .into_iter()
            .map(|((name, chunk), mut e)| e.take(format!("world/{name}/trajectory/{chunk:05}")));
        fixed
            .into_iter()
            .chain(metrics)
            .chain(trajectories)
            .filter_map(std::result::Result::transpose)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector2;

    #[test]
    fn ellipses_are_closed_and_on_the_95_percent_contour() {
        let center = Vector2::new(1.0, -2.0);
        let cov = Matrix2::new(0.5, 0.2, 0.2, 0.3);
        let points = ellipse(&center, &cov).unwrap();
        assert_eq!(points.len(), ELLIPSE_SEGMENTS + 1);
        assert_eq!(points.first(), points.last());
        let inv = cov.try_inverse().unwrap();
        for p in points {
            let d = Vector2::new(p[0] as f64, p[1] as f64) - center;
            assert!(((d.transpose() * inv * d)[0] - CHI2_2DOF_95).abs() < 1e-4);
        }
        assert!(ellipse(&center, &Matrix2::new(f64::NAN, 0.0, 0.0, 1.0)).is_none());
    }
}
