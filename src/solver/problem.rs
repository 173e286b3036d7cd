//! A least-squares problem compiled for the solver's inner loops.
//!
//! [`States`] keeps values by key in sorted maps, which is what the back-ends need to add
//! and remove states. An LM iteration instead evaluates every factor several times, and
//! there a lookup by key would cost more than the arithmetic. A [`Problem`] resolves every
//! factor's states to *slots* (their places in the maps, kept as plain arrays in [`Values`])
//! once per solve, with each free state's offset in the normal equations ([`Ordering`]) and
//! the point its Jacobians are taken at (its first estimate, for a state the prior holds).

use super::factor::{Chi2ByKind, Factor, FactorKind, FactorList, LinearPrior};
use super::normal_equations::{NormalEquations, PoseRun};
use super::ordering::{Ordering, Role};
use super::states::{Key, LinearizationPoints, States, Value};
use crate::geometry::{Heading, Pose2};
use nalgebra::{DVector, Vector2, Vector3};

/// The values a solve works on, by slot: poses with the sine and cosine of their headings,
/// and landmarks.
#[derive(Debug, Default, PartialEq)]
pub struct Values {
    pub poses: Vec<Pose2>,
    pub headings: Vec<Heading>,
    pub landmarks: Vec<Vector2<f64>>,
}

/// By hand, for a `clone_from` into the vectors' own storage (LM's candidate is refilled so
/// at every iteration).
impl Clone for Values {
    fn clone(&self) -> Self {
        Self {
            poses: self.poses.clone(),
            headings: self.headings.clone(),
            landmarks: self.landmarks.clone(),
        }
    }

    fn clone_from(&mut self, source: &Self) {
        self.poses.clone_from(&source.poses);
        self.headings.clone_from(&source.headings);
        self.landmarks.clone_from(&source.landmarks);
    }
}

impl Values {
    /// The value of a state by slot.
    fn value(&self, slot: Slot) -> Value {
        match slot {
            Slot::Pose(p) => Value::Pose(self.poses[p]),
            Slot::Landmark(l) => Value::Landmark(self.landmarks[l]),
        }
    }
}

/// A state's place in [`Values`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Slot {
    Pose(usize),
    Landmark(usize),
}

/// The slots of sorted, distinct ids: a table over their range where it is narrow (a
/// window's ids are), a binary search otherwise.
#[derive(Debug, Clone, Default)]
struct SlotIndex {
    ids: Vec<usize>,
    first: usize,
    /// Each id's slot by `id − first` (`u32::MAX`: none), or empty.
    table: Vec<u32>,
}

impl SlotIndex {
    /// The index of `ids` (ascending), in this one's storage.
    fn fill(&mut self, ids: impl Iterator<Item = usize>) {
        self.ids.clear();
        self.ids.extend(ids);
        self.table.clear();
        let (Some(&first), Some(&last)) = (self.ids.first(), self.ids.last()) else {
            return;
        };
        self.first = first;
        if last - first < 4 * self.ids.len() + 64 {
            self.table.resize(last - first + 1, u32::MAX);
            for (slot, &id) in self.ids.iter().enumerate() {
                self.table[id - first] = slot as u32;
            }
        }
    }

    fn slot(&self, id: usize) -> Option<usize> {
        if self.table.is_empty() {
            return self.ids.binary_search(&id).ok();
        }
        let slot = *self.table.get(id.wrapping_sub(self.first))?;
        (slot != u32::MAX).then_some(slot as usize)
    }

    fn len(&self) -> usize {
        self.ids.len()
    }
}

/// A compiled problem's tables, kept by the caller from one compile to the next so that a
/// problem like the last one is compiled in their storage.
#[derive(Debug, Clone, Default)]
pub struct Layout {
    pose_ids: SlotIndex,
    landmark_ids: SlotIndex,
    pose_roles: Vec<Role>,
    landmark_roles: Vec<Role>,
    ordering: Ordering,
    /// Where each slot's Jacobians are taken when it has a first-estimate point.
    pose_points: Vec<Option<(Pose2, Heading)>>,
    landmark_points: Vec<Option<Vector2<f64>>>,
    /// Each factor's slots, in the factors' order (the second unused by a pose prior).
    bindings: Vec<[usize; 2]>,
    /// The prior's keys by slot, and each one's place in the normal equations.
    prior_slots: Vec<Slot>,
    prior_places: Vec<(Option<usize>, usize, usize)>,
    prior_delta: DVector<f64>,
    prior_residual: DVector<f64>,
    prior_gradient: DVector<f64>,
}

impl Layout {
    /// The offset of `key` in the normal equations of the problem last compiled here
    /// (`None`: fixed, or not a state).
    pub fn offset(&self, key: Key) -> Option<usize> {
        match key {
            Key::Pose(id) => self
                .pose_ids
                .slot(id)
                .and_then(|s| self.ordering.pose_offsets[s]),
            Key::Landmark(id) => self
                .landmark_ids
                .slot(id)
                .and_then(|s| self.ordering.landmark_offsets[s]),
        }
    }
}

/// Factors and a prior over the states of a [`States`], compiled into a [`Layout`].
#[derive(Debug)]
pub struct Problem<'f, 'w> {
    factors: FactorList<'f>,
    prior: Option<&'f LinearPrior>,
    layout: &'w mut Layout,
}

impl<'f, 'w> Problem<'f, 'w> {
    /// Compiles `factors` and `prior` over the states of `states`, holding `fixed`, with
    /// the Jacobians of the keys in `points` taken there, into `layout`'s storage; with
    /// `eliminate`, the landmarks only observations touch are eliminated by the Schur
    /// complement.
    pub fn compile(
        factors: FactorList<'f>,
        prior: Option<&'f LinearPrior>,
        states: &States,
        (fixed, points): (&[Key], &LinearizationPoints),
        eliminate: bool,
        layout: &'w mut Layout,
    ) -> Self {
        let mut problem = Self {
            factors,
            prior,
            layout,
        };
        problem.assign_slots(states);
        problem.bind_factors();
        problem.bind_prior();
        problem.hold_fixed(fixed);
        let l = &mut *problem.layout;
        l.ordering
            .assign(&l.pose_roles, &l.landmark_roles, eliminate);
        problem.take_points(points);
        problem.place_prior();
        problem
    }

    /// One slot per state, in key order; every role `Fixed` until a factor touches it.
    fn assign_slots(&mut self, states: &States) {
        let l = &mut *self.layout;
        l.pose_ids.fill(states.poses.keys().copied());
        l.landmark_ids.fill(states.landmarks.keys().copied());
        l.pose_roles.clear();
        l.pose_roles.resize(l.pose_ids.len(), Role::Fixed);
        l.landmark_roles.clear();
        l.landmark_roles.resize(l.landmark_ids.len(), Role::Fixed);
    }

    /// The slot of `key`, which must be a state.
    fn slot(&self, key: Key) -> Slot {
        let (ids, id) = match key {
            Key::Pose(id) => (&self.layout.pose_ids, id),
            Key::Landmark(id) => (&self.layout.landmark_ids, id),
        };
        let slot = ids
            .slot(id)
            .unwrap_or_else(|| panic!("{key:?} is touched by a factor but is not a state"));
        match key {
            Key::Pose(_) => Slot::Pose(slot),
            Key::Landmark(_) => Slot::Landmark(slot),
        }
    }

    /// Each factor's slots, and the roles of the states it touches.
    fn bind_factors(&mut self) {
        let mut bindings = std::mem::take(&mut self.layout.bindings);
        bindings.clear();
        for f in self.factors.iter() {
            let mut b = [0; 2];
            for (i, key) in f.keys().into_iter().flatten().enumerate() {
                b[i] = match self.slot(key) {
                    Slot::Pose(p) => {
                        self.layout.pose_roles[p] = Role::Pose;
                        p
                    }
                    Slot::Landmark(s) => {
                        let role = &mut self.layout.landmark_roles[s];
                        if *role != Role::Coupled {
                            *role = Role::Observed;
                        }
                        s
                    }
                };
            }
            bindings.push(b);
        }
        self.layout.bindings = bindings;
    }

    /// The prior's slots; the landmarks it couples go to the reduced part.
    fn bind_prior(&mut self) {
        let mut slots = std::mem::take(&mut self.layout.prior_slots);
        slots.clear();
        for &key in self.prior.map_or(&[][..], |p| &p.keys) {
            let slot = self.slot(key);
            match slot {
                Slot::Pose(p) => self.layout.pose_roles[p] = Role::Pose,
                Slot::Landmark(s) => self.layout.landmark_roles[s] = Role::Coupled,
            }
            slots.push(slot);
        }
        self.layout.prior_slots = slots;
    }

    fn hold_fixed(&mut self, fixed: &[Key]) {
        for &key in fixed {
            let (ids, roles, id) = match key {
                Key::Pose(id) => (&self.layout.pose_ids, &mut self.layout.pose_roles, id),
                Key::Landmark(id) => (
                    &self.layout.landmark_ids,
                    &mut self.layout.landmark_roles,
                    id,
                ),
            };
            if let Some(slot) = ids.slot(id) {
                roles[slot] = Role::Fixed;
            }
        }
    }

    /// The first-estimate point of every free slot that has one.
    fn take_points(&mut self, points: &LinearizationPoints) {
        let l = &mut *self.layout;
        l.pose_points.clear();
        l.pose_points.extend(
            l.pose_ids
                .ids
                .iter()
                .map(|&id| match points.get(&Key::Pose(id)) {
                    Some(Value::Pose(p)) => Some((*p, Heading::of(p.theta))),
                    _ => None,
                }),
        );
        l.landmark_points.clear();
        l.landmark_points
            .extend(
                l.landmark_ids
                    .ids
                    .iter()
                    .map(|&id| match points.get(&Key::Landmark(id)) {
                        Some(Value::Landmark(x)) => Some(*x),
                        _ => None,
                    }),
            );
    }

    /// Where each of the prior's keys goes in the normal equations.
    fn place_prior(&mut self) {
        let l = &mut *self.layout;
        l.prior_places.clear();
        let mut at = 0;
        for &slot in &l.prior_slots {
            let (offset, dim) = match slot {
                Slot::Pose(p) => (l.ordering.pose_offsets[p], 3),
                Slot::Landmark(s) => (l.ordering.landmark_offsets[s], 2),
            };
            l.prior_places.push((offset, at, dim));
            at += dim;
        }
    }

    /// The states' values in the problem's slots, into `values`.
    pub fn values_into(&self, states: &States, values: &mut Values) {
        values.poses.clear();
        values.poses.extend(states.poses.values());
        values.headings.clear();
        values
            .headings
            .extend(values.poses.iter().map(|p| Heading::of(p.theta)));
        values.landmarks.clear();
        values.landmarks.extend(states.landmarks.values());
    }

    /// Writes `values` back into `states` (whose keys are the problem's slots).
    pub fn write_back(&self, values: &Values, states: &mut States) {
        for (x, v) in states.poses.values_mut().zip(&values.poses) {
            *x = *v;
        }
        for (x, v) in states.landmarks.values_mut().zip(&values.landmarks) {
            *x = *v;
        }
    }

    pub fn ordering(&self) -> &Ordering {
        &self.layout.ordering
    }

    /// Where pose `slot`'s Jacobians are taken: its first estimate, or its value.
    #[inline]
    fn pose_point(&self, slot: usize, v: &Values) -> (Pose2, Heading) {
        self.layout.pose_points[slot].unwrap_or((v.poses[slot], v.headings[slot]))
    }

    #[inline]
    fn landmark_point(&self, slot: usize, v: &Values) -> Vector2<f64> {
        self.layout.landmark_points[slot].unwrap_or(v.landmarks[slot])
    }

    /// `x ⊟ x_lin` of the prior at `v`, into the layout's vector.
    fn prior_delta(&mut self, v: &Values) {
        let Some(prior) = self.prior else { return };
        let l = &mut *self.layout;
        prior.delta_into(
            l.prior_slots.iter().map(|&s| v.value(s)),
            &mut l.prior_delta,
        );
    }

    /// χ² at `v`, in total and by factor kind.
    pub fn chi2(&mut self, v: &Values) -> (f64, Chi2ByKind) {
        let mut by_kind = Chi2ByKind::default();
        for (f, b) in self.factors.iter().zip(&self.layout.bindings) {
            by_kind.add(f.kind(), self.factor_residual(f, b, v).norm_squared());
        }
        if let Some(prior) = self.prior {
            self.prior_delta(v);
            let l = &mut *self.layout;
            by_kind.add(
                FactorKind::Prior,
                prior.chi2(&l.prior_delta, &mut l.prior_residual),
            );
        }
        (by_kind.total(), by_kind)
    }

    /// One factor's whitened residual (its rows at the front of a 3-vector).
    #[inline]
    fn factor_residual(&self, f: &Factor, b: &[usize; 2], v: &Values) -> Vector3<f64> {
        match f {
            Factor::Observation(o) => {
                let r = o.residual(&v.poses[b[0]], v.headings[b[0]], &v.landmarks[b[1]]);
                Vector3::new(r.x, r.y, 0.0)
            }
            Factor::Odometry(o) => o.residual(&v.poses[b[0]], v.headings[b[0]], &v.poses[b[1]]),
            Factor::PosePrior(p) => p.residual(&v.poses[b[0]]),
        }
    }

    /// The normal equations at `v` into `ne`, and the χ² of the residuals they were made
    /// from.
    pub fn linearize(&mut self, v: &Values, ne: &mut NormalEquations) -> (f64, Chi2ByKind) {
        ne.reset(&self.layout.ordering);
        let mut by_kind = Chi2ByKind::default();
        let mut run = PoseRun::default();
        for (f, b) in self.factors.iter().zip(&self.layout.bindings) {
            by_kind.add(f.kind(), self.linearize_factor(f, b, v, ne, &mut run));
        }
        ne.end_run(&mut run);
        if let Some(prior) = self.prior {
            self.prior_delta(v);
            let l = &mut *self.layout;
            by_kind.add(
                FactorKind::Prior,
                prior.chi2(&l.prior_delta, &mut l.prior_residual),
            );
            prior.gradient_into(&l.prior_delta, &mut l.prior_gradient);
            ne.add_prior(&l.prior_places, &prior.hessian, &l.prior_gradient);
        }
        (by_kind.total(), by_kind)
    }

    /// One factor's blocks into `ne`; its `‖r‖²`.
    #[inline]
    fn linearize_factor(
        &self,
        f: &Factor,
        b: &[usize; 2],
        v: &Values,
        ne: &mut NormalEquations,
        run: &mut PoseRun,
    ) -> f64 {
        let o = &self.layout.ordering;
        match f {
            Factor::Observation(obs) => {
                let (p, l) = (b[0], b[1]);
                let r = obs.residual(&v.poses[p], v.headings[p], &v.landmarks[l]);
                let (po, lo) = (o.pose_offsets[p], o.landmark_offsets[l]);
                if po.is_some() || lo.is_some() {
                    let (at, heading) = self.pose_point(p, v);
                    let (jp, jl) = obs.jacobians(&at, heading, &self.landmark_point(l, v));
                    ne.add_observation(run, po, lo, (&jp, &jl, &r));
                }
                r.norm_squared()
            }
            Factor::Odometry(odo) => {
                let (a, c) = (b[0], b[1]);
                let r = odo.residual(&v.poses[a], v.headings[a], &v.poses[c]);
                let offsets = (o.pose_offsets[a], o.pose_offsets[c]);
                if offsets.0.is_some() || offsets.1.is_some() {
                    let ((at, heading), (to, _)) = (self.pose_point(a, v), self.pose_point(c, v));
                    let (ja, jb) = odo.jacobians(&at, heading, &to);
                    ne.add_pose_pair(offsets, (&ja, &jb, &r));
                }
                r.norm_squared()
            }
            Factor::PosePrior(prior) => {
                let r = prior.residual(&v.poses[b[0]]);
                let j = prior.jacobian();
                ne.add_pose_pair((o.pose_offsets[b[0]], None), (&j, &j, &r));
                r.norm_squared()
            }
        }
    }

    /// `out = v ⊞ δ` over the free states (`δ` in the normal equations' order).
    pub fn retract(&self, v: &Values, delta: &[f64], out: &mut Values) {
        out.clone_from(v);
        let o = &self.layout.ordering;
        for (p, offset) in o.pose_offsets.iter().enumerate() {
            if let Some(i) = *offset {
                out.poses[p] =
                    v.poses[p].boxplus(&Vector3::new(delta[i], delta[i + 1], delta[i + 2]));
                out.headings[p] = Heading::of(out.poses[p].theta);
            }
        }
        for (l, offset) in o.landmark_offsets.iter().enumerate() {
            if let Some(i) = *offset {
                out.landmarks[l] = v.landmarks[l] + Vector2::new(delta[i], delta[i + 1]);
            }
        }
    }

    /// The norm of the free states' values (for the step tolerance).
    pub fn state_norm(&self, v: &Values) -> f64 {
        let o = &self.layout.ordering;
        let poses = o
            .pose_offsets
            .iter()
            .zip(&v.poses)
            .filter(|(o, _)| o.is_some());
        let landmarks = o
            .landmark_offsets
            .iter()
            .zip(&v.landmarks)
            .filter(|(o, _)| o.is_some());
        let sum: f64 = poses
            .map(|(_, p)| p.to_vector().norm_squared())
            .sum::<f64>()
            + landmarks.map(|(_, l)| l.norm_squared()).sum::<f64>();
        sum.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::SensorModel;
    use crate::solver::factor::{
        diagonal_sqrt_info, ObservationFactor, OdometryFactor, SquareRootWorkspace,
    };
    use nalgebra::{DMatrix, Matrix2};

    fn states() -> States {
        let mut s = States::default();
        for k in 0..3 {
            s.poses
                .insert(10 + k, Pose2::new(k as f64, 0.3 * k as f64, 0.2 * k as f64));
        }
        for j in 0..4 {
            s.landmarks
                .insert(j, Vector2::new(1.0 + j as f64, 2.0 - 0.5 * j as f64));
        }
        s
    }

    fn factors() -> Vec<Factor> {
        let mut f = vec![Factor::Odometry(OdometryFactor {
            from: 10,
            to: 11,
            z: Vector3::new(1.0, 0.2, 0.1),
            sqrt_info: diagonal_sqrt_info([0.1, 0.1, 0.05]),
        })];
        for (p, l) in [
            (10, 0),
            (10, 1),
            (11, 1),
            (11, 2),
            (12, 2),
            (12, 3),
            (10, 3),
        ] {
            f.push(Factor::Observation(ObservationFactor {
                pose: p,
                landmark: l,
                z: Vector2::new(0.5, -0.25),
                sqrt_info: Matrix2::new(10.0, 1.0, 0.0, 12.0),
                model: SensorModel::RangeBearing,
            }));
        }
        f
    }

    /// A prior over pose 11 and landmark 2, linearised away from their values.
    fn prior(s: &States) -> LinearPrior {
        let keys = [Key::Pose(11), Key::Landmark(2)];
        let x_lin = [
            Value::Pose(s.pose(11).boxplus(&Vector3::new(0.1, 0.0, 0.05))),
            Value::Landmark(s.landmark(2)),
        ];
        let a = DMatrix::from_fn(5, 5, |i, j| {
            if i == j {
                3.0
            } else {
                0.1 * (i + 2 * j) as f64
            }
        });
        let h = a.transpose() * &a;
        let g = &h * DVector::from_fn(5, |i, _| 0.1 * i as f64);
        let mut p = LinearPrior::default();
        assert!(p.set_from_information(
            &keys,
            x_lin.into_iter(),
            &h,
            &g,
            &mut SquareRootWorkspace::default()
        ));
        p
    }

    #[test]
    fn the_compiled_system_is_the_sum_of_the_factors_own_linearisations() {
        let (s, f) = (states(), factors());
        let prior = prior(&s);
        let mut points = LinearizationPoints::new();
        points.extend(prior.keys.iter().copied().zip(prior.x_lin.iter().copied()));
        let fixed = [Key::Pose(12)];
        let mut layout = Layout::default();
        let mut problem = Problem::compile(
            FactorList::new(&f),
            Some(&prior),
            &s,
            (&fixed, &points),
            true,
            &mut layout,
        );
        let mut values = Values::default();
        problem.values_into(&s, &mut values);
        let mut ne = NormalEquations::default();
        let (chi2, by_kind) = problem.linearize(&values, &mut ne);
        assert_eq!(problem.chi2(&values), (chi2, by_kind));
        // The landmark the prior couples is in the reduced part, the fixed pose nowhere.
        let o = problem.ordering();
        assert!(o.landmark_offsets[2].unwrap() < o.reduced_dim && o.pose_offsets[2].is_none());
        assert!(o.landmark_offsets[0].unwrap() >= o.reduced_dim);
        // The same system from each factor's Jacobians at its points, and the prior's H.
        let layout_offset = |k: Key| problem.layout.offset(k);
        let (mut h, mut g, mut total) = (DMatrix::zeros(o.dim, o.dim), DVector::zeros(o.dim), 0.0);
        let value = |k: Key| s.value(k).unwrap();
        let point = |k: Key| s.jacobian_point(k, &points).unwrap();
        for factor in &f {
            let lin = factor.linearize(value, point);
            total += lin.residual.norm_squared();
            let r = lin.residual.rows(0, lin.rows);
            for (ka, ja) in lin.jacobians.iter().flatten() {
                let Some(oa) = layout_offset(*ka) else {
                    continue;
                };
                let ja = ja.view((0, 0), (lin.rows, ka.dim()));
                let mut gv = g.rows_mut(oa, ka.dim());
                gv += ja.transpose() * r;
                for (kb, jb) in lin.jacobians.iter().flatten() {
                    let Some(ob) = layout_offset(*kb) else {
                        continue;
                    };
                    let mut hv = h.view_mut((oa, ob), (ka.dim(), kb.dim()));
                    hv += ja.transpose() * jb.view((0, 0), (lin.rows, kb.dim()));
                }
            }
        }
        let mut delta = DVector::zeros(0);
        prior.delta_into(prior.keys.iter().map(|&k| value(k)), &mut delta);
        let mut gp = DVector::zeros(0);
        prior.gradient_into(&delta, &mut gp);
        let (p11, l2) = (
            layout_offset(Key::Pose(11)).unwrap(),
            layout_offset(Key::Landmark(2)).unwrap(),
        );
        let idx = [p11, p11 + 1, p11 + 2, l2, l2 + 1];
        for (i, &a) in idx.iter().enumerate() {
            g[a] += gp[i];
            for (j, &b) in idx.iter().enumerate() {
                h[(a, b)] += prior.hessian[(i, j)];
            }
        }
        let mut residual = DVector::zeros(0);
        total += prior.chi2(&delta, &mut residual);
        assert!((ne.to_dense() - &h).amax() < 1e-9 * h.amax());
        assert!((ne.gradient() - &g).amax() < 1e-9 * g.amax());
        assert!((chi2 - total).abs() < 1e-9 * total);
    }

    #[test]
    fn a_step_moves_only_the_free_states() {
        let (s, f) = (states(), factors());
        let fixed = [Key::Pose(10), Key::Landmark(3)];
        let mut layout = Layout::default();
        let none = LinearizationPoints::new();
        let problem = Problem::compile(
            FactorList::new(&f),
            None,
            &s,
            (&fixed, &none),
            true,
            &mut layout,
        );
        let mut values = Values::default();
        problem.values_into(&s, &mut values);
        let delta = vec![0.1; problem.ordering().dim];
        let mut moved = Values::default();
        problem.retract(&values, &delta, &mut moved);
        let mut out = s.clone();
        problem.write_back(&moved, &mut out);
        assert_eq!(out.pose(10), s.pose(10));
        assert_eq!(out.landmark(3), s.landmark(3));
        assert!((out.pose(11).x - s.pose(11).x - 0.1).abs() < 1e-12);
        assert!((out.landmark(0).y - s.landmark(0).y - 0.1).abs() < 1e-12);
        assert_eq!(moved.headings[1], Heading::of(moved.poses[1].theta));
    }
}
