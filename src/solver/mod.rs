//! The solver core shared by the front-end and every back-end.
//!
//! A problem is a set of whitened factors over poses and landmarks (and at most one linear
//! prior), minimised by Levenberg–Marquardt:
//!
//! ```text
//! χ²(x) = Σᵢ ‖rᵢ(x)‖² + ‖r₀ + J (x ⊟ x_lin)‖²
//! (H + μD) δ = −g,   H = Σ JᵢᵀJᵢ,  g = Σ Jᵢᵀrᵢ,  D = diag(H)
//! ```
//!
//! ```text
//! states ─ factor ─▶ problem ──▶ normal_equations ──▶ factorization ──▶ lm / solve
//!  (keys,   (residual,  (slots,     (H, g by blocks)    (schur: landmarks    │
//!   ⊞ ⊟)     Jacobian)   ordering)                        eliminated;        ▼
//!                                                         cholesky)      covariance
//!                                  marginalize: the Schur complement into a linear prior
//! ```

mod cholesky;
mod covariance;
pub(crate) mod dense;
mod factor;
mod factorization;
mod lm;
mod marginalize;
mod normal_equations;
mod ordering;
mod problem;
mod schur;
mod solve;
mod states;

pub use cholesky::DenseCholesky;
pub use covariance::{joint_block, marginal_blocks};
pub use factor::{
    diagonal_sqrt_info, Chi2ByKind, Factor, FactorKind, FactorList, LinearPrior, Linearized,
    ObservationFactor, OdometryFactor, PosePriorFactor,
};
pub use lm::{minimise, LmScratch, Objective, SolveReport, Stop};
pub use marginalize::{marginalize, MarginalWorkspace};
pub use normal_equations::DAMPING_FLOOR;
pub use solve::{levenberg_marquardt, linearize, FactorProblem, SolverWorkspace};
pub use states::{Key, LinearizationPoints, States, Value};
