//! The linear factor that marginalisation leaves: `r = r₀ + J (x ⊟ x_lin)` over its keys.
//!
//! Its Hessian `H = JᵀJ` and its gradient `g₀ = Jᵀr₀` at `x_lin` are the Schur complement's
//! information about the states that stay. The prior keeps `x_lin`, its linearisation point,
//! for the rest of its life (first-estimate Jacobians), so in later solves its gradient moves
//! to first order, `g(x) = g₀ + H (x ⊟ x_lin)`, and its Jacobian `J` never changes.
//!
//! It is made from the information `(H, g₀)` by a square root: Cholesky with diagonal
//! pivoting (faer's), `P H Pᵀ = L Lᵀ`, truncated at the numerical rank of `H` (a pose that saw
//! one removed landmark learns two of its three directions; a prior without the gauge nothing
//! about the global frame). With `k` pivots above [`RELATIVE_PIVOT_THRESHOLD`] of the largest
//! diagonal entry, `J = L₁ᵀ P` (`k × n`) and `r₀` solves `L₁₁ r₀ = (P g₀)₁..k`.

use crate::solver::dense::{faer_mut, faer_ref, matmul, reshape, reshape_vector, Stack};
use crate::solver::states::{Key, Value};
use faer::linalg::cholesky::llt_pivoting;
use faer::{Par, Spec};
use nalgebra::{DMatrix, DVector};

/// Pivots below this fraction of the largest diagonal entry of `H` are zero: the rest of `H`
/// is rounding.
const RELATIVE_PIVOT_THRESHOLD: f64 = 1e-12;

/// A linear prior over `keys`, linearised at `x_lin` (one value per key).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LinearPrior {
    pub keys: Vec<Key>,
    pub x_lin: Vec<Value>,
    /// `J`, `rank × dim`.
    pub jacobian: DMatrix<f64>,
    pub r0: DVector<f64>,
    /// `H = JᵀJ` over the keys' dimensions, in the keys' order.
    pub hessian: DMatrix<f64>,
    /// `g₀ = Jᵀr₀`, the gradient at `x_lin`.
    pub g0: DVector<f64>,
}

/// What a square root computes in, kept from one prior to the next.
#[derive(Debug, Clone, Default)]
pub struct SquareRootWorkspace {
    factor: DMatrix<f64>,
    perm: Vec<usize>,
    perm_inv: Vec<usize>,
    stack: Stack,
}

impl LinearPrior {
    /// Total tangent dimension of the keys.
    pub fn dim(&self) -> usize {
        self.keys.iter().map(|k| k.dim()).sum()
    }

    /// `x ⊟ x_lin` stacked over the keys, `values` the current values in the keys' order,
    /// into `out`.
    pub fn delta_into(&self, values: impl Iterator<Item = Value>, out: &mut DVector<f64>) {
        reshape_vector(out, self.dim());
        let mut o = 0;
        for ((&k, x0), x) in self.keys.iter().zip(&self.x_lin).zip(values) {
            x.boxminus_into(x0, &mut out.as_mut_slice()[o..o + k.dim()]);
            o += k.dim();
        }
    }

    /// `‖r₀ + J δ‖²`, with `residual` as storage for `r₀ + J δ`.
    pub fn chi2(&self, delta: &DVector<f64>, residual: &mut DVector<f64>) -> f64 {
        reshape_vector(residual, self.r0.len());
        residual.copy_from(&self.r0);
        residual.gemv(1.0, &self.jacobian, delta, 1.0);
        residual.norm_squared()
    }

    /// The gradient `g₀ + H δ` into `out`.
    pub fn gradient_into(&self, delta: &DVector<f64>, out: &mut DVector<f64>) {
        reshape_vector(out, self.g0.len());
        out.copy_from(&self.g0);
        out.gemv(1.0, &self.hessian, delta, 1.0);
    }

    /// The prior with information `hessian` and gradient `g0` at `x_lin` over `keys`, made
    /// in the storage of `self` (a prior it replaces); false, and an empty prior, when the
    /// information is zero or not positive semi-definite.
    pub fn set_from_information(
        &mut self,
        keys: &[Key],
        x_lin: impl Iterator<Item = Value>,
        hessian: &DMatrix<f64>,
        g0: &DVector<f64>,
        ws: &mut SquareRootWorkspace,
    ) -> bool {
        self.keys.clear();
        self.keys.extend_from_slice(keys);
        self.x_lin.clear();
        self.x_lin.extend(x_lin);
        reshape(&mut self.hessian, hessian.nrows(), hessian.ncols());
        self.hessian.copy_from(hessian);
        reshape_vector(&mut self.g0, g0.len());
        self.g0.copy_from(g0);
        let ok = self.square_root(ws);
        if !ok {
            self.keys.clear();
            self.x_lin.clear();
        }
        ok
    }

    /// `(J, r₀)` from `(H, g₀)` (see the module documentation); false without information.
    fn square_root(&mut self, ws: &mut SquareRootWorkspace) -> bool {
        let n = self.hessian.nrows();
        let Some(rank) = pivoted_factor(&self.hessian, ws) else {
            return false;
        };
        let (l, perm) = (&ws.factor, &ws.perm);
        reshape(&mut self.jacobian, rank, n);
        self.jacobian.fill(0.0);
        for (i, &col) in perm.iter().enumerate() {
            for r in 0..rank.min(i + 1) {
                self.jacobian[(r, col)] = l[(i, r)];
            }
        }
        reshape_vector(&mut self.r0, rank);
        for i in 0..rank {
            let sum = (0..i).fold(self.g0[perm[i]], |s, k| s - l[(i, k)] * self.r0[k]);
            self.r0[i] = sum / l[(i, i)];
        }
        true
    }

    /// The prior `r = r₀ + J δ` over `keys` at `x_lin`, its information computed from the
    /// square root, made in the storage of `self`.
    pub fn set_from_square_root(
        &mut self,
        keys: &[Key],
        x_lin: impl Iterator<Item = Value>,
        jacobian: &DMatrix<f64>,
        r0: &DVector<f64>,
    ) {
        self.keys.clear();
        self.keys.extend_from_slice(keys);
        self.x_lin.clear();
        self.x_lin.extend(x_lin);
        reshape(&mut self.jacobian, jacobian.nrows(), jacobian.ncols());
        self.jacobian.copy_from(jacobian);
        reshape_vector(&mut self.r0, r0.len());
        self.r0.copy_from(r0);
        let n = jacobian.ncols();
        reshape(&mut self.hessian, n, n);
        let j = faer_ref(jacobian);
        matmul(&mut self.hessian, false, j.transpose(), j, 1.0);
        reshape_vector(&mut self.g0, n);
        self.g0.gemv_tr(1.0, jacobian, r0, 0.0);
    }
}

/// The pivoted Cholesky factor of the positive semi-definite `h` into `ws.factor` and
/// `ws.perm` (`perm[i]`: the row of `h` pivoted to place `i`); its numerical rank, `None`
/// when `h` holds no information or is indefinite beyond rounding.
fn pivoted_factor(h: &DMatrix<f64>, ws: &mut SquareRootWorkspace) -> Option<usize> {
    let n = h.nrows();
    let max_diagonal = (0..n).map(|i| h[(i, i)]).fold(0.0, f64::max);
    if !(max_diagonal > 0.0 && max_diagonal.is_finite()) {
        return None;
    }
    let threshold = RELATIVE_PIVOT_THRESHOLD * max_diagonal;
    reshape(&mut ws.factor, n, n);
    ws.factor.copy_from(h);
    for i in 0..n {
        // A diagonal entry that rounding left below zero is a direction without information.
        let d = &mut ws.factor[(i, i)];
        if *d < -threshold {
            return None;
        }
        *d = d.max(0.0);
    }
    ws.perm.resize(n, 0);
    ws.perm_inv.resize(n, 0);
    let params = Spec::default();
    let req = llt_pivoting::factor::cholesky_in_place_scratch::<usize, f64>(n, Par::Seq, params);
    let stack = ws.stack.get(req);
    let (info, _) = llt_pivoting::factor::cholesky_in_place(
        faer_mut(&mut ws.factor),
        &mut ws.perm,
        &mut ws.perm_inv,
        Par::Seq,
        stack,
        params,
    )
    .ok()?;
    // The pivots come largest first: the rank is where they fall below the threshold.
    let rank = (0..info.rank)
        .position(|j| ws.factor[(j, j)].powi(2) <= threshold)
        .unwrap_or(info.rank);
    (rank > 0).then_some(rank)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Pose2;
    use nalgebra::Vector2;

    /// An `n × n` matrix of rank `k`: `Aᵀ A` for a `k × n` `A` of pseudo-random entries.
    fn low_rank(n: usize, k: usize, scale: f64) -> DMatrix<f64> {
        let mut seed = 12345u64;
        let a = DMatrix::from_fn(k, n, |_, _| {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * scale
        });
        a.transpose() * a
    }

    fn keys_and_points(n_landmarks: usize) -> (Vec<Key>, Vec<Value>) {
        let mut keys = vec![Key::Pose(3)];
        let mut points = vec![Value::Pose(Pose2::new(1.0, 2.0, 0.3))];
        for l in 0..n_landmarks {
            keys.push(Key::Landmark(l));
            points.push(Value::Landmark(Vector2::new(l as f64, 1.0)));
        }
        (keys, points)
    }

    #[test]
    fn the_square_root_reveals_the_rank_and_reproduces_the_information() {
        let (keys, points) = keys_and_points(3);
        let mut ws = SquareRootWorkspace::default();
        for (k, scale) in [(9, 1.0), (4, 1e3), (1, 1e-4)] {
            let h = low_rank(9, k, scale);
            let g0 = &h * DVector::from_fn(9, |i, _| (i as f64).cos());
            let mut prior = LinearPrior::default();
            assert!(prior.set_from_information(&keys, points.iter().copied(), &h, &g0, &mut ws));
            assert_eq!(prior.jacobian.nrows(), k, "rank {k}");
            let jtj = prior.jacobian.transpose() * &prior.jacobian;
            assert!((jtj - &h).amax() <= 1e-9 * h.amax(), "JᵀJ = H at rank {k}");
            let jtr = prior.jacobian.transpose() * &prior.r0;
            assert!(
                (jtr - &g0).amax() <= 1e-9 * g0.amax(),
                "Jᵀr₀ = g₀ at rank {k}"
            );
        }
    }

    #[test]
    fn no_information_is_no_prior() {
        let (keys, points) = keys_and_points(3);
        let mut prior = LinearPrior::default();
        let zero = DMatrix::zeros(9, 9);
        let mut ws = SquareRootWorkspace::default();
        assert!(!prior.set_from_information(
            &keys,
            points.into_iter(),
            &zero,
            &DVector::zeros(9),
            &mut ws
        ));
        assert!(prior.keys.is_empty());
    }

    #[test]
    fn the_gradient_moves_with_the_state_and_the_jacobian_does_not() {
        let (keys, points) = keys_and_points(1);
        let h = low_rank(5, 5, 2.0);
        let g0 = &h * DVector::from_fn(5, |i, _| i as f64 - 2.0);
        let mut prior = LinearPrior::default();
        let mut ws = SquareRootWorkspace::default();
        assert!(prior.set_from_information(&keys, points.iter().copied(), &h, &g0, &mut ws));
        let moved = |k: Key| match k {
            Key::Pose(_) => Value::Pose(Pose2::new(1.1, 2.0, 0.25)),
            Key::Landmark(_) => Value::Landmark(Vector2::new(0.0, 1.2)),
        };
        let mut delta = DVector::zeros(0);
        prior.delta_into(keys.iter().map(|&k| moved(k)), &mut delta);
        let mut g = DVector::zeros(0);
        prior.gradient_into(&delta, &mut g);
        let expected = &g0 + &h * &delta;
        assert!((g - expected).amax() < 1e-12);
        // χ² = ‖r₀ + Jδ‖² = ‖r₀‖² + 2 g₀ᵀδ + δᵀHδ.
        let mut r = DVector::zeros(0);
        let chi2 = prior.chi2(&delta, &mut r);
        let quadratic = prior.r0.norm_squared() + 2.0 * g0.dot(&delta) + (&h * &delta).dot(&delta);
        assert!((chi2 - quadratic).abs() < 1e-9 * chi2.max(1.0));
    }
}
