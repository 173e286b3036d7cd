//! The back-ends: a sliding window (or the whole run) re-optimised at every step, and the
//! one-shot solves of whole measurement graphs ([`batch`]). All are built on
//! [`crate::solver`].
//!
//! ```text
//! window ─────────── the states and factors (poses, landmarks by ID and anchor, the prior)
//!   │  solve: LM over the window (first-estimate Jacobians at the fej points)
//!   ▼
//! marginalization ── the oldest pose out: Schur complement into a new prior, or dropped
//! map_window ─────── … or absorbed into the map prior, the landmarks kept
//! covariance ─────── marginal covariances from an undamped factorisation
//! observability ──── information along the unobservable rigid motions
//! ```

pub mod batch;
mod covariance;
mod fej;
mod map_prior;
mod map_window;
mod marginalization;
mod observability;
mod settings;
mod window;

pub use covariance::{Covariances, Scope};
pub use marginalization::Removal;
pub use observability::Observability;
pub use settings::{BackendSettings, Horizon, Retire};
pub use window::{LandmarkInfo, LoopClosure, NewPose};

use covariance::{blocks_into, wanted_keys, KeyLists};
use fej::FejPoints;
use map_window::{MapKeeping, MapShrink, MapWorkspace};
use marginalization::{Shrink, ShrinkWorkspace};
use window::{FactorNoise, Window};

use crate::geometry::Pose2;
use crate::solver::{
    levenberg_marquardt, linearize, FactorList, FactorProblem, LinearPrior, LinearizationPoints,
    SolveReport, SolverWorkspace, States,
};
use nalgebra::Vector2;
use std::time::Instant;

/// The back-end of a variant: its window, what marginalisation left, and its workspace.
#[derive(Debug, Clone)]
pub struct Backend {
    settings: BackendSettings,
    window: Window,
    /// A sliding window's first-estimate points (a map-keeping window's are its map prior's).
    fej: FejPoints,
    /// A map-keeping window's map prior.
    map: MapKeeping,
    /// With [`BackendSettings::observability`]: the prior as it would be without the gauge,
    /// made by the same marginalisations at the same points as the real one.
    gauge_free_prior: Option<LinearPrior>,
    /// What the next [`Self::covariances_into`] will ask for, and with
    /// [`BackendSettings::covariance_from_solve`] its blocks from the last solve.
    covariance_scope: Scope,
    solved: Covariances,
    solved_valid: bool,
    solved_ms: f64,
    ws: Workspace,
}

/// Everything the back-end computes in, kept from step to step: no result depends on what
/// it holds.
#[derive(Debug, Clone, Default)]
struct Workspace {
    solver: SolverWorkspace,
    shrink: ShrinkWorkspace,
    map: MapWorkspace,
    lists: KeyLists,
}

impl Backend {
    pub fn new(settings: BackendSettings) -> Self {
        let fej = matches!(settings.horizon, Horizon::Window { fej: true, .. });
        Self {
            settings,
            window: Window::default(),
            fej: FejPoints::new(fej),
            map: MapKeeping::default(),
            gauge_free_prior: None,
            covariance_scope: Scope::All,
            solved: Covariances::default(),
            solved_valid: false,
            solved_ms: 0.0,
            ws: Workspace::default(),
        }
    }

    /// The scope the step's [`Self::covariances_into`] will ask for, which a back-end that
    /// takes its covariances from the solve computes during [`Self::solve`].
    pub fn set_covariance_scope(&mut self, scope: Scope) {
        self.covariance_scope = scope;
    }

    /// The time the last solve spent on the covariances it kept [ms].
    pub fn solve_covariance_ms(&self) -> f64 {
        self.solved_ms
    }

    pub fn states(&self) -> &States {
        &self.window.states
    }

    pub fn latest(&self) -> Option<(usize, Pose2)> {
        self.window.latest()
    }

    /// Landmark ID to estimate, for the landmarks in the window, by ID.
    pub fn landmark_map(&self) -> impl Iterator<Item = (u32, Vector2<f64>)> + '_ {
        self.window.landmark_map()
    }

    /// The landmarks the last shrink removed, by ID, each with its estimate as it left.
    pub fn departed(&self) -> &[(u32, Vector2<f64>)] {
        &self.window.departed
    }

    /// Every landmark state's ID and anchor, in state order.
    pub fn landmark_infos(&self) -> impl Iterator<Item = (&usize, &LandmarkInfo)> + '_ {
        self.window.info.iter()
    }

    /// The landmark states observed by any of `poses` (sorted), sorted, into `out`.
    pub fn landmarks_observed_by(&self, poses: &[usize], out: &mut Vec<usize>) {
        self.window.landmarks_observed_by(poses, out);
    }

    /// Every pose's last estimate: those that left the window, then the window.
    pub fn trajectory(&self) -> Vec<(usize, Pose2)> {
        self.window.trajectory()
    }

    /// Adds a pose with its measurements; the loop closures it makes go into `closures`.
    pub fn add_pose(&mut self, new: &NewPose<'_>, closures: &mut Vec<LoopClosure>) {
        let s = &self.settings;
        let noise = FactorNoise {
            sensor: s.sensor,
            observation_sqrt_info: s.observation_sqrt_info,
            odometry_sigma: s.odometry_sigma,
            gauge_sigma: s.gauge_sigma,
            loop_gap: s.loop_gap,
        };
        self.window.add_pose(new, &noise, closures);
    }

    /// One LM solve of the window. A map-keeping window solves its poses and the landmarks
    /// they observe with the map prior's marginal, then moves the rest of the map to its
    /// conditional mean.
    pub fn solve(&mut self) -> SolveReport {
        let keeps_map = matches!(self.settings.horizon, Horizon::MapWindow { .. });
        if keeps_map {
            self.map
                .refresh_marginal(&mut self.window, &mut self.ws.map);
        }
        let report = self.solve_window();
        self.solved_valid = false;
        self.solved_ms = 0.0;
        if self.settings.covariance_from_solve {
            let t = Instant::now();
            wanted_keys(
                &self.window,
                self.covariance_scope,
                &mut self.ws.lists.wanted,
            );
            self.solved_valid =
                blocks_into(&mut self.ws.solver, &mut self.ws.lists, &mut self.solved);
            self.solved_ms = t.elapsed().as_secs_f64() * 1e3;
        }
        if keeps_map {
            self.map.condition(&mut self.window, &mut self.ws.map);
        }
        report
    }

    /// LM over the window's factors and prior, into its states.
    fn solve_window(&mut self) -> SolveReport {
        let Self {
            settings,
            window,
            fej,
            map,
            ws,
            ..
        } = self;
        let p = FactorProblem {
            factors: FactorList::grouped(window.measurements.groups(), window.gauge.as_slice()),
            prior: window.prior.as_ref(),
            fixed: &window.fixed,
            points: points(settings.horizon, fej, map),
            eliminate: true,
        };
        levenberg_marquardt(&p, &mut window.states, &settings.lm, &mut ws.solver)
    }

    /// If the window holds more than `W` poses, removes the oldest (with the landmarks it
    /// anchors, unless the window keeps its map); the removal's ID list is made in the
    /// storage of `ids`.
    pub fn shrink(&mut self, ids: Vec<u32>) -> Option<Removal> {
        self.window.departed.clear();
        let Self {
            settings,
            window,
            fej,
            map,
            gauge_free_prior,
            ws,
            ..
        } = self;
        let free = settings.observability.then_some(gauge_free_prior);
        match settings.horizon {
            Horizon::Full => None,
            Horizon::Window {
                size,
                prior,
                retire,
                ..
            } => marginalization::shrink(
                window,
                Shrink {
                    size,
                    prior,
                    retire,
                },
                fej,
                free,
                &mut ws.shrink,
                ids,
            ),
            Horizon::MapWindow {
                size,
                fej,
                max_landmarks,
            } => map.shrink(
                window,
                MapShrink {
                    size,
                    fej,
                    max_landmarks,
                },
                free,
                &mut ws.map,
                ids,
            ),
        }
    }

    /// Marginal covariances of the states `scope` names, from the information of the window's
    /// problem (prior included) at the current estimate, into `out`. With
    /// [`BackendSettings::covariance_from_solve`], those the last solve kept, when it kept
    /// them for this scope.
    pub fn covariances_into(&mut self, scope: Scope, out: &mut Covariances) {
        if self.settings.covariance_from_solve
            && self.solved_valid
            && scope == self.covariance_scope
        {
            let (solved, states) = (&self.solved, &self.window.states);
            wanted_keys(&self.window, scope, &mut self.ws.lists.wanted);
            out.reset(&self.ws.lists.wanted);
            for (&p, b) in solved
                .poses
                .iter()
                .filter(|(p, _)| states.poses.contains_key(p))
            {
                out.poses.insert(p, *b);
            }
            for (&l, b) in solved
                .landmarks
                .iter()
                .filter(|(l, _)| states.landmarks.contains_key(l))
            {
                out.landmarks.insert(l, *b);
            }
            return;
        }
        let Self {
            settings,
            window,
            fej,
            map,
            ws,
            ..
        } = self;
        wanted_keys(window, scope, &mut ws.lists.wanted);
        let p = FactorProblem {
            factors: window.factor_list(),
            prior: window.prior.as_ref(),
            fixed: &window.fixed,
            points: points(settings.horizon, fej, map),
            eliminate: true,
        };
        if !linearize(&p, &window.states, &mut ws.solver) {
            out.reset(&ws.lists.wanted);
            return;
        }
        // A factorisation of another system than these normal equations is stale.
        ws.solver.factorization.forget();
        let solved = blocks_into(&mut ws.solver, &mut ws.lists, out);
        if solved && scope == Scope::All && matches!(settings.horizon, Horizon::MapWindow { .. }) {
            map.map_covariances(window, &mut ws.solver, &mut ws.map, out);
        }
    }

    /// Information of the window's linearised system along the unobservable rigid motions:
    /// its factors without the gauge, the prior as made without the gauge, Jacobians where the
    /// solver takes them. `None` unless [`BackendSettings::observability`] is on and the window
    /// marginalises into a prior.
    pub fn observability(&self) -> Option<Observability> {
        let marginalising = matches!(
            self.settings.horizon,
            Horizon::Window { prior: true, .. } | Horizon::MapWindow { .. }
        );
        if !(self.settings.observability && marginalising) {
            return None;
        }
        let measurements = FactorList::grouped(self.window.measurements.groups(), &[]);
        let points = points(self.settings.horizon, &self.fej, &self.map);
        observability::observability(
            &self.window.states,
            measurements,
            self.gauge_free_prior.as_ref(),
            points,
        )
    }
}

/// The points Jacobians must use: with FEJ, those of the prior's states (a map-keeping
/// window's map prior's).
fn points<'a>(
    horizon: Horizon,
    fej: &'a FejPoints,
    map: &'a MapKeeping,
) -> &'a LinearizationPoints {
    match horizon {
        Horizon::MapWindow { fej: true, .. } => map.prior.points(),
        _ => fej.points(),
    }
}

#[cfg(test)]
mod tests;
