//! The damped normal equations `(H + μD) δ = b` factorised, `D` Marquardt's scale
//! ([`NormalEquations::damping_into`]): the eliminated landmarks' inverted blocks with the
//! Cholesky factor of the reduced system ([`super::schur`]), or a sparse Cholesky of the
//! whole system when it is too large to be dense.

use super::cholesky::{ReducedCholesky, SparseCholesky};
use super::normal_equations::NormalEquations;
use super::schur;
use nalgebra::Matrix2;

/// A factorisation of one system at one damping, in storage kept from one to the next.
#[derive(Debug, Default)]
pub struct Factorization {
    /// The damping `μ` of the factor held (`None`: there is none, or it failed).
    mu: Option<f64>,
    damping: Vec<f64>,
    inverses: Vec<Matrix2<f64>>,
    reduced: ReducedCholesky,
    sparse: SparseCholesky,
    sparse_diagonal: Vec<f64>,
    rhs: Vec<f64>,
}

/// Storage only: a clone starts empty.
impl Clone for Factorization {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl Factorization {
    /// Factorises `H + μD` of `ne`; false if it is not positive definite.
    pub fn factor(&mut self, ne: &NormalEquations, mu: f64) -> bool {
        self.mu = None;
        ne.damping_into(&mut self.damping);
        let ok = if ne.is_sparse() {
            self.sparse_diagonal.clear();
            self.sparse_diagonal
                .extend(self.damping.iter().map(|d| mu * d));
            self.sparse
                .factor(ne.dim(), ne.entries(), &self.sparse_diagonal)
        } else {
            self.factor_reduced(ne, mu)
        };
        if ok {
            self.mu = Some(mu);
        }
        ok
    }

    fn factor_reduced(&mut self, ne: &NormalEquations, mu: f64) -> bool {
        if !schur::invert_landmark_blocks(ne, mu, &self.damping, &mut self.inverses) {
            return false;
        }
        let (damping, inverses) = (&self.damping, &self.inverses);
        self.reduced.factor_with(ne.reduced_dim(), |s| {
            schur::reduced_system(ne, mu, damping, inverses, s)
        })
    }

    /// Drops the factor held (its system changed).
    pub fn forget(&mut self) {
        self.mu = None;
    }

    /// The damping of the factor held, `None` if there is none.
    pub fn mu(&self) -> Option<f64> {
        self.mu
    }

    /// The damping scale `D` of the last factorisation.
    pub fn damping(&self) -> &[f64] {
        &self.damping
    }

    /// Solves `(H + μD) x = b` with the factor held, into `x`.
    pub fn solve(&mut self, ne: &NormalEquations, b: &[f64], x: &mut Vec<f64>) {
        assert!(self.mu.is_some(), "a factorisation to solve with");
        x.clear();
        x.extend_from_slice(b);
        let n = x.len();
        if ne.is_sparse() {
            self.sparse
                .solve_in_place(faer::MatMut::from_column_major_slice_mut(x, n, 1));
            return;
        }
        let r = ne.reduced_dim();
        self.rhs.resize(r, 0.0);
        schur::reduced_rhs(ne, &self.inverses, b, &mut self.rhs);
        self.reduced
            .solve_in_place(faer::MatMut::from_column_major_slice_mut(
                &mut self.rhs,
                r,
                1,
            ));
        x[..r].copy_from_slice(&self.rhs);
        schur::back_substitute(ne, &self.inverses, b, x);
    }

    /// The Cholesky factor of the reduced system (a dense system's).
    pub fn reduced_factor(&self) -> &ReducedCholesky {
        &self.reduced
    }

    /// The eliminated landmarks' inverted damped blocks (a dense system's).
    pub fn landmark_inverses(&self) -> &[Matrix2<f64>] {
        &self.inverses
    }

    /// The sparse factor (a sparse system's).
    pub fn sparse_factor(&self) -> &SparseCholesky {
        &self.sparse
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::ordering::{Ordering, Role};
    use nalgebra::{DVector, Matrix2x3, Vector2};

    /// Observations of three landmarks (one coupled) from three poses, each pose anchored.
    fn system(sparse: bool) -> NormalEquations {
        let mut o = Ordering::default();
        o.assign(
            &[Role::Pose; 3],
            &[Role::Coupled, Role::Observed, Role::Observed],
            true,
        );
        o.sparse = sparse;
        let mut ne = NormalEquations::default();
        ne.reset(&o);
        for p in 0..3 {
            let po = o.pose_offsets[p];
            let anchor = nalgebra::Matrix3::identity() * (1.0 + p as f64);
            ne.add_pose_pair(
                (po, None),
                (&anchor, &anchor, &nalgebra::Vector3::new(0.1, 0.2, -0.1)),
            );
            for l in 0..3 {
                let s = (p * 3 + l) as f64;
                let jp = Matrix2x3::new(-1.0, 0.1 * s, 0.3, 0.2, -1.0, 0.5 - 0.1 * s);
                let jl = Matrix2::new(1.0, 0.05 * s, -0.1, 1.0);
                let r = Vector2::new(0.01 * s, -0.02);
                let mut run = crate::solver::normal_equations::PoseRun::default();
                ne.add_observation(&mut run, po, o.landmark_offsets[l], (&jp, &jl, &r));
                ne.end_run(&mut run);
            }
        }
        ne
    }

    #[test]
    fn the_schur_complement_and_the_sparse_factor_solve_the_damped_system() {
        for mu in [0.0, 1e-3, 10.0] {
            let mut solutions = Vec::new();
            for sparse in [false, true] {
                let ne = system(sparse);
                let mut f = Factorization::default();
                assert!(f.factor(&ne, mu));
                let b: Vec<f64> = (0..ne.dim()).map(|i| (i as f64 * 0.7).sin()).collect();
                let mut x = Vec::new();
                f.solve(&ne, &b, &mut x);
                // (H + μD) x = b, checked with the dense H.
                let mut a = ne.to_dense();
                for (i, d) in f.damping().iter().enumerate() {
                    a[(i, i)] += mu * d;
                }
                let residual = &a * DVector::from_column_slice(&x) - DVector::from_column_slice(&b);
                assert!(
                    residual.amax() < 1e-10,
                    "mu {mu}, sparse {sparse}: {residual}"
                );
                solutions.push(x);
            }
            let gap = solutions[0]
                .iter()
                .zip(&solutions[1])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(gap < 1e-10);
        }
    }

    #[test]
    fn an_indefinite_system_is_not_factorised() {
        let mut o = Ordering::default();
        o.assign(&[Role::Pose; 2], &[], true);
        let mut ne = NormalEquations::default();
        ne.reset(&o);
        // A pose pair measured by one factor only: H is singular, its null space undamped.
        let j = nalgebra::Matrix3::identity();
        ne.add_pose_pair(
            (o.pose_offsets[0], o.pose_offsets[1]),
            (&j, &(-j), &nalgebra::Vector3::zeros()),
        );
        let mut f = Factorization::default();
        assert!(!f.factor(&ne, 0.0));
        assert_eq!(f.mu(), None);
        assert!(f.factor(&ne, 1e-3));
    }
}
