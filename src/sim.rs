//! The simulator: a landmark world (grid, random or from a CSV file), a robot driven along a
//! circle, a figure eight or waypoints with optional process noise, a sensor that measures
//! landmarks in range (x/y in its frame, or range and bearing) with Gaussian noise, and
//! noisy odometry. It produces the same [`Step`]s that a
//! dataset would, with ground truth attached.

use crate::config::{Config, TrajectoryKind, WorldKind};
use crate::geometry::{observe, wrap_angle, Pose2, SensorModel};
use crate::step::{Landmark, Observation, Source, Step};
use nalgebra::{Vector2, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

/// Independent random streams, so that enabling one source of noise leaves the draws of the
/// others unchanged. Measurement noise uses the seed itself.
fn stream(seed: u64, k: u64) -> StdRng {
    StdRng::seed_from_u64(seed.wrapping_add(k.wrapping_mul(0x9E37_79B9_7F4A_7C15)))
}

const WORLD_STREAM: u64 = 1;
const PROCESS_STREAM: u64 = 2;
const ODOMETRY_STREAM: u64 = 3;
const MISS_STREAM: u64 = 4;

/// The landmarks of the configured world.
pub fn landmarks(config: &Config) -> Vec<Landmark> {
    let w = &config.world;
    let (x, y) = (w.x_range.unwrap_or_default(), w.y_range.unwrap_or_default());
    match w.kind {
        WorldKind::Grid => {
            let spacing = w.spacing.unwrap_or(1.0);
            let count = |r: [f64; 2]| ((r[1] - r[0]) / spacing + 1e-9).floor() as u32 + 1;
            let (nx, ny) = (count(x), count(y));
            let mut out = Vec::with_capacity((nx * ny) as usize);
            for i in 0..nx {
                for j in 0..ny {
                    out.push(Landmark {
                        id: i * ny + j,
                        position: Vector2::new(
                            x[0] + f64::from(i) * spacing,
                            y[0] + f64::from(j) * spacing,
                        ),
                    });
                }
            }
            out
        }
        WorldKind::Random => {
            let area = (x[1] - x[0]) * (y[1] - y[0]);
            let n = (area * w.density.unwrap_or(0.0)).round() as u32;
            let mut rng = stream(w.seed.unwrap_or(config.seed), WORLD_STREAM);
            (0..n)
                .map(|id| Landmark {
                    id,
                    position: Vector2::new(
                        x[0] + (x[1] - x[0]) * rng.random::<f64>(),
                        y[0] + (y[1] - y[0]) * rng.random::<f64>(),
                    ),
                })
                .collect()
        }
        WorldKind::Csv => w
            .loaded
            .iter()
            .map(|&(id, p)| Landmark {
                id,
                position: Vector2::new(p[0], p[1]),
            })
            .collect(),
    }
}

/// The commanded control at a step, given the true pose (waypoints steer towards the next
/// waypoint; `next` is the index of the waypoint being driven to).
fn command(config: &Config, step: usize, pose: &Pose2, next: &mut usize) -> Vector3<f64> {
    let m = &config.motion;
    let u = Vector3::from(m.control);
    match m.trajectory {
        TrajectoryKind::Circle => u,
        TrajectoryKind::FigureEight => {
            let per_turn = (2.0 * std::f64::consts::PI / u.z.abs()).round().max(1.0) as usize;
            let sign = if (step / per_turn).is_multiple_of(2) {
                1.0
            } else {
                -1.0
            };
            Vector3::new(u.x, u.y, sign * u.z)
        }
        TrajectoryKind::Waypoints => {
            let n = m.waypoints.len();
            for _ in 0..n {
                let w = m.waypoints[*next % n];
                if (Vector2::new(w[0], w[1]) - pose.translation()).norm() > u.x {
                    break;
                }
                *next += 1;
            }
            let w = m.waypoints[*next % n];
            let bearing = (w[1] - pose.y).atan2(w[0] - pose.x);
            let turn = wrap_angle(bearing - pose.theta).clamp(-u.z.abs(), u.z.abs());
            Vector3::new(u.x, 0.0, turn)
        }
    }
}

/// The true poses of the run (step 0 is the initial pose) and the true motion of each step.
pub fn trajectory(config: &Config) -> (Vec<Pose2>, Vec<Vector3<f64>>) {
    let m = &config.motion;
    let mut rng = stream(config.seed, PROCESS_STREAM);
    let noise = m
        .noise_sigma
        .map(|s| Normal::new(0.0, s).expect("validated: sigma >= 0"));
    let mut pose = Pose2::new(m.initial_pose[0], m.initial_pose[1], m.initial_pose[2]);
    let mut poses = Vec::with_capacity(m.steps);
    let mut motions = Vec::with_capacity(m.steps);
    let mut next = 0;
    for k in 0..m.steps {
        poses.push(pose);
        let mut u = command(config, k, &pose, &mut next);
        for (i, n) in noise.iter().enumerate() {
            if m.noise_sigma[i] > 0.0 {
                u[i] += n.sample(&mut rng);
            }
        }
        motions.push(u);
        pose = pose.compose(&u);
    }
    (poses, motions)
}

/// A simulated run: the world, the true trajectory and the measurements, drawn once from the
/// seed so that every variant sees identical data.
pub fn simulate(config: &Config) -> Source {
    let landmarks = landmarks(config);
    let s = &config.sensor;
    let mut rng = StdRng::seed_from_u64(config.seed);
    let mut miss_rng = stream(config.seed, MISS_STREAM);
    let mut odo_rng = stream(config.seed, ODOMETRY_STREAM);
    let [s0, s1] = s.sigmas();
    let noise = [
        Normal::new(0.0, s0).expect("validated: sigma > 0"),
        Normal::new(0.0, s1).expect("validated: sigma > 0"),
    ];
    let odo = &config.odometry;
    let odo_noise = odo
        .sigma
        .map(|s| Normal::new(0.0, s.max(0.0)).expect("validated: sigma >= 0"));
    let (poses, motions) = trajectory(config);
    let half_fov = 0.5 * s.fov;
    let steps = poses
        .iter()
        .enumerate()
        .map(|(index, pose)| {
            let observations = landmarks
                .iter()
                .filter(|l| {
                    let d = (l.position - pose.translation()).norm();
                    d <= s.range && d >= s.min_range
                })
                .filter(|l| {
                    half_fov >= std::f64::consts::PI || {
                        let z = observe(pose, &l.position);
                        z.y.atan2(z.x).abs() <= half_fov
                    }
                })
                .filter(|_| s.p_miss == 0.0 || miss_rng.random::<f64>() >= s.p_miss)
                .map(|l| {
                    let v = Vector2::new(noise[0].sample(&mut rng), noise[1].sample(&mut rng));
                    let z = s.model.measure(pose, &l.position) + v;
                    let z = match s.model {
                        SensorModel::Xy => z,
                        SensorModel::RangeBearing => Vector2::new(z.x, wrap_angle(z.y)),
                    };
                    Observation { id: l.id, z }
                })
                .collect();
            let odometry = (odo.enabled && index > 0).then(|| {
                let u = motions[index - 1];
                Vector3::new(
                    u.x + odo_noise[0].sample(&mut odo_rng),
                    u.y + odo_noise[1].sample(&mut odo_rng),
                    wrap_angle(u.z + odo_noise[2].sample(&mut odo_rng)),
                )
            });
            Step {
                index,
                time: index as f64 * config.motion.dt,
                odometry,
                odometry_sqrt_info: None,
                observations,
                truth: Some(*pose),
            }
        })
        .collect();
    Source { landmarks, steps }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Experiment;
    use approx::assert_relative_eq;
    use std::path::Path;

    fn seed() -> Config {
        Experiment::from_str(Path::new("seed.toml"), crate::config::SEED_TOML)
            .unwrap()
            .config
    }

    #[test]
    fn grid_ids_follow_the_reference_numbering() {
        let lms = landmarks(&seed());
        assert_eq!(lms.len(), 441);
        for l in &lms {
            let (i, j) = (l.position.x as u32, l.position.y as u32);
            assert_eq!(l.id, 21 * i + j);
        }
    }

    #[test]
    fn trajectory_applies_the_control_in_the_robot_frame() {
        let (t, _) = trajectory(&seed());
        assert_eq!(t.len(), 100);
        assert_eq!(t[0], Pose2::new(12.0, 3.0, 0.0));
        assert_relative_eq!(t[1].x, 12.6);
        assert_relative_eq!(t[1].y, 3.1);
        assert_relative_eq!(t[1].theta, 0.1);
        let (s, c) = 0.1f64.sin_cos();
        assert_relative_eq!(t[2].x, 12.6 + 0.6 * c - 0.1 * s, epsilon = 1e-12);
        assert_relative_eq!(t[2].y, 3.1 + 0.6 * s + 0.1 * c, epsilon = 1e-12);
    }

    #[test]
    fn sensor_sees_only_landmarks_in_range_with_bounded_noise() {
        let c = seed();
        let sim = simulate(&c);
        for step in &sim.steps {
            let pose = step.truth.unwrap();
            assert!(!step.observations.is_empty());
            for o in &step.observations {
                let l = sim.landmarks.iter().find(|l| l.id == o.id).unwrap();
                let d = (l.position - pose.translation()).norm();
                assert!((0.1..=3.0).contains(&d));
                // 6 sigma: practically never exceeded with these draws.
                assert!((o.z - observe(&pose, &l.position)).amax() < 0.3);
            }
        }
    }

    fn variant_of_seed(edit: impl FnOnce(&mut Config)) -> Config {
        let mut c = seed();
        edit(&mut c);
        c
    }

    #[test]
    fn random_world_has_the_configured_density_and_changes_with_the_seed() {
        let c = variant_of_seed(|c| {
            c.world.kind = WorldKind::Random;
            c.world.density = Some(0.5);
        });
        let a = landmarks(&c);
        assert_eq!(a.len(), 200); // 20 m × 20 m × 0.5
        assert!(a
            .iter()
            .all(|l| (0.0..=20.0).contains(&l.position.x) && (0.0..=20.0).contains(&l.position.y)));
        let mut c2 = c.clone();
        c2.seed += 1;
        assert_ne!(a, landmarks(&c2));
        c2.world.seed = Some(c.seed);
        assert_eq!(a, landmarks(&c2), "a fixed world seed keeps the world");
    }

    #[test]
    fn figure_eight_turns_back_after_a_full_turn() {
        let c = variant_of_seed(|c| {
            c.motion.trajectory = TrajectoryKind::FigureEight;
            c.motion.steps = 127;
            c.motion.control = [0.6, 0.0, 0.1];
        });
        let (t, u) = trajectory(&c);
        assert!(u[..63].iter().all(|m| m.z > 0.0) && u[63..126].iter().all(|m| m.z < 0.0));
        // After one turn each way it is back where it started (63 steps of 0.1 rad
        // overshoot a full turn by 0.017 rad, hence the 0.3 m).
        assert!(
            (t[126].translation() - t[0].translation()).norm() < 0.3,
            "{:?}",
            t[126]
        );
    }

    #[test]
    fn waypoints_are_visited_in_turn() {
        let c = variant_of_seed(|c| {
            c.motion.trajectory = TrajectoryKind::Waypoints;
            c.motion.initial_pose = [0.0, 0.0, 0.0];
            c.motion.control = [0.5, 0.0, 0.3];
            c.motion.waypoints = vec![[6.0, 0.0], [6.0, 6.0]];
            c.motion.steps = 40;
        });
        let (t, _) = trajectory(&c);
        let near = |p: [f64; 2]| {
            t.iter()
                .any(|q| (q.translation() - Vector2::new(p[0], p[1])).norm() < 0.5)
        };
        assert!(near([6.0, 0.0]) && near([6.0, 6.0]));
    }

    #[test]
    fn field_of_view_and_missed_detections_thin_the_observations() {
        let all = simulate(&seed());
        let fov = simulate(&variant_of_seed(|c| {
            c.sensor.fov = std::f64::consts::FRAC_PI_2
        }));
        let miss = simulate(&variant_of_seed(|c| c.sensor.p_miss = 0.3));
        let count = |s: &Source| s.steps.iter().map(|s| s.observations.len()).sum::<usize>() as f64;
        for step in &fov.steps {
            for o in &step.observations {
                assert!(
                    o.z.x > 0.0 && o.z.y.abs() <= o.z.x * 1.0001 + 0.2,
                    "{:?}",
                    o.z
                );
            }
        }
        assert!(count(&fov) < 0.4 * count(&all));
        let ratio = count(&miss) / count(&all);
        assert!((ratio - 0.7).abs() < 0.05, "{ratio}");
    }

    #[test]
    fn odometry_measures_the_true_motion_with_its_noise() {
        let c = variant_of_seed(|c| {
            c.odometry.enabled = true;
            c.odometry.sigma = [0.01, 0.01, 0.002];
            c.motion.noise_sigma = [0.05, 0.05, 0.01];
        });
        let sim = simulate(&c);
        assert!(sim.steps[0].odometry.is_none());
        let mut worst: f64 = 0.0;
        for w in sim.steps.windows(2) {
            let truth = w[0].truth.unwrap().between(&w[1].truth.unwrap());
            let u = w[1].odometry.unwrap();
            worst = worst.max((u - truth).amax());
        }
        assert!(worst < 0.06 && worst > 0.005, "{worst}");
    }

    #[test]
    fn same_seed_same_measurements_other_seed_differs() {
        let mut c = seed();
        let a = simulate(&c);
        let b = simulate(&c);
        assert_eq!(a.steps, b.steps);
        c.seed += 1;
        let d = simulate(&c);
        assert_ne!(a.steps, d.steps);
        assert_eq!(
            a.steps[5].observations.len(),
            d.steps[5].observations.len(),
            "the seed changes noise, not visibility"
        );
    }
}
