//! Cholesky factorisations of symmetric positive definite systems: dense (faer's blocked
//! factorisation, for reduced pose systems) and sparse (faer's supernodal `LLᵀ` with an AMD
//! fill-reducing ordering, for whole problems).
//!
//! A sparse pattern is analysed once and reused while it stays the same (every LM iteration
//! of one problem): the values are scattered straight into their compressed-column slots and
//! only the numeric factorisation is repeated.

use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat, Triplet};
use faer::{Conj, Side};
use nalgebra::DMatrix;

/// The symbolic analysis of a sparse pattern, kept across factorisations.
#[derive(Default)]
pub struct SymbolicCache {
    pattern: Option<Pattern>,
}

/// A sparse lower-triangle pattern laid out once: where each entry of a triplet sequence
/// goes in the compressed columns (duplicates share a slot), and the symbolic Cholesky.
struct Pattern {
    /// `(row, col)` of the triplets it was built from, in their order.
    positions: Vec<(usize, usize)>,
    /// Slot of each triplet in the values.
    slots: Vec<usize>,
    symbolic: SymbolicSparseColMat<usize>,
    llt: SymbolicLlt<usize>,
}

impl Pattern {
    /// The pattern of `entries` followed by the whole diagonal.
    fn new(dim: usize, entries: &[Triplet<usize, usize, f64>]) -> Option<Self> {
        let positions: Vec<(usize, usize)> = entries
            .iter()
            .map(|e| (e.row, e.col))
            .chain((0..dim).map(|i| (i, i)))
            .collect();
        // Column-major order: bucket by column (counting sort), then sort each short column.
        let mut start = vec![0usize; dim + 1];
        for &(_, c) in &positions {
            start[c + 1] += 1;
        }
        for c in 0..dim {
            start[c + 1] += start[c];
        }
        let mut order = vec![0usize; positions.len()];
        let mut next = start.clone();
        for (k, &(_, c)) in positions.iter().enumerate() {
            order[next[c]] = k;
            next[c] += 1;
        }
        for c in 0..dim {
            order[start[c]..start[c + 1]].sort_unstable_by_key(|&k| positions[k].0);
        }
        let mut slots = vec![0; positions.len()];
        let mut col_ptr = vec![0usize; dim + 1];
        let mut row_idx: Vec<usize> = Vec::with_capacity(positions.len());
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
        let llt = SymbolicLlt::try_new(symbolic.as_ref(), Side::Lower).ok()?;
        Some(Self {
            positions,
            slots,
            symbolic,
            llt,
        })
    }

    /// Whether `entries` followed by a `dim`-long diagonal has this pattern.
    fn matches(&self, dim: usize, entries: &[Triplet<usize, usize, f64>]) -> bool {
        self.positions.len() == entries.len() + dim
            && self
                .positions
                .iter()
                .zip(entries)
                .all(|(&(r, c), e)| r == e.row && c == e.col)
    }
}

/// A Cholesky factorisation of a symmetric positive definite matrix.
pub(super) enum Cholesky {
    /// faer's dense factorisation: its blocked triangular solves make the many right-hand
    /// sides of a covariance extraction several times cheaper than nalgebra's column loops.
    Dense(faer::linalg::solvers::Llt<f64>),
    Sparse(Llt<usize, f64>),
}

impl Cholesky {
    /// Dense factorisation of a full symmetric matrix (its lower triangle is read).
    pub(super) fn dense(m: &DMatrix<f64>) -> Option<Self> {
        let a = faer::MatRef::from_column_major_slice(m.as_slice(), m.nrows(), m.ncols());
        a.llt(Side::Lower).ok().map(Cholesky::Dense)
    }

    /// Sparse factorisation from lower-triangle triplets (duplicates summed) plus `diagonal`
    /// (one value per row).
    pub(super) fn sparse(
        dim: usize,
        entries: &[Triplet<usize, usize, f64>],
        diagonal: &[f64],
        cache: &mut SymbolicCache,
    ) -> Option<Self> {
        debug_assert_eq!(diagonal.len(), dim);
        if !cache
            .pattern
            .as_ref()
            .is_some_and(|p| p.matches(dim, entries))
        {
            cache.pattern = Some(Pattern::new(dim, entries)?);
        }
        let pattern = cache.pattern.as_ref()?;
        let mut values = vec![0.0; pattern.symbolic.row_idx().len()];
        let (entry_slots, diagonal_slots) = pattern.slots.split_at(entries.len());
        for (e, &slot) in entries.iter().zip(entry_slots) {
            values[slot] += e.val;
        }
        for (v, &slot) in diagonal.iter().zip(diagonal_slots) {
            values[slot] += v;
        }
        let m = SparseColMatRef::new(pattern.symbolic.as_ref(), &values);
        Llt::try_new_with_symbolic(pattern.llt.clone(), m, Side::Lower)
            .ok()
            .map(Cholesky::Sparse)
    }

    /// Solves for every column of `b`.
    pub(super) fn solve(&self, b: &DMatrix<f64>) -> DMatrix<f64> {
        let mut x = b.clone();
        let rhs = faer::MatMut::from_column_major_slice_mut(x.as_mut_slice(), b.nrows(), b.ncols());
        match self {
            Cholesky::Dense(llt) => llt.solve_in_place_with_conj(Conj::No, rhs),
            Cholesky::Sparse(llt) => llt.solve_in_place_with_conj(Conj::No, rhs),
        }
        x
    }
}
