//! The back-ends: the sliding window (or the whole run) re-optimised at every step, and the
//! one-shot solves of whole measurement graphs. Both are built on [`crate::solver`].

pub mod batch;
mod map_prior;
mod observability;
mod window;

pub use observability::Observability;
pub use window::{
    Backend, BackendSettings, Covariances, Horizon, LoopClosure, Removal, Retire, Scope,
};
