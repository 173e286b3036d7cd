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
//! observe, the oldest pose), `N(m_K, Σ_KK)` ([`MapPrior::marginal`]): the rest `U` of the map
//! enters the window's problem through nothing else, so eliminating it is exact and costs a
//! `|K|`-sized factorisation. After the solve the map follows the window by conditioning,
//! `δ_U = m_U + Σ_UK Σ_KK⁻¹ (δ_K − m_K)` ([`MapPrior::condition`]).
//!
//! Marginalising the oldest pose with the factors that touch it ([`MapPrior::absorb`]) is an
//! exact Kalman update of the Gaussian followed by appending the states the factors bring
//! in (see [`absorb`]); the pose is then marginalised by dropping its rows, as is any landmark
//! the map budget retires ([`MapPrior::remove`]). Every step costs `O(|A|²)`. With
//! first-estimate Jacobians, every factor touching a key of the prior is linearised at the
//! key's `x_lin`; without them the prior is re-centred at the current estimate first (an
//! exact change of variables, since `⊟` is a subtraction here) and every Jacobian is taken at
//! the current estimate.

mod absorb;
mod marginal;
#[cfg(test)]
mod tests;

pub use absorb::AbsorbWorkspace;
pub use marginal::MarginalScratch;

use crate::solver::{Key, LinearizationPoints, States, Value};
use crate::sorted_map::SortedMap;
use nalgebra::{DMatrix, DVector};

/// The Gaussian over the marginalised past: its keys, their first estimates, and the mean and
/// covariance of `δ = x ⊟ x_lin`.
#[derive(Debug, Clone, Default)]
pub struct MapPrior {
    keys: Vec<Key>,
    /// Each key's offset in `mean` and `cov`.
    offsets: SortedMap<Key, usize>,
    x_lin: LinearizationPoints,
    mean: DVector<f64>,
    cov: DMatrix<f64>,
    /// Counts the changes to the Gaussian: what is computed from it at one version holds as
    /// long as the version does.
    version: u64,
}

impl MapPrior {
    pub fn version(&self) -> u64 {
        self.version
    }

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

    /// The offsets (into `mean` and `cov`) of every dimension of `keys`, in order, into `out`.
    fn indices_into(&self, keys: &[Key], out: &mut Vec<usize>) {
        out.clear();
        out.extend(keys.iter().flat_map(|&k| self.range(k)));
    }

    /// `x ⊟ x_lin` of `key` at `states`, into `out`.
    fn delta_into(&self, states: &States, key: Key, out: &mut [f64]) {
        let now = states.value(key).expect("a prior key is a state");
        now.boxminus_into(&self.x_lin[&key], out);
    }

    /// Moves every key's linearisation point to its current value; the mean moves by the same
    /// offset, so the Gaussian is unchanged. Without FEJ, priors are linearised at the current
    /// estimate.
    fn recenter(&mut self, states: &States) {
        for i in 0..self.keys.len() {
            let k = self.keys[i];
            let mut d = [0.0; 3];
            self.delta_into(states, k, &mut d[..k.dim()]);
            let o = self.offsets[&k];
            for (j, v) in d[..k.dim()].iter().enumerate() {
                self.mean[o + j] -= v;
            }
            self.x_lin
                .insert(k, states.value(k).expect("a prior key is a state"));
        }
    }

    /// Appends `key` at the end of the Gaussian, linearised at `at` (its rows of `mean` and
    /// `cov` must be filled by the caller).
    fn push_key(&mut self, key: Key, at: Value) {
        self.offsets.insert(key, self.dim_of_keys());
        self.keys.push(key);
        self.x_lin.insert(key, at);
    }

    fn dim_of_keys(&self) -> usize {
        self.keys.iter().map(|k| k.dim()).sum()
    }

    /// Marginalises `keys` out of the prior: their rows and columns are dropped (the
    /// Gaussian's marginal over the rest is exact, so their information about the rest is
    /// kept).
    pub fn remove(&mut self, gone: impl Fn(Key) -> bool, idx: &mut Vec<usize>) {
        if !self.keys.iter().any(|&k| gone(k)) {
            return;
        }
        self.version += 1;
        idx.clear();
        for &k in self.keys.iter().filter(|&&k| !gone(k)) {
            idx.extend(self.range(k));
        }
        // Each kept entry moves to a place at or before its own, after every entry already
        // moved: the move is in place.
        let (n, kept) = (self.mean.len(), idx.len());
        let mut cov: Vec<f64> = std::mem::replace(&mut self.cov, DMatrix::zeros(0, 0))
            .data
            .into();
        for (j, &cj) in idx.iter().enumerate() {
            for (i, &ci) in idx.iter().enumerate() {
                cov[j * kept + i] = cov[cj * n + ci];
            }
        }
        cov.truncate(kept * kept);
        self.cov = DMatrix::from_vec(kept, kept, cov);
        let mut mean: Vec<f64> = std::mem::replace(&mut self.mean, DVector::zeros(0))
            .data
            .into();
        for (i, &ci) in idx.iter().enumerate() {
            mean[i] = mean[ci];
        }
        mean.truncate(kept);
        self.mean = DVector::from_vec(mean);
        self.x_lin.retain(|k, _| !gone(*k));
        self.keys.retain(|&k| !gone(k));
        self.offsets.clear();
        let mut o = 0;
        for &k in &self.keys {
            self.offsets.insert(k, o);
            o += k.dim();
        }
    }

    /// The prior's information matrix and gradient at `δ = 0` over its keys (for tests).
    #[cfg(test)]
    pub fn information(&self) -> Option<(DMatrix<f64>, DVector<f64>)> {
        let inv = self.cov.clone().try_inverse()?;
        let g = -(&inv * &self.mean);
        Some((0.5 * (&inv + inv.transpose()), g))
    }
}
