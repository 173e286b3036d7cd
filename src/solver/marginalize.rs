//! Marginalisation by the Schur complement.
//!
//! The factors touching the states to remove (`m`) are linearised at the current estimate
//! and stacked into normal equations over `m` and the states they connect to (`r`):
//!
//! ```text
//! [ H_mm  H_mr ] [δm]   [b_m]
//! [ H_rm  H_rr ] [δr] = [b_r],    b = −g = −Σ Jᵢᵀ rᵢ
//!
//! H_p = H_rr − H_rm H_mm⁻¹ H_mr,   b_p = b_r − H_rm H_mm⁻¹ b_m
//! ```
//!
//! `(H_p, b_p)` is the information the removed factors carry about `r`. It is stored as a
//! [`LinearPrior`] in square-root form `(J, r₀)` with `JᵀJ = H_p` and `Jᵀr₀ = −b_p`, from a
//! Cholesky factorisation with diagonal pivoting that stops at the rank of `H_p` (see
//! [`square_root`]), and `H_p` itself is kept as the prior's information.

use super::factors::{Factor, Key, LinearPrior, LinearizationPoints, States};
use super::linearize::{normal_equations_made_in, Ordering};
use super::normal_equations::{reshape, reshape_vector, NormalEquations};
use super::problem::CompileStorage;
use super::product::product_into;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use std::collections::BTreeSet;

/// The dense matrices and vectors a marginalisation computes in, kept with its compile
/// storage ([`CompileStorage`]) so that each marginalisation refills the last one's: the
/// removed and cross blocks of `H` (which its normal equations hold whole), `H_mm⁻¹` and its
/// factor, the products of the Schur complement, the square root's work, and the prior's
/// shift.
#[derive(Debug, Clone, Default)]
pub struct MarginalScratch {
    hmm: DMatrix<f64>,
    hrm: DMatrix<f64>,
    hmr: DMatrix<f64>,
    hmm_inv: DMatrix<f64>,
    factor: DMatrix<f64>,
    /// `H_rm H_mm⁻¹`.
    t: DMatrix<f64>,
    product: DMatrix<f64>,
    tg: DVector<f64>,
    gp: DVector<f64>,
    a: DMatrix<f64>,
    perm: Vec<usize>,
    delta: DVector<f64>,
    shift: DVector<f64>,
    hd: DVector<f64>,
    /// The storage of the prior last replaced ([`MarginalScratch::recycle_prior`]), for the
    /// next one: its keys' list, its points' list (empty) and the points by size, its square
    /// root and its information.
    keys: Vec<Key>,
    x_lin: Vec<DVector<f64>>,
    points: [Vec<DVector<f64>>; 2],
    jacobian: DMatrix<f64>,
    r0: DVector<f64>,
    hp: DMatrix<f64>,
    g0: DVector<f64>,
}

impl MarginalScratch {
    /// Keeps the storage of `prior`, which a new one replaces, for the next marginalisation's
    /// prior.
    pub(crate) fn recycle_prior(&mut self, prior: LinearPrior) {
        let LinearPrior {
            keys,
            mut x_lin,
            jacobian,
            r0,
            information,
        } = prior;
        self.keys = keys;
        for x in x_lin.drain(..) {
            if let Some(pool) = self.points.get_mut(x.len().wrapping_sub(2)) {
                pool.push(x);
            }
        }
        self.x_lin = x_lin;
        self.jacobian = jacobian;
        self.r0 = r0;
        if let Some((hp, g0)) = information {
            self.hp = hp;
            self.g0 = g0;
        }
    }

    /// A state's value as [`States::value`] gives it, in a kept vector of its size.
    fn point(&mut self, states: &States, points: &LinearizationPoints, k: Key) -> DVector<f64> {
        let n = k.dim();
        let mut x = self.points[n - 2]
            .pop()
            .unwrap_or_else(|| DVector::zeros(n));
        match points.get(&k) {
            Some(p) => x.copy_from(p),
            None => states.value_into(k, &mut x),
        }
        x
    }
}

/// Eigenvalues below this fraction of the largest are treated as zero.
const RELATIVE_EIGEN_THRESHOLD: f64 = 1e-12;

/// A Cholesky factor whose smallest squared pivot is below this fraction of the largest
/// diagonal entry is not trusted to be of full rank: the eigendecomposition decides.
const CHOLESKY_RELATIVE_PIVOT: f64 = 1e-9;

/// The pivoted factorisation of a prior's information stops when no pivot left exceeds
/// this fraction of the largest diagonal entry (the eigenvalue threshold's counterpart).
const RELATIVE_PIVOT_THRESHOLD: f64 = 1e-12;

/// Pseudo-inverse of a symmetric positive semi-definite `h` into `out`: the inverse from its
/// Cholesky factor when it is clearly of full rank (see [`CHOLESKY_RELATIVE_PIVOT`]), else
/// from its eigendecomposition with the eigenvalues below a relative threshold dropped.
/// `factor` is the Cholesky factor's storage; in the first case both are refilled in their
/// storage (the eigendecomposition allocates).
fn pseudo_inverse_into(h: &DMatrix<f64>, out: &mut DMatrix<f64>, factor: &mut DMatrix<f64>) {
    let n = h.nrows();
    reshape(factor, n, n);
    factor.copy_from(h);
    let matrix = std::mem::replace(factor, DMatrix::zeros(0, 0));
    if let Some(chol) = positive_definite_cholesky(matrix) {
        // The inverse as the factorisation's own: the identity solved in place.
        reshape(out, n, n);
        out.fill_with_identity();
        chol.solve_mut(out);
        *factor = chol.unpack_dirty();
        return;
    }
    let eig = SymmetricEigen::new(h.clone());
    let max = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let inv = eig.eigenvalues.map(|l| {
        if l > RELATIVE_EIGEN_THRESHOLD * max && l > 0.0 {
            1.0 / l
        } else {
            0.0
        }
    });
    *out = &eig.eigenvectors * DMatrix::from_diagonal(&inv) * eig.eigenvectors.transpose();
}

#[cfg(test)]
/// Marginalises `remove` out of `factors` (which must include every factor touching
/// `remove`), at `states`. Returns the prior on the states the factors connect to, or
/// `None` when they connect to nothing else.
pub fn marginalize(
    states: &States,
    factors: &[&Factor],
    remove: &BTreeSet<Key>,
) -> Option<LinearPrior> {
    marginalize_fej(states, factors, remove, &LinearizationPoints::new())
}

/// As [`marginalize`], with first-estimate Jacobians: the keys in `points` are linearised
/// there, and the new prior keeps those points as its own linearisation point (the other
/// kept keys get their current value). The Schur complement gives the gradient at the
/// current values; the prior is re-expressed around its linearisation point to first order,
/// `r₀ = r₀' − J (x ⊟ x_lin)`.
pub fn marginalize_fej(
    states: &States,
    factors: &[&Factor],
    remove: &BTreeSet<Key>,
    points: &LinearizationPoints,
) -> Option<LinearPrior> {
    let remove: Vec<Key> = remove.iter().copied().collect();
    marginalize_fej_in(
        states,
        factors,
        &remove,
        points,
        &mut CompileStorage::default(),
    )
}

/// [`marginalize_fej`] with `remove` a sorted list of distinct keys and its problem
/// compiled in `storage` (see [`CompileStorage`]).
pub fn marginalize_fej_in(
    states: &States,
    factors: &[&Factor],
    remove: &[Key],
    points: &LinearizationPoints,
    storage: &mut CompileStorage,
) -> Option<LinearPrior> {
    debug_assert!(
        remove.windows(2).all(|w| w[0] < w[1]),
        "sorted and distinct"
    );
    // The kept keys, sorted and distinct: the ids the factors touch, poses before landmarks
    // as keys sort, less the removed ones.
    let mut keep = std::mem::take(&mut storage.marginal().keys);
    keep.clear();
    let touched = storage.ordering();
    touched.touched_ids(factors);
    keep.extend(
        (touched.poses.iter().map(|&p| Key::Pose(p)))
            .chain(touched.landmarks.iter().map(|&l| Key::Landmark(l)))
            .filter(|k| remove.binary_search(k).is_err()),
    );
    if keep.is_empty() {
        return None;
    }
    let entries = std::mem::take(&mut storage.ordering().entries);
    let ordering =
        Ordering::from_keys_in(remove.iter().chain(keep.iter()).copied(), factors, entries);
    let ne = normal_equations_made_in(states, factors, &ordering, points, storage, |p, old| {
        NormalEquations::new_whole_in(p.dim(), old)
    });
    let nm: usize = remove.iter().map(|k| k.dim()).sum();
    let nr = ordering.dim - nm;
    ordering.recycle(storage.ordering());
    let m = storage.marginal();
    let h = ne
        .whole()
        .expect("a marginalisation's system is kept whole");
    let g = ne.gradient();

    // H_p = H_rr − H_rm H_mm⁻¹ H_mr, symmetrised.
    let mut hp = std::mem::take(&mut m.hp);
    reshape(&mut hp, nr, nr);
    hp.copy_from(&h.view((nm, nm), (nr, nr)));
    reshape(&mut m.hmm, nm, nm);
    m.hmm.copy_from(&h.view((0, 0), (nm, nm)));
    reshape(&mut m.hrm, nr, nm);
    m.hrm.copy_from(&h.view((nm, 0), (nr, nm)));
    pseudo_inverse_into(&m.hmm, &mut m.hmm_inv, &mut m.factor);
    product_into(&mut m.t, &m.hrm, &m.hmm_inv);
    reshape(&mut m.hmr, nm, nr);
    m.hrm.transpose_to(&mut m.hmr);
    product_into(&mut m.product, &m.t, &m.hmr);
    for (h, p) in hp.as_mut_slice().iter_mut().zip(m.product.as_slice()) {
        *h -= p;
    }
    // Each pair of mirrored entries to their mean (on the diagonal an entry with itself).
    let h = hp.as_mut_slice();
    for c in 0..nr {
        for r in c..nr {
            let (lower, upper) = (r + c * nr, c + r * nr);
            let v = 0.5 * (h[lower] + h[upper]);
            h[lower] = v;
            h[upper] = v;
        }
    }
    // g_p = g_r − H_rm H_mm⁻¹ g_m  (= −b_p)
    reshape_vector(&mut m.tg, nr);
    m.tg.gemm(1.0, &m.t, &g.rows(0, nm), 0.0);
    reshape_vector(&mut m.gp, nr);
    m.gp.copy_from(&g.rows(nm, nr));
    m.gp -= &m.tg;

    let (jacobian, r0) = square_root_in(
        &hp,
        &m.gp,
        &mut m.a,
        &mut m.perm,
        std::mem::take(&mut m.jacobian),
        std::mem::take(&mut m.r0),
    )?;
    let keys = keep;
    let mut x_lin = std::mem::take(&mut m.x_lin);
    x_lin.clear();
    for &k in &keys {
        let x = m.point(states, points, k);
        x_lin.push(x);
    }
    let mut prior = LinearPrior {
        keys,
        x_lin,
        jacobian,
        r0,
        information: None,
    };
    prior.delta_into(states, &mut m.delta);
    reshape_vector(&mut m.shift, prior.r0.len());
    m.shift.gemm(1.0, &prior.jacobian, &m.delta, 0.0);
    prior.r0 -= &m.shift;
    // Around x_lin the gradient is Jᵀr₀ = g_p − H_p (x ⊟ x_lin).
    reshape_vector(&mut m.hd, nr);
    m.hd.gemm(1.0, &hp, &m.delta, 0.0);
    let mut g0 = std::mem::take(&mut m.g0);
    reshape_vector(&mut g0, nr);
    g0.copy_from(&m.gp);
    g0 -= &m.hd;
    prior.information = Some((hp, g0));
    storage.keep_normal_equations(ne);
    Some(prior)
}

/// The diagonal of a square `m`, in order (read in place: `DMatrix::diagonal` copies it).
fn diagonal(m: &DMatrix<f64>) -> impl Iterator<Item = f64> + '_ {
    (0..m.nrows()).map(|i| m[(i, i)])
}

/// The Cholesky factorisation of a symmetric `h` when every squared pivot is above
/// [`CHOLESKY_RELATIVE_PIVOT`] times its largest diagonal entry: a pivot is at least the
/// smallest eigenvalue, so such an `h` is of full rank in every direction an
/// eigendecomposition would keep. `None` otherwise.
fn positive_definite_cholesky(h: DMatrix<f64>) -> Option<nalgebra::Cholesky<f64, nalgebra::Dyn>> {
    let max_diagonal = diagonal(&h).fold(0.0, f64::max);
    let chol = nalgebra::Cholesky::new(h)?;
    let smallest_pivot = diagonal(chol.l_dirty())
        .map(|d| d * d)
        .fold(f64::INFINITY, f64::min);
    (smallest_pivot > CHOLESKY_RELATIVE_PIVOT * max_diagonal).then_some(chol)
}

/// The information `H_p` with gradient `g_p` in square-root form `(J, r₀)`, `JᵀJ = H_p`,
/// `Jᵀr₀ = g_p`; `None` when `H_p` holds no information.
///
/// `H_p` is positive semi-definite and often singular: a pose that saw only one of the
/// removed landmarks learns two of its three directions, a prior without the gauge nothing
/// about the global frame. The factor is Cholesky's with diagonal pivoting,
/// `P H_p Pᵀ = L Lᵀ`, stopped when the largest pivot left is below a relative threshold of
/// the largest diagonal entry (the rest of `H_p` is then zero to rounding): it reveals the
/// rank as an eigendecomposition would, at a tenth of its cost. With `k` pivots taken,
/// `J = Lᵀ P` (`k × n`) and `r₀` solves `L₁₁ r₀ = (P g_p)₁..k`.
#[cfg(test)]
fn square_root(hp: &DMatrix<f64>, gp: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
    square_root_in(
        hp,
        gp,
        &mut DMatrix::zeros(0, 0),
        &mut Vec::new(),
        DMatrix::zeros(0, 0),
        DVector::zeros(0),
    )
}

/// [`square_root`] with its work matrix in `a` and the pivots in `perm` (both refilled), and
/// `J` and `r₀` in the storage of `jacobian` and `r0`.
fn square_root_in(
    hp: &DMatrix<f64>,
    gp: &DVector<f64>,
    a: &mut DMatrix<f64>,
    perm: &mut Vec<usize>,
    mut jacobian: DMatrix<f64>,
    mut r0: DVector<f64>,
) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let n = hp.nrows();
    let max_diagonal = diagonal(hp).fold(0.0, f64::max);
    if !(max_diagonal > 0.0 && max_diagonal.is_finite()) {
        return None;
    }
    let threshold = RELATIVE_PIVOT_THRESHOLD * max_diagonal;
    reshape(a, n, n);
    a.copy_from(hp);
    perm.clear();
    perm.extend(0..n);
    let mut rank = n;
    for j in 0..n {
        let diagonal = a.as_slice();
        let (p, pivot) = (j..n)
            .map(|i| (i, diagonal[i + i * n]))
            .fold((j, f64::NEG_INFINITY), |m, x| if x.1 > m.1 { x } else { m });
        if pivot.is_nan() || pivot <= threshold {
            rank = j;
            break;
        }
        if p != j {
            swap_symmetric_lower(a, j, p);
            perm.swap(j, p);
        }
        let d = pivot.sqrt();
        let column = &mut a.as_mut_slice()[j * n..(j + 1) * n];
        column[j] = d;
        for x in &mut column[j + 1..] {
            *x /= d;
        }
        // The trailing block's lower triangle minus the new column's outer product (the
        // upper one would hold the same values: `H_p` is exactly symmetric, and each
        // mirrored pair is updated by the same product).
        // Column-major: column `j` and each later column as slices, the same products in
        // the same order as indexing would take them.
        let (head, tail) = a.as_mut_slice().split_at_mut((j + 1) * n);
        let column_j = &head[j * n..];
        for (c, column_c) in (j + 1..n).zip(tail.chunks_exact_mut(n)) {
            let lc = column_j[c];
            for (x, &y) in column_c[c..].iter_mut().zip(&column_j[c..]) {
                *x -= y * lc;
            }
        }
    }
    if rank == 0 {
        return None;
    }
    reshape(&mut jacobian, rank, n);
    // Column-major slices throughout: the same entries and products as indexing.
    let factor = a.as_slice();
    let j_entries = jacobian.as_mut_slice();
    j_entries.fill(0.0);
    for (i, &col) in perm.iter().enumerate() {
        for r in 0..rank.min(i + 1) {
            j_entries[r + col * rank] = factor[i + r * n];
        }
    }
    reshape_vector(&mut r0, rank);
    let r = r0.as_mut_slice();
    r.fill(0.0);
    for i in 0..rank {
        let mut sum = gp[perm[i]];
        for k in 0..i {
            sum -= factor[i + k * n] * r[k];
        }
        r[i] = sum / factor[i + i * n];
    }
    Some((jacobian, r0))
}

/// Swaps rows and columns `j < p` of a symmetric matrix held in its lower triangle, whose
/// columns before `j` (the factor so far) swap their rows: every entry on or below the
/// diagonal becomes what a full swap of rows and columns would put there.
fn swap_symmetric_lower(a: &mut DMatrix<f64>, j: usize, p: usize) {
    debug_assert!(j < p);
    for k in 0..j {
        a.swap((j, k), (p, k));
    }
    a.swap((j, j), (p, p));
    for k in j + 1..p {
        a.swap((k, j), (p, k));
    }
    for k in p + 1..a.nrows() {
        a.swap((k, j), (k, p));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::linearize::{normal_equations, Ordering};
    use approx::assert_relative_eq;
    use nalgebra::Vector2;

    #[test]
    fn a_swap_in_the_lower_triangle_is_a_full_swap_of_rows_and_columns() {
        let n = 7;
        let a = DMatrix::from_fn(n, n, |i, j| {
            let (i, j) = (i.max(j), i.min(j));
            (i * 10 + j) as f64
        });
        for j in 0..n {
            for p in j + 1..n {
                let mut full = a.clone();
                full.swap_rows(j, p);
                full.swap_columns(j, p);
                let mut lower = a.clone();
                swap_symmetric_lower(&mut lower, j, p);
                for c in 0..n {
                    for r in c..n {
                        assert_eq!(lower[(r, c)], full[(r, c)], "swap {j} {p} at ({r}, {c})");
                    }
                }
            }
        }
    }

    /// A linear-Gaussian chain over 2-D states: random linear factors between neighbours
    /// and an anchor on the first.
    fn linear_problem() -> (States, Vec<Factor>) {
        let n = 6;
        let mut states = States::default();
        for i in 0..n {
            states
                .landmarks
                .insert(i, Vector2::new(0.1 * i as f64, -0.2 * i as f64));
        }
        let value = |seed: usize| ((seed as f64) * 12.9898).sin() * 43.758 % 1.0;
        let mut factors = Vec::new();
        let mut seed = 1;
        let mut linear = |keys: Vec<Key>, factors: &mut Vec<Factor>| {
            let cols = 2 * keys.len();
            let rows = cols + 1;
            let jacobian = DMatrix::from_fn(rows, cols, |_, _| {
                seed += 1;
                value(seed) * 3.0
            }) + DMatrix::from_fn(rows, cols, |i, j| if i == j { 2.0 } else { 0.0 });
            let r0 = DVector::from_fn(rows, |_, _| {
                seed += 1;
                value(seed)
            });
            let x_lin = keys
                .iter()
                .map(|&k| DVector::from_element(k.dim(), 0.3))
                .collect();
            factors.push(Factor::Linear(LinearPrior {
                keys,
                x_lin,
                jacobian,
                r0,
                information: None,
            }));
        };
        linear(vec![Key::Landmark(0)], &mut factors);
        for i in 0..n - 1 {
            linear(vec![Key::Landmark(i), Key::Landmark(i + 1)], &mut factors);
        }
        // A loop closure so that the marginal is dense over several states.
        linear(vec![Key::Landmark(0), Key::Landmark(4)], &mut factors);
        linear(vec![Key::Landmark(1), Key::Landmark(3)], &mut factors);
        (states, factors)
    }

    /// Solves a linear problem exactly: one Gauss–Newton step.
    fn solve(states: &mut States, factors: &[&Factor]) -> (Ordering, DMatrix<f64>) {
        let ordering = Ordering::new(factors, &BTreeSet::new());
        let ne = normal_equations(states, factors, &ordering);
        let h = ne.to_dense();
        let delta = h.clone().cholesky().unwrap().solve(&(-ne.gradient()));
        for (&k, &o) in ordering.offsets.iter() {
            states.retract(k, &delta.as_slice()[o..o + k.dim()]);
        }
        (ordering, h.try_inverse().unwrap())
    }

    /// `B Bᵀ` of rank `k`: `B` (`n × k`) holds an identity in rows `n − k .. n` (so the
    /// pivots must be searched for) plus fixed pseudo-random entries of a third, scaled.
    fn low_rank(n: usize, k: usize, scale: f64) -> DMatrix<f64> {
        let b = DMatrix::from_fn(n, k, |i, j| {
            let unit = if i + k == n + j { 1.0 } else { 0.0 };
            scale * (unit + 0.3 * ((7 * i + 13 * j + 1) as f64).sin())
        });
        &b * b.transpose()
    }

    #[test]
    fn the_square_root_reveals_the_rank() {
        for (n, k) in [(6, 6), (9, 7), (9, 6), (5, 1)] {
            let h = low_rank(n, k, 30.0);
            // A gradient in the range of H, as a marginalisation's is.
            let g = &h * DVector::from_fn(n, |i, _| 0.1 * (i as f64) - 0.2);
            let (j, r0) = square_root(&h, &g).expect("information");
            assert_eq!(j.nrows(), k, "rank of {n} x {n} with rank {k}");
            assert_relative_eq!(j.transpose() * &j, h, epsilon = 1e-9 * h.amax());
            assert_relative_eq!(j.transpose() * &r0, g, epsilon = 1e-9 * g.amax());
        }
        // Nothing to keep.
        assert!(square_root(&DMatrix::zeros(3, 3), &DVector::zeros(3)).is_none());
    }

    #[test]
    fn marginalising_gives_the_full_solution_on_a_linear_problem() {
        let (states, factors) = linear_problem();
        let all: Vec<&Factor> = factors.iter().collect();
        let mut full = states.clone();
        let (full_order, full_cov) = solve(&mut full, &all);

        // Marginalise states 0 and 1 at the initial (arbitrary) point, then solve the rest.
        let remove: BTreeSet<Key> = [Key::Landmark(0), Key::Landmark(1)].into_iter().collect();
        let touching: Vec<&Factor> = all
            .iter()
            .copied()
            .filter(|f| remove.iter().any(|&k| f.touches(k)))
            .collect();
        let prior = Factor::Linear(marginalize(&states, &touching, &remove).unwrap());
        let mut rest: Vec<&Factor> = all
            .iter()
            .copied()
            .filter(|f| !remove.iter().any(|&k| f.touches(k)))
            .collect();
        rest.push(&prior);
        let mut reduced = states.clone();
        let (red_order, red_cov) = solve(&mut reduced, &rest);

        for i in 2..6 {
            assert_relative_eq!(reduced.landmark(i), full.landmark(i), epsilon = 1e-9);
            let (a, b) = (
                full_order.offsets[&Key::Landmark(i)],
                red_order.offsets[&Key::Landmark(i)],
            );
            for j in 2..6 {
                let (c, d) = (
                    full_order.offsets[&Key::Landmark(j)],
                    red_order.offsets[&Key::Landmark(j)],
                );
                assert_relative_eq!(
                    full_cov.view((a, c), (2, 2)).into_owned(),
                    red_cov.view((b, d), (2, 2)).into_owned(),
                    epsilon = 1e-9
                );
            }
        }
        // Objective values agree up to the constant of the removed states' optimum.
        assert!(prior.chi2(&reduced).is_finite());
    }

    #[test]
    fn marginalising_twice_matches_marginalising_once() {
        let (states, factors) = linear_problem();
        let all: Vec<&Factor> = factors.iter().collect();
        let touching = |fs: &[&'_ Factor], k: &BTreeSet<Key>| -> Vec<usize> {
            fs.iter()
                .enumerate()
                .filter(|(_, f)| k.iter().any(|&key| f.touches(key)))
                .map(|(i, _)| i)
                .collect()
        };
        let both: BTreeSet<Key> = [Key::Landmark(0), Key::Landmark(1)].into_iter().collect();
        let idx = touching(&all, &both);
        let sel: Vec<&Factor> = idx.iter().map(|&i| all[i]).collect();
        let once = marginalize(&states, &sel, &both).unwrap();

        let first: BTreeSet<Key> = [Key::Landmark(0)].into_iter().collect();
        let idx = touching(&all, &first);
        let sel: Vec<&Factor> = idx.iter().map(|&i| all[i]).collect();
        let p1 = Factor::Linear(marginalize(&states, &sel, &first).unwrap());
        let second: BTreeSet<Key> = [Key::Landmark(1)].into_iter().collect();
        let mut sel: Vec<&Factor> = all
            .iter()
            .copied()
            .filter(|f| !f.touches(Key::Landmark(0)) && f.touches(Key::Landmark(1)))
            .collect();
        sel.push(&p1);
        let twice = marginalize(&states, &sel, &second).unwrap();

        let h = |p: &LinearPrior| {
            let keys: Vec<Key> = p.keys.clone();
            (
                keys,
                p.jacobian.transpose() * &p.jacobian,
                p.jacobian.transpose() * &p.r0,
            )
        };
        let (k1, h1, g1) = h(&once);
        let (k2, h2, g2) = h(&twice);
        assert_eq!(k1, k2);
        assert_relative_eq!(h1, h2, epsilon = 1e-9);
        assert_relative_eq!(g1, g2, epsilon = 1e-9);
        // Each prior keeps its Schur complement as its information, the one its square root
        // stands for: JᵀJ and Jᵀr₀.
        for (p, h, g) in [(&once, &h1, &g1), (&twice, &h2, &g2)] {
            let (hk, gk) = p
                .information
                .as_ref()
                .expect("a marginal keeps its information");
            assert_relative_eq!(hk, h, epsilon = 1e-9 * h.amax());
            assert_relative_eq!(gk, g, epsilon = 1e-9 * g.amax().max(1.0));
        }
    }
}
