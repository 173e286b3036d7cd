//! The front-end: N-point pose tracking and landmark initialisation.
//!
//! Each new pose is estimated by LM on the landmarks that the previous frame saw and that
//! the map already holds (at most N of them, the longest-tracked first), starting from the
//! predicted pose, with the landmarks held fixed:
//!
//! ```text
//! min over p of  Σᵢ ‖S (R(θ)ᵀ(lᵢ − t) − zᵢ)‖²
//! ```
//!
//! With fewer usable landmarks than `min_tracked` the prediction is kept and the step is a
//! tracking loss. Landmarks not yet in the map are then initialised from the pose and their
//! observation: `l = t + R(θ) z`.

use crate::config::LmConfig;
use crate::geometry::{Pose2, SensorModel};
use crate::solver::{
    levenberg_marquardt, normal_equations, Factor, Key, NormalEquations, ObservationFactor,
    Ordering, SolveReport, States,
};
use crate::step::Observation;
use nalgebra::{Matrix2, Matrix3, Vector2};
use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Clone)]
pub struct FrontendSettings {
    pub tracked: usize,
    pub min_tracked: usize,
    pub sensor: SensorModel,
    pub observation_sqrt_info: Matrix2<f64>,
    pub lm: LmConfig,
}

/// Result of tracking one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    pub pose: Pose2,
    /// Covariance of the tracked pose given the (fixed) map landmarks.
    pub covariance: Option<Matrix3<f64>>,
    /// Landmarks used for tracking, with their map positions.
    pub tracked: Vec<(u32, Vector2<f64>)>,
    /// Fewer than `min_tracked` usable landmarks: the prediction was kept.
    pub lost: bool,
    /// The tracking solve, when one ran.
    pub report: Option<SolveReport>,
    /// Landmarks initialised at this frame.
    pub initialised: BTreeMap<u32, Vector2<f64>>,
}

#[derive(Debug, Clone)]
pub struct Frontend {
    settings: FrontendSettings,
    map: BTreeMap<u32, Vector2<f64>>,
    previous: BTreeSet<u32>,
    seen: BTreeMap<u32, usize>,
}

impl Frontend {
    pub fn new(settings: FrontendSettings) -> Self {
        Self {
            settings,
            map: BTreeMap::new(),
            previous: BTreeSet::new(),
            seen: BTreeMap::new(),
        }
    }

    pub fn map(&self) -> &BTreeMap<u32, Vector2<f64>> {
        &self.map
    }

    /// Replaces the map (with the back-end's refined landmarks).
    pub fn set_map(&mut self, map: BTreeMap<u32, Vector2<f64>>) {
        self.map = map;
    }

    /// Registers a frame whose pose is known (the initial pose): no tracking.
    pub fn start(&mut self, pose: Pose2, observations: &[Observation]) -> Track {
        self.finish(pose, None, Vec::new(), false, None, observations)
    }

    /// Tracks a frame from the predicted pose.
    pub fn track(&mut self, predicted: Pose2, observations: &[Observation]) -> Track {
        let mut candidates: Vec<&Observation> = observations
            .iter()
            .filter(|o| self.previous.contains(&o.id) && self.map.contains_key(&o.id))
            .collect();
        candidates.sort_by_key(|o| {
            (
                std::cmp::Reverse(self.seen.get(&o.id).copied().unwrap_or(0)),
                o.id,
            )
        });
        let candidates = spread(&candidates, &self.map, self.settings.tracked);
        let tracked: Vec<(u32, Vector2<f64>)> =
            candidates.iter().map(|o| (o.id, self.map[&o.id])).collect();
        if candidates.len() < self.settings.min_tracked {
            return self.finish(predicted, None, tracked, true, None, observations);
        }

        let mut states = States::default();
        states.poses.insert(0, predicted);
        let sqrt_info = self.settings.observation_sqrt_info;
        let model = self.settings.sensor;
        let factors: Vec<Factor> = candidates
            .iter()
            .enumerate()
            .map(|(i, o)| {
                states.landmarks.insert(i, self.map[&o.id]);
                Factor::Observation(ObservationFactor {
                    pose: 0,
                    landmark: i,
                    z: o.z,
                    sqrt_info,
                    model,
                })
            })
            .collect();
        let refs: Vec<&Factor> = factors.iter().collect();
        let fixed: BTreeSet<Key> = (0..factors.len()).map(Key::Landmark).collect();
        let report = levenberg_marquardt(&mut states, &refs, &fixed, &self.settings.lm);
        let pose = states.pose(0);
        if report.stop.is_failure() || !pose.is_finite() {
            return self.finish(predicted, None, tracked, true, Some(report), observations);
        }
        let ordering = Ordering::new(&refs, &fixed);
        let covariance = pose_covariance(&normal_equations(&states, &refs, &ordering));
        self.finish(pose, covariance, tracked, false, Some(report), observations)
    }

    fn finish(
        &mut self,
        pose: Pose2,
        covariance: Option<Matrix3<f64>>,
        tracked: Vec<(u32, Vector2<f64>)>,
        lost: bool,
        report: Option<SolveReport>,
        observations: &[Observation],
    ) -> Track {
        let mut initialised = BTreeMap::new();
        for o in observations {
            *self.seen.entry(o.id).or_insert(0) += 1;
            if let std::collections::btree_map::Entry::Vacant(slot) = self.map.entry(o.id) {
                let l = self.settings.sensor.landmark(&pose, &o.z);
                slot.insert(l);
                initialised.insert(o.id, l);
            }
        }
        self.previous = observations.iter().map(|o| o.id).collect();
        Track {
            pose,
            covariance,
            tracked,
            lost,
            report,
            initialised,
        }
    }
}

/// Picks `n` of `candidates` (ordered by preference) that are spread out: the first, then
/// repeatedly the one farthest from those already picked (ties to the earlier). Clustered
/// landmarks constrain the heading poorly; spread ones constrain it well.
fn spread<'a>(
    candidates: &[&'a Observation],
    map: &BTreeMap<u32, Vector2<f64>>,
    n: usize,
) -> Vec<&'a Observation> {
    let mut picked: Vec<&Observation> = Vec::with_capacity(n.min(candidates.len()));
    let mut rest: Vec<&Observation> = candidates.to_vec();
    while picked.len() < n && !rest.is_empty() {
        let best = if picked.is_empty() {
            0
        } else {
            let gap = |o: &Observation| {
                picked
                    .iter()
                    .map(|p| (map[&p.id] - map[&o.id]).norm_squared())
                    .fold(f64::INFINITY, f64::min)
            };
            let mut best = 0;
            for (i, o) in rest.iter().enumerate() {
                if gap(o) > gap(rest[best]) {
                    best = i;
                }
            }
            best
        };
        picked.push(rest.remove(best));
    }
    picked
}

fn pose_covariance(ne: &NormalEquations) -> Option<Matrix3<f64>> {
    let blocks = ne.covariance_blocks(&[(0, 3)])?;
    let b = blocks.first()?;
    Some(Matrix3::from_fn(|i, j| b[(i, j)]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::observe;

    fn frontend() -> Frontend {
        Frontend::new(FrontendSettings {
            tracked: 5,
            min_tracked: 2,
            sensor: SensorModel::Xy,
            observation_sqrt_info: Matrix2::identity() / 0.05,
            lm: LmConfig::default(),
        })
    }

    fn grid() -> Vec<(u32, Vector2<f64>)> {
        (0..9u32)
            .map(|i| (i, Vector2::new(f64::from(i % 3), f64::from(i / 3))))
            .collect()
    }

    fn observe_all(pose: &Pose2, lms: &[(u32, Vector2<f64>)]) -> Vec<Observation> {
        lms.iter()
            .map(|(id, l)| Observation {
                id: *id,
                z: observe(pose, l),
            })
            .collect()
    }

    #[test]
    fn tracks_a_pose_exactly_from_noise_free_observations() {
        let mut f = frontend();
        let start = Pose2::new(1.0, 1.0, 0.0);
        f.start(start, &observe_all(&start, &grid()));
        let truth = Pose2::new(1.2, 1.05, 0.1);
        let t = f.track(start, &observe_all(&truth, &grid()));
        assert!(!t.lost);
        assert_eq!(t.tracked.len(), 5);
        assert!(
            (t.pose.to_vector() - truth.to_vector()).norm() < 1e-9,
            "{:?}",
            t.pose
        );
        let cov = t.covariance.unwrap();
        assert!(cov.iter().all(|v| v.is_finite()) && cov[(0, 0)] > 0.0);
    }

    #[test]
    fn thin_observation_sets_neither_panic_nor_produce_nan() {
        let start = Pose2::new(1.0, 1.0, 0.0);
        let truth = Pose2::new(1.1, 1.0, 0.05);
        for visible in [0usize, 1, 3] {
            let mut f = frontend();
            f.start(start, &observe_all(&start, &grid()[..visible]));
            let t = f.track(start, &observe_all(&truth, &grid()[..visible]));
            assert!(t.pose.is_finite(), "{visible}: {:?}", t.pose);
            assert_eq!(t.lost, visible < 2, "{visible}");
            assert_eq!(t.tracked.len(), visible);
            if let Some(c) = t.covariance {
                assert!(c.iter().all(|v| v.is_finite()), "{visible}: {c}");
            }
            for l in f.map().values() {
                assert!(l.iter().all(|v| v.is_finite()));
            }
        }
        // An empty first frame followed by an empty frame.
        let mut f = frontend();
        f.start(start, &[]);
        let t = f.track(start, &[]);
        assert!(t.lost && t.pose == start);
    }

    #[test]
    fn new_landmarks_are_initialised_from_the_pose_and_observation() {
        let mut f = frontend();
        let pose = Pose2::new(2.0, -1.0, 0.5);
        let obs = [Observation {
            id: 7,
            z: Vector2::new(1.0, 0.5),
        }];
        let t = f.start(pose, &obs);
        let l = t.initialised[&7];
        assert!((l - pose.transform_point(&obs[0].z)).norm() < 1e-12);
        // A landmark already in the map is not initialised again.
        let t = f.track(pose, &obs);
        assert!(t.initialised.is_empty());
    }

    #[test]
    fn only_landmarks_seen_by_the_previous_frame_are_tracked() {
        let mut f = frontend();
        let start = Pose2::new(1.0, 1.0, 0.0);
        let lms = grid();
        f.start(start, &observe_all(&start, &lms[..4]));
        // Landmarks 4.. are new at this frame: not usable yet.
        let t = f.track(start, &observe_all(&start, &lms));
        assert!(t.tracked.iter().all(|(id, _)| *id < 4));
    }
}
