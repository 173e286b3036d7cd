//! The normal equations `H δ = −g` of a Gauss–Newton step, `H = Σ JᵢᵀJᵢ` and `g = Σ Jᵢᵀrᵢ`,
//! accumulated factor by factor (no Jacobian of the whole problem is ever formed).
//!
//! With the [`Ordering`]'s split into a reduced part and eliminated landmarks, `H` is held as
//!
//! ```text
//! H = [ H_rr   W   ]     H_rr dense (its lower triangle), W the 3 × 2 cross blocks of each
//!     [ Wᵀ    H_ll ]     eliminated landmark with the poses that observe it, H_ll 2 × 2 blocks
//! ```
//!
//! which is what the Schur complement of the landmarks reads ([`super::factorization`]). A
//! system too large to be dense keeps the lower triangle of the whole `H` as sparse entries.

use super::ordering::Ordering;
use faer::sparse::Triplet;
use nalgebra::{
    DMatrix, DMatrixView, DVector, Matrix2, Matrix2x3, Matrix3, Matrix3x2, SMatrix, Vector2,
    Vector3,
};

/// Smallest damping scale of a state: one without information still gets damped.
pub const DAMPING_FLOOR: f64 = 1e-9;

/// An eliminated landmark's blocks: `H_ll`, and `H_pl` for each pose (by offset) observing it.
#[derive(Debug, Clone, Default)]
pub struct LandmarkBlock {
    pub h: Matrix2<f64>,
    pub cross: Vec<(usize, Matrix3x2<f64>)>,
}

impl LandmarkBlock {
    /// Adds `block` to the cross block of the pose at `offset`.
    fn add_cross(&mut self, offset: usize, block: Matrix3x2<f64>) {
        match self.cross.last_mut() {
            // Poses mostly come in order: a pose after every listed one is new.
            Some((last, _)) if *last < offset => self.cross.push((offset, block)),
            Some((last, b)) if *last == offset => *b += block,
            None => self.cross.push((offset, block)),
            Some(_) => match self.cross.iter_mut().find(|(o, _)| *o == offset) {
                Some((_, b)) => *b += block,
                None => self.cross.push((offset, block)),
            },
        }
    }
}

/// A pose's block `H_pp` and gradient `g_p` summed over consecutive observations from that
/// pose before they go into the system (observations come pose by pose: one addition to the
/// dense block per pose instead of one per observation).
#[derive(Debug, Default)]
pub struct PoseRun {
    offset: Option<usize>,
    h: Matrix3<f64>,
    g: Vector3<f64>,
}

/// `H` and `g` of one linearisation, in storage kept from one to the next.
#[derive(Debug, Clone, Default)]
pub struct NormalEquations {
    dim: usize,
    reduced_dim: usize,
    sparse: bool,
    /// The lower triangle of `H_rr` (dense systems).
    reduced: DMatrix<f64>,
    /// The eliminated landmarks' blocks, in offset order (dense systems): the first
    /// `eliminated` of them; the rest keep their storage for later systems.
    landmarks: Vec<LandmarkBlock>,
    eliminated: usize,
    /// The lower triangle of `H` as entries, duplicates summed (sparse systems).
    entries: Vec<Triplet<usize, usize, f64>>,
    gradient: DVector<f64>,
}

impl NormalEquations {
    /// Zeroes the system and gives it the shape of `ordering`, in its own storage.
    pub fn reset(&mut self, ordering: &Ordering) {
        self.dim = ordering.dim;
        self.reduced_dim = ordering.reduced_dim;
        self.sparse = ordering.sparse;
        self.entries.clear();
        let (r, dense) = (ordering.reduced_dim, !ordering.sparse);
        super::dense::zeroed(
            &mut self.reduced,
            if dense { r } else { 0 },
            if dense { r } else { 0 },
        );
        self.eliminated = ordering.eliminated_landmarks();
        if self.landmarks.len() < self.eliminated {
            self.landmarks
                .resize_with(self.eliminated, Default::default);
        }
        // A landmark has at most one cross block per pose: room for that many from the start.
        let poses = ordering.pose_offsets.iter().flatten().count();
        for l in &mut self.landmarks[..self.eliminated] {
            l.h = Matrix2::zeros();
            l.cross.clear();
            l.cross.reserve(poses);
        }
        super::dense::reshape_vector(&mut self.gradient, ordering.dim);
        self.gradient.fill(0.0);
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn reduced_dim(&self) -> usize {
        self.reduced_dim
    }

    pub fn is_sparse(&self) -> bool {
        self.sparse
    }

    pub fn gradient(&self) -> &DVector<f64> {
        &self.gradient
    }

    /// The lower triangle of `H_rr` (empty for a sparse system).
    pub fn reduced(&self) -> &DMatrix<f64> {
        &self.reduced
    }

    pub fn landmarks(&self) -> &[LandmarkBlock] {
        &self.landmarks[..self.eliminated]
    }

    pub fn entries(&self) -> &[Triplet<usize, usize, f64>] {
        &self.entries
    }

    fn eliminated(&self, offset: usize) -> Option<usize> {
        (!self.sparse && offset >= self.reduced_dim).then(|| (offset - self.reduced_dim) / 2)
    }

    /// `g[offset..] += v`.
    pub fn add_gradient<const N: usize>(&mut self, offset: usize, v: &SMatrix<f64, N, 1>) {
        let mut g = self.gradient.fixed_rows_mut::<N>(offset);
        g += v;
    }

    /// `H[row.., col..] += block` and its mirror, for two states of the reduced part (or any
    /// two of a sparse system).
    pub fn add_block<const R: usize, const C: usize>(
        &mut self,
        row: usize,
        col: usize,
        block: &SMatrix<f64, R, C>,
    ) {
        if self.sparse {
            self.add_entries(row, col, R, C, |i, j| block[(i, j)]);
        } else if row >= col {
            let mut v = self.reduced.fixed_view_mut::<R, C>(row, col);
            v += block;
        } else {
            let mut v = self.reduced.fixed_view_mut::<C, R>(col, row);
            v += block.transpose();
        }
    }

    /// [`Self::add_block`] for a block whose size is known at run time.
    fn add_block_view(&mut self, row: usize, col: usize, block: DMatrixView<'_, f64>) {
        let (rows, cols) = block.shape();
        if self.sparse {
            self.add_entries(row, col, rows, cols, |i, j| block[(i, j)]);
        } else if row >= col {
            let mut v = self.reduced.view_mut((row, col), (rows, cols));
            v += block;
        } else {
            let mut v = self.reduced.view_mut((col, row), (cols, rows));
            v += block.transpose();
        }
    }

    /// The lower-triangle entries of a block at `(row, col)` (mirrored when above the
    /// diagonal), as sparse entries.
    fn add_entries(
        &mut self,
        row: usize,
        col: usize,
        rows: usize,
        cols: usize,
        at: impl Fn(usize, usize) -> f64,
    ) {
        for j in 0..cols {
            for i in 0..rows {
                let (r, c) = (row + i, col + j);
                if r >= c {
                    self.entries.push(Triplet::new(r, c, at(i, j)));
                } else if row != col {
                    self.entries.push(Triplet::new(c, r, at(i, j)));
                }
            }
        }
    }

    /// An observation's blocks: the pose at `pose` (summed in `run`), the landmark at
    /// `landmark` (either may be fixed), with Jacobians `jp`, `jl` and residual `r`.
    pub fn add_observation(
        &mut self,
        run: &mut PoseRun,
        pose: Option<usize>,
        landmark: Option<usize>,
        (jp, jl, r): (&Matrix2x3<f64>, &Matrix2<f64>, &Vector2<f64>),
    ) {
        if let Some(p) = pose {
            if run.offset != Some(p) {
                self.end_run(run);
                run.offset = Some(p);
            }
            run.h += jp.transpose() * jp;
            run.g += jp.transpose() * r;
        }
        let Some(l) = landmark else {
            return;
        };
        self.add_gradient(l, &(jl.transpose() * r));
        let hll = jl.transpose() * jl;
        match self.eliminated(l) {
            Some(j) => {
                let block = &mut self.landmarks[j];
                block.h += hll;
                if let Some(p) = pose {
                    block.add_cross(p, jp.transpose() * jl);
                }
            }
            None => {
                self.add_block(l, l, &hll);
                if let Some(p) = pose {
                    self.add_block(p, l, &(jp.transpose() * jl));
                }
            }
        }
    }

    /// Adds the pose block `run` summed, and empties it.
    pub fn end_run(&mut self, run: &mut PoseRun) {
        if let Some(p) = run.offset.take() {
            let (h, g) = (std::mem::take(&mut run.h), std::mem::take(&mut run.g));
            self.add_block(p, p, &h);
            self.add_gradient(p, &g);
        }
    }

    /// A factor on two poses (odometry) at offsets `a` and `b` (either may be fixed).
    pub fn add_pose_pair(
        &mut self,
        (a, b): (Option<usize>, Option<usize>),
        (ja, jb, r): (&Matrix3<f64>, &Matrix3<f64>, &Vector3<f64>),
    ) {
        if let Some(a) = a {
            self.add_block(a, a, &(ja.transpose() * ja));
            self.add_gradient(a, &(ja.transpose() * r));
        }
        if let Some(b) = b {
            self.add_block(b, b, &(jb.transpose() * jb));
            self.add_gradient(b, &(jb.transpose() * r));
            if let Some(a) = a {
                self.add_block(b, a, &(jb.transpose() * ja));
            }
        }
    }

    /// A linear prior's information `h` and gradient `g` over its keys, each key's place
    /// given as `(offset in the system or None when fixed, offset in the prior, dimension)`.
    pub fn add_prior(
        &mut self,
        places: &[(Option<usize>, usize, usize)],
        h: &DMatrix<f64>,
        g: &DVector<f64>,
    ) {
        for (a, &(oa, pa, na)) in places.iter().enumerate() {
            let Some(oa) = oa else { continue };
            for k in 0..na {
                self.gradient[oa + k] += g[pa + k];
            }
            for &(ob, pb, nb) in &places[..=a] {
                let Some(ob) = ob else { continue };
                self.add_block_view(oa, ob, h.view((pa, pb), (na, nb)));
            }
        }
    }

    /// The diagonal of `H`, into `out`.
    pub fn diagonal_into(&self, out: &mut Vec<f64>) {
        out.clear();
        if self.sparse {
            out.resize(self.dim, 0.0);
            for t in self.entries.iter().filter(|t| t.row == t.col) {
                out[t.row] += t.val;
            }
            return;
        }
        out.extend((0..self.reduced_dim).map(|i| self.reduced[(i, i)]));
        for l in self.landmarks() {
            out.extend([l.h[(0, 0)], l.h[(1, 1)]]);
        }
    }

    /// Marquardt's damping scale `D`: the diagonal of `H`, floored at [`DAMPING_FLOOR`].
    pub fn damping_into(&self, out: &mut Vec<f64>) {
        self.diagonal_into(out);
        for d in out.iter_mut() {
            *d = d.max(DAMPING_FLOOR);
        }
    }

    /// `H` as a dense symmetric matrix (for tests).
    #[cfg(test)]
    pub fn to_dense(&self) -> DMatrix<f64> {
        let mut h = DMatrix::zeros(0, 0);
        self.to_dense_into(&mut h);
        h
    }

    /// `H` as a dense symmetric matrix into `h` (small systems read whole).
    pub fn to_dense_into(&self, h: &mut DMatrix<f64>) {
        super::dense::zeroed(h, self.dim, self.dim);
        let r = self.reduced_dim;
        if self.sparse {
            for t in &self.entries {
                h[(t.row, t.col)] += t.val;
            }
        } else {
            h.view_mut((0, 0), (r, r)).copy_from(&self.reduced);
            for (j, l) in self.landmarks().iter().enumerate() {
                let o = r + 2 * j;
                h.fixed_view_mut::<2, 2>(o, o).copy_from(&l.h);
                for (p, w) in &l.cross {
                    h.fixed_view_mut::<2, 3>(o, *p).copy_from(&w.transpose());
                }
            }
        }
        // The lower triangle mirrored.
        for j in 0..self.dim {
            for i in 0..j {
                h[(i, j)] = h[(j, i)];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::ordering::Role;

    fn ordering(poses: usize, coupled: usize, observed: usize, sparse: bool) -> Ordering {
        let mut o = Ordering::default();
        let landmarks: Vec<Role> = std::iter::repeat_n(Role::Coupled, coupled)
            .chain(std::iter::repeat_n(Role::Observed, observed))
            .collect();
        o.assign(&vec![Role::Pose; poses], &landmarks, true);
        o.sparse = sparse;
        o
    }

    /// The same observations into a dense and a sparse system: one `H`, one `g`, and each
    /// the sum of the blocks' outer products.
    #[test]
    fn dense_and_sparse_systems_hold_the_same_h() {
        let jp = Matrix2x3::new(1.0, 2.0, 0.5, -1.0, 0.3, 2.0);
        let jl = Matrix2::new(0.7, -0.2, 0.1, 1.1);
        let r = Vector2::new(0.3, -0.6);
        let mut systems = Vec::new();
        for sparse in [false, true] {
            let o = ordering(3, 1, 2, sparse);
            let mut ne = NormalEquations::default();
            ne.reset(&o);
            let mut run = PoseRun::default();
            for (p, l) in [(0, 0), (1, 0), (1, 1), (2, 2), (0, 1), (2, 2)] {
                let po = o.pose_offsets[p];
                let lo = o.landmark_offsets[l];
                ne.add_observation(&mut run, po, lo, (&jp, &jl, &r));
            }
            ne.end_run(&mut run);
            systems.push((ne.to_dense(), ne.gradient().clone()));
        }
        assert_eq!(systems[0].0.shape(), (15, 15));
        assert!((&systems[0].0 - &systems[1].0).amax() < 1e-12);
        assert!((&systems[0].1 - &systems[1].1).amax() < 1e-12);
        // The repeated observation is counted twice: its pose block is 2 JpᵀJp.
        let o = ordering(3, 1, 2, false);
        let (p, l) = (o.pose_offsets[2].unwrap(), o.landmark_offsets[2].unwrap());
        let block = systems[0].0.fixed_view::<3, 3>(p, p).into_owned();
        assert!((block - 2.0 * jp.transpose() * jp).amax() < 1e-12);
        let cross = systems[0].0.fixed_view::<3, 2>(p, l).into_owned();
        assert!((cross - 2.0 * jp.transpose() * jl).amax() < 1e-12);
    }

    #[test]
    fn a_reset_zeroes_every_block() {
        let o = ordering(2, 1, 1, false);
        let mut ne = NormalEquations::default();
        ne.reset(&o);
        let j = Matrix3::identity();
        ne.add_pose_pair(
            (o.pose_offsets[0], o.pose_offsets[1]),
            (&j, &j, &Vector3::new(1.0, 2.0, 3.0)),
        );
        let jp = Matrix2x3::new(1.0, 2.0, 0.5, -1.0, 0.3, 2.0);
        let mut run = PoseRun::default();
        ne.add_observation(
            &mut run,
            o.pose_offsets[0],
            o.landmark_offsets[1],
            (&jp, &Matrix2::identity(), &Vector2::new(1.0, 1.0)),
        );
        ne.end_run(&mut run);
        assert!(ne.to_dense().amax() > 0.0);
        ne.reset(&o);
        assert_eq!(ne.to_dense().amax(), 0.0);
        assert_eq!(ne.gradient().amax(), 0.0);
    }
}
