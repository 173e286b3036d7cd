//! What the window reads of the map prior: its marginal over the keys the window touches,
//! the conditional mean of the rest of the map given the solved window, and the rest's
//! covariances after the solve.

use super::MapPrior;
use crate::solver::dense::{faer_mut, faer_ref, matmul, reshape, reshape_vector, symmetrize};
use crate::solver::{DenseCholesky, Key, LinearPrior, States};
use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use nalgebra::{DMatrix, DVector};

/// What the marginal and the conditionals compute in, kept from step to step.
#[derive(Debug, Clone, Default)]
pub struct MarginalScratch {
    idx: Vec<usize>,
    cols: Vec<usize>,
    known: Vec<bool>,
    rest: Vec<Key>,
    skk: DMatrix<f64>,
    cholesky: DenseCholesky,
    jacobian: DMatrix<f64>,
    r0: DVector<f64>,
    d: DVector<f64>,
    suu: DMatrix<f64>,
    sku: DMatrix<f64>,
    t: DMatrix<f64>,
    pt: DMatrix<f64>,
}

impl MapPrior {
    /// `Σ_KK` over the dimensions `s.idx`, factorised into `s.cholesky`; false if it is not
    /// positive definite.
    fn factor_known(&self, s: &mut MarginalScratch) -> bool {
        let n = s.idx.len();
        reshape(&mut s.skk, n, n);
        for (j, &c) in s.idx.iter().enumerate() {
            for (i, &r) in s.idx.iter().enumerate() {
                s.skk[(i, j)] = self.cov[(r, c)];
            }
        }
        s.cholesky.factor(&s.skk)
    }

    /// The marginal of the prior over `keys` as a linear factor `r = J (δ − m_K)`,
    /// `J = L⁻¹` for `Σ_KK = L Lᵀ` (so `JᵀJ = Σ_KK⁻¹`), into `out`; false if `keys` is empty or
    /// `Σ_KK` is not positive definite.
    pub fn marginal(&self, keys: &[Key], out: &mut LinearPrior, s: &mut MarginalScratch) -> bool {
        self.indices_into(keys, &mut s.idx);
        if keys.is_empty() || !self.factor_known(s) {
            return false;
        }
        let n = s.idx.len();
        reshape(&mut s.jacobian, n, n);
        s.jacobian.fill_with_identity();
        solve_lower_triangular_in_place(
            s.cholesky.factor_ref(),
            faer_mut(&mut s.jacobian),
            faer::Par::Seq,
        );
        reshape_vector(&mut s.d, n);
        for (i, &r) in s.idx.iter().enumerate() {
            s.d[i] = self.mean[r];
        }
        reshape_vector(&mut s.r0, n);
        s.r0.gemv(-1.0, &s.jacobian, &s.d, 0.0);
        out.set_from_square_root(keys, keys.iter().map(|k| self.x_lin[k]), &s.jacobian, &s.r0);
        true
    }

    /// Sets the prior's keys outside `known` to their mean given the current values of
    /// `known`: `δ_U = m_U + Σ_UK Σ_KK⁻¹ (δ_K − m_K)`. The window's solve moves `known`; the
    /// rest of the map follows through its correlations.
    pub fn condition(&self, known: &[Key], states: &mut States, s: &mut MarginalScratch) {
        s.known.clear();
        s.known.resize(self.dim(), false);
        for &k in known {
            s.known[self.offsets[&k]] = true;
        }
        s.rest.clear();
        s.rest.extend(
            self.keys
                .iter()
                .copied()
                .filter(|k| !s.known[self.offsets[k]]),
        );
        if s.rest.is_empty() {
            return;
        }
        self.indices_into(known, &mut s.idx);
        reshape_vector(&mut s.d, s.idx.len());
        if !known.is_empty() {
            if !self.factor_known(s) {
                return;
            }
            let mut o = 0;
            for &k in known {
                let mut dk = [0.0; 3];
                self.delta_into(states, k, &mut dk[..k.dim()]);
                for (j, x) in dk[..k.dim()].iter().enumerate() {
                    s.d[o + j] = x - self.mean[s.idx[o + j]];
                }
                o += k.dim();
            }
            let n = s.d.len();
            s.cholesky
                .solve_in_place(faer::MatMut::from_column_major_slice_mut(
                    s.d.as_mut_slice(),
                    n,
                    1,
                ));
        }
        for &u in &s.rest {
            let mut delta = [0.0; 3];
            for (a, i) in self.range(u).enumerate() {
                delta[a] = self.mean[i]
                    + s.idx
                        .iter()
                        .zip(s.d.iter())
                        .map(|(&j, x)| self.cov[(i, j)] * x)
                        .sum::<f64>();
            }
            states.set(u, self.x_lin[&u].boxplus(&delta[..u.dim()]));
        }
    }

    /// The covariances of the prior's keys `of` (outside `known`) after the window's solve,
    /// which knows `known` with covariance `p_known`: `Σ_UU − Σ_UK Σ_KK⁻¹ Σ_KU + T P_K Tᵀ`,
    /// `T = Σ_UK Σ_KK⁻¹`. Each key's block is handed to `block`; false (and no block) if
    /// `Σ_KK` is not positive definite.
    pub fn posterior_blocks(
        &self,
        known: &[Key],
        p_known: &DMatrix<f64>,
        of: &[Key],
        s: &mut MarginalScratch,
        mut block: impl FnMut(Key, &DMatrix<f64>),
    ) -> bool {
        self.indices_into(known, &mut s.idx);
        let factored = !s.idx.is_empty();
        if factored && !self.factor_known(s) {
            return false;
        }
        for &u in of {
            s.cols.clear();
            s.cols.extend(self.range(u));
            let (k, d) = (s.idx.len(), s.cols.len());
            reshape(&mut s.suu, d, d);
            reshape(&mut s.sku, k, d);
            for (j, &c) in s.cols.iter().enumerate() {
                for (i, &r) in s.cols.iter().enumerate() {
                    s.suu[(i, j)] = self.cov[(r, c)];
                }
                for (i, &r) in s.idx.iter().enumerate() {
                    s.sku[(i, j)] = self.cov[(r, c)];
                }
            }
            if factored {
                // Tᵀ = Σ_KK⁻¹ Σ_KU; Σ_UU − Σ_UK Tᵀ + T P_K Tᵀ.
                reshape(&mut s.t, k, d);
                s.t.copy_from(&s.sku);
                s.cholesky.solve_in_place(faer_mut(&mut s.t));
                matmul(
                    &mut s.suu,
                    true,
                    faer_ref(&s.sku).transpose(),
                    faer_ref(&s.t),
                    -1.0,
                );
                reshape(&mut s.pt, k, d);
                matmul(&mut s.pt, false, faer_ref(p_known), faer_ref(&s.t), 1.0);
                matmul(
                    &mut s.suu,
                    true,
                    faer_ref(&s.t).transpose(),
                    faer_ref(&s.pt),
                    1.0,
                );
                symmetrize(&mut s.suu);
            }
            block(u, &s.suu);
        }
        true
    }
}
