//! One estimator, configured by a [`Variant`]: the front-end alone, or the front-end feeding
//! a back-end with a full or sliding horizon, with or without a prior.
//!
//! [`Estimator::step`] consumes a [`Step`] and returns a [`Snapshot`]: a plain description of
//! the estimate that the recorder and the metrics read.

use crate::backend::{
    Backend, BackendSettings, Covariances, Horizon, NewPose, Observability, Removal, Retire, Scope,
};
use crate::config::{self, Config, CovarianceFrom, LmConfig, Mode, Variant};
use crate::frontend::{Frontend, FrontendSettings, Track};
use crate::geometry::Pose2;
use crate::solver::SolveReport;
use crate::sorted_map::{AscendingLookup, SortedMap};
use crate::step::{Observation, Step};
use nalgebra::{Matrix2, Matrix3, Vector2};
use std::collections::BTreeMap;
use std::time::Instant;

/// A pose in the window with its marginal covariance (when it is not fixed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    pub step: usize,
    pub pose: Pose2,
    pub covariance: Option<Matrix3<f64>>,
}

/// A landmark in the window with its marginal covariance (when computed).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkEstimate {
    pub id: u32,
    pub position: Vector2<f64>,
    pub covariance: Option<Matrix2<f64>>,
}

/// Something worth a line in the log.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    TrackingLost {
        tracked: usize,
    },
    Marginalized(Removal),
    Dropped(Removal),
    SolveFailed {
        stage: &'static str,
        reason: String,
    },
    /// A landmark state observed again after more than `W` steps unseen: a revisit that
    /// the state remembers.
    LoopClosure {
        landmark: u32,
        unseen_steps: usize,
    },
}

/// Which covariances a step computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Detail {
    /// Of every window state (the ellipses of a recording, the landmark NEES); for the full
    /// batch, of the latest pose and the landmarks it observes.
    Window,
    /// Of the latest pose only (its NEES): what a consumer of the online estimate pays.
    Latest,
}

/// Wall time of the parts of a step, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timing {
    pub frontend_ms: f64,
    pub backend_ms: f64,
    pub covariance_ms: f64,
}

impl Timing {
    /// Front-end plus back-end: the estimator's own work.
    pub fn step_ms(&self) -> f64 {
        self.frontend_ms + self.backend_ms
    }
}

/// What the estimator knows after one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Snapshot {
    pub step: usize,
    pub time: f64,
    pub truth: Option<Pose2>,
    /// The latest pose estimate (online).
    pub estimate: Pose2,
    /// Its marginal covariance.
    pub covariance: Option<Matrix3<f64>>,
    /// Poses of the window (the latest `W` for the full batch), oldest first.
    pub window_poses: Vec<PoseEstimate>,
    /// Landmarks of the window, by ID.
    pub window_landmarks: Vec<LandmarkEstimate>,
    /// Landmarks a map-keeping window holds that no window pose observes, by ID (`None`
    /// for variants without a map).
    pub map_landmarks: Option<Vec<LandmarkEstimate>>,
    /// Loop closures so far: landmark states observed again after more than `W` steps
    /// unseen (`None` without a back-end).
    pub loop_closures: Option<usize>,
    /// Landmarks the front-end tracked with, at their map positions.
    pub tracked: Vec<(u32, Vector2<f64>)>,
    pub observations: Vec<Observation>,
    /// The sensor model the observations are in.
    pub sensor: crate::geometry::SensorModel,
    pub tracking_lost: bool,
    pub frontend: Option<SolveReport>,
    pub backend: Option<SolveReport>,
    pub events: Vec<Event>,
    pub timing: Timing,
    /// Information of the window's system along the unobservable directions after this
    /// step's marginalisation (only with `metrics.observability`, for windows with a prior).
    pub observability: Option<Observability>,
}

/// Before the first step: no estimate, empty lists.
impl Default for Snapshot {
    fn default() -> Self {
        Self {
            step: 0,
            time: 0.0,
            truth: None,
            estimate: Pose2::new(0.0, 0.0, 0.0),
            covariance: None,
            window_poses: Vec::new(),
            window_landmarks: Vec::new(),
            map_landmarks: None,
            loop_closures: None,
            tracked: Vec::new(),
            observations: Vec::new(),
            sensor: crate::geometry::SensorModel::default(),
            tracking_lost: false,
            frontend: None,
            backend: None,
            events: Vec::new(),
            timing: Timing::default(),
            observability: None,
        }
    }
}

fn to_retire(r: config::Retire) -> Retire {
    match r {
        config::Retire::Anchored => Retire::Anchored,
        config::Retire::Unobserved => Retire::Unobserved,
    }
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

pub struct Estimator {
    variant: Variant,
    frontend: Frontend,
    backend: Option<Backend>,
    /// Front-end estimates, for the front-end-only trajectory.
    trajectory: Vec<(usize, Pose2)>,
    initial: Pose2,
    last: Option<Pose2>,
    /// Poses shown as the window of the full batch.
    display_window: usize,
    sensor: crate::geometry::SensorModel,
    /// The last estimate of every landmark that has left the back-end's window, by ID (the
    /// ones still in it are the window's).
    latest_map: SortedMap<u32, Vector2<f64>>,
    loop_closures: usize,
    /// The front-end's result of the current step, refilled every step.
    track: Track,
    /// The window's landmark estimates in the order they came in, refilled when a snapshot's
    /// lists are made.
    found: Vec<LandmarkEstimate>,
    /// Each found estimate's ID and index in `found`, the list sorted by ID (small entries
    /// sort faster than the estimates would).
    by_id: Vec<u64>,
    /// The shown poses' steps and the landmark states they observe (sorted), refilled
    /// likewise.
    shown_poses: Vec<usize>,
    shown: Vec<usize>,
    /// The back-end's loop closures of the current step, refilled every step.
    closures: Vec<crate::backend::LoopClosure>,
    /// The back-end's covariances of the current step, refilled every step.
    covariances: Covariances,
}

impl Estimator {
    pub fn new(config: &Config, variant: &Variant) -> Self {
        let sensor = config.sensor.model;
        let sqrt_info = config.sensor.sqrt_info();
        let frontend = Frontend::new(FrontendSettings {
            tracked: config.frontend.tracked,
            min_tracked: config.frontend.min_tracked,
            sensor,
            observation_sqrt_info: sqrt_info,
            lm: config.frontend.lm.clone(),
        });
        let horizon = match variant.mode {
            Mode::FrontendOnly => None,
            Mode::FullBatch => Some(Horizon::Full),
            Mode::WindowNoPrior | Mode::WindowPrior | Mode::WindowPriorNofej => {
                Some(Horizon::Window {
                    size: variant.window,
                    prior: variant.mode != Mode::WindowNoPrior,
                    retire: to_retire(variant.retire),
                    fej: variant.mode != Mode::WindowPriorNofej,
                })
            }
            Mode::WindowMap | Mode::WindowMapNofej => Some(Horizon::MapWindow {
                size: variant.window,
                fej: variant.mode == Mode::WindowMap,
                max_landmarks: variant.max_landmarks,
            }),
        };
        let backend = horizon.map(|horizon| {
            Backend::new(BackendSettings {
                horizon,
                gauge_sigma: config.backend.gauge_sigma,
                sensor,
                observation_sqrt_info: sqrt_info,
                odometry_sigma: config.odometry.enabled.then_some(config.odometry.sigma),
                lm: LmConfig {
                    max_iterations: variant
                        .max_iterations
                        .unwrap_or(config.backend.lm.max_iterations),
                    initial_damping: variant
                        .initial_damping
                        .unwrap_or(config.backend.lm.initial_damping),
                    ..config.backend.lm.clone()
                },
                loop_gap: variant.window,
                observability: config.metrics.observability,
                covariance_from_solve: variant.covariance == Some(CovarianceFrom::Solve),
            })
        });
        let m = &config.motion;
        Self {
            variant: variant.clone(),
            frontend,
            backend,
            trajectory: Vec::new(),
            initial: Pose2::new(m.initial_pose[0], m.initial_pose[1], m.initial_pose[2]),
            last: None,
            display_window: variant.window,
            sensor,
            latest_map: SortedMap::new(),
            loop_closures: 0,
            track: Track::default(),
            found: Vec::new(),
            by_id: Vec::new(),
            shown_poses: Vec::new(),
            shown: Vec::new(),
            closures: Vec::new(),
            covariances: Covariances::default(),
        }
    }

    pub fn variant(&self) -> &Variant {
        &self.variant
    }

    /// Every pose's last estimate so far.
    pub fn trajectory(&self) -> Vec<(usize, Pose2)> {
        match &self.backend {
            Some(b) => b.trajectory(),
            None => self.trajectory.clone(),
        }
    }

    /// Every landmark's latest estimate, by ID: the front-end's map, or for a back-end
    /// variant each landmark's last estimate before it left the window.
    pub fn map(&self) -> BTreeMap<u32, Vector2<f64>> {
        match &self.backend {
            Some(b) => {
                let mut map: BTreeMap<u32, Vector2<f64>> =
                    self.latest_map.iter().map(|(&id, &l)| (id, l)).collect();
                map.extend(b.landmark_map());
                map
            }
            None => self.frontend.map(),
        }
    }

    /// One step, with the covariances `detail` asks for, into `out`, whose lists are refilled
    /// in their storage: a caller that keeps one snapshot for its run allocates none per step
    /// once they have grown.
    pub fn step(&mut self, step: &Step, detail: Detail, out: &mut Snapshot) {
        let spare_ids = take_removal_ids(out);
        out.events.clear();
        self.track(step, out);
        if self.backend.is_none() {
            self.frontend_only(step.index, out);
            return;
        }
        let full = matches!(self.variant.mode, Mode::FullBatch);
        let scope = match detail {
            Detail::Latest => Scope::Latest,
            Detail::Window if full => Scope::LatestAndItsLandmarks,
            Detail::Window => Scope::All,
        };
        let latest_step = self.backend_step(step, scope, spare_ids, out);
        let t = Instant::now();
        let backend = self.backend.as_mut().expect("a back-end variant");
        backend.covariances_into(scope, &mut self.covariances);
        out.timing.covariance_ms = ms(t) + backend.solve_covariance_ms();
        self.window_snapshot(latest_step, full, out);
    }

    /// The front-end's tracking of the step into `out`, with its events and timing.
    fn track(&mut self, step: &Step, out: &mut Snapshot) {
        let t = Instant::now();
        let track = &mut self.track;
        match self.last {
            None => self.frontend.start(self.initial, &step.observations, track),
            Some(previous) => {
                let predicted = step.odometry.map_or(previous, |u| previous.compose(&u));
                self.frontend.track(predicted, &step.observations, track)
            }
        };
        let timing = Timing {
            frontend_ms: ms(t),
            ..Timing::default()
        };
        if track.lost {
            out.events.push(Event::TrackingLost {
                tracked: track.tracked.len(),
            });
        }
        if let Some(r) = track.report.as_ref().filter(|r| r.stop.is_failure()) {
            out.events.push(Event::SolveFailed {
                stage: "frontend",
                reason: format!("{:?}", r.stop),
            });
        }
        out.step = step.index;
        out.time = step.time;
        out.truth = step.truth;
        out.estimate = track.pose;
        out.covariance = track.covariance;
        out.window_poses.clear();
        out.window_landmarks.clear();
        out.loop_closures = None;
        // The track's list becomes the snapshot's, the snapshot's old one the next track's.
        std::mem::swap(&mut out.tracked, &mut track.tracked);
        out.observations.clear();
        out.observations.extend_from_slice(&step.observations);
        out.sensor = self.sensor;
        out.tracking_lost = track.lost;
        out.frontend = track.report.take();
        out.backend = None;
        out.timing = timing;
        out.observability = None;
    }

    /// A front-end-only variant's snapshot: the tracked pose and the landmarks it observed.
    fn frontend_only(&mut self, index: usize, out: &mut Snapshot) {
        let track = &self.track;
        self.trajectory.push((index, track.pose));
        self.last = Some(track.pose);
        out.map_landmarks = None;
        out.window_poses.push(PoseEstimate {
            step: index,
            pose: track.pose,
            covariance: track.covariance,
        });
        out.window_landmarks
            .extend(
                track
                    .observed
                    .iter()
                    .map(|&(id, position)| LandmarkEstimate {
                        id,
                        position,
                        covariance: None,
                    }),
            );
    }

    /// The back-end's part of the step: the new pose, the solve, the shrink, the front-end's
    /// map refreshed from the window; events and timing into `out`. Returns the latest step.
    fn backend_step(
        &mut self,
        step: &Step,
        scope: Scope,
        spare_ids: Vec<u32>,
        out: &mut Snapshot,
    ) -> usize {
        let t = Instant::now();
        let backend = self.backend.as_mut().expect("a back-end variant");
        let new = NewPose {
            step: step.index,
            pose: self.track.pose,
            observations: &step.observations,
            odometry: step.odometry.map(|u| (u, step.odometry_sqrt_info)),
            new_landmarks: &self.track.initialised,
        };
        backend.add_pose(&new, &mut self.closures);
        self.loop_closures += self.closures.len();
        out.loop_closures = Some(self.loop_closures);
        out.events
            .extend(self.closures.iter().map(|c| Event::LoopClosure {
                landmark: c.landmark,
                unseen_steps: c.unseen_steps,
            }));
        backend.set_covariance_scope(scope);
        let report = backend.solve();
        if report.stop.is_failure() {
            out.events.push(Event::SolveFailed {
                stage: "backend",
                reason: format!("{:?}", report.stop),
            });
        }
        let (latest_step, latest) = backend.latest().expect("a pose was just added");
        let removal = backend.shrink(spare_ids);
        // Every landmark's last back-end estimate, kept as it leaves the window.
        for &(id, position) in backend.departed() {
            self.latest_map.insert(id, position);
        }
        self.frontend.set_map(backend.landmark_map());
        out.timing.backend_ms = ms(t) - backend.solve_covariance_ms();
        out.observability = backend.observability();
        if let Some(r) = removal {
            out.events.push(if r.prior_dim > 0 {
                Event::Marginalized(r)
            } else {
                Event::Dropped(r)
            });
        }
        out.estimate = latest;
        out.backend = Some(report);
        self.last = Some(latest);
        latest_step
    }

    /// The window's poses and landmarks (and a map-keeping window's map) with their
    /// covariances into `out`.
    fn window_snapshot(&mut self, latest_step: usize, full: bool, out: &mut Snapshot) {
        let backend = self.backend.as_ref().expect("a back-end variant");
        let (states, cov) = (backend.states(), &self.covariances);
        let first_shown = if full {
            latest_step.saturating_sub(self.display_window.saturating_sub(1))
        } else {
            0
        };
        out.window_poses
            .extend(
                states
                    .poses
                    .range(first_shown..)
                    .map(|(&k, &pose)| PoseEstimate {
                        step: k,
                        pose,
                        covariance: cov.poses.get(&k).copied().flatten(),
                    }),
            );
        out.covariance = cov.poses.get(&latest_step).copied().flatten();
        let mut map_landmarks = out.map_landmarks.take().unwrap_or_default();
        map_landmarks.clear();
        let keeps_map = self.variant.mode.keeps_map();
        let lists = Lists {
            found: &mut self.found,
            by_id: &mut self.by_id,
        };
        if full || keeps_map {
            let (poses, shown) = (&mut self.shown_poses, &mut self.shown);
            poses.clear();
            poses.extend(out.window_poses.iter().map(|p| p.step));
            backend.landmarks_observed_by(poses, shown);
            landmark_estimates(
                backend,
                cov,
                &mut shown.iter().copied(),
                lists,
                &mut out.window_landmarks,
            );
            if keeps_map {
                let lists = Lists {
                    found: &mut self.found,
                    by_id: &mut self.by_id,
                };
                let mut rest = states
                    .landmarks
                    .keys()
                    .copied()
                    .filter(|s| shown.binary_search(s).is_err());
                landmark_estimates(backend, cov, &mut rest, lists, &mut map_landmarks);
                out.map_landmarks = Some(map_landmarks);
            }
        } else {
            landmark_estimates(
                backend,
                cov,
                &mut states.landmarks.keys().copied(),
                lists,
                &mut out.window_landmarks,
            );
        }
    }
}

/// The ID list of the last removal in `out`'s events, for this step's removal to be made in.
fn take_removal_ids(out: &mut Snapshot) -> Vec<u32> {
    out.events
        .iter_mut()
        .find_map(|e| match e {
            Event::Marginalized(r) | Event::Dropped(r) => Some(std::mem::take(&mut r.landmarks)),
            _ => None,
        })
        .unwrap_or_default()
}

/// Storage the landmark lists of a snapshot are sorted in.
struct Lists<'a> {
    found: &'a mut Vec<LandmarkEstimate>,
    by_id: &'a mut Vec<u64>,
}

/// The landmark states `ids` (ascending) by landmark ID into `into`; a later state of an ID
/// replaces an earlier one. Each state's bookkeeping, value and covariance are found by
/// walking their lists (each in state order) beside the ids.
fn landmark_estimates(
    backend: &Backend,
    cov: &Covariances,
    ids: &mut dyn Iterator<Item = usize>,
    lists: Lists<'_>,
    into: &mut Vec<LandmarkEstimate>,
) {
    let Lists { found, by_id } = lists;
    found.clear();
    let mut infos = AscendingLookup::new(backend.landmark_infos());
    let mut positions = AscendingLookup::new(backend.states().landmarks.iter());
    let mut covariances = AscendingLookup::new(cov.landmarks.iter());
    found.extend(ids.filter_map(|s| {
        infos.get(&s).map(|info| LandmarkEstimate {
            id: info.id,
            position: *positions.get(&s).expect("a state for every landmark"),
            covariance: covariances.get(&s).copied().flatten(),
        })
    }));
    // The states of one ID in the order they came: by ID, then by that order, each pair as
    // one word with the ID in its high half.
    by_id.clear();
    by_id.extend(
        (0u32..)
            .zip(found.iter())
            .map(|(i, e)| (u64::from(e.id) << 32) | u64::from(i)),
    );
    by_id.sort_unstable();
    for &key in by_id.iter() {
        let e = found[(key & u64::from(u32::MAX)) as usize];
        match into.last_mut() {
            Some(last) if last.id == e.id => *last = e,
            _ => into.push(e),
        }
    }
}
