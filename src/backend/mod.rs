//! The back-end: factors, the linear solver, Levenberg–Marquardt, marginalisation and the
//! sliding window that ties them together.

pub mod batch;
pub mod factors;
pub mod linear;
pub mod marginalize;
pub mod solver;
pub mod window;

pub use window::{Backend, BackendSettings, Covariances, Horizon, Removal, Retire};
