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
pub fn marginalize(p: &FactorProblem<'_>, states: &States, remove: &[Key], ws: &mut MarginalWorkspace, out: &mut LinearPrior) -> bool {
    kept_keys(p, remove, &mut ws.keep);
    let whole = FactorProblem { fixed: &[], eliminate: false, ..*p };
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
    let x_lin = |k: Key| states.jacobian_point(k, p.points).expect("a kept state has a value");
    let mut o = 0;
    reshape_vector(&mut ws.delta, ws.hp.nrows());
    for &k in &ws.keep {
        let now = states.value(k).expect("a kept state has a value");
        now.boxminus_into(&x_lin(k), &mut ws.delta.as_mut_slice()[o..o + k.dim()]);
        o += k.dim();
    }
    ws.gp.gemv(-1.0, &ws.hp, &ws.delta, 1.0);
    out.set_from_information(&ws.keep, ws.keep.iter().map(|&k| x_lin(k)), &ws.hp, &ws.gp, &mut ws.square_root)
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
    matmul(&mut ws.hp, true, faer_ref(&ws.hmr).transpose(), solved, -1.0);
    symmetrize(&mut ws.hp);
    ws.gp.gemv_tr(-1.0, &ws.hmr, &ws.solved.column(r), 1.0);
}

/// `x ← H_mm⁻¹ x`: by Cholesky when `H_mm` is clearly of full rank, else by the
/// pseudo-inverse of its eigendecomposition.
fn apply_inverse(hmm: &DMatrix<f64>, x: &mut DMatrix<f64>, cholesky: &mut DenseCholesky) {
    let n = hmm.nrows();
    let max_diagonal = (0..n).map(|i| hmm[(i, i)]).fold(0.0, f64::max);
    if cholesky.factor(hmm) {
        let smallest = (0..n).map(|i| cholesky.entry(i, i).powi(2)).fold(f64::INFINITY, f64::min);
        if smallest > CHOLESKY_RELATIVE_PIVOT * max_diagonal {
            cholesky.solve_in_place(faer_mut(x));
            return;
        }
    }
    let eig = SymmetricEigen::new(hmm.clone());
    let max = eig.eigenvalues.iter().copied().fold(0.0, f64::max);
    let inverse = eig.eigenvalues.map(|l| if l > RELATIVE_EIGEN_THRESHOLD * max && l > 0.0 { 1.0 / l } else { 0.0 });
    let projected = eig.eigenvectors.transpose() * &*x;
    let mut scaled = projected;
    for (i, s) in inverse.iter().enumerate() {
        scaled.row_mut(i).scale_mut(*s);
    }
    *x = &eig.eigenvectors * scaled;
}
