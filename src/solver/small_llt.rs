//! A dense `LLᵀ` of a matrix of at most [`UNBLOCKED_MAX`] rows that is faer's own factor to
//! the last bit, in a fraction of its time.
//!
//! faer 0.24 factorises a matrix of at most 64 rows (its default `recursion_threshold`)
//! without blocking: every entry of the factor below the diagonal is
//!
//! ```text
//! l_ij = (a_ij − l_j0·l_i0 − l_j1·l_i1 − … − l_j,j−1·l_i,j−1) · (1 / d_j)
//! ```
//!
//! the products taken onto `a_ij` one at a time, `k = 0, 1, …`, each as a fused
//! multiply-add, and `d_j` the square root of the diagonal entry's own sum. The diagonal
//! entry it keeps is that sum times `1 / d_j` too. Any order of the entries that keeps each
//! entry's sum in that order gives the same numbers, whatever the vector width.
//!
//! faer takes 16 rows of one column at a time, through masked loads and stores, so that each
//! step of the sum is four vector multiply-adds on one column's rows. Here a tile of four
//! columns and eight rows stays in registers: each step of its sums reads two vectors of one
//! earlier column and four of its entries, for eight multiply-adds. Then the tile's columns
//! are finished one after another, each taking the products with the columns of the tile
//! before it, in order. On the development machine it takes half of faer's instructions and
//! time for a 60-row window system (docs/benchmarks.md, "The small dense factor in
//! registers").
//!
//! Its multiply-adds are fused, as faer's are with the x86-64-v3 instructions it uses where
//! the machine has them. Without them faer's multiply and add are two roundings, so there
//! faer factorises the matrix itself.

use pulp::{Simd, WithSimd};

/// The largest matrix faer factorises without blocking, and so the largest this module
/// reproduces.
pub(super) const UNBLOCKED_MAX: usize = 64;

/// The column stride of the storage [`factor`] works in for an `n × n` matrix: `n` rounded
/// up to a multiple of 4.
pub(super) fn stride(n: usize) -> usize {
    n.next_multiple_of(4)
}

/// Factorises in place the `n × n` matrix stored by columns in `b`, [`stride`]`(n)` apart
/// (`b` holds `stride(n)` whole columns): `Some(true)` with the factor in the lower triangle
/// (the diagonal as faer keeps it), `Some(false)` when a pivot is not positive (or not
/// finite), as faer's factorisation fails, and `None` when the machine lacks the vector
/// instructions (x86-64-v3) faer's own factorisation would use, to be factorised by faer.
///
/// The factor depends on the lower triangle alone. The entries above the diagonal in the
/// diagonal's 4 × 4 blocks, the rows below `n` and the columns right of it are read and
/// overwritten with numbers no entry of the factor depends on.
pub(super) fn factor(b: &mut [f64], n: usize) -> Option<bool> {
    let s = stride(n);
    assert!(n <= UNBLOCKED_MAX && b.len() >= s * s);
    #[cfg(target_arch = "x86_64")]
    if let Some(simd) = pulp::x86::V3::try_new() {
        return Some(Simd::vectorize(simd, Kernel { b, n, s }));
    }
    None
}

struct Kernel<'a> {
    b: &'a mut [f64],
    n: usize,
    s: usize,
}

impl WithSimd for Kernel<'_> {
    type Output = bool;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> bool {
        let Kernel { b, n, s } = self;
        // Rows are taken four at a time from a multiple of 4.
        assert_eq!(S::F64_LANES, 4);
        for j0 in (0..n).step_by(4) {
            let (left, right) = b.split_at_mut(j0 * s);
            let tile = &mut right[..4 * s];
            // The products with every column left of the tile, for its rows j0.. , eight
            // rows at a time (eight accumulators: twelve leave too few of the 16 registers,
            // and the compiler spilled one, 1.5x the time).
            let mut r0 = j0;
            while j0 > 0 && r0 < s {
                let rows = (s - r0).min(8);
                match rows {
                    8 => update::<S, 2>(simd, left, tile, s, j0, r0),
                    _ => update::<S, 1>(simd, left, tile, s, j0, r0),
                }
                r0 += rows;
            }
            // The tile's own columns, in order.
            for c in 0..(n - j0).min(4) {
                let j = j0 + c;
                let (done, rest) = tile.split_at_mut(c * s);
                let col = &mut rest[j0..s];
                for k in done.chunks_exact(s) {
                    let m = simd.splat_f64s(-k[j]);
                    let (x, _) = S::as_mut_simd_f64s(col);
                    let (y, _) = S::as_simd_f64s(&k[j0..s]);
                    for (x, &y) in x.iter_mut().zip(y) {
                        *x = simd.mul_add_f64s(m, y, *x);
                    }
                }
                // Not positive, or NaN: faer's factorisation fails there.
                let diagonal = col[c];
                if diagonal.is_nan() || diagonal <= 0.0 {
                    return false;
                }
                // A positive diagonal has a positive root: only an infinite one fails here.
                let d = diagonal.sqrt();
                if !d.is_finite() {
                    return false;
                }
                let inverse = simd.splat_f64s(d.recip());
                let (x, _) = S::as_mut_simd_f64s(col);
                for x in x {
                    *x = simd.mul_f64s(*x, inverse);
                }
            }
        }
        true
    }
}

/// Rows `r0..r0 + 4R` of the tile's four columns (`tile`, from column `j0`) less their
/// products with each column of `left` (columns `0..j0`), in the columns' order.
#[inline(always)]
fn update<S: Simd, const R: usize>(
    simd: S,
    left: &[f64],
    tile: &mut [f64],
    s: usize,
    j0: usize,
    r0: usize,
) {
    let rows = r0..r0 + 4 * R;
    let mut acc = [[simd.splat_f64s(0.0); R]; 4];
    for (c, acc) in acc.iter_mut().enumerate() {
        let (v, _) = S::as_simd_f64s(&tile[c * s..][rows.clone()]);
        acc.copy_from_slice(&v[..R]);
    }
    for k in left.chunks_exact(s) {
        let (l, _) = S::as_simd_f64s(&k[rows.clone()]);
        let l: &[S::f64s; R] = l.try_into().unwrap();
        let m: &[f64; 4] = k[j0..j0 + 4].try_into().unwrap();
        for (acc, &m) in acc.iter_mut().zip(m) {
            let m = simd.splat_f64s(-m);
            for (a, &l) in acc.iter_mut().zip(l) {
                *a = simd.mul_add_f64s(m, l, *a);
            }
        }
    }
    for (c, acc) in acc.iter().enumerate() {
        let (v, _) = S::as_mut_simd_f64s(&mut tile[c * s..][rows.clone()]);
        v.copy_from_slice(acc);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use faer::dyn_stack::{MemBuffer, MemStack};
    use faer::linalg::cholesky::llt;
    use faer::{Mat, Par};

    /// faer's factor of `a`'s lower triangle, through the calls [`super::super::cholesky`]
    /// makes, or `None` when it fails.
    fn faers(a: &Mat<f64>) -> Option<Mat<f64>> {
        let n = a.nrows();
        let mut l = Mat::zeros(n, n);
        l.copy_from_triangular_lower(a);
        let need = llt::factor::cholesky_in_place_scratch::<f64>(n, Par::Seq, Default::default());
        let mut scratch = MemBuffer::new(need);
        llt::factor::cholesky_in_place(
            l.as_mut(),
            Default::default(),
            Par::Seq,
            MemStack::new(&mut scratch),
            Default::default(),
        )
        .ok()?;
        Some(l)
    }

    /// This module's factor of `a` (lower triangle read) in storage full of `junk`.
    fn ours(a: &Mat<f64>, junk: f64) -> Option<Option<Mat<f64>>> {
        let n = a.nrows();
        let s = stride(n);
        let mut b = vec![junk; s * s];
        for j in 0..n {
            for i in j..n {
                b[i + j * s] = a[(i, j)];
            }
        }
        let ok = factor(&mut b, n)?;
        Some(ok.then(|| Mat::from_fn(n, n, |i, j| if i >= j { b[i + j * s] } else { 0.0 })))
    }

    fn bits(m: &Mat<f64>) -> Vec<u64> {
        let n = m.nrows();
        (0..n)
            .flat_map(|j| (j..n).map(move |i| (i, j)))
            .map(|(i, j)| m[(i, j)].to_bits())
            .collect()
    }

    /// A symmetric positive definite matrix with entries of many magnitudes, `NaN` above
    /// its diagonal.
    fn spd(n: usize, seed: f64) -> Mat<f64> {
        let g = Mat::from_fn(n, n + 3, |i, j| {
            ((i * 31 + j * 17) as f64 * 0.37 + seed).sin() * (1.0 + (i % 5) as f64 * 10.0)
        });
        let mut a = &g * g.transpose();
        for j in 0..n {
            a[(j, j)] += 1e-3 * (j + 1) as f64;
            for i in 0..j {
                a[(i, j)] = f64::NAN;
            }
        }
        a
    }

    #[test]
    fn the_small_factor_is_faers_to_the_last_bit() {
        let Some(_) = ours(&spd(1, 0.0), 0.0) else {
            eprintln!("no x86-64-v3 here: faer factorises every matrix itself");
            return;
        };
        for n in 1..=UNBLOCKED_MAX {
            for (seed, junk) in [(0.1, 0.0), (2.3, f64::NAN), (4.9, 1e300)] {
                let a = spd(n, seed);
                let expected = faers(&a).expect("positive definite");
                let got = ours(&a, junk).unwrap().expect("positive definite");
                assert_eq!(bits(&got), bits(&expected), "n = {n}, seed {seed}");
            }
        }
    }

    #[test]
    fn the_small_factor_fails_where_faers_does() {
        let Some(_) = ours(&spd(1, 0.0), 0.0) else {
            return;
        };
        for n in [1, 5, 16, 17, 33, 60, 64] {
            for bad in [0, n / 2, n - 1] {
                // A diagonal entry made too small for the matrix to be positive definite,
                // zero, negative, infinite and NaN.
                for value in [-1e6, 0.0, -0.0, f64::INFINITY, f64::NAN] {
                    let mut a = spd(n, 1.7);
                    a[(bad, bad)] = value;
                    assert!(faers(&a).is_none(), "n = {n}, {bad}, {value}");
                    assert_eq!(ours(&a, 0.0).unwrap(), None, "n = {n}, {bad}, {value}");
                }
            }
        }
    }
}
