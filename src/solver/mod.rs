//! The solver core shared by the front-end and every back-end: states and whitened factors,
//! their linearisation into normal equations, the Schur complement and Cholesky
//! factorisations that solve them, Levenberg–Marquardt, and marginalisation.
//!
//! ```text
//! factors ──▶ linearize ──▶ normal_equations ──▶ cholesky
//!                 │                 ▲
//!                 ▼                 │
//!                lm          marginalize
//! ```

mod cholesky;
mod factors;
mod kernels;
mod linearize;
mod lm;
mod marginalize;
mod normal_equations;
mod problem;
mod product;
mod small_llt;

pub use factors::{
    diagonal_sqrt_info3, Chi2ByKind, Factor, FactorKind, Key, LinearPrior, LinearizationPoints,
    ObservationFactor, OdometryFactor, PosePriorFactor, States,
};
pub use kernels::{Kernels, Linearizer, RepeatedSolve};
pub use linearize::{normal_equations_fej, normal_equations_fej_in, Ordering};
pub use lm::{
    levenberg_marquardt, levenberg_marquardt_fej_in, minimise_in, LastSolve, LmScratch, Objective,
    SolveReport, Stop,
};
pub use marginalize::{marginalize_fej, marginalize_fej_in};
pub(crate) use normal_equations::{reshape, reshape_vector, symmetrize};
pub use normal_equations::{NormalEquations, Workspace, DAMPING_FLOOR};
pub use problem::{recycled, CompileStorage};
pub(crate) use product::product_into;
