//! The free states of a problem and its linearisation: the [`Ordering`] of the states in
//! the stacked tangent vector, and the normal equations `H = Σ JᵢᵀJᵢ`, `g = Σ Jᵢᵀrᵢ` of a set
//! of factors, accumulated block by block (no Jacobian of the whole problem is ever formed).
//!
//! With first-estimate Jacobians, the states that carry a linearisation point have every
//! Jacobian evaluated there while the residuals use the current values.

use super::factors::{Factor, Key, LinearizationPoints, States};
use super::normal_equations::NormalEquations;
use super::problem::{CompileStorage, Problem};
use std::collections::BTreeSet;

/// Position of every free state in the stacked tangent vector.
///
/// Keys are ordered poses first, then the landmarks a factor other than an observation
/// touches (a prior over the map couples them), then the other landmarks; `structured`
/// records whether the landmarks after the leading run (`pose_dim`, poses and coupled
/// landmarks) can be eliminated by the Schur complement.
#[derive(Debug, Clone, Default)]
pub struct Ordering {
    pub offsets: KeyOffsets,
    pub dim: usize,
    /// Dimension of the leading run kept in the reduced system: the poses, and the landmarks
    /// that a prior couples.
    pub pose_dim: usize,
    pub structured: bool,
}

/// Each free key's offset, looked up by key and iterated in key order: a sorted array (one
/// allocation per ordering; a problem orders a few hundred keys at most per step).
#[derive(Debug, Clone, Default)]
pub struct KeyOffsets {
    entries: Vec<(Key, usize)>,
}

/// The storage an ordering is made in, kept by a caller from one ordering to the next
/// ([`Ordering::new_in`], [`Ordering::recycle`]): the touched ids, the keys and their
/// partition, the coupled landmarks and the offsets. Nothing an ordering holds depends on
/// what the storage held.
#[derive(Debug, Clone, Default)]
pub struct OrderingStorage {
    /// The ids the factors touch, as [`touched_ids_into`] gives them.
    pub(crate) poses: Vec<usize>,
    pub(crate) landmarks: Vec<usize>,
    seen: Vec<bool>,
    keys: Vec<Key>,
    rest: Vec<Key>,
    coupled: Vec<Key>,
    pub(crate) entries: Vec<(Key, usize)>,
    /// Where the factors that are neither observations nor odometry are in the list.
    couplers: Vec<usize>,
}

impl OrderingStorage {
    /// The ids `factors` touch into `poses` and `landmarks`, as [`touched_ids_into`] gives
    /// them.
    pub(crate) fn touched_ids(&mut self, factors: &[&Factor]) {
        touched_ids_into(
            factors,
            &mut self.poses,
            &mut self.landmarks,
            &mut self.seen,
        );
    }
}

impl KeyOffsets {
    /// From distinct keys with their offsets, in any order.
    fn new(mut entries: Vec<(Key, usize)>) -> Self {
        entries.sort_unstable_by_key(|e| e.0);
        debug_assert!(entries.windows(2).all(|w| w[0].0 != w[1].0), "a key twice");
        Self { entries }
    }

    pub fn get(&self, key: &Key) -> Option<&usize> {
        self.entries
            .binary_search_by_key(key, |e| e.0)
            .ok()
            .map(|i| &self.entries[i].1)
    }

    pub fn contains_key(&self, key: &Key) -> bool {
        self.get(key).is_some()
    }

    /// The keys in key order.
    pub fn keys(&self) -> impl Iterator<Item = &Key> + '_ {
        self.entries.iter().map(|e| &e.0)
    }

    #[cfg(test)]
    pub fn into_keys(self) -> impl Iterator<Item = Key> {
        self.entries.into_iter().map(|e| e.0)
    }

    /// `(key, offset)` in key order.
    pub fn iter(&self) -> impl Iterator<Item = (&Key, &usize)> + '_ {
        self.entries.iter().map(|e| (&e.0, &e.1))
    }
}

impl std::ops::Index<&Key> for KeyOffsets {
    type Output = usize;

    fn index(&self, key: &Key) -> &usize {
        self.get(key).expect("the key is in the ordering")
    }
}

/// The pose ids and the landmark ids that `factors` touch, each sorted and without repeats,
/// into `poses` and `landmarks` (their contents replaced), with `seen` as the sort's table:
/// all three are refilled in their storage.
pub(crate) fn touched_ids_into(
    factors: &[&Factor],
    poses: &mut Vec<usize>,
    landmarks: &mut Vec<usize>,
    seen: &mut Vec<bool>,
) {
    // The ids, each kind's range found on the way. The lists keep the last call's storage,
    // so that reserving one id per factor is all a like call needs.
    poses.clear();
    poses.reserve(factors.len());
    landmarks.clear();
    landmarks.reserve(factors.len());
    let (mut pose_range, mut landmark_range) = ((usize::MAX, 0), (usize::MAX, 0));
    let widen = |(lo, hi): &mut (usize, usize), id: usize| {
        *lo = (*lo).min(id);
        *hi = (*hi).max(id);
    };
    for f in factors {
        match f {
            // The common case, without the allocation of `keys()`.
            Factor::Observation(o) => {
                poses.push(o.pose);
                widen(&mut pose_range, o.pose);
                landmarks.push(o.landmark);
                widen(&mut landmark_range, o.landmark);
            }
            _ => {
                for k in f.key_iter() {
                    match k {
                        Key::Pose(p) => {
                            poses.push(p);
                            widen(&mut pose_range, p);
                        }
                        Key::Landmark(l) => {
                            landmarks.push(l);
                            widen(&mut landmark_range, l);
                        }
                    }
                }
            }
        }
    }
    sort_unique_in(poses, pose_range, seen);
    sort_unique_in(landmarks, landmark_range, seen);
}

/// Sorts `ids`, whose smallest and largest are `(lo, hi)` (any range when there are none),
/// and removes repeats. A window's ids are few distinct values repeated many times (each pose
/// in every observation it makes) within a narrow range: there marking them in a table over
/// the range (`seen`, refilled) is linear, where a sort is not.
fn sort_unique_in(ids: &mut Vec<usize>, (lo, hi): (usize, usize), seen: &mut Vec<bool>) {
    if ids.is_empty() {
        return;
    }
    let span = hi - lo + 1;
    if span > 4 * ids.len() + 64 {
        ids.sort_unstable();
        ids.dedup();
        return;
    }
    seen.clear();
    seen.resize(span, false);
    for &id in ids.iter() {
        seen[id - lo] = true;
    }
    ids.clear();
    ids.extend(
        seen.iter()
            .enumerate()
            .filter(|(_, &s)| s)
            .map(|(i, _)| lo + i),
    );
}

impl Ordering {
    /// Free keys touched by `factors`: poses, landmarks that a non-observation factor (a
    /// prior) touches, other landmarks, each in key order.
    pub fn new(factors: &[&Factor], fixed: &BTreeSet<Key>) -> Self {
        Self::new_in(factors, fixed, &mut OrderingStorage::default())
    }

    /// [`Ordering::new`] in `storage` (the offsets in those of the ordering last recycled
    /// into it).
    pub fn new_in(
        factors: &[&Factor],
        fixed: &BTreeSet<Key>,
        storage: &mut OrderingStorage,
    ) -> Self {
        touched_ids_into(
            factors,
            &mut storage.poses,
            &mut storage.landmarks,
            &mut storage.seen,
        );
        Self::of_touched_in(factors, fixed, storage)
    }

    /// [`Ordering::new_in`] with the ids `factors` touch already in the storage's `poses`
    /// and `landmarks` (as [`touched_ids_into`] gives them).
    pub(crate) fn of_touched_in(
        factors: &[&Factor],
        fixed: &BTreeSet<Key>,
        storage: &mut OrderingStorage,
    ) -> Self {
        let OrderingStorage {
            poses,
            landmarks,
            keys,
            rest,
            coupled,
            entries,
            couplers,
            ..
        } = storage;
        // The factors that can couple landmarks (neither observations nor odometry), found
        // in one pass: the coupled landmarks and the structure are theirs.
        couplers.clear();
        couplers.extend(
            factors
                .iter()
                .enumerate()
                .filter(|(_, f)| !matches!(f, Factor::Observation(_) | Factor::Odometry(_)))
                .map(|(i, _)| i),
        );
        let couplers = || couplers.iter().map(|&i| factors[i]);
        // Key order: every pose, then every landmark, each by id.
        keys.clear();
        keys.extend(
            poses
                .iter()
                .map(|&p| Key::Pose(p))
                .chain(landmarks.iter().map(|&l| Key::Landmark(l))),
        );
        if !fixed.is_empty() {
            keys.retain(|k| !fixed.contains(k));
        }
        coupled.clear();
        coupled.extend(
            couplers()
                .flat_map(|f| f.key_iter())
                .filter(|k| matches!(k, Key::Landmark(_))),
        );
        coupled.sort_unstable();
        coupled.dedup();
        if coupled.is_empty() {
            return Self::from_keys_with(keys.iter().copied(), couplers(), std::mem::take(entries));
        }
        // Coupled landmarks join the poses in the reduced system, each part in key order.
        rest.clear();
        rest.extend(
            keys.iter()
                .copied()
                .filter(|k| !(matches!(k, Key::Pose(_)) || coupled.binary_search(k).is_ok())),
        );
        keys.retain(|k| matches!(k, Key::Pose(_)) || coupled.binary_search(k).is_ok());
        let reduced: usize = keys.iter().map(|k| k.dim()).sum();
        let lead = keys.iter().chain(rest.iter()).copied();
        let mut ordering = Self::from_keys_with(lead, couplers(), std::mem::take(entries));
        ordering.pose_dim = reduced;
        ordering.structured = true;
        ordering
    }

    /// Gives the ordering's storage back to `storage`, for the next [`Ordering::new_in`].
    pub fn recycle(self, storage: &mut OrderingStorage) {
        storage.entries = self.offsets.entries;
    }

    /// The given keys in the given order.
    #[cfg(test)]
    pub fn from_keys(keys: impl IntoIterator<Item = Key>, factors: &[&Factor]) -> Self {
        Self::from_keys_in(keys, factors, Vec::new())
    }

    /// [`Ordering::from_keys`] with the offsets in `offsets`' storage (its contents replaced).
    pub fn from_keys_in(
        keys: impl IntoIterator<Item = Key>,
        factors: &[&Factor],
        offsets: Vec<(Key, usize)>,
    ) -> Self {
        let couplers = factors
            .iter()
            .copied()
            .filter(|f| !matches!(f, Factor::Observation(_)));
        Self::from_keys_with(keys, couplers, offsets)
    }

    /// [`Ordering::from_keys_in`] given, of the factors, those that are not observations
    /// (or a part of them that holds every factor touching two landmarks).
    fn from_keys_with<'f>(
        keys: impl IntoIterator<Item = Key>,
        mut couplers: impl Iterator<Item = &'f Factor>,
        mut offsets: Vec<(Key, usize)>,
    ) -> Self {
        let keys = keys.into_iter();
        offsets.clear();
        offsets.reserve(keys.size_hint().0);
        let mut dim = 0;
        let mut pose_dim = 0;
        let mut in_prefix = true;
        let mut structured = true;
        for k in keys {
            match k {
                Key::Pose(_) if in_prefix => pose_dim += 3,
                Key::Pose(_) => structured = false,
                Key::Landmark(_) => in_prefix = false,
            }
            offsets.push((k, dim));
            dim += k.dim();
        }
        let offsets = KeyOffsets::new(offsets);
        // An observation touches one landmark; only the other factors can couple two.
        structured &= couplers.all(|f| {
            f.key_iter()
                .filter(|k| matches!(k, Key::Landmark(_)) && offsets.contains_key(k))
                .count()
                <= 1
        });
        Self {
            offsets,
            dim,
            pose_dim,
            structured,
        }
    }
}

/// Accumulates `H` and `g` of `factors` at `states` over the free keys of `ordering`.
#[cfg(test)]
pub fn normal_equations(
    states: &States,
    factors: &[&Factor],
    ordering: &Ordering,
) -> NormalEquations {
    normal_equations_fej(states, factors, ordering, &LinearizationPoints::new())
}

/// As [`normal_equations`], with the Jacobians of the keys in `points` evaluated there
/// (first-estimate Jacobians) while residuals use the current values.
pub fn normal_equations_fej(
    states: &States,
    factors: &[&Factor],
    ordering: &Ordering,
    points: &LinearizationPoints,
) -> NormalEquations {
    normal_equations_fej_in(
        states,
        factors,
        ordering,
        points,
        &mut CompileStorage::default(),
    )
}

/// [`normal_equations_fej`] with the problem compiled in `storage` (see [`CompileStorage`]).
pub fn normal_equations_fej_in(
    states: &States,
    factors: &[&Factor],
    ordering: &Ordering,
    points: &LinearizationPoints,
    storage: &mut CompileStorage,
) -> NormalEquations {
    normal_equations_made_in(
        states,
        factors,
        ordering,
        points,
        storage,
        |problem, old| problem.new_normal_equations_in(old),
    )
}

/// The normal equations of `factors` under `ordering` at `states` (with `points` for FEJ),
/// compiled in `storage`, in the system `make` gives for the compiled problem from the
/// storage's last normal equations: [`normal_equations_fej_in`]'s, or one kept whole
/// ([`NormalEquations::new_whole_in`]) for a small system that is read whole, a
/// marginalisation's.
pub(crate) fn normal_equations_made_in(
    states: &States,
    factors: &[&Factor],
    ordering: &Ordering,
    points: &LinearizationPoints,
    storage: &mut CompileStorage,
    make: impl FnOnce(&Problem, Option<NormalEquations>) -> NormalEquations,
) -> NormalEquations {
    let (problem, values) = Problem::with_ordering_in(states, factors, ordering, points, storage);
    let mut ne = make(&problem, storage.take_normal_equations());
    problem.normal_equations(&values, &mut ne);
    problem.recycle(values, storage);
    ne
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;
    use crate::solver::factors::{isotropic_sqrt_info2, ObservationFactor};
    use approx::assert_relative_eq;
    use nalgebra::{Matrix3, Vector2};

    #[test]
    fn key_offsets_find_every_key_and_iterate_in_key_order() {
        let given = vec![
            (Key::Pose(7), 0),
            (Key::Landmark(2), 3),
            (Key::Pose(1), 5),
            (Key::Landmark(0), 8),
        ];
        let offsets = KeyOffsets::new(given.clone());
        for (k, o) in &given {
            assert_eq!(offsets.get(k), Some(o));
            assert_eq!(offsets[k], *o);
            assert!(offsets.contains_key(k));
        }
        assert_eq!(offsets.get(&Key::Pose(2)), None);
        assert!(!offsets.contains_key(&Key::Landmark(7)));
        let mut sorted: Vec<Key> = given.iter().map(|e| e.0).collect();
        sorted.sort();
        assert_eq!(offsets.keys().copied().collect::<Vec<_>>(), sorted);
    }

    #[test]
    fn sort_unique_equals_sort_and_dedup_on_narrow_and_wide_ranges() {
        // One table through every case, left dirty at the start, as a kept one is.
        let mut seen = vec![true; 3];
        for ids in [
            vec![7, 3, 3, 9, 7, 4, 3],
            vec![1_000_000, 2, 2, 500, 1_000_000],
            vec![5],
            vec![],
            (0..300).rev().chain(100..200).collect(),
        ] {
            let mut expected = ids.clone();
            expected.sort_unstable();
            expected.dedup();
            let range = (
                ids.iter().copied().min().unwrap_or(usize::MAX),
                ids.iter().copied().max().unwrap_or(0),
            );
            let mut got = ids;
            sort_unique_in(&mut got, range, &mut seen);
            assert_eq!(got, expected);
        }
    }

    #[test]
    fn fast_paths_build_the_same_system_as_the_generic_linearisation() {
        // Observations and odometry take allocation-free paths in `normal_equations_fej`;
        // they must give the H and g of the generic `linearize_at`, with first-estimate
        // points for some keys and a fixed pose, in the Schur and the general storage.
        use crate::solver::factors::OdometryFactor;
        use nalgebra::{DMatrix, DVector, Vector3};
        let mut states = States::default();
        let mut factors = Vec::new();
        for i in 0..6 {
            let t = i as f64;
            states
                .poses
                .insert(i, Pose2::new(t, 0.3 * t.sin(), 0.2 * t - 0.4));
            states
                .landmarks
                .insert(i, Vector2::new(t + 0.5, 2.0 - 0.1 * t));
            if i > 0 {
                factors.push(Factor::Odometry(OdometryFactor {
                    from: i - 1,
                    to: i,
                    z: Vector3::new(1.0, 0.1, 0.15),
                    sqrt_info: Matrix3::new(10.0, 1.0, 0.0, 0.0, 12.0, 2.0, 0.0, 0.0, 30.0),
                }));
            }
            for l in [i, (i + 2) % 6] {
                factors.push(Factor::Observation(ObservationFactor {
                    pose: i,
                    landmark: l,
                    z: Vector2::new(0.4, -0.2 * t),
                    sqrt_info: isotropic_sqrt_info2(0.1),
                    model: crate::geometry::SensorModel::Xy,
                }));
            }
        }
        let mut points = LinearizationPoints::new();
        points.insert(Key::Pose(2), DVector::from_vec(vec![2.1, 0.2, 0.05]));
        points.insert(Key::Landmark(3), DVector::from_vec(vec![3.4, 1.8]));
        let fixed: BTreeSet<Key> = [Key::Pose(0)].into_iter().collect();
        let refs: Vec<&Factor> = factors.iter().collect();
        for order_landmarks_first in [false, true] {
            let ordering = if order_landmarks_first {
                // Landmarks before poses: no Schur structure, the general storage.
                let mut keys: Vec<Key> = Ordering::new(&refs, &fixed).offsets.into_keys().collect();
                keys.sort_by_key(|k| matches!(k, Key::Pose(_)));
                Ordering::from_keys(keys, &refs)
            } else {
                Ordering::new(&refs, &fixed)
            };
            assert_eq!(ordering.structured, !order_landmarks_first);
            let ne = normal_equations_fej(&states, &refs, &ordering, &points);
            let mut h = DMatrix::zeros(ordering.dim, ordering.dim);
            let mut g = DVector::zeros(ordering.dim);
            for f in &refs {
                let js = states.restricted(&f.keys()).with_points(&points);
                let lin = f.linearize_at(&states, &js);
                let mut j = DMatrix::zeros(lin.residual.len(), ordering.dim);
                for (k, jk) in &lin.jacobians {
                    if let Some(&o) = ordering.offsets.get(k) {
                        j.view_mut((0, o), (jk.nrows(), jk.ncols())).copy_from(jk);
                    }
                }
                h += j.transpose() * &j;
                g += j.transpose() * &lin.residual;
            }
            assert_relative_eq!(ne.to_dense(), h, epsilon = 1e-9);
            assert_relative_eq!(*ne.gradient(), g, epsilon = 1e-9);
        }
    }
}
