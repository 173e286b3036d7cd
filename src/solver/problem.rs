//! A factor list compiled for the solver's inner loops.
//!
//! [`States`] keeps values by key in ordered maps, which is what the back-ends need to add
//! and remove states. An LM iteration instead touches every factor several times (its
//! residual, its Jacobians, the χ² of a candidate step): there each map lookup costs more
//! than the arithmetic. A [`Problem`] resolves every factor's states to slots in contiguous
//! arrays and to offsets in the normal equations once per solve; the iterations then run
//! over plain arrays, and a candidate step is a copy of two vectors rather than of two maps.
//!
//! The factors are kept in the order given and evaluated with the same formulas as
//! [`Factor::chi2`] and [`Factor::linearize_at`], so a compiled solve makes the same
//! decisions as one on the maps.

use super::factors::{
    Chi2ByKind, Factor, FactorKind, Key, LinearPrior, LinearizationPoints, ObservationFactor,
    OdometryFactor, PosePriorFactor, States,
};
use super::linearize::{touched_ids_into, Ordering, OrderingStorage};
use super::lm::LmScratch;
use super::marginalize::MarginalScratch;
use super::normal_equations::{reshape_vector, NormalEquations, PoseRun};
use crate::geometry::{Heading, Pose2};
use crate::sorted_map::{AscendingLookup, SortedMap};
use nalgebra::{DMatrix, DVector, Vector2, Vector3};
use std::cell::RefCell;
use std::collections::BTreeSet;

/// The most entries the observer lists take when each landmark's segment is as long as
/// there are poses ([`Problem::compile_in`]).
const SEGMENTS_BY_POSES: usize = 1 << 14;

/// A state's place in the arrays.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    Pose(usize),
    Landmark(usize),
}

/// One factor, its states resolved to slots.
enum Compiled<'a> {
    Observation {
        f: &'a ObservationFactor,
        pose: usize,
        landmark: usize,
        /// `Some(s)` when the whitening is `s I`.
        iso: Option<f64>,
        /// Index of the pose in the landmark's cross blocks of the normal equations.
        cross: Option<usize>,
    },
    Odometry {
        f: &'a OdometryFactor,
        from: usize,
        to: usize,
    },
    PosePrior {
        f: &'a PosePriorFactor,
        pose: usize,
    },
    Linear {
        f: &'a LinearPrior,
        /// Its keys' slots, in [`Tables::linear_slots`].
        slots: std::ops::Range<usize>,
    },
}

impl Compiled<'_> {
    /// The kind its χ² is counted under.
    fn kind(&self) -> FactorKind {
        match self {
            Compiled::Observation { .. } => FactorKind::Observation,
            Compiled::Odometry { .. } => FactorKind::Odometry,
            Compiled::PosePrior { .. } => FactorKind::Gauge,
            Compiled::Linear { .. } => FactorKind::Prior,
        }
    }
}

/// Adds one factor's `‖r‖²` to a running total and to its kind's: the one sum of both χ²
/// passes ([`Problem::chi2_with_kinds`], [`Problem::normal_equations_and_chi2`]), so that
/// they agree to the last bit.
fn add_chi2(sum: &mut (f64, Chi2ByKind), kind: FactorKind, x: f64) {
    sum.0 += x;
    sum.1.add(kind, x);
}

/// The values a solve works on: poses and landmarks by slot, with the sine and cosine of
/// every pose's heading.
#[derive(Debug, PartialEq)]
pub struct Values {
    pub poses: Vec<Pose2>,
    pub landmarks: Vec<Vector2<f64>>,
    pub headings: Vec<Heading>,
}

/// By hand for `clone_from`, which copies into the vectors' storage (the LM's candidate is
/// refilled so on every iteration).
impl Clone for Values {
    fn clone(&self) -> Self {
        Self {
            poses: self.poses.clone(),
            landmarks: self.landmarks.clone(),
            headings: self.headings.clone(),
        }
    }

    fn clone_from(&mut self, source: &Self) {
        self.poses.clone_from(&source.poses);
        self.landmarks.clone_from(&source.landmarks);
        self.headings.clone_from(&source.headings);
    }
}

/// The headings of the poses a compile or a solve last had, each with its pose's id and
/// the angle it is of, in id order: a pose whose angle has not changed since (a window's,
/// from one step to the next) takes its heading from here instead of a sine and cosine.
#[derive(Default)]
struct HeadingCache {
    /// Each pose id with the angle and its heading, by id.
    entries: Vec<(usize, (f64, Heading))>,
}

impl HeadingCache {
    /// The heading of `theta` for pose `id`, the ids asked for in ascending order.
    fn lookup(&self) -> impl FnMut(usize, f64) -> Heading + '_ {
        let mut at = AscendingLookup::new(self.entries.iter().map(|(k, v)| (k, v)));
        move |id, theta| match at.get(&id) {
            Some(&(t, h)) if t.to_bits() == theta.to_bits() => h,
            _ => Heading::of(theta),
        }
    }

    /// Holds `entries` (in id order) instead.
    fn refill(&mut self, entries: impl Iterator<Item = (usize, (f64, Heading))>) {
        self.entries.clear();
        self.entries.extend(entries);
        debug_assert!(self.entries.windows(2).all(|w| w[0].0 < w[1].0));
    }
}

/// Slots of sorted, distinct ids: a table over their range when it is narrow (a window's
/// ids are), a binary search otherwise.
struct SlotIndex {
    first: usize,
    table: Vec<usize>,
}

impl SlotIndex {
    /// The index of `ids`, its table (if any) in `table`'s storage.
    fn new_in(ids: &[usize], mut table: Vec<usize>) -> Self {
        table.clear();
        let (Some(&first), Some(&last)) = (ids.first(), ids.last()) else {
            return Self { first: 0, table };
        };
        let span = last - first + 1;
        if span > 4 * ids.len() + 64 {
            return Self { first, table };
        }
        table.resize(span, usize::MAX);
        for (slot, &id) in ids.iter().enumerate() {
            table[id - first] = slot;
        }
        Self { first, table }
    }

    /// The slot of `id`, which must be one of `ids` (the ids this index was built from).
    fn slot(&self, ids: &[usize], id: usize) -> usize {
        match self.table.get(id.wrapping_sub(self.first)) {
            Some(&slot) if slot != usize::MAX => slot,
            _ => {
                // Checked in every build: a compile from the states' keys would otherwise
                // give a factor touching a missing state its neighbour's slot.
                let slot = ids.partition_point(|&k| k < id);
                assert_eq!(
                    ids.get(slot),
                    Some(&id),
                    "a state for every id a factor touches"
                );
                slot
            }
        }
    }
}

/// An empty vector in the storage of `v`, whose elements are dropped, for elements of
/// another type of the same size and alignment (in practice: the same type borrowing for
/// another lifetime). The collect runs in place, so a list that borrows what one step
/// holds is refilled in the storage of the last step's without allocating.
pub fn recycled<T, U>(v: Vec<T>) -> Vec<U> {
    v.into_iter().filter_map(|_| None).collect()
}

/// A factor list over contiguous states, with the normal equations' layout.
pub struct Problem<'a> {
    /// The normal equations' layout: dimension, reduced dimension, and whether the landmarks
    /// after the reduced part are eliminated (of the [`Ordering`] it was compiled with).
    dim: usize,
    pose_dim: usize,
    structured: bool,
    factors: Vec<Compiled<'a>>,
    t: Tables,
    /// The vectors a linear prior's evaluation fills, kept across LM iterations.
    scratch: RefCell<LinearScratch>,
}

/// A compiled problem's slots, offsets and cross lists (what [`CompileStorage`] keeps for
/// the next compile).
#[derive(Default)]
struct Tables {
    pose_keys: Vec<usize>,
    landmark_keys: Vec<usize>,
    /// Offset of each slot in the normal equations (`None`: fixed).
    pose_offsets: Vec<Option<usize>>,
    landmark_offsets: Vec<Option<usize>>,
    /// Where each slot's Jacobians are evaluated when it has a first-estimate point.
    pose_points: Vec<Option<(Pose2, Heading)>>,
    landmark_points: Vec<Option<Vector2<f64>>>,
    /// Slots of the free states in key order (poses, then landmarks).
    free: Vec<Slot>,
    /// Observer pose offsets of the eliminated landmarks, each landmark's in cross-block
    /// order in a segment of its own (see `cross_lists`).
    observers: Vec<usize>,
    /// Each eliminated landmark's offset and the range of its observers in `observers`.
    cross_lists: Vec<(usize, std::ops::Range<usize>)>,
    /// The slots of the linear priors' keys, one prior after another.
    linear_slots: Vec<Slot>,
}

/// What evaluating a linear prior fills: `x ⊟ x_lin`, its residual `r₀ + J δ` (as long as
/// the prior's rows), its gradient `H δ + Jᵀr₀` (as long as its states), and the offsets of
/// its free blocks. Kept in the problem so that neither an iteration's linearisation nor its
/// χ² allocates.
#[derive(Default)]
struct LinearScratch {
    delta: DVector<f64>,
    residual: DVector<f64>,
    gradient: DVector<f64>,
    at: Vec<(usize, usize, usize)>,
}

/// The storage of a compiled problem and of its values, kept by a caller from one compile
/// to the next (a window's from step to step; [`Problem::recycle`] hands it back), so that
/// compiling a problem like the last one refills its slot tables, offsets, first-estimate
/// points, cross lists, values and the linear prior's vectors in place. Only the factor
/// list, which borrows the factors, is made anew. Nothing a compile computes depends on
/// what the storage held.
#[derive(Default)]
pub struct CompileStorage {
    tables: Tables,
    scratch: LinearScratch,
    values: Option<Values>,
    /// The LM's trial values and step, for the solve of the compiled problem.
    lm: LmScratch<Values>,
    /// The ordering's, for the orderings made with this storage.
    ordering: OrderingStorage,
    /// A marginalisation's dense algebra, for the marginalisations compiled here.
    marginal: MarginalScratch,
    /// The last normal equations of a problem compiled here, once their user is done.
    normal_equations: Option<NormalEquations>,
    /// The storage of the last compiled factor list (empty: its factors are gone).
    compiled: Vec<Compiled<'static>>,
    /// The compile's own: the sort's and the slot indices' tables, the cross lists' starts,
    /// and their lengths with their largest offsets.
    seen: Vec<bool>,
    pose_table: Vec<usize>,
    landmark_table: Vec<usize>,
    start: Vec<usize>,
    count: Vec<(usize, usize)>,
    /// The slots a checked compile found touched.
    hit: Vec<bool>,
    /// The headings of the last values handed back, and of the last first-estimate points.
    headings: HeadingCache,
    point_headings: HeadingCache,
    /// Whether the next [`Problem::new_in`] first tries the states' keys as the ids its
    /// factors touch ([`Self::expect_every_state_touched`]).
    every_state_touched: bool,
}

impl CompileStorage {
    /// The normal equations last handed back ([`Self::keep_normal_equations`]), for the next
    /// ones to be made in their storage.
    pub(crate) fn take_normal_equations(&mut self) -> Option<NormalEquations> {
        self.normal_equations.take()
    }

    /// Keeps `ne`, which its user no longer needs, for the next normal equations made here.
    pub fn keep_normal_equations(&mut self, ne: NormalEquations) {
        self.normal_equations = Some(ne);
    }

    /// Whether the problems [`Problem::new_in`] makes here are expected to touch every state
    /// they are given (a window's are). If so, the states' keys are their slots' keys and
    /// no pass over the factors collects the ids they touch; a compile that finds a state
    /// untouched is made again from the touched ids, so the problem is the same either way.
    pub fn expect_every_state_touched(&mut self, expect: bool) {
        self.every_state_touched = expect;
    }

    /// The LM's storage for a solve of the problem compiled here.
    pub(crate) fn lm_scratch(&mut self) -> &mut LmScratch<Values> {
        &mut self.lm
    }

    /// The dense storage of the marginalisations compiled here.
    pub(crate) fn marginal(&mut self) -> &mut MarginalScratch {
        &mut self.marginal
    }

    /// The storage of the orderings made for the problems compiled here.
    pub(crate) fn ordering(&mut self) -> &mut OrderingStorage {
        &mut self.ordering
    }
}

impl<'a> Problem<'a> {
    /// Compiles `factors` at `states`, holding `fixed`, with first-estimate Jacobians at
    /// `points`; returns the problem and the states' values in its slots.
    pub fn new(
        states: &States,
        factors: &[&'a Factor],
        fixed: &BTreeSet<Key>,
        points: &LinearizationPoints,
    ) -> (Self, Values) {
        Self::new_in(
            states,
            factors,
            fixed,
            points,
            &mut CompileStorage::default(),
        )
    }

    /// [`Problem::new`] in `storage` (see [`CompileStorage`]).
    pub fn new_in(
        states: &States,
        factors: &[&'a Factor],
        fixed: &BTreeSet<Key>,
        points: &LinearizationPoints,
        storage: &mut CompileStorage,
    ) -> (Self, Values) {
        if storage.every_state_touched {
            // The states' keys, if the factors touch every state, are the ids they touch;
            // the compile checks that they do, and if not, the problem is made as below.
            let o = &mut storage.ordering;
            o.poses.clear();
            o.poses.extend(states.poses.keys().copied());
            o.landmarks.clear();
            o.landmarks.extend(states.landmarks.keys().copied());
            let ordering = Ordering::of_touched_in(factors, fixed, o);
            let (problem, values, every) =
                Self::compile_touched_in(states, factors, ordering, points, storage, true);
            if every {
                return (problem, values);
            }
            problem.recycle(values, storage);
        }
        let ordering = Ordering::new_in(factors, fixed, &mut storage.ordering);
        let (problem, values, _) =
            Self::compile_touched_in(states, factors, ordering, points, storage, false);
        (problem, values)
    }

    /// Compiles `factors` with `ordering`, whose storage's ids are those they touch (see
    /// [`Problem::new_in`]), and recycles the ordering into the storage; with `check`, also
    /// tells whether they touch every one of those ids (without it: true).
    fn compile_touched_in(
        states: &States,
        factors: &[&'a Factor],
        ordering: Ordering,
        points: &LinearizationPoints,
        storage: &mut CompileStorage,
        check: bool,
    ) -> (Self, Values, bool) {
        // The ordering holds the sorted ids these factors touch: they are the slots' keys.
        std::mem::swap(&mut storage.tables.pose_keys, &mut storage.ordering.poses);
        std::mem::swap(
            &mut storage.tables.landmark_keys,
            &mut storage.ordering.landmarks,
        );
        let compiled = Self::compile_in(states, factors, &ordering, points, storage, true, check);
        ordering.recycle(&mut storage.ordering);
        compiled
    }

    /// As [`Problem::new_in`] with a given ordering (its keys are the free states).
    pub fn with_ordering_in(
        states: &States,
        factors: &[&'a Factor],
        ordering: &Ordering,
        points: &LinearizationPoints,
        storage: &mut CompileStorage,
    ) -> (Self, Values) {
        let (problem, values, _) =
            Self::compile_in(states, factors, ordering, points, storage, false, false);
        (problem, values)
    }

    /// [`Problem::with_ordering_in`]; with `touched`, the storage's slot keys already hold
    /// the ids `factors` touch ([`touched_ids_into`]'s), or with `check` ids among which
    /// those are: the third value then tells whether the factors touch every one.
    fn compile_in(
        states: &States,
        factors: &[&'a Factor],
        ordering: &Ordering,
        points: &LinearizationPoints,
        storage: &mut CompileStorage,
        touched: bool,
        check: bool,
    ) -> (Self, Values, bool) {
        // Every table is refilled (cleared first) in the storage of the last compile's.
        let Tables {
            mut pose_keys,
            mut landmark_keys,
            mut pose_offsets,
            mut landmark_offsets,
            mut pose_points,
            mut landmark_points,
            mut free,
            mut observers,
            mut cross_lists,
            mut linear_slots,
        } = std::mem::take(&mut storage.tables);
        linear_slots.clear();
        // Slots: the keys the factors touch, sorted; found through [`SlotIndex`].
        if !touched {
            touched_ids_into(
                factors,
                &mut pose_keys,
                &mut landmark_keys,
                &mut storage.seen,
            );
        }
        let pose_index = SlotIndex::new_in(&pose_keys, std::mem::take(&mut storage.pose_table));
        let landmark_index =
            SlotIndex::new_in(&landmark_keys, std::mem::take(&mut storage.landmark_table));
        let pose_slot = |id: usize| pose_index.slot(&pose_keys, id);
        let landmark_slot = |id: usize| landmark_index.slot(&landmark_keys, id);
        let values = {
            let (mut poses, mut landmarks, headings) = match storage.values.take() {
                Some(v) => (v.poses, v.landmarks, v.headings),
                None => Default::default(),
            };
            poses.clear();
            let mut at = AscendingLookup::new(states.poses.iter());
            poses.extend(
                pose_keys
                    .iter()
                    .map(|k| *at.get(k).expect("a pose state for every pose key")),
            );
            landmarks.clear();
            let mut at = AscendingLookup::new(states.landmarks.iter());
            landmarks.extend(
                landmark_keys
                    .iter()
                    .map(|k| *at.get(k).expect("a landmark state for every landmark key")),
            );
            let mut headings = headings;
            headings.clear();
            let mut heading = storage.headings.lookup();
            headings.extend(
                pose_keys
                    .iter()
                    .zip(&poses)
                    .map(|(&k, p)| heading(k, p.theta)),
            );
            Values {
                poses,
                landmarks,
                headings,
            }
        };
        // The offsets and the points by walking their lists (in key order) beside the keys.
        let (mut offsets, mut at) = (
            AscendingLookup::new(ordering.offsets.iter()),
            AscendingLookup::new(points.iter()),
        );
        pose_offsets.clear();
        pose_points.clear();
        {
            let mut heading = storage.point_headings.lookup();
            for &k in &pose_keys {
                pose_offsets.push(offsets.get(&Key::Pose(k)).copied());
                pose_points.push(at.get(&Key::Pose(k)).map(|v| {
                    let p = Pose2::new(v[0], v[1], v[2]);
                    (p, heading(k, p.theta))
                }));
            }
        }
        storage.point_headings.refill(
            pose_keys
                .iter()
                .zip(&pose_points)
                .filter_map(|(&k, point)| point.map(|(p, h)| (k, (p.theta, h)))),
        );
        landmark_offsets.clear();
        landmark_points.clear();
        for &k in &landmark_keys {
            landmark_offsets.push(offsets.get(&Key::Landmark(k)).copied());
            landmark_points.push(at.get(&Key::Landmark(k)).map(|v| Vector2::new(v[0], v[1])));
        }
        let slot = |k: &Key| match *k {
            Key::Pose(p) => Slot::Pose(pose_slot(p)),
            Key::Landmark(l) => Slot::Landmark(landmark_slot(l)),
        };
        // The cross blocks of each eliminated landmark, in the order the observations add
        // them: each observation's index among them is fixed for the whole solve. Every
        // landmark's list lives in one array, in a segment as long as the most observers it
        // can have: as many as there are poses where that holds every landmark in a small
        // array (a window's do), else its observations, counted first. Only the first
        // `count` entries of a segment are ever read.
        let eliminates = |lo: usize| ordering.structured && lo >= ordering.pose_dim;
        let (nl, np) = (landmark_keys.len(), pose_keys.len());
        let mut start = std::mem::take(&mut storage.start);
        start.clear();
        if nl * np <= SEGMENTS_BY_POSES {
            start.extend((0..=nl).map(|i| i * np));
        } else {
            start.resize(nl + 1, 0);
            for f in factors {
                if let Factor::Observation(o) = f {
                    start[landmark_slot(o.landmark) + 1] += 1;
                }
            }
            for i in 0..nl {
                start[i + 1] += start[i];
            }
        }
        observers.resize(start[nl], 0);
        let mut count = std::mem::take(&mut storage.count);
        count.clear();
        count.resize(landmark_keys.len(), (0, 0));
        let mut compiled: Vec<Compiled<'a>> = recycled(std::mem::take(&mut storage.compiled));
        compiled.reserve(factors.len());
        // With `check`, which slots a factor touches: the poses', then the landmarks'.
        let mut hit = std::mem::take(&mut storage.hit);
        hit.clear();
        if check {
            hit.resize(np + landmark_keys.len(), false);
        }
        for f in factors {
            compiled.push(match f {
                Factor::Observation(o) => {
                    let (ps, ls) = (pose_slot(o.pose), landmark_slot(o.landmark));
                    if check {
                        hit[ps] = true;
                        hit[np + ls] = true;
                    }
                    let index = match (pose_offsets[ps], landmark_offsets[ls]) {
                        (Some(po), Some(lo)) if eliminates(lo) => {
                            let list = &mut observers[start[ls]..start[ls + 1]];
                            let (n, largest) = &mut count[ls];
                            // Poses observe in order: a pose after every listed one is new
                            // without a search.
                            let found = if po <= *largest {
                                list[..*n].iter().position(|&a| a == po)
                            } else {
                                None
                            };
                            Some(found.unwrap_or_else(|| {
                                list[*n] = po;
                                *n += 1;
                                *largest = (*largest).max(po);
                                *n - 1
                            }))
                        }
                        _ => None,
                    };
                    Compiled::Observation {
                        f: o,
                        pose: ps,
                        landmark: ls,
                        iso: o.isotropic(),
                        cross: index,
                    }
                }
                Factor::Odometry(o) => {
                    let (from, to) = (pose_slot(o.from), pose_slot(o.to));
                    if check {
                        hit[from] = true;
                        hit[to] = true;
                    }
                    Compiled::Odometry { f: o, from, to }
                }
                Factor::PosePrior(p) => {
                    let pose = pose_slot(p.pose);
                    if check {
                        hit[pose] = true;
                    }
                    Compiled::PosePrior { f: p, pose }
                }
                Factor::Linear(p) => {
                    let first = linear_slots.len();
                    linear_slots.extend(p.keys.iter().map(slot));
                    if check {
                        for s in &linear_slots[first..] {
                            match *s {
                                Slot::Pose(ps) => hit[ps] = true,
                                Slot::Landmark(ls) => hit[np + ls] = true,
                            }
                        }
                    }
                    Compiled::Linear {
                        f: p,
                        slots: first..linear_slots.len(),
                    }
                }
            });
        }
        free.clear();
        free.extend(ordering.offsets.keys().map(slot));
        cross_lists.clear();
        cross_lists.reserve(landmark_offsets.len());
        cross_lists.extend(landmark_offsets.iter().enumerate().filter_map(|(ls, lo)| {
            let lo = lo.filter(|&lo| eliminates(lo))?;
            Some((lo, start[ls]..start[ls] + count[ls].0))
        }));
        let every = hit.iter().all(|&h| h);
        // The compile's own tables go back for the next one.
        storage.hit = hit;
        storage.start = start;
        storage.count = count;
        storage.pose_table = pose_index.table;
        storage.landmark_table = landmark_index.table;
        (
            Self {
                dim: ordering.dim,
                pose_dim: ordering.pose_dim,
                structured: ordering.structured,
                factors: compiled,
                t: Tables {
                    pose_keys,
                    landmark_keys,
                    pose_offsets,
                    landmark_offsets,
                    pose_points,
                    landmark_points,
                    free,
                    observers,
                    cross_lists,
                    linear_slots,
                },
                scratch: RefCell::new(std::mem::take(&mut storage.scratch)),
            },
            values,
            every,
        )
    }

    /// Hands this problem's storage and the `values` it handed out back to `storage`, for
    /// the next compile to refill.
    pub fn recycle(self, values: Values, storage: &mut CompileStorage) {
        storage.headings.refill(
            self.t
                .pose_keys
                .iter()
                .zip(&values.poses)
                .zip(&values.headings)
                .map(|((&k, p), &h)| (k, (p.theta, h))),
        );
        storage.tables = self.t;
        storage.scratch = self.scratch.into_inner();
        storage.compiled = recycled(self.factors);
        storage.values = Some(values);
    }

    /// `x ⊟ x_lin` of a linear prior at `v`, into `d`.
    fn linear_delta(f: &LinearPrior, slots: &[Slot], v: &Values, d: &mut DVector<f64>) {
        reshape_vector(d, f.dim());
        let mut o = 0;
        for (slot, x0) in slots.iter().zip(&f.x_lin) {
            match *slot {
                Slot::Pose(p) => {
                    let e = v.poses[p].boxminus(&Pose2::new(x0[0], x0[1], x0[2]));
                    d.rows_mut(o, 3).copy_from(&e);
                    o += 3;
                }
                Slot::Landmark(l) => {
                    let e = v.landmarks[l] - Vector2::new(x0[0], x0[1]);
                    d.rows_mut(o, 2).copy_from(&e);
                    o += 2;
                }
            }
        }
        debug_assert_eq!(o, f.dim());
    }

    /// χ² of an observation at `v` (inlined where the χ² pass walks the factors).
    #[inline(always)]
    fn observation_chi2(
        f: &ObservationFactor,
        (pose, landmark): (usize, usize),
        iso: Option<f64>,
        v: &Values,
    ) -> f64 {
        f.residual_with(
            &v.poses[pose],
            v.headings[pose],
            &v.landmarks[landmark],
            iso,
        )
        .norm_squared()
    }

    /// χ² of one factor at `v`.
    fn factor_chi2(&self, c: &Compiled<'_>, v: &Values) -> f64 {
        match c {
            Compiled::Observation {
                f,
                pose,
                landmark,
                iso,
                ..
            } => Self::observation_chi2(f, (*pose, *landmark), *iso, v),
            Compiled::Odometry { f, from, to } => f
                .residual_with(&v.poses[*from], v.headings[*from], &v.poses[*to])
                .norm_squared(),
            Compiled::PosePrior { f, pose } => {
                let r = f.sqrt_info * v.poses[*pose].boxminus(&f.mean);
                DVector::from_column_slice(r.as_slice()).norm_squared()
            }
            Compiled::Linear { f, slots } => {
                let slots = &self.t.linear_slots[slots.clone()];
                let mut scratch = self.scratch.borrow_mut();
                let LinearScratch {
                    delta, residual, ..
                } = &mut *scratch;
                Self::linear_delta(f, slots, v, delta);
                // r₀ + J δ, summed as r₀ᵢ + (J δ)ᵢ.
                reshape_vector(residual, f.r0.len());
                f.jacobian.mul_to(delta, residual);
                *residual += &f.r0;
                residual.norm_squared()
            }
        }
    }

    /// χ² of all factors at `v`, summed in the factors' order, and the χ² by factor kind,
    /// from one pass over the factors.
    pub fn chi2_with_kinds(&self, v: &Values) -> (f64, Chi2ByKind) {
        let mut sum = (0.0, Chi2ByKind::default());
        for c in &self.factors {
            // Observations, nearly every factor, evaluated in the loop (the same formula as
            // `factor_chi2`'s, without a call per factor).
            let x = match c {
                Compiled::Observation {
                    f,
                    pose,
                    landmark,
                    iso,
                    ..
                } => Self::observation_chi2(f, (*pose, *landmark), *iso, v),
                _ => self.factor_chi2(c, v),
            };
            add_chi2(&mut sum, c.kind(), x);
        }
        sum
    }

    /// Accumulates `H` and `g` at `v` into `ne` (cleared first).
    pub fn normal_equations(&self, v: &Values, ne: &mut NormalEquations) {
        self.linearise_into(v, ne, None);
    }

    /// [`Self::normal_equations`] and [`Self::chi2_with_kinds`] at the same `v`, from one
    /// pass over the factors: each residual the linearisation evaluates is the one the χ²
    /// sums, so the χ² is [`Self::chi2_with_kinds`]'s to the last bit.
    pub fn normal_equations_and_chi2(
        &self,
        v: &Values,
        ne: &mut NormalEquations,
    ) -> (f64, Chi2ByKind) {
        let mut chi2 = (0.0, Chi2ByKind::default());
        self.linearise_into(v, ne, Some(&mut chi2));
        chi2
    }

    /// [`Self::normal_equations`]; with `chi2`, each factor's `‖r‖²` is also added to the
    /// total and to its kind's, in the factors' order as [`Self::chi2_with_kinds`] adds them.
    fn linearise_into(
        &self,
        v: &Values,
        ne: &mut NormalEquations,
        mut chi2: Option<&mut (f64, Chi2ByKind)>,
    ) {
        ne.clear();
        // Where a pose's Jacobians are evaluated, with its heading: its first-estimate point
        // if it has one, else its value.
        let jacobian_point =
            |slot: usize| self.t.pose_points[slot].unwrap_or((v.poses[slot], v.headings[slot]));
        // Observations come pose by pose: each pose's block is added to in a run.
        let mut run = PoseRun::default();
        for c in &self.factors {
            if !matches!(c, Compiled::Observation { .. }) {
                ne.end_run(&mut run);
            }
            // A factor whose residual the linearisation does not evaluate is evaluated as the
            // χ² pass does it.
            let own = |chi2: &mut Option<&mut (f64, Chi2ByKind)>| {
                if let Some(sum) = chi2 {
                    add_chi2(sum, c.kind(), self.factor_chi2(c, v));
                }
            };
            match c {
                Compiled::Observation {
                    f,
                    pose,
                    landmark,
                    iso,
                    cross,
                } => {
                    let po = self.t.pose_offsets[*pose];
                    let lo = self.t.landmark_offsets[*landmark];
                    if po.is_none() && lo.is_none() {
                        own(&mut chi2);
                        continue;
                    }
                    let (p, l) = (&v.poses[*pose], &v.landmarks[*landmark]);
                    let r = f.residual_with(p, v.headings[*pose], l, *iso);
                    if let Some(sum) = &mut chi2 {
                        add_chi2(sum, FactorKind::Observation, r.norm_squared());
                    }
                    let (at, heading) = jacobian_point(*pose);
                    let (j_pose, j_lm) = f.jacobians_with(
                        &at,
                        heading,
                        &self.t.landmark_points[*landmark].unwrap_or(*l),
                        *iso,
                    );
                    ne.add_observation_in_run(&mut run, po, lo, *cross, (&j_pose, &j_lm, &r));
                }
                Compiled::Odometry { f, from, to } => {
                    let oa = self.t.pose_offsets[*from];
                    let ob = self.t.pose_offsets[*to];
                    if oa.is_none() && ob.is_none() {
                        own(&mut chi2);
                        continue;
                    }
                    let (a, b) = (&v.poses[*from], &v.poses[*to]);
                    let r = f.residual_with(a, v.headings[*from], b);
                    if let Some(sum) = &mut chi2 {
                        add_chi2(sum, FactorKind::Odometry, r.norm_squared());
                    }
                    let ((at, heading), (to_at, _)) = (jacobian_point(*from), jacobian_point(*to));
                    let (ja, jb) = f.whitened_jacobians_with(&at, heading, &to_at);
                    ne.add_pose_pair(oa, ob, &ja, &jb, &r);
                }
                Compiled::PosePrior { f, pose } => {
                    own(&mut chi2);
                    let Some(o) = self.t.pose_offsets[*pose] else {
                        continue;
                    };
                    // The wrap in ⊟ has unit derivative away from ±π.
                    let r = f.sqrt_info * v.poses[*pose].boxminus(&f.mean);
                    let j = DMatrix::from_column_slice(3, 3, f.sqrt_info.as_slice());
                    let rv = DVector::from_column_slice(r.as_slice());
                    ne.add_gradient(o, (j.transpose() * &rv).as_slice());
                    ne.add_hessian_block(o, o, &(j.transpose() * &j));
                }
                Compiled::Linear { f, slots } => {
                    own(&mut chi2);
                    let slots = &self.t.linear_slots[slots.clone()];
                    let offset = |s: &Slot| match *s {
                        Slot::Pose(p) => self.t.pose_offsets[p],
                        Slot::Landmark(l) => self.t.landmark_offsets[l],
                    };
                    let mut scratch = self.scratch.borrow_mut();
                    let LinearScratch {
                        delta,
                        gradient,
                        at,
                        ..
                    } = &mut *scratch;
                    Self::linear_delta(f, slots, v, delta);
                    if let Some((h, g0)) = &f.information {
                        // A prior that keeps its information: H as it is, g = H δ + Jᵀr₀.
                        reshape_vector(gradient, h.nrows());
                        h.mul_to(delta, gradient);
                        *gradient += g0;
                        let g = &*gradient;
                        at.clear();
                        at.reserve(slots.len());
                        let mut o = 0;
                        for s in slots {
                            let n = if matches!(s, Slot::Pose(_)) { 3 } else { 2 };
                            if let Some(ne_offset) = offset(s) {
                                at.push((ne_offset, o, n));
                            }
                            o += n;
                        }
                        ne.add_information(at, h, g);
                        continue;
                    }
                    let residual = &f.r0 + &f.jacobian * &*delta;
                    let mut free = Vec::with_capacity(slots.len());
                    let mut o = 0;
                    for s in slots {
                        let n = if matches!(s, Slot::Pose(_)) { 3 } else { 2 };
                        if let Some(ne_offset) = offset(s) {
                            free.push((ne_offset, f.jacobian.columns(o, n).into_owned()));
                        }
                        o += n;
                    }
                    for (a, (oa, ja)) in free.iter().enumerate() {
                        ne.add_gradient(*oa, (ja.transpose() * &residual).as_slice());
                        for (ob, jb) in &free[a..] {
                            ne.add_hessian_block(*oa, *ob, &(ja.transpose() * jb));
                        }
                    }
                }
            }
        }
        ne.end_run(&mut run);
    }

    /// `v ⊞ δ` over the free states.
    pub fn retract(&self, v: &mut Values, delta: &[f64]) {
        for slot in &self.t.free {
            match *slot {
                Slot::Pose(p) => {
                    let Some(o) = self.t.pose_offsets[p] else {
                        continue;
                    };
                    v.poses[p] =
                        v.poses[p].boxplus(&Vector3::new(delta[o], delta[o + 1], delta[o + 2]));
                    v.headings[p] = Heading::of(v.poses[p].theta);
                }
                Slot::Landmark(l) => {
                    let Some(o) = self.t.landmark_offsets[l] else {
                        continue;
                    };
                    v.landmarks[l] += Vector2::new(delta[o], delta[o + 1]);
                }
            }
        }
    }

    /// Norm of the free states' values, in key order.
    pub fn state_norm(&self, v: &Values) -> f64 {
        self.t
            .free
            .iter()
            .map(|s| match *s {
                Slot::Pose(p) => v.poses[p].to_vector().norm_squared(),
                Slot::Landmark(l) => v.landmarks[l].norm_squared(),
            })
            .sum::<f64>()
            .sqrt()
    }

    /// Writes `v` back into `states`.
    pub fn write_back(&self, v: &Values, states: &mut States) {
        // Both in key order: each state found by walking the states beside the keys.
        fn walk<T: Copy>(keys: &[usize], values: &[T], states: &mut SortedMap<usize, T>) {
            let mut at = AscendingLookup::new(states.iter_mut());
            for (k, value) in keys.iter().zip(values) {
                if let Some(x) = at.get(k) {
                    *x = *value;
                }
            }
        }
        walk(&self.t.pose_keys, &v.poses, &mut states.poses);
        walk(&self.t.landmark_keys, &v.landmarks, &mut states.landmarks);
    }

    /// The offset of `key` in the normal equations (`None`: fixed, or not in the problem).
    pub fn offset(&self, key: Key) -> Option<usize> {
        let (keys, offsets, id) = match key {
            Key::Pose(id) => (&self.t.pose_keys, &self.t.pose_offsets, id),
            Key::Landmark(id) => (&self.t.landmark_keys, &self.t.landmark_offsets, id),
        };
        keys.binary_search(&id).ok().and_then(|slot| offsets[slot])
    }

    /// Dimension of the normal equations (0: nothing to optimise).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Fresh normal equations with this problem's layout, the cross blocks of every
    /// eliminated landmark laid out.
    pub fn new_normal_equations(&self) -> NormalEquations {
        self.new_normal_equations_in(None)
    }

    /// [`Self::new_normal_equations`] in the storage of `old`, when there are any (see
    /// [`NormalEquations::new_in`]): the same system as new ones.
    pub fn new_normal_equations_in(&self, old: Option<NormalEquations>) -> NormalEquations {
        let mut ne = NormalEquations::new_in(self.dim, self.pose_dim, self.structured, old);
        // At most the lower triangle of each factor's blocks, for a system kept as entries.
        if ne.keeps_entries() {
            let entries = |n: usize| n * (n + 1) / 2;
            ne.reserve_entries(
                self.factors
                    .iter()
                    .map(|c| match c {
                        Compiled::Observation { .. } => entries(5),
                        Compiled::Odometry { .. } => entries(6),
                        Compiled::PosePrior { .. } => entries(3),
                        Compiled::Linear { f, .. } => entries(f.dim()),
                    })
                    .sum(),
            );
        }
        ne.reserve_cross(self.t.cross_lists.iter().map(|(_, r)| r.len()).sum());
        for (lo, range) in &self.t.cross_lists {
            ne.lay_out_cross(*lo, &self.t.observers[range.clone()]);
        }
        ne
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::SensorModel;
    use crate::solver::factors::ObservationFactor;
    use nalgebra::Matrix2;

    /// An observation of `landmark` from `pose` of (0.5, 0.5), with unit information.
    fn observation((pose, landmark): (usize, usize)) -> Factor {
        Factor::Observation(ObservationFactor {
            pose,
            landmark,
            z: Vector2::new(0.5, 0.5),
            sqrt_info: Matrix2::identity(),
            model: SensorModel::Xy,
        })
    }

    /// `factors` compiled at `states`, nothing fixed and no first-estimate points.
    fn compiled<'a>(states: &States, factors: &[&'a Factor]) -> Problem<'a> {
        let none = LinearizationPoints::new();
        Problem::new(states, factors, &BTreeSet::new(), &none).0
    }

    /// The observer pose offsets in the cross list of `landmark`, which must be eliminated.
    fn observer_list(problem: &Problem<'_>, landmark: usize) -> Vec<usize> {
        let lo = problem.offset(Key::Landmark(landmark)).unwrap();
        let (_, range) = problem
            .t
            .cross_lists
            .iter()
            .find(|(o, _)| *o == lo)
            .expect("an eliminated landmark's list");
        problem.t.observers[range.clone()].to_vec()
    }

    #[test]
    fn each_landmark_lists_each_observing_pose_once_in_the_order_they_come() {
        // Poses in order, out of order and observing a landmark twice: each eliminated
        // landmark's cross list holds every observing pose's offset once, first come first,
        // and each observation's cross index points at its own pose.
        let mut states = States::default();
        for p in 0..5 {
            states.poses.insert(p, Pose2::new(p as f64, 0.0, 0.0));
        }
        for l in 0..3 {
            states.landmarks.insert(l, Vector2::new(l as f64, 1.0));
        }
        let observations: Vec<Factor> = [(0, 0), (1, 0), (1, 0), (3, 0), (2, 0), (3, 0)]
            .into_iter()
            .chain([(4, 1), (2, 1), (4, 1), (0, 2), (0, 2)])
            .map(observation)
            .collect();
        let factors: Vec<&Factor> = observations.iter().collect();
        let problem = compiled(&states, &factors);
        assert!(problem.structured);
        let pose_offset = |p: usize| problem.offset(Key::Pose(p)).unwrap();
        let expected = [vec![0, 1, 3, 2], vec![4, 2], vec![0]];
        for (l, poses) in expected.iter().enumerate() {
            let wanted: Vec<usize> = poses.iter().map(|&p| pose_offset(p)).collect();
            assert_eq!(observer_list(&problem, l), wanted, "landmark {l}");
        }
        for c in &problem.factors {
            let Compiled::Observation {
                f, landmark, cross, ..
            } = c
            else {
                unreachable!("observations only");
            };
            let (_, range) = problem.t.cross_lists[*landmark].clone();
            let at = cross.expect("a cross index");
            assert_eq!(problem.t.observers[range][at], pose_offset(f.pose));
        }
    }

    #[test]
    fn a_problem_over_the_states_keys_is_the_one_over_the_touched_ids() {
        // Compiled from the states' keys (checked) and from the ids the factors touch, the
        // same problem: with every state touched, and with a pose and a landmark that no
        // factor touches, where the checked compile must find them and start again.
        let mut states = States::default();
        for p in 0..5 {
            states
                .poses
                .insert(p, Pose2::new(p as f64, 0.1 * p as f64, 0.05));
        }
        for l in 0..4 {
            states
                .landmarks
                .insert(l, Vector2::new(l as f64, 1.0 + l as f64));
        }
        let observation = |(pose, landmark): (usize, usize)| {
            Factor::Observation(ObservationFactor {
                pose,
                landmark,
                z: Vector2::new(0.5, 0.25 * landmark as f64),
                sqrt_info: Matrix2::identity() * 2.0,
                model: SensorModel::Xy,
            })
        };
        let every: Vec<Factor> = [(0, 0), (0, 1), (1, 1), (2, 2), (3, 2), (3, 3), (4, 3)]
            .into_iter()
            .map(observation)
            .collect();
        let some: Vec<Factor> = [(0, 0), (1, 0), (1, 1), (2, 1), (3, 1)]
            .into_iter()
            .map(observation)
            .collect();
        for (factors, all) in [(&every, true), (&some, false)] {
            let factors: Vec<&Factor> = factors.iter().collect();
            let fixed = BTreeSet::from([Key::Pose(0)]);
            let points = LinearizationPoints::new();
            let solve = |expect: bool| {
                let mut storage = CompileStorage::default();
                storage.expect_every_state_touched(expect);
                // Twice in the same storage, as a window's solves are.
                for _ in 0..2 {
                    let (problem, values) =
                        Problem::new_in(&states, &factors, &fixed, &points, &mut storage);
                    problem.recycle(values, &mut storage);
                }
                let (problem, values) =
                    Problem::new_in(&states, &factors, &fixed, &points, &mut storage);
                let mut ne = problem.new_normal_equations();
                problem.normal_equations(&values, &mut ne);
                let keys = (problem.t.pose_keys.clone(), problem.t.landmark_keys.clone());
                let layout = (problem.dim, problem.pose_dim, problem.structured);
                let lists: Vec<(usize, Vec<usize>)> = problem
                    .t
                    .cross_lists
                    .iter()
                    .map(|(lo, range)| (*lo, problem.t.observers[range.clone()].to_vec()))
                    .collect();
                (
                    keys,
                    layout,
                    lists,
                    values,
                    ne.to_dense(),
                    ne.gradient().clone(),
                )
            };
            let (given, found) = (solve(true), solve(false));
            assert_eq!(given, found);
            let (poses, landmarks) = &given.0;
            assert_eq!((poses.len() == 5 && landmarks.len() == 4), all);
        }
    }

    #[test]
    #[should_panic(expected = "a state for every id a factor touches")]
    fn a_factor_on_a_missing_state_is_an_error_with_the_states_keys_too() {
        // Compiled from the states' keys, an observation from a pose the states lack must
        // stop the compile, as the touched ids' lookup of its value does.
        let mut states = States::default();
        for p in 0..3 {
            states.poses.insert(p, Pose2::new(p as f64, 0.0, 0.0));
        }
        states.landmarks.insert(0, Vector2::new(1.0, 1.0));
        let observations: Vec<Factor> = [(0, 0), (1, 0), (2, 0), (7, 0)]
            .into_iter()
            .map(observation)
            .collect();
        let factors: Vec<&Factor> = observations.iter().collect();
        let mut storage = CompileStorage::default();
        storage.expect_every_state_touched(true);
        let none = LinearizationPoints::new();
        let _ = Problem::new_in(&states, &factors, &BTreeSet::new(), &none, &mut storage);
    }

    #[test]
    fn every_compiled_heading_is_its_poses_angles() {
        // Headings carried from the last values (and first-estimate points) of the storage
        // where the angle is unchanged, computed where it changed or the pose is new.
        let mut states = States::default();
        for p in 0..4 {
            states
                .poses
                .insert(p, Pose2::new(p as f64, 0.0, 0.3 * p as f64));
        }
        states.landmarks.insert(0, Vector2::new(1.0, 2.0));
        let observations: Vec<Factor> = (0..5).map(|pose| observation((pose, 0))).collect();
        let mut points = LinearizationPoints::new();
        let mut storage = CompileStorage::default();
        for round in 0..3 {
            // The second round moves pose 1 and adds pose 4; the third moves a point.
            if round == 1 {
                states.poses.insert(1, Pose2::new(1.0, 0.0, -2.0));
                states.poses.insert(4, Pose2::new(4.0, 0.0, 1.1));
            }
            points.insert(
                Key::Pose(2),
                DVector::from_vec(vec![2.0, 0.1, 0.2 * round as f64]),
            );
            let n = if round == 0 { 4 } else { 5 };
            let factors: Vec<&Factor> = observations[..n].iter().collect();
            let (problem, values) =
                Problem::new_in(&states, &factors, &BTreeSet::new(), &points, &mut storage);
            for (p, h) in values.poses.iter().zip(&values.headings) {
                assert_eq!(*h, Heading::of(p.theta), "round {round}");
            }
            let (point, h) = problem.t.pose_points[2].expect("a point for pose 2");
            assert_eq!(h, Heading::of(point.theta), "round {round}");
            problem.recycle(values, &mut storage);
        }
    }

    #[test]
    fn a_large_problem_counts_its_observers_segments() {
        // 130 poses by 130 landmarks: too many for segments as long as the poses, so each
        // landmark's segment is as long as its observations. Pose p observes landmark p,
        // then landmark p + 1 (mod 130), then landmark p again.
        let n = 130;
        let mut states = States::default();
        for p in 0..n {
            states.poses.insert(p, Pose2::new(p as f64, 0.0, 0.0));
            states.landmarks.insert(p, Vector2::new(p as f64, 1.0));
        }
        assert!(n * n > SEGMENTS_BY_POSES);
        let observations: Vec<Factor> = (0..n)
            .flat_map(|p| [(p, p), (p, (p + 1) % n), (p, p)])
            .map(observation)
            .collect();
        let factors: Vec<&Factor> = observations.iter().collect();
        let problem = compiled(&states, &factors);
        let pose_offset = |p: usize| problem.offset(Key::Pose(p)).unwrap();
        for l in 0..n {
            // Landmark 0 is seen by pose 0 first and pose 129 last; every other by pose
            // l - 1 first.
            let wanted = if l == 0 {
                vec![pose_offset(0), pose_offset(n - 1)]
            } else {
                vec![pose_offset(l - 1), pose_offset(l)]
            };
            assert_eq!(observer_list(&problem, l), wanted, "landmark {l}");
        }
    }

    #[test]
    fn a_recycled_list_keeps_its_storage() {
        // A list of borrows refilled for another lifetime in the storage of the last one:
        // what the window's factor lists and compiled problems rely on to allocate nothing.
        let values = [1u64, 2, 3];
        let mut list: Vec<&u64> = Vec::with_capacity(64);
        list.extend(values.iter());
        let (at, capacity) = (list.as_ptr() as usize, list.capacity());
        let other = [4u64];
        let mut again: Vec<&u64> = recycled(list);
        assert!(again.is_empty());
        assert_eq!((again.as_ptr() as usize, again.capacity()), (at, capacity));
        again.extend(other.iter());
        assert_eq!(again, [&4]);
    }
}
