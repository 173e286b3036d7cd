//! Cholesky factorisations of symmetric positive definite systems, from faer: dense
//! (`H = L Lᵀ`, for reduced pose systems and small whole ones) and sparse (supernodal, with
//! an AMD fill-reducing ordering, for large whole systems). A sparse pattern is analysed
//! once and reused while it stays the same, as it does over the iterations of one solve.

use super::dense::{faer_mut, faer_ref, reshape, Stack};
use faer::linalg::cholesky::llt;
use faer::linalg::solvers::SolveCore;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat, Triplet};
use faer::{Conj, MatMut, Par, Side, Spec};
use nalgebra::DMatrix;

/// A dense factor `L` (lower triangle of `l`), in storage kept from one factorisation to the
/// next.
#[derive(Debug, Clone, Default)]
pub struct DenseCholesky {
    l: DMatrix<f64>,
    stack: Stack,
}

impl DenseCholesky {
    /// Factorises the symmetric matrix that `fill` writes into the factor's storage (only
    /// its lower triangle is read); false if it is not positive definite.
    pub fn factor_with(&mut self, n: usize, fill: impl FnOnce(&mut DMatrix<f64>)) -> bool {
        reshape(&mut self.l, n, n);
        fill(&mut self.l);
        let params = Spec::default();
        let req = llt::factor::cholesky_in_place_scratch::<f64>(n, Par::Seq, params);
        let stack = self.stack.get(req);
        let ok = llt::factor::cholesky_in_place(
            faer_mut(&mut self.l),
            Default::default(),
            Par::Seq,
            stack,
            params,
        )
        .is_ok();
        ok && (0..n).all(|i| self.l[(i, i)].is_finite())
    }

    /// Factorises `a` (its lower triangle); false if it is not positive definite.
    pub fn factor(&mut self, a: &DMatrix<f64>) -> bool {
        self.factor_with(a.nrows(), |l| l.copy_from(a))
    }

    /// Solves `L Lᵀ X = B` for the columns of `x` in place.
    pub fn solve_in_place(&self, x: MatMut<'_, f64>) {
        self.solve_trailing_in_place(0, x);
    }

    /// Solves `L₂₂ L₂₂ᵀ X = B` in place, `L₂₂` the factor's trailing block from row `start`.
    /// For a right-hand side zero above `start`, the rows from `start` on of the whole
    /// system's solution are this one's (the first rows enter neither triangular solve).
    pub fn solve_trailing_in_place(&self, start: usize, mut x: MatMut<'_, f64>) {
        let n = self.l.nrows();
        let l = faer_ref(&self.l).submatrix(start, start, n - start, n - start);
        solve_lower_triangular_in_place(l, x.as_mut(), Par::Seq);
        solve_upper_triangular_in_place(l.transpose(), x.as_mut(), Par::Seq);
    }

    /// The factor `L` (its lower triangle; the rest is not meaningful).
    pub fn factor_ref(&self) -> faer::MatRef<'_, f64> {
        faer_ref(&self.l)
    }

    /// The factor's entry `(i, j)`, `i ≥ j`.
    pub fn entry(&self, i: usize, j: usize) -> f64 {
        self.l[(i, j)]
    }
}

/// A sparse factor of `H + diag(d)` with the pattern's analysis, which a factorisation of
/// the same pattern reuses.
#[derive(Debug, Default)]
pub struct SparseCholesky {
    pattern: Option<Pattern>,
    values: Vec<f64>,
    llt: Option<Llt<usize, f64>>,
}

/// A compressed-column pattern of the lower triangle, its symbolic factorisation, and where
/// each triplet and each diagonal entry goes among its values.
#[derive(Debug)]
struct Pattern {
    dim: usize,
    entries: Vec<(usize, usize)>,
    symbolic: SymbolicSparseColMat<usize>,
    analysis: SymbolicLlt<usize>,
    slots: Vec<usize>,
}

impl Pattern {
    /// The pattern of `entries` followed by the whole diagonal: each distinct `(row, col)`
    /// once, columns in order, rows sorted within a column.
    fn new(dim: usize, entries: &[Triplet<usize, usize, f64>]) -> Option<Self> {
        let positions: Vec<(usize, usize)> = entries
            .iter()
            .map(|t| (t.row, t.col))
            .chain((0..dim).map(|i| (i, i)))
            .collect();
        let mut order: Vec<usize> = (0..positions.len()).collect();
        order.sort_unstable_by_key(|&k| (positions[k].1, positions[k].0));
        let mut slots = vec![0; positions.len()];
        let mut col_ptr = vec![0usize; dim + 1];
        let mut row_idx = Vec::with_capacity(positions.len());
        let mut last = None;
        for &k in &order {
            let (r, c) = positions[k];
            if last != Some((r, c)) {
                row_idx.push(r);
                col_ptr[c + 1] += 1;
                last = Some((r, c));
            }
            slots[k] = row_idx.len() - 1;
        }
        for c in 0..dim {
            col_ptr[c + 1] += col_ptr[c];
        }
        let symbolic = SymbolicSparseColMat::new_checked(dim, dim, col_ptr, None, row_idx);
        let analysis = SymbolicLlt::try_new(symbolic.as_ref(), Side::Lower).ok()?;
        Some(Self {
            dim,
            entries: entries.iter().map(|t| (t.row, t.col)).collect(),
            symbolic,
            analysis,
            slots,
        })
    }

    fn matches(&self, dim: usize, entries: &[Triplet<usize, usize, f64>]) -> bool {
        self.dim == dim
            && self.entries.len() == entries.len()
            && self
                .entries
                .iter()
                .zip(entries)
                .all(|(&(r, c), t)| r == t.row && c == t.col)
    }
}

impl SparseCholesky {
    /// Factorises the symmetric matrix whose lower triangle is the sum of `entries` plus
    /// `diagonal`; false if it is not positive definite.
    pub fn factor(
        &mut self,
        dim: usize,
        entries: &[Triplet<usize, usize, f64>],
        diagonal: &[f64],
    ) -> bool {
        self.llt = None;
        if !self
            .pattern
            .as_ref()
            .is_some_and(|p| p.matches(dim, entries))
        {
            self.pattern = Pattern::new(dim, entries);
        }
        let Some(p) = &self.pattern else {
            return false;
        };
        self.values.clear();
        self.values.resize(p.symbolic.row_idx().len(), 0.0);
        let (entry_slots, diagonal_slots) = p.slots.split_at(entries.len());
        for (t, &s) in entries.iter().zip(entry_slots) {
            self.values[s] += t.val;
        }
        for (d, &s) in diagonal.iter().zip(diagonal_slots) {
            self.values[s] += d;
        }
        let m = SparseColMatRef::new(p.symbolic.as_ref(), &self.values);
        self.llt = Llt::try_new_with_symbolic(p.analysis.clone(), m, Side::Lower).ok();
        self.llt.is_some()
    }

    /// Solves for the columns of `x` in place with the last factorisation.
    pub fn solve_in_place(&self, x: MatMut<'_, f64>) {
        let llt = self.llt.as_ref().expect("a factorisation to solve with");
        llt.solve_in_place_with_conj(Conj::No, x);
    }
}
