//! Datasets as step sources: the same [`Step`]s the simulator produces, so every variant,
//! the metrics and the recordings work on real data unchanged.
//!
//! - Victoria Park: each pose of the odometry chain is a step; `ODOMETRY` lines are its
//!   odometry (front-end prediction and back-end factors), `LANDMARK` lines its x/y
//!   observations. There is no ground truth: the reference is the batch solution of the
//!   whole dataset from the odometry initial guess, and it stands in for the truth.
//! - UTIAS MRCLAM: each measurement time of the chosen robot is a step; its range-bearing
//!   measurements are the observations, and the velocity commands since the previous step,
//!   integrated, are the odometry with their propagated covariance. Vicon ground truth,
//!   interpolated at the step time, is the truth; the surveyed landmarks are the true map.

use super::mrclam::{integrate_odometry, Mrclam, RobotData, TimedPose};
use super::victoria::VictoriaPark;
use super::DatasetError;
use crate::backend::batch::solve_graph_incremental;
use crate::config::{Config, DatasetConfig, DatasetKind, LmConfig};
use crate::geometry::{wrap_angle, Pose2};
use crate::graph::{dead_reckoning, Graph};
use crate::step::{Landmark, Observation, Source, Step};
use crate::text::TextError;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::collections::BTreeMap;
use std::num::NonZeroUsize;

/// What a dataset source adds to the steps.
#[derive(Debug, Clone)]
pub struct Loaded {
    pub source: Source,
    /// The known initial pose.
    pub initial: Pose2,
    /// Notes for the log (what was dropped, where the reference comes from).
    pub notes: Vec<String>,
}

/// Loads the configured dataset into steps; `reference` says whether to solve for the
/// reference of a dataset without ground truth (Victoria Park), which then stands in for
/// the truth (a one-shot solve of the dataset does not need it).
pub fn load(config: &Config, d: &DatasetConfig, reference: bool) -> Result<Loaded, DatasetError> {
    let dir = match &d.dir {
        Some(dir) => dir.clone(),
        None => super::require_data_dir()?,
    };
    if !dir.is_dir() {
        return Err(DatasetError::MissingDir { dir });
    }
    let mut loaded = match d.kind {
        DatasetKind::VictoriaPark => {
            let file = dir.join("victoria_park/victoria_park.txt");
            victoria(config, &VictoriaPark::load(&file)?, &file, reference)?
        }
        DatasetKind::Mrclam => {
            let m = dir.join("mrclam6");
            mrclam(config, d, &Mrclam::load(&m)?, &m)?
        }
    };
    if let Some(n) = d.max_steps {
        loaded.source.steps.truncate(n);
    }
    Ok(loaded)
}

/// The dead-reckoned poses of `steps` from `initial` must stay within
/// [`Config::MAX_COORDINATE`]: each odometry line is bounded, but a long drive of large ones
/// would otherwise overflow what the estimator composes from them.
fn check_odometry(
    path: &std::path::Path,
    steps: &[Step],
    initial: Pose2,
) -> Result<(), DatasetError> {
    let max = Config::MAX_COORDINATE;
    let mut pose = initial;
    for s in steps {
        if let Some(u) = &s.odometry {
            pose = pose.compose(u);
        }
        if !(pose.x.abs() <= max && pose.y.abs() <= max) {
            return Err(TextError::invalid(
                path,
                format!(
                    "the odometry, composed from the first pose, reaches ({:e}, {:e}) m at step {}, beyond ±{max:e} m, more than the estimator can hold",
                    pose.x, pose.y, s.index
                ),
            )
            .into());
        }
    }
    Ok(())
}

/// Victoria Park: steps along the odometry chain, with the batch solution as the reference.
pub fn victoria(
    config: &Config,
    vp: &VictoriaPark,
    path: &std::path::Path,
    reference: bool,
) -> Result<Loaded, DatasetError> {
    let chain = vp
        .pose_chain()
        .map_err(|message| TextError::invalid(path, message))?;
    let index: BTreeMap<usize, usize> = chain.iter().enumerate().map(|(k, &p)| (p, k)).collect();
    let mut steps: Vec<Step> = chain
        .iter()
        .enumerate()
        .map(|(k, _)| Step {
            index: k,
            time: k as f64 * config.motion.dt,
            odometry: None,
            odometry_sqrt_info: None,
            observations: Vec::new(),
            truth: None,
        })
        .collect();
    for o in &vp.odometry {
        if let Some(&k) = index.get(&o.to) {
            steps[k].odometry = Some(Vector3::from(o.delta));
        }
    }
    for o in &vp.observations {
        if let (Some(&k), Ok(id)) = (index.get(&o.pose), u32::try_from(o.landmark)) {
            steps[k].observations.push(Observation {
                id,
                z: Vector2::from(o.xy),
            });
        }
    }
    if vp.observations.is_empty() {
        return Err(TextError::invalid(
            path,
            "holds no LANDMARK records: there is no map to observe",
        )
        .into());
    }
    if let Some(n) = config.dataset.as_ref().and_then(|d| d.max_steps) {
        // Before the reference solve, which then covers these steps only.
        steps.truncate(n);
    }
    check_odometry(path, &steps, Pose2::new(0.0, 0.0, 0.0))?;
    let mut source = Source {
        landmarks: Vec::new(),
        steps,
    };
    let mut notes = Vec::new();
    if reference {
        let reference =
            reference_solution(config, &source).map_err(|source| DatasetError::Reference {
                path: path.to_path_buf(),
                source,
            })?;
        for (step, pose) in source.steps.iter_mut().zip(&reference.0) {
            step.truth = Some(*pose);
        }
        source.landmarks = reference.1;
        notes.push(format!(
            "Victoria Park has no ground truth: errors are against the full batch solution (χ² {:.1} after {} LM iterations, grown {} poses at a time from the odometry initial guess)",
            reference.2, reference.3, REFERENCE_CHUNK
        ));
    }
    Ok(Loaded {
        source,
        initial: Pose2::new(0.0, 0.0, 0.0),
        notes,
    })
}

/// The graph of a source with the dead-reckoning initial guess (poses composed from the
/// odometry from `initial`, landmarks from their first observation), pose 0 fixed.
pub fn odometry_graph(config: &Config, source: &Source, initial: Pose2) -> Graph {
    Graph::of_steps(
        config,
        &source.steps,
        &dead_reckoning(&source.steps, initial),
    )
}

/// Poses added per stage of the reference solve (see [`solve_graph_incremental`]).
pub const REFERENCE_CHUNK: NonZeroUsize = NonZeroUsize::new(500).expect("500 > 0");

/// Batch solution of the whole source, grown from the odometry initial guess: poses by
/// step, landmarks, final χ², iterations.
fn reference_solution(
    config: &Config,
    source: &Source,
) -> Result<(Vec<Pose2>, Vec<Landmark>, f64, usize), crate::backend::batch::SolveError> {
    let graph = odometry_graph(config, source, Pose2::new(0.0, 0.0, 0.0));
    let lm = LmConfig {
        max_iterations: 100,
        ..config.backend.lm.clone()
    };
    let sol = solve_graph_incremental(&graph, &lm, REFERENCE_CHUNK)?;
    let offset = source.steps.len();
    let poses = source
        .steps
        .iter()
        .map(|s| sol.states.pose(s.index))
        .collect();
    let landmarks = graph
        .landmarks
        .iter()
        .map(|(id, _)| Landmark {
            id: (id - offset) as u32,
            position: sol.states.landmark(*id),
        })
        .collect();
    Ok((
        poses,
        landmarks,
        sol.report.chi2_after,
        sol.report.iterations,
    ))
}

/// Ground truth at time `t` by linear interpolation (heading along the shorter arc), or
/// `None` outside the recorded interval.
pub fn interpolate(truth: &[TimedPose], t: f64) -> Option<Pose2> {
    let i = truth.partition_point(|p| p.t < t);
    let b = truth.get(i)?;
    if b.t == t || i == 0 {
        return (b.t == t).then(|| Pose2::new(b.x, b.y, b.theta));
    }
    let a = &truth[i - 1];
    let s = (t - a.t) / (b.t - a.t);
    Some(Pose2::new(
        a.x + s * (b.x - a.x),
        a.y + s * (b.y - a.y),
        wrap_angle(a.theta + s * wrap_angle(b.theta - a.theta)),
    ))
}

/// UTIAS MRCLAM: one step per measurement time of `robot`.
pub fn mrclam(
    config: &Config,
    d: &DatasetConfig,
    m: &Mrclam,
    dir: &std::path::Path,
) -> Result<Loaded, DatasetError> {
    let robot = d.robot;
    let data = m.load_robot(dir, robot)?;
    let groups = measurement_groups(&data);
    if groups.is_empty() {
        return Err(TextError::invalid(
            &dir.join(format!("Robot{robot}_Measurement.dat")),
            format!(
                "holds no detections of the landmarks of {} ({} of other robots and {} with unknown barcodes dropped): there are no steps",
                dir.join("Landmark_Groundtruth.dat").display(),
                data.dropped.other_robots,
                data.dropped.unknown_barcodes
            ),
        )
        .into());
    }
    // The first step is the first time with ground truth.
    let start = groups
        .iter()
        .position(|(t, _)| interpolate(&data.groundtruth, *t).is_some())
        .unwrap_or(0);
    let steps = mrclam_steps(config, d, &data, &groups[start..]);
    let initial = steps
        .first()
        .and_then(|s| s.truth)
        .unwrap_or(Pose2::new(0.0, 0.0, 0.0));
    let landmarks = m
        .landmarks
        .iter()
        .map(|l| Landmark {
            id: l.subject,
            position: Vector2::new(l.x, l.y),
        })
        .collect();
    check_odometry(
        &dir.join(format!("Robot{robot}_Odometry.dat")),
        &steps,
        initial,
    )?;
    let without_truth = steps.iter().filter(|s| s.truth.is_none()).count();
    Ok(Loaded {
        source: Source { landmarks, steps },
        initial,
        notes: vec![
            format!(
                "MRCLAM robot {robot}: {} measurements kept; dropped {} of other robots and {} with unknown barcodes",
                data.measurements.len(),
                data.dropped.other_robots,
                data.dropped.unknown_barcodes
            ),
            format!("{without_truth} steps fall outside the Vicon ground truth and have no error"),
        ],
    })
}

/// The robot's detections grouped by measurement time, as range-bearing observations.
fn measurement_groups(data: &RobotData) -> Vec<(f64, Vec<Observation>)> {
    let mut groups: Vec<(f64, Vec<Observation>)> = Vec::new();
    for meas in &data.measurements {
        let o = Observation {
            id: meas.subject,
            z: Vector2::new(meas.range, wrap_angle(meas.bearing)),
        };
        match groups.last_mut() {
            Some((t, obs)) if *t == meas.t => obs.push(o),
            _ => groups.push((meas.t, vec![o])),
        }
    }
    groups
}

/// One step per group, timed from the first: its observations, the interpolated ground
/// truth, and (from the second on) the odometry since the previous group.
fn mrclam_steps(
    config: &Config,
    d: &DatasetConfig,
    data: &RobotData,
    groups: &[(f64, Vec<Observation>)],
) -> Vec<Step> {
    let t0 = groups.first().map_or(0.0, |g| g.0);
    let floor = config.odometry.sigma.map(|s| s * s);
    let mut steps = Vec::with_capacity(groups.len());
    for (k, (t, obs)) in groups.iter().enumerate() {
        let (odometry, odometry_sqrt_info) = match k.checked_sub(1) {
            None => (None, None),
            Some(previous) => odometry_between(data, d, floor, groups[previous].0, *t),
        };
        steps.push(Step {
            index: k,
            time: t - t0,
            odometry,
            odometry_sqrt_info,
            observations: obs.clone(),
            truth: interpolate(&data.groundtruth, *t),
        });
    }
    steps
}

/// The odometry from `t0` to `t1` (the velocity commands integrated, the heading change
/// wrapped) and the square root of its information: the propagated covariance plus the
/// configured `floor` of variances on its diagonal, inverted and factorised (`None` if it is
/// not positive definite).
fn odometry_between(
    data: &RobotData,
    d: &DatasetConfig,
    floor: [f64; 3],
    t0: f64,
    t1: f64,
) -> (Option<Vector3<f64>>, Option<Matrix3<f64>>) {
    let (delta, cov) = integrate_odometry(&data.odometry, t0, t1, d.sigma_v, d.sigma_omega);
    let cov = Matrix3::from_fn(|i, j| cov[i][j]) + Matrix3::from_diagonal(&Vector3::from(floor));
    let sqrt = cov
        .try_inverse()
        .and_then(nalgebra::Cholesky::new)
        .map(|c| c.l().transpose());
    (
        Some(Vector3::new(delta[0], delta[1], wrap_angle(delta[2]))),
        sqrt,
    )
}

/// Rigid 2-D alignment (rotation and translation, least squares) of `estimate` onto `truth`
/// and the RMSE after it: the map error in the ground-truth frame.
pub fn aligned_rmse(pairs: &[(Vector2<f64>, Vector2<f64>)]) -> f64 {
    let n = pairs.len() as f64;
    if pairs.is_empty() {
        return f64::NAN;
    }
    let ce = pairs.iter().map(|p| p.0).sum::<Vector2<f64>>() / n;
    let ct = pairs.iter().map(|p| p.1).sum::<Vector2<f64>>() / n;
    let mut h = Matrix2::zeros();
    for (e, t) in pairs {
        h += (e - ce) * (t - ct).transpose();
    }
    let angle = (h[(0, 1)] - h[(1, 0)]).atan2(h[(0, 0)] + h[(1, 1)]);
    let r = crate::geometry::rotation(angle);
    let sum: f64 = pairs
        .iter()
        .map(|(e, t)| (r * (e - ce) + ct - t).norm_squared())
        .sum();
    (sum / n).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolation_follows_the_shorter_arc() {
        let truth = [
            TimedPose {
                t: 0.0,
                x: 0.0,
                y: 0.0,
                theta: 3.0,
            },
            TimedPose {
                t: 1.0,
                x: 2.0,
                y: 4.0,
                theta: -3.0,
            },
        ];
        let p = interpolate(&truth, 0.5).unwrap();
        assert!((p.x - 1.0).abs() < 1e-12 && (p.y - 2.0).abs() < 1e-12);
        assert!(p.theta.abs() > 3.1, "{}", p.theta);
        assert!(interpolate(&truth, -0.1).is_none() && interpolate(&truth, 1.1).is_none());
        assert_eq!(interpolate(&truth, 1.0).unwrap().x, 2.0);
    }

    #[test]
    fn alignment_removes_a_rigid_motion() {
        let truth: Vec<Vector2<f64>> = (0..6)
            .map(|i| Vector2::new(i as f64, (i * i) as f64 * 0.3))
            .collect();
        let moved = Pose2::new(2.0, -1.0, 0.8);
        let pairs: Vec<_> = truth
            .iter()
            .map(|t| (moved.transform_point(t), *t))
            .collect();
        assert!(aligned_rmse(&pairs) < 1e-12);
        let mut noisy = pairs.clone();
        noisy[0].0.x += 0.5;
        assert!(aligned_rmse(&noisy) > 0.05);
    }
}
