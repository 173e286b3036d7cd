//! Dense storage kept from one use to the next: nalgebra matrices reshaped in their own
//! storage, viewed as faer matrices for faer's factorisations, and faer's scratch memory.

use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::{MatMut, MatRef};
use nalgebra::{DMatrix, DVector};

/// Gives `m` the shape `rows × cols` in its own storage where that is large enough. The
/// entries are then meaningless: every caller overwrites them.
pub fn reshape(m: &mut DMatrix<f64>, rows: usize, cols: usize) {
    if m.shape() == (rows, cols) {
        return;
    }
    let mut data: Vec<f64> = std::mem::replace(m, DMatrix::zeros(0, 0)).data.into();
    data.resize(rows * cols, 0.0);
    *m = DMatrix::from_vec(rows, cols, data);
}

/// [`reshape`] for a vector.
pub fn reshape_vector(v: &mut DVector<f64>, n: usize) {
    if v.len() == n {
        return;
    }
    let mut data: Vec<f64> = std::mem::replace(v, DVector::zeros(0)).data.into();
    data.resize(n, 0.0);
    *v = DVector::from_vec(data);
}

/// `m` reshaped to `rows × cols` and zeroed.
pub fn zeroed(m: &mut DMatrix<f64>, rows: usize, cols: usize) {
    reshape(m, rows, cols);
    m.as_mut_slice().fill(0.0);
}

/// `m ← ½ (m + mᵀ)`.
pub fn symmetrize(m: &mut DMatrix<f64>) {
    let n = m.nrows();
    for j in 0..n {
        for i in 0..j {
            let v = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = v;
            m[(j, i)] = v;
        }
    }
}

/// The faer view of a nalgebra matrix (both are column-major).
pub fn faer_ref(m: &DMatrix<f64>) -> MatRef<'_, f64> {
    MatRef::from_column_major_slice(m.as_slice(), m.nrows(), m.ncols())
}

/// The mutable faer view of a nalgebra matrix.
pub fn faer_mut(m: &mut DMatrix<f64>) -> MatMut<'_, f64> {
    let (r, c) = m.shape();
    MatMut::from_column_major_slice_mut(m.as_mut_slice(), r, c)
}

/// faer's scratch memory, kept and grown to the largest request it has seen.
#[derive(Default)]
pub struct Stack {
    buffer: Option<(MemBuffer, StackReq)>,
}

impl Stack {
    /// A stack that holds `req`.
    pub fn get(&mut self, req: StackReq) -> &mut MemStack {
        let made = self.buffer.as_ref().map_or(StackReq::EMPTY, |(_, r)| *r);
        if made.size_bytes() < req.size_bytes()
            || made.align_bytes() < req.align_bytes()
            || self.buffer.is_none()
        {
            let both = req.or(made);
            self.buffer = Some((MemBuffer::new(both), both));
        }
        MemStack::new(&mut self.buffer.as_mut().expect("a buffer was just made").0)
    }
}

/// Storage only: a clone starts empty.
impl Clone for Stack {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for Stack {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Stack")
    }
}

/// `Qᵀ rhs` in place, for the QR factorisation `a = Q [R; 0]` of a tall `a` (faer's
/// Householder QR, which leaves its reflectors in `a`); `coeff` holds the reflectors' block
/// factors.
pub fn apply_qr_transpose(
    a: &mut DMatrix<f64>,
    rhs: &mut DMatrix<f64>,
    coeff: &mut DMatrix<f64>,
    stack: &mut Stack,
) {
    use faer::linalg::{householder, qr::no_pivoting::factor as qr};
    let (m, n) = a.shape();
    if n == 0 || m == 0 {
        return;
    }
    let block = qr::recommended_block_size::<f64>(m, n);
    reshape(coeff, block, n.min(m));
    let params = Default::default();
    let req =
        qr::qr_in_place_scratch::<f64>(m, n, block, faer::Par::Seq, params).or(
            householder::apply_block_householder_sequence_transpose_on_the_left_in_place_scratch::<
                f64,
            >(m, block, rhs.ncols()),
        );
    let stack = stack.get(req);
    qr::qr_in_place(faer_mut(a), faer_mut(coeff), faer::Par::Seq, stack, params);
    householder::apply_block_householder_sequence_transpose_on_the_left_in_place_with_conj(
        faer_ref(a),
        faer_ref(coeff),
        faer::Conj::No,
        faer_mut(rhs),
        faer::Par::Seq,
        stack,
    );
}

/// The eigenvalues of the symmetric `m` (faer's), into `out`; false if they did not converge.
pub fn symmetric_eigenvalues(m: &DMatrix<f64>, out: &mut DVector<f64>, stack: &mut Stack) -> bool {
    use faer::linalg::evd;
    let n = m.nrows();
    reshape_vector(out, n);
    let params = Default::default();
    let req = evd::self_adjoint_evd_scratch::<f64>(
        n,
        evd::ComputeEigenvectors::No,
        faer::Par::Seq,
        params,
    );
    let s = faer::ColMut::from_slice_mut(out.as_mut_slice()).as_diagonal_mut();
    evd::self_adjoint_evd(faer_ref(m), s, None, faer::Par::Seq, stack.get(req), params).is_ok()
}

/// `dst = alpha lhs rhs` (or `dst += …` with `accumulate`), faer's product on nalgebra
/// storage: its kernels keep their packing memory per thread, so a product allocates
/// nothing. `dst` must have the product's shape; `lhs` and `rhs` may be transposed views.
pub fn matmul(
    dst: &mut DMatrix<f64>,
    accumulate: bool,
    lhs: MatRef<'_, f64>,
    rhs: MatRef<'_, f64>,
    alpha: f64,
) {
    let accum = if accumulate {
        faer::Accum::Add
    } else {
        faer::Accum::Replace
    };
    faer::linalg::matmul::matmul(faer_mut(dst), accum, lhs, rhs, alpha, faer::Par::Seq);
}
