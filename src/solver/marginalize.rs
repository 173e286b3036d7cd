//! Marginalisation by the Schur complement.
//!
//! The factors touching the states to remove (`m`), and the prior that held them, are
//! linearised (at the first-estimate points where states have them) into normal equations
//! over `m` and the states they connect to (`r`):
//!
//! ```text
//! [ H_mm  H_mr ] [δm]   [−g_m]
//! [ H_rm  H_rr ] [δr] = [−g_r]
//!
//! H_p = H_rr − H_rm H_mm⁻¹ H_mr,      g_p = g_r − H_rm H_mm⁻¹ g_m
//! ```
//!
//! `(H_p, g_p)` is the information the removed factors carry about `r`. It becomes a
//! [`LinearPrior`] linearised at each kept state's first estimate `x_lin` (its point if it
//! has one, its current value if not), its gradient moved there to first order,
//! `g₀ = g_p − H_p (x ⊟ x_lin)`. `H_mm` is inverted by Cholesky when it is clearly of full
//! rank, else by an eigendecomposition with its null space dropped (a removed landmark seen
//! once from a pose without odometry has none in one direction).

use super::cholesky::DenseCholesky;
use super::dense::{faer_mut, faer_ref, matmul, reshape, reshape_vector, symmetrize};
use super::factor::{LinearPrior, SquareRootWorkspace};
use super::solve::{linearize, FactorProblem, SolverWorkspace};
use super::states::{Key, States};
use nalgebra::{DMatrix, DVector, SymmetricEigen};

/// A Cholesky factor of `H_mm` whose smallest squared pivot is below this fraction of its
/// largest diagonal entry is not trusted to be of full rank: the eigendecomposition decides.
const CHOLESKY_RELATIVE_PIVOT: f64 = 1e-9;

/// Eigenvalues below this fraction of the largest are zero.
const RELATIVE_EIGEN_THRESHOLD: f64 = 1e-12;

/// What a marginalisation computes in, kept from one to the next.
#[derive(Debug, Clone, Default)]
pub struct MarginalWorkspace {
    solver: SolverWorkspace,
    h: DMatrix<f64>,
    keep: Vec<Key>,
    removed: Vec<usize>,
    kept: Vec<usize>,
    hmm: DMatrix<f64>,
    hmr: DMatrix<f64>,
    /// `H_mm⁻¹ [H_mr g_m]`.
    solved: DMatrix<f64>,
    hp: DMatrix<f64>,
    gp: DVector<f64>,
    gm: DVector<f64>,
    g: DVector<f64>,
    delta: DVector<f64>,
    cholesky: DenseCholesky,
    square_root: SquareRootWorkspace,
}

/// Marginalises `remove` out of `p` (its factors must be every factor touching `remove`,
/// its prior the one that held them) at `states`, into `out` (its storage reused); false,
/// and an empty prior, when nothing is left that the removed states informed.
pub fn marginalize(
    p: &FactorProblem<'_>,
    states: &States,
    remove: &[Key],
    ws: &mut MarginalWorkspace,
    out: &mut LinearPrior,
) -> bool {
    kept_keys(p, remove, &mut ws.keep);
    let whole = FactorProblem {
        fixed: &[],
        eliminate: false,
        ..*p
    };
    if ws.keep.is_empty() || !linearize(&whole, states, &mut ws.solver) {
        out.keys.clear();
        return false;
    }
    let ne = &ws.solver.normal_equations;
    ne.to_dense_into(&mut ws.h);
    let layout = &ws.solver.layout;
    let dims = |keys: &[Key], out: &mut Vec<usize>| {
        out.clear();
        for &k in keys {
            let o = layout.offset(k).expect("a marginalised state is free");
            out.extend(o..o + k.dim());
        }
    };
    dims(remove, &mut ws.removed);
    dims(&ws.keep, &mut ws.kept);
    reshape_vector(&mut ws.g, ne.dim());
    ws.g.copy_from(ne.gradient());
    schur_complement(ws);
    // The information moved to each kept state's first estimate.
    let x_lin = |k: Key| {
        states
            .jacobian_point(k, p.points)
            .expect("a kept state has a value")
    };
    let mut o = 0;
    reshape_vector(&mut ws.delta, ws.hp.nrows());
    for &k in &ws.keep {
        let now = states.value(k).expect("a kept state has a value");
        now.boxminus_into(&x_lin(k), &mut ws.delta.as_mut_slice()[o..o + k.dim()]);
        o += k.dim();
    }
    ws.gp.gemv(-1.0, &ws.hp, &ws.delta, 1.0);
    out.set_from_information(
        &ws.keep,
        ws.keep.iter().map(|&k| x_lin(k)),
        &ws.hp,
        &ws.gp,
        &mut ws.square_root,
    )
}

/// The keys the problem touches, less `remove`, sorted, into `keep`.
fn kept_keys(p: &FactorProblem<'_>, remove: &[Key], keep: &mut Vec<Key>) {
    keep.clear();
    keep.extend(p.factors.iter().flat_map(|f| f.keys()).flatten());
    keep.extend(p.prior.iter().flat_map(|prior| prior.keys.iter().copied()));
    keep.sort_unstable();
    keep.dedup();
    keep.retain(|k| !remove.contains(k));
}

/// `(H_p, g_p)` from the whole system `ws.h`, `ws.g`, over the removed and kept dimensions,
/// into `ws.hp` and `ws.gp`.
fn schur_complement(ws: &mut MarginalWorkspace) {
    let (m, r) = (ws.removed.len(), ws.kept.len());
    let gather = |h: &DMatrix<f64>, rows: &[usize], cols: &[usize], out: &mut DMatrix<f64>| {
        reshape(out, rows.len(), cols.len());
        for (j, &c) in cols.iter().enumerate() {
            for (i, &rw) in rows.iter().enumerate() {
                out[(i, j)] = h[(rw, c)];
            }
        }
    };
    gather(&ws.h, &ws.removed, &ws.removed, &mut ws.hmm);
    gather(&ws.h, &ws.removed, &ws.kept, &mut ws.hmr);
    gather(&ws.h, &ws.kept, &ws.kept, &mut ws.hp);
    reshape_vector(&mut ws.gm, m);
    for (i, &d) in ws.removed.iter().enumerate() {
        ws.gm[i] = ws.g[d];
    }
    reshape_vector(&mut ws.gp, r);
    for (i, &d) in ws.kept.iter().enumerate() {
        ws.gp[i] = ws.g[d];
    }
    // H_rm H_mm⁻¹ [H_mr g_m] = H_mrᵀ (H_mm⁻¹ [H_mr g_m]).
    reshape(&mut ws.solved, m, r + 1);
    ws.solved.view_mut((0, 0), (m, r)).copy_from(&ws.hmr);
    ws.solved.column_mut(r).copy_from(&ws.gm);
    apply_inverse(&ws.hmm, &mut ws.solved, &mut ws.cholesky);
    let solved = faer_ref(&ws.solved).subcols(0, r);
    matmul(
        &mut ws.hp,
        true,
        faer_ref(&ws.hmr).transpose(),
        solved,
        -1.0,
    );
    symmetrize(&mut ws.hp);
    ws.gp.gemv_tr(-1.0, &ws.hmr, &ws.solved.column(r), 1.0);
}

/// `x ← H_mm⁻¹ x`: by Cholesky when `H_mm` is clearly of full rank, else by the
/// pseudo-inverse of its eigendecomposition.
fn apply_inverse(hmm: &DMatrix<f64>, x: &mut DMatrix<f64>, cholesky: &mut DenseCholesky) {
    let n = hmm.nrows();
    let max_diagonal = (0..n).map(|i| hmm[(i, i)]).fold(0.0, f64::max);
    if cholesky.factor(hmm) {
        let smallest = (0..n)
            .map(|i| cholesky.entry(i, i).powi(2))
            .fold(f64::INFINITY, f64::min);
        if smallest > CHOLESKY_RELATIVE_PIVOT * max_diagonal {
            cholesky.solve_in_place(faer_mut(x));
            return;
        }
    }
    let eig = SymmetricEigen::new(hmm.clone());
    let max = eig.eigenvalues.iter().copied().fold(0.0, f64::max);
    let inverse = eig.eigenvalues.map(|l| {
        if l > RELATIVE_EIGEN_THRESHOLD * max && l > 0.0 {
            1.0 / l
        } else {
            0.0
        }
    });
    let projected = eig.eigenvectors.transpose() * &*x;
    let mut scaled = projected;
    for (i, s) in inverse.iter().enumerate() {
        scaled.row_mut(i).scale_mut(*s);
    }
    *x = &eig.eigenvectors * scaled;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Pose2, SensorModel};
    use crate::solver::factor::{
        diagonal_sqrt_info, Factor, FactorList, ObservationFactor, OdometryFactor, PosePriorFactor,
    };
    use crate::solver::states::{LinearizationPoints, Value};
    use nalgebra::{Matrix2, Vector2, Vector3};
    use std::ops::AddAssign;

    /// Three poses with odometry, each observing three of five landmarks, the first anchored.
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
            sqrt_info: diagonal_sqrt_info([0.01; 3]),
        })];
        for k in 0..2 {
            let z = truth(k).between(&truth(k + 1));
            f.push(Factor::Odometry(OdometryFactor {
                from: k,
                to: k + 1,
                z,
                sqrt_info: diagonal_sqrt_info([0.05, 0.05, 0.02]),
            }));
        }
        for (k, js) in [(0, [0, 1, 2]), (1, [1, 2, 3]), (2, [2, 3, 4])] {
            for j in js {
                let z = SensorModel::Xy.measure(&truth(k), &lm(j));
                let sqrt_info = Matrix2::new(20.0, 1.0, 0.0, 15.0);
                f.push(Factor::Observation(ObservationFactor {
                    pose: k,
                    landmark: j,
                    z,
                    sqrt_info,
                    model: SensorModel::Xy,
                }));
            }
        }
        (s, f)
    }

    /// `(H, g)` over `keys` (in that order) from every factor's linearisation at `states`,
    /// built entry by entry from the factors' own Jacobians.
    fn dense(states: &States, factors: &[Factor], keys: &[Key]) -> (DMatrix<f64>, DVector<f64>) {
        dense_at(states, factors, keys, &LinearizationPoints::new())
    }

    /// [`dense`] with the Jacobians of the keys in `points` taken there.
    fn dense_at(
        states: &States,
        factors: &[Factor],
        keys: &[Key],
        points: &LinearizationPoints,
    ) -> (DMatrix<f64>, DVector<f64>) {
        let mut at = std::collections::BTreeMap::new();
        let mut n = 0;
        for k in keys {
            at.insert(*k, n);
            n += k.dim();
        }
        let (mut h, mut g) = (DMatrix::zeros(n, n), DVector::zeros(n));
        let value = |k: Key| states.value(k).unwrap();
        let point = |k: Key| states.jacobian_point(k, points).unwrap();
        for f in factors {
            let lin = f.linearize(value, point);
            let r = lin.residual.rows(0, lin.rows);
            for (ka, ja) in lin.jacobians.iter().flatten() {
                let (oa, ja) = (at[ka], ja.view((0, 0), (lin.rows, ka.dim())));
                g.rows_mut(oa, ka.dim()).add_assign(&(ja.transpose() * r));
                for (kb, jb) in lin.jacobians.iter().flatten() {
                    let (ob, jb) = (at[kb], jb.view((0, 0), (lin.rows, kb.dim())));
                    h.view_mut((oa, ob), (ka.dim(), kb.dim()))
                        .add_assign(&(ja.transpose() * jb));
                }
            }
        }
        (h, g)
    }

    fn marginalised(
        states: &States,
        factors: &[Factor],
        remove: &[Key],
        points: &LinearizationPoints,
    ) -> LinearPrior {
        let touching: Vec<Factor> = factors
            .iter()
            .filter(|f| remove.iter().any(|&k| f.touches(k)))
            .cloned()
            .collect();
        let p = FactorProblem {
            factors: FactorList::new(&touching),
            prior: None,
            fixed: &[],
            points,
            eliminate: false,
        };
        let mut prior = LinearPrior::default();
        assert!(marginalize(
            &p,
            states,
            remove,
            &mut MarginalWorkspace::default(),
            &mut prior
        ));
        prior
    }

    #[test]
    fn the_prior_is_the_schur_complement_of_the_removed_states() {
        let (s, f) = problem();
        let remove = [Key::Pose(0), Key::Landmark(0)];
        let prior = marginalised(&s, &f, &remove, &LinearizationPoints::new());
        let touching: Vec<Factor> = f
            .iter()
            .filter(|x| remove.iter().any(|&k| x.touches(k)))
            .cloned()
            .collect();
        let all: Vec<Key> = remove.iter().chain(&prior.keys).copied().collect();
        let (h, g) = dense(&s, &touching, &all);
        let (m, r) = (5, h.nrows() - 5);
        let hmm_inv = h.view((0, 0), (m, m)).into_owned().try_inverse().unwrap();
        let hrm = h.view((m, 0), (r, m)).into_owned();
        let schur = h.view((m, m), (r, r)) - &hrm * &hmm_inv * hrm.transpose();
        let gp = g.rows(m, r) - &hrm * &hmm_inv * g.rows(0, m);
        assert!((&prior.hessian - &schur).amax() < 1e-9 * schur.amax());
        assert!((&prior.g0 - &gp).amax() < 1e-9 * gp.amax().max(1.0));
        // The square root stands for the same information.
        let jtj = prior.jacobian.transpose() * &prior.jacobian;
        assert!((jtj - &schur).amax() < 1e-9 * schur.amax());
        assert_eq!(
            prior.keys,
            [Key::Pose(1), Key::Landmark(1), Key::Landmark(2)]
        );
    }

    #[test]
    fn marginalising_keeps_the_kept_states_solution_and_covariance() {
        // One Gauss–Newton step of the whole problem against one of the rest with the prior,
        // both linearised at the same point: the kept states move alike and keep their
        // marginal covariance (the Schur complement is exact on the linearised problem).
        let (s, f) = problem();
        let remove = [Key::Pose(0), Key::Landmark(0)];
        let prior = marginalised(&s, &f, &remove, &LinearizationPoints::new());
        let all: Vec<Key> = remove
            .iter()
            .chain(&prior.keys)
            .copied()
            .chain([Key::Pose(2), Key::Landmark(3), Key::Landmark(4)])
            .collect();
        let (h, g) = dense(&s, &f, &all);
        let full_step = -(h.clone().cholesky().unwrap().solve(&g));
        let full_cov = h.try_inverse().unwrap();
        let rest: Vec<Factor> = f
            .iter()
            .filter(|x| !remove.iter().any(|&k| x.touches(k)))
            .cloned()
            .collect();
        let kept = &all[2..];
        let (mut hr, mut gr) = dense(&s, &rest, kept);
        let np = prior.hessian.nrows();
        hr.view_mut((0, 0), (np, np)).add_assign(&prior.hessian);
        gr.rows_mut(0, np).add_assign(&prior.g0);
        let step = -(hr.clone().cholesky().unwrap().solve(&gr));
        let cov = hr.try_inverse().unwrap();
        let n = step.len();
        assert!((step - full_step.rows(5, n)).amax() < 1e-9);
        assert!((cov - full_cov.view((5, 5), (n, n))).amax() < 1e-9 * full_cov.amax());
    }

    #[test]
    fn the_prior_keeps_the_first_estimates_and_its_gradient_moves_to_them() {
        // Pose 1 carries a first-estimate point away from its value: the prior is linearised
        // there, and its gradient at the current values is the Schur complement's.
        let (s, f) = problem();
        let remove = [Key::Pose(0), Key::Landmark(0)];
        let mut points = LinearizationPoints::new();
        let first = Value::Pose(s.pose(1).boxplus(&Vector3::new(0.01, 0.02, -0.01)));
        points.insert(Key::Pose(1), first);
        let prior = marginalised(&s, &f, &remove, &points);
        assert_eq!(prior.x_lin[0], first);
        assert_eq!(prior.x_lin[1], s.value(Key::Landmark(1)).unwrap());
        let mut delta = DVector::zeros(0);
        prior.delta_into(prior.keys.iter().map(|&k| s.value(k).unwrap()), &mut delta);
        let mut g = DVector::zeros(0);
        prior.gradient_into(&delta, &mut g);
        assert!(
            delta.rows(0, 3).amax() > 0.0,
            "the point is away from the value"
        );
        // The Schur complement's gradient at the current values, Jacobians at the point.
        let touching: Vec<Factor> = f
            .iter()
            .filter(|x| remove.iter().any(|&k| x.touches(k)))
            .cloned()
            .collect();
        let all: Vec<Key> = remove.iter().chain(&prior.keys).copied().collect();
        let (h, gd) = dense_at(&s, &touching, &all, &points);
        let (m, r) = (5, h.nrows() - 5);
        let hmm_inv = h.view((0, 0), (m, m)).into_owned().try_inverse().unwrap();
        let gp = gd.rows(m, r) - h.view((m, 0), (r, m)) * &hmm_inv * gd.rows(0, m);
        assert!((&g - &gp).amax() < 1e-9 * gp.amax().max(1.0), "{g} {gp}");
    }
}
