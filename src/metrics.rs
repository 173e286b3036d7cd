//! Accuracy, consistency and cost of a run, computed from snapshots.
//!
//! - Online error: the latest estimate at each step against the truth at that step.
//! - Final trajectory error: after the run, every pose's last estimate against the truth.
//! - NEES of the latest pose, `eᵀ Σ⁻¹ e` with `e = p̂ ⊟ p` (heading wrapped), 3 dof.

use crate::estimator::Snapshot;
use crate::geometry::Pose2;
use serde::Serialize;

/// Errors of one step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepMetrics {
    pub position_error: Option<f64>,
    pub heading_error: Option<f64>,
    pub pose_nees: Option<f64>,
}

impl StepMetrics {
    pub fn of(snapshot: &Snapshot) -> Self {
        let Some(truth) = snapshot.truth else {
            return Self::default();
        };
        let e = snapshot.estimate.boxminus(&truth);
        let pose_nees = snapshot
            .covariance
            .and_then(|c| c.try_inverse())
            .map(|info| (e.transpose() * info * e)[0])
            .filter(|v| v.is_finite());
        Self {
            position_error: Some(e.xy().norm()),
            heading_error: Some(e.z.abs()),
            pose_nees,
        }
    }
}

/// The summary row of one variant's run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunSummary {
    pub variant: String,
    pub steps: usize,
    /// RMSE of the online position error, metres.
    pub online_position_rmse: f64,
    /// RMSE of the online heading error, radians.
    pub online_heading_rmse: f64,
    /// RMSE of every pose's final estimate, metres.
    pub final_position_rmse: f64,
    /// Mean NEES of the latest pose over the steps where it has a covariance.
    pub mean_pose_nees: f64,
    pub mean_step_ms: f64,
    pub max_step_ms: f64,
    /// χ² of the back-end objective after the last solve (front-end's for `frontend_only`).
    pub final_cost: f64,
    pub tracking_losses: usize,
}

/// Collects per-step values over a run.
#[derive(Debug, Default, Clone)]
pub struct Accumulator {
    steps: usize,
    position_sq: f64,
    heading_sq: f64,
    with_truth: usize,
    nees_sum: f64,
    nees_count: usize,
    step_ms: Vec<f64>,
    final_cost: f64,
    tracking_losses: usize,
}

fn rms(sum_sq: f64, n: usize) -> f64 {
    if n == 0 {
        f64::NAN
    } else {
        (sum_sq / n as f64).sqrt()
    }
}

impl Accumulator {
    pub fn push(&mut self, snapshot: &Snapshot, m: &StepMetrics) {
        self.steps += 1;
        if let (Some(p), Some(h)) = (m.position_error, m.heading_error) {
            self.position_sq += p * p;
            self.heading_sq += h * h;
            self.with_truth += 1;
        }
        if let Some(n) = m.pose_nees {
            self.nees_sum += n;
            self.nees_count += 1;
        }
        self.step_ms.push(snapshot.timing.step_ms());
        if let Some(r) = snapshot.backend.as_ref().or(snapshot.frontend.as_ref()) {
            self.final_cost = r.chi2_after;
        }
        self.tracking_losses += usize::from(snapshot.tracking_lost);
    }

    /// Closes the run with every pose's final estimate and the true trajectory.
    pub fn finish(&self, variant: &str, trajectory: &[(usize, Pose2)], truth: &[Pose2]) -> RunSummary {
        RunSummary {
            variant: variant.to_string(),
            steps: self.steps,
            online_position_rmse: rms(self.position_sq, self.with_truth),
            online_heading_rmse: rms(self.heading_sq, self.with_truth),
            final_position_rmse: final_position_rmse(trajectory, truth),
            mean_pose_nees: if self.nees_count == 0 {
                f64::NAN
            } else {
                self.nees_sum / self.nees_count as f64
            },
            mean_step_ms: self.step_ms.iter().sum::<f64>() / self.step_ms.len().max(1) as f64,
            max_step_ms: self.step_ms.iter().cloned().fold(0.0, f64::max),
            final_cost: self.final_cost,
            tracking_losses: self.tracking_losses,
        }
    }
}

/// RMSE of the positions of `trajectory` (step, pose) against `truth[step]`.
pub fn final_position_rmse(trajectory: &[(usize, Pose2)], truth: &[Pose2]) -> f64 {
    let errs: Vec<f64> = trajectory
        .iter()
        .filter_map(|(k, p)| truth.get(*k).map(|t| (p.translation() - t.translation()).norm_squared()))
        .collect();
    rms(errs.iter().sum(), errs.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn final_rmse_pairs_poses_by_step() {
        let truth = vec![Pose2::new(0.0, 0.0, 0.0), Pose2::new(1.0, 0.0, 0.0)];
        let traj = vec![(1, Pose2::new(1.0, 3.0, 0.0)), (0, Pose2::new(4.0, 0.0, 0.0))];
        assert_relative_eq!(final_position_rmse(&traj, &truth), (12.5f64).sqrt());
        assert!(final_position_rmse(&[], &truth).is_nan());
    }
}
