//! The prior of a window that keeps its map, in covariance form.
//!
//! A window that keeps its landmarks marginalises only poses. The prior left behind then
//! spans every landmark that a marginalised pose observed: the map, correlated the way
//! EKF-SLAM correlates it. Held as information, solving the window with it would cost a
//! dense factorisation over the whole map at every step. Held as a Gaussian in covariance
//! form over its keys `A`,
//!
//! ```text
//! δ = x ⊟ x_lin ~ N(m, Σ)        (x_lin: each key's first estimate, kept for FEJ)
//! ```
//!
//! the window needs only the marginal over the keys `K` it touches (the landmarks its poses
//! observe, the oldest pose), `N(m_K, Σ_KK)`: the rest `U` of the map enters the window's
//! problem through nothing else, so eliminating it is exact and costs a `|K|`-sized
//! factorisation. After the solve the map follows the window by conditioning,
//! `δ_U = m_U + Σ_UK Σ_KK⁻¹ (δ_K − m_K)` ([`MapPrior::condition`]).
//!
//! Marginalising the oldest pose `p₀` with the factors `F` that touch it, linearised as
//! `r(δ) = c + J_A δ_A + J_B δ_B` (`B`: the keys of `F` not yet in the prior — `p₀` itself
//! unless odometry put it there, the next pose, landmarks first seen from `p₀`), splits the
//! joint Gaussian into two exact parts ([`MapPrior::absorb`]):
//!
//! ```text
//! A | F:  the residual projected onto the left null space of J_B, Q₂ᵀ(c + J_A δ_A), is an
//!         ordinary Kalman update of N(m, Σ) (B drops out of it);
//! B | A:  δ_B = −H_BB⁻¹ J_Bᵀ (c + J_A δ_A) + w,  w ~ N(0, H_BB⁻¹),  H_BB = J_BᵀJ_B,
//! ```
//!
//! which appends `B` to the Gaussian; `p₀` is then marginalised by dropping its rows, as is
//! any landmark the map budget retires ([`MapPrior::remove`]). Every step costs `O(|A|²)`.
//! With first-estimate Jacobians, every factor touching a key of the prior is linearised at
//! the key's `x_lin`; without them the prior is re-centred at the current estimate first
//! (an exact change of variables here, since `⊟` is a subtraction) and every Jacobian is
//! taken at the current estimate.
//!
//! A state that `F` and the prior leave partly undetermined (a pose that sees a single
//! mapped landmark and no odometry) has no covariance. Such a marginalisation keeps the
//! exact update of `A` and appends only what `F` determines: the observations of landmarks
//! first seen from that pose are not carried into the prior (those landmarks stay in the
//! window and join the prior with their next observer).

use crate::solver::{Factor, Key, LinearPrior, LinearizationPoints, States};
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use std::collections::{BTreeSet, HashMap};

/// Eigenvalues of a projection above this are taken as 1, below it as 0.
const PROJECTION_SPLIT: f64 = 0.5;

/// The Gaussian over the marginalised past: keys, their first estimates, mean and covariance
/// of `δ = x ⊟ x_lin`.
#[derive(Debug, Clone, Default)]
pub struct MapPrior {
    keys: Vec<Key>,
    /// Each key's offset in `mean` and `cov`.
    offsets: HashMap<Key, usize>,
    /// Each key's first estimate `x_lin`.
    x_lin: LinearizationPoints,
    mean: DVector<f64>,
    cov: DMatrix<f64>,
}

/// One factor linearised: residual rows and a Jacobian block per key.
struct Rows {
    residual: DVector<f64>,
    jacobians: Vec<(Key, DMatrix<f64>)>,
}

impl MapPrior {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    pub fn contains(&self, key: Key) -> bool {
        self.offsets.contains_key(&key)
    }

    pub fn keys(&self) -> &[Key] {
        &self.keys
    }

    /// The keys' first estimates, where every factor touching them is linearised (FEJ).
    pub fn points(&self) -> &LinearizationPoints {
        &self.x_lin
    }

    fn range(&self, key: Key) -> std::ops::Range<usize> {
        let o = self.offsets[&key];
        o..o + key.dim()
    }

    fn x_lin_of(&self, key: Key) -> &DVector<f64> {
        &self.x_lin[&key]
    }

    /// Offsets (into `mean` and `cov`) of every dimension of `keys`, in order.
    fn indices(&self, keys: &[Key]) -> Vec<usize> {
        keys.iter().flat_map(|&k| self.range(k)).collect()
    }

    /// `x ⊟ x_lin` of `key` at `states`.
    fn delta(&self, states: &States, key: Key) -> DVector<f64> {
        states.difference(key, self.x_lin_of(key))
    }

    /// Moves every key's linearisation point to its current value (the Gaussian itself is
    /// unchanged: the mean moves by the same offset). Without FEJ, priors are linearised at
    /// the current estimate.
    fn recenter(&mut self, states: &States) {
        for &k in &self.keys {
            let x_lin = self.x_lin.get_mut(&k).expect("a point per key");
            let d = states.difference(k, x_lin);
            let o = self.offsets[&k];
            for (j, v) in d.iter().enumerate() {
                self.mean[o + j] -= v;
            }
            *x_lin = states.value(k);
        }
    }

    /// Marginalises `remove` (a pose) with `factors`, every factor that touches it, at
    /// `states`: the prior is updated with their information and extended by the states they
    /// connect to, then `remove` is dropped. With `fej`, factors are linearised at the
    /// first estimates of the prior's keys.
    pub fn absorb(&mut self, states: &States, factors: &[&Factor], remove: Key, fej: bool) {
        if !fej {
            self.recenter(states);
        }
        let mut rows = self.linearise(states, factors);
        let mut b_keys = self.new_keys(&rows);
        if !self.determined(&rows, &b_keys) {
            // Observations of landmarks new to the prior cannot be placed: keep the update
            // of what is known and leave those landmarks to their next observer.
            rows.retain(|r| {
                !r.jacobians
                    .iter()
                    .any(|(k, _)| matches!(k, Key::Landmark(_)) && !self.contains(*k))
            });
            b_keys = self.new_keys(&rows);
        }
        self.update(states, &rows, &b_keys);
        self.remove(&[remove].into_iter().collect());
    }

    /// Residual rows of `factors`: residuals at `states`, Jacobians at the prior's first
    /// estimates for its keys (the current values after [`Self::recenter`]).
    fn linearise(&self, states: &States, factors: &[&Factor]) -> Vec<Rows> {
        let points = self.points();
        factors
            .iter()
            .map(|f| {
                let keys = f.keys();
                let js = states.restricted(&keys).with_points(points);
                let lin = f.linearize_at(states, &js);
                Rows {
                    residual: lin.residual,
                    jacobians: lin.jacobians,
                }
            })
            .collect()
    }

    /// The keys of `rows` not in the prior, in first-seen order.
    fn new_keys(&self, rows: &[Rows]) -> Vec<Key> {
        let mut seen = BTreeSet::new();
        let mut out = Vec::new();
        for r in rows {
            for (k, _) in &r.jacobians {
                if !self.contains(*k) && seen.insert(*k) {
                    out.push(*k);
                }
            }
        }
        out
    }

    /// Stacks `rows` into `(c, J_A, J_B)`: `c` the residual at `δ = 0` (the residual at the
    /// current values minus `J_A δ_A`), `J_A` over the prior keys in `a_keys`, `J_B` over
    /// `b_keys`.
    fn stack(
        &self,
        states: &States,
        rows: &[Rows],
        a_keys: &[Key],
        b_keys: &[Key],
    ) -> (DVector<f64>, DMatrix<f64>, DMatrix<f64>) {
        let column = |keys: &[Key]| {
            let mut at = HashMap::new();
            let mut n = 0;
            for &k in keys {
                at.insert(k, n);
                n += k.dim();
            }
            (at, n)
        };
        let (a_at, na) = column(a_keys);
        let (b_at, nb) = column(b_keys);
        let m: usize = rows.iter().map(|r| r.residual.len()).sum();
        let mut c = DVector::zeros(m);
        let mut ja = DMatrix::zeros(m, na);
        let mut jb = DMatrix::zeros(m, nb);
        let mut row = 0;
        for r in rows {
            let n = r.residual.len();
            c.rows_mut(row, n).copy_from(&r.residual);
            for (k, j) in &r.jacobians {
                if let Some(&o) = a_at.get(k) {
                    ja.view_mut((row, o), (n, k.dim())).copy_from(j);
                    let shift = j * self.delta(states, *k);
                    let mut rows_c = c.rows_mut(row, n);
                    rows_c -= shift;
                } else if let Some(&o) = b_at.get(k) {
                    jb.view_mut((row, o), (n, k.dim())).copy_from(j);
                }
            }
            row += n;
        }
        (c, ja, jb)
    }

    /// Whether `rows` determine every key in `b_keys` (`H_BB = J_BᵀJ_B` invertible).
    fn determined(&self, rows: &[Rows], b_keys: &[Key]) -> bool {
        if b_keys.is_empty() {
            return true;
        }
        let (_, _, jb) = self.stack(&States::default(), rows, &[], b_keys);
        let eig = SymmetricEigen::new(jb.transpose() * &jb);
        let max = eig.eigenvalues.amax();
        max > 0.0 && eig.eigenvalues.min() > 1e-12 * max
    }

    /// The exact posterior of the prior's keys and the new keys given `rows`.
    fn update(&mut self, states: &States, rows: &[Rows], b_keys: &[Key]) {
        // The prior keys the rows touch, in the prior's order.
        let touched: BTreeSet<Key> = rows
            .iter()
            .flat_map(|r| r.jacobians.iter().map(|(k, _)| *k))
            .filter(|k| self.contains(*k))
            .collect();
        let a_keys: Vec<Key> = self
            .keys
            .iter()
            .copied()
            .filter(|k| touched.contains(k))
            .collect();
        let (c, ja, jb) = self.stack(states, rows, &a_keys, b_keys);
        let m = c.len();
        if m == 0 {
            // Nothing measured (a pose that saw nothing, without odometry): nothing to absorb.
            return;
        }
        let nb = jb.ncols();
        // H_BB⁻¹ and the projection onto the left null space of J_B.
        let hbb_inv = if nb > 0 {
            let h = jb.transpose() * &jb;
            match h.cholesky() {
                Some(ch) => Some(ch.inverse()),
                None => return,
            }
        } else {
            None
        };
        let projection = match &hbb_inv {
            Some(inv) => DMatrix::identity(m, m) - &jb * inv * jb.transpose(),
            None => DMatrix::identity(m, m),
        };
        let eig = SymmetricEigen::new(0.5 * (&projection + projection.transpose()));
        let null: Vec<usize> = (0..m)
            .filter(|&i| eig.eigenvalues[i] > PROJECTION_SPLIT)
            .collect();

        // A | F: a Kalman update with the projected rows.
        let cols = self.indices(&a_keys);
        if !null.is_empty() && !cols.is_empty() {
            let q2 = DMatrix::from_fn(m, null.len(), |i, j| eig.eigenvectors[(i, null[j])]);
            let jp = q2.transpose() * &ja; // r' × |cols|
            let cp = q2.transpose() * &c;
            let n = self.dim();
            let sigma_nc = DMatrix::from_fn(n, cols.len(), |i, j| self.cov[(i, cols[j])]);
            let w = &sigma_nc * jp.transpose(); // n × r'
            let w_c = DMatrix::from_fn(cols.len(), w.ncols(), |i, j| w[(cols[i], j)]);
            let s = DMatrix::identity(jp.nrows(), jp.nrows()) + &jp * w_c;
            if let Some(ch) = s.cholesky() {
                let m_c = DVector::from_iterator(cols.len(), cols.iter().map(|&i| self.mean[i]));
                let innovation = -(cp + &jp * m_c);
                self.mean += &w * ch.solve(&innovation);
                let ws = ch.solve(&w.transpose()); // S⁻¹ Wᵀ
                self.cov -= &w * ws;
                self.cov = 0.5 * (&self.cov + self.cov.transpose());
            }
        }

        // B | A: append the new keys.
        let Some(hbb_inv) = hbb_inv else {
            return;
        };
        let n = self.dim();
        let g_cols = -(&hbb_inv * jb.transpose() * &ja); // nb × |cols|
        let g0 = -(&hbb_inv * jb.transpose() * &c);
        let m_c = DVector::from_iterator(cols.len(), cols.iter().map(|&i| self.mean[i]));
        let mean_b = &g_cols * m_c + g0;
        let sigma_cn = DMatrix::from_fn(cols.len(), n, |i, j| self.cov[(cols[i], j)]);
        let cov_ba = &g_cols * &sigma_cn; // nb × n
        let cov_ba_c = DMatrix::from_fn(nb, cols.len(), |i, j| cov_ba[(i, cols[j])]);
        let cov_bb = &cov_ba_c * g_cols.transpose() + &hbb_inv;
        let mut cov = DMatrix::zeros(n + nb, n + nb);
        cov.view_mut((0, 0), (n, n)).copy_from(&self.cov);
        cov.view_mut((n, 0), (nb, n)).copy_from(&cov_ba);
        cov.view_mut((0, n), (n, nb)).copy_from(&cov_ba.transpose());
        cov.view_mut((n, n), (nb, nb))
            .copy_from(&(0.5 * (&cov_bb + cov_bb.transpose())));
        let mut mean = DVector::zeros(n + nb);
        mean.rows_mut(0, n).copy_from(&self.mean);
        mean.rows_mut(n, nb).copy_from(&mean_b);
        let mut o = n;
        for &k in b_keys {
            self.offsets.insert(k, o);
            self.keys.push(k);
            self.x_lin.insert(k, states.value(k));
            o += k.dim();
        }
        self.mean = mean;
        self.cov = cov;
    }

    /// Marginalises `keys` out of the prior: their rows and columns are dropped (the
    /// Gaussian's marginal over the rest is exact, so their information about the rest is
    /// kept).
    pub fn remove(&mut self, keys: &BTreeSet<Key>) {
        if !keys.iter().any(|k| self.contains(*k)) {
            return;
        }
        let kept: Vec<usize> = (0..self.keys.len())
            .filter(|&i| !keys.contains(&self.keys[i]))
            .collect();
        let kept_keys: Vec<Key> = kept.iter().map(|&i| self.keys[i]).collect();
        let idx = self.indices(&kept_keys);
        self.mean = DVector::from_iterator(idx.len(), idx.iter().map(|&i| self.mean[i]));
        self.cov = DMatrix::from_fn(idx.len(), idx.len(), |i, j| self.cov[(idx[i], idx[j])]);
        self.x_lin.retain(|k, _| !keys.contains(k));
        self.keys = kept_keys;
        self.offsets.clear();
        let mut o = 0;
        for &k in &self.keys {
            self.offsets.insert(k, o);
            o += k.dim();
        }
    }

    /// The marginal of the prior over `keys` as a linear factor `r = J (δ − m_K)`,
    /// `JᵀJ = Σ_KK⁻¹`; `None` if `keys` is empty or `Σ_KK` is not positive definite. Its
    /// first-estimate points are made in the storage of `old`'s (a marginal this one
    /// replaces), where they have the same sizes.
    pub fn marginal(&self, keys: &[Key], old: Option<LinearPrior>) -> Option<LinearPrior> {
        if keys.is_empty() {
            return None;
        }
        let idx = self.indices(keys);
        let s = DMatrix::from_fn(idx.len(), idx.len(), |i, j| self.cov[(idx[i], idx[j])]);
        let l = s.cholesky()?.l();
        let jacobian = l.solve_lower_triangular(&DMatrix::identity(idx.len(), idx.len()))?;
        let m = DVector::from_iterator(idx.len(), idx.iter().map(|&i| self.mean[i]));
        let r0 = -(&jacobian * m);
        // The old points by size: a pose's, a landmark's.
        let (mut poses, mut landmarks): (Vec<_>, Vec<_>) = old
            .map(|p| p.x_lin)
            .unwrap_or_default()
            .into_iter()
            .partition(|x| x.len() == 3);
        let x_lin = keys
            .iter()
            .map(|&k| {
                let x = self.x_lin_of(k);
                let spare = match k {
                    Key::Pose(_) => poses.pop(),
                    Key::Landmark(_) => landmarks.pop(),
                };
                match spare {
                    Some(mut s) if s.len() == x.len() => {
                        s.copy_from(x);
                        s
                    }
                    _ => x.clone(),
                }
            })
            .collect();
        Some(
            LinearPrior {
                keys: keys.to_vec(),
                x_lin,
                jacobian,
                r0,
                information: None,
            }
            .with_information(),
        )
    }

    /// Sets the prior's keys outside `known` to their mean given the current values of
    /// `known`: `δ_U = m_U + Σ_UK Σ_KK⁻¹ (δ_K − m_K)`. The window's solve moves `known`;
    /// the rest of the map follows through its correlations.
    pub fn condition(&self, known: &[Key], states: &mut States) {
        let rest: Vec<Key> = {
            let k: BTreeSet<Key> = known.iter().copied().collect();
            self.keys
                .iter()
                .copied()
                .filter(|x| !k.contains(x))
                .collect()
        };
        if rest.is_empty() {
            return;
        }
        let v = if known.is_empty() {
            DVector::zeros(0)
        } else {
            let idx = self.indices(known);
            let s = DMatrix::from_fn(idx.len(), idx.len(), |i, j| self.cov[(idx[i], idx[j])]);
            let Some(ch) = s.cholesky() else {
                return;
            };
            let mut d = DVector::zeros(idx.len());
            let mut o = 0;
            for &k in known {
                let mut dk = [0.0; 3];
                let dk = &mut dk[..k.dim()];
                states.difference_into(k, self.x_lin_of(k), dk);
                for (j, x) in dk.iter().enumerate() {
                    d[o + j] = x - self.mean[idx[o + j]];
                }
                o += k.dim();
            }
            ch.solve(&d)
        };
        let kidx = if known.is_empty() {
            Vec::new()
        } else {
            self.indices(known)
        };
        for &u in &rest {
            let r = self.range(u);
            let mut delta = [0.0; 3];
            for (a, i) in r.clone().enumerate() {
                delta[a] = self.mean[i];
                delta[a] += kidx
                    .iter()
                    .zip(v.iter())
                    .map(|(&j, x)| self.cov[(i, j)] * x)
                    .sum::<f64>();
            }
            states.set_value(u, self.x_lin_of(u));
            states.retract(u, &delta[..r.len()]);
        }
    }

    /// Covariances of the prior's keys outside `known` after the window's solve, which knows
    /// `known` with covariance `p_known`: `Σ_UU − Σ_UK Σ_KK⁻¹ Σ_KU + T P_K Tᵀ`,
    /// `T = Σ_UK Σ_KK⁻¹`. Blocks per key of `of`.
    pub fn posterior_blocks(
        &self,
        known: &[Key],
        p_known: &DMatrix<f64>,
        of: &[Key],
    ) -> Option<Vec<DMatrix<f64>>> {
        let kidx = self.indices(known);
        let chol = if kidx.is_empty() {
            None
        } else {
            let s = DMatrix::from_fn(kidx.len(), kidx.len(), |i, j| self.cov[(kidx[i], kidx[j])]);
            Some(s.cholesky()?)
        };
        of.iter()
            .map(|&u| {
                let r: Vec<usize> = self.range(u).collect();
                let suu = DMatrix::from_fn(r.len(), r.len(), |i, j| self.cov[(r[i], r[j])]);
                let Some(ch) = &chol else {
                    return Some(suu);
                };
                let sku = DMatrix::from_fn(kidx.len(), r.len(), |i, j| self.cov[(kidx[i], r[j])]);
                let t = ch.solve(&sku); // Σ_KK⁻¹ Σ_KU
                let out = suu - sku.transpose() * &t + t.transpose() * p_known * &t;
                Some(0.5 * (&out + out.transpose()))
            })
            .collect()
    }

    /// The prior's information matrix and gradient at `δ = 0` over its keys (for tests:
    /// compared with the Schur complement of the information form).
    #[cfg(test)]
    pub fn information(&self) -> Option<(DMatrix<f64>, DVector<f64>)> {
        let inv = self.cov.clone().try_inverse()?;
        let g = -(&inv * &self.mean);
        Some((0.5 * (&inv + inv.transpose()), g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Pose2, SensorModel};
    use crate::solver::{marginalize_fej, ObservationFactor, OdometryFactor, PosePriorFactor};
    use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

    /// Three poses in a row with odometry, each observing some of five landmarks, the first
    /// anchored by a gauge; values perturbed off the measurements.
    fn problem() -> (States, Vec<Factor>) {
        let mut s = States::default();
        let truth = |k: usize| Pose2::new(k as f64, 0.2 * k as f64, 0.1 * k as f64);
        let lm = |j: usize| Vector2::new(j as f64 * 0.7, 1.5 - 0.2 * j as f64);
        for k in 0..3 {
            s.poses.insert(
                k,
                truth(k).boxplus(&Vector3::new(0.02, -0.01, 0.01 * k as f64)),
            );
        }
        for j in 0..5 {
            s.landmarks
                .insert(j, lm(j) + Vector2::new(0.03, 0.02 * j as f64));
        }
        let mut f = vec![Factor::PosePrior(PosePriorFactor {
            pose: 0,
            mean: truth(0),
            sqrt_info: Matrix3::identity() * 100.0,
        })];
        for k in 0..2 {
            f.push(Factor::Odometry(OdometryFactor {
                from: k,
                to: k + 1,
                z: truth(k).between(&truth(k + 1)),
                sqrt_info: Matrix3::new(20.0, 2.0, 0.0, 0.0, 30.0, 1.0, 0.0, 0.0, 50.0),
            }));
        }
        for (k, js) in [(0, vec![0, 1, 2]), (1, vec![1, 2, 3]), (2, vec![2, 3, 4])] {
            for j in js {
                f.push(Factor::Observation(ObservationFactor {
                    pose: k,
                    landmark: j,
                    z: SensorModel::Xy.measure(&truth(k), &lm(j)),
                    sqrt_info: Matrix2::new(20.0, 1.0, 0.0, 15.0),
                    model: SensorModel::Xy,
                }));
            }
        }
        (s, f)
    }

    fn touching(factors: &[Factor], key: Key) -> Vec<&Factor> {
        factors.iter().filter(|f| f.touches(key)).collect()
    }

    /// The information-form Schur complement of the same marginalisation.
    fn dense(states: &States, factors: &[&Factor], remove: Key, keep: &[Key]) -> DMatrix<f64> {
        let p = marginalize_fej(
            states,
            factors,
            &[remove].into_iter().collect(),
            &LinearizationPoints::new(),
        )
        .unwrap();
        // Reorder the prior's keys as `keep`.
        let h = p.jacobian.transpose() * &p.jacobian;
        let mut at = HashMap::new();
        let mut o = 0;
        for k in &p.keys {
            at.insert(*k, o);
            o += k.dim();
        }
        let idx: Vec<usize> = keep.iter().flat_map(|k| at[k]..at[k] + k.dim()).collect();
        DMatrix::from_fn(idx.len(), idx.len(), |i, j| h[(idx[i], idx[j])])
    }

    #[test]
    fn absorbing_a_pose_gives_the_information_of_the_schur_complement() {
        let (s, f) = problem();
        let f0 = touching(&f, Key::Pose(0));
        let mut prior = MapPrior::default();
        prior.absorb(&s, &f0, Key::Pose(0), true);
        let keys = prior.keys().to_vec();
        assert!(!keys.contains(&Key::Pose(0)));
        assert!(keys.contains(&Key::Pose(1)) && keys.contains(&Key::Landmark(2)));
        let (h, _) = prior.information().unwrap();
        let expected = dense(&s, &f0, Key::Pose(0), &keys);
        let scale = expected.amax();
        assert!((&h - &expected).amax() < 1e-9 * scale, "{h}\n{expected}");
    }

    #[test]
    fn a_second_pose_updates_the_prior_as_the_joint_schur_complement_does() {
        // Marginalising pose 0, then pose 1 into the covariance-form prior, equals the
        // information-form marginalisation of both at once (a linear-Gaussian identity at
        // one linearisation point: no estimate moves in between).
        let (s, f) = problem();
        let mut prior = MapPrior::default();
        prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true);
        let f1: Vec<&Factor> = f
            .iter()
            .filter(|x| x.touches(Key::Pose(1)) && !x.touches(Key::Pose(0)))
            .collect();
        prior.absorb(&s, &f1, Key::Pose(1), true);
        let keys = prior.keys().to_vec();
        let both: Vec<&Factor> = f
            .iter()
            .filter(|x| x.touches(Key::Pose(0)) || x.touches(Key::Pose(1)))
            .collect();
        let p = marginalize_fej(
            &s,
            &both,
            &[Key::Pose(0), Key::Pose(1)].into_iter().collect(),
            &LinearizationPoints::new(),
        )
        .unwrap();
        let mut at = HashMap::new();
        let mut o = 0;
        for k in &p.keys {
            at.insert(*k, o);
            o += k.dim();
        }
        let idx: Vec<usize> = keys.iter().flat_map(|k| at[k]..at[k] + k.dim()).collect();
        let hd = p.jacobian.transpose() * &p.jacobian;
        let gd = p.jacobian.transpose() * &p.r0;
        let expected = DMatrix::from_fn(idx.len(), idx.len(), |i, j| hd[(idx[i], idx[j])]);
        let expected_g = DVector::from_iterator(idx.len(), idx.iter().map(|&i| gd[i]));
        let (h, g) = prior.information().unwrap();
        assert!(
            (&h - &expected).amax() < 1e-9 * expected.amax(),
            "{h}\n{expected}"
        );
        // Gradients at the current values: the info form's is Jᵀr₀ + JᵀJ δ at δ = 0.
        assert!((&g - &expected_g).amax() < 1e-7 * expected_g.amax().max(1.0));
    }

    #[test]
    fn removing_a_landmark_is_the_dense_schur_complement() {
        let (s, f) = problem();
        let mut prior = MapPrior::default();
        prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true);
        let (h, g) = prior.information().unwrap();
        let keys = prior.keys().to_vec();
        let gone = Key::Landmark(1);
        prior.remove(&[gone].into_iter().collect());
        let (h2, g2) = prior.information().unwrap();
        // Schur complement of `gone` in (h, g).
        let mut at = HashMap::new();
        let mut o = 0;
        for k in &keys {
            at.insert(*k, o);
            o += k.dim();
        }
        let m: Vec<usize> = (at[&gone]..at[&gone] + 2).collect();
        let r: Vec<usize> = keys
            .iter()
            .filter(|&&k| k != gone)
            .flat_map(|k| at[k]..at[k] + k.dim())
            .collect();
        let sub =
            |a: &[usize], b: &[usize]| DMatrix::from_fn(a.len(), b.len(), |i, j| h[(a[i], b[j])]);
        let hmm_inv = sub(&m, &m).try_inverse().unwrap();
        let schur = sub(&r, &r) - sub(&r, &m) * &hmm_inv * sub(&m, &r);
        let gm = DVector::from_iterator(2, m.iter().map(|&i| g[i]));
        let gr = DVector::from_iterator(r.len(), r.iter().map(|&i| g[i]));
        let gs = gr - sub(&r, &m) * &hmm_inv * gm;
        assert!((&h2 - &schur).amax() < 1e-9 * schur.amax());
        assert!((&g2 - &gs).amax() < 1e-9 * gs.amax().max(1.0));
        assert!(!prior.contains(gone));
    }

    #[test]
    fn the_marginal_and_the_conditional_mean_agree_with_the_joint() {
        let (mut s, f) = problem();
        let mut prior = MapPrior::default();
        prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true);
        // The marginal over two keys reproduces their block of the covariance.
        let known = [Key::Pose(1), Key::Landmark(2)];
        let lp = prior.marginal(&known, None).unwrap();
        let info = lp.jacobian.transpose() * &lp.jacobian;
        let idx = prior.indices(&known);
        let block = DMatrix::from_fn(idx.len(), idx.len(), |i, j| prior.cov[(idx[i], idx[j])]);
        assert!((info * &block - DMatrix::identity(5, 5)).amax() < 1e-9);
        // Moving the known keys moves the others by the regression on them: the joint's
        // minimum over the rest, which the information form gives as −H_UU⁻¹ (g_U + H_UK δ_K).
        s.retract(Key::Pose(1), &[0.01, -0.02, 0.005]);
        s.retract(Key::Landmark(2), &[0.03, 0.01]);
        let before = s.clone();
        prior.condition(&known, &mut s);
        let (h, g) = prior.information().unwrap();
        let rest: Vec<Key> = prior
            .keys()
            .iter()
            .copied()
            .filter(|k| !known.contains(k))
            .collect();
        let ui = prior.indices(&rest);
        let dk = DVector::from_iterator(
            idx.len(),
            known
                .iter()
                .flat_map(|&k| prior.delta(&before, k).iter().copied().collect::<Vec<_>>()),
        );
        let huu = DMatrix::from_fn(ui.len(), ui.len(), |i, j| h[(ui[i], ui[j])]);
        let huk = DMatrix::from_fn(ui.len(), idx.len(), |i, j| h[(ui[i], idx[j])]);
        let gu = DVector::from_iterator(ui.len(), ui.iter().map(|&i| g[i]));
        let du = -huu.try_inverse().unwrap() * (gu + huk * dk);
        let got = DVector::from_iterator(
            ui.len(),
            rest.iter()
                .flat_map(|&k| prior.delta(&s, k).iter().copied().collect::<Vec<_>>()),
        );
        assert!((got - du).amax() < 1e-9);
    }
}
