//! Marginalising the oldest pose into the map prior.
//!
//! The factors `F` touching the pose, linearised as `r(δ) = c + J_A δ_A + J_B δ_B` (`A`: the
//! prior's keys they touch; `B`: those not yet in the prior — the pose itself unless odometry
//! put it there, the next pose, landmarks first seen from the pose), split the joint Gaussian
//! into two exact parts:
//!
//! ```text
//! A | F:  the residual projected onto the left null space of J_B, Q₂ᵀ(c + J_A δ_A), is an
//!         ordinary Kalman update of N(m, Σ) (B drops out of it);
//! B | A:  δ_B = −H_BB⁻¹ J_Bᵀ (c + J_A δ_A) + w,  w ~ N(0, H_BB⁻¹),  H_BB = J_BᵀJ_B,
//! ```
//!
//! which appends `B` to the Gaussian. A state that `F` and the prior leave partly
//! undetermined (a pose that sees a single mapped landmark and no odometry) has no
//! covariance: then the update of `A` is kept and only what `F` determines is appended; the
//! observations of landmarks first seen from that pose are not carried into the prior (those
//! landmarks stay in the window and join the prior with their next observer).

use super::MapPrior;
use crate::solver::dense::{
    apply_qr_transpose, faer_mut, faer_ref, matmul, reshape, reshape_vector, symmetric_eigenvalues,
    symmetrize, zeroed, Stack,
};
use crate::solver::DenseCholesky;
use crate::solver::{Factor, Key, Linearized, States};
use nalgebra::{DMatrix, DVector};

/// What absorbing a pose computes in, kept from step to step.
#[derive(Debug, Clone, Default)]
pub struct AbsorbWorkspace {
    rows: Vec<Linearized>,
    a_keys: Vec<Key>,
    b_keys: Vec<Key>,
    /// The prior's dimensions of `a_keys`.
    cols: Vec<usize>,
    c: DVector<f64>,
    ja: DMatrix<f64>,
    jb: DMatrix<f64>,
    hbb: DMatrix<f64>,
    hbb_inverse: DMatrix<f64>,
    eigenvalues: DVector<f64>,
    /// `[c J_A]` turned by `Qᵀ`, and the QR's reflector factors.
    projected: DMatrix<f64>,
    coeff: DMatrix<f64>,
    stack: Stack,
    qr: DMatrix<f64>,
    cholesky: DenseCholesky,
    jp_full: DMatrix<f64>,
    w: DMatrix<f64>,
    s: DMatrix<f64>,
    innovation: DVector<f64>,
    gain: DMatrix<f64>,
    gt: DMatrix<f64>,
    mean_a: DVector<f64>,
    mean_b: DVector<f64>,
    sigma_a: DMatrix<f64>,
    cov_ba: DMatrix<f64>,
    cov_ba_a: DMatrix<f64>,
    cov_bb: DMatrix<f64>,
    cov_next: DMatrix<f64>,
    mean_next: DVector<f64>,
    idx: Vec<usize>,
}

impl MapPrior {
    /// Marginalises `remove` (a pose) with `factors`, every factor that touches it, at
    /// `states`: the prior is updated with their information and extended by the states they
    /// connect to, then `remove` is dropped. With `fej`, the factors are linearised at the
    /// first estimates of the prior's keys.
    pub fn absorb(
        &mut self,
        states: &States,
        factors: &[Factor],
        remove: Key,
        fej: bool,
        ws: &mut AbsorbWorkspace,
    ) {
        self.version += 1;
        if !fej {
            self.recenter(states);
        }
        self.linearize_rows(states, factors, ws);
        self.new_keys(ws);
        if !self.determined(ws) {
            let prior = &*self;
            ws.rows.retain(|r| {
                !r.jacobians
                    .iter()
                    .flatten()
                    .any(|(k, _)| matches!(k, Key::Landmark(_)) && !prior.contains(*k))
            });
            self.new_keys(ws);
        }
        self.update(states, ws);
        let mut idx = std::mem::take(&mut ws.idx);
        self.remove(|k| k == remove, &mut idx);
        ws.idx = idx;
    }

    /// The factors' rows: residuals at `states`, Jacobians at the prior's first estimates for
    /// its keys (the current values after a re-centring).
    fn linearize_rows(&self, states: &States, factors: &[Factor], ws: &mut AbsorbWorkspace) {
        let value = |k: Key| states.value(k).expect("a factor's state");
        let point = |k: Key| {
            states
                .jacobian_point(k, &self.x_lin)
                .expect("a factor's state")
        };
        ws.rows.clear();
        ws.rows
            .extend(factors.iter().map(|f| f.linearize(value, point)));
    }

    /// The keys of the rows not in the prior, in first-seen order, into `ws.b_keys`.
    fn new_keys(&self, ws: &mut AbsorbWorkspace) {
        ws.b_keys.clear();
        for (k, _) in ws.rows.iter().flat_map(|r| r.jacobians.iter().flatten()) {
            if !self.contains(*k) && !ws.b_keys.contains(k) {
                ws.b_keys.push(*k);
            }
        }
    }

    /// Whether the rows determine every key of `ws.b_keys` (`H_BB = J_BᵀJ_B` invertible).
    fn determined(&self, ws: &mut AbsorbWorkspace) -> bool {
        if ws.b_keys.is_empty() {
            return true;
        }
        self.stack(None, ws);
        gram(&ws.jb, &mut ws.hbb);
        if !symmetric_eigenvalues(&ws.hbb, &mut ws.eigenvalues, &mut ws.stack) {
            return false;
        }
        let (min, max) = ws
            .eigenvalues
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(lo, hi), &v| {
                (lo.min(v), hi.max(v.abs()))
            });
        max > 0.0 && min > 1e-12 * max
    }

    /// Stacks the rows into `(c, J_A, J_B)`: `c` the residual at `δ = 0` (the residual at the
    /// current values minus `J_A δ_A`), `J_A` over `ws.a_keys`, `J_B` over `ws.b_keys`.
    /// Without `states`, only `J_B`.
    fn stack(&self, states: Option<&States>, ws: &mut AbsorbWorkspace) {
        let column = |keys: &[Key], key: Key| -> Option<usize> {
            let i = keys.iter().position(|&k| k == key)?;
            Some(keys[..i].iter().map(|k| k.dim()).sum())
        };
        let na = if states.is_some() {
            ws.a_keys.iter().map(|k| k.dim()).sum()
        } else {
            0
        };
        let nb = ws.b_keys.iter().map(|k| k.dim()).sum();
        let m = ws.rows.iter().map(|r| r.rows).sum();
        reshape_vector(&mut ws.c, m);
        reshape(&mut ws.ja, m, na);
        ws.ja.fill(0.0);
        reshape(&mut ws.jb, m, nb);
        ws.jb.fill(0.0);
        let mut row = 0;
        for r in &ws.rows {
            let n = r.rows;
            ws.c.rows_mut(row, n).copy_from(&r.residual.rows(0, n));
            for (k, j) in r.jacobians.iter().flatten() {
                let (d, j) = (k.dim(), j.view((0, 0), (n, k.dim())));
                if let (Some(states), Some(o)) = (states, column(&ws.a_keys, *k)) {
                    ws.ja.view_mut((row, o), (n, d)).copy_from(&j);
                    let mut delta = [0.0; 3];
                    self.delta_into(states, *k, &mut delta[..d]);
                    for i in 0..n {
                        ws.c[row + i] -= (0..d).map(|k| j[(i, k)] * delta[k]).sum::<f64>();
                    }
                } else if let Some(o) = column(&ws.b_keys, *k) {
                    ws.jb.view_mut((row, o), (n, d)).copy_from(&j);
                }
            }
            row += n;
        }
    }

    /// The exact posterior of the prior's keys and the new keys given the rows.
    fn update(&mut self, states: &States, ws: &mut AbsorbWorkspace) {
        ws.a_keys.clear();
        for (k, _) in ws.rows.iter().flat_map(|r| r.jacobians.iter().flatten()) {
            if self.contains(*k) && !ws.a_keys.contains(k) {
                ws.a_keys.push(*k);
            }
        }
        ws.a_keys.sort_unstable_by_key(|k| self.offsets[k]);
        self.stack(Some(states), ws);
        let (m, nb) = (ws.c.len(), ws.jb.ncols());
        if m == 0 || nb > m {
            // Nothing measured (a pose that saw nothing, without odometry), or too little.
            return;
        }
        if nb > 0 && !invert_hbb(ws) {
            return;
        }
        self.indices_into(&ws.a_keys, &mut ws.cols);
        project_onto_null_space(ws);
        if m > nb && !ws.cols.is_empty() {
            self.kalman_update(ws, nb);
        }
        if nb > 0 {
            self.append(states, ws);
        }
    }

    /// `A | F`: the Kalman update of the Gaussian with the projected rows (the last `m − nb`
    /// rows of `ws.projected`: `[c_p J_p]`).
    fn kalman_update(&mut self, ws: &mut AbsorbWorkspace, nb: usize) {
        let (m, n) = (ws.c.len(), self.dim());
        let r = m - nb;
        // J_p with the prior's columns: `jp_full` (r × n), zero outside A.
        zeroed(&mut ws.jp_full, r, n);
        for (j, &c) in ws.cols.iter().enumerate() {
            ws.jp_full
                .column_mut(c)
                .copy_from(&ws.projected.view((nb, 1 + j), (r, 1)));
        }
        // W = Σ J_pᵀ (n × r), S = J_p W + I, innovation −(c_p + J_p m).
        reshape(&mut ws.w, n, r);
        matmul(
            &mut ws.w,
            false,
            faer_ref(&self.cov),
            faer_ref(&ws.jp_full).transpose(),
            1.0,
        );
        reshape(&mut ws.s, r, r);
        ws.s.fill_with_identity();
        matmul(&mut ws.s, true, faer_ref(&ws.jp_full), faer_ref(&ws.w), 1.0);
        reshape_vector(&mut ws.innovation, r);
        ws.innovation.copy_from(&ws.projected.view((nb, 0), (r, 1)));
        ws.innovation.gemv(-1.0, &ws.jp_full, &self.mean, -1.0);
        if !ws.cholesky.factor(&ws.s) {
            return;
        }
        let ir = faer::MatMut::from_column_major_slice_mut(ws.innovation.as_mut_slice(), r, 1);
        ws.cholesky.solve_in_place(ir);
        self.mean.gemv(1.0, &ws.w, &ws.innovation, 1.0);
        // Σ −= W S⁻¹ Wᵀ.
        reshape(&mut ws.gain, r, n);
        ws.w.transpose_to(&mut ws.gain);
        ws.cholesky.solve_in_place(faer_mut(&mut ws.gain));
        matmul(
            &mut self.cov,
            true,
            faer_ref(&ws.w),
            faer_ref(&ws.gain),
            -1.0,
        );
        symmetrize(&mut self.cov);
    }

    /// `B | A`: the new keys appended, `δ_B = G δ_A + g₀ + w`, `G = −H_BB⁻¹ J_Bᵀ J_A`,
    /// `g₀ = −H_BB⁻¹ J_Bᵀ c`, `w ~ N(0, H_BB⁻¹)`.
    fn append(&mut self, states: &States, ws: &mut AbsorbWorkspace) {
        let (n, nb, na, m) = (self.dim(), ws.jb.ncols(), ws.cols.len(), ws.c.len());
        // `gain_t = J_B H_BB⁻¹` (m × nb); `Gᵀ = −J_Aᵀ gain_t` (na × nb); g₀ = −gain_tᵀ c.
        reshape(&mut ws.gain, m, nb);
        matmul(
            &mut ws.gain,
            false,
            faer_ref(&ws.jb),
            faer_ref(&ws.hbb_inverse),
            1.0,
        );
        reshape(&mut ws.gt, na, nb);
        matmul(
            &mut ws.gt,
            false,
            faer_ref(&ws.ja).transpose(),
            faer_ref(&ws.gain),
            -1.0,
        );
        reshape_vector(&mut ws.mean_b, nb);
        ws.mean_b.gemv_tr(-1.0, &ws.gain, &ws.c, 0.0);
        // m_B = G m_A + g₀; Cov(B, ·) = G Σ_{A,·}; Cov(B, B) = G Σ_AA Gᵀ + H_BB⁻¹.
        reshape(&mut ws.sigma_a, na, n);
        reshape_vector(&mut ws.mean_a, na);
        for (i, &c) in ws.cols.iter().enumerate() {
            ws.mean_a[i] = self.mean[c];
            ws.sigma_a.row_mut(i).copy_from(&self.cov.row(c));
        }
        ws.mean_b.gemv_tr(1.0, &ws.gt, &ws.mean_a, 1.0);
        reshape(&mut ws.cov_ba, nb, n);
        matmul(
            &mut ws.cov_ba,
            false,
            faer_ref(&ws.gt).transpose(),
            faer_ref(&ws.sigma_a),
            1.0,
        );
        reshape(&mut ws.cov_ba_a, nb, na);
        for (j, &c) in ws.cols.iter().enumerate() {
            ws.cov_ba_a.column_mut(j).copy_from(&ws.cov_ba.column(c));
        }
        reshape(&mut ws.cov_bb, nb, nb);
        ws.cov_bb.copy_from(&ws.hbb_inverse);
        matmul(
            &mut ws.cov_bb,
            true,
            faer_ref(&ws.cov_ba_a),
            faer_ref(&ws.gt),
            1.0,
        );
        symmetrize(&mut ws.cov_bb);
        self.grow(states, ws);
    }

    /// The Gaussian extended by the new keys' mean `ws.mean_b`, cross-covariance `ws.cov_ba`
    /// and covariance `ws.cov_bb`.
    fn grow(&mut self, states: &States, ws: &mut AbsorbWorkspace) {
        let (n, nb) = (self.dim(), ws.cov_bb.nrows());
        reshape(&mut ws.cov_next, n + nb, n + nb);
        ws.cov_next.view_mut((0, 0), (n, n)).copy_from(&self.cov);
        ws.cov_next.view_mut((n, 0), (nb, n)).copy_from(&ws.cov_ba);
        ws.cov_next
            .view_mut((0, n), (n, nb))
            .tr_copy_from(&ws.cov_ba);
        ws.cov_next.view_mut((n, n), (nb, nb)).copy_from(&ws.cov_bb);
        reshape_vector(&mut ws.mean_next, n + nb);
        ws.mean_next.rows_mut(0, n).copy_from(&self.mean);
        ws.mean_next.rows_mut(n, nb).copy_from(&ws.mean_b);
        std::mem::swap(&mut self.cov, &mut ws.cov_next);
        std::mem::swap(&mut self.mean, &mut ws.mean_next);
        for i in 0..ws.b_keys.len() {
            let k = ws.b_keys[i];
            self.push_key(k, states.value(k).expect("a factor's state"));
        }
    }
}

/// `out = aᵀ a`.
fn gram(a: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    reshape(out, a.ncols(), a.ncols());
    matmul(out, false, faer_ref(a).transpose(), faer_ref(a), 1.0);
}

/// `H_BB = J_BᵀJ_B` and its inverse into the workspace; false if it is not positive definite.
fn invert_hbb(ws: &mut AbsorbWorkspace) -> bool {
    gram(&ws.jb, &mut ws.hbb);
    if !ws.cholesky.factor(&ws.hbb) {
        return false;
    }
    let nb = ws.hbb.nrows();
    reshape(&mut ws.hbb_inverse, nb, nb);
    ws.hbb_inverse.fill_with_identity();
    ws.cholesky.solve_in_place(faer_mut(&mut ws.hbb_inverse));
    true
}

/// `[c J_A]` turned by `Qᵀ` of `J_B = Q [R; 0]` into `ws.projected`: its last `m − nb` rows
/// are the rows projected onto the left null space of `J_B`.
fn project_onto_null_space(ws: &mut AbsorbWorkspace) {
    let (m, na) = (ws.c.len(), ws.cols.len());
    reshape(&mut ws.projected, m, 1 + na);
    ws.projected.column_mut(0).copy_from(&ws.c);
    ws.projected.view_mut((0, 1), (m, na)).copy_from(&ws.ja);
    reshape(&mut ws.qr, m, ws.jb.ncols());
    ws.qr.copy_from(&ws.jb);
    apply_qr_transpose(&mut ws.qr, &mut ws.projected, &mut ws.coeff, &mut ws.stack);
}
