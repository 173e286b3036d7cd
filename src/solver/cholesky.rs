//! Cholesky factorisations of symmetric positive definite systems: dense (faer's blocked
//! factorisation, for reduced pose systems) and sparse (faer's supernodal `LLᵀ` with an AMD
//! fill-reducing ordering, for whole problems).
//!
//! A sparse pattern is analysed once and reused while it stays the same (every LM iteration
//! of one problem): the values are scattered straight into their compressed-column slots and
//! only the numeric factorisation is repeated.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt;
use faer::linalg::solvers::SolveCore;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat, Triplet};
use faer::{Conj, Mat, Par, Side};
use nalgebra::DMatrix;

use super::small_llt;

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
    Dense(Dense),
    /// A factor that stays inside the matrix's envelope (see [`Envelope`]).
    Envelope(Envelope),
    Sparse(Llt<usize, f64>),
}

/// faer's blocked dense `LLᵀ`, in storage a refactorisation of the same size reuses: the
/// factor (its upper triangle kept zero) and the factorisation's scratch memory. The same
/// calls as faer's `Llt`, so the same factor to the last bit; a matrix of at most
/// [`small_llt::UNBLOCKED_MAX`] rows is factorised by [`small_llt`], which gives faer's factor
/// to the last bit in a fraction of its time.
///
/// A matrix one to three rows short of a multiple of 16 is factorised bordered by an
/// identity to that multiple ([`padded`]), and solved with the factor's leading block.
pub(super) struct Dense {
    /// The factor, [`padded`]`(n)` square; its leading `n × n` block is the matrix's.
    l: Mat<f64>,
    /// The matrix's size.
    n: usize,
    /// The largest size `l` has room for.
    capacity: usize,
    scratch: MemBuffer,
    /// What `scratch` was made for.
    scratch_need: StackReq,
    /// The storage of the matrix's envelope profile, kept for the next factorisation.
    profile: Vec<usize>,
    /// The storage of an envelope factor's rows and row starts, kept for the next
    /// factorisation in case it is an envelope one.
    envelope: (Vec<f64>, Vec<usize>),
    /// The storage [`small_llt`] factorises in (empty until a matrix it takes comes).
    work: Vec<f64>,
}

/// The size a dense factorisation of an `n × n` matrix is done at: the next multiple of 16
/// when it is at most 3 rows away, else `n`.
///
/// faer's factorisation of such sizes is up to twice as slow as of the multiple of 16 (on
/// the development machine, an AMD EPYC: 19 µs for 63, 11 µs for 64 and for 63 bordered to
/// 64; docs/benchmarks.md, "The dense factor at a multiple of 16"), and a window of 21 poses
/// makes 63. `[A 0; 0 I]` factorises to `[L 0; 0 I]` with the same `L` to the last bit, and
/// solves with `L` itself (the factor's leading block, whatever its column stride) are the
/// unbordered ones: the unit tests hold both.
fn padded(n: usize) -> usize {
    let m = n.next_multiple_of(16);
    if n > 16 && m - n <= 3 {
        m
    } else {
        n
    }
}

/// The smallest trailing block, of at least `need` of an `n × n` factor's last rows, that
/// faer's triangular solves treat as a whole: solved on its own, it gives the rows the
/// solve of the whole system gives them, to the last bit, when the right-hand side is zero
/// above it. faer 0.24's solves split a lower triangle of `s` rows into its top `s − h`
/// rows and its trailing `h`, with `h` half of `s` (rounded down) rounded up to a multiple
/// of 16, 8 or 4 as `s` is at least 32, 16 or 8 (half of `s` itself below 8), and split
/// each part again down to parts of at most 4 rows. The forward solve takes the top part
/// first; the backward one (a forward solve of the reversed triangle) takes the trailing
/// `s − h` rows first. A trailing block must be a part of both splittings: then the zero
/// rows above it change none of its numbers (their solutions are exact zeros, which the
/// products leave as they were). A scratch program compared the two for every size up to
/// 400 and every first row, and the unit test
/// `a_trailing_solve_gives_the_whole_solves_last_rows_bit_for_bit` does so to 130; `n`
/// itself when no smaller block is a part of both.
fn faer_trailing_block(n: usize, need: usize) -> usize {
    fn top(s: usize) -> usize {
        let half = s / 2;
        s - if s >= 32 {
            half.div_ceil(16) * 16
        } else if s >= 16 {
            half.div_ceil(8) * 8
        } else if s >= 8 {
            half.div_ceil(4) * 4
        } else {
            half
        }
    }
    // The trailing parts of the forward splitting, largest first; the backward one's.
    let (mut forward, mut backward) = (n, n);
    let mut best = n;
    while forward > 4 && forward >= need {
        forward -= top(forward);
        while backward > forward && backward > 4 {
            backward = top(backward);
        }
        if forward >= need && backward == forward {
            best = forward;
        }
    }
    best
}

impl Dense {
    fn parallelism() -> Par {
        faer::get_global_parallelism()
    }

    /// Factorises `m` (lower triangle read) in `previous`'s storage when it has `m`'s size;
    /// `profile` and `envelope` are kept storage (see the fields).
    fn factor(
        m: &DMatrix<f64>,
        previous: Option<Dense>,
        profile: Vec<usize>,
        envelope: (Vec<f64>, Vec<usize>),
    ) -> Option<Self> {
        let n = m.nrows();
        let size = padded(n);
        let par = Self::parallelism();
        let need = llt::factor::cholesky_in_place_scratch::<f64>(size, par, Default::default());
        let mut d = match previous {
            Some(d) if d.l.nrows() == size => Dense {
                profile,
                envelope,
                n,
                ..d
            },
            // Another size: the factor in the old one's storage where it fits (faer keeps
            // every column aligned whatever the capacity), the scratch memory where it is
            // large enough; beyond them, both for half as much again, so that a system that
            // grows step by step (a map-keeping window's) does not allocate on every step.
            Some(mut d) => {
                if size > d.capacity {
                    d.capacity = size + size / 2;
                    d.l.reserve(d.capacity, d.capacity);
                }
                d.l.resize_with(size, size, |_, _| 0.0);
                let room = llt::factor::cholesky_in_place_scratch::<f64>(
                    d.capacity,
                    par,
                    Default::default(),
                );
                let want = d.scratch_need.or(need).or(room);
                if want != d.scratch_need {
                    d.scratch = MemBuffer::new(want);
                    d.scratch_need = want;
                }
                Dense {
                    profile,
                    envelope,
                    n,
                    ..d
                }
            }
            None => Dense {
                profile,
                envelope,
                l: Mat::zeros(size, size),
                n,
                capacity: size,
                scratch: MemBuffer::new(need),
                scratch_need: need,
                work: Vec::new(),
            },
        };
        if size <= small_llt::UNBLOCKED_MAX {
            match d.factor_small(m, size) {
                Some(true) => return Some(d),
                Some(false) => return None,
                None => {}
            }
        }
        // Only the lower triangle: the factorisation and both triangular solves read no
        // other (the upper holds what an earlier factorisation left there). A border's rows
        // are zero below the matrix and the identity's beside it.
        d.l.as_mut()
            .submatrix_mut(0, 0, n, n)
            .copy_from_triangular_lower(faer::MatRef::from_column_major_slice(m.as_slice(), n, n));
        for j in 0..size {
            for i in n.max(j)..size {
                d.l[(i, j)] = if i == j { 1.0 } else { 0.0 };
            }
        }
        let factored = llt::factor::cholesky_in_place(
            d.l.as_mut(),
            Default::default(),
            par,
            MemStack::new(&mut d.scratch),
            Default::default(),
        );
        factored.ok()?;
        Some(d)
    }

    /// Factorises `m`, bordered to `size` rows, with [`small_llt`] in `work`, and copies the
    /// factor's lower triangle into `l`: `None` when the machine lacks the vector
    /// instructions it needs (see [`small_llt::factor`]).
    fn factor_small(&mut self, m: &DMatrix<f64>, size: usize) -> Option<bool> {
        let n = m.nrows();
        let s = small_llt::stride(size);
        if self.work.len() < s * s {
            self.work.resize(s * s, 0.0);
        }
        let work = &mut self.work[..s * s];
        for (j, col) in work.chunks_exact_mut(s).enumerate() {
            // The entries above the diagonal in its 4 × 4 block, the matrix's lower
            // triangle, the border's and the rows below it, each refilled: what an earlier
            // factor left there cannot turn into infinities or subnormal numbers.
            let below = if j < n {
                &m.as_slice()[j * n + j..(j + 1) * n]
            } else {
                &[]
            };
            let first = j - j % 4;
            col[first..j].fill(0.0);
            if j < size {
                col[j..j + below.len()].copy_from_slice(below);
                for (i, v) in col.iter_mut().enumerate().skip(n.max(j)) {
                    *v = if i == j { 1.0 } else { 0.0 };
                }
            } else {
                col[first..].fill(0.0);
            }
        }
        if !small_llt::factor(work, size)? {
            return Some(false);
        }
        self.l.as_mut().copy_from_triangular_lower(
            faer::MatRef::from_column_major_slice_with_stride(work, size, size, s),
        );
        Some(true)
    }

    fn solve_in_place(&self, rhs: faer::MatMut<'_, f64>) {
        self.solve_trailing_in_place(0, rhs);
    }

    /// Solves with the factor's rows and columns `start..n` (see [`faer_trailing_block`]).
    fn solve_trailing_in_place(&self, start: usize, rhs: faer::MatMut<'_, f64>) {
        let m = self.n - start;
        llt::solve::solve_in_place_with_conj(
            self.l.as_ref().submatrix(start, start, m, m),
            Conj::No,
            rhs,
            Self::parallelism(),
            MemStack::new(&mut []),
        );
    }
}

/// Below this share of the lower triangle, a matrix's envelope is factorised on its own.
const ENVELOPE_SHARE: f64 = 0.35;

/// `L` with `LLᵀ = A` kept inside `A`'s envelope: row `i` of `L` is zero before the first
/// non-zero `first[i]` of row `i` of `A`'s lower triangle (no fill-in happens left of it).
/// A window's reduced pose system is nearly banded when the poses are ordered in time —
/// odometry links neighbours, a landmark links the few poses that see it — so its envelope
/// is a small part of the triangle and its factorisation costs `Σ (i − first[i])²`
/// instead of `n³/3`.
pub(super) struct Envelope {
    /// The factor's rows, packed one after another: row `i` holds columns `first[i]..=i`
    /// from `start[i]` on (only the envelope is stored, so nothing is zeroed beyond it).
    l: Vec<f64>,
    first: Vec<usize>,
    start: Vec<usize>,
    /// The storage of a dense factor, kept for the next factorisation in case it is a
    /// dense one.
    dense: Option<Dense>,
}

impl Envelope {
    /// The whole profile, whatever its area.
    #[cfg(test)]
    fn profile(m: &DMatrix<f64>, first: &mut Vec<usize>) {
        Self::profile_below(m, first, f64::INFINITY);
    }

    /// First non-zero column of each row of the lower triangle of `m` (the row itself when
    /// there is none), if the envelope's area `Σ (i − first[i] + 1)` is below `limit` (true).
    /// Read column by column, as `m` is stored: the first column with a non-zero in row `i`
    /// is its first non-zero. False as soon as the columns read so far show that the area is
    /// not below `limit` (`first` is then partial), so that a dense matrix is told after its
    /// first columns.
    fn profile_below(m: &DMatrix<f64>, first: &mut Vec<usize>, limit: f64) -> bool {
        let n = m.nrows();
        // `first[i] == i`: no non-zero found in row `i` yet. Each row adds at least 1 to the
        // area, and `i − j` more once its first non-zero is found in column `j`.
        first.clear();
        first.extend(0..n);
        let mut area = n;
        for (j, col) in m.as_slice().chunks_exact(n.max(1)).enumerate() {
            for (i, (f, &v)) in first.iter_mut().zip(col).enumerate().skip(j + 1) {
                if *f == i && v != 0.0 {
                    *f = j;
                    area += i - j;
                }
            }
            if area as f64 >= limit {
                return false;
            }
        }
        (area as f64) < limit
    }

    /// Factorises `m` (lower triangle read) within `first`, in `l` and `start` (their
    /// contents are replaced; their storage is kept).
    fn factor(
        m: &DMatrix<f64>,
        first: Vec<usize>,
        mut l: Vec<f64>,
        mut start: Vec<usize>,
    ) -> Option<Self> {
        let n = m.nrows();
        start.clear();
        let mut len = 0;
        for (i, &f) in first.iter().enumerate() {
            start.push(len);
            len += i - f + 1;
        }
        start.push(len);
        l.clear();
        l.resize(len, 0.0);
        for i in 0..n {
            let fi = first[i];
            let (done, row_i) = l.split_at_mut(start[i]);
            for j in fi..i {
                let fj = first[j].max(fi);
                let row_j = &done[start[j]..start[j + 1]];
                // Columns `fj..j` of rows `i` and `j`, in order.
                let (a, b) = (&row_i[fj - fi..j - fi], &row_j[fj - first[j]..j - first[j]]);
                let mut sum = m[(i, j)];
                for (x, y) in a.iter().zip(b) {
                    sum -= x * y;
                }
                row_i[j - fi] = sum / row_j[j - first[j]];
            }
            let mut d = m[(i, i)];
            for &x in &row_i[..i - fi] {
                d -= x * x;
            }
            if !(d > 0.0 && d.is_finite()) {
                return None;
            }
            row_i[i - fi] = d.sqrt();
        }
        Some(Self {
            l,
            first,
            start,
            dense: None,
        })
    }

    /// Row `i` of the factor, columns `first[i]..=i`.
    fn row(&self, i: usize) -> &[f64] {
        &self.l[self.start[i]..self.start[i + 1]]
    }

    /// Solves `LLᵀ x = b` in place.
    fn solve_in_place(&self, b: &mut [f64]) {
        self.solve_trailing_in_place(0, b);
    }

    /// The rows `start..` of `LLᵀ x = b` for a `b` whose rows before `start` are zero (as
    /// in a column of the identity), given as those rows alone: the numbers of
    /// [`Self::solve_in_place`] to the last bit. Forward, the rows before `start` solve to
    /// zeros, whose products take nothing from a sum; backward, a row takes only from the
    /// rows after it.
    fn solve_trailing_in_place(&self, start: usize, b: &mut [f64]) {
        let n = self.first.len();
        debug_assert_eq!(b.len(), n - start);
        for i in start..n {
            let (row, fi) = (self.row(i), self.first[i]);
            let from = fi.max(start);
            let (below, at) = row.split_at(i - fi);
            let mut sum = b[i - start];
            for (l, x) in below[from - fi..].iter().zip(&b[from - start..i - start]) {
                sum -= l * x;
            }
            b[i - start] = sum / at[0];
        }
        for i in (start..n).rev() {
            let (row, fi) = (self.row(i), self.first[i]);
            let from = fi.max(start);
            let (below, at) = row.split_at(i - fi);
            b[i - start] /= at[0];
            let xi = b[i - start];
            for (x, l) in b[from - start..i - start]
                .iter_mut()
                .zip(&below[from - fi..])
            {
                *x -= l * xi;
            }
        }
    }
}

impl Cholesky {
    /// Dense factorisation of a full symmetric matrix (its lower triangle is read), within
    /// its envelope when that is a small part of the triangle.
    pub(super) fn dense(m: &DMatrix<f64>) -> Option<Self> {
        Self::dense_reusing(m, None)
    }

    /// As [`Self::dense`], in the storage of `previous` (a factorisation this one replaces)
    /// where it fits: refactorising a system of unchanged shape allocates nothing.
    pub(super) fn dense_reusing(m: &DMatrix<f64>, previous: Option<Cholesky>) -> Option<Self> {
        let n = m.nrows();
        // The storage of both kinds of factor goes on with whichever is made, so that a
        // system that changes between them allocates neither again.
        let (mut first, l, start, dense) = match previous {
            Some(Cholesky::Envelope(e)) => (e.first, e.l, e.start, e.dense),
            Some(Cholesky::Dense(mut d)) => {
                let first = std::mem::take(&mut d.profile);
                let (l, start) = std::mem::take(&mut d.envelope);
                (first, l, start, Some(d))
            }
            _ => (Vec::new(), Vec::new(), Vec::new(), None),
        };
        if n > 24
            && Envelope::profile_below(m, &mut first, ENVELOPE_SHARE * (n * (n + 1) / 2) as f64)
        {
            return Envelope::factor(m, first, l, start).map(|mut e| {
                e.dense = dense;
                Cholesky::Envelope(e)
            });
        }
        Dense::factor(m, dense, first, (l, start)).map(Cholesky::Dense)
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
        self.solve_matrix(&mut x);
        x
    }

    /// Solves for the columns of `x` in place.
    pub(super) fn solve_matrix(&self, x: &mut DMatrix<f64>) {
        self.solve_trailing_matrix(0, x);
    }

    /// The first row of the smallest trailing block of rows that holds the rows from `from`
    /// on and that [`Self::solve_trailing_matrix`] solves as the whole system's solve does,
    /// to the last bit, for a right-hand side zero above it: `from` itself for an envelope
    /// factor, faer's block that holds it for a dense one ([`faer_trailing_block`]), the
    /// first row for a sparse one.
    pub(super) fn trailing_start(&self, from: usize) -> usize {
        match self {
            Cholesky::Dense(d) => d.n - faer_trailing_block(d.n, d.n - from.min(d.n)),
            Cholesky::Envelope(e) => from.min(e.first.len()),
            Cholesky::Sparse(_) => 0,
        }
    }

    /// Solves for the columns of `x` in place, each the rows from `start` (a
    /// [`Self::trailing_start`]; 0: the whole system) on of a right-hand side zero above
    /// them: the solution's rows from `start` on.
    pub(super) fn solve_trailing_matrix(&self, start: usize, x: &mut DMatrix<f64>) {
        let (rows, cols) = x.shape();
        let rhs = faer::MatMut::from_column_major_slice_mut(x.as_mut_slice(), rows, cols);
        match self {
            Cholesky::Dense(d) => d.solve_trailing_in_place(start, rhs),
            Cholesky::Envelope(e) => {
                for c in 0..cols {
                    e.solve_trailing_in_place(start, x.column_mut(c).as_mut_slice());
                }
            }
            Cholesky::Sparse(llt) => {
                assert_eq!(start, 0, "a sparse factor's trailing start is 0");
                llt.solve_in_place_with_conj(Conj::No, rhs)
            }
        }
    }

    /// Solves for one right-hand side in place.
    pub(super) fn solve_vector(&self, x: &mut [f64]) {
        let n = x.len();
        match self {
            Cholesky::Dense(d) => {
                d.solve_in_place(faer::MatMut::from_column_major_slice_mut(x, n, 1))
            }
            Cholesky::Envelope(e) => e.solve_in_place(x),
            Cholesky::Sparse(llt) => llt.solve_in_place_with_conj(
                Conj::No,
                faer::MatMut::from_column_major_slice_mut(x, n, 1),
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A banded symmetric positive definite matrix with a few far entries, as a window's
    /// reduced system is: neighbours coupled, one pose linked to a distant one.
    fn banded(n: usize) -> DMatrix<f64> {
        let mut m = DMatrix::zeros(n, n);
        for i in 0..n {
            m[(i, i)] = 10.0 + (i as f64 * 0.37).sin();
            for d in 1..=4 {
                if i + d < n {
                    let v = ((i * 7 + d) as f64 * 0.61).cos();
                    m[(i + d, i)] = v;
                    m[(i, i + d)] = v;
                }
            }
        }
        m[(n - 1, 2)] = 0.5;
        m[(2, n - 1)] = 0.5;
        m
    }

    #[test]
    fn the_profile_is_each_rows_first_non_zero_of_the_lower_triangle() {
        // Zeros scattered below the diagonal, junk above it (the reduced system's upper
        // triangle is not kept up to date), and an empty row.
        let n = 40;
        let m = DMatrix::from_fn(n, n, |i, j| {
            if j > i {
                1.0
            } else if i == 17 && j < i {
                0.0
            } else if (i * 13 + j * 7) % 5 == 0 || j == i || i - j < 2 {
                (i + j) as f64 * 0.1 + 1.0
            } else {
                0.0
            }
        });
        let expected: Vec<usize> = (0..n)
            .map(|i| (0..i).find(|&j| m[(i, j)] != 0.0).unwrap_or(i))
            .collect();
        let mut first = vec![7; 3];
        Envelope::profile(&m, &mut first);
        assert_eq!(first, expected);
        assert_eq!(expected[17], 17);
    }

    #[test]
    fn the_profile_stopped_early_decides_as_the_whole_one() {
        // Banded matrices with far entries in more and more rows: areas on both sides of
        // the limit, and at it.
        for far in 0..12 {
            let n = 48;
            let mut m = banded(n);
            for i in 0..far {
                m[(n - 1 - 3 * i, i)] = 0.25;
            }
            let mut whole = Vec::new();
            Envelope::profile(&m, &mut whole);
            let area: usize = whole.iter().enumerate().map(|(i, f)| i - f + 1).sum();
            for limit in [area - 1, area, area + 1] {
                let mut first = vec![3; 5];
                let below = Envelope::profile_below(&m, &mut first, limit as f64);
                assert_eq!(below, area < limit, "{far} far entries, limit {limit}");
                if below {
                    assert_eq!(first, whole);
                }
            }
        }
    }

    #[test]
    fn a_dense_factor_in_kept_storage_solves_as_a_new_one_bit_for_bit() {
        // Dense (no envelope), and junk in the upper triangles: only the lower are read.
        let dense = |s: f64| {
            DMatrix::from_fn(40, 40, |i, j| {
                if i == j {
                    20.0 + s
                } else if j > i {
                    f64::NAN
                } else {
                    (s + (i * 3 + j) as f64 * 0.17).sin()
                }
            })
        };
        let b = DMatrix::from_fn(40, 2, |i, j| ((i + 5 * j) as f64 * 0.4).cos());
        let kept = Cholesky::dense(&dense(1.0)).unwrap();
        assert!(matches!(kept, Cholesky::Dense(_)));
        let again = Cholesky::dense_reusing(&dense(2.0), Some(kept)).unwrap();
        let new = Cholesky::dense(&dense(2.0)).unwrap();
        let (x, y) = (again.solve(&b), new.solve(&b));
        assert!(x.iter().all(|v| v.is_finite()));
        assert_eq!(x, y);
    }

    #[test]
    fn a_factor_bordered_to_a_multiple_of_16_solves_as_faers_own_bit_for_bit() {
        assert_eq!(
            [13, 16, 17, 28, 29, 31, 32, 60, 61, 63, 64, 93, 95].map(padded),
            [13, 16, 17, 28, 32, 32, 32, 60, 64, 64, 64, 96, 96]
        );
        // Dense matrices (no envelope) with junk in their upper triangles; each in new
        // storage and in the storage of a factor of another size, which a bordered one
        // must refill.
        let matrix = |n: usize, s: f64| {
            DMatrix::from_fn(n, n, |i, j| {
                if i == j {
                    n as f64 + s
                } else if j > i {
                    f64::NAN
                } else {
                    (s + (i * 7 + j * 3) as f64 * 0.13).sin()
                }
            })
        };
        let mut kept = None;
        for n in [29, 30, 31, 45, 47, 60, 61, 62, 63, 64, 77, 79, 93, 95] {
            let m = matrix(n, 0.5);
            let b = DMatrix::from_fn(n, 3, |i, j| ((i + 5 * j) as f64 * 0.4).cos());
            // faer's own, on the matrix as it is (its lower triangle).
            let lower = DMatrix::from_fn(n, n, |i, j| if i >= j { m[(i, j)] } else { 0.0 });
            let own = faer::MatRef::from_column_major_slice(lower.as_slice(), n, n)
                .llt(faer::Side::Lower)
                .unwrap();
            let mut expected = b.clone();
            own.solve_in_place_with_conj(
                Conj::No,
                faer::MatMut::from_column_major_slice_mut(expected.as_mut_slice(), n, 3),
            );
            let mut expected_vector = b.column(1).clone_owned();
            own.solve_in_place_with_conj(
                Conj::No,
                faer::MatMut::from_column_major_slice_mut(expected_vector.as_mut_slice(), n, 1),
            );
            for c in [
                Cholesky::dense(&m).unwrap(),
                Cholesky::dense_reusing(&m, kept.take()).unwrap(),
            ] {
                let Cholesky::Dense(d) = &c else {
                    panic!("{n}: a dense matrix takes the dense factor");
                };
                assert_eq!(d.l.nrows(), padded(n));
                assert_eq!(c.solve(&b), expected, "{n}");
                let mut x = b.column(1).clone_owned();
                c.solve_vector(x.as_mut_slice());
                assert_eq!(x, expected_vector, "{n}");
                kept = Some(c);
            }
        }
        // The border is refilled in storage whose last factor's rows there are large.
        let b = DMatrix::from_fn(63, 2, |i, j| ((i + 5 * j) as f64 * 0.4).cos());
        let large = Cholesky::dense(&(matrix(64, 0.5) * 1e6)).unwrap();
        let again = Cholesky::dense_reusing(&matrix(63, 0.5), Some(large)).unwrap();
        let new = Cholesky::dense(&matrix(63, 0.5)).unwrap();
        assert_eq!(again.solve(&b), new.solve(&b));
    }

    #[test]
    fn a_trailing_solve_gives_the_whole_solves_last_rows_bit_for_bit() {
        // faer's splittings: the trailing block of a window's 60 and 63 poses' systems is
        // their last 4 rows; 63 rows have none between 4 and the whole, nor do 66 rows.
        assert_eq!(
            [
                (60, 3),
                (63, 3),
                (63, 5),
                (66, 3),
                (64, 17),
                (100, 3),
                (4, 1)
            ]
            .map(|(n, need)| faer_trailing_block(n, need)),
            [4, 4, 63, 66, 32, 4, 4]
        );
        // Dense and envelope factors of every size to 130, a block of three columns of the
        // identity (fewer at the end) at every first row, and a column of another
        // right-hand side zero above it: the trailing solve's rows are the whole solve's,
        // to the last bit.
        for n in 1..=130 {
            let dense = DMatrix::from_fn(n, n, |i, j| {
                if i == j {
                    n as f64 + 1.5
                } else {
                    ((i * 7 + j * 3) as f64 * 0.13 + (i.max(j) * 5) as f64 * 0.07).sin()
                }
            });
            let mut factors = vec![Cholesky::dense(&dense).unwrap()];
            if n >= 40 {
                factors.push(Cholesky::dense(&banded(n)).unwrap());
                assert!(matches!(factors[1], Cholesky::Envelope(_)), "{n}");
            }
            for c in &factors {
                for from in 0..n {
                    let w = 3.min(n - from);
                    let b = DMatrix::from_fn(n, w + 1, |i, j| match (i >= from, j < w) {
                        (false, _) => 0.0,
                        (true, true) => f64::from(u8::from(i == from + j)),
                        (true, false) => ((i * 3) as f64 * 0.29).cos(),
                    });
                    let whole = c.solve(&b);
                    let start = c.trailing_start(from);
                    assert!(start <= from, "{n} {from}");
                    let mut x = b.rows(start, n - start).into_owned();
                    c.solve_trailing_matrix(start, &mut x);
                    let rows = whole.rows(start, n - start);
                    let bits = |m: &DMatrix<f64>| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&x), bits(&rows.into_owned()), "{n} {from} {start}");
                    if matches!(c, Cholesky::Envelope(_)) {
                        assert_eq!(start, from);
                    }
                }
            }
        }
    }

    #[test]
    fn the_envelope_factor_solves_like_the_dense_one() {
        let m = banded(60);
        let c = Cholesky::dense(&m).unwrap();
        assert!(
            matches!(c, Cholesky::Envelope(_)),
            "a banded matrix takes the envelope"
        );
        let b = DMatrix::from_fn(60, 3, |i, j| ((i + 3 * j) as f64 * 0.3).sin());
        let x = c.solve(&b);
        assert!((&m * &x - &b).amax() < 1e-10);
        // A dense matrix does not.
        let full = &m + DMatrix::from_fn(60, 60, |i, j| 0.01 / (1.0 + (i + j) as f64));
        assert!(matches!(
            Cholesky::dense(&full).unwrap(),
            Cholesky::Dense(_)
        ));
        // An indefinite matrix is refused on either path.
        let mut bad = m.clone();
        bad[(30, 30)] = -1.0;
        assert!(Cholesky::dense(&bad).is_none());
    }
}
