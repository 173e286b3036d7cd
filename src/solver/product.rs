//! A dense matrix product into kept storage that rounds as nalgebra's does.
//!
//! `C = A B` through nalgebra's `gemm` allocates when the matrices are large enough for
//! nalgebra to hand them to `matrixmultiply`, which makes its packing buffers on each call.
//! The marginalisation multiplies two such products per step. [`product_into`] computes the
//! same numbers without allocating: every entry is the sum of the same products in the same
//! order, each rounded as the path nalgebra takes would round it.
//!
//! - Small matrices (a dimension of at most five): nalgebra's own loop, column by column, each
//!   entry starting from its first product and adding the next ones in turn.
//! - Larger ones, on x86-64: `matrixmultiply`'s kernels, which accumulate each entry from
//!   zero over the inner dimension in order, with a fused multiply-add where the processor
//!   has one (its AVX-512 and AVX2 kernels) and a multiply and an add where it has not.
//! - Anything else (another architecture, an inner dimension beyond one of `matrixmultiply`'s
//!   blocks): nalgebra's `gemm` itself.
//!
//! A unit test compares the two, bit for bit, over shapes on both sides of each threshold.

use nalgebra::DMatrix;

/// nalgebra hands a product to `matrixmultiply` when every dimension exceeds this.
const SMALL_DIM: usize = 5;

/// `matrixmultiply`'s block of the inner dimension for `f64`: within it, an entry is
/// accumulated in one pass.
const INNER_BLOCK: usize = 256;

/// `c = a b`, in `c`'s storage when it has the shape already, with the rounding of
/// `c.gemm(1.0, a, b, 0.0)`.
pub(crate) fn product_into(c: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>) {
    let (m, k, n) = (a.nrows(), a.ncols(), b.ncols());
    assert_eq!(k, b.nrows(), "a product of matching shapes");
    super::normal_equations::reshape(c, m, n);
    if k == 0 {
        c.fill(0.0);
        return;
    }
    if m > SMALL_DIM && n > SMALL_DIM && k > SMALL_DIM {
        match kernel().filter(|_| k <= INNER_BLOCK) {
            Some(Kernel::Fused) => {
                // SAFETY: `kernel` found the fused multiply-add instructions this function
                // is compiled with.
                unsafe { accumulate_fused(c, a, b) }
            }
            Some(Kernel::Separate) => accumulate(c, a, b, true),
            None => c.gemm(1.0, a, b, 0.0),
        }
    } else {
        accumulate(c, a, b, false);
    }
}

/// Whether `m` is square with every entry above its diagonal zero.
pub(crate) fn is_lower_triangular(m: &DMatrix<f64>) -> bool {
    m.is_square() && (0..m.ncols()).all(|c| (0..c).all(|r| m[(r, c)] == 0.0))
}

/// `h = jᵀj` for a square lower triangular `j`, given `jt = jᵀ`: the numbers
/// `product_into(h, jt, j)` gives, at a sixth of its multiplications. Every entry's sum skips
/// only products with a factor above `j`'s diagonal, which are exact zeros that leave a sum
/// started from zero as it was; the rest are summed in the same order, with the same
/// operations. `h` is symmetric to the last bit either way (each term's two factors
/// commute), so the lower triangle is computed and mirrored.
pub(crate) fn gram_of_lower_triangular_into(
    h: &mut DMatrix<f64>,
    jt: &DMatrix<f64>,
    j: &DMatrix<f64>,
) {
    let n = j.nrows();
    assert!(
        j.is_square() && jt.shape() == (n, n),
        "a square factor and its transpose"
    );
    debug_assert!(is_lower_triangular(j));
    let kernel = kernel().filter(|_| n > SMALL_DIM && n <= INNER_BLOCK);
    let Some(kernel) = kernel else {
        // nalgebra's small products start each sum from its first product, and its large
        // ones block the inner dimension: the general product keeps their numbers.
        return product_into(h, jt, j);
    };
    super::normal_equations::reshape(h, n, n);
    match kernel {
        // SAFETY: `kernel` found the fused multiply-add instructions this function is
        // compiled with.
        Kernel::Fused => unsafe { gram_lower_fused(h, jt, j) },
        Kernel::Separate => gram_lower(h, jt, j),
    }
    let h = h.as_mut_slice();
    for c in 0..n {
        for r in c + 1..n {
            h[r * n + c] = h[c * n + r];
        }
    }
}

/// The lower triangle of [`gram_of_lower_triangular_into`], [`accumulate`]'s way from zero.
fn gram_lower(h: &mut DMatrix<f64>, jt: &DMatrix<f64>, j: &DMatrix<f64>) {
    gram_lower_with(h, jt, j, |x, b, e| e + x * b);
}

/// [`gram_lower`] with a fused multiply-add per product, [`accumulate_fused`]'s way.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
fn gram_lower_fused(h: &mut DMatrix<f64>, jt: &DMatrix<f64>, j: &DMatrix<f64>) {
    gram_lower_with(h, jt, j, |x, b, e| x.mul_add(b, e));
}

/// The lower triangle of `jᵀj`, each entry from zero by `add(x, b, e)` per product `x b`, over
/// the products not known to be zero, in order.
#[inline(always)]
fn gram_lower_with(
    h: &mut DMatrix<f64>,
    jt: &DMatrix<f64>,
    j: &DMatrix<f64>,
    add: impl Fn(f64, f64, f64) -> f64,
) {
    let n = j.nrows();
    let (jt, js) = (jt.as_slice(), j.as_slice());
    for (c, column) in h.as_mut_slice().chunks_exact_mut(n).enumerate() {
        column[c..].fill(0.0);
        for p in c..n {
            let bp = js[c * n + p];
            for (e, x) in column[c..=p].iter_mut().zip(&jt[p * n + c..=p * n + p]) {
                *e = add(*x, bp, *e);
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn gram_lower_fused(h: &mut DMatrix<f64>, jt: &DMatrix<f64>, j: &DMatrix<f64>) {
    gram_lower(h, jt, j)
}

/// How `matrixmultiply` accumulates an entry on this processor.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kernel {
    /// A fused multiply-add per product (its AVX-512 and FMA/AVX2 kernels).
    Fused,
    /// A multiply, then an add (its AVX and fallback kernels).
    Separate,
}

#[cfg(target_arch = "x86_64")]
fn kernel() -> Option<Kernel> {
    use std::arch::is_x86_feature_detected as has;
    let fma = has!("fma");
    match (has!("avx512f"), fma && has!("avx2")) {
        // Its AVX-512 kernel fuses with AVX-512's own instructions; the scalar fused
        // multiply-add this code uses needs the FMA extension (every such processor has it).
        (true, _) if fma => Some(Kernel::Fused),
        (true, _) => None,
        (false, true) => Some(Kernel::Fused),
        (false, false) => Some(Kernel::Separate),
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn kernel() -> Option<Kernel> {
    None
}

/// Each entry of `c = a b` as a running sum over the inner dimension, a multiply and then an
/// add: from zero (`from_zero`, `matrixmultiply`'s way) or from the first product
/// (nalgebra's).
fn accumulate(c: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>, from_zero: bool) {
    let m = a.nrows();
    if (1..=SHORT_COLUMN).contains(&m) {
        return accumulate_short(c, a, b, from_zero);
    }
    let k = a.ncols();
    let a = a.as_slice();
    for (j, column) in c.as_mut_slice().chunks_exact_mut(m.max(1)).enumerate() {
        let first = &a[..m];
        let b0 = b[(0, j)];
        if from_zero {
            for (e, x) in column.iter_mut().zip(first) {
                *e = x * b0 + 0.0;
            }
        } else {
            for (e, x) in column.iter_mut().zip(first) {
                *e = x * b0;
            }
        }
        for p in 1..k {
            let bp = b[(p, j)];
            for (e, x) in column.iter_mut().zip(&a[p * m..(p + 1) * m]) {
                *e += x * bp;
            }
        }
    }
}

/// Columns of `a` this short or shorter are multiplied [`COLUMN_GROUP`] columns of `c` at a
/// time ([`accumulate_short`]).
const SHORT_COLUMN: usize = 4;

/// How many columns of `c` [`accumulate_short`] computes together.
const COLUMN_GROUP: usize = 4;

/// [`accumulate`] for `a` of at most [`SHORT_COLUMN`] rows (a row of keys' blocks times a
/// matrix). A column of `c` is then a handful of running sums, each waiting on its last add;
/// [`COLUMN_GROUP`] columns at a time keep that many more sums going at once. Every entry is
/// still the same sum, in the same order, so the numbers are [`accumulate`]'s.
fn accumulate_short(c: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>, from_zero: bool) {
    match a.nrows() {
        1 => accumulate_rows::<1>(c, a, b, from_zero),
        2 => accumulate_rows::<2>(c, a, b, from_zero),
        3 => accumulate_rows::<3>(c, a, b, from_zero),
        _ => accumulate_rows::<4>(c, a, b, from_zero),
    }
}

/// [`accumulate_short`] for `a` of `M` rows.
fn accumulate_rows<const M: usize>(
    c: &mut DMatrix<f64>,
    a: &DMatrix<f64>,
    b: &DMatrix<f64>,
    from_zero: bool,
) {
    let (m, k) = a.shape();
    debug_assert_eq!(m, M);
    let n = b.ncols();
    let (a, b) = (a.as_slice(), b.as_slice());
    let c = c.as_mut_slice();
    let mut j = 0;
    while j < n {
        let g = COLUMN_GROUP.min(n - j);
        let mut acc = [[0.0; M]; COLUMN_GROUP];
        for (jj, sums) in acc.iter_mut().enumerate().take(g) {
            let b0 = b[(j + jj) * k];
            for (e, x) in sums.iter_mut().zip(&a[..M]) {
                *e = if from_zero { x * b0 + 0.0 } else { x * b0 };
            }
        }
        for p in 1..k {
            let column: &[f64; M] = a[p * M..(p + 1) * M].try_into().expect("M rows");
            for (jj, sums) in acc.iter_mut().enumerate().take(g) {
                let bp = b[(j + jj) * k + p];
                for (e, x) in sums.iter_mut().zip(column) {
                    *e += x * bp;
                }
            }
        }
        for (jj, sums) in acc.iter().enumerate().take(g) {
            c[(j + jj) * M..(j + jj + 1) * M].copy_from_slice(sums);
        }
        j += g;
    }
}

/// [`accumulate`] from zero with a fused multiply-add per product. Its sums are kept in
/// registers over the whole inner dimension, [`FUSED_ROWS`] rows by [`COLUMN_GROUP`]
/// columns of `c` at a time, instead of being loaded and stored once per product: each entry
/// is still its running sum from zero over the inner dimension in order. The last block of
/// rows and of columns ends at `c`'s last one and overlaps the block before it: the entries
/// computed twice are computed the same way both times.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
fn accumulate_fused(c: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>) {
    let (m, k) = a.shape();
    let n = b.ncols();
    let (a, b) = (a.as_slice(), b.as_slice());
    let c = c.as_mut_slice();
    // `product_into` calls it only with every dimension above `SMALL_DIM`.
    debug_assert!(n >= COLUMN_GROUP && m > SMALL_DIM);
    let mut j = 0;
    loop {
        fused_columns::<COLUMN_GROUP>(c, a, b, (m, k), j);
        if j + COLUMN_GROUP == n {
            break;
        }
        j = (j + COLUMN_GROUP).min(n - COLUMN_GROUP);
    }
}

/// Rows of `c` that [`accumulate_fused`] keeps in registers at a time.
#[cfg(target_arch = "x86_64")]
const FUSED_ROWS: usize = 8;

/// Columns `j..j + G` of `c = a b` for [`accumulate_fused`], `a` being `m × k` (column-major
/// slices).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "fma")]
#[inline]
fn fused_columns<const G: usize>(
    c: &mut [f64],
    a: &[f64],
    b: &[f64],
    (m, k): (usize, usize),
    j: usize,
) {
    if m < FUSED_ROWS {
        for r in 0..m {
            for jj in 0..G {
                let mut e = 0.0;
                for p in 0..k {
                    e = a[p * m + r].mul_add(b[(j + jj) * k + p], e);
                }
                c[(j + jj) * m + r] = e;
            }
        }
        return;
    }
    let mut i = 0;
    loop {
        let mut acc = [[0.0; FUSED_ROWS]; G];
        for p in 0..k {
            let column: &[f64; FUSED_ROWS] = a[p * m + i..p * m + i + FUSED_ROWS]
                .try_into()
                .expect("a block of rows");
            for (jj, sums) in acc.iter_mut().enumerate() {
                let bp = b[(j + jj) * k + p];
                for (e, x) in sums.iter_mut().zip(column) {
                    *e = x.mul_add(bp, *e);
                }
            }
        }
        for (jj, sums) in acc.iter().enumerate() {
            c[(j + jj) * m + i..(j + jj) * m + i + FUSED_ROWS].copy_from_slice(sums);
        }
        if i + FUSED_ROWS == m {
            break;
        }
        i = (i + FUSED_ROWS).min(m - FUSED_ROWS);
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn accumulate_fused(c: &mut DMatrix<f64>, a: &DMatrix<f64>, b: &DMatrix<f64>) {
    c.gemm(1.0, a, b, 0.0);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matrix(rows: usize, cols: usize, seed: f64) -> DMatrix<f64> {
        DMatrix::from_fn(rows, cols, |i, j| {
            ((i * 31 + j * 17) as f64 * 0.37 + seed).sin() * 10f64.powi((i + 2 * j) as i32 % 7 - 3)
        })
    }

    #[test]
    fn the_gram_of_a_lower_triangular_factor_is_the_product_bit_for_bit() {
        // Sizes on both sides of nalgebra's small threshold and of the inner block, with
        // zeros below the diagonal too (an inverse Cholesky factor has them).
        let mut h = DMatrix::zeros(2, 2);
        for n in [1, 5, 6, 7, 31, 64, 97, 256, 257] {
            for seed in [0.4, 1.9] {
                let mut j = matrix(n, n, seed);
                for c in 0..n {
                    for r in 0..n {
                        if r < c || (r + 2 * c) % 9 == 4 {
                            j[(r, c)] = 0.0;
                        }
                    }
                    j[(c, c)] = 1.0 + c as f64;
                }
                let jt = j.transpose();
                let mut expected = DMatrix::zeros(n, n);
                product_into(&mut expected, &jt, &j);
                gram_of_lower_triangular_into(&mut h, &jt, &j);
                let same = h
                    .iter()
                    .zip(expected.iter())
                    .all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same, "n {n}, seed {seed}, kernel {:?}", kernel());
            }
        }
    }

    #[test]
    fn the_product_rounds_as_nalgebras_bit_for_bit() {
        // Shapes on both sides of nalgebra's threshold in each dimension, and larger ones
        // than one kernel tile, into storage of another shape and of the same one.
        let mut c = DMatrix::zeros(3, 3);
        for &(m, k, n) in &[
            (1, 1, 1),
            (5, 5, 5),
            (6, 5, 6),
            (6, 6, 6),
            (60, 7, 7),
            (60, 7, 60),
            (63, 9, 63),
            (7, 3, 40),
            (9, 6, 17),
            (130, 11, 66),
            // The marginalisation's: rows and columns past the last whole register block.
            (27, 10, 10),
            (27, 10, 27),
            (33, 8, 5),
            (6, 7, 6),
            (16, 6, 8),
            (4, 20, 30),
            (8, 300, 9),
            // A short `a` (a key's rows): several columns of `c` at a time, and what is left.
            (2, 97, 97),
            (3, 40, 7),
            (1, 9, 6),
            (4, 1, 3),
            (2, 0, 5),
        ] {
            for seed in [0.1, 2.3] {
                let (a, b) = (matrix(m, k, seed), matrix(k, n, seed + 1.0));
                let mut expected = DMatrix::zeros(m, n);
                expected.gemm(1.0, &a, &b, 0.0);
                product_into(&mut c, &a, &b);
                assert_eq!(c.shape(), (m, n));
                let same = c
                    .iter()
                    .zip(expected.iter())
                    .all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(
                    same,
                    "{m} × {k} by {k} × {n}, seed {seed}, kernel {:?}",
                    kernel()
                );
            }
        }
    }
}
