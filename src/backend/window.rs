//! The back-end: the states and factors of a sliding window (or of the whole run), one LM
//! solve per step, and what happens to the oldest pose when the window overflows.
//!
//! Every landmark state is *anchored* by the pose that first observed it. When the window
//! holds more than `W` poses, the oldest pose and the landmarks it anchors leave:
//! - with a prior, every factor touching them (their observations, the gauge, the previous
//!   prior) is marginalised into one new prior ([`crate::solver::marginalize`]);
//! - without, those factors are dropped and the oldest remaining pose is held fixed to
//!   keep the gauge.
//!
//! A landmark ID observed again after its state left gets a new state.
//!
//! A window that keeps its map ([`Horizon::MapWindow`]) marginalises only the oldest pose:
//! its landmarks stay, with the information of the marginalised factors in a prior over the
//! map ([`super::map_prior`]), so a landmark seen again reuses its state and a revisit closes
//! the loop. At most `max_landmarks` landmarks are kept; beyond that the ones unseen for
//! longest are marginalised into the prior. `W = 1` with no budget is EKF-SLAM's state (one
//! pose and the whole map); a window without a map is the other end.

use super::map_prior::MapPrior;
use super::observability::{observability, Observability};
use crate::config::LmConfig;
use crate::geometry::{Pose2, SensorModel};
use crate::solver::{
    diagonal_sqrt_info3, levenberg_marquardt_fej_in, marginalize_fej, marginalize_fej_in,
    normal_equations_fej_in, Factor, Kernels, Key, LastSolve, LinearizationPoints,
    ObservationFactor, OdometryFactor, Ordering, PosePriorFactor, SolveReport, States, Workspace,
};
use crate::solver::{recycled, reshape, CompileStorage};
use crate::sorted_map::SortedMap;
use crate::step::Observation;
use nalgebra::{DMatrix, DVector, Matrix2, Matrix3, Vector2, Vector3};
use std::borrow::Cow;
use std::cell::RefCell;
use std::collections::BTreeSet;

/// How the back-end bounds its problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Horizon {
    /// Keep every state; every step re-optimises the whole run.
    Full,
    /// Keep the latest `size` poses; `prior` chooses marginalisation over dropping.
    Window {
        size: usize,
        prior: bool,
        retire: Retire,
        /// First-estimate Jacobians: the states a prior depends on keep the prior's
        /// linearisation point in every Jacobian (of the prior, of the factors that touch
        /// them, and in later marginalisations). When false, every Jacobian is taken at the
        /// current estimate and each new prior is linearised there: the classic inconsistent
        /// scheme, which gains spurious information.
        fej: bool,
    },
    /// Keep the latest `size` poses and the map: only poses leave, marginalised into a prior
    /// over the landmarks they saw; beyond `max_landmarks` landmarks, those unseen longest
    /// are marginalised too.
    MapWindow {
        size: usize,
        fej: bool,
        max_landmarks: Option<usize>,
    },
}

/// Which landmarks leave the window with the oldest pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retire {
    /// Every landmark the pose anchors (first observed), even if later poses observe it.
    Anchored,
    /// Only anchored landmarks that no remaining pose observes; the others are re-anchored
    /// to their oldest remaining observer. Without a prior this keeps the remaining poses'
    /// observations instead of discarding them with the landmark.
    Unobserved,
}

/// Back-end settings.
#[derive(Debug, Clone)]
pub struct BackendSettings {
    pub horizon: Horizon,
    pub gauge_sigma: [f64; 3],
    /// The sensor model and the square root of its information.
    pub sensor: SensorModel,
    pub observation_sqrt_info: Matrix2<f64>,
    /// Standard deviations of odometry factors (`None`: no odometry factors).
    pub odometry_sigma: Option<[f64; 3]>,
    pub lm: LmConfig,
    /// A state observed again after more than this many steps unseen is a loop closure.
    pub loop_gap: usize,
    /// Keep what [`Backend::observability`] needs: a copy of the marginalisation prior
    /// made without the gauge (one more marginalisation per step). Off by default, so
    /// that runs that do not ask for the diagnostic cost what they did.
    pub observability: bool,
    /// Take the marginal covariances ([`Backend::covariances_into`]) from the solve's last
    /// linearisation, before the shrink (whose marginalisation leaves the other states'
    /// marginals as they are), instead of relinearising the problem the shrink leaves at the
    /// solved values (the default). With one LM iteration per step that is the information
    /// at the values the step started from. An undamped last solve's factorisation is that
    /// information's; a damped one's is not (a relative damping of 10⁻⁶ shrinks Victoria
    /// Park's heading variance threefold), so its system is factorised again undamped.
    /// Window horizons only.
    pub covariance_from_solve: bool,
}

/// A landmark state observed again after more than [`BackendSettings::loop_gap`] steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LoopClosure {
    pub landmark: u32,
    pub unseen_steps: usize,
}

/// A landmark state and where it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandmarkInfo {
    pub id: u32,
    /// Pose (step) that first observed it.
    pub anchor: usize,
}

/// What left the window at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Removal {
    pub pose: usize,
    pub landmarks: Vec<u32>,
    /// Dimension of the new prior (0 when the information was dropped).
    pub prior_dim: usize,
}

/// Which marginal covariances [`Backend::covariances`] computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Every state: the window's ellipses and the landmark NEES.
    All,
    /// The latest pose and the landmarks it observes.
    LatestAndItsLandmarks,
    /// The latest pose only: what a consumer of the online estimate needs.
    Latest,
}

/// Marginal covariances at the last solution. `None` marks a fixed state.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Covariances {
    pub poses: Blocks<Matrix3<f64>>,
    pub landmarks: Blocks<Matrix2<f64>>,
}

/// Covariance blocks by state id, in id order: a sorted list, refilled in its storage (an
/// ordered map would allocate its nodes anew at every step).
#[derive(Debug, Clone, PartialEq)]
pub struct Blocks<M> {
    entries: Vec<(usize, Option<M>)>,
}

impl<M> Default for Blocks<M> {
    fn default() -> Self {
        Self {
            entries: Vec::new(),
        }
    }
}

impl<M> Blocks<M> {
    fn clear(&mut self) {
        self.entries.clear();
    }

    /// Sets the block of `id` (appended when `id` is above every id held, as the callers'
    /// ids come in order).
    fn insert(&mut self, id: usize, block: Option<M>) {
        match self.entries.last() {
            Some(&(last, _)) if last >= id => match self.position(id) {
                Ok(i) => self.entries[i].1 = block,
                Err(i) => self.entries.insert(i, (id, block)),
            },
            _ => self.entries.push((id, block)),
        }
    }

    fn position(&self, id: usize) -> Result<usize, usize> {
        self.entries.binary_search_by_key(&id, |e| e.0)
    }

    /// `(id, block)` in id order.
    pub fn iter(&self) -> impl Iterator<Item = (&usize, &Option<M>)> + '_ {
        self.entries.iter().map(|(id, block)| (id, block))
    }

    /// The block of `id`: `None` if `id` was not asked for, `Some(None)` if it has none.
    pub fn get(&self, id: &usize) -> Option<&Option<M>> {
        self.position(*id).ok().map(|i| &self.entries[i].1)
    }

    pub fn get_mut(&mut self, id: &usize) -> Option<&mut Option<M>> {
        self.position(*id).ok().map(|i| &mut self.entries[i].1)
    }
}

impl<M> std::ops::Index<&usize> for Blocks<M> {
    type Output = Option<M>;

    fn index(&self, id: &usize) -> &Option<M> {
        self.get(id).expect("the state's covariance was asked for")
    }
}

/// What [`Backend::covariances_into`] lists on its way, kept from step to step.
#[derive(Debug, Default)]
struct CovarianceLists {
    wanted: Vec<Key>,
    free: Vec<Key>,
    ranges: Vec<(usize, usize)>,
    blocks: Vec<[f64; 9]>,
    /// A map-keeping window's: the dimensions of the states its prior shares with the
    /// window, their covariance after the solve, and the map's landmarks outside it.
    dims: Vec<usize>,
    p_known: DMatrix<f64>,
    map: Vec<Key>,
}

/// With [`BackendSettings::covariance_from_solve`]: the covariance blocks of the states the
/// step's [`Backend::covariances_into`] wants, from its solve's factorisation, by key in
/// key order (each block column-major in a fixed array, as computed).
#[derive(Debug, Clone, Default)]
struct SolvedCovariances {
    keys: Vec<Key>,
    /// Each key's offset and dimension in the solve's normal equations.
    ranges: Vec<(usize, usize)>,
    blocks: Vec<[f64; 9]>,
    /// The blocks are the last solve's, and every one of them is finite.
    valid: bool,
    /// The time the solve took to compute them [ms].
    ms: f64,
}

#[derive(Debug, Clone)]
pub struct Backend {
    settings: BackendSettings,
    states: States,
    info: SortedMap<usize, LandmarkInfo>,
    active: SortedMap<u32, usize>,
    next_landmark: usize,
    observations: PoseGroups,
    gauge: Option<Factor>,
    prior: Option<Factor>,
    fixed: BTreeSet<Key>,
    retired: Vec<(usize, Pose2)>,
    /// The map-keeping window's prior (covariance form); `prior` then holds its marginal
    /// over the states the window touches.
    map_prior: MapPrior,
    /// Last step each landmark state was observed.
    last_seen: SortedMap<usize, usize>,
    /// The landmarks the last shrink removed, by ID, with their estimates as they left.
    departed: Vec<(u32, Vector2<f64>)>,
    /// With [`BackendSettings::observability`]: the prior as it would be without the gauge
    /// (in information form, for the map-keeping window too), made by the same
    /// marginalisations at the same linearisation points as the real one.
    gauge_free_prior: Option<Factor>,
    /// With first-estimate Jacobians, the sliding window's prior's linearisation points,
    /// made once when the prior is (every solve, marginalisation and covariance reads them).
    prior_points: LinearizationPoints,
    /// The storage of the solve's factorisations and of the covariance's, each kept from
    /// step to step: each sees a reduced system of one shape once the window is full (the
    /// solve's with the new pose, the covariance's after the oldest has left), so it is
    /// refactorised in place.
    solve_workspace: Kept<Workspace>,
    covariance_workspace: Kept<Workspace>,
    /// The storage of the compiled problems of the solve, the marginalisation and the
    /// covariance, kept from step to step (one each, at the sizes of its own problem).
    solve_compile: Kept<CompileStorage>,
    marginal_compile: Kept<CompileStorage>,
    covariance_compile: Kept<CompileStorage>,
    covariance_lists: Kept<CovarianceLists>,
    /// A map-keeping window's lists of the keys its factors touch and of the map prior's
    /// keys among them.
    map_key_lists: Kept<(Vec<Key>, Vec<Key>)>,
    /// The keys and the map prior's version of the marginal `prior` holds (a map-keeping
    /// window's): the solve's refresh finds the shrink's marginal still current when the
    /// new pose touches no other mapped state.
    map_marginal_of: Kept<(Vec<Key>, Option<u64>)>,
    /// The storage of the factor lists the solve, the marginalisations and the covariance
    /// borrow (empty between them).
    factor_list: Kept<Vec<&'static Factor>>,
    shrink_lists: Kept<ShrinkLists>,
    /// What the next [`Self::covariances_into`] will be asked for, and with
    /// [`BackendSettings::covariance_from_solve`] its blocks from the last solve.
    covariance_scope: Scope,
    solved_covariances: SolvedCovariances,
}

/// At most this many first-estimate points of keys that left the prior are kept for keys
/// that join it (a prior's keys come and go with the landmarks the window sees).
const SPARE_POINTS: usize = 512;

/// A shrink's lists, kept from step to step: the landmarks the oldest pose anchors, the
/// keys that leave, the anchored landmarks' other observers, and the first-estimate points
/// of keys that left the prior, for those that join it.
#[derive(Default)]
struct ShrinkLists {
    anchored: Vec<usize>,
    removed: Vec<Key>,
    observer: Vec<(usize, usize)>,
    spare: Vec<DVector<f64>>,
}

/// Solver storage kept across steps ([`Workspace`], [`CompileStorage`]). It is storage
/// only: a clone starts with an empty one, and no result depends on what it holds.
#[derive(Default)]
pub(super) struct Kept<T>(pub(super) RefCell<T>);

impl<T: Default> Clone for Kept<T> {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl<T> std::fmt::Debug for Kept<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Kept")
    }
}

/// The window's observations and odometry factors, each pose's in a group of its own (its
/// odometry first), the groups in the order the poses came. The factors iterate in that
/// order, as one list would hold them. A pose leaving takes its group out whole instead of
/// moving every later factor down, and a group emptied is kept for a later pose's: a full
/// window's step allocates only for a pose that brings more factors than its kept group has
/// held.
#[derive(Debug, Clone, Default)]
struct PoseGroups {
    groups: std::collections::VecDeque<Vec<Factor>>,
    /// Emptied groups, for the next poses'.
    spare: Vec<Vec<Factor>>,
}

impl PoseGroups {
    /// Opens a group for the next pose's factors.
    fn start_group(&mut self) {
        let group = self.spare.pop().unwrap_or_default();
        self.groups.push_back(group);
    }

    /// Adds `f` to the last group.
    fn push(&mut self, f: Factor) {
        if self.groups.is_empty() {
            self.start_group();
        }
        self.groups.back_mut().expect("a group").push(f);
    }

    fn len(&self) -> usize {
        self.groups.iter().map(Vec::len).sum()
    }

    /// Every factor, in the order they were added.
    fn iter(&self) -> impl Iterator<Item = &Factor> + Clone + '_ {
        self.groups.iter().flatten()
    }

    /// References to every factor, in [`Self::iter`]'s order, appended to `list` group by
    /// group (a slice at a time, faster than one factor at a time).
    fn extend_refs<'s>(&'s self, list: &mut Vec<&'s Factor>) {
        list.reserve(self.len());
        for group in &self.groups {
            list.extend(group.iter());
        }
    }

    /// [`Self::extend_refs`] of the factors for which `wanted` holds.
    fn extend_refs_where<'s>(
        &'s self,
        list: &mut Vec<&'s Factor>,
        wanted: impl Fn(&Factor) -> bool,
    ) {
        for group in &self.groups {
            list.extend(group.iter().filter(|f| wanted(f)));
        }
    }

    /// Keeps the factors for which `keep` holds, in order; the groups left empty at the front
    /// are kept for later poses'.
    fn retain(&mut self, mut keep: impl FnMut(&Factor) -> bool) {
        for group in &mut self.groups {
            group.retain(&mut keep);
        }
        while self.groups.front().is_some_and(|g| g.is_empty()) {
            let group = self.groups.pop_front().expect("a front group");
            self.spare.push(group);
        }
    }
}

/// The window's factors (observations and odometry, the gauge, the prior) in the storage of
/// `list` (whose elements are dropped), from the backend's fields (so that its states can be
/// borrowed mutably alongside).
fn factor_list<'s>(
    list: Vec<&'static Factor>,
    observations: &'s PoseGroups,
    gauge: &'s Option<Factor>,
    prior: &'s Option<Factor>,
) -> Vec<&'s Factor> {
    let mut list: Vec<&Factor> = recycled(list);
    observations.extend_refs(&mut list);
    list.extend(gauge.iter().chain(prior.iter()));
    list
}

/// The linearisation points that Jacobians must use (with FEJ: the prior's), from the
/// backend's fields (so that its states can be borrowed mutably alongside).
fn fej_points<'s>(
    horizon: Horizon,
    prior_points: &'s LinearizationPoints,
    map_prior: &'s MapPrior,
) -> Cow<'s, LinearizationPoints> {
    match horizon {
        Horizon::Window { fej: true, .. } => Cow::Borrowed(prior_points),
        Horizon::MapWindow { fej: true, .. } => Cow::Borrowed(map_prior.points()),
        _ => Cow::Owned(LinearizationPoints::new()),
    }
}

impl Backend {
    pub fn new(settings: BackendSettings) -> Self {
        Self {
            settings,
            states: States::default(),
            info: SortedMap::new(),
            active: SortedMap::new(),
            next_landmark: 0,
            observations: PoseGroups::default(),
            gauge: None,
            prior: None,
            fixed: BTreeSet::new(),
            retired: Vec::new(),
            map_prior: MapPrior::default(),
            last_seen: SortedMap::new(),
            departed: Vec::new(),
            gauge_free_prior: None,
            prior_points: LinearizationPoints::new(),
            solve_workspace: Kept::default(),
            covariance_workspace: Kept::default(),
            solve_compile: Kept::default(),
            marginal_compile: Kept::default(),
            covariance_compile: Kept::default(),
            covariance_lists: Kept::default(),
            map_key_lists: Kept::default(),
            map_marginal_of: Kept::default(),
            factor_list: Kept::default(),
            shrink_lists: Kept::default(),
            covariance_scope: Scope::All,
            solved_covariances: SolvedCovariances::default(),
        }
    }

    /// The scope the step's [`Self::covariances_into`] will ask for, which a back-end that
    /// takes its covariances from the solve ([`BackendSettings::covariance_from_solve`])
    /// computes during [`Self::solve`] (every state's until this is called).
    pub fn set_covariance_scope(&mut self, scope: Scope) {
        self.covariance_scope = scope;
    }

    /// The time the last solve spent on the covariances it keeps for
    /// [`Self::covariances_into`] [ms] (0 unless [`BackendSettings::covariance_from_solve`]).
    pub fn solve_covariance_ms(&self) -> f64 {
        self.solved_covariances.ms
    }

    /// The states whose covariances `scope` names, in key order, into `wanted`.
    fn wanted_into(&self, scope: Scope, wanted: &mut Vec<Key>) {
        wanted.clear();
        if scope == Scope::All {
            wanted.extend(self.states.poses.keys().map(|&k| Key::Pose(k)));
            wanted.extend(self.states.landmarks.keys().map(|&k| Key::Landmark(k)));
        } else if let Some((latest, _)) = self.latest() {
            wanted.push(Key::Pose(latest));
            if scope == Scope::LatestAndItsLandmarks {
                let seen: BTreeSet<usize> = self
                    .observations
                    .iter()
                    .filter_map(|f| match f {
                        Factor::Observation(o) if o.pose == latest => Some(o.landmark),
                        _ => None,
                    })
                    .collect();
                wanted.extend(seen.into_iter().map(Key::Landmark));
            }
        }
    }

    pub fn states(&self) -> &States {
        &self.states
    }

    /// The latest pose estimate.
    pub fn latest(&self) -> Option<(usize, Pose2)> {
        self.states.poses.iter().next_back().map(|(&k, &p)| (k, p))
    }

    /// Landmark ID to state position, for the landmarks in the window, by ID.
    pub fn landmark_map(&self) -> impl Iterator<Item = (u32, Vector2<f64>)> + '_ {
        self.active
            .iter()
            .map(|(&id, s)| (id, self.states.landmark(*s)))
    }

    /// [`Self::landmark_map`]'s entries in state order: each landmark state with its
    /// bookkeeping, walked side by side, without a search per landmark. `None` unless every
    /// landmark state has its bookkeeping and there are as many active IDs (each state is
    /// then its ID's active one).
    pub fn landmark_map_by_state(&self) -> Option<impl Iterator<Item = (u32, Vector2<f64>)> + '_> {
        let (states, info) = (&self.states.landmarks, &self.info);
        let aligned = states.len() == info.len()
            && self.active.len() == info.len()
            && states.keys().eq(info.keys());
        aligned.then(|| {
            states
                .iter()
                .zip(info.iter())
                .map(|((s, position), (_, info))| {
                    debug_assert_eq!(self.active.get(&info.id), Some(s), "its ID's active state");
                    (info.id, *position)
                })
        })
    }

    /// The landmarks the last shrink removed, by ID, each with its estimate as it left (what
    /// [`Self::landmark_map`] gave for it just before): with the landmarks still in the
    /// window, every landmark's last estimate.
    pub fn departed(&self) -> &[(u32, Vector2<f64>)] {
        &self.departed
    }

    /// Removes landmark `id`, whose state `state` held `position`, from the active map,
    /// keeping its last estimate in [`Self::departed`] if the map held it at this state.
    fn depart(&mut self, id: u32, state: usize, position: Option<Vector2<f64>>) {
        if let (Some(s), Some(p)) = (self.active.remove(&id), position) {
            if s == state {
                self.departed.push((id, p));
            }
        }
    }

    /// Every landmark state's [`LandmarkInfo`], in state order.
    pub fn landmark_infos(&self) -> impl Iterator<Item = (&usize, &LandmarkInfo)> + '_ {
        self.info.iter()
    }

    /// The landmark states observed by any of `poses` (sorted), sorted and each once, into
    /// `out`.
    pub fn landmarks_observed_by_into(&self, poses: &[usize], out: &mut Vec<usize>) {
        debug_assert!(poses.is_sorted(), "the poses are sorted");
        out.clear();
        out.extend(self.observations.iter().filter_map(|f| match f {
            Factor::Observation(o) if poses.binary_search(&o.pose).is_ok() => Some(o.landmark),
            _ => None,
        }));
        out.sort_unstable();
        out.dedup();
    }

    /// Every pose's last estimate: those that left the window, then the window.
    pub fn trajectory(&self) -> Vec<(usize, Pose2)> {
        let mut out = self.retired.clone();
        out.extend(self.states.poses.iter().map(|(&k, &p)| (k, p)));
        out
    }

    fn factors(&self) -> Vec<&Factor> {
        self.factors_in(Vec::new())
    }

    /// [`Self::factors`] in the storage of `list` (whose elements are dropped).
    fn factors_in<'s>(&'s self, list: Vec<&'static Factor>) -> Vec<&'s Factor> {
        factor_list(list, &self.observations, &self.gauge, &self.prior)
    }

    /// Adds pose `step` with its initial estimate and all its observations. Landmark IDs
    /// without a state get one, initialised from `new_landmarks` (the front-end's map).
    /// The first pose is anchored by the gauge prior at `pose`. Returns the loop closures:
    /// states observed again after more than `loop_gap` steps unseen.
    #[cfg(test)]
    pub fn add_pose(
        &mut self,
        step: usize,
        pose: Pose2,
        observations: &[Observation],
        odometry: Option<(Vector3<f64>, Option<Matrix3<f64>>)>,
        new_landmarks: &SortedMap<u32, Vector2<f64>>,
    ) -> Vec<LoopClosure> {
        let mut closures = Vec::new();
        self.add_pose_into(
            step,
            pose,
            observations,
            odometry,
            new_landmarks,
            &mut closures,
        );
        closures
    }

    /// [`Self::add_pose`], the loop closures into `closures` (refilled in its storage).
    pub fn add_pose_into(
        &mut self,
        step: usize,
        pose: Pose2,
        observations: &[Observation],
        odometry: Option<(Vector3<f64>, Option<Matrix3<f64>>)>,
        new_landmarks: &SortedMap<u32, Vector2<f64>>,
        closures: &mut Vec<LoopClosure>,
    ) {
        closures.clear();
        self.observations.start_group();
        if let (Some((z, sqrt)), Some(sigma), Some((prev, _))) =
            (odometry, self.settings.odometry_sigma, self.latest())
        {
            self.observations.push(Factor::Odometry(OdometryFactor {
                from: prev,
                to: step,
                z,
                sqrt_info: sqrt.unwrap_or_else(|| diagonal_sqrt_info3(sigma)),
            }));
        }
        if self.states.poses.is_empty() && self.retired.is_empty() {
            self.gauge = Some(Factor::PosePrior(PosePriorFactor {
                pose: step,
                mean: pose,
                sqrt_info: diagonal_sqrt_info3(self.settings.gauge_sigma),
            }));
        }
        self.states.poses.insert(step, pose);
        let sqrt_info = self.settings.observation_sqrt_info;
        let model = self.settings.sensor;
        for o in observations {
            let state = match self.active.get(&o.id) {
                Some(&s) => s,
                None => {
                    let init = new_landmarks
                        .get(&o.id)
                        .copied()
                        .unwrap_or_else(|| model.landmark(&pose, &o.z));
                    let s = self.next_landmark;
                    self.next_landmark += 1;
                    self.states.landmarks.insert(s, init);
                    self.info.insert(
                        s,
                        LandmarkInfo {
                            id: o.id,
                            anchor: step,
                        },
                    );
                    self.active.insert(o.id, s);
                    s
                }
            };
            if let Some(last) = self.last_seen.insert(state, step) {
                let unseen = step.saturating_sub(last);
                if unseen > self.settings.loop_gap {
                    closures.push(LoopClosure {
                        landmark: o.id,
                        unseen_steps: unseen,
                    });
                }
            }
            self.observations
                .push(Factor::Observation(ObservationFactor {
                    pose: step,
                    landmark: state,
                    z: o.z,
                    sqrt_info,
                    model,
                }));
        }
    }

    /// The linearisation points that Jacobians must use (with FEJ: the prior's).
    fn fej_points(&self) -> Cow<'_, LinearizationPoints> {
        fej_points(self.settings.horizon, &self.prior_points, &self.map_prior)
    }

    /// The map prior's keys that the window's factors touch, in the prior's order, into
    /// `out` (`touched`: storage): its marginal over them is the window's prior.
    fn map_keys_in_window_into(&self, touched: &mut Vec<Key>, out: &mut Vec<Key>) {
        touched.clear();
        touched.extend(
            self.observations
                .iter()
                .chain(self.gauge.iter())
                .flat_map(|f| f.key_iter()),
        );
        touched.sort_unstable();
        touched.dedup();
        out.clear();
        out.extend(
            self.map_prior
                .keys()
                .iter()
                .copied()
                .filter(|k| touched.binary_search(k).is_ok()),
        );
    }

    /// For a map-keeping window: the window's prior, the map prior's marginal over the states
    /// the window touches.
    fn refresh_map_marginal(&mut self) {
        if matches!(self.settings.horizon, Horizon::MapWindow { .. }) {
            let mut lists = self.map_key_lists.0.borrow_mut();
            let (touched, keys) = &mut *lists;
            self.map_keys_in_window_into(touched, keys);
            // The marginal is a function of the keys and the map prior alone.
            let mut of = self.map_marginal_of.0.borrow_mut();
            let version = self.map_prior.version();
            if of.1 == Some(version) && of.0 == *keys {
                return;
            }
            let old = match self.prior.take() {
                Some(Factor::Linear(p)) => Some(p),
                _ => None,
            };
            self.prior = self.map_prior.marginal(keys, old).map(Factor::Linear);
            of.0.clear();
            of.0.extend_from_slice(keys);
            of.1 = Some(version);
        }
    }

    /// One LM solve of the current problem. A map-keeping window solves its poses and the
    /// landmarks they observe with the map prior's marginal, then moves the rest of the map
    /// to its conditional mean.
    pub fn solve(&mut self) -> SolveReport {
        self.refresh_map_marginal();
        let points = fej_points(self.settings.horizon, &self.prior_points, &self.map_prior);
        // The factors borrowed field by field, so that the states can be borrowed mutably.
        let refs = factor_list(
            self.factor_list.0.take(),
            &self.observations,
            &self.gauge,
            &self.prior,
        );
        let from_solve = self.settings.covariance_from_solve;
        let mut solved = std::mem::take(&mut self.solved_covariances);
        solved.valid = false;
        solved.ms = 0.0;
        if from_solve {
            self.wanted_into(self.covariance_scope, &mut solved.keys);
        }
        let mut compile = self.solve_compile.0.borrow_mut();
        // A window's and a batch's factors touch every state they hold; a map-keeping
        // window's states include the map beyond its factors.
        compile.expect_every_state_touched(!matches!(
            self.settings.horizon,
            Horizon::MapWindow { .. }
        ));
        let report = levenberg_marquardt_fej_in(
            &mut self.states,
            &refs,
            &self.fixed,
            &self.settings.lm,
            &points,
            &mut self.solve_workspace.0.borrow_mut(),
            &mut compile,
            |last| {
                if from_solve {
                    let t = std::time::Instant::now();
                    solved.valid = covariances_of_last_solve(last, &mut solved);
                    solved.ms = t.elapsed().as_secs_f64() * 1e3;
                }
            },
        );
        drop(compile);
        self.solved_covariances = solved;
        *self.factor_list.0.borrow_mut() = recycled(refs);
        if let (Horizon::MapWindow { .. }, Some(Factor::Linear(p))) =
            (self.settings.horizon, &self.prior)
        {
            self.map_prior.condition(&p.keys, &mut self.states);
        }
        report
    }

    /// If the window holds more than `W` poses, removes the oldest with the landmarks it
    /// anchors (marginalised or dropped, as configured).
    #[cfg(test)]
    pub fn shrink(&mut self) -> Option<Removal> {
        self.shrink_into(Vec::new())
    }

    /// [`Self::shrink`], the removal's list of landmark IDs in the storage of `ids` (a
    /// removal's that its user is done with).
    pub fn shrink_into(&mut self, mut ids: Vec<u32>) -> Option<Removal> {
        self.departed.clear();
        let (size, prior, retire) = match self.settings.horizon {
            Horizon::Full => return None,
            Horizon::MapWindow {
                size,
                fej,
                max_landmarks,
            } => return self.shrink_keeping_the_map(size, fej, max_landmarks, ids),
            Horizon::Window {
                size,
                prior,
                retire,
                ..
            } => (size, prior, retire),
        };
        if self.states.poses.len() <= size {
            return None;
        }
        let (&oldest, &oldest_pose) = self.states.poses.iter().next()?;
        let mut lists = std::mem::take(&mut *self.shrink_lists.0.borrow_mut());
        let ShrinkLists {
            anchored,
            removed,
            observer,
            spare,
        } = &mut lists;
        anchored.clear();
        anchored.extend(
            self.info
                .iter()
                .filter(|(s, i)| i.anchor == oldest && self.states.landmarks.contains_key(s))
                .map(|(&s, _)| s),
        );
        if retire == Retire::Unobserved {
            // Oldest remaining observer of each anchored landmark (`anchored` is sorted):
            // the first of its (landmark, pose) pairs once they are sorted.
            observer.clear();
            observer.extend(self.observations.iter().filter_map(|f| match f {
                Factor::Observation(o)
                    if o.pose != oldest && anchored.binary_search(&o.landmark).is_ok() =>
                {
                    Some((o.landmark, o.pose))
                }
                _ => None,
            }));
            observer.sort_unstable();
            observer.dedup_by_key(|&mut (landmark, _)| landmark);
            anchored.retain(|s| {
                match observer.binary_search_by_key(s, |&(landmark, _)| landmark) {
                    Ok(at) => {
                        if let Some(i) = self.info.get_mut(s) {
                            i.anchor = observer[at].1;
                        }
                        false
                    }
                    Err(_) => true,
                }
            });
        }
        // What leaves, sorted (a pose's key before a landmark's) and searched once per
        // factor.
        removed.clear();
        removed.push(Key::Pose(oldest));
        removed.extend(anchored.iter().map(|&s| Key::Landmark(s)));
        let removed = &*removed;
        // An observation touches them through its pose or its landmark: two comparisons and
        // a search of the few anchored landmarks instead of a test per removed key. Their
        // state ids, given in the order the landmarks were first seen, are mostly the
        // window's oldest, so most observations fall outside their range without the search.
        let anchored_ids = &*anchored;
        debug_assert!(anchored_ids.is_sorted());
        let (first, last) = (
            anchored_ids.first().copied().unwrap_or(usize::MAX),
            anchored_ids.last().copied().unwrap_or(0),
        );
        let touches = |f: &Factor| match f {
            Factor::Observation(o) => {
                o.pose == oldest
                    || ((first..=last).contains(&o.landmark)
                        && anchored_ids.binary_search(&o.landmark).is_ok())
            }
            _ => removed.iter().any(|&k| f.touches(k)),
        };

        let mut prior_dim = 0;
        if prior {
            // The real prior, and for the observability diagnostic the same marginalisation
            // without the gauge: one expression, so that both are made the same way.
            let marginalise = |with_gauge: bool| {
                let mut touching: Vec<&Factor> = recycled(self.factor_list.0.take());
                touching.reserve(self.observations.len() + 2);
                self.observations.extend_refs_where(&mut touching, touches);
                if with_gauge {
                    touching.extend(self.gauge.iter().filter(|f| touches(f)));
                    touching.extend(self.prior.iter());
                } else {
                    touching.extend(self.gauge_free_prior.iter());
                }
                let prior = marginalize_fej_in(
                    &self.states,
                    &touching,
                    removed,
                    &self.fej_points(),
                    &mut self.marginal_compile.0.borrow_mut(),
                );
                *self.factor_list.0.borrow_mut() = recycled(touching);
                prior.map(Factor::Linear)
            };
            let gauge_free = self
                .settings
                .observability
                .then(|| marginalise(false))
                .flatten();
            let new_prior = marginalise(true);
            prior_dim = match &new_prior {
                Some(Factor::Linear(p)) => p.dim(),
                _ => 0,
            };
            // The replaced prior's storage becomes the next one's.
            if let Some(Factor::Linear(old)) = std::mem::replace(&mut self.prior, new_prior) {
                self.marginal_compile
                    .0
                    .borrow_mut()
                    .marginal()
                    .recycle_prior(old);
            }
            // Only FEJ reads them ([`fej_points`]). The new prior keeps the points of the
            // keys it shares with the old one (it was linearised there), so the map is
            // updated, not rebuilt; the points of the keys that leave hold those of the keys
            // that join (and without such a prior, those of the next one's).
            let prior = match (&self.prior, self.settings.horizon) {
                (Some(Factor::Linear(p)), Horizon::Window { fej: true, .. }) => Some(p),
                _ => None,
            };
            let keys = prior.map_or(&[][..], |p| &p.keys);
            debug_assert!(keys.is_sorted());
            self.prior_points.retain(|k, x| {
                let kept = keys.binary_search(k).is_ok();
                if !kept {
                    spare.push(std::mem::replace(x, DVector::zeros(0)));
                }
                kept
            });
            for (k, x) in prior.iter().flat_map(|p| p.keys.iter().zip(&p.x_lin)) {
                let kept = self.prior_points.get_or_insert_with(*k, || {
                    match spare.iter().position(|s| s.len() == x.len()) {
                        Some(i) => {
                            let mut s = spare.swap_remove(i);
                            s.copy_from(x);
                            s
                        }
                        None => x.clone(),
                    }
                });
                debug_assert_eq!(kept, x, "a kept key keeps its point");
            }
            spare.truncate(SPARE_POINTS);
            self.gauge_free_prior = gauge_free;
        }
        self.observations.retain(|f| !touches(f));
        if self.gauge.as_ref().is_some_and(touches) {
            self.gauge = None;
        }
        self.states.poses.remove(&oldest);
        self.retired.push((oldest, oldest_pose));
        ids.clear();
        ids.reserve(anchored.len());
        for s in anchored.iter() {
            let position = self.states.landmarks.remove(s);
            // A state that leaves is never observed again (a landmark seen again gets a new
            // one), so its last sighting goes too and the list stays the window's size.
            self.last_seen.remove(s);
            if let Some(info) = self.info.remove(s) {
                self.depart(info.id, *s, position);
                ids.push(info.id);
            }
        }
        *self.shrink_lists.0.borrow_mut() = lists;
        if !prior {
            self.fixed.clear();
            if let Some(&first) = self.states.poses.keys().next() {
                self.fixed.insert(Key::Pose(first));
            }
        }
        Some(Removal {
            pose: oldest,
            landmarks: ids,
            prior_dim,
        })
    }

    /// The current problem for the kernel benchmarks: states, factors, fixed states,
    /// first-estimate points, and what a shrink of a window with a prior would remove (the
    /// oldest pose and the landmarks it anchors).
    pub fn kernels(&self) -> Option<Kernels> {
        let (&oldest, _) = self.states.poses.iter().next()?;
        let (latest, _) = self.latest()?;
        let mut remove: BTreeSet<Key> = self
            .info
            .iter()
            .filter(|(s, i)| i.anchor == oldest && self.states.landmarks.contains_key(s))
            .map(|(&s, _)| Key::Landmark(s))
            .collect();
        remove.insert(Key::Pose(oldest));
        Some(Kernels::new(
            self.states.clone(),
            self.factors().into_iter().cloned().collect(),
            self.fixed.clone(),
            self.fej_points().into_owned(),
            remove,
            Key::Pose(latest),
        ))
    }

    /// [`Self::shrink`] for a map-keeping window: the oldest pose is marginalised into the
    /// map prior with every factor touching it; its landmarks stay. Then, beyond
    /// `max_landmarks`, the landmarks unseen longest (and observed by no window pose) are
    /// marginalised too. The removal's list of landmark IDs is made in the storage of `ids`.
    fn shrink_keeping_the_map(
        &mut self,
        size: usize,
        fej: bool,
        max_landmarks: Option<usize>,
        mut ids: Vec<u32>,
    ) -> Option<Removal> {
        if self.states.poses.len() <= size {
            return None;
        }
        let (&oldest, &oldest_pose) = self.states.poses.iter().next()?;
        let key = Key::Pose(oldest);
        let mut touching: Vec<&Factor> = recycled(self.factor_list.0.take());
        touching.extend(
            self.observations
                .iter()
                .chain(self.gauge.iter())
                .filter(|f| f.touches(key)),
        );
        if self.settings.observability {
            // The same marginalisation without the gauge, in information form, at the
            // points the map prior linearises at.
            let mut free: Vec<&Factor> = touching
                .iter()
                .copied()
                .filter(|f| !matches!(f, Factor::PosePrior(_)))
                .collect();
            free.extend(self.gauge_free_prior.iter());
            let remove: BTreeSet<Key> = [key].into_iter().collect();
            self.gauge_free_prior =
                marginalize_fej(&self.states, &free, &remove, &self.fej_points())
                    .map(Factor::Linear);
        }
        self.map_prior.absorb(&self.states, &touching, key, fej);
        *self.factor_list.0.borrow_mut() = recycled(touching);
        self.observations.retain(|f| !f.touches(key));
        if self.gauge.as_ref().is_some_and(|g| g.touches(key)) {
            self.gauge = None;
        }
        self.states.poses.remove(&oldest);
        self.retired.push((oldest, oldest_pose));
        ids.clear();
        if let Some(max) = max_landmarks {
            let in_window: BTreeSet<usize> = self
                .observations
                .iter()
                .filter_map(|f| match f {
                    Factor::Observation(o) => Some(o.landmark),
                    _ => None,
                })
                .collect();
            let excess = self.states.landmarks.len().saturating_sub(max);
            let mut unseen: Vec<(usize, usize)> = self
                .states
                .landmarks
                .keys()
                .filter(|s| !in_window.contains(s))
                .map(|&s| (self.last_seen.get(&s).copied().unwrap_or(0), s))
                .collect();
            unseen.sort_unstable();
            let gone: Vec<usize> = unseen.into_iter().take(excess).map(|(_, s)| s).collect();
            let gone_keys: BTreeSet<Key> = gone.iter().map(|&s| Key::Landmark(s)).collect();
            if let Some(free) = self.gauge_free_prior.take() {
                let points = self.fej_points();
                self.gauge_free_prior =
                    marginalize_fej(&self.states, &[&free], &gone_keys, &points)
                        .map(Factor::Linear);
            }
            self.map_prior.remove(&gone_keys);
            for s in gone {
                let position = self.states.landmarks.remove(&s);
                self.last_seen.remove(&s);
                if let Some(info) = self.info.remove(&s) {
                    self.depart(info.id, s, position);
                    ids.push(info.id);
                }
            }
        }
        self.refresh_map_marginal();
        Some(Removal {
            pose: oldest,
            landmarks: ids,
            prior_dim: self.map_prior.dim(),
        })
    }

    /// Information of the window's linearised system along the unobservable rigid motions
    /// ([`super::observability`]): its factors without the gauge, the prior as made without
    /// the gauge, Jacobians where the solver takes them. `None` unless
    /// [`BackendSettings::observability`] is on and the window marginalises into a prior.
    pub fn observability(&self) -> Option<Observability> {
        let marginalising = matches!(
            self.settings.horizon,
            Horizon::Window { prior: true, .. } | Horizon::MapWindow { .. }
        );
        if !(self.settings.observability && marginalising) {
            return None;
        }
        let factors: Vec<&Factor> = self
            .observations
            .iter()
            .chain(self.gauge_free_prior.iter())
            .collect();
        observability(&self.states, &factors, &self.fej_points())
    }

    /// [`Self::covariances_into`] from the blocks the last solve left: those of the states
    /// `scope` names that are still in the window (`None` for a fixed one).
    fn solved_covariances_into(&self, scope: Scope, out: &mut Covariances) {
        let mut lists = self.covariance_lists.0.borrow_mut();
        let wanted = &mut lists.wanted;
        self.wanted_into(scope, wanted);
        out.poses.clear();
        out.landmarks.clear();
        let solved = &self.solved_covariances;
        for &k in wanted.iter() {
            match solved.keys.binary_search(&k) {
                Ok(i) => insert_block(out, k, &solved.blocks[i]),
                Err(_) => match k {
                    Key::Pose(p) => out.poses.insert(p, None),
                    Key::Landmark(l) => out.landmarks.insert(l, None),
                },
            }
        }
    }

    /// Marginal covariances from the information matrix of the current problem (prior
    /// included) at the current estimate, of the states `scope` names.
    #[cfg(test)]
    pub fn covariances(&self, scope: Scope) -> Covariances {
        let mut out = Covariances::default();
        self.covariances_into(scope, &mut out);
        out
    }

    /// Marginal covariances from the information matrix of the current problem (prior
    /// included) at the current estimate, of the states `scope` names, into `out` (refilled
    /// in its storage). With [`BackendSettings::covariance_from_solve`], those of the last
    /// solve's factorisation, when it left one for this scope.
    pub fn covariances_into(&self, scope: Scope, out: &mut Covariances) {
        if self.settings.covariance_from_solve
            && self.solved_covariances.valid
            && scope == self.covariance_scope
        {
            self.solved_covariances_into(scope, out);
            return;
        }
        let all = scope == Scope::All;
        let mut lists = self.covariance_lists.0.borrow_mut();
        let CovarianceLists {
            wanted,
            free,
            ranges,
            blocks,
            dims,
            p_known,
            map,
        } = &mut *lists;
        let factors = self.factors_in(self.factor_list.0.take());
        let ordering = Ordering::new_in(
            &factors,
            &self.fixed,
            self.covariance_compile.0.borrow_mut().ordering(),
        );
        self.wanted_into(scope, wanted);
        free.clear();
        free.extend(
            wanted
                .iter()
                .copied()
                .filter(|k| ordering.offsets.contains_key(k)),
        );
        ranges.clear();
        ranges.extend(free.iter().map(|k| (ordering.offsets[k], k.dim())));
        let ne = (!ranges.is_empty()).then(|| {
            normal_equations_fej_in(
                &self.states,
                &factors,
                &ordering,
                &self.fej_points(),
                &mut self.covariance_compile.0.borrow_mut(),
            )
        });
        // Every wanted state, `None` until its block is found.
        out.poses.clear();
        out.landmarks.clear();
        for &k in wanted.iter() {
            match k {
                Key::Pose(p) => {
                    out.poses.insert(p, None);
                }
                Key::Landmark(l) => {
                    out.landmarks.insert(l, None);
                }
            }
        }
        // The free states' blocks as computed (column by column, in a fixed array each),
        // kept only if every one is finite, and then symmetrised.
        blocks.clear();
        let mut ws = self.covariance_workspace.0.borrow_mut();
        // The solve's symbolic analysis, which the covariance of a problem the shrink left as
        // it was (the full batch's) reuses; another pattern replaces it, and the next solve's
        // problem has another pattern anyway.
        let mut solve_ws = self.solve_workspace.0.borrow_mut();
        solve_ws.move_cache_to(&mut ws);
        let solved = match &ne {
            None => true,
            Some(ne) => {
                ne.covariance_blocks_each_in(ranges, &mut ws, |_, b| blocks.push(flat_block(b)))
            }
        };
        // A map-keeping window's map outside the window: the prior's covariance given what
        // the window's solve knows about the states it shares with the prior, whose
        // covariance comes from the same factorisation.
        let map_prior_keys: &[Key] = match &self.prior {
            Some(Factor::Linear(p)) => &p.keys,
            _ => &[],
        };
        let map_known = all && matches!(self.settings.horizon, Horizon::MapWindow { .. }) && {
            dims.clear();
            dims.extend(map_prior_keys.iter().flat_map(|k| {
                let o = ordering.offsets.get(k).copied().unwrap_or(0);
                o..o + k.dim()
            }));
            match &ne {
                Some(ne) if !dims.is_empty() => {
                    ne.covariance_columns_of_factorization(dims, &mut ws, p_known)
                }
                _ => {
                    reshape(p_known, 0, 0);
                    true
                }
            }
        };
        ws.move_cache_to(&mut solve_ws);
        drop((ws, solve_ws));
        if solved && blocks.iter().all(|b| b.iter().all(|v| v.is_finite())) {
            for (&k, b) in free.iter().zip(blocks.iter()) {
                insert_block(out, k, b);
            }
        }
        if map_known {
            map.clear();
            map.extend(
                self.map_prior
                    .keys()
                    .iter()
                    .copied()
                    .filter(|k| matches!(k, Key::Landmark(_)) && !ordering.offsets.contains_key(k)),
            );
            self.map_prior
                .posterior_blocks_each(map_prior_keys, p_known, map, |k, b| {
                    // Only the wanted ones (all of them when the map's blocks are wanted).
                    if let Key::Landmark(l) = k {
                        if let Some(slot) = out.landmarks.get_mut(&l) {
                            *slot = Some(Matrix2::from_fn(|i, j| b[(i, j)]));
                        }
                    }
                });
        }
        let mut compile = self.covariance_compile.0.borrow_mut();
        ordering.recycle(compile.ordering());
        if let Some(ne) = ne {
            compile.keep_normal_equations(ne);
        }
        *self.factor_list.0.borrow_mut() = recycled(factors);
    }
}

/// A covariance block as computed, column-major in a fixed array.
fn flat_block(b: nalgebra::DMatrixView<'_, f64>) -> [f64; 9] {
    let mut flat = [0.0; 9];
    flat[..b.len()]
        .iter_mut()
        .zip(b.iter())
        .for_each(|(f, v)| *f = *v);
    flat
}

/// Sets `key`'s covariance in `out` to the block `b` ([`flat_block`]), symmetrised.
fn insert_block(out: &mut Covariances, key: Key, b: &[f64; 9]) {
    let n = key.dim();
    let at = |i: usize, j: usize| 0.5 * (b[i + n * j] + b[j + n * i]);
    match key {
        Key::Pose(p) => out.poses.insert(p, Some(Matrix3::from_fn(at))),
        Key::Landmark(l) => out.landmarks.insert(l, Some(Matrix2::from_fn(at))),
    }
}

/// The covariance blocks of `solved.keys` (those free in the solve; the rest are dropped
/// from the list) from the undamped factorisation of the solve's last linearisation: the
/// one its last iteration left if that was undamped, a new one otherwise; false if there is
/// none or a block is not finite.
fn covariances_of_last_solve(last: LastSolve<'_, '_>, solved: &mut SolvedCovariances) -> bool {
    let LastSolve {
        problem,
        ne,
        ws,
        factorized_at,
    } = last;
    let Some(mu) = factorized_at else {
        return false;
    };
    let SolvedCovariances {
        keys,
        ranges,
        blocks,
        ..
    } = solved;
    ranges.clear();
    keys.retain(|&k| match problem.offset(k) {
        Some(o) => {
            ranges.push((o, k.dim()));
            true
        }
        None => false,
    });
    blocks.clear();
    let push = |_: usize, b: nalgebra::DMatrixView<'_, f64>| blocks.push(flat_block(b));
    let ok = if mu == 0.0 {
        ne.covariance_blocks_of_factorization(ranges, ws, push)
    } else {
        ne.covariance_blocks_each_in(ranges, ws, push)
    };
    ok && solved
        .blocks
        .iter()
        .all(|b| b.iter().all(|v| v.is_finite()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::observe;
    use std::collections::BTreeMap;

    /// A window of `size` poses over noisy x/y observations of a small grid, with or
    /// without a prior, landmarks retired as `retire`.
    fn backend(size: usize, prior: bool, retire: Retire) -> Backend {
        Backend::new(BackendSettings {
            horizon: Horizon::Window {
                size,
                prior,
                retire,
                fej: true,
            },
            gauge_sigma: [1e-3; 3],
            sensor: SensorModel::Xy,
            observation_sqrt_info: Matrix2::identity() / 0.05,
            odometry_sigma: None,
            lm: LmConfig {
                relative_cost_tolerance: 1e-14,
                step_tolerance: 1e-14,
                ..LmConfig::default()
            },
            loop_gap: size,
            observability: false,
            covariance_from_solve: false,
        })
    }

    fn truth(k: usize) -> Pose2 {
        Pose2::new(0.5 * k as f64, 0.1 * k as f64, 0.05 * k as f64)
    }

    /// Landmark ID `i` at `(i mod 6, i div 6)`: a 6 × 3 grid.
    fn landmark(id: u32) -> Vector2<f64> {
        Vector2::new(f64::from(id % 6), f64::from(id / 6))
    }

    /// Observations from pose `k` of the landmarks within 2.5 m, with a deterministic
    /// perturbation so that solves move the estimates.
    fn observations(k: usize) -> Vec<Observation> {
        (0..18u32)
            .filter(|&id| (landmark(id) - truth(k).translation()).norm() < 2.5)
            .map(|id| {
                let wobble = 0.03 * ((k as f64) * 1.7 + f64::from(id) * 0.9).sin();
                Observation {
                    id,
                    z: observe(&truth(k), &landmark(id)) + Vector2::new(wobble, -wobble),
                }
            })
            .collect()
    }

    /// Adds pose `k` (initialised at a perturbed truth) and solves.
    fn step(b: &mut Backend, k: usize) -> SolveReport {
        let guess = truth(k).boxplus(&Vector3::new(0.05, -0.03, 0.02));
        b.add_pose(k, guess, &observations(k), None, &SortedMap::new());
        b.solve()
    }

    fn observed_poses(b: &Backend) -> BTreeSet<usize> {
        b.observations
            .iter()
            .filter_map(|f| match f {
                Factor::Observation(o) => Some(o.pose),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn results_do_not_depend_on_the_kept_solver_storage() {
        // A clone starts with empty storage; the original keeps what its earlier steps
        // filled (workspaces, compiled problems, normal equations, the replaced priors).
        // Both go on alike, bit for bit, through the window's shrinks, with first-estimate
        // Jacobians (the prior's points from the last prior) and without (from the states),
        // and without a prior, retiring landmarks no remaining pose observes.
        for (fej, prior, retire) in [
            (true, true, Retire::Anchored),
            (false, true, Retire::Anchored),
            (false, false, Retire::Unobserved),
        ] {
            let mut kept = backend(4, prior, retire);
            if let Horizon::Window { fej: f, .. } = &mut kept.settings.horizon {
                *f = fej;
            }
            for k in 0..6 {
                step(&mut kept, k);
                kept.shrink();
                kept.covariances(Scope::All);
            }
            let mut fresh = kept.clone();
            for k in 6..14 {
                let (a, b) = (step(&mut kept, k), step(&mut fresh, k));
                assert_eq!(a, b, "fej {fej}, step {k}");
                assert_eq!(kept.shrink(), fresh.shrink(), "fej {fej}, step {k}");
                assert_eq!(kept.states, fresh.states, "fej {fej}, step {k}");
                assert_eq!(kept.prior, fresh.prior, "fej {fej}, step {k}");
                for scope in [Scope::All, Scope::Latest] {
                    assert_eq!(
                        kept.covariances(scope),
                        fresh.covariances(scope),
                        "fej {fej}, step {k}"
                    );
                }
                fresh = fresh.clone();
            }
        }
    }

    /// The blocks of `b` and `c` agree to `tol` relative to the largest entry, for every state
    /// `b` has a covariance of (which `c` must have too); their number.
    fn assert_covariances_agree(b: &Covariances, c: &Covariances, tol: f64) -> usize {
        let mut n = 0;
        let mut check = |x: &[f64], y: &[f64]| {
            let scale = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (u, v) in x.iter().zip(y) {
                assert!((u - v).abs() <= tol * scale, "{x:?} against {y:?}");
            }
            n += 1;
        };
        for (id, block) in &b.poses.entries {
            if let Some(m) = block {
                check(m.as_slice(), c.poses[id].expect("a block").as_slice());
            }
        }
        for (id, block) in &b.landmarks.entries {
            if let Some(m) = block {
                check(m.as_slice(), c.landmarks[id].expect("a block").as_slice());
            }
        }
        n
    }

    #[test]
    fn covariances_from_the_solve_are_the_undamped_information_where_it_linearised() {
        // One LM iteration per step, undamped, its covariances from its solve. A twin that
        // relinearises (the default) but is asked before its solve, at the values the step
        // starts from and with the oldest pose still in, must find the same blocks: the
        // marginalisation leaves the other states' marginals as they are. A second twin
        // whose one iteration is damped moves elsewhere, yet its covariances are the same
        // (its system is factorised again undamped), where its damped factorisation's
        // would not be.
        let mut b = backend(5, true, Retire::Anchored);
        b.settings.covariance_from_solve = true;
        b.settings.lm.max_iterations = 1;
        b.settings.lm.initial_damping = 0.0;
        for k in 0..12 {
            b.set_covariance_scope(if k % 2 == 0 {
                Scope::All
            } else {
                Scope::Latest
            });
            step(&mut b, k);
            b.shrink();
        }
        for scope in [Scope::All, Scope::Latest] {
            let mut damped = b.clone();
            damped.settings.lm.initial_damping = 1e3;
            let mut relinearised = b.clone();
            relinearised.settings.covariance_from_solve = false;
            let k = 12;
            let guess = truth(k).boxplus(&Vector3::new(0.05, -0.03, 0.02));
            relinearised.add_pose(k, guess, &observations(k), None, &SortedMap::new());
            let before = relinearised.covariances(scope);
            for x in [&mut b, &mut damped] {
                x.set_covariance_scope(scope);
                step(x, k);
                x.shrink();
            }
            let (ours, theirs) = (b.covariances(scope), damped.covariances(scope));
            assert!(b.solved_covariances.valid && damped.solved_covariances.valid);
            assert_ne!(b.states, damped.states, "the damped step goes elsewhere");
            let n = assert_covariances_agree(&ours, &before, 1e-9);
            assert_eq!(assert_covariances_agree(&theirs, &before, 1e-9), n);
            let wanted = if scope == Scope::All {
                b.states.poses.len() + b.states.landmarks.len() - b.fixed.len()
            } else {
                1
            };
            assert_eq!(n, wanted, "every free state's block");
            // The fallback: asked for another scope than the solve computed, the back-end
            // relinearises.
            let other = if scope == Scope::All {
                Scope::Latest
            } else {
                Scope::All
            };
            let mut plain = b.clone();
            plain.settings.covariance_from_solve = false;
            assert_eq!(b.covariances(other), plain.covariances(other));
        }
    }

    #[test]
    fn a_window_that_fits_does_not_shrink() {
        let mut b = backend(3, true, Retire::Anchored);
        for k in 0..3 {
            step(&mut b, k);
            assert_eq!(b.shrink(), None);
        }
        assert_eq!(b.states.poses.len(), 3);
        assert!(b.prior.is_none());
    }

    #[test]
    fn marginalising_moves_the_oldest_pose_and_its_landmarks_into_the_prior() {
        let mut b = backend(3, true, Retire::Anchored);
        for k in 0..4 {
            step(&mut b, k);
        }
        let anchored: Vec<u32> = b
            .info
            .values()
            .filter(|i| i.anchor == 0)
            .map(|i| i.id)
            .collect();
        assert!(!anchored.is_empty());
        let removal = b.shrink().expect("four poses in a window of three");
        assert_eq!(removal.pose, 0);
        let mut ids = removal.landmarks.clone();
        ids.sort_unstable();
        assert_eq!(ids, anchored, "exactly the landmarks pose 0 anchored");
        // The states, the factors and the landmark bookkeeping agree.
        assert_eq!(
            b.states.poses.keys().copied().collect::<Vec<_>>(),
            [1, 2, 3]
        );
        assert!(!observed_poses(&b).contains(&0));
        for id in &anchored {
            assert!(!b.active.contains_key(id), "landmark {id} left the window");
        }
        assert!(b.info.keys().all(|s| b.states.landmarks.contains_key(s)));
        assert!(b.gauge.is_none(), "the gauge left with pose 0");
        assert_eq!(b.retired, vec![(0, b.trajectory()[0].1)]);
        // The prior spans what the removed factors connected to, and nothing removed.
        let Some(Factor::Linear(p)) = &b.prior else {
            panic!("a prior after marginalisation")
        };
        assert_eq!(removal.prior_dim, p.jacobian.nrows());
        assert!(p.keys.iter().all(|k| match k {
            Key::Pose(s) => b.states.poses.contains_key(s),
            Key::Landmark(s) => b.states.landmarks.contains_key(s),
        }));
        assert!(p.keys.contains(&Key::Pose(1)));
        assert!(b.fixed.is_empty(), "with a prior nothing is held fixed");
        // A landmark seen again after it left gets a new state.
        let before = b.next_landmark;
        let id = anchored[0];
        b.add_pose(
            4,
            truth(4),
            &[Observation {
                id,
                z: observe(&truth(4), &landmark(id)),
            }],
            None,
            &SortedMap::new(),
        );
        assert_eq!(b.active[&id], before);
    }

    #[test]
    fn the_prior_holds_the_solution_where_it_was_made() {
        // Marginalising at the optimum loses nothing to first order: solving the smaller
        // problem again leaves every remaining state where it was.
        let mut b = backend(3, true, Retire::Anchored);
        for k in 0..4 {
            step(&mut b, k);
        }
        let before = b.states.clone();
        b.shrink();
        let report = b.solve();
        assert!(!report.stop.is_failure(), "{report:?}");
        for (k, p) in &b.states.poses {
            let moved = p.boxminus(&before.poses[k]).amax();
            assert!(moved < 1e-7, "pose {k} moved {moved}");
        }
        for (s, l) in &b.states.landmarks {
            assert!(
                (l - before.landmarks[s]).amax() < 1e-7,
                "landmark state {s}"
            );
        }
    }

    #[test]
    fn without_a_prior_the_oldest_remaining_pose_holds_the_gauge() {
        let mut b = backend(3, false, Retire::Unobserved);
        for k in 0..4 {
            step(&mut b, k);
        }
        let removal = b.shrink().unwrap();
        assert_eq!(removal.prior_dim, 0);
        assert!(b.prior.is_none() && b.gauge.is_none());
        assert_eq!(b.fixed, [Key::Pose(1)].into_iter().collect());
        let held = b.states.pose(1);
        let report = step(&mut b, 4);
        assert!(!report.stop.is_failure(), "{report:?}");
        assert_eq!(b.states.pose(1), held, "the fixed pose does not move");
        // With the gauge held the information matrix is regular: every free state has a
        // covariance.
        let cov = b.covariances(Scope::All);
        assert_eq!(cov.poses[&1], None, "a fixed pose has no covariance");
        for k in 2..5 {
            let c = cov.poses[&k].expect("a free pose has a covariance");
            assert!(
                c.iter().all(|v| v.is_finite()) && c[(0, 0)] > 0.0,
                "{k}: {c}"
            );
        }
        // The next shrink moves the gauge to the next oldest pose.
        b.shrink();
        assert_eq!(b.fixed, [Key::Pose(2)].into_iter().collect());
    }

    #[test]
    fn unobserved_retirement_re_anchors_landmarks_later_poses_still_see() {
        let mut b = backend(3, false, Retire::Unobserved);
        for k in 0..4 {
            step(&mut b, k);
        }
        let seen_later: BTreeSet<u32> = (1..4)
            .flat_map(|k| observations(k).into_iter().map(|o| o.id))
            .collect();
        let anchored: Vec<(usize, u32)> = b
            .info
            .iter()
            .filter(|(_, i)| i.anchor == 0)
            .map(|(&s, i)| (s, i.id))
            .collect();
        assert!(anchored.iter().any(|(_, id)| seen_later.contains(id)));
        let removal = b.shrink().unwrap();
        for (s, id) in anchored {
            if seen_later.contains(&id) {
                // Kept, re-anchored to its oldest remaining observer, its observations too.
                let first = (1..4).find(|&k| observations(k).iter().any(|o| o.id == id));
                assert_eq!(b.info[&s].anchor, first.unwrap(), "landmark {id}");
                assert!(b.states.landmarks.contains_key(&s));
                assert!(!removal.landmarks.contains(&id));
            } else {
                assert!(removal.landmarks.contains(&id), "landmark {id} retired");
                assert!(!b.states.landmarks.contains_key(&s));
            }
        }
    }

    #[test]
    fn pose_groups_hold_the_factors_as_one_list_would() {
        // Groups of every size (none too), the oldest pose leaving with a landmark's factors
        // in later groups, as a retirement takes them: the same factors in the same order as
        // one list, in a bounded number of groups once the window is full.
        let observation = |pose, landmark| {
            Factor::Observation(ObservationFactor {
                pose,
                landmark,
                z: Vector2::new(pose as f64, landmark as f64),
                sqrt_info: Matrix2::identity(),
                model: SensorModel::Xy,
            })
        };
        let (mut groups, mut list) = (PoseGroups::default(), Vec::new());
        let (mut most, mut removed) = (0, 0);
        for pose in 0..60usize {
            groups.start_group();
            for j in 0..pose * 7 % 5 {
                let f = observation(pose, (pose * 3 + j) % 11);
                groups.push(f.clone());
                list.push(f);
            }
            if pose >= 8 {
                let (oldest, gone) = (Key::Pose(pose - 8), Key::Landmark(pose % 11));
                let leaves = |f: &Factor| f.touches(oldest) || f.touches(gone);
                let before = list.len();
                groups.retain(|f| !leaves(f));
                list.retain(|f| !leaves(f));
                removed += before - list.len();
            }
            assert_eq!(groups.len(), list.len(), "pose {pose}");
            assert!(groups.iter().eq(list.iter()), "pose {pose}");
            let mut refs = Vec::new();
            groups.extend_refs(&mut refs);
            assert!(refs.into_iter().eq(list.iter()), "pose {pose}");
            let odd = |f: &Factor| matches!(f, Factor::Observation(o) if o.landmark % 2 == 1);
            let mut refs = Vec::new();
            groups.extend_refs_where(&mut refs, odd);
            assert!(
                refs.into_iter().eq(list.iter().filter(|f| odd(f))),
                "pose {pose}"
            );
            most = most.max(groups.groups.len() + groups.spare.len());
        }
        assert!(removed > 60, "{removed} factors removed");
        assert!(most <= 12, "{most} groups kept");
    }

    #[test]
    fn the_departed_landmarks_and_the_window_hold_every_landmarks_last_estimate() {
        // Against every step's map of the window's landmarks kept by ID before its shrink:
        // the departed ones' estimates as they left, with the window's own, are the same
        // map, for landmarks retired with their anchor, with their last observer, and
        // marginalised beyond a map-keeping window's landmark budget.
        let mut budgeted = keeping_the_map(3);
        if let Horizon::MapWindow { max_landmarks, .. } = &mut budgeted.settings.horizon {
            *max_landmarks = Some(4);
        }
        for mut b in [
            backend(3, true, Retire::Anchored),
            backend(3, false, Retire::Unobserved),
            budgeted,
        ] {
            let (mut every_step, mut departed) = (BTreeMap::new(), BTreeMap::new());
            let mut left = 0;
            for k in 0..14 {
                step(&mut b, k);
                every_step.extend(b.landmark_map());
                b.shrink();
                left += b.departed().len();
                departed.extend(b.departed().iter().copied());
                let mut map = departed.clone();
                map.extend(b.landmark_map());
                assert_eq!(map, every_step, "step {k}");
                // The map by state holds what the map by ID holds.
                let by_state: BTreeMap<u32, Vector2<f64>> = b
                    .landmark_map_by_state()
                    .expect("the states beside their bookkeeping")
                    .collect();
                assert_eq!(by_state, b.landmark_map().collect(), "step {k}");
                // The last sightings are kept for the states there are, no more.
                assert!(
                    b.last_seen
                        .keys()
                        .all(|s| b.states.landmarks.contains_key(s)),
                    "step {k}"
                );
            }
            assert!(left >= 4, "{left} landmarks left");
        }
    }

    fn keeping_the_map(size: usize) -> Backend {
        let mut b = backend(size, true, Retire::Anchored);
        b.settings.horizon = Horizon::MapWindow {
            size,
            fej: true,
            max_landmarks: None,
        };
        b
    }

    #[test]
    fn a_landmark_seen_again_keeps_its_state_only_in_the_map_keeping_window() {
        for keeps in [true, false] {
            let mut b = if keeps {
                keeping_the_map(3)
            } else {
                backend(3, true, Retire::Anchored)
            };
            for k in 0..9 {
                step(&mut b, k);
                b.shrink();
            }
            // Landmark 0 was last seen from pose 4 and left window_prior's window with pose
            // 0, its anchor; it is observed again at step 9.
            let id = 0u32;
            assert!((5..9).all(|k| !observations(k).iter().any(|o| o.id == id)));
            let before = b.active.get(&id).copied();
            let closures = b.add_pose(
                9,
                truth(9),
                &[Observation {
                    id,
                    z: observe(&truth(9), &landmark(id)),
                }],
                None,
                &SortedMap::new(),
            );
            let after = b.active[&id];
            if keeps {
                assert_eq!(before, Some(after), "the map keeps landmark 0's state");
                assert!(b.map_prior.contains(Key::Landmark(after)));
                assert_eq!(
                    closures,
                    [LoopClosure {
                        landmark: id,
                        unseen_steps: 5
                    }]
                );
            } else {
                assert_eq!(before, None, "window_prior marginalised it with pose 0");
                assert!(!b.map_prior.contains(Key::Landmark(after)));
                assert!(closures.is_empty(), "a new state closes no loop");
            }
        }
    }

    #[test]
    fn the_map_keeping_window_marginalises_only_poses() {
        let mut b = keeping_the_map(3);
        let mut landmarks = BTreeSet::new();
        for k in 0..6 {
            step(&mut b, k);
            landmarks.extend(observations(k).iter().map(|o| o.id));
            let removal = b.shrink();
            if k >= 3 {
                let r = removal.expect("one pose leaves per step");
                assert_eq!(r.pose, k - 3);
                assert!(r.landmarks.is_empty(), "no budget: no landmark leaves");
            }
        }
        let kept: BTreeSet<u32> = b.active.keys().copied().collect();
        assert_eq!(kept, landmarks, "every landmark ever seen is a state");
        assert_eq!(b.states.poses.len(), 3);
        // Without odometry no marginalised factor reaches a window pose: the prior holds the
        // map only.
        assert!(b
            .map_prior
            .keys()
            .iter()
            .all(|k| matches!(k, Key::Landmark(_))));
        // Landmarks no window pose observes are in the prior and follow the solve.
        let report = step(&mut b, 6);
        assert!(!report.stop.is_failure(), "{report:?}");
        let cov = b.covariances(Scope::All);
        for s in b.states.landmarks.keys() {
            let c = cov.landmarks[s].expect("every map landmark has a covariance");
            assert!(
                c[(0, 0)] > 0.0 && c[(1, 1)] > 0.0,
                "landmark state {s}: {c}"
            );
        }
    }
}
