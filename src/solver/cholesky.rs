//! Cholesky factorisations `A = L Lᵀ` of symmetric positive definite systems: dense (faer's,
//! for reduced pose systems and small whole ones), within the envelope (for reduced systems
//! that are nearly banded), and sparse (faer's supernodal one with an AMD fill-reducing
//! ordering, for large whole systems). A sparse pattern is analysed once and reused while it
//! stays the same, as it does over the iterations of one solve.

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
        self.factor_in_place()
    }

    /// Factorises the matrix held in the factor's storage in place.
    fn factor_in_place(&mut self) -> bool {
        let n = self.l.nrows();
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

/// Below this share of the lower triangle the envelope factor is used (measured on the
/// reduced systems of `victoria_park.toml`'s window, where odometry chains the poses).
const ENVELOPE_SHARE: f64 = 0.35;

/// `L` kept inside the envelope of `A`: row `i` of `L` is zero before the first non-zero
/// `first[i]` of row `i` of `A`'s lower triangle (no fill-in happens left of it). A window's
/// reduced pose system is nearly banded when its poses are in time order — odometry links
/// neighbours, a landmark the few poses that see it — so its factorisation costs
/// `Σ (i − first[i])²` instead of `n³/3`.
#[derive(Debug, Clone, Default)]
pub struct EnvelopeCholesky {
    first: Vec<usize>,
    /// Where row `i` (columns `first[i]..=i`) starts in `l`.
    start: Vec<usize>,
    l: Vec<f64>,
}

impl EnvelopeCholesky {
    /// Each row's first non-zero column of the lower triangle of `a`, into `self.first`; the
    /// envelope's share of the triangle.
    fn profile(&mut self, a: &DMatrix<f64>) -> f64 {
        let n = a.nrows();
        self.first.clear();
        self.first.extend((0..n).map(|i| (0..i).find(|&j| a[(i, j)] != 0.0).unwrap_or(i)));
        let area: usize = self.first.iter().enumerate().map(|(i, f)| i - f + 1).sum();
        area as f64 / (n * (n + 1) / 2).max(1) as f64
    }

    /// Factorises `a` within the envelope found by [`Self::profile`]; false if it is not
    /// positive definite.
    fn factor(&mut self, a: &DMatrix<f64>) -> bool {
        let n = a.nrows();
        self.start.clear();
        let mut len = 0;
        for (i, &f) in self.first.iter().enumerate() {
            self.start.push(len);
            len += i - f + 1;
        }
        self.start.push(len);
        self.l.clear();
        self.l.resize(len, 0.0);
        for i in 0..n {
            let fi = self.first[i];
            let (done, row_i) = self.l.split_at_mut(self.start[i]);
            for j in fi..i {
                let fj = self.first[j];
                let from = fj.max(fi);
                let row_j = &done[self.start[j]..self.start[j + 1]];
                let dot: f64 = row_i[from - fi..j - fi].iter().zip(&row_j[from - fj..j - fj]).map(|(x, y)| x * y).sum();
                row_i[j - fi] = (a[(i, j)] - dot) / row_j[j - fj];
            }
            let d = a[(i, i)] - row_i[..i - fi].iter().map(|x| x * x).sum::<f64>();
            if !(d > 0.0 && d.is_finite()) {
                return false;
            }
            row_i[i - fi] = d.sqrt();
        }
        true
    }

    /// Row `i` of `L`, columns `first[i]..=i`.
    fn row(&self, i: usize) -> &[f64] {
        &self.l[self.start[i]..self.start[i + 1]]
    }

    /// [`ReducedCholesky::solve_trailing_in_place`] for one column `b` (rows `start..`).
    fn solve_trailing(&self, start: usize, b: &mut [f64]) {
        let n = self.first.len();
        for i in start..n {
            let (row, from) = (self.row(i), self.first[i].max(start));
            let at = |k: usize| row[k - self.first[i]];
            let sum: f64 = (from..i).map(|k| at(k) * b[k - start]).sum();
            b[i - start] = (b[i - start] - sum) / at(i);
        }
        for i in (start..n).rev() {
            let (row, from) = (self.row(i), self.first[i].max(start));
            let at = |k: usize| row[k - self.first[i]];
            b[i - start] /= at(i);
            let xi = b[i - start];
            for k in from..i {
                b[k - start] -= at(k) * xi;
            }
        }
    }
}

/// The factor of a reduced system: dense, or within the envelope when that is a small part
/// of the triangle (an envelope factor of a dense matrix would only be slower).
#[derive(Debug, Clone, Default)]
pub struct ReducedCholesky {
    dense: DenseCholesky,
    envelope: EnvelopeCholesky,
    banded: bool,
}

impl ReducedCholesky {
    /// Factorises the symmetric matrix `fill` writes (its lower triangle is read); false if it
    /// is not positive definite.
    pub fn factor_with(&mut self, n: usize, fill: impl FnOnce(&mut DMatrix<f64>)) -> bool {
        reshape(&mut self.dense.l, n, n);
        fill(&mut self.dense.l);
        self.banded = n > 24 && self.envelope.profile(&self.dense.l) < ENVELOPE_SHARE;
        if self.banded {
            return self.envelope.factor(&self.dense.l);
        }
        self.dense.factor_in_place()
    }

    /// Solves `L Lᵀ X = B` for the columns of `x` in place.
    pub fn solve_in_place(&self, x: MatMut<'_, f64>) {
        self.solve_trailing_in_place(0, x);
    }

    /// Solves with the factor's trailing block from row `start`: for a right-hand side zero
    /// above `start`, the rows from `start` on of the whole system's solution.
    pub fn solve_trailing_in_place(&self, start: usize, x: MatMut<'_, f64>) {
        if !self.banded {
            return self.dense.solve_trailing_in_place(start, x);
        }
        for mut c in x.col_iter_mut() {
            let column = c.as_mut().try_as_col_major_mut().expect("a contiguous column").as_slice_mut();
            self.envelope.solve_trailing(start, column);
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A banded symmetric positive definite matrix with one far coupling, as a window's
    /// reduced system is: neighbours linked, one pose linked to a distant one.
    fn banded(n: usize) -> DMatrix<f64> {
        let mut a = DMatrix::zeros(n, n);
        for i in 0..n {
            a[(i, i)] = 4.0 + (i as f64 * 0.3).sin();
            for j in i.saturating_sub(4)..i {
                let v = 0.3 * ((i * 7 + j) as f64).cos();
                a[(i, j)] = v;
                a[(j, i)] = v;
            }
        }
        a[(n - 1, 2)] = 0.2;
        a[(2, n - 1)] = 0.2;
        a
    }

    #[test]
    fn the_envelope_factor_solves_as_the_dense_one() {
        let n = 60;
        let a = banded(n);
        let mut reduced = ReducedCholesky::default();
        assert!(reduced.factor_with(n, |m| m.copy_from(&a)));
        assert!(reduced.banded, "a banded matrix takes the envelope factor");
        let b = DMatrix::from_fn(n, 3, |i, j| ((i + 3 * j) as f64 * 0.37).sin());
        let mut x = b.clone();
        reduced.solve_in_place(faer_mut(&mut x));
        assert!((&a * &x - &b).amax() < 1e-12);
        // The trailing solve of a right-hand side zero above row 50 gives the last rows.
        let mut e = DMatrix::zeros(n, 2);
        e[(52, 0)] = 1.0;
        e[(57, 1)] = 1.0;
        let mut whole = e.clone();
        reduced.solve_in_place(faer_mut(&mut whole));
        let mut trailing = e.rows(50, n - 50).into_owned();
        reduced.solve_trailing_in_place(50, faer_mut(&mut trailing));
        assert!((trailing - whole.rows(50, n - 50)).amax() < 1e-14);
        // A dense matrix takes faer's factor; an indefinite one fails either way.
        let dense = &a + DMatrix::from_element(n, n, 0.01);
        assert!(reduced.factor_with(n, |m| m.copy_from(&dense)) && !reduced.banded);
        let mut indefinite = a.clone();
        indefinite[(30, 30)] = -1.0;
        assert!(!reduced.factor_with(n, |m| m.copy_from(&indefinite)));
    }
}
