//! The Schur complement of the eliminated landmarks: a damped system
//!
//! ```text
//! [ A_rr  W  ] [δr]   [b_r]          A = H + μD
//! [ Wᵀ   A_ll] [δl] = [b_l]
//! ```
//!
//! whose landmark part `A_ll` is block diagonal (2 × 2 per landmark) is solved as
//!
//! ```text
//! S = A_rr − W A_ll⁻¹ Wᵀ,      S δr = b_r − W A_ll⁻¹ b_l,      δl_j = A_jj⁻¹ (b_j − W_jᵀ δr)
//! ```
//!
//! so the cost of a step grows with the reduced part (the poses), not with the landmarks.
//! Each landmark's `W_j` holds one 3 × 2 block per pose that observes it.

use super::normal_equations::{LandmarkBlock, NormalEquations};
use nalgebra::{DMatrix, Matrix2, Vector2};

/// The inverse of each landmark's damped block `A_jj = H_jj + μ diag(D_j)` into `inverses`;
/// false if one is not positive definite.
pub fn invert_landmark_blocks(
    ne: &NormalEquations,
    mu: f64,
    damping: &[f64],
    inverses: &mut Vec<Matrix2<f64>>,
) -> bool {
    let r = ne.reduced_dim();
    inverses.clear();
    for (j, l) in ne.landmarks().iter().enumerate() {
        let o = r + 2 * j;
        let a = l.h + Matrix2::new(mu * damping[o], 0.0, 0.0, mu * damping[o + 1]);
        // A positive definite 2 × 2 block has a positive determinant and trace.
        if !(a.determinant() > 0.0 && a.trace() > 0.0) {
            return false;
        }
        match a.try_inverse() {
            Some(inverse) => inverses.push(inverse),
            None => return false,
        }
    }
    true
}

/// The reduced system `S = A_rr − W A_ll⁻¹ Wᵀ` into the lower triangle of `s` (already the
/// reduced dimension's size).
pub fn reduced_system(
    ne: &NormalEquations,
    mu: f64,
    damping: &[f64],
    inverses: &[Matrix2<f64>],
    s: &mut DMatrix<f64>,
) {
    s.copy_from(ne.reduced());
    for i in 0..ne.reduced_dim() {
        s[(i, i)] += mu * damping[i];
    }
    for (l, inverse) in ne.landmarks().iter().zip(inverses) {
        subtract_landmark(l, inverse, s);
    }
}

/// `S −= W_j A_jj⁻¹ W_jᵀ` for one landmark, on the lower triangle.
fn subtract_landmark(l: &LandmarkBlock, inverse: &Matrix2<f64>, s: &mut DMatrix<f64>) {
    for (x, (a, wa)) in l.cross.iter().enumerate() {
        let wa_inverse = wa * inverse;
        for (b, wb) in &l.cross[x..] {
            let block = wa_inverse * wb.transpose();
            if a >= b {
                let mut v = s.fixed_view_mut::<3, 3>(*a, *b);
                v -= block;
            } else {
                let mut v = s.fixed_view_mut::<3, 3>(*b, *a);
                v -= block.transpose();
            }
        }
    }
}

/// The reduced right-hand side `b_r − W A_ll⁻¹ b_l` into `rhs` (`b` over the whole system).
pub fn reduced_rhs(ne: &NormalEquations, inverses: &[Matrix2<f64>], b: &[f64], rhs: &mut [f64]) {
    let r = ne.reduced_dim();
    rhs.copy_from_slice(&b[..r]);
    for (j, (l, inverse)) in ne.landmarks().iter().zip(inverses).enumerate() {
        let t = inverse * Vector2::new(b[r + 2 * j], b[r + 2 * j + 1]);
        for (a, w) in &l.cross {
            let v = w * t;
            for i in 0..3 {
                rhs[a + i] -= v[i];
            }
        }
    }
}

/// The landmarks' part of the solution, `δl_j = A_jj⁻¹ (b_j − W_jᵀ δr)`, into `x` (whose
/// reduced part holds `δr`).
pub fn back_substitute(ne: &NormalEquations, inverses: &[Matrix2<f64>], b: &[f64], x: &mut [f64]) {
    let r = ne.reduced_dim();
    let (xr, xl) = x.split_at_mut(r);
    for (j, (l, inverse)) in ne.landmarks().iter().zip(inverses).enumerate() {
        let mut bj = Vector2::new(b[r + 2 * j], b[r + 2 * j + 1]);
        for (a, w) in &l.cross {
            bj -= w.transpose() * nalgebra::Vector3::new(xr[*a], xr[a + 1], xr[a + 2]);
        }
        let xj = inverse * bj;
        xl[2 * j] = xj.x;
        xl[2 * j + 1] = xj.y;
    }
}
