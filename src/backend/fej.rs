//! First-estimate Jacobians (FEJ): the points every Jacobian of a prior's states is taken at.
//!
//! A prior made by marginalisation is linear about its linearisation point `x_lin`. If the
//! factors that touch the same states were linearised elsewhere (at the current estimate),
//! the combined system would see the states' rigid motions at two different points and gain
//! information along directions no measurement observes (the global rotation). With FEJ
//! every Jacobian of a state the prior holds — its factors', later marginalisations' — is
//! taken at that state's `x_lin`, while residuals use the current values. A sliding window's
//! points are its prior's; a map-keeping window's are its map prior's
//! ([`super::map_prior::MapPrior::points`]). Without FEJ there are none, and each new prior
//! is linearised at the current estimate: the classic inconsistent scheme.

use crate::solver::{LinearPrior, LinearizationPoints};

/// A sliding window's first-estimate points: the linearisation points of its prior.
#[derive(Debug, Clone, Default)]
pub struct FejPoints {
    enabled: bool,
    points: LinearizationPoints,
}

impl FejPoints {
    pub fn new(enabled: bool) -> Self {
        Self {
            enabled,
            points: LinearizationPoints::new(),
        }
    }

    /// The points Jacobians must use (none without FEJ).
    pub fn points(&self) -> &LinearizationPoints {
        &self.points
    }

    /// The points of `prior`, made when the prior is (every solve, marginalisation and
    /// covariance reads them). A state the old prior held keeps its point in the new one.
    pub fn refresh(&mut self, prior: Option<&LinearPrior>) {
        self.points.clear();
        if let (true, Some(p)) = (self.enabled, prior) {
            self.points
                .extend(p.keys.iter().copied().zip(p.x_lin.iter().copied()));
        }
    }
}
