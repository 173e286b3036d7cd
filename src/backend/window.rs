//! The window's states and factors: the poses and landmark states it holds, each landmark
//! state's ID and anchor (the pose that first observed it), the observations and odometry
//! in the order the poses came, the gauge on the first pose, and the linear prior that
//! marginalisation left.
//!
//! A landmark ID observed again after its state left gets a new state; a map-keeping window
//! keeps its states, so the ID keeps its state and a revisit closes the loop.

use crate::geometry::{Pose2, SensorModel};
use crate::solver::{
    diagonal_sqrt_info, Factor, FactorList, Key, LinearPrior, ObservationFactor, OdometryFactor,
    PosePriorFactor, States,
};
use crate::sorted_map::SortedMap;
use crate::step::Observation;
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// A landmark state observed again after more than the loop gap's steps unseen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopClosure {
    pub landmark: u32,
    pub unseen_steps: usize,
}

/// A landmark state's ID and the pose (step) that first observed it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkInfo {
    pub id: u32,
    pub anchor: usize,
}

/// How a new pose's factors are made.
#[derive(Debug, Clone, Copy)]
pub struct FactorNoise {
    pub sensor: SensorModel,
    pub observation_sqrt_info: Matrix2<f64>,
    pub odometry_sigma: Option<[f64; 3]>,
    pub gauge_sigma: [f64; 3],
    pub loop_gap: usize,
}

/// A new pose with what it measured.
pub struct NewPose<'a> {
    pub step: usize,
    pub pose: Pose2,
    pub observations: &'a [Observation],
    /// The measured motion from the previous pose, with its square-root information when the
    /// source gives one.
    pub odometry: Option<(Vector3<f64>, Option<Matrix3<f64>>)>,
    /// Where the front-end put the landmarks it initialised at this pose.
    pub new_landmarks: &'a SortedMap<u32, Vector2<f64>>,
}

/// The states and factors of a window (or of the whole run).
#[derive(Debug, Clone, Default)]
pub struct Window {
    pub states: States,
    /// Every landmark state's bookkeeping, by state id.
    pub info: SortedMap<usize, LandmarkInfo>,
    /// The state each landmark ID has in the window, by ID.
    pub active: SortedMap<u32, usize>,
    next_landmark: usize,
    /// Observations and odometry, pose by pose as the poses came.
    pub measurements: PoseGroups,
    /// The prior on the first pose, while it is in the window.
    pub gauge: Option<Factor>,
    /// What marginalisation left (a map-keeping window's: its map prior's marginal).
    pub prior: Option<LinearPrior>,
    /// States held fixed to keep the gauge (a window without a prior).
    pub fixed: Vec<Key>,
    /// Every pose that left, with its last estimate.
    pub retired: Vec<(usize, Pose2)>,
    /// The last step each landmark state was observed at.
    pub last_seen: SortedMap<usize, usize>,
    /// The landmarks the last shrink removed, by ID, with their estimates as they left.
    pub departed: Vec<(u32, Vector2<f64>)>,
}

/// A window's observations and odometry, one group per pose (its odometry first), the groups
/// in the order the poses came. A pose leaving takes its group out whole instead of moving
/// every later factor, and an emptied group is kept for a later pose's factors.
#[derive(Debug, Clone, Default)]
pub struct PoseGroups {
    groups: Vec<Vec<Factor>>,
    spare: Vec<Vec<Factor>>,
}

impl PoseGroups {
    /// Opens the group of the next pose.
    fn start_group(&mut self) {
        let group = self.spare.pop().unwrap_or_default();
        self.groups.push(group);
    }

    /// Adds `f` to the last pose's group.
    fn push(&mut self, f: Factor) {
        if self.groups.is_empty() {
            self.start_group();
        }
        self.groups.last_mut().expect("a group").push(f);
    }

    /// Every factor, in the order they came.
    pub fn iter(&self) -> impl Iterator<Item = &Factor> + '_ {
        self.groups.iter().flatten()
    }

    pub fn groups(&self) -> &[Vec<Factor>] {
        &self.groups
    }

    /// Keeps the factors for which `keep` holds; the groups left empty at the front are
    /// kept for later poses'.
    fn retain(&mut self, keep: impl Fn(&Factor) -> bool) {
        for group in &mut self.groups {
            group.retain(&keep);
        }
        let empty = self.groups.iter().take_while(|g| g.is_empty()).count();
        self.spare.extend(self.groups.drain(..empty));
    }
}

impl Window {
    /// The window's factors (its measurements, then its gauge) as one list, for a problem.
    pub fn factor_list(&self) -> FactorList<'_> {
        FactorList::grouped(self.measurements.groups(), self.gauge.as_slice())
    }
}

impl Window {
    /// The latest pose and its estimate.
    pub fn latest(&self) -> Option<(usize, Pose2)> {
        self.states.poses.last_key_value().map(|(&k, &p)| (k, p))
    }

    /// The oldest pose and its estimate.
    pub fn oldest(&self) -> Option<(usize, Pose2)> {
        self.states.poses.first_key_value().map(|(&k, &p)| (k, p))
    }

    /// Adds a pose with its estimate, its odometry and observations; landmark IDs without a
    /// state get one, initialised where the front-end put them (or from the observation).
    /// The first pose gets the gauge. The loop closures go into `closures`.
    pub fn add_pose(
        &mut self,
        new: &NewPose<'_>,
        noise: &FactorNoise,
        closures: &mut Vec<LoopClosure>,
    ) {
        closures.clear();
        self.measurements.start_group();
        if let (Some((z, sqrt)), Some(sigma), Some((prev, _))) =
            (new.odometry, noise.odometry_sigma, self.latest())
        {
            let sqrt_info = sqrt.unwrap_or_else(|| diagonal_sqrt_info(sigma));
            self.measurements.push(Factor::Odometry(OdometryFactor {
                from: prev,
                to: new.step,
                z,
                sqrt_info,
            }));
        }
        if self.states.poses.is_empty() && self.retired.is_empty() {
            let sqrt_info = diagonal_sqrt_info(noise.gauge_sigma);
            self.gauge = Some(Factor::PosePrior(PosePriorFactor {
                pose: new.step,
                mean: new.pose,
                sqrt_info,
            }));
        }
        self.states.poses.insert(new.step, new.pose);
        for o in new.observations {
            let state = self.state_of(o, new, noise.sensor);
            if let Some(last) = self.last_seen.insert(state, new.step) {
                let unseen = new.step.saturating_sub(last);
                if unseen > noise.loop_gap {
                    closures.push(LoopClosure {
                        landmark: o.id,
                        unseen_steps: unseen,
                    });
                }
            }
            self.measurements
                .push(Factor::Observation(ObservationFactor {
                    pose: new.step,
                    landmark: state,
                    z: o.z,
                    sqrt_info: noise.observation_sqrt_info,
                    model: noise.sensor,
                }));
        }
    }

    /// The state of the landmark `o` observes, made if its ID has none.
    fn state_of(&mut self, o: &Observation, new: &NewPose<'_>, sensor: SensorModel) -> usize {
        if let Some(&s) = self.active.get(&o.id) {
            return s;
        }
        let init = new
            .new_landmarks
            .get(&o.id)
            .copied()
            .unwrap_or_else(|| sensor.landmark(&new.pose, &o.z));
        let s = self.next_landmark;
        self.next_landmark += 1;
        self.states.landmarks.insert(s, init);
        self.info.insert(
            s,
            LandmarkInfo {
                id: o.id,
                anchor: new.step,
            },
        );
        self.active.insert(o.id, s);
        s
    }

    /// Removes the factors (and the gauge) for which `leaves` holds.
    pub fn remove_factors(&mut self, leaves: impl Fn(&Factor) -> bool) {
        self.measurements.retain(|f| !leaves(f));
        if self.gauge.as_ref().is_some_and(&leaves) {
            self.gauge = None;
        }
    }

    /// Removes pose `pose`, keeping its last estimate in the trajectory.
    pub fn retire_pose(&mut self, pose: usize) {
        if let Some(p) = self.states.poses.remove(&pose) {
            self.retired.push((pose, p));
        }
    }

    /// Removes landmark state `state` with its bookkeeping; its ID goes to `ids` and its last
    /// estimate to [`Self::departed`] (if its ID still named this state).
    pub fn remove_landmark(&mut self, state: usize, ids: &mut Vec<u32>) {
        let position = self.states.landmarks.remove(&state);
        // A state that leaves is never observed again: its last sighting goes with it.
        self.last_seen.remove(&state);
        let Some(info) = self.info.remove(&state) else {
            return;
        };
        ids.push(info.id);
        if let (Some(s), Some(p)) = (self.active.remove(&info.id), position) {
            if s == state {
                self.departed.push((info.id, p));
            }
        }
    }

    /// The landmark states observed by any of `poses` (sorted), sorted and each once, into
    /// `out`.
    pub fn landmarks_observed_by(&self, poses: &[usize], out: &mut Vec<usize>) {
        out.clear();
        out.extend(self.measurements.iter().filter_map(|f| match f {
            Factor::Observation(o) if poses.binary_search(&o.pose).is_ok() => Some(o.landmark),
            _ => None,
        }));
        out.sort_unstable();
        out.dedup();
    }

    /// The landmark IDs with their estimates, by ID.
    pub fn landmark_map(&self) -> impl Iterator<Item = (u32, Vector2<f64>)> + '_ {
        self.active
            .iter()
            .map(|(&id, s)| (id, self.states.landmark(*s)))
    }

    /// Every pose's last estimate: those that left the window, then the window.
    pub fn trajectory(&self) -> Vec<(usize, Pose2)> {
        let mut out = self.retired.clone();
        out.extend(self.states.poses.iter().map(|(&k, &p)| (k, p)));
        out
    }
}
