//! Marginal covariances: blocks of `H⁻¹` from an undamped factorisation.
//!
//! For a state of the reduced part the block is a few columns of `S⁻¹` (the inverse of the
//! Schur complement). For the right-hand side `E` of those columns, zero above the first
//! needed row `k`, both triangular solves stay in the factor's trailing block from `k`: the
//! latest pose, the reduced part's last block, costs a 3 × 3 solve. An eliminated landmark's
//! block follows from the columns of its observers,
//!
//! ```text
//! Σ_jj = A_jj⁻¹ + A_jj⁻¹ W_jᵀ S⁻¹ W_j A_jj⁻¹
//! ```

use super::dense::{faer_mut, zeroed};
use super::factorization::Factorization;
use super::normal_equations::NormalEquations;
use nalgebra::{DMatrix, DMatrixView, Matrix2, Matrix3};

/// What a covariance extraction computes in, kept from one to the next.
#[derive(Debug, Clone, Default)]
pub struct CovarianceWorkspace {
    /// The reduced part's blocks whose columns of `S⁻¹` are needed, `(offset, size)`.
    needed: Vec<(usize, usize)>,
    /// Where each needed block starts among the columns.
    starts: Vec<usize>,
    columns: DMatrix<f64>,
}

impl CovarianceWorkspace {
    /// The column of `block`'s first entry among the solved columns.
    fn column(&self, offset: usize) -> usize {
        let i = self.needed.partition_point(|&(o, _)| o < offset);
        self.starts[i]
    }
}

/// Hands `block` the diagonal block of `H⁻¹` for each `(offset, size)` of `ranges`, in
/// order, from `f`, an undamped factorisation of `ne`; false (and no block) if `f` holds
/// none or a block is not finite.
pub fn marginal_blocks(
    ne: &NormalEquations,
    f: &Factorization,
    ranges: &[(usize, usize)],
    ws: &mut CovarianceWorkspace,
    mut block: impl FnMut(usize, DMatrixView<'_, f64>),
) -> bool {
    if f.mu() != Some(0.0) {
        return false;
    }
    if ne.is_sparse() {
        return sparse_blocks(ne, f, ranges, ws, block);
    }
    let start = solve_needed_columns(ne, f, ranges, ws);
    let r = ne.reduced_dim();
    let ok = ws.columns.iter().all(|v| v.is_finite());
    for (i, &(o, n)) in ranges.iter().enumerate().filter(|_| ok) {
        if o < r {
            let c = ws.column(o);
            block(i, ws.columns.view((o - start, c), (n, n)));
        } else {
            let sigma = eliminated_block(ne, f, (o - r) / 2, start, ws);
            block(i, DMatrixView::from_slice(sigma.as_slice(), 2, 2));
        }
    }
    ok
}

/// The columns of `S⁻¹` of every reduced block that `ranges` need, rows from the first
/// needed one on, into `ws.columns`; returns that first row.
fn solve_needed_columns(
    ne: &NormalEquations,
    f: &Factorization,
    ranges: &[(usize, usize)],
    ws: &mut CovarianceWorkspace,
) -> usize {
    let r = ne.reduced_dim();
    ws.needed.clear();
    for &(o, n) in ranges {
        if o < r {
            ws.needed.push((o, n));
        } else {
            let observers = &ne.landmarks()[(o - r) / 2].cross;
            ws.needed.extend(observers.iter().map(|(p, _)| (*p, 3)));
        }
    }
    ws.needed.sort_unstable();
    ws.needed.dedup();
    ws.starts.clear();
    let mut width = 0;
    for &(_, n) in &ws.needed {
        ws.starts.push(width);
        width += n;
    }
    let start = ws.needed.first().map_or(r, |b| b.0);
    zeroed(&mut ws.columns, r - start, width);
    for (&(o, n), &c) in ws.needed.iter().zip(&ws.starts) {
        for k in 0..n {
            ws.columns[(o - start + k, c + k)] = 1.0;
        }
    }
    if width > 0 {
        f.reduced_factor()
            .solve_trailing_in_place(start, faer_mut(&mut ws.columns));
    }
    start
}

/// `Σ_jj` of eliminated landmark `j` from the solved columns (rows from `start`).
fn eliminated_block(
    ne: &NormalEquations,
    f: &Factorization,
    j: usize,
    start: usize,
    ws: &CovarianceWorkspace,
) -> Matrix2<f64> {
    let inverse = f.landmark_inverses()[j];
    let cross = &ne.landmarks()[j].cross;
    let mut m = Matrix2::zeros();
    for (a, wa) in cross {
        for (b, wb) in cross {
            let s_ab: Matrix3<f64> = ws
                .columns
                .fixed_view::<3, 3>(a - start, ws.column(*b))
                .into_owned();
            m += wa.transpose() * s_ab * wb;
        }
    }
    inverse + inverse * m * inverse
}

/// [`marginal_blocks`] of a sparse system: each range's columns solved with the whole
/// factor.
fn sparse_blocks(
    ne: &NormalEquations,
    f: &Factorization,
    ranges: &[(usize, usize)],
    ws: &mut CovarianceWorkspace,
    mut block: impl FnMut(usize, DMatrixView<'_, f64>),
) -> bool {
    sparse_columns(ne, f, ranges, ws);
    if !ws.columns.iter().all(|v| v.is_finite()) {
        return false;
    }
    let mut c = 0;
    for (i, &(o, n)) in ranges.iter().enumerate() {
        block(i, ws.columns.view((o, c), (n, n)));
        c += n;
    }
    true
}

/// The columns of `H⁻¹` for `ranges`, one range after another, of a sparse system.
fn sparse_columns(
    ne: &NormalEquations,
    f: &Factorization,
    ranges: &[(usize, usize)],
    ws: &mut CovarianceWorkspace,
) {
    let width: usize = ranges.iter().map(|r| r.1).sum();
    zeroed(&mut ws.columns, ne.dim(), width);
    let mut c = 0;
    for &(o, n) in ranges {
        for k in 0..n {
            ws.columns[(o + k, c + k)] = 1.0;
        }
        c += n;
    }
    f.sparse_factor().solve_in_place(faer_mut(&mut ws.columns));
}

/// The joint block of `H⁻¹` over the dimensions of `ranges` (rows and columns in that
/// order), symmetrised, into `out`; the ranges must lie in the reduced part of a dense system
/// or anywhere in a sparse one. False if `f` is not an undamped factorisation or an entry is
/// not finite.
pub fn joint_block(
    ne: &NormalEquations,
    f: &Factorization,
    ranges: &[(usize, usize)],
    ws: &mut CovarianceWorkspace,
    out: &mut DMatrix<f64>,
) -> bool {
    if f.mu() != Some(0.0) {
        return false;
    }
    let total: usize = ranges.iter().map(|r| r.1).sum();
    zeroed(out, total, total);
    let start = if ne.is_sparse() {
        sparse_columns(ne, f, ranges, ws);
        0
    } else {
        assert!(
            ranges.iter().all(|&(o, _)| o < ne.reduced_dim()),
            "ranges in the reduced part"
        );
        solve_needed_columns(ne, f, ranges, ws)
    };
    let mut c = 0;
    for &(ob, nb) in ranges {
        let column = if ne.is_sparse() { c } else { ws.column(ob) };
        let mut r = 0;
        for &(oa, na) in ranges {
            let block = ws.columns.view((oa - start, column), (na, nb));
            out.view_mut((r, c), (na, nb)).copy_from(&block);
            r += na;
        }
        c += nb;
    }
    super::dense::symmetrize(out);
    out.iter().all(|v| v.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::normal_equations::PoseRun;
    use crate::solver::ordering::{Ordering, Role};
    use nalgebra::{Matrix2x3, Vector2, Vector3};

    /// Four anchored poses observing four landmarks (one coupled, as a prior would make it).
    fn system(sparse: bool) -> (Ordering, NormalEquations) {
        let mut o = Ordering::default();
        o.assign(
            &[Role::Pose; 4],
            &[
                Role::Coupled,
                Role::Observed,
                Role::Observed,
                Role::Observed,
            ],
            true,
        );
        o.sparse = sparse;
        let mut ne = NormalEquations::default();
        ne.reset(&o);
        let mut run = PoseRun::default();
        for p in 0..4 {
            let po = o.pose_offsets[p];
            let anchor = Matrix3::identity() * (1.0 + p as f64);
            ne.add_pose_pair((po, None), (&anchor, &anchor, &Vector3::zeros()));
            for l in (0..4).filter(|l| (l + p) % 3 != 0) {
                let s = (p * 4 + l) as f64;
                let jp = Matrix2x3::new(-1.0, 0.1 * s, 0.3, 0.2, -1.0, 0.5 - 0.05 * s);
                let jl = Matrix2::new(1.0, 0.05 * s, -0.1, 1.0);
                ne.add_observation(
                    &mut run,
                    po,
                    o.landmark_offsets[l],
                    (&jp, &jl, &Vector2::new(0.1, -0.2)),
                );
            }
        }
        ne.end_run(&mut run);
        (o, ne)
    }

    #[test]
    fn marginal_blocks_are_the_blocks_of_the_inverse() {
        for sparse in [false, true] {
            let (o, ne) = system(sparse);
            let inverse = ne.to_dense().try_inverse().expect("regular");
            let mut f = Factorization::default();
            assert!(f.factor(&ne, 0.0));
            let mut ranges: Vec<(usize, usize)> =
                o.pose_offsets.iter().map(|p| (p.unwrap(), 3)).collect();
            ranges.extend(o.landmark_offsets.iter().map(|l| (l.unwrap(), 2)));
            let mut ws = CovarianceWorkspace::default();
            let mut seen = 0;
            let ok = marginal_blocks(&ne, &f, &ranges, &mut ws, |i, b| {
                let (at, n) = ranges[i];
                let expected = inverse.view((at, at), (n, n));
                assert!(
                    (b - expected).amax() < 1e-10 * expected.amax(),
                    "sparse {sparse}, range {i}"
                );
                seen += 1;
            });
            assert!(ok && seen == ranges.len());
            // Only the latest pose: a solve with the trailing block of the factor.
            let latest = [ranges[3]];
            assert!(marginal_blocks(&ne, &f, &latest, &mut ws, |_, b| {
                let expected = inverse.view((latest[0].0, latest[0].0), (3, 3));
                assert!((b - expected).amax() < 1e-10 * expected.amax());
            }));
            // The joint block of the reduced part's states.
            let joint = [ranges[4], ranges[1], ranges[3]];
            let mut out = DMatrix::zeros(0, 0);
            assert!(joint_block(&ne, &f, &joint, &mut ws, &mut out));
            let idx: Vec<usize> = joint.iter().flat_map(|&(o, n)| o..o + n).collect();
            let expected = DMatrix::from_fn(idx.len(), idx.len(), |i, j| inverse[(idx[i], idx[j])]);
            assert!((out - &expected).amax() < 1e-10 * expected.amax());
        }
    }

    #[test]
    fn a_damped_factorisation_gives_no_covariance() {
        let (o, ne) = system(false);
        let mut f = Factorization::default();
        assert!(f.factor(&ne, 1e-3));
        let ranges = [(o.pose_offsets[0].unwrap(), 3)];
        assert!(!marginal_blocks(
            &ne,
            &f,
            &ranges,
            &mut CovarianceWorkspace::default(),
            |_, _| panic!("no block")
        ));
    }
}
