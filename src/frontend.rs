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
use crate::geometry::{Heading, Pose2, SensorModel};
use crate::id_map::IdMap;
use crate::solver::{
    minimise, Chi2ByKind, FactorKind, LmScratch, Objective, ObservationFactor, SolveReport,
    DAMPING_FLOOR,
};
use crate::sorted_map::SortedMap;
use crate::step::Observation;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};
use std::collections::BTreeMap;

#[derive(Debug, Clone)]
pub struct FrontendSettings {
    pub tracked: usize,
    pub min_tracked: usize,
    pub sensor: SensorModel,
    pub observation_sqrt_info: Matrix2<f64>,
    pub lm: LmConfig,
}

/// Result of tracking one frame. [`Frontend::track`] refills one in place, so that a
/// caller that keeps it allocates nothing per frame once its lists have grown.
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
    pub initialised: SortedMap<u32, Vector2<f64>>,
    /// Every observation's landmark with its map position after this frame, in observation
    /// order.
    pub observed: Vec<(u32, Vector2<f64>)>,
}

impl Default for Track {
    fn default() -> Self {
        Self {
            pose: Pose2::new(0.0, 0.0, 0.0),
            covariance: None,
            tracked: Vec::new(),
            lost: false,
            report: None,
            initialised: SortedMap::new(),
            observed: Vec::new(),
        }
    }
}

/// What the front-end knows of one landmark ID.
#[derive(Debug, Clone, Copy)]
struct Known {
    /// Frames that observed it so far.
    seen: usize,
    /// The last frame that observed it (`None`: none yet, only the back-end's map holds it).
    last_frame: Option<usize>,
    /// Its map position, valid while `epoch` is the front-end's current map epoch.
    position: Vector2<f64>,
    epoch: u64,
}

impl Known {
    /// A landmark no frame has observed yet, not in any map epoch, at `position`.
    fn unseen(position: Vector2<f64>) -> Self {
        Self {
            seen: 0,
            last_frame: None,
            position,
            epoch: 0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct Frontend {
    settings: FrontendSettings,
    /// Every landmark ID seen or mapped so far: one lookup answers whether the previous
    /// frame saw it, how often it was seen and where the map holds it.
    known: IdMap<Known>,
    /// The current map epoch: [`Frontend::set_map`] starts a new one, which leaves out every
    /// landmark it does not name.
    epoch: u64,
    /// Frames registered so far (the next frame's number).
    frames: usize,
    scratch: Scratch,
}

impl Frontend {
    pub fn new(settings: FrontendSettings) -> Self {
        Self {
            settings,
            known: IdMap::default(),
            epoch: 1,
            frames: 0,
            scratch: Scratch::default(),
        }
    }

    /// The map position of a known landmark, if the map holds it.
    fn position(&self, known: &Known) -> Option<Vector2<f64>> {
        (known.epoch == self.epoch).then_some(known.position)
    }

    /// The map: every landmark ID with its position.
    pub fn map(&self) -> BTreeMap<u32, Vector2<f64>> {
        self.known
            .iter()
            .filter_map(|(&id, k)| Some((id, self.position(k)?)))
            .collect()
    }

    /// Replaces the map (with the back-end's refined landmarks): landmarks not in `map` leave
    /// it, and are initialised again when next observed.
    pub fn set_map(&mut self, map: impl IntoIterator<Item = (u32, Vector2<f64>)>) {
        self.epoch += 1;
        for (id, position) in map {
            let k = self.known.entry(id).or_insert(Known::unseen(position));
            k.position = position;
            k.epoch = self.epoch;
        }
    }

    /// Registers a frame whose pose is known (the initial pose), into `out` (refilled in its
    /// storage): no tracking.
    pub fn start(&mut self, pose: Pose2, observations: &[Observation], out: &mut Track) {
        out.tracked.clear();
        self.finish(pose, None, false, None, observations, out);
    }

    /// Tracks a frame from the predicted pose, into `out` (refilled in its storage).
    pub fn track(&mut self, predicted: Pose2, observations: &[Observation], out: &mut Track) {
        // Usable landmarks (seen by the previous frame and in the map) with their map
        // positions and how often they were seen, looked up once; the longest-tracked first,
        // ties by ID (the key is unique, so the order is total).
        let previous = self.frames.checked_sub(1);
        let mut scratch = std::mem::take(&mut self.scratch);
        scratch.candidates.clear();
        scratch
            .candidates
            .extend(observations.iter().filter_map(|o| {
                let k = self.known.get(&o.id)?;
                if previous.is_none() || k.last_frame != previous {
                    return None;
                }
                Some(Candidate {
                    id: o.id,
                    z: o.z,
                    position: self.position(k)?,
                    seen: k.seen,
                })
            }));
        scratch
            .candidates
            .sort_unstable_by_key(|c| (std::cmp::Reverse(c.seen), c.id));
        spread(
            &scratch.candidates,
            self.settings.tracked,
            &mut scratch.rest,
            &mut scratch.picked,
        );
        out.tracked.clear();
        out.tracked
            .extend(scratch.picked.iter().map(|c| (c.id, c.position)));
        if scratch.picked.len() < self.settings.min_tracked {
            self.scratch = scratch;
            return self.finish(predicted, None, true, None, observations, out);
        }

        let mut pairs = std::mem::take(&mut scratch.pairs);
        pairs.clear();
        pairs.extend(scratch.picked.iter().map(|c| {
            let f = ObservationFactor {
                pose: 0,
                landmark: 0,
                z: c.z,
                sqrt_info: self.settings.observation_sqrt_info,
                model: self.settings.sensor,
            };
            (f, c.position)
        }));
        let mut tracking = Tracking {
            pairs,
            h: Matrix3::zeros(),
            g: Vector3::zeros(),
        };
        let mut pose = predicted;
        let m = minimise(&mut tracking, &mut pose, &self.settings.lm, &mut scratch.lm);
        let chi2 = tracking.chi2(&pose);
        let report = SolveReport {
            chi2_before: m.chi2_before,
            chi2_after: chi2,
            chi2_by_kind: Chi2ByKind::of(FactorKind::Observation, chi2),
            iterations: m.iterations,
            stop: m.stop,
        };
        let failed = report.stop.is_failure() || !pose.is_finite();
        // `None`: the solve failed and the prediction is kept; else the pose's covariance, if
        // its information is positive definite.
        let covariance = (!failed).then(|| {
            tracking.linearize(&pose);
            tracking.h.cholesky().map(|c| c.inverse())
        });
        scratch.pairs = tracking.pairs;
        self.scratch = scratch;
        match covariance {
            None => self.finish(predicted, None, true, Some(report), observations, out),
            Some(covariance) => {
                self.finish(pose, covariance, false, Some(report), observations, out)
            }
        }
    }

    /// Registers the frame at `pose` into `out` (whose `tracked` is filled): its
    /// observations' landmarks, initialising those the map lacks.
    fn finish(
        &mut self,
        pose: Pose2,
        covariance: Option<Matrix3<f64>>,
        lost: bool,
        report: Option<SolveReport>,
        observations: &[Observation],
        out: &mut Track,
    ) {
        let Track {
            initialised,
            observed,
            ..
        } = out;
        initialised.clear();
        observed.clear();
        let (frame, epoch) = (self.frames, self.epoch);
        for o in observations {
            let k = self
                .known
                .entry(o.id)
                .or_insert(Known::unseen(Vector2::zeros()));
            k.seen += 1;
            k.last_frame = Some(frame);
            if k.epoch != epoch {
                k.position = self.settings.sensor.landmark(&pose, &o.z);
                k.epoch = epoch;
                initialised.insert(o.id, k.position);
            }
            observed.push((o.id, k.position));
        }
        self.frames += 1;
        out.pose = pose;
        out.covariance = covariance;
        out.lost = lost;
        out.report = report;
    }
}

/// A landmark the front-end could track with: its observation, map position and how often
/// it was seen.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    id: u32,
    z: Vector2<f64>,
    position: Vector2<f64>,
    seen: usize,
}

/// Buffers a tracking step fills, kept across frames so that a step does not allocate them.
#[derive(Debug, Clone, Default)]
struct Scratch {
    candidates: Vec<Candidate>,
    rest: Vec<(Candidate, f64)>,
    picked: Vec<Candidate>,
    pairs: Vec<(ObservationFactor, Vector2<f64>)>,
    lm: LmScratch<Pose2>,
}

/// Picks `n` of `candidates` (ordered by preference) that are spread out, into `picked`: the
/// first, then repeatedly the one farthest from those already picked (ties to the earlier).
/// Clustered landmarks constrain the heading poorly; spread ones constrain it well. `rest` is
/// a work buffer.
fn spread(
    candidates: &[Candidate],
    n: usize,
    rest: &mut Vec<(Candidate, f64)>,
    picked: &mut Vec<Candidate>,
) {
    picked.clear();
    // The candidates not picked yet, each with its squared distance to the nearest picked
    // one (kept up to date as picks are made: one distance per candidate and pick).
    rest.clear();
    rest.extend(candidates.iter().map(|&c| (c, f64::INFINITY)));
    while picked.len() < n && !rest.is_empty() {
        let mut best = 0;
        if !picked.is_empty() {
            for (i, (_, gap)) in rest.iter().enumerate() {
                if *gap > rest[best].1 {
                    best = i;
                }
            }
        }
        let (p, _) = rest.remove(best);
        for (c, gap) in rest.iter_mut() {
            *gap = gap.min((p.position - c.position).norm_squared());
        }
        picked.push(p);
    }
}

/// The pose of one frame from its tracked landmarks, held fixed:
/// `min over p of Σᵢ ‖S (h(p, lᵢ) ⊟ zᵢ)‖²`, three unknowns and closed-form 3×3 normal
/// equations.
struct Tracking {
    /// Each tracked observation with its landmark's map position.
    pairs: Vec<(ObservationFactor, Vector2<f64>)>,
    h: Matrix3<f64>,
    g: Vector3<f64>,
}

impl Objective for Tracking {
    type Values = Pose2;

    fn dim(&self) -> usize {
        3
    }

    fn chi2(&mut self, p: &Pose2) -> f64 {
        let heading = Heading::of(p.theta);
        self.pairs
            .iter()
            .map(|(f, l)| f.residual(p, heading, l).norm_squared())
            .sum()
    }

    fn linearize(&mut self, p: &Pose2) {
        let heading = Heading::of(p.theta);
        self.h = Matrix3::zeros();
        self.g = Vector3::zeros();
        for (f, l) in &self.pairs {
            let r = f.residual(p, heading, l);
            let (jp, _) = f.jacobians(p, heading, l);
            self.h += jp.transpose() * jp;
            self.g += jp.transpose() * r;
        }
    }

    fn solve_damped(&mut self, mu: f64, out: &mut Vec<f64>) -> Option<f64> {
        let d = self.h.diagonal().map(|v| v.max(DAMPING_FLOOR));
        let a = self.h + Matrix3::from_diagonal(&(d * mu));
        let delta = -a.cholesky()?.solve(&self.g);
        if !delta.iter().all(|v| v.is_finite()) {
            return None;
        }
        let predicted = 0.5 * delta.dot(&(mu * delta.component_mul(&d) - self.g));
        out.clear();
        out.extend_from_slice(delta.as_slice());
        Some(predicted)
    }

    fn retract(&self, p: &Pose2, delta: &[f64], out: &mut Pose2) {
        *out = p.boxplus(&Vector3::new(delta[0], delta[1], delta[2]));
    }

    fn state_norm(&self, p: &Pose2) -> f64 {
        p.to_vector().norm()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::observe;

    fn started(f: &mut Frontend, pose: Pose2, observations: &[Observation]) -> Track {
        let mut out = Track::default();
        f.start(pose, observations, &mut out);
        out
    }

    fn tracked(f: &mut Frontend, predicted: Pose2, observations: &[Observation]) -> Track {
        let mut out = Track::default();
        f.track(predicted, observations, &mut out);
        out
    }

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
        started(&mut f, start, &observe_all(&start, &grid()));
        let truth = Pose2::new(1.2, 1.05, 0.1);
        let t = tracked(&mut f, start, &observe_all(&truth, &grid()));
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
            started(&mut f, start, &observe_all(&start, &grid()[..visible]));
            let t = tracked(&mut f, start, &observe_all(&truth, &grid()[..visible]));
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
        started(&mut f, start, &[]);
        let t = tracked(&mut f, start, &[]);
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
        let t = started(&mut f, pose, &obs);
        let l = t.initialised[&7];
        assert!((l - pose.transform_point(&obs[0].z)).norm() < 1e-12);
        // A landmark already in the map is not initialised again.
        let t = tracked(&mut f, pose, &obs);
        assert!(t.initialised.is_empty());
    }

    #[test]
    fn a_replaced_map_drops_the_landmarks_it_leaves_out() {
        let mut f = frontend();
        let start = Pose2::new(1.0, 1.0, 0.0);
        let lms = grid();
        started(&mut f, start, &observe_all(&start, &lms));
        // The back-end keeps landmarks 0..5, moved by 0.01 in x.
        let moved = |id: u32| lms[id as usize].1 + Vector2::new(0.01, 0.0);
        f.set_map((0..5u32).map(|id| (id, moved(id))));
        let map = f.map();
        assert_eq!(map.keys().copied().collect::<Vec<_>>(), vec![0, 1, 2, 3, 4]);
        assert!((0..5u32).all(|id| map[&id] == moved(id)));
        let t = tracked(&mut f, start, &observe_all(&start, &lms));
        // Only mapped landmarks track, at their replaced positions.
        assert!(t.tracked.iter().all(|&(id, l)| id < 5 && l == moved(id)));
        // The left-out ones are initialised again, from this frame.
        assert_eq!(
            t.initialised.keys().copied().collect::<Vec<_>>(),
            vec![5, 6, 7, 8]
        );
        // Every observation's landmark, in observation order, where the map now holds it.
        assert_eq!(t.observed.len(), lms.len());
        let map = f.map();
        for (&(id, l), (want, _)) in t.observed.iter().zip(&lms) {
            assert_eq!(id, *want);
            assert_eq!(l, map[&id]);
        }
    }

    #[test]
    fn a_landmark_unseen_for_a_frame_is_not_tracked_again_until_seen() {
        let mut f = frontend();
        let start = Pose2::new(1.0, 1.0, 0.0);
        let lms = grid();
        started(&mut f, start, &observe_all(&start, &lms));
        // Frame 1 sees 0..6 only; frame 2 sees them all; only 0..6 can track.
        tracked(&mut f, start, &observe_all(&start, &lms[..6]));
        let t = tracked(&mut f, start, &observe_all(&start, &lms));
        assert_eq!(t.tracked.len(), 5);
        assert!(t.tracked.iter().all(|(id, _)| *id < 6), "{:?}", t.tracked);
        assert!(t.initialised.is_empty());
    }

    #[test]
    fn only_landmarks_seen_by_the_previous_frame_are_tracked() {
        let mut f = frontend();
        let start = Pose2::new(1.0, 1.0, 0.0);
        let lms = grid();
        started(&mut f, start, &observe_all(&start, &lms[..4]));
        // Landmarks 4.. are new at this frame: not usable yet.
        let t = tracked(&mut f, start, &observe_all(&start, &lms));
        assert!(t.tracked.iter().all(|(id, _)| *id < 4));
    }
}
