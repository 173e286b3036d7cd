//! Accuracy, consistency and cost of a run, computed from snapshots.
//!
//! - Online error: the latest estimate at each step against the truth at that step.
//! - Final trajectory error: after the run, every pose's last estimate against the truth.
//! - Relative pose error over `Δ` steps: `(x̂ₖ⁻¹ x̂ₖ₊Δ) ⊟ (xₖ⁻¹ xₖ₊Δ)` on the final trajectory.
//! - NEES of the latest pose, `eᵀ Σ⁻¹ e` with `e = p̂ ⊟ p` (heading wrapped), 3 dof, and of
//!   each window landmark, 2 dof (averaged over the window's landmarks at each step).
//! - Heading NEES of the latest pose, `e_θ² / Σ_θθ` (1 dof): the direction a linearisation
//!   at the wrong point makes overconfident first, judged on its own.

use crate::estimator::Snapshot;
use crate::geometry::Pose2;
use nalgebra::Vector2;
use serde::Serialize;
use std::collections::HashMap;

/// Errors of one step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepMetrics {
    pub position_error: Option<f64>,
    pub heading_error: Option<f64>,
    pub pose_nees: Option<f64>,
    /// `e_θ² / Σ_θθ` of the latest pose (1 dof).
    pub heading_nees: Option<f64>,
    /// Mean NEES of the window landmarks that have a covariance and a known truth.
    pub landmark_nees: Option<f64>,
}

/// True landmark positions by ID, when known.
pub type LandmarkTruth = HashMap<u32, Vector2<f64>>;

impl StepMetrics {
    pub fn of(snapshot: &Snapshot, landmarks: &LandmarkTruth) -> Self {
        let mut sum = 0.0;
        let mut n = 0usize;
        for l in &snapshot.window_landmarks {
            let (Some(c), Some(t)) = (l.covariance, landmarks.get(&l.id)) else {
                continue;
            };
            if let Some(info) = c.try_inverse() {
                let e = l.position - t;
                let v = (e.transpose() * info * e)[0];
                if v.is_finite() {
                    sum += v;
                    n += 1;
                }
            }
        }
        let landmark_nees = (n > 0).then(|| sum / n as f64);
        let Some(truth) = snapshot.truth else {
            return Self {
                landmark_nees,
                ..Self::default()
            };
        };
        let e = snapshot.estimate.boxminus(&truth);
        let pose_nees = snapshot
            .covariance
            .and_then(|c| c.try_inverse())
            .map(|info| (e.transpose() * info * e)[0])
            .filter(|v| v.is_finite());
        let heading_nees = snapshot
            .covariance
            .map(|c| e.z * e.z / c[(2, 2)])
            .filter(|v| v.is_finite());
        Self {
            position_error: Some(e.xy().norm()),
            heading_error: Some(e.z.abs()),
            pose_nees,
            heading_nees,
            landmark_nees,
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
    /// RMSE of the relative pose error over `rpe_delta` steps: translation (m), heading (rad).
    pub rpe_position_rmse: f64,
    pub rpe_heading_rmse: f64,
    /// Mean NEES of the latest pose over the steps where it has a covariance (3 dof).
    pub mean_pose_nees: f64,
    /// Mean landmark NEES over the steps where it is defined (2 dof).
    pub mean_landmark_nees: f64,
    pub mean_iterations: f64,
    pub mean_step_ms: f64,
    pub max_step_ms: f64,
    /// χ² of the back-end objective after the last solve (front-end's for `frontend_only`).
    pub final_cost: f64,
    pub tracking_losses: usize,
    /// Landmark states observed again after more than `W` steps unseen (0 for variants
    /// whose states do not outlive the window).
    pub loop_closures: usize,
    /// RMSE of the final map against the true landmarks after the rigid alignment that
    /// fits them best (metres; NaN without true landmarks): the map's shape error.
    pub aligned_map_rmse: f64,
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
    lm_nees_sum: f64,
    lm_nees_count: usize,
    iterations: usize,
    solves: usize,
    step_ms: Vec<f64>,
    final_cost: f64,
    tracking_losses: usize,
    loop_closures: usize,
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
        if let Some(n) = m.landmark_nees {
            self.lm_nees_sum += n;
            self.lm_nees_count += 1;
        }
        self.step_ms.push(snapshot.timing.step_ms());
        if let Some(r) = snapshot.backend.as_ref().or(snapshot.frontend.as_ref()) {
            self.final_cost = r.chi2_after;
            self.iterations += r.iterations;
            self.solves += 1;
        }
        self.tracking_losses += usize::from(snapshot.tracking_lost);
        self.loop_closures = snapshot.loop_closures.unwrap_or(0);
    }

    /// Closes the run with every pose's final estimate and the true trajectory.
    pub fn finish(
        &self,
        variant: &str,
        trajectory: &[(usize, Pose2)],
        truth: &[Pose2],
        rpe_delta: usize,
    ) -> RunSummary {
        let mean = |sum: f64, n: usize| if n == 0 { f64::NAN } else { sum / n as f64 };
        let (rpe_position_rmse, rpe_heading_rmse) =
            relative_pose_rmse(trajectory, truth, rpe_delta);
        RunSummary {
            variant: variant.to_string(),
            steps: self.steps,
            online_position_rmse: rms(self.position_sq, self.with_truth),
            online_heading_rmse: rms(self.heading_sq, self.with_truth),
            final_position_rmse: final_position_rmse(trajectory, truth),
            rpe_position_rmse,
            rpe_heading_rmse,
            mean_pose_nees: mean(self.nees_sum, self.nees_count),
            mean_landmark_nees: mean(self.lm_nees_sum, self.lm_nees_count),
            mean_iterations: mean(self.iterations as f64, self.solves),
            mean_step_ms: self.step_ms.iter().sum::<f64>() / self.step_ms.len().max(1) as f64,
            max_step_ms: self.step_ms.iter().cloned().fold(0.0, f64::max),
            final_cost: self.final_cost,
            tracking_losses: self.tracking_losses,
            loop_closures: self.loop_closures,
            aligned_map_rmse: f64::NAN,
        }
    }
}

/// RMSE of the positions of `trajectory` (step, pose) against `truth[step]`.
pub fn final_position_rmse(trajectory: &[(usize, Pose2)], truth: &[Pose2]) -> f64 {
    let errs: Vec<f64> = trajectory
        .iter()
        .filter_map(|(k, p)| {
            truth
                .get(*k)
                .map(|t| (p.translation() - t.translation()).norm_squared())
        })
        .collect();
    rms(errs.iter().sum(), errs.len())
}

/// RMSE of the relative pose error over `delta` steps, (translation, heading).
pub fn relative_pose_rmse(
    trajectory: &[(usize, Pose2)],
    truth: &[Pose2],
    delta: usize,
) -> (f64, f64) {
    let by_step: HashMap<usize, Pose2> = trajectory.iter().copied().collect();
    let (mut t2, mut h2, mut n) = (0.0, 0.0, 0usize);
    // Summed in step order, so that every process of one build gives the same sum (a hash
    // map's order is not).
    let mut steps: Vec<(&usize, &Pose2)> = by_step.iter().collect();
    steps.sort_unstable_by_key(|(k, _)| **k);
    for (&k, a) in steps {
        let (Some(b), Some(ta), Some(tb)) = (
            by_step.get(&(k + delta)),
            truth.get(k),
            truth.get(k + delta),
        ) else {
            continue;
        };
        let est = a.between(b);
        let tru = ta.between(tb);
        let e = Pose2::from_vector(&est).boxminus(&Pose2::from_vector(&tru));
        t2 += e.xy().norm_squared();
        h2 += e.z * e.z;
        n += 1;
    }
    (rms(t2, n), rms(h2, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    #[test]
    fn relative_pose_error_ignores_a_rigid_offset() {
        let truth: Vec<Pose2> = (0..20)
            .map(|k| Pose2::new(k as f64, (k as f64 * 0.3).sin(), 0.1 * k as f64))
            .collect();
        // The same trajectory moved and rotated as a whole: zero relative error.
        let moved = Pose2::new(3.0, -1.0, 0.7);
        let traj: Vec<(usize, Pose2)> = truth
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let t = moved.transform_point(&p.translation());
                (k, Pose2::new(t.x, t.y, p.theta + moved.theta))
            })
            .collect();
        let (t, h) = relative_pose_rmse(&traj, &truth, 5);
        assert!(t < 1e-12 && h < 1e-12, "{t} {h}");
        // A heading error on one pose shows up in the pairs that use it.
        let mut bent = traj.clone();
        bent[10].1.theta += 0.1;
        let (_, h) = relative_pose_rmse(&bent, &truth, 5);
        assert!(h > 0.01);
    }

    #[test]
    fn nees_of_a_known_gaussian_averages_to_its_dimension() {
        use crate::estimator::{LandmarkEstimate, Snapshot};
        use nalgebra::{Matrix2, Matrix3, Vector3};
        use rand::SeedableRng;
        use rand_distr::{Distribution, StandardNormal};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        // Correlated covariances; errors drawn as L·n with L Lᵀ = Σ.
        let cov3 = Matrix3::new(0.04, 0.01, 0.002, 0.01, 0.09, -0.003, 0.002, -0.003, 0.01);
        let cov2 = Matrix2::new(0.02, -0.005, -0.005, 0.03);
        let (l3, l2) = (cov3.cholesky().unwrap().l(), cov2.cholesky().unwrap().l());
        let truth = Pose2::new(1.0, 2.0, 3.1);
        let landmarks: LandmarkTruth = [(4, Vector2::new(5.0, -1.0))].into_iter().collect();
        let n = 20000;
        let (mut pose_sum, mut lm_sum, mut heading_sum) = (0.0, 0.0, 0.0);
        for _ in 0..n {
            let mut draw = || -> f64 { StandardNormal.sample(&mut rng) };
            let e3 = l3 * Vector3::new(draw(), draw(), draw());
            let e2 = l2 * Vector2::new(draw(), draw());
            let snapshot = Snapshot {
                truth: Some(truth),
                // Heading wraps across ±π here: the NEES must use the wrapped error.
                estimate: truth.boxplus(&e3),
                covariance: Some(cov3),
                window_landmarks: vec![LandmarkEstimate {
                    id: 4,
                    position: landmarks[&4] + e2,
                    covariance: Some(cov2),
                }],
                ..Snapshot::default()
            };
            let m = StepMetrics::of(&snapshot, &landmarks);
            pose_sum += m.pose_nees.unwrap();
            heading_sum += m.heading_nees.unwrap();
            lm_sum += m.landmark_nees.unwrap();
        }
        // Standard errors: sqrt(2·3/n) ≈ 0.017 and sqrt(2·2/n) ≈ 0.014.
        assert!(
            (pose_sum / n as f64 - 3.0).abs() < 0.06,
            "{}",
            pose_sum / n as f64
        );
        // The heading alone is a 1-dof χ²: standard error sqrt(2/n) ≈ 0.01.
        assert!(
            (heading_sum / n as f64 - 1.0).abs() < 0.04,
            "{}",
            heading_sum / n as f64
        );
        assert!(
            (lm_sum / n as f64 - 2.0).abs() < 0.05,
            "{}",
            lm_sum / n as f64
        );
    }

    #[test]
    fn final_rmse_pairs_poses_by_step() {
        let truth = vec![Pose2::new(0.0, 0.0, 0.0), Pose2::new(1.0, 0.0, 0.0)];
        let traj = vec![
            (1, Pose2::new(1.0, 3.0, 0.0)),
            (0, Pose2::new(4.0, 0.0, 0.0)),
        ];
        assert_relative_eq!(final_position_rmse(&traj, &truth), (12.5f64).sqrt());
        assert!(final_position_rmse(&[], &truth).is_nan());
    }
}
