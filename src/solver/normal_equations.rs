//! The linear algebra of a Gauss–Newton step: the normal equations `H δ = −g`, their damped
//! solution, and marginal covariances (diagonal blocks of `H⁻¹`).
//!
//! States are ordered poses first (`p`), landmarks last (`l`). When no factor couples two
//! landmarks, `H_ll` is block-diagonal (2×2 per landmark) and the landmarks are eliminated
//! with the Schur complement, leaving the reduced pose system
//!
//! ```text
//! S = H_pp − H_pl H_ll⁻¹ H_lp,      S δp = −g_p + H_pl H_ll⁻¹ g_l,
//! δl_j = H_jj⁻¹ (−g_j − H_jp δp)
//! ```
//!
//! so the cost of a step grows with the number of poses, not with the landmarks; `S` is
//! factorised densely. That is the right tool while the pose part is small (a window).
//! Large problems (a full batch of thousands of poses) and problems where landmarks are
//! coupled use a sparse Cholesky of the whole `H` instead (`faer`, AMD fill-reducing
//! ordering): there a landmark seen from hundreds of poses would make `S` dense, while the
//! ordering eliminates it where it fills least ([`super::cholesky`]).

use super::cholesky::{Cholesky, SymbolicCache};
use faer::sparse::Triplet;
use nalgebra::{
    DMatrix, DMatrixView, DVector, DVectorView, Matrix2, Matrix3, Matrix3x2, Vector2, Vector3,
};

/// Reduced systems up to this dimension are factorised densely.
const DENSE_MAX_DIM: usize = 300;

/// Smallest damping scale of a state.
pub const DAMPING_FLOOR: f64 = 1e-9;

/// A cross block `H_pj` by the pose's offset in the reduced system.
type Cross = (usize, Matrix3x2<f64>);

/// A pose's diagonal block `H_pp` and gradient `g_p` held in registers over a run of
/// consecutive observations from that pose ([`NormalEquations::add_observation_in_run`]):
/// loaded once from the system when the run starts, each observation's terms added in turn,
/// stored once when it ends. Every entry takes the same additions in the same order as when
/// each observation adds to the system directly; only the loads and stores between them go
/// (each of which waited on the one before, a run of about twenty observations per pose).
#[derive(Debug, Default)]
pub struct PoseRun {
    /// The pose's offset, the block and the gradient; `None` outside a run.
    open: Option<(usize, Matrix3<f64>, Vector3<f64>)>,
}

/// Where one landmark's cross blocks are.
#[derive(Clone)]
enum CrossBlocks {
    /// Laid out beforehand ([`NormalEquations::lay_out_cross`]): `len` blocks from `start`
    /// of the array shared by all landmarks (one allocation for the system, not one per
    /// landmark).
    Laid { start: usize, len: usize },
    /// Laid out, then moved to a list of its own by a block for a pose outside the
    /// segment: clearing zeroes the blocks and keeps them.
    Kept(Vec<Cross>),
    /// Not laid out: one block per observer as the blocks come, emptied by clearing.
    Dynamic(Vec<Cross>),
}

/// One eliminated landmark's blocks: `H_jj`, `g_j`, and `H_pj` for every pose that observes
/// it.
#[derive(Clone)]
struct LandmarkBlock {
    hll: Matrix2<f64>,
    g: Vector2<f64>,
    cross: CrossBlocks,
}

impl Default for LandmarkBlock {
    fn default() -> Self {
        Self {
            hll: Matrix2::zeros(),
            g: Vector2::zeros(),
            cross: CrossBlocks::Dynamic(Vec::new()),
        }
    }
}

impl LandmarkBlock {
    /// The cross blocks, with `laid` the laid-out array.
    fn cross<'s>(&'s self, laid: &'s [Cross]) -> &'s [Cross] {
        match &self.cross {
            CrossBlocks::Laid { start, len } => &laid[*start..*start + *len],
            CrossBlocks::Kept(own) | CrossBlocks::Dynamic(own) => own,
        }
    }
}

/// Adds the `R × C` `block` at offsets `(a, b)` of a dense symmetric matrix and its
/// transpose at `(b, a)` (once on the diagonal, `a == b`).
fn add_dense<const R: usize, const C: usize>(
    m: &mut DMatrix<f64>,
    a: usize,
    b: usize,
    block: &nalgebra::SMatrix<f64, R, C>,
) {
    let mut v = m.fixed_view_mut::<R, C>(a, b);
    v += block;
    if a != b {
        let mut w = m.fixed_view_mut::<C, R>(b, a);
        w += block.transpose();
    }
}

/// Gives `m` the shape `rows × cols`, in its storage when that is large enough. The contents
/// are then not meaningful (what was there, zeros beyond it): every caller overwrites them.
pub(crate) fn reshape(m: &mut DMatrix<f64>, rows: usize, cols: usize) {
    if m.shape() == (rows, cols) {
        return;
    }
    let mut data: Vec<f64> = std::mem::replace(m, DMatrix::zeros(0, 0)).data.into();
    data.truncate(rows * cols);
    data.resize(rows * cols, 0.0);
    *m = DMatrix::from_vec(rows, cols, data);
}

/// Gives `v` the length `n`, in its storage when that is large enough. The contents are then
/// not meaningful (what was there, zeros beyond it): every caller overwrites them.
pub(crate) fn reshape_vector(v: &mut DVector<f64>, n: usize) {
    if v.len() == n {
        return;
    }
    let mut data: Vec<f64> = std::mem::replace(v, DVector::zeros(0)).data.into();
    data.truncate(n);
    data.resize(n, 0.0);
    *v = DVector::from_vec(data);
}

/// `m ← ½ (m + mᵀ)` in place, the same numbers as the expression: each pair's one sum (a
/// sum does not depend on the order of its terms), the diagonal as it is (`½ (a + a) = a`).
pub(crate) fn symmetrize(m: &mut DMatrix<f64>) {
    let n = m.nrows();
    for j in 0..n {
        for i in 0..j {
            let v = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

/// Lower-triangle triplets of the whole `H`, for problems without landmark structure.
#[derive(Clone, Default)]
struct General {
    triplets: Vec<Triplet<usize, usize, f64>>,
    /// The diagonal of `H`, kept up to date as blocks are added.
    diag: Vec<f64>,
    /// For a system read whole ([`NormalEquations::new_whole_in`]): `H` itself, both
    /// triangles, into which each block is added as it comes instead of as triplets. Each
    /// entry is the sum, from zero, of the same values in the same order as the triplets'
    /// [`NormalEquations::to_dense_into`] would give it.
    whole: bool,
    /// `H` while `whole`; kept for the next system read whole otherwise.
    h: DMatrix<f64>,
}

impl General {
    fn new(dim: usize) -> Self {
        Self {
            triplets: Vec::new(),
            diag: vec![0.0; dim],
            whole: false,
            h: DMatrix::zeros(0, 0),
        }
    }

    /// Adds the `rows × cols` block `get` at `(row, col)` and its transpose at the mirrored
    /// place, storing the lower triangle only; a diagonal block (`row == col`) is symmetric
    /// and its upper half is not stored.
    fn add(
        &mut self,
        row: usize,
        col: usize,
        rows: usize,
        cols: usize,
        get: impl Fn(usize, usize) -> f64,
    ) {
        if self.whole {
            // Each value where `to_dense_into` scatters its triplet: the entry and its mirror
            // (column-major, `n` rows). A loop of its own: one loop choosing between this and
            // the triplet per value took 1.007x the instructions of a real-time window step.
            let n = self.h.nrows();
            let h = self.h.as_mut_slice();
            for j in 0..cols {
                for i in 0..rows {
                    let (r, c, v) = (row + i, col + j, get(i, j));
                    if r == c {
                        self.diag[r] += v;
                        h[r + r * n] += v;
                    } else if r > c || row != col {
                        h[r + c * n] += v;
                        h[c + r * n] += v;
                    }
                }
            }
            return;
        }
        for j in 0..cols {
            for i in 0..rows {
                let (r, c, v) = (row + i, col + j, get(i, j));
                if r == c {
                    self.diag[r] += v;
                    self.triplets.push(Triplet::new(r, c, v));
                } else if r > c {
                    self.triplets.push(Triplet::new(r, c, v));
                } else if row != col {
                    self.triplets.push(Triplet::new(c, r, v));
                }
            }
        }
    }
}

#[derive(Clone)]
enum Storage {
    Schur {
        /// `H_pp`, dense.
        poses: DMatrix<f64>,
        landmarks: Vec<LandmarkBlock>,
        /// The laid-out cross blocks of every landmark, one segment after another.
        laid: Vec<Cross>,
    },
    General(General),
}

/// `H = Σ JᵢᵀJᵢ` and `g = Σ Jᵢᵀrᵢ`, accumulated block by block.
#[derive(Clone)]
pub struct NormalEquations {
    dim: usize,
    /// Dimension of the pose part (3 per pose); landmarks follow.
    pose_dim: usize,
    storage: Storage,
    gradient: DVector<f64>,
    /// Every value is zero (new, or cleared, and nothing added since): then a clear has
    /// nothing to do. Each method that adds to `H` or `g` resets it.
    zeroed: bool,
    /// The other kind of storage than `storage`'s, from normal equations made earlier in
    /// this storage ([`Self::new_in`]); no part of the system.
    spare: Option<Storage>,
}

/// `(H + μI)` factorised: the reduced pose system and the inverted landmark blocks, or the
/// whole matrix.
pub struct Factorization {
    inner: FactorizationKind,
}

enum FactorizationKind {
    Schur {
        reduced: Option<Cholesky>,
        /// `(H_jj + μI)⁻¹` per landmark.
        inv: Vec<Matrix2<f64>>,
    },
    General(Cholesky),
}

/// What an LM solve keeps from one iteration to the next: the damping scale, the reduced
/// system and the factorisation (the landmark inverses and the factor), the solve's
/// vectors, and the sparse pattern's symbolic analysis. Each is refilled in place, so
/// solving a system of unchanged shape again allocates nothing (the sparse path excepted).
#[derive(Default)]
pub struct Workspace {
    cache: SymbolicCache,
    damp: Vec<f64>,
    reduced: DMatrix<f64>,
    factorization: Option<Factorization>,
    b: Vec<f64>,
    rhs: Vec<f64>,
    delta: Vec<f64>,
    /// A covariance's needed blocks of the reduced system, where each starts among the
    /// columns, and the columns of `S⁻¹` (solved in place).
    needed: Vec<(usize, usize)>,
    starts: Vec<usize>,
    columns: DMatrix<f64>,
}

impl Workspace {
    /// The last [`NormalEquations::solve_damped_in`]'s solution.
    pub fn delta(&self) -> &[f64] {
        &self.delta
    }

    /// The damping scale `D` of the last factorisation.
    pub fn damping(&self) -> &[f64] {
        &self.damp
    }

    /// Moves the sparse pattern's symbolic analysis to `other`, which drops its own: two
    /// workspaces that factorise systems of one pattern in turn analyse it once.
    pub fn move_cache_to(&mut self, other: &mut Workspace) {
        other.cache = std::mem::take(&mut self.cache);
    }
}

impl NormalEquations {
    /// Normal equations over a reduced part of `pose_dim` dimensions (the poses, and any
    /// landmarks a prior couples) followed by `dim − pose_dim` dimensions of landmarks that
    /// only observations touch, eliminated by the Schur complement; `structured` is false when
    /// that split does not hold (then the whole system goes to the sparse Cholesky).
    pub fn new(dim: usize, pose_dim: usize, structured: bool) -> Self {
        debug_assert!(!structured || (dim - pose_dim).is_multiple_of(2));
        // Schur elimination only while the reduced system is small enough to be dense.
        let storage = if structured && pose_dim <= DENSE_MAX_DIM {
            Storage::Schur {
                poses: DMatrix::zeros(pose_dim, pose_dim),
                landmarks: vec![LandmarkBlock::default(); (dim - pose_dim) / 2],
                laid: Vec::new(),
            }
        } else {
            Storage::General(General::new(dim))
        };
        Self {
            dim,
            pose_dim,
            storage,
            gradient: DVector::zeros(dim),
            zeroed: true,
            spare: None,
        }
    }

    /// [`Self::new`] in the storage of `old` (normal equations no longer needed), when there
    /// are any: what it holds is zeroed or replaced, so the result is the same as a new one's.
    pub fn new_in(dim: usize, pose_dim: usize, structured: bool, old: Option<Self>) -> Self {
        debug_assert!(!structured || (dim - pose_dim).is_multiple_of(2));
        let Some(old) = old else {
            return Self::new(dim, pose_dim, structured);
        };
        let Self {
            storage,
            mut gradient,
            spare,
            ..
        } = old;
        let schur = structured && pose_dim <= DENSE_MAX_DIM;
        let is_schur = |s: &Storage| matches!(s, Storage::Schur { .. });
        // The storage of the kind wanted, the other kind's kept as the spare: systems that
        // change between the two then allocate neither again.
        let (storage, spare) = match spare {
            _ if is_schur(&storage) == schur => (storage, spare),
            Some(other) if is_schur(&other) == schur => (other, Some(storage)),
            _ => (Self::new(dim, pose_dim, structured).storage, Some(storage)),
        };
        let storage = match storage {
            Storage::Schur {
                mut poses,
                mut landmarks,
                mut laid,
            } if schur => {
                reshape(&mut poses, pose_dim, pose_dim);
                poses.as_mut_slice().fill(0.0);
                landmarks.truncate((dim - pose_dim) / 2);
                for l in &mut landmarks {
                    l.hll = Matrix2::zeros();
                    l.g = Vector2::zeros();
                    l.cross = match std::mem::replace(
                        &mut l.cross,
                        CrossBlocks::Laid { start: 0, len: 0 },
                    ) {
                        CrossBlocks::Kept(mut own) | CrossBlocks::Dynamic(mut own) => {
                            own.clear();
                            CrossBlocks::Dynamic(own)
                        }
                        CrossBlocks::Laid { .. } => CrossBlocks::Dynamic(Vec::new()),
                    };
                }
                landmarks.resize((dim - pose_dim) / 2, LandmarkBlock::default());
                laid.clear();
                Storage::Schur {
                    poses,
                    landmarks,
                    laid,
                }
            }
            Storage::General(mut g) if !schur => {
                g.triplets.clear();
                g.diag.clear();
                g.diag.resize(dim, 0.0);
                g.whole = false;
                Storage::General(g)
            }
            _ => unreachable!("the storage was chosen by its kind"),
        };
        reshape_vector(&mut gradient, dim);
        gradient.as_mut_slice().fill(0.0);
        Self {
            dim,
            pose_dim,
            storage,
            gradient,
            zeroed: true,
            spare,
        }
    }

    /// Normal equations over `dim` dimensions in the general storage, kept as the matrix `H`
    /// itself rather than as entries, for a small system that is read whole
    /// ([`Self::whole`], [`Self::to_dense_into`]): a marginalisation's. `H` is the same to
    /// the bit as the entries' [`Self::to_dense_into`] gives. In the storage of `old` as
    /// [`Self::new_in`].
    pub fn new_whole_in(dim: usize, old: Option<Self>) -> Self {
        let mut ne = Self::new_in(dim, 0, false, old);
        let Storage::General(g) = &mut ne.storage else {
            unreachable!("an unstructured system is kept in the general storage")
        };
        reshape(&mut g.h, dim, dim);
        g.h.as_mut_slice().fill(0.0);
        g.whole = true;
        ne
    }

    /// `H` of a system kept whole ([`Self::new_whole_in`]), both triangles; `None` for the
    /// other storages.
    pub fn whole(&self) -> Option<&DMatrix<f64>> {
        match &self.storage {
            Storage::General(g) => g.whole.then_some(&g.h),
            Storage::Schur { .. } => None,
        }
    }

    /// Zeroes `H` and `g`, keeping the storage for the next linearisation.
    pub fn clear(&mut self) {
        if std::mem::replace(&mut self.zeroed, true) {
            return;
        }
        self.gradient.as_mut_slice().fill(0.0);
        match &mut self.storage {
            Storage::Schur {
                poses,
                landmarks,
                laid,
            } => {
                poses.as_mut_slice().fill(0.0);
                for (_, w) in laid.iter_mut() {
                    *w = Matrix3x2::zeros();
                }
                for l in landmarks {
                    l.hll = Matrix2::zeros();
                    l.g = Vector2::zeros();
                    match &mut l.cross {
                        CrossBlocks::Laid { .. } => {}
                        CrossBlocks::Kept(own) => {
                            for (_, w) in own {
                                *w = Matrix3x2::zeros();
                            }
                        }
                        CrossBlocks::Dynamic(own) => own.clear(),
                    }
                }
            }
            Storage::General(g) => {
                g.triplets.clear();
                g.diag.fill(0.0);
                if g.whole {
                    g.h.as_mut_slice().fill(0.0);
                }
            }
        }
    }

    pub fn gradient(&self) -> &DVector<f64> {
        &self.gradient
    }

    pub fn add_gradient(&mut self, offset: usize, g: &[f64]) {
        self.zeroed = false;
        for (i, v) in g.iter().enumerate() {
            self.gradient[offset + i] += v;
        }
        if let Storage::Schur { landmarks, .. } = &mut self.storage {
            if offset >= self.pose_dim {
                let j = (offset - self.pose_dim) / 2;
                landmarks[j].g += Vector2::new(g[0], g[1]);
            }
        }
    }

    /// Adds `block` (rows at offset `row`, columns at offset `col`) and its transpose at the
    /// mirrored place; a diagonal block (`row == col`) is added once.
    pub fn add_hessian_block(&mut self, row: usize, col: usize, block: &DMatrix<f64>) {
        self.zeroed = false;
        let pd = self.pose_dim;
        match &mut self.storage {
            Storage::General(g) => {
                g.add(row, col, block.nrows(), block.ncols(), |i, j| block[(i, j)])
            }
            Storage::Schur {
                poses,
                landmarks,
                laid,
            } => match (row < pd, col < pd) {
                (true, true) => {
                    let (r, c) = (block.nrows(), block.ncols());
                    let mut v = poses.view_mut((row, col), (r, c));
                    v += block;
                    if row != col {
                        let mut w = poses.view_mut((col, row), (c, r));
                        w += block.transpose();
                    }
                }
                (true, false) => add_cross(
                    &mut landmarks[(col - pd) / 2],
                    laid,
                    row,
                    Matrix3x2::from_fn(|i, j| block[(i, j)]),
                ),
                (false, true) => add_cross(
                    &mut landmarks[(row - pd) / 2],
                    laid,
                    col,
                    Matrix3x2::from_fn(|i, j| block[(j, i)]),
                ),
                (false, false) => {
                    debug_assert_eq!(
                        row, col,
                        "landmarks are coupled: the ordering should have chosen General"
                    );
                    landmarks[(row - pd) / 2].hll += Matrix2::from_fn(|i, j| block[(i, j)]);
                }
            },
        }
    }

    /// Adds a dense information matrix `h` and gradient `g` over blocks `(offset here, offset
    /// in h and g, size)`, in one pass without forming a block at a time.
    pub fn add_information(
        &mut self,
        at: &[(usize, usize, usize)],
        h: &DMatrix<f64>,
        g: &DVector<f64>,
    ) {
        self.zeroed = false;
        let pd = self.pose_dim;
        for &(o, p, n) in at {
            self.add_gradient(o, &g.as_slice()[p..p + n]);
        }
        for (x, &(oa, pa, na)) in at.iter().enumerate() {
            for &(ob, pb, nb) in &at[x..] {
                match &mut self.storage {
                    Storage::General(gen) => gen.add(oa, ob, na, nb, |i, j| h[(pa + i, pb + j)]),
                    Storage::Schur { poses, .. } if oa < pd && ob < pd => {
                        // Column-major slices, the entries in the order indexing took them.
                        let (hn, pn) = (h.nrows(), poses.nrows());
                        let (hs, ps) = (h.as_slice(), poses.as_mut_slice());
                        for j in 0..nb {
                            let column = &hs[pa + (pb + j) * hn..][..na];
                            for (i, &v) in column.iter().enumerate() {
                                ps[oa + i + (ob + j) * pn] += v;
                                if oa != ob {
                                    ps[ob + j + (oa + i) * pn] += v;
                                }
                            }
                        }
                    }
                    Storage::Schur { .. } => {
                        let block = h.view((pa, pb), (na, nb)).into_owned();
                        self.add_hessian_block(oa, ob, &block);
                    }
                }
            }
        }
    }

    /// Makes room for `n` entries of a system kept as entries (the general storage), so that
    /// accumulating them allocates once; the Schur storage has none.
    pub fn reserve_entries(&mut self, n: usize) {
        if let Storage::General(g) = &mut self.storage {
            g.triplets.reserve(n);
        }
    }

    /// Whether the system is kept as entries (and [`Self::reserve_entries`] makes room).
    pub fn keeps_entries(&self) -> bool {
        matches!(&self.storage, Storage::General(g) if !g.whole)
    }

    /// Makes room for `n` laid-out cross blocks in all (what [`Self::lay_out_cross`] will lay
    /// out), so that laying them out allocates once.
    pub fn reserve_cross(&mut self, n: usize) {
        if let Storage::Schur { laid, .. } = &mut self.storage {
            laid.reserve_exact(n);
        }
    }

    /// Lays out the cross blocks of the eliminated landmark at offset `landmark`: one per
    /// pose offset in `poses`, in that order, so that [`Self::add_observation_at`] adds into
    /// them by index.
    pub fn lay_out_cross(&mut self, landmark: usize, poses: &[usize]) {
        let pd = self.pose_dim;
        if let Storage::Schur {
            landmarks, laid, ..
        } = &mut self.storage
        {
            if landmark >= pd {
                let l = &mut landmarks[(landmark - pd) / 2];
                l.cross = CrossBlocks::Laid {
                    start: laid.len(),
                    len: poses.len(),
                };
                laid.extend(poses.iter().map(|&p| (p, Matrix3x2::zeros())));
            }
        }
    }

    /// Adds the blocks of one pose–landmark observation with Jacobians `jp`, `jl` and
    /// whitened residual `r` (the hot path: no allocation).
    #[cfg(test)]
    pub fn add_observation(
        &mut self,
        pose: Option<usize>,
        landmark: Option<usize>,
        jp: &nalgebra::Matrix2x3<f64>,
        jl: &Matrix2<f64>,
        r: &Vector2<f64>,
    ) {
        self.add_observation_at(pose, landmark, None, jp, jl, r);
    }

    /// [`Self::add_observation`] with the pose's index among the landmark's laid-out cross
    /// blocks, when known: a run of one observation.
    pub fn add_observation_at(
        &mut self,
        pose: Option<usize>,
        landmark: Option<usize>,
        cross: Option<usize>,
        jp: &nalgebra::Matrix2x3<f64>,
        jl: &Matrix2<f64>,
        r: &Vector2<f64>,
    ) {
        let mut run = PoseRun::default();
        self.add_observation_in_run(&mut run, pose, landmark, cross, (jp, jl, r));
        self.end_run(&mut run);
    }

    /// An observation's terms in the Schur storage other than its pose's diagonal block and
    /// gradient: the landmark's block and gradient, and the cross block.
    fn add_landmark_terms(
        &mut self,
        (pose, landmark, cross): (Option<usize>, Option<usize>, Option<usize>),
        (jp, jl, r): (&nalgebra::Matrix2x3<f64>, &Matrix2<f64>, &Vector2<f64>),
    ) {
        let pd = self.pose_dim;
        if let Storage::Schur {
            poses,
            landmarks,
            laid,
        } = &mut self.storage
        {
            if let Some(lo) = landmark.filter(|&lo| lo < pd) {
                // A landmark a prior couples: kept in the reduced system.
                let gl = jl.transpose() * r;
                add_dense(poses, lo, lo, &(jl.transpose() * jl));
                self.gradient[lo] += gl.x;
                self.gradient[lo + 1] += gl.y;
                if let Some(po) = pose {
                    add_dense(poses, po, lo, &(jp.transpose() * jl));
                }
                return;
            }
            if let Some(lo) = landmark {
                let l = &mut landmarks[(lo - pd) / 2];
                let gl = jl.transpose() * r;
                add_in_place(&mut l.hll, &(jl.transpose() * jl));
                add_in_place(&mut l.g, &gl);
                self.gradient[lo] += gl.x;
                self.gradient[lo + 1] += gl.y;
                if let Some(po) = pose {
                    let w = jp.transpose() * jl;
                    match (cross, &mut l.cross) {
                        (Some(i), CrossBlocks::Laid { start, .. }) => {
                            add_in_place(&mut laid[*start + i].1, &w)
                        }
                        (Some(i), CrossBlocks::Kept(own)) => add_in_place(&mut own[i].1, &w),
                        _ => add_cross(l, laid, po, w),
                    }
                }
            }
        }
    }

    /// [`Self::add_observation_at`] with the pose's diagonal block and gradient added in
    /// `run` (see [`PoseRun`]), which starts a run for the pose when it holds another or none;
    /// `(jp, jl, r)` are the observation's Jacobians and residual.
    /// [`Self::end_run`] must come before anything else adds to the system or reads it.
    pub fn add_observation_in_run(
        &mut self,
        run: &mut PoseRun,
        pose: Option<usize>,
        landmark: Option<usize>,
        cross: Option<usize>,
        (jp, jl, r): (&nalgebra::Matrix2x3<f64>, &Matrix2<f64>, &Vector2<f64>),
    ) {
        self.zeroed = false;
        let Storage::Schur { poses, .. } = &self.storage else {
            // A system kept as entries adds each block as it comes (no run is opened on it).
            let Storage::General(g) = &mut self.storage else {
                unreachable!("the storage is one of the two")
            };
            if let Some(po) = pose {
                let hpp = jp.transpose() * jp;
                g.add(po, po, 3, 3, |i, j| hpp[(i, j)]);
                let gp = jp.transpose() * r;
                for i in 0..3 {
                    self.gradient[po + i] += gp[i];
                }
            }
            if let Some(lo) = landmark {
                let hll = jl.transpose() * jl;
                g.add(lo, lo, 2, 2, |i, j| hll[(i, j)]);
                let gl = jl.transpose() * r;
                self.gradient[lo] += gl.x;
                self.gradient[lo + 1] += gl.y;
                if let Some(po) = pose {
                    let hpl = jp.transpose() * jl;
                    g.add(po, lo, 3, 2, |i, j| hpl[(i, j)]);
                }
            }
            return;
        };
        if let Some(po) = pose {
            if !matches!(run.open, Some((o, ..)) if o == po) {
                // This pose's block as the system holds it (another pose's, still in the
                // run, lies elsewhere), then the run before stored.
                let open = (
                    po,
                    poses.fixed_view::<3, 3>(po, po).into_owned(),
                    self.gradient.fixed_rows::<3>(po).into_owned(),
                );
                self.end_run(run);
                run.open = Some(open);
            }
            if let Some((_, h, g)) = &mut run.open {
                add_in_place(h, &(jp.transpose() * jp));
                add_in_place(g, &(jp.transpose() * r));
            }
        }
        self.add_landmark_terms((pose, landmark, cross), (jp, jl, r));
    }

    /// Stores the block and gradient of `run`'s pose, if a run is open, and closes it.
    pub fn end_run(&mut self, run: &mut PoseRun) {
        let Some((po, h, g)) = run.open.take() else {
            return;
        };
        if let Storage::Schur { poses, .. } = &mut self.storage {
            poses.fixed_view_mut::<3, 3>(po, po).copy_from(&h);
            self.gradient.fixed_rows_mut::<3>(po).copy_from(&g);
        }
    }

    /// Adds the blocks of one factor between two poses (odometry) with Jacobians `ja`, `jb`
    /// and whitened residual `r`; `None` for a pose that is not free. No allocation.
    pub fn add_pose_pair(
        &mut self,
        a: Option<usize>,
        b: Option<usize>,
        ja: &Matrix3<f64>,
        jb: &Matrix3<f64>,
        r: &Vector3<f64>,
    ) {
        self.zeroed = false;
        let blocks = [a.map(|o| (o, ja)), b.map(|o| (o, jb))];
        for (x, &(oa, ja)) in blocks.iter().flatten().enumerate() {
            let g = ja.transpose() * r;
            for i in 0..3 {
                self.gradient[oa + i] += g[i];
            }
            for &(ob, jb) in blocks.iter().flatten().skip(x) {
                let h = ja.transpose() * jb;
                match &mut self.storage {
                    Storage::Schur { poses, .. } => {
                        debug_assert!(oa < self.pose_dim && ob < self.pose_dim);
                        add_dense(poses, oa, ob, &h);
                    }
                    Storage::General(g) => g.add(oa, ob, 3, 3, |i, j| h[(i, j)]),
                }
            }
        }
    }

    /// Diagonal of `H`, into `d`.
    fn diagonal_into(&self, d: &mut Vec<f64>) {
        d.clear();
        match &self.storage {
            Storage::Schur {
                poses, landmarks, ..
            } => {
                d.reserve(self.dim);
                d.extend((0..poses.nrows()).map(|i| poses[(i, i)]));
                for l in landmarks {
                    d.push(l.hll[(0, 0)]);
                    d.push(l.hll[(1, 1)]);
                }
            }
            Storage::General(g) => d.extend_from_slice(&g.diag),
        }
    }

    #[cfg(test)]
    /// The largest diagonal entry of `H`.
    pub fn max_diagonal(&self) -> f64 {
        let mut d = Vec::new();
        self.diagonal_into(&mut d);
        d.into_iter().fold(0.0, f64::max)
    }

    /// `H` as a dense matrix (for small problems and tests).
    pub fn to_dense(&self) -> DMatrix<f64> {
        let mut h = DMatrix::zeros(0, 0);
        self.to_dense_into(&mut h);
        h
    }

    /// [`Self::to_dense`] into `h` (in its storage when it is of `H`'s size).
    pub fn to_dense_into(&self, h: &mut DMatrix<f64>) {
        reshape(h, self.dim, self.dim);
        // As a slice: nalgebra's `fill` walks the entries through its strided iterator.
        h.as_mut_slice().fill(0.0);
        let pd = self.pose_dim;
        match &self.storage {
            Storage::Schur {
                poses,
                landmarks,
                laid,
            } => {
                h.view_mut((0, 0), (pd, pd)).copy_from(poses);
                for (j, l) in landmarks.iter().enumerate() {
                    let o = pd + 2 * j;
                    h.fixed_view_mut::<2, 2>(o, o).copy_from(&l.hll);
                    for (a, w) in l.cross(laid) {
                        h.fixed_view_mut::<3, 2>(*a, o).copy_from(w);
                        h.fixed_view_mut::<2, 3>(o, *a).copy_from(&w.transpose());
                    }
                }
            }
            Storage::General(g) if g.whole => h.copy_from(&g.h),
            Storage::General(g) => {
                // Column-major entries, each triplet added where indexing would add it.
                let n = self.dim;
                let entries = h.as_mut_slice();
                for e in &g.triplets {
                    entries[e.row + e.col * n] += e.val;
                    if e.row != e.col {
                        entries[e.col + e.row * n] += e.val;
                    }
                }
            }
        }
    }

    /// The damping scale `D`: the diagonal of `H`, floored so that a state without
    /// information still gets damped.
    pub fn damping_diagonal(&self) -> Vec<f64> {
        let mut d = Vec::new();
        self.damping_into(&mut d);
        d
    }

    /// [`Self::damping_diagonal`] into `d`.
    fn damping_into(&self, d: &mut Vec<f64>) {
        self.diagonal_into(d);
        for v in d.iter_mut() {
            *v = v.max(DAMPING_FLOOR);
        }
    }

    /// Cholesky factorisation of `H + μD` (Marquardt's scaled damping, `D` from
    /// [`Self::damping_diagonal`]); `None` if it is not positive definite.
    pub fn factorize(&self, mu: f64, cache: &mut SymbolicCache) -> Option<Factorization> {
        self.in_new_workspace(cache, |ne, ws| ne.factorize_in(mu, ws))?
            .factorization
    }

    /// Runs `run` in a new workspace around `cache` (handed back after), for a solve that
    /// keeps no workspace of its own; the workspace if `run` succeeded.
    fn in_new_workspace(
        &self,
        cache: &mut SymbolicCache,
        run: impl FnOnce(&Self, &mut Workspace) -> bool,
    ) -> Option<Workspace> {
        let mut ws = Workspace {
            cache: std::mem::take(cache),
            ..Workspace::default()
        };
        let ok = run(self, &mut ws);
        *cache = std::mem::take(&mut ws.cache);
        ok.then_some(ws)
    }

    /// [`Self::factorize`] into `ws.factorization`, in the storage of the factorisation it
    /// replaces; false if `H + μD` is not positive definite (then `ws` holds none).
    fn factorize_in(&self, mu: f64, ws: &mut Workspace) -> bool {
        self.damping_into(&mut ws.damp);
        let previous = ws.factorization.take();
        ws.factorization = match &self.storage {
            Storage::General(g) if g.whole => {
                // Damped in the reduced system's storage, which a general system leaves idle.
                let damped = &mut ws.reduced;
                reshape(damped, self.dim, self.dim);
                damped.copy_from(&g.h);
                for (i, d) in ws.damp.iter().enumerate() {
                    damped[(i, i)] += mu * d;
                }
                let previous = previous.and_then(|f| match f.inner {
                    FactorizationKind::General(c) => Some(c),
                    FactorizationKind::Schur { .. } => None,
                });
                Cholesky::dense_reusing(damped, previous).map(|c| Factorization {
                    inner: FactorizationKind::General(c),
                })
            }
            Storage::General(g) => {
                let damping: Vec<f64> = ws.damp.iter().map(|d| mu * d).collect();
                Cholesky::sparse(self.dim, &g.triplets, &damping, &mut ws.cache).map(|c| {
                    Factorization {
                        inner: FactorizationKind::General(c),
                    }
                })
            }
            Storage::Schur { .. } => {
                let (mut inv, old) = match previous {
                    Some(Factorization {
                        inner: FactorizationKind::Schur { reduced, inv },
                    }) => (inv, reduced),
                    _ => (Vec::new(), None),
                };
                if !self.schur_complement(mu, &ws.damp, &mut inv, &mut ws.reduced) {
                    return false;
                }
                let reduced = if self.pose_dim == 0 {
                    Some(None)
                } else {
                    Cholesky::dense_reusing(&ws.reduced, old).map(Some)
                };
                reduced.map(|reduced| Factorization {
                    inner: FactorizationKind::Schur { reduced, inv },
                })
            }
        };
        ws.factorization.is_some()
    }

    /// The landmarks eliminated from `H + μD`: the inverse of each damped landmark block
    /// into `inv` and the reduced system `S` into `s` (its lower triangle; left alone
    /// without a reduced part); false if a landmark block is not positive definite or the
    /// storage is the general one, which has none.
    fn schur_complement(
        &self,
        mu: f64,
        damp: &[f64],
        inv: &mut Vec<Matrix2<f64>>,
        s: &mut DMatrix<f64>,
    ) -> bool {
        let pd = self.pose_dim;
        let Storage::Schur {
            poses,
            landmarks,
            laid,
        } = &self.storage
        else {
            return false;
        };
        inv.clear();
        inv.reserve(landmarks.len());
        for (j, l) in landmarks.iter().enumerate() {
            let o = pd + 2 * j;
            let a = l.hll + Matrix2::new(mu * damp[o], 0.0, 0.0, mu * damp[o + 1]);
            // Positive definite 2×2: positive determinant and trace.
            if !(a.determinant() > 0.0 && a.trace() > 0.0) {
                return false;
            }
            let Some(ai) = a.try_inverse() else {
                return false;
            };
            inv.push(ai);
        }
        if pd == 0 {
            return true;
        }
        reshape(s, poses.nrows(), poses.ncols());
        s.copy_from(poses);
        for (l, ai) in landmarks.iter().zip(inv.iter()) {
            // Only the lower triangle: the Cholesky reads no more.
            let cross = l.cross(laid);
            for (x, (a, wa)) in cross.iter().enumerate() {
                let wa_ai = wa * ai;
                for (b, wb) in &cross[x..] {
                    // `s − x` is `s + (−x)` to the bit: the block is subtracted, not negated
                    // and added.
                    let block = wa_ai * wb.transpose();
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
        for i in 0..pd {
            s[(i, i)] += mu * damp[i];
        }
        true
    }

    /// The reduced system of `H + μD` (lower triangle), for timing the Schur complement
    /// apart from the factorisation.
    pub fn reduced_system(&self, mu: f64) -> Option<DMatrix<f64>> {
        let mut s = DMatrix::zeros(0, 0);
        let ok = self.schur_complement(mu, &self.damping_diagonal(), &mut Vec::new(), &mut s);
        (ok && self.pose_dim > 0).then_some(s)
    }

    /// Solves `(H + μD) δ = −g`; `None` if the system is not positive definite or the
    /// solution is not finite.
    pub fn solve_damped(&self, mu: f64, cache: &mut SymbolicCache) -> Option<DVector<f64>> {
        self.in_new_workspace(cache, |ne, ws| ne.solve_damped_in(mu, ws))
            .map(|ws| DVector::from_vec(ws.delta))
    }

    /// [`Self::solve_damped`] in `ws`: the solution is [`Workspace::delta`] and the damping
    /// scale [`Workspace::damping`]; false if there is none.
    pub fn solve_damped_in(&self, mu: f64, ws: &mut Workspace) -> bool {
        if !self.factorize_in(mu, ws) {
            return false;
        }
        let Workspace {
            factorization,
            b,
            rhs,
            delta,
            ..
        } = ws;
        let Some(f) = factorization else {
            return false;
        };
        b.clear();
        b.extend(self.gradient.as_slice().iter().map(|g| -g));
        self.solve_with(f, b, rhs, delta);
        delta.iter().all(|v| v.is_finite())
    }

    /// Solves `(H + μI) x = b` with a factorisation of this system, into `x` (`rhs` is the
    /// reduced right-hand side's storage).
    fn solve_with(&self, f: &Factorization, b: &[f64], rhs: &mut Vec<f64>, x: &mut Vec<f64>) {
        let pd = self.pose_dim;
        x.clear();
        match (&f.inner, &self.storage) {
            (FactorizationKind::General(c), _) => {
                x.extend_from_slice(b);
                c.solve_vector(x);
            }
            (
                FactorizationKind::Schur { reduced, inv },
                Storage::Schur {
                    landmarks, laid, ..
                },
            ) => {
                x.resize(self.dim, 0.0);
                // rhs_p = b_p − Σ_j H_pj H_jj⁻¹ b_j
                rhs.clear();
                rhs.extend_from_slice(&b[..pd]);
                for (j, (l, ai)) in landmarks.iter().zip(inv).enumerate() {
                    let bj = Vector2::new(b[pd + 2 * j], b[pd + 2 * j + 1]);
                    let t = ai * bj;
                    for (a, w) in l.cross(laid) {
                        let v = w * t;
                        for i in 0..3 {
                            rhs[a + i] -= v[i];
                        }
                    }
                }
                let (xp, xl) = x.split_at_mut(pd);
                if let Some(c) = reduced {
                    c.solve_vector(rhs);
                    xp.copy_from_slice(rhs);
                }
                let xp = DVectorView::from_slice(xp, pd);
                for (j, (l, ai)) in landmarks.iter().zip(inv).enumerate() {
                    let mut bj = Vector2::new(b[pd + 2 * j], b[pd + 2 * j + 1]);
                    for (a, w) in l.cross(laid) {
                        bj -= w.transpose() * xp.fixed_rows::<3>(*a);
                    }
                    let xj = ai * bj;
                    xl[2 * j] = xj.x;
                    xl[2 * j + 1] = xj.y;
                }
            }
            (FactorizationKind::Schur { .. }, Storage::General(_)) => {
                unreachable!("a factorisation belongs to the system that made it")
            }
        }
    }

    /// The block of `H⁻¹` over the dimensions `dims` (in that order, rows and columns), from
    /// one solve per dimension with the factorisation `ws` holds (that of `H` itself, as
    /// [`Self::covariance_blocks_each_in`] leaves it), symmetrised, into `out`; false if `ws`
    /// holds none or an entry is not finite.
    pub fn covariance_columns_of_factorization(
        &self,
        dims: &[usize],
        ws: &mut Workspace,
        out: &mut DMatrix<f64>,
    ) -> bool {
        let Workspace {
            factorization: Some(f),
            b: e,
            rhs,
            delta: x,
            ..
        } = ws
        else {
            return false;
        };
        reshape(out, dims.len(), dims.len());
        e.clear();
        e.resize(self.dim, 0.0);
        for (c, &d) in dims.iter().enumerate() {
            e[d] = 1.0;
            self.solve_with(f, e, rhs, x);
            e[d] = 0.0;
            for (r, &i) in dims.iter().enumerate() {
                out[(r, c)] = x[i];
            }
        }
        if !out.iter().all(|v| v.is_finite()) {
            return false;
        }
        symmetrize(out);
        true
    }

    /// Diagonal blocks of `H⁻¹` for the given `(offset, size)` ranges, symmetrised; `None`
    /// if `H` is singular or a block is not finite.
    pub fn covariance_blocks(&self, ranges: &[(usize, usize)]) -> Option<Vec<DMatrix<f64>>> {
        let mut out = Vec::with_capacity(ranges.len());
        if !self.covariance_blocks_each(ranges, |_, b| out.push(b.into_owned())) {
            return None;
        }
        out.into_iter()
            .map(|b| {
                b.iter()
                    .all(|v| v.is_finite())
                    .then(|| 0.5 * (&b + b.transpose()))
            })
            .collect()
    }

    /// The diagonal blocks of `H⁻¹` for the given `(offset, size)` ranges, each handed to
    /// `block` with its range's index as it is extracted (as computed, not symmetrised), so
    /// that a caller keeps them without a matrix of its own per block; false (and no block)
    /// if `H` is singular.
    pub fn covariance_blocks_each(
        &self,
        ranges: &[(usize, usize)],
        block: impl FnMut(usize, DMatrixView<'_, f64>),
    ) -> bool {
        self.covariance_blocks_each_in(ranges, &mut Workspace::default(), block)
    }

    /// [`Self::covariance_blocks_each`] with the factorisation in `ws` (in the storage of the
    /// one it holds, as a solve's).
    pub fn covariance_blocks_each_in(
        &self,
        ranges: &[(usize, usize)],
        ws: &mut Workspace,
        block: impl FnMut(usize, DMatrixView<'_, f64>),
    ) -> bool {
        self.factorize_in(0.0, ws) && self.covariance_blocks_of_factorization(ranges, ws, block)
    }

    /// [`Self::covariance_blocks_each_in`] from the factorisation `ws` holds, that of this
    /// system's last solve (`H + μD` at the μ it was solved with), without factorising
    /// again; false if `ws` holds none.
    pub fn covariance_blocks_of_factorization(
        &self,
        ranges: &[(usize, usize)],
        ws: &mut Workspace,
        mut block: impl FnMut(usize, DMatrixView<'_, f64>),
    ) -> bool {
        let Workspace {
            factorization: Some(f),
            needed,
            starts,
            columns,
            ..
        } = ws
        else {
            return false;
        };
        let pd = self.pose_dim;
        match (&f.inner, &self.storage) {
            (
                FactorizationKind::Schur { reduced, inv },
                Storage::Schur {
                    landmarks, laid, ..
                },
            ) => {
                // Blocks of the reduced system whose columns of S⁻¹ are needed, by offset and
                // size: the requested ones, and the observers of requested landmarks.
                let observers = |o: usize| landmarks[(o - pd) / 2].cross(laid);
                needed.clear();
                for &(o, n) in ranges {
                    if o < pd {
                        needed.push((o, n));
                    } else {
                        needed.extend(observers(o).iter().map(|(a, _)| (*a, 3)));
                    }
                }
                needed.sort_unstable();
                needed.dedup();
                // Column of S⁻¹'s extract where each needed block starts, by the block's
                // offset (`needed` is sorted by it).
                starts.clear();
                let mut width = 0;
                for &(_, n) in needed.iter() {
                    starts.push(width);
                    width += n;
                }
                let col = |a: usize| {
                    let i = needed.partition_point(|&(o, _)| o < a);
                    debug_assert_eq!(needed[i].0, a, "a needed block");
                    starts[i]
                };
                // Columns of S⁻¹ for the needed blocks: S X = E, solved in place, from the
                // first row of the factor's trailing block that holds them on (`E` is zero
                // above it, and no row above is read): the latest pose's covariance is a
                // solve of the last few rows.
                let (sinv, start) = match reduced {
                    Some(c) if !needed.is_empty() => {
                        let start = c.trailing_start(needed[0].0);
                        reshape(columns, pd - start, width);
                        columns.fill(0.0);
                        for &(a, n) in needed.iter() {
                            for k in 0..n {
                                columns[(a - start + k, col(a) + k)] = 1.0;
                            }
                        }
                        c.solve_trailing_matrix(start, columns);
                        (&*columns, start)
                    }
                    _ => {
                        reshape(columns, pd, 0);
                        (&*columns, 0)
                    }
                };
                for (i, &(o, n)) in ranges.iter().enumerate() {
                    if o < pd {
                        block(i, sinv.view((o - start, col(o)), (n, n)));
                    } else {
                        // Σ_jj = A⁻¹ + A⁻¹ H_jp S⁻¹ H_pj A⁻¹
                        let j = (o - pd) / 2;
                        let ai = inv[j];
                        let cross = landmarks[j].cross(laid);
                        let mut m = Matrix2::zeros();
                        for (a, wa) in cross {
                            for (b, wb) in cross {
                                let sab: Matrix3<f64> =
                                    sinv.fixed_view::<3, 3>(*a - start, col(*b)).into_owned();
                                m += wa.transpose() * sab * wb;
                            }
                        }
                        let s = ai + ai * m * ai;
                        block(i, DMatrixView::from_slice(s.as_slice(), 2, 2));
                    }
                }
            }
            _ => {
                let cols: usize = ranges.iter().map(|r| r.1).sum();
                let mut e = DMatrix::zeros(self.dim, cols);
                let mut c = 0;
                for &(o, n) in ranges {
                    for k in 0..n {
                        e[(o + k, c + k)] = 1.0;
                    }
                    c += n;
                }
                let x = match &f.inner {
                    FactorizationKind::General(ch) => ch.solve(&e),
                    FactorizationKind::Schur { .. } => unreachable!(),
                };
                let mut c = 0;
                for (i, &(o, n)) in ranges.iter().enumerate() {
                    block(i, x.view((o, c), (n, n)));
                    c += n;
                }
            }
        }
        true
    }
}

/// `dst += src` entry by entry, inlined: nalgebra's `+=` on small fixed blocks is a call per
/// block where it is not inlined, and this is the same sum of each entry.
#[inline(always)]
fn add_in_place<const R: usize, const C: usize>(
    dst: &mut nalgebra::SMatrix<f64, R, C>,
    src: &nalgebra::SMatrix<f64, R, C>,
) {
    for (d, s) in dst.as_mut_slice().iter_mut().zip(src.as_slice()) {
        *d += s;
    }
}

/// Adds `block` to the landmark's cross block for `pose`, making one if it has none. A
/// laid-out landmark that gets a block outside its segment moves its blocks to its own list.
fn add_cross(l: &mut LandmarkBlock, laid: &mut [Cross], pose: usize, block: Matrix3x2<f64>) {
    let own = match &mut l.cross {
        CrossBlocks::Laid { start, len } => {
            let segment = &mut laid[*start..*start + *len];
            if let Some((_, w)) = segment.iter_mut().find(|(a, _)| *a == pose) {
                *w += block;
                return;
            }
            l.cross = CrossBlocks::Kept(segment.to_vec());
            let CrossBlocks::Kept(own) = &mut l.cross else {
                unreachable!("just moved")
            };
            own
        }
        CrossBlocks::Kept(own) | CrossBlocks::Dynamic(own) => own,
    };
    match own.iter_mut().find(|(a, _)| *a == pose) {
        Some((_, w)) => *w += block,
        None => own.push((pose, block)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    /// A random SPD system of `poses` poses and `landmarks` landmarks, each landmark seen by
    /// a few poses, plus pose–pose links; returned with its dense matrix.
    fn system(poses: usize, landmarks: usize, structured: bool) -> (NormalEquations, DMatrix<f64>) {
        system_in(poses, landmarks, structured, None)
    }

    /// [`system`] in the storage of `old` normal equations, when given.
    fn system_in(
        poses: usize,
        landmarks: usize,
        structured: bool,
        old: Option<NormalEquations>,
    ) -> (NormalEquations, DMatrix<f64>) {
        let pd = 3 * poses;
        let dim = pd + 2 * landmarks;
        system_into(
            NormalEquations::new_in(dim, pd, structured, old),
            poses,
            landmarks,
        )
    }

    /// [`system`]'s blocks added to `ne`, made for `poses` poses and `landmarks` landmarks.
    fn system_into(
        mut ne: NormalEquations,
        poses: usize,
        landmarks: usize,
    ) -> (NormalEquations, DMatrix<f64>) {
        let pd = 3 * poses;
        let dim = pd + 2 * landmarks;
        let mut dense = DMatrix::zeros(dim, dim);
        let mut grad = DVector::zeros(dim);
        let mut k = 0usize;
        let mut v = || {
            k += 1;
            ((k as f64) * 0.618).sin()
        };
        let add = |ne: &mut NormalEquations,
                   dense: &mut DMatrix<f64>,
                   blocks: Vec<(usize, DMatrix<f64>)>| {
            let rows = blocks[0].1.nrows();
            let mut full = DMatrix::zeros(rows, dim);
            for (x, (oa, ja)) in blocks.iter().enumerate() {
                full.view_mut((0, *oa), (rows, ja.ncols())).copy_from(ja);
                for (ob, jb) in &blocks[x..] {
                    ne.add_hessian_block(*oa, *ob, &(ja.transpose() * jb));
                }
            }
            *dense += full.transpose() * &full;
        };
        for a in 0..poses {
            let j = DMatrix::from_fn(3, 3, |i, c| if i == c { 1.0 } else { 0.0 } + 0.1 * v());
            add(&mut ne, &mut dense, vec![(3 * a, j)]);
            if a + 1 < poses {
                let ja = DMatrix::from_fn(3, 3, |_, _| v());
                let jb = DMatrix::from_fn(3, 3, |_, _| v());
                add(&mut ne, &mut dense, vec![(3 * a, ja), (3 * (a + 1), jb)]);
            }
            // An odometry-like factor through the allocation-free path, to the pose after
            // next (and one with its first pose not free, as at the start of a window).
            if a + 2 < poses {
                let ja = Matrix3::from_fn(|_, _| v());
                let jb = Matrix3::from_fn(|_, _| v());
                let r = Vector3::new(v(), v(), v());
                let first = (a % 5 != 0).then_some(3 * a);
                ne.add_pose_pair(first, Some(3 * (a + 2)), &ja, &jb, &r);
                let mut full = DMatrix::zeros(3, dim);
                if first.is_some() {
                    full.fixed_view_mut::<3, 3>(0, 3 * a).copy_from(&ja);
                }
                full.fixed_view_mut::<3, 3>(0, 3 * (a + 2)).copy_from(&jb);
                dense += full.transpose() * &full;
                grad += full.transpose() * r;
            }
        }
        for l in 0..landmarks {
            for a in [l % poses, (l * 7 + 3) % poses] {
                let jp = nalgebra::Matrix2x3::from_fn(|_, _| v());
                let jl = Matrix2::from_fn(|i, c| if i == c { 2.0 } else { 0.0 } + 0.3 * v());
                let r = Vector2::new(v(), v());
                ne.add_observation(Some(3 * a), Some(pd + 2 * l), &jp, &jl, &r);
                let mut full = DMatrix::zeros(2, dim);
                full.fixed_view_mut::<2, 3>(0, 3 * a).copy_from(&jp);
                full.fixed_view_mut::<2, 2>(0, pd + 2 * l).copy_from(&jl);
                dense += full.transpose() * &full;
                grad += full.transpose() * r;
            }
        }
        assert_relative_eq!(*ne.gradient(), grad, epsilon = 1e-12);
        (ne, dense)
    }

    #[test]
    fn a_clear_after_each_kind_of_addition_leaves_zeros() {
        // A new system is zero and its first clear does nothing; after any addition a clear
        // zeroes again. Each adder on its own, on each storage: the Schur one, the general one
        // and the general one kept whole.
        for kind in ["structured", "general", "whole"] {
            let (pd, dim) = (6, 10);
            let adders: [&dyn Fn(&mut NormalEquations); 6] = [
                &|ne| ne.add_gradient(pd, &[1.0, 2.0]),
                &|ne| ne.add_hessian_block(0, 3, &DMatrix::from_element(3, 3, 1.0)),
                &|ne| {
                    let h = DMatrix::from_element(3, 3, 1.0);
                    ne.add_information(&[(3, 0, 3)], &h, &DVector::from_element(3, 1.0))
                },
                &|ne| {
                    let (jp, jl) = (nalgebra::Matrix2x3::repeat(1.0), Matrix2::identity());
                    ne.add_observation_at(Some(3), Some(pd), None, &jp, &jl, &Vector2::repeat(1.0))
                },
                &|ne| {
                    let j = Matrix3::identity();
                    ne.add_pose_pair(Some(0), Some(3), &j, &j, &Vector3::repeat(1.0))
                },
                &|ne| {
                    ne.add_observation(
                        Some(0),
                        Some(pd + 2),
                        &nalgebra::Matrix2x3::repeat(1.0),
                        &Matrix2::identity(),
                        &Vector2::repeat(1.0),
                    )
                },
            ];
            for (k, add) in adders.iter().enumerate() {
                let mut ne = match kind {
                    "whole" => NormalEquations::new_whole_in(dim, None),
                    _ => NormalEquations::new(dim, pd, kind == "structured"),
                };
                ne.clear();
                add(&mut ne);
                let before = ne.to_dense().abs().sum() + ne.gradient().abs().sum();
                assert!(before > 0.0, "adder {k} added nothing");
                ne.clear();
                assert_eq!(ne.to_dense(), DMatrix::zeros(dim, dim), "{kind}, adder {k}");
                assert_eq!(*ne.gradient(), DVector::zeros(dim), "{kind}, adder {k}");
            }
        }
    }

    #[test]
    fn a_kept_workspace_solves_as_a_new_one_bit_for_bit() {
        // One workspace through systems of every path and of changing sizes, as LM keeps it
        // over its iterations: each solve equals a solve in a new workspace, bit for bit.
        // Each shape twice in a row, the second with another H and g.
        let systems: Vec<NormalEquations> =
            [(5, 7, true), (120, 40, true), (6, 9, true), (30, 25, false)]
                .into_iter()
                .flat_map(|(p, l, s)| {
                    let mut other = system(p, l, s).0;
                    other.add_hessian_block(0, 0, &DMatrix::from_diagonal_element(3, 3, 0.7));
                    other.add_gradient(0, &[1.0, -2.0, 0.5]);
                    [system(p, l, s).0, other]
                })
                .collect();
        let mut ws = Workspace::default();
        for ne in &systems {
            for mu in [1e-3, 10.0, 0.0] {
                let fresh = ne.solve_damped(mu, &mut SymbolicCache::default()).unwrap();
                assert!(ne.solve_damped_in(mu, &mut ws));
                assert_eq!(ws.delta(), fresh.as_slice(), "mu {mu}, dim {}", ne.dim);
            }
        }
    }

    #[test]
    fn normal_equations_in_kept_storage_are_new_ones_bit_for_bit() {
        // One storage through systems of both storages and of growing and shrinking sizes,
        // as a window's compile storage keeps it from step to step: each system equals one
        // made new, entry for entry, and solves the same, bit for bit.
        let mut kept: Option<NormalEquations> = None;
        for (p, l, s) in [
            (5, 7, true),
            (20, 40, true),
            (6, 9, true),
            (30, 25, false),
            (20, 41, true),
            (4, 3, false),
            (4, 3, true),
        ] {
            let (fresh, dense) = system(p, l, s);
            let (ne, _) = system_in(p, l, s, kept.take());
            assert_eq!(
                ne.to_dense(),
                fresh.to_dense(),
                "{p} poses, {l} landmarks, {s}"
            );
            assert_relative_eq!(ne.to_dense(), dense, epsilon = 1e-12);
            assert_eq!(ne.gradient(), fresh.gradient());
            for mu in [1e-3, 0.0] {
                let mut cache = SymbolicCache::default();
                assert_eq!(
                    ne.solve_damped(mu, &mut cache),
                    fresh.solve_damped(mu, &mut SymbolicCache::default()),
                    "{p} poses, {l} landmarks, {s}, mu {mu}"
                );
            }
            kept = Some(ne);
        }
    }

    #[test]
    fn a_system_kept_whole_is_its_entries_scattered_bit_for_bit() {
        // One storage through whole systems of changing sizes and general ones, as a
        // marginalisation's and a solve's might share it: each whole `H` is the dense `H` of
        // the same blocks kept as entries, bit for bit, with a dense prior's information on
        // top; it solves, and a general system in the same storage keeps entries again.
        let to_bits = |m: &DMatrix<f64>| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let mut kept: Option<NormalEquations> = None;
        for (p, l) in [(5, 7), (6, 9), (4, 3), (30, 25), (5, 7)] {
            let dim = 3 * p + 2 * l;
            let (mut entries, dense) = system(p, l, false);
            let (mut whole, _) = system_into(NormalEquations::new_whole_in(dim, kept.take()), p, l);
            // A prior over the second pose and the last landmark, in blocks out of order.
            let h = DMatrix::from_fn(5, 5, |i, j| 1.0 / (1.0 + i as f64 + j as f64));
            let g = DVector::from_fn(5, |i, _| 0.25 * i as f64 - 0.4);
            let at = [(dim - 2, 3, 2), (3, 0, 3)];
            entries.add_information(&at, &h, &g);
            whole.add_information(&at, &h, &g);
            assert!(!whole.keeps_entries() && entries.keeps_entries());
            let h_whole = whole.whole().expect("kept whole").clone();
            assert_eq!(
                to_bits(&h_whole),
                to_bits(&entries.to_dense()),
                "{p} poses, {l} landmarks"
            );
            assert_eq!(to_bits(&whole.to_dense()), to_bits(&h_whole));
            assert_eq!(whole.gradient(), entries.gradient());
            assert_eq!(whole.damping_diagonal(), entries.damping_diagonal());
            assert_relative_eq!(
                h_whole,
                dense + {
                    let mut prior = DMatrix::zeros(dim, dim);
                    for &(oa, pa, na) in &at {
                        for &(ob, pb, nb) in &at {
                            prior
                                .view_mut((oa, ob), (na, nb))
                                .copy_from(&h.view((pa, pb), (na, nb)));
                        }
                    }
                    prior
                },
                epsilon = 1e-12
            );
            for mu in [0.0, 1e-3] {
                let x = whole
                    .solve_damped(mu, &mut SymbolicCache::default())
                    .unwrap();
                let d = DMatrix::from_diagonal(&DVector::from_vec(whole.damping_diagonal()));
                assert_relative_eq!((&h_whole + d * mu) * &x, -whole.gradient(), epsilon = 1e-8);
            }
            kept = Some(whole);
        }
        let (general, _) = system_in(5, 7, false, kept);
        assert!(general.whole().is_none() && general.keeps_entries());
        assert_eq!(general.to_dense(), system(5, 7, false).0.to_dense());
    }

    #[test]
    fn every_path_solves_the_same_system() {
        // Dense reduced system, sparse reduced system, and the general sparse path.
        for (poses, landmarks, structured) in
            [(5, 7, true), (120, 40, true), (30, 25, false), (0, 3, true)]
        {
            let (ne, dense) = system(poses.max(1), landmarks, structured);
            assert_relative_eq!(ne.to_dense(), dense, epsilon = 1e-12);
            let dim = dense.nrows();
            let mut cache = SymbolicCache::default();
            for mu in [0.0, 1e-3, 10.0] {
                let x = ne.solve_damped(mu, &mut cache).unwrap();
                let d = DVector::from_vec(ne.damping_diagonal());
                assert_relative_eq!(
                    d,
                    dense.diagonal().map(|v| v.max(DAMPING_FLOOR)),
                    epsilon = 1e-12
                );
                let m = &dense + DMatrix::from_diagonal(&d) * mu;
                assert_relative_eq!(&m * &x, -ne.gradient(), epsilon = 1e-8);
            }
            let pd = 3 * poses.max(1);
            let ranges = [(0, 3), (pd, 2), (dim - 2, 2)];
            let blocks = ne.covariance_blocks(&ranges).unwrap();
            let inv = dense.clone().try_inverse().unwrap();
            for (b, &(o, n)) in blocks.iter().zip(&ranges) {
                assert_relative_eq!(*b, inv.view((o, o), (n, n)).into_owned(), epsilon = 1e-8);
            }
            assert_relative_eq!(ne.max_diagonal(), dense.diagonal().max(), epsilon = 1e-12);
        }
    }

    #[test]
    fn observations_added_in_runs_build_the_system_added_one_by_one_bit_for_bit() {
        // Runs of one pose's observations, a run broken by another pose and taken up again,
        // a pose that is not free, a landmark kept in the reduced system, a landmark that is
        // not free, and a pose pair and a block added between runs: on both storages, the
        // same entries and the same solution to the last bit as each observation added in
        // turn.
        let (poses, landmarks) = (4, 5);
        let mut k = 0usize;
        let mut v = || {
            k += 1;
            ((k as f64) * 0.618).sin()
        };
        let mut steps = Vec::new();
        for (pose, landmark) in [
            (0, 0),
            (0, 1),
            (0, 2),
            (1, 1),
            (1, 3),
            (0, 4),
            (9, 2),
            (2, 0),
            (2, 2),
            (2, 4),
            (3, 3),
            (3, 7),
            (3, 1),
        ] {
            let jp = nalgebra::Matrix2x3::from_fn(|_, _| v());
            let jl = Matrix2::from_fn(|i, c| if i == c { 2.0 } else { 0.0 } + 0.3 * v());
            let r = Vector2::new(v(), v());
            steps.push((pose, landmark, jp, jl, r));
        }
        let (ja, jb, rp) = (
            Matrix3::from_fn(|i, c| if i == c { 1.5 } else { 0.0 } + 0.2 * v()),
            Matrix3::from_fn(|i, c| if i == c { 1.5 } else { 0.0 } + 0.2 * v()),
            Vector3::new(v(), v(), v()),
        );
        // Landmark 0 is kept in the reduced system (a prior couples it), landmark 7 is not free.
        let pd = 3 * poses + 2;
        let dim = pd + 2 * (landmarks - 1);
        let offsets = |pose: usize, landmark: usize| {
            let po = (pose < poses).then_some(3 * pose);
            let lo = match landmark {
                0 => Some(3 * poses),
                7 => None,
                l => Some(pd + 2 * (l - 1)),
            };
            (po, lo)
        };
        for structured in [true, false] {
            let build = |runs: bool| {
                let mut ne = NormalEquations::new(dim, pd, structured);
                let prior = DMatrix::from_fn(3, 3, |i, c| if i == c { 4.0 } else { 0.5 });
                ne.add_hessian_block(0, 0, &prior);
                let mut run = PoseRun::default();
                for (x, (pose, landmark, jp, jl, r)) in steps.iter().enumerate() {
                    let (po, lo) = offsets(*pose, *landmark);
                    if runs {
                        ne.add_observation_in_run(&mut run, po, lo, None, (jp, jl, r));
                    } else {
                        ne.add_observation_at(po, lo, None, jp, jl, r);
                    }
                    if x == 4 {
                        ne.end_run(&mut run);
                        ne.add_pose_pair(Some(0), Some(3), &ja, &jb, &rp);
                    }
                }
                ne.end_run(&mut run);
                ne
            };
            let (one_by_one, in_runs) = (build(false), build(true));
            let bits = |m: &DMatrix<f64>| m.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&in_runs.to_dense()), bits(&one_by_one.to_dense()));
            let gradient = |ne: &NormalEquations| {
                ne.gradient()
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            };
            assert_eq!(gradient(&in_runs), gradient(&one_by_one));
            let mut cache = SymbolicCache::default();
            let solve = |ne: &NormalEquations, cache: &mut SymbolicCache| {
                let x = ne.solve_damped(1e-3, cache).unwrap();
                x.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
            };
            assert_eq!(solve(&in_runs, &mut cache), solve(&one_by_one, &mut cache));
        }
    }

    #[test]
    fn laid_out_cross_blocks_and_a_block_outside_them_build_the_same_system() {
        // Two landmarks laid out in the shared array; one then gets a block for a pose
        // outside its segment (moving it to its own list). Built twice with a clear between,
        // as every LM iteration does, H must be the dense sum of the same blocks, and the
        // Schur path must solve it.
        let (poses, landmarks) = (4, 2);
        let (pd, dim) = (3 * poses, 3 * poses + 2 * landmarks);
        let mut ne = NormalEquations::new(dim, pd, true);
        ne.reserve_cross(3);
        ne.lay_out_cross(pd, &[0, 6]);
        ne.lay_out_cross(pd + 2, &[3]);
        let jp = nalgebra::Matrix2x3::new(1.0, 0.2, -0.3, 0.1, 0.9, 0.4);
        let jl = Matrix2::new(1.5, 0.1, -0.2, 1.2);
        let r = Vector2::new(0.3, -0.1);
        let outside = DMatrix::from_fn(3, 2, |i, j| 0.1 * (i + 2 * j) as f64 + 0.05);
        let prior = DMatrix::<f64>::identity(3, 3) * 4.0;
        // (pose, landmark, the pose's index in the landmark's laid-out observers)
        let observations = [(0, pd, 0), (6, pd, 1), (3, pd + 2, 0), (0, pd, 0)];
        let mut expected = DMatrix::zeros(dim, dim);
        for &(pose, landmark, _) in &observations {
            let mut j = DMatrix::zeros(2, dim);
            j.fixed_view_mut::<2, 3>(0, pose).copy_from(&jp);
            j.fixed_view_mut::<2, 2>(0, landmark).copy_from(&jl);
            expected += j.transpose() * j;
        }
        for p in 0..poses {
            let mut v = expected.view_mut((3 * p, 3 * p), (3, 3));
            v += &prior;
        }
        let mut v = expected.view_mut((9, pd), (3, 2));
        v += &outside;
        let mut v = expected.view_mut((pd, 9), (2, 3));
        v += outside.transpose();
        for _ in 0..2 {
            ne.clear();
            for &(pose, landmark, index) in &observations {
                ne.add_observation_at(Some(pose), Some(landmark), Some(index), &jp, &jl, &r);
            }
            for p in 0..poses {
                ne.add_hessian_block(3 * p, 3 * p, &prior);
            }
            ne.add_hessian_block(9, pd, &outside);
            assert_relative_eq!(ne.to_dense(), expected, epsilon = 1e-12);
        }
        let x = ne
            .solve_damped(1e-3, &mut SymbolicCache::default())
            .unwrap();
        let d = DVector::from_vec(ne.damping_diagonal());
        let m = &expected + DMatrix::from_diagonal(&d) * 1e-3;
        assert_relative_eq!(&m * &x, -ne.gradient(), epsilon = 1e-10);
    }

    #[test]
    fn a_cached_pattern_is_replaced_when_the_system_changes() {
        // One cache across sparse systems of different patterns and the same pattern again.
        let mut cache = SymbolicCache::default();
        for (poses, landmarks) in [(120, 40), (130, 10), (120, 40)] {
            let (ne, dense) = system(poses, landmarks, false);
            let x = ne.solve_damped(1e-4, &mut cache).unwrap();
            let d = DVector::from_vec(ne.damping_diagonal());
            let m = &dense + DMatrix::from_diagonal(&d) * 1e-4;
            assert_relative_eq!(&m * &x, -ne.gradient(), epsilon = 1e-8);
        }
    }

    #[test]
    fn indefinite_system_is_reported_not_solved() {
        // A negative pivot in the pose part, in a landmark block, and in the general path.
        for (poses, landmarks, structured, bad) in
            [(2, 2, true, 4), (2, 2, true, 7), (25, 20, false, 5)]
        {
            let pd = 3 * poses;
            let dim = pd + 2 * landmarks;
            let mut ne = NormalEquations::new(dim, pd, structured);
            for a in 0..poses {
                let mut m = DMatrix::identity(3, 3);
                if (3 * a..3 * a + 3).contains(&bad) {
                    m[(bad - 3 * a, bad - 3 * a)] = -1.0;
                }
                ne.add_hessian_block(3 * a, 3 * a, &m);
            }
            for l in 0..landmarks {
                let o = pd + 2 * l;
                let mut m = DMatrix::identity(2, 2);
                if (o..o + 2).contains(&bad) {
                    m[(bad - o, bad - o)] = -1.0;
                }
                ne.add_hessian_block(o, o, &m);
            }
            assert!(
                ne.solve_damped(0.0, &mut SymbolicCache::default())
                    .is_none(),
                "{bad}"
            );
            assert!(ne.covariance_blocks(&[(0, 3)]).is_none());
        }
    }
}
