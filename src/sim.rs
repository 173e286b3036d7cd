//! The simulator: a landmark world, a robot driven by a constant control, and a sensor that
//! measures landmarks in its frame with Gaussian noise. It produces the same [`Step`]s that a
//! dataset would, with ground truth attached.

use crate::config::{Config, WorldKind};
use crate::geometry::{observe, Pose2};
use nalgebra::{Vector2, Vector3};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};

/// A landmark with its ID.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Landmark {
    pub id: u32,
    pub position: Vector2<f64>,
}

/// One measurement: landmark `id` seen at `z` (x, y) in the sensor frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub id: u32,
    pub z: Vector2<f64>,
}

/// Everything the estimator receives at one step, plus the truth for evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub index: usize,
    /// Seconds of simulated (or dataset) time.
    pub time: f64,
    pub observations: Vec<Observation>,
    pub truth: Option<Pose2>,
}

/// The landmarks of the configured world.
pub fn landmarks(config: &Config) -> Vec<Landmark> {
    let w = &config.world;
    match w.kind {
        WorldKind::Grid => {
            let count = |r: [f64; 2]| ((r[1] - r[0]) / w.spacing + 1e-9).floor() as u32 + 1;
            let (nx, ny) = (count(w.x_range), count(w.y_range));
            let mut out = Vec::with_capacity((nx * ny) as usize);
            for i in 0..nx {
                for j in 0..ny {
                    out.push(Landmark {
                        id: i * ny + j,
                        position: Vector2::new(
                            w.x_range[0] + f64::from(i) * w.spacing,
                            w.y_range[0] + f64::from(j) * w.spacing,
                        ),
                    });
                }
            }
            out
        }
    }
}

/// The true poses of the run, step 0 being the initial pose.
pub fn trajectory(config: &Config) -> Vec<Pose2> {
    let m = &config.motion;
    let u = Vector3::from(m.control);
    let mut pose = Pose2::new(m.initial_pose[0], m.initial_pose[1], m.initial_pose[2]);
    let mut out = Vec::with_capacity(m.steps);
    for _ in 0..m.steps {
        out.push(pose);
        pose = pose.compose(&u);
    }
    out
}

/// A simulated run: the world, the true trajectory and the measurements, drawn once from the
/// seed so that every variant sees identical data.
#[derive(Debug, Clone)]
pub struct Simulation {
    pub landmarks: Vec<Landmark>,
    pub steps: Vec<Step>,
}

impl Simulation {
    pub fn new(config: &Config) -> Self {
        let landmarks = landmarks(config);
        let s = &config.sensor;
        let mut rng = StdRng::seed_from_u64(config.seed);
        let noise = Normal::new(0.0, s.noise_sigma).expect("validated: sigma > 0");
        let steps = trajectory(config)
            .into_iter()
            .enumerate()
            .map(|(index, pose)| {
                let observations = landmarks
                    .iter()
                    .filter(|l| {
                        let d = (l.position - pose.translation()).norm();
                        d <= s.range && d >= s.min_range
                    })
                    .map(|l| {
                        let v = Vector2::new(noise.sample(&mut rng), noise.sample(&mut rng));
                        Observation {
                            id: l.id,
                            z: observe(&pose, &l.position) + v,
                        }
                    })
                    .collect();
                Step {
                    index,
                    time: index as f64 * config.motion.dt,
                    observations,
                    truth: Some(pose),
                }
            })
            .collect();
        Self { landmarks, steps }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Experiment;
    use approx::assert_relative_eq;
    use std::path::Path;

    fn seed() -> Config {
        Experiment::from_str(Path::new("seed.toml"), crate::config::tests::SEED)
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
        let t = trajectory(&seed());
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
        let sim = Simulation::new(&c);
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

    #[test]
    fn same_seed_same_measurements_other_seed_differs() {
        let mut c = seed();
        let a = Simulation::new(&c);
        let b = Simulation::new(&c);
        assert_eq!(a.steps, b.steps);
        c.seed += 1;
        let d = Simulation::new(&c);
        assert_ne!(a.steps, d.steps);
        assert_eq!(
            a.steps[5].observations.len(),
            d.steps[5].observations.len(),
            "the seed changes noise, not visibility"
        );
    }
}
