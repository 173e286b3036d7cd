//! The prior of a window that keeps its map, in covariance form.
//!
//! A window that keeps its landmarks marginalises only poses. The prior left behind then
//! spans every landmark that a marginalised pose observed: the map, correlated the way
//! EKF-SLAM correlates it. Held as information, solving the window with it would cost a
//! dense factorisation over the whole map at every step. Held as a Gaussian in covariance
//! form over its keys `A`,
//!
//! ```text
//! δ = x ⊟ x_lin ~ N(m, Σ)        (x_lin: each key's first estimate, kept for FEJ)
//! ```
//!
//! the window needs only the marginal over the keys `K` it touches (the landmarks its poses
//! observe, the oldest pose), `N(m_K, Σ_KK)`: the rest `U` of the map enters the window's
//! problem through nothing else, so eliminating it is exact and costs a `|K|`-sized
//! factorisation. After the solve the map follows the window by conditioning,
//! `δ_U = m_U + Σ_UK Σ_KK⁻¹ (δ_K − m_K)` ([`MapPrior::condition`]).
//!
//! Marginalising the oldest pose `p₀` with the factors `F` that touch it, linearised as
//! `r(δ) = c + J_A δ_A + J_B δ_B` (`B`: the keys of `F` not yet in the prior — `p₀` itself
//! unless odometry put it there, the next pose, landmarks first seen from `p₀`), splits the
//! joint Gaussian into two exact parts ([`MapPrior::absorb`]):
//!
//! ```text
//! A | F:  the residual projected onto the left null space of J_B, Q₂ᵀ(c + J_A δ_A), is an
//!         ordinary Kalman update of N(m, Σ) (B drops out of it);
//! B | A:  δ_B = −H_BB⁻¹ J_Bᵀ (c + J_A δ_A) + w,  w ~ N(0, H_BB⁻¹),  H_BB = J_BᵀJ_B,
//! ```
//!
//! which appends `B` to the Gaussian; `p₀` is then marginalised by dropping its rows, as is
//! any landmark the map budget retires ([`MapPrior::remove`]). Every step costs `O(|A|²)`.
//! With first-estimate Jacobians, every factor touching a key of the prior is linearised at
//! the key's `x_lin`; without them the prior is re-centred at the current estimate first
//! (an exact change of variables here, since `⊟` is a subtraction) and every Jacobian is
//! taken at the current estimate.
//!
//! A state that `F` and the prior leave partly undetermined (a pose that sees a single
//! mapped landmark and no odometry) has no covariance. Such a marginalisation keeps the
//! exact update of `A` and appends only what `F` determines: the observations of landmarks
//! first seen from that pose are not carried into the prior (those landmarks stay in the
//! window and join the prior with their next observer).

use super::window::Kept;
use crate::geometry::Pose2;
use crate::solver::{reshape, reshape_vector, symmetrize};
use crate::solver::{Factor, Key, LinearPrior, LinearizationPoints, States};
use nalgebra::{
    Cholesky, DMatrix, DMatrixView, DVector, DVectorView, DVectorViewMut, Dyn, Vector2,
};
use std::collections::{BTreeSet, HashMap};

/// At most this many spare first-estimate points of each size are kept for keys that join
/// the prior or a marginal.
const SPARE_POINTS: usize = 64;

/// The Gaussian over the marginalised past: keys, their first estimates, mean and covariance
/// of `δ = x ⊟ x_lin`.
#[derive(Debug, Clone, Default)]
pub struct MapPrior {
    keys: Vec<Key>,
    /// Each key's offset in `mean` and `cov`.
    offsets: HashMap<Key, usize>,
    /// Each key's first estimate `x_lin`.
    x_lin: LinearizationPoints,
    mean: DVector<f64>,
    cov: DMatrix<f64>,
    /// The storage of the prior's algebra, kept from step to step (no result depends on
    /// what it holds; a clone starts with none).
    scratch: Kept<Scratch>,
    /// Counts the changes to the Gaussian ([`Self::absorb`], [`Self::remove`]): what is
    /// computed from it at one version holds as long as the version does.
    version: u64,
}

/// One factor linearised: its number of residual rows, where its residual starts in
/// [`Scratch::values`], and its Jacobian blocks' range in [`Scratch::blocks`].
#[derive(Debug, Clone)]
struct Row {
    n: usize,
    residual: usize,
    blocks: std::ops::Range<usize>,
}

/// What the prior's algebra computes in, refilled in place: the linearised factors (each
/// Jacobian block column-major in `values`, by key and offset), the keys and column
/// offsets of the stacked system `(c, J_A, J_B)`, index lists, and the matrices and vectors
/// of the update, the marginal, the conditional mean and the posterior blocks.
#[derive(Debug, Default)]
struct Scratch {
    rows: Vec<Row>,
    blocks: Vec<(Key, usize)>,
    values: Vec<f64>,
    a_keys: Vec<Key>,
    b_keys: Vec<Key>,
    a_at: HashMap<Key, usize>,
    b_at: HashMap<Key, usize>,
    c: DVector<f64>,
    ja: DMatrix<f64>,
    jb: DMatrix<f64>,
    /// Offsets of the touched prior keys' dimensions, of a key list's dimensions.
    cols: Vec<usize>,
    idx: Vec<usize>,
    /// Per dimension of the prior: whether it belongs to a known key.
    known: Vec<bool>,
    rest: Vec<Key>,
    /// First-estimate points no key holds any more (of keys that left the prior, of an old
    /// marginal), by size: a pose's, a landmark's ([`Scratch::take_point`]).
    pose_points: Vec<DVector<f64>>,
    landmark_points: Vec<DVector<f64>>,
    // The update's matrices (names as in `update`).
    jbt: DMatrix<f64>,
    hbb: DMatrix<f64>,
    hbb_inv: DMatrix<f64>,
    /// `J_B` reduced by Householder reflections, which `(qc, qja)` = `(c, J_A)` went through.
    qr: DMatrix<f64>,
    qc: DVector<f64>,
    qja: DMatrix<f64>,
    jp: DMatrix<f64>,
    jpt: DMatrix<f64>,
    cp: DVector<f64>,
    sigma_nc: DMatrix<f64>,
    w: DMatrix<f64>,
    w_c: DMatrix<f64>,
    s: DMatrix<f64>,
    m_c: DVector<f64>,
    innovation: DVector<f64>,
    wt: DMatrix<f64>,
    wws: DMatrix<f64>,
    gain: DMatrix<f64>,
    g_cols: DMatrix<f64>,
    g_cols_t: DMatrix<f64>,
    g0: DVector<f64>,
    mean_b: DVector<f64>,
    sigma_cn: DMatrix<f64>,
    cov_ba: DMatrix<f64>,
    cov_ba_c: DMatrix<f64>,
    cov_bb: DMatrix<f64>,
    cov_next: DMatrix<f64>,
    mean_next: DVector<f64>,
    vec_n: DVector<f64>,
    vec_r: DVector<f64>,
    // The marginal's, the conditional mean's and the posterior blocks'.
    skk: DMatrix<f64>,
    d: DVector<f64>,
    suu: DMatrix<f64>,
    sku: DMatrix<f64>,
    t: DMatrix<f64>,
    skut: DMatrix<f64>,
    tpt: DMatrix<f64>,
    tp: DMatrix<f64>,
    prod: DMatrix<f64>,
}

impl Scratch {
    /// Storage for `key`'s point: a spare point of its size, or a new one (the values are
    /// not meaningful: the caller sets them).
    fn take_point(&mut self, key: Key) -> DVector<f64> {
        let spare = match key {
            Key::Pose(_) => self.pose_points.pop(),
            Key::Landmark(_) => self.landmark_points.pop(),
        };
        spare
            .filter(|x| x.len() == key.dim())
            .unwrap_or_else(|| DVector::zeros(key.dim()))
    }

    /// Keeps `x`, a point no key holds any more, for [`Self::take_point`].
    fn spare(&mut self, x: DVector<f64>) {
        match x.len() {
            3 => self.pose_points.push(x),
            _ => self.landmark_points.push(x),
        }
    }

    /// Keeps at most [`SPARE_POINTS`] spare points of each size.
    fn trim_points(&mut self) {
        self.pose_points.truncate(SPARE_POINTS);
        self.landmark_points.truncate(SPARE_POINTS);
    }
}

/// `a` transposed into `out` (in its storage when that is large enough).
fn transpose_into(a: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    reshape(out, a.ncols(), a.nrows());
    a.transpose_to(out);
}

/// `out = a b`, the same numbers as `a * b` (nalgebra's rounding), without allocating
/// ([`crate::solver::product_into`]).
fn product_into(a: &DMatrix<f64>, b: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    crate::solver::product_into(out, a, b);
}

/// `out = a v`, the same sums as `a * v`.
fn product_vector_into(a: &DMatrix<f64>, v: &DVector<f64>, out: &mut DVector<f64>) {
    reshape_vector(out, a.nrows());
    out.gemv(1.0, a, v, 0.0);
}

/// Reduces `a` (m × n, m ≥ n) to upper triangular form by Householder reflections from the
/// left, applying the same reflections to `c` and to every column of `b`. Afterwards the
/// last `m − n` rows of `c` and `b` are `Q₂ᵀ c` and `Q₂ᵀ b`, with `Q₂` an orthonormal basis of
/// the left null space of `a` (if `a` has full column rank). `a` is left holding the
/// reflectors, not `R`.
fn householder_reduce(a: &mut DMatrix<f64>, c: &mut DVector<f64>, b: &mut DMatrix<f64>) {
    let (m, n) = a.shape();
    for j in 0..n {
        let norm = a.view((j, j), (m - j, 1)).norm();
        if norm == 0.0 {
            continue;
        }
        let x0 = a[(j, j)];
        let alpha = if x0 > 0.0 { -norm } else { norm };
        a[(j, j)] = x0 - alpha;
        // vᵀv for v = x − αe₁.
        let vv = 2.0 * norm * (norm + x0.abs());
        let reflect = |v: &[f64], y: &mut [f64]| {
            let dot: f64 = v.iter().zip(y.iter()).map(|(a, b)| a * b).sum();
            let t = 2.0 * dot / vv;
            for (y, v) in y.iter_mut().zip(v) {
                *y -= t * v;
            }
        };
        let (head, tail) = a.as_mut_slice().split_at_mut((j + 1) * m);
        let v = &head[j * m + j..];
        for k in 0..n - j - 1 {
            reflect(v, &mut tail[k * m + j..(k + 1) * m]);
        }
        reflect(v, &mut c.as_mut_slice()[j..]);
        let b = b.as_mut_slice();
        for k in 0..b.len() / m {
            reflect(v, &mut b[k * m + j..(k + 1) * m]);
        }
    }
}

/// `out = (tᵀ p)ᵀ` for `t` of at most five columns and a `p` that is symmetric to the last
/// bit, with the numbers of `product_into(tᵀ, p)`: each entry `Σ_k t[k, r] p[k, j]` from its
/// first product on, in order. With `p[k, j] = p[j, k]` the sum over `k` runs down `p`'s
/// columns, so each of `out`'s columns is a sequence of `axpy`s over contiguous memory (the
/// product itself, a short factor's, keeps only a few sums going at once).
fn symmetric_product_transposed_into(t: &DMatrix<f64>, p: &DMatrix<f64>, out: &mut DMatrix<f64>) {
    let (k, d) = t.shape();
    debug_assert!(p.is_square() && p.nrows() == k);
    debug_assert!((0..k).all(|j| (0..j).all(|i| p[(i, j)].to_bits() == p[(j, i)].to_bits())));
    if d > 5 || k == 0 {
        let mut tt = DMatrix::zeros(0, 0);
        transpose_into(t, &mut tt);
        let mut prod = DMatrix::zeros(0, 0);
        product_into(&tt, p, &mut prod);
        transpose_into(&prod, out);
        return;
    }
    reshape(out, k, d);
    let ps = p.as_slice();
    for (column, tc) in out
        .as_mut_slice()
        .chunks_exact_mut(k)
        .zip(t.as_slice().chunks_exact(k))
    {
        let x0 = tc[0];
        for (e, b) in column.iter_mut().zip(&ps[..k]) {
            *e = x0 * b;
        }
        for (i, &x) in tc.iter().enumerate().skip(1) {
            for (e, b) in column.iter_mut().zip(&ps[i * k..(i + 1) * k]) {
                *e += x * b;
            }
        }
    }
}

/// `out = L⁻¹` for the lower triangle `L` of `l` (what is above its diagonal is not read):
/// the numbers of nalgebra's `solve_lower_triangular_mut` on the identity, at a third of its
/// work. Column `c` of the identity is zero above row `c`, and the substitution leaves those
/// zeros as they are (each step there subtracts an exact zero), so it starts at row `c`.
/// False, as nalgebra's, if a diagonal entry is zero.
fn lower_triangular_inverse_into(l: &DMatrix<f64>, out: &mut DMatrix<f64>) -> bool {
    let n = l.nrows();
    reshape(out, n, n);
    out.fill(0.0);
    if (0..n).any(|i| l[(i, i)] == 0.0) {
        return false;
    }
    let ls = l.as_slice();
    for (c, b) in out.as_mut_slice().chunks_exact_mut(n).enumerate() {
        b[c] = 1.0;
        for i in c..n {
            let coeff = b[i] / ls[i * n + i];
            b[i] = coeff;
            // nalgebra's `axpy(-coeff, L[i + 1.., i], 1)`, each entry `-coeff·l + b` (an add
            // commutes exactly).
            let a = -coeff;
            for (y, x) in b[i + 1..].iter_mut().zip(&ls[i * n + i + 1..(i + 1) * n]) {
                *y += a * x;
            }
        }
    }
    true
}

/// The smallest eigenvalue and the largest absolute one of the symmetric `m`, by cyclic
/// Jacobi rotations in place (`m` is left holding them on its diagonal). Accurate to a few
/// rounding errors of `m`'s norm: what deciding a ratio of 10⁻¹² needs.
fn eigenvalue_range(m: &mut DMatrix<f64>) -> (f64, f64) {
    let n = m.nrows();
    for _ in 0..JACOBI_SWEEPS {
        let (mut off, mut all) = (0.0, 0.0);
        for j in 0..n {
            for i in 0..n {
                let v = m[(i, j)] * m[(i, j)];
                all += v;
                if i != j {
                    off += v;
                }
            }
        }
        if off <= f64::EPSILON * f64::EPSILON * all {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                // The rotation that zeroes m[p, q]: t = tan φ, the root of
                // t² + 2θt − 1 = 0 of smaller magnitude.
                let theta = (m[(q, q)] - m[(p, p)]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (kp, kq) = (m[(k, p)], m[(k, q)]);
                    m[(k, p)] = c * kp - s * kq;
                    m[(k, q)] = s * kp + c * kq;
                }
                for k in 0..n {
                    let (pk, qk) = (m[(p, k)], m[(q, k)]);
                    m[(p, k)] = c * pk - s * qk;
                    m[(q, k)] = s * pk + c * qk;
                }
            }
        }
    }
    (0..n)
        .map(|i| m[(i, i)])
        .fold((f64::INFINITY, 0.0), |(min, max), v| {
            (min.min(v), max.max(v.abs()))
        })
}

/// Enough sweeps of [`eigenvalue_range`] for any matrix here (convergence is quadratic:
/// a few sweeps in practice).
const JACOBI_SWEEPS: usize = 50;

/// `m ← I + m`.
fn add_identity(m: &mut DMatrix<f64>) {
    for i in 0..m.nrows() {
        m[(i, i)] += 1.0;
    }
}

/// `out ← a[rows, cols]`.
fn gather(a: &DMatrix<f64>, rows: &[usize], cols: &[usize], out: &mut DMatrix<f64>) {
    reshape(out, rows.len(), cols.len());
    for (j, &c) in cols.iter().enumerate() {
        for (i, &r) in rows.iter().enumerate() {
            out[(i, j)] = a[(r, c)];
        }
    }
}

/// `out ← a[.., cols]`.
fn gather_columns(a: &DMatrix<f64>, cols: &[usize], out: &mut DMatrix<f64>) {
    reshape(out, a.nrows(), cols.len());
    for (j, &c) in cols.iter().enumerate() {
        out.column_mut(j).copy_from(&a.column(c));
    }
}

/// `out ← a[rows, ..]`.
fn gather_rows(a: &DMatrix<f64>, rows: &[usize], out: &mut DMatrix<f64>) {
    reshape(out, rows.len(), a.ncols());
    for j in 0..a.ncols() {
        for (i, &r) in rows.iter().enumerate() {
            out[(i, j)] = a[(r, j)];
        }
    }
}

/// `out ← v[rows]`.
fn gather_vector(v: &DVector<f64>, rows: &[usize], out: &mut DVector<f64>) {
    reshape_vector(out, rows.len());
    for (i, &r) in rows.iter().enumerate() {
        out[i] = v[r];
    }
}

/// The Cholesky factor of `m`, made in its storage; `m` is left empty. Give the storage
/// back with [`Cholesky::unpack_dirty`].
fn cholesky_of(m: &mut DMatrix<f64>) -> Option<Cholesky<f64, Dyn>> {
    Cholesky::new(std::mem::replace(m, DMatrix::zeros(0, 0)))
}

impl MapPrior {
    /// See the field: a count of the changes to the Gaussian.
    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    pub fn contains(&self, key: Key) -> bool {
        self.offsets.contains_key(&key)
    }

    pub fn keys(&self) -> &[Key] {
        &self.keys
    }

    /// The keys' first estimates, where every factor touching them is linearised (FEJ).
    pub fn points(&self) -> &LinearizationPoints {
        &self.x_lin
    }

    fn range(&self, key: Key) -> std::ops::Range<usize> {
        let o = self.offsets[&key];
        o..o + key.dim()
    }

    fn x_lin_of(&self, key: Key) -> &DVector<f64> {
        &self.x_lin[&key]
    }

    /// Offsets (into `mean` and `cov`) of every dimension of `keys`, in order.
    #[cfg(test)]
    fn indices(&self, keys: &[Key]) -> Vec<usize> {
        let mut out = Vec::new();
        self.indices_into(keys, &mut out);
        out
    }

    /// The offsets of [`Self::indices`], into `out`.
    fn indices_into(&self, keys: &[Key], out: &mut Vec<usize>) {
        out.clear();
        out.extend(keys.iter().flat_map(|&k| self.range(k)));
    }

    /// `x ⊟ x_lin` of `key` at `states`.
    #[cfg(test)]
    fn delta(&self, states: &States, key: Key) -> DVector<f64> {
        states.difference(key, self.x_lin_of(key))
    }

    /// Moves every key's linearisation point to its current value (the Gaussian itself is
    /// unchanged: the mean moves by the same offset). Without FEJ, priors are linearised at
    /// the current estimate.
    fn recenter(&mut self, states: &States) {
        for &k in &self.keys {
            let x_lin = self.x_lin.get_mut(&k).expect("a point per key");
            let mut d = [0.0; 3];
            let d = &mut d[..k.dim()];
            states.difference_into(k, x_lin, d);
            let o = self.offsets[&k];
            for (j, v) in d.iter().enumerate() {
                self.mean[o + j] -= v;
            }
            states.value_into(k, x_lin);
        }
    }

    /// Marginalises `remove` (a pose) with `factors`, every factor that touches it, at
    /// `states`: the prior is updated with their information and extended by the states they
    /// connect to, then `remove` is dropped. With `fej`, factors are linearised at the
    /// first estimates of the prior's keys.
    pub fn absorb(&mut self, states: &States, factors: &[&Factor], remove: Key, fej: bool) {
        self.version += 1;
        if !fej {
            self.recenter(states);
        }
        let mut scratch = std::mem::take(self.scratch.0.get_mut());
        let s = &mut scratch;
        self.linearise(states, factors, s);
        self.new_keys(s);
        if !self.determined(s) {
            // Observations of landmarks new to the prior cannot be placed: keep the update
            // of what is known and leave those landmarks to their next observer.
            let Scratch { rows, blocks, .. } = &mut *s;
            rows.retain(|r| {
                !blocks[r.blocks.clone()]
                    .iter()
                    .any(|(k, _)| matches!(k, Key::Landmark(_)) && !self.contains(*k))
            });
            self.new_keys(s);
        }
        self.update(states, s);
        *self.scratch.0.get_mut() = scratch;
        self.remove_where(|k| k == remove);
    }

    /// The rows of `factors` into `s`: residuals at `states`, Jacobians at the prior's first
    /// estimates for its keys (the current values after [`Self::recenter`]), as
    /// [`Factor::linearize_at`] computes them.
    fn linearise(&self, states: &States, factors: &[&Factor], s: &mut Scratch) {
        let points = self.points();
        let Scratch {
            rows,
            blocks,
            values,
            ..
        } = s;
        rows.clear();
        blocks.clear();
        values.clear();
        let pose_at = |p: usize| match points.get(&Key::Pose(p)) {
            Some(v) => Pose2::new(v[0], v[1], v[2]),
            None => states.pose(p),
        };
        let landmark_at = |l: usize| match points.get(&Key::Landmark(l)) {
            Some(v) => Vector2::new(v[0], v[1]),
            None => states.landmark(l),
        };
        for f in factors {
            let residual = values.len();
            let first = blocks.len();
            let mut block = |key: Key, j: &[f64], values: &mut Vec<f64>| {
                blocks.push((key, values.len()));
                values.extend_from_slice(j);
            };
            let n = match f {
                Factor::Observation(o) => {
                    let r = o.residual_at(&states.pose(o.pose), &states.landmark(o.landmark));
                    values.extend_from_slice(r.as_slice());
                    let (jp, jl) = o.jacobians_at(&pose_at(o.pose), &landmark_at(o.landmark));
                    block(Key::Pose(o.pose), jp.as_slice(), values);
                    block(Key::Landmark(o.landmark), jl.as_slice(), values);
                    2
                }
                Factor::Odometry(o) => {
                    let r = o.residual_at(&states.pose(o.from), &states.pose(o.to));
                    values.extend_from_slice(r.as_slice());
                    let (ja, jb) = o.whitened_jacobians_at(&pose_at(o.from), &pose_at(o.to));
                    block(Key::Pose(o.from), ja.as_slice(), values);
                    block(Key::Pose(o.to), jb.as_slice(), values);
                    3
                }
                Factor::PosePrior(p) => {
                    let r = p.sqrt_info * states.pose(p.pose).boxminus(&p.mean);
                    values.extend_from_slice(r.as_slice());
                    // The wrap in ⊟ has unit derivative away from ±π.
                    block(Key::Pose(p.pose), p.sqrt_info.as_slice(), values);
                    3
                }
                Factor::Linear(_) => {
                    // Not among the factors a pose's marginalisation sees (observations,
                    // odometry, the gauge); linearised the general way.
                    let keys = f.keys();
                    let js = states.restricted(&keys).with_points(points);
                    let lin = f.linearize_at(states, &js);
                    values.extend_from_slice(lin.residual.as_slice());
                    for (k, j) in &lin.jacobians {
                        block(*k, j.as_slice(), values);
                    }
                    lin.residual.len()
                }
            };
            rows.push(Row {
                n,
                residual,
                blocks: first..blocks.len(),
            });
        }
    }

    /// The keys of the rows not in the prior, in first-seen order, into `s.b_keys`.
    fn new_keys(&self, s: &mut Scratch) {
        s.b_keys.clear();
        for r in &s.rows {
            for (k, _) in &s.blocks[r.blocks.clone()] {
                if !self.contains(*k) && !s.b_keys.contains(k) {
                    s.b_keys.push(*k);
                }
            }
        }
    }

    /// Stacks the rows into `(c, J_A, J_B)`: `c` the residual at `δ = 0` (the residual at the
    /// current values minus `J_A δ_A`), `J_A` over the prior keys in `s.a_keys`, `J_B` over
    /// `s.b_keys`. Without `states`, `J_A` is empty.
    fn stack(&self, states: Option<&States>, s: &mut Scratch) {
        let Scratch {
            rows,
            blocks,
            values,
            a_keys,
            b_keys,
            a_at,
            b_at,
            c,
            ja,
            jb,
            ..
        } = s;
        let column = |keys: &[Key], at: &mut HashMap<Key, usize>| {
            at.clear();
            let mut n = 0;
            for &k in keys {
                at.insert(k, n);
                n += k.dim();
            }
            n
        };
        let na = if states.is_some() {
            column(a_keys, a_at)
        } else {
            a_at.clear();
            0
        };
        let nb = column(b_keys, b_at);
        let m: usize = rows.iter().map(|r| r.n).sum();
        reshape_vector(c, m);
        reshape(ja, m, na);
        ja.fill(0.0);
        reshape(jb, m, nb);
        jb.fill(0.0);
        let mut row = 0;
        for r in rows.iter() {
            let n = r.n;
            c.rows_mut(row, n)
                .copy_from_slice(&values[r.residual..r.residual + n]);
            for &(k, at) in &blocks[r.blocks.clone()] {
                let d = k.dim();
                let j = DMatrixView::from_slice(&values[at..at + n * d], n, d);
                if let Some(&o) = a_at.get(&k) {
                    ja.view_mut((row, o), (n, d)).copy_from(&j);
                    let states = states.expect("J_A is stacked with the states");
                    let mut delta = [0.0; 3];
                    states.difference_into(k, self.x_lin_of(k), &mut delta[..d]);
                    let mut shift = [0.0; 3];
                    DVectorViewMut::from_slice(&mut shift[..n], n).gemv(
                        1.0,
                        &j,
                        &DVectorView::from_slice(&delta[..d], d),
                        0.0,
                    );
                    for (i, v) in shift[..n].iter().enumerate() {
                        c[row + i] -= v;
                    }
                } else if let Some(&o) = b_at.get(&k) {
                    jb.view_mut((row, o), (n, d)).copy_from(&j);
                }
            }
            row += n;
        }
    }

    /// Whether the rows determine every key in `s.b_keys` (`H_BB = J_BᵀJ_B` invertible).
    fn determined(&self, s: &mut Scratch) -> bool {
        if s.b_keys.is_empty() {
            return true;
        }
        self.stack(None, s);
        transpose_into(&s.jb, &mut s.jbt);
        product_into(&s.jbt, &s.jb, &mut s.hbb);
        let (min, max) = eigenvalue_range(&mut s.hbb);
        max > 0.0 && min > 1e-12 * max
    }

    /// The exact posterior of the prior's keys and the new keys given the rows.
    fn update(&mut self, states: &States, s: &mut Scratch) {
        // The prior keys the rows touch, in the prior's order (that of their offsets).
        s.a_keys.clear();
        for r in &s.rows {
            for (k, _) in &s.blocks[r.blocks.clone()] {
                if self.contains(*k) && !s.a_keys.contains(k) {
                    s.a_keys.push(*k);
                }
            }
        }
        s.a_keys.sort_unstable_by_key(|k| self.offsets[k]);
        self.stack(Some(states), s);
        let m = s.c.len();
        if m == 0 {
            // Nothing measured (a pose that saw nothing, without odometry): nothing to absorb.
            return;
        }
        let nb = s.jb.ncols();
        if nb > m {
            return;
        }
        // H_BB⁻¹, and (c, J_A) projected onto an orthonormal basis of the left null space of
        // J_B: the last m − nb rows of Qᵀ(c, J_A), where J_B = Q [R; 0].
        if nb > 0 {
            transpose_into(&s.jb, &mut s.jbt);
            product_into(&s.jbt, &s.jb, &mut s.hbb);
            let Some(ch) = cholesky_of(&mut s.hbb) else {
                return;
            };
            reshape(&mut s.hbb_inv, nb, nb);
            s.hbb_inv.fill_with_identity();
            ch.solve_mut(&mut s.hbb_inv);
            s.hbb = ch.unpack_dirty();
        }
        reshape(&mut s.qr, m, nb);
        s.qr.copy_from(&s.jb);
        reshape_vector(&mut s.qc, m);
        s.qc.copy_from(&s.c);
        reshape(&mut s.qja, m, s.ja.ncols());
        s.qja.copy_from(&s.ja);
        householder_reduce(&mut s.qr, &mut s.qc, &mut s.qja);
        let r = m - nb;
        reshape(&mut s.jp, r, s.ja.ncols());
        s.jp.copy_from(&s.qja.rows(nb, r));
        reshape_vector(&mut s.cp, r);
        s.cp.copy_from(&s.qc.rows(nb, r));

        // A | F: a Kalman update with the projected rows.
        self.indices_into(&s.a_keys, &mut s.cols);
        if r > 0 && !s.cols.is_empty() {
            gather_columns(&self.cov, &s.cols, &mut s.sigma_nc);
            transpose_into(&s.jp, &mut s.jpt);
            product_into(&s.sigma_nc, &s.jpt, &mut s.w); // n × r
            gather_rows(&s.w, &s.cols, &mut s.w_c);
            product_into(&s.jp, &s.w_c, &mut s.s);
            add_identity(&mut s.s);
            if let Some(ch) = cholesky_of(&mut s.s) {
                gather_vector(&self.mean, &s.cols, &mut s.m_c);
                product_vector_into(&s.jp, &s.m_c, &mut s.vec_r);
                reshape_vector(&mut s.innovation, r);
                for i in 0..r {
                    s.innovation[i] = -(s.cp[i] + s.vec_r[i]);
                }
                ch.solve_mut(&mut s.innovation);
                product_vector_into(&s.w, &s.innovation, &mut s.vec_n);
                self.mean += &s.vec_n;
                transpose_into(&s.w, &mut s.wt);
                ch.solve_mut(&mut s.wt); // S⁻¹ Wᵀ
                product_into(&s.w, &s.wt, &mut s.wws);
                self.cov -= &s.wws;
                symmetrize(&mut self.cov);
                s.s = ch.unpack_dirty();
            }
        }

        // B | A: append the new keys.
        if nb == 0 {
            return;
        }
        let n = self.dim();
        product_into(&s.hbb_inv, &s.jbt, &mut s.gain); // H_BB⁻¹ J_Bᵀ
        product_into(&s.gain, &s.ja, &mut s.g_cols); // nb × |cols|
        s.g_cols.neg_mut();
        product_vector_into(&s.gain, &s.c, &mut s.g0);
        s.g0.neg_mut();
        gather_vector(&self.mean, &s.cols, &mut s.m_c);
        product_vector_into(&s.g_cols, &s.m_c, &mut s.mean_b);
        s.mean_b += &s.g0;
        gather_rows(&self.cov, &s.cols, &mut s.sigma_cn);
        product_into(&s.g_cols, &s.sigma_cn, &mut s.cov_ba); // nb × n
        gather_columns(&s.cov_ba, &s.cols, &mut s.cov_ba_c);
        transpose_into(&s.g_cols, &mut s.g_cols_t);
        product_into(&s.cov_ba_c, &s.g_cols_t, &mut s.cov_bb);
        s.cov_bb += &s.hbb_inv;
        symmetrize(&mut s.cov_bb);
        let cov = &mut s.cov_next;
        reshape(cov, n + nb, n + nb);
        cov.view_mut((0, 0), (n, n)).copy_from(&self.cov);
        cov.view_mut((n, 0), (nb, n)).copy_from(&s.cov_ba);
        cov.view_mut((0, n), (n, nb)).tr_copy_from(&s.cov_ba);
        cov.view_mut((n, n), (nb, nb)).copy_from(&s.cov_bb);
        let mean = &mut s.mean_next;
        reshape_vector(mean, n + nb);
        mean.rows_mut(0, n).copy_from(&self.mean);
        mean.rows_mut(n, nb).copy_from(&s.mean_b);
        let mut o = n;
        for i in 0..s.b_keys.len() {
            let k = s.b_keys[i];
            self.offsets.insert(k, o);
            self.keys.push(k);
            let mut x = s.take_point(k);
            states.value_into(k, &mut x);
            self.x_lin.insert(k, x);
            o += k.dim();
        }
        std::mem::swap(&mut self.mean, &mut s.mean_next);
        std::mem::swap(&mut self.cov, &mut s.cov_next);
    }

    /// Marginalises `keys` out of the prior: their rows and columns are dropped (the
    /// Gaussian's marginal over the rest is exact, so their information about the rest is
    /// kept).
    pub fn remove(&mut self, keys: &BTreeSet<Key>) {
        self.remove_where(|k| keys.contains(&k));
    }

    /// [`Self::remove`] of the keys for which `gone` holds, in the prior's storage.
    fn remove_where(&mut self, gone: impl Fn(Key) -> bool) {
        if !self.keys.iter().any(|&k| gone(k)) {
            return;
        }
        self.version += 1;
        let s = self.scratch.0.get_mut();
        // The kept dimensions, in order: each entry moves to a position at or before its
        // own, and after every entry already moved, so the move is in place.
        s.idx.clear();
        for &k in &self.keys {
            if !gone(k) {
                let o = self.offsets[&k];
                s.idx.extend(o..o + k.dim());
            }
        }
        let (n, kept) = (self.mean.len(), s.idx.len());
        let mut cov: Vec<f64> = std::mem::replace(&mut self.cov, DMatrix::zeros(0, 0))
            .data
            .into();
        for (j, &cj) in s.idx.iter().enumerate() {
            for (i, &ci) in s.idx.iter().enumerate() {
                cov[j * kept + i] = cov[cj * n + ci];
            }
        }
        cov.truncate(kept * kept);
        self.cov = DMatrix::from_vec(kept, kept, cov);
        let mut mean: Vec<f64> = std::mem::replace(&mut self.mean, DVector::zeros(0))
            .data
            .into();
        for (i, &ci) in s.idx.iter().enumerate() {
            mean[i] = mean[ci];
        }
        mean.truncate(kept);
        self.mean = DVector::from_vec(mean);
        for &k in self.keys.iter().filter(|&&k| gone(k)) {
            if let Some(x) = self.x_lin.remove(&k) {
                s.spare(x);
            }
        }
        s.trim_points();
        self.keys.retain(|&k| !gone(k));
        self.offsets.clear();
        let mut o = 0;
        for &k in &self.keys {
            self.offsets.insert(k, o);
            o += k.dim();
        }
    }

    /// The marginal of the prior over `keys` as a linear factor `r = J (δ − m_K)`,
    /// `JᵀJ = Σ_KK⁻¹`; `None` if `keys` is empty or `Σ_KK` is not positive definite. It is
    /// made in the storage of `old` (a marginal this one replaces).
    pub fn marginal(&self, keys: &[Key], old: Option<LinearPrior>) -> Option<LinearPrior> {
        if keys.is_empty() {
            return None;
        }
        let mut scratch = self.scratch.0.borrow_mut();
        let s = &mut *scratch;
        self.indices_into(keys, &mut s.idx);
        gather(&self.cov, &s.idx, &s.idx, &mut s.skk);
        let ch = cholesky_of(&mut s.skk)?;
        let (mut old_keys, old_points, mut jacobian, mut r0, information) = match old {
            Some(p) => (p.keys, p.x_lin, p.jacobian, p.r0, p.information),
            None => Default::default(),
        };
        // J = L⁻¹.
        let solved = lower_triangular_inverse_into(ch.l_dirty(), &mut jacobian);
        s.skk = ch.unpack_dirty();
        if !solved {
            return None;
        }
        gather_vector(&self.mean, &s.idx, &mut s.d);
        product_vector_into(&jacobian, &s.d, &mut r0);
        r0.neg_mut();
        // The points in the storage of the old ones.
        let mut x_lin = old_points;
        for x in x_lin.drain(..) {
            s.spare(x);
        }
        x_lin.extend(keys.iter().map(|&k| {
            let mut x = s.take_point(k);
            x.copy_from(self.x_lin_of(k));
            x
        }));
        s.trim_points();
        old_keys.clear();
        old_keys.extend_from_slice(keys);
        let mut prior = LinearPrior {
            keys: old_keys,
            x_lin,
            jacobian,
            r0,
            information,
        };
        prior.keep_information(&mut s.jbt);
        Some(prior)
    }

    /// Sets the prior's keys outside `known` to their mean given the current values of
    /// `known`: `δ_U = m_U + Σ_UK Σ_KK⁻¹ (δ_K − m_K)`. The window's solve moves `known`;
    /// the rest of the map follows through its correlations.
    pub fn condition(&self, known: &[Key], states: &mut States) {
        let mut scratch = self.scratch.0.borrow_mut();
        let s = &mut *scratch;
        s.known.clear();
        s.known.resize(self.dim(), false);
        for &k in known {
            s.known[self.offsets[&k]] = true;
        }
        s.rest.clear();
        s.rest.extend(
            self.keys
                .iter()
                .copied()
                .filter(|k| !s.known[self.offsets[k]]),
        );
        if s.rest.is_empty() {
            return;
        }
        self.indices_into(known, &mut s.idx);
        reshape_vector(&mut s.d, s.idx.len());
        if !known.is_empty() {
            gather(&self.cov, &s.idx, &s.idx, &mut s.skk);
            let Some(ch) = cholesky_of(&mut s.skk) else {
                return;
            };
            let mut o = 0;
            for &k in known {
                let mut dk = [0.0; 3];
                let dk = &mut dk[..k.dim()];
                states.difference_into(k, self.x_lin_of(k), dk);
                for (j, x) in dk.iter().enumerate() {
                    s.d[o + j] = x - self.mean[s.idx[o + j]];
                }
                o += k.dim();
            }
            ch.solve_mut(&mut s.d);
            s.skk = ch.unpack_dirty();
        }
        let (kidx, v) = (&s.idx, &s.d);
        for &u in &s.rest {
            let r = self.range(u);
            let mut delta = [0.0; 3];
            for (a, i) in r.clone().enumerate() {
                delta[a] = self.mean[i];
                delta[a] += kidx
                    .iter()
                    .zip(v.iter())
                    .map(|(&j, x)| self.cov[(i, j)] * x)
                    .sum::<f64>();
            }
            states.set_value(u, self.x_lin_of(u));
            states.retract(u, &delta[..r.len()]);
        }
    }

    /// Covariances of the prior's keys `of` (outside `known`) after the window's solve,
    /// which knows `known` with covariance `p_known`: `Σ_UU − Σ_UK Σ_KK⁻¹ Σ_KU + T P_K Tᵀ`,
    /// `T = Σ_UK Σ_KK⁻¹`. Each key's block is handed to `block` as it is computed; false
    /// (and no block) if `Σ_KK` is not positive definite.
    pub fn posterior_blocks_each(
        &self,
        known: &[Key],
        p_known: &DMatrix<f64>,
        of: &[Key],
        mut block: impl FnMut(Key, &DMatrix<f64>),
    ) -> bool {
        let mut scratch = self.scratch.0.borrow_mut();
        let s = &mut *scratch;
        self.indices_into(known, &mut s.idx);
        let chol = if s.idx.is_empty() {
            None
        } else {
            gather(&self.cov, &s.idx, &s.idx, &mut s.skk);
            match cholesky_of(&mut s.skk) {
                Some(ch) => Some(ch),
                None => return false,
            }
        };
        for &u in of {
            s.cols.clear();
            s.cols.extend(self.range(u));
            gather(&self.cov, &s.cols, &s.cols, &mut s.suu);
            let Some(ch) = &chol else {
                block(u, &s.suu);
                continue;
            };
            gather(&self.cov, &s.idx, &s.cols, &mut s.sku);
            reshape(&mut s.t, s.sku.nrows(), s.sku.ncols());
            s.t.copy_from(&s.sku);
            ch.solve_mut(&mut s.t); // Σ_KK⁻¹ Σ_KU
            transpose_into(&s.sku, &mut s.skut);
            product_into(&s.skut, &s.t, &mut s.prod);
            s.suu -= &s.prod;
            // Tᵀ P_K (P_K is symmetric to the last bit: its columns are its rows).
            symmetric_product_transposed_into(&s.t, p_known, &mut s.tpt);
            transpose_into(&s.tpt, &mut s.tp);
            product_into(&s.tp, &s.t, &mut s.prod);
            s.suu += &s.prod;
            symmetrize(&mut s.suu);
            block(u, &s.suu);
        }
        if let Some(ch) = chol {
            s.skk = ch.unpack_dirty();
        }
        true
    }

    /// The prior's information matrix and gradient at `δ = 0` over its keys (for tests:
    /// compared with the Schur complement of the information form).
    #[cfg(test)]
    pub fn information(&self) -> Option<(DMatrix<f64>, DVector<f64>)> {
        let inv = self.cov.clone().try_inverse()?;
        let g = -(&inv * &self.mean);
        Some((0.5 * (&inv + inv.transpose()), g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Pose2, SensorModel};
    use crate::solver::{marginalize_fej, ObservationFactor, OdometryFactor, PosePriorFactor};
    use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

    /// Three poses in a row with odometry, each observing some of five landmarks, the first
    /// anchored by a gauge; values perturbed off the measurements.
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
            sqrt_info: Matrix3::identity() * 100.0,
        })];
        for k in 0..2 {
            f.push(Factor::Odometry(OdometryFactor {
                from: k,
                to: k + 1,
                z: truth(k).between(&truth(k + 1)),
                sqrt_info: Matrix3::new(20.0, 2.0, 0.0, 0.0, 30.0, 1.0, 0.0, 0.0, 50.0),
            }));
        }
        for (k, js) in [(0, vec![0, 1, 2]), (1, vec![1, 2, 3]), (2, vec![2, 3, 4])] {
            for j in js {
                f.push(Factor::Observation(ObservationFactor {
                    pose: k,
                    landmark: j,
                    z: SensorModel::Xy.measure(&truth(k), &lm(j)),
                    sqrt_info: Matrix2::new(20.0, 1.0, 0.0, 15.0),
                    model: SensorModel::Xy,
                }));
            }
        }
        (s, f)
    }

    fn touching(factors: &[Factor], key: Key) -> Vec<&Factor> {
        factors.iter().filter(|f| f.touches(key)).collect()
    }

    /// The information-form Schur complement of the same marginalisation.
    fn dense(states: &States, factors: &[&Factor], remove: Key, keep: &[Key]) -> DMatrix<f64> {
        let p = marginalize_fej(
            states,
            factors,
            &[remove].into_iter().collect(),
            &LinearizationPoints::new(),
        )
        .unwrap();
        // Reorder the prior's keys as `keep`.
        let h = p.jacobian.transpose() * &p.jacobian;
        let mut at = HashMap::new();
        let mut o = 0;
        for k in &p.keys {
            at.insert(*k, o);
            o += k.dim();
        }
        let idx: Vec<usize> = keep.iter().flat_map(|k| at[k]..at[k] + k.dim()).collect();
        DMatrix::from_fn(idx.len(), idx.len(), |i, j| h[(idx[i], idx[j])])
    }

    #[test]
    fn the_eigenvalue_range_is_that_of_the_full_decomposition() {
        // Symmetric matrices of the sizes a marginalisation's new keys make, one of them
        // positive semi-definite with a null direction (J_BᵀJ_B of a rank-deficient J_B).
        for n in [1, 2, 3, 5, 8, 13] {
            let a = DMatrix::from_fn(n + 2, n, |i, j| ((i * 7 + j * 3) % 11) as f64 - 4.5);
            let spd = a.transpose() * &a;
            let mut deficient = a.clone();
            if n > 1 {
                let c = deficient.column(0) * 2.0 - deficient.column(1) * 0.5;
                deficient.set_column(n - 1, &c);
            }
            let psd = deficient.transpose() * &deficient;
            let indefinite = DMatrix::from_fn(n, n, |i, j| ((i + j) % 5) as f64 - 2.0);
            for m in [spd, psd, indefinite] {
                let e = m.symmetric_eigenvalues();
                let mut w = m.clone();
                let (min, max) = eigenvalue_range(&mut w);
                let scale = e.amax().max(1.0);
                assert!((min - e.min()).abs() < 1e-12 * scale, "{min} {}", e.min());
                assert!((max - e.amax()).abs() < 1e-12 * scale, "{max} {}", e.amax());
            }
        }
    }

    #[test]
    fn the_product_with_a_symmetric_matrix_is_the_general_one_bit_for_bit() {
        for (k, d) in [(1, 2), (4, 2), (9, 3), (60, 2), (151, 2), (7, 6)] {
            let a = DMatrix::from_fn(k, k, |i, j| ((i * 13 + j * 7) % 17) as f64 * 0.3 - 2.1);
            let mut p = &a + a.transpose();
            symmetrize(&mut p);
            let t = DMatrix::from_fn(k, d, |i, j| ((i * 5 + j * 11) % 13) as f64 * 0.7 - 3.3);
            let mut tt = DMatrix::zeros(0, 0);
            transpose_into(&t, &mut tt);
            let mut expected = DMatrix::zeros(0, 0);
            product_into(&tt, &p, &mut expected);
            let mut got = DMatrix::zeros(0, 0);
            symmetric_product_transposed_into(&t, &p, &mut got);
            assert_eq!(got.shape(), (k, d));
            let same = got
                .transpose()
                .iter()
                .zip(expected.iter())
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "k {k}, d {d}");
        }
    }

    #[test]
    fn the_triangular_inverse_is_nalgebras_bit_for_bit() {
        for n in [1, 2, 5, 17, 60] {
            let a = DMatrix::from_fn(n + 3, n, |i, j| ((i * 7 + j * 3) % 11) as f64 - 4.5);
            let spd = a.transpose() * &a + DMatrix::identity(n, n) * 0.25;
            let ch = Cholesky::new(spd).unwrap();
            let mut expected = DMatrix::identity(n, n);
            assert!(ch.l_dirty().solve_lower_triangular_mut(&mut expected));
            let mut got = DMatrix::zeros(1, 1);
            assert!(lower_triangular_inverse_into(ch.l_dirty(), &mut got));
            let same = got
                .iter()
                .zip(expected.iter())
                .all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same, "n {n}: {got} against {expected}");
        }
        let mut singular = DMatrix::identity(3, 3);
        singular[(1, 1)] = 0.0;
        assert!(!lower_triangular_inverse_into(
            &singular,
            &mut DMatrix::zeros(0, 0)
        ));
    }

    #[test]
    fn the_householder_reduction_projects_onto_the_left_null_space() {
        // With Q₂ an orthonormal basis of the left null space of J_B, the projected rows'
        // inner products are those of the projection I − J_B (J_BᵀJ_B)⁻¹ J_Bᵀ, whichever
        // basis: [c, J_A]ᵀ Q₂ Q₂ᵀ [c, J_A] = [c, J_A]ᵀ (I − Π) [c, J_A].
        for (m, nb, na) in [(4, 0, 2), (6, 2, 3), (9, 5, 4), (12, 5, 7), (5, 5, 2)] {
            let jb = DMatrix::from_fn(m, nb, |i, j| ((i * 5 + j * 3 + 1) % 7) as f64 - 2.7);
            let c = DVector::from_fn(m, |i, _| ((i * 3) % 5) as f64 - 1.9);
            let ja = DMatrix::from_fn(m, na, |i, j| ((i + j * 4) % 6) as f64 - 2.2);
            let mut both = DMatrix::zeros(m, na + 1);
            both.column_mut(0).copy_from(&c);
            both.columns_mut(1, na).copy_from(&ja);
            let pi = if nb > 0 {
                let h = (jb.transpose() * &jb).try_inverse().unwrap();
                &jb * h * jb.transpose()
            } else {
                DMatrix::zeros(m, m)
            };
            let expected = both.transpose() * (DMatrix::identity(m, m) - pi) * &both;
            let (mut a, mut qc, mut qja) = (jb.clone(), c.clone(), ja.clone());
            householder_reduce(&mut a, &mut qc, &mut qja);
            let mut projected = DMatrix::zeros(m - nb, na + 1);
            projected.column_mut(0).copy_from(&qc.rows(nb, m - nb));
            projected
                .columns_mut(1, na)
                .copy_from(&qja.rows(nb, m - nb));
            let got = projected.transpose() * &projected;
            let scale = expected.amax().max(1.0);
            assert!(
                (&got - &expected).amax() < 1e-10 * scale,
                "m {m}, nb {nb}: {got} against {expected}"
            );
        }
    }

    #[test]
    fn absorbing_a_pose_gives_the_information_of_the_schur_complement() {
        let (s, f) = problem();
        let f0 = touching(&f, Key::Pose(0));
        let mut prior = MapPrior::default();
        prior.absorb(&s, &f0, Key::Pose(0), true);
        let keys = prior.keys().to_vec();
        assert!(!keys.contains(&Key::Pose(0)));
        assert!(keys.contains(&Key::Pose(1)) && keys.contains(&Key::Landmark(2)));
        let (h, _) = prior.information().unwrap();
        let expected = dense(&s, &f0, Key::Pose(0), &keys);
        let scale = expected.amax();
        assert!((&h - &expected).amax() < 1e-9 * scale, "{h}\n{expected}");
    }

    #[test]
    fn a_second_pose_updates_the_prior_as_the_joint_schur_complement_does() {
        // Marginalising pose 0, then pose 1 into the covariance-form prior, equals the
        // information-form marginalisation of both at once (a linear-Gaussian identity at
        // one linearisation point: no estimate moves in between).
        let (s, f) = problem();
        let mut prior = MapPrior::default();
        prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true);
        let f1: Vec<&Factor> = f
            .iter()
            .filter(|x| x.touches(Key::Pose(1)) && !x.touches(Key::Pose(0)))
            .collect();
        prior.absorb(&s, &f1, Key::Pose(1), true);
        let keys = prior.keys().to_vec();
        let both: Vec<&Factor> = f
            .iter()
            .filter(|x| x.touches(Key::Pose(0)) || x.touches(Key::Pose(1)))
            .collect();
        let p = marginalize_fej(
            &s,
            &both,
            &[Key::Pose(0), Key::Pose(1)].into_iter().collect(),
            &LinearizationPoints::new(),
        )
        .unwrap();
        let mut at = HashMap::new();
        let mut o = 0;
        for k in &p.keys {
            at.insert(*k, o);
            o += k.dim();
        }
        let idx: Vec<usize> = keys.iter().flat_map(|k| at[k]..at[k] + k.dim()).collect();
        let hd = p.jacobian.transpose() * &p.jacobian;
        let gd = p.jacobian.transpose() * &p.r0;
        let expected = DMatrix::from_fn(idx.len(), idx.len(), |i, j| hd[(idx[i], idx[j])]);
        let expected_g = DVector::from_iterator(idx.len(), idx.iter().map(|&i| gd[i]));
        let (h, g) = prior.information().unwrap();
        assert!(
            (&h - &expected).amax() < 1e-9 * expected.amax(),
            "{h}\n{expected}"
        );
        // Gradients at the current values: the info form's is Jᵀr₀ + JᵀJ δ at δ = 0.
        assert!((&g - &expected_g).amax() < 1e-7 * expected_g.amax().max(1.0));
    }

    #[test]
    fn removing_a_landmark_is_the_dense_schur_complement() {
        let (s, f) = problem();
        let mut prior = MapPrior::default();
        prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true);
        let (h, g) = prior.information().unwrap();
        let keys = prior.keys().to_vec();
        let gone = Key::Landmark(1);
        prior.remove(&[gone].into_iter().collect());
        let (h2, g2) = prior.information().unwrap();
        // Schur complement of `gone` in (h, g).
        let mut at = HashMap::new();
        let mut o = 0;
        for k in &keys {
            at.insert(*k, o);
            o += k.dim();
        }
        let m: Vec<usize> = (at[&gone]..at[&gone] + 2).collect();
        let r: Vec<usize> = keys
            .iter()
            .filter(|&&k| k != gone)
            .flat_map(|k| at[k]..at[k] + k.dim())
            .collect();
        let sub =
            |a: &[usize], b: &[usize]| DMatrix::from_fn(a.len(), b.len(), |i, j| h[(a[i], b[j])]);
        let hmm_inv = sub(&m, &m).try_inverse().unwrap();
        let schur = sub(&r, &r) - sub(&r, &m) * &hmm_inv * sub(&m, &r);
        let gm = DVector::from_iterator(2, m.iter().map(|&i| g[i]));
        let gr = DVector::from_iterator(r.len(), r.iter().map(|&i| g[i]));
        let gs = gr - sub(&r, &m) * &hmm_inv * gm;
        assert!((&h2 - &schur).amax() < 1e-9 * schur.amax());
        assert!((&g2 - &gs).amax() < 1e-9 * gs.amax().max(1.0));
        assert!(!prior.contains(gone));
    }

    #[test]
    fn the_marginal_and_the_conditional_mean_agree_with_the_joint() {
        let (mut s, f) = problem();
        let mut prior = MapPrior::default();
        prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true);
        // The marginal over two keys reproduces their block of the covariance.
        let known = [Key::Pose(1), Key::Landmark(2)];
        let lp = prior.marginal(&known, None).unwrap();
        let info = lp.jacobian.transpose() * &lp.jacobian;
        let idx = prior.indices(&known);
        let block = DMatrix::from_fn(idx.len(), idx.len(), |i, j| prior.cov[(idx[i], idx[j])]);
        assert!((info * &block - DMatrix::identity(5, 5)).amax() < 1e-9);
        // Moving the known keys moves the others by the regression on them: the joint's
        // minimum over the rest, which the information form gives as −H_UU⁻¹ (g_U + H_UK δ_K).
        s.retract(Key::Pose(1), &[0.01, -0.02, 0.005]);
        s.retract(Key::Landmark(2), &[0.03, 0.01]);
        let before = s.clone();
        prior.condition(&known, &mut s);
        let (h, g) = prior.information().unwrap();
        let rest: Vec<Key> = prior
            .keys()
            .iter()
            .copied()
            .filter(|k| !known.contains(k))
            .collect();
        let ui = prior.indices(&rest);
        let dk = DVector::from_iterator(
            idx.len(),
            known
                .iter()
                .flat_map(|&k| prior.delta(&before, k).iter().copied().collect::<Vec<_>>()),
        );
        let huu = DMatrix::from_fn(ui.len(), ui.len(), |i, j| h[(ui[i], ui[j])]);
        let huk = DMatrix::from_fn(ui.len(), idx.len(), |i, j| h[(ui[i], idx[j])]);
        let gu = DVector::from_iterator(ui.len(), ui.iter().map(|&i| g[i]));
        let du = -huu.try_inverse().unwrap() * (gu + huk * dk);
        let got = DVector::from_iterator(
            ui.len(),
            rest.iter()
                .flat_map(|&k| prior.delta(&s, k).iter().copied().collect::<Vec<_>>()),
        );
        assert!((got - du).amax() < 1e-9);
    }
}
