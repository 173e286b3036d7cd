//! The back-end's settings: how it bounds its problem (the horizon), which landmarks leave
//! with the oldest pose, the noise of its factors, and its LM settings.

use crate::config::LmConfig;
use crate::geometry::SensorModel;
use nalgebra::Matrix2;

/// How the back-end bounds its problem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Horizon {
    /// Keep every state; every step re-optimises the whole run.
    Full,
    /// Keep the latest `size` poses; `prior` chooses marginalisation over dropping.
    Window {
        size: usize,
        prior: bool,
        retire: Retire,
        /// First-estimate Jacobians: the states a prior depends on keep the prior's
        /// linearisation point in every Jacobian (of the prior, of the factors that touch
        /// them, and in later marginalisations). When false, every Jacobian is taken at the
        /// current estimate and each new prior is linearised there: the classic inconsistent
        /// scheme, which gains spurious information.
        fej: bool,
    },
    /// Keep the latest `size` poses and the map: only poses leave, marginalised into a prior
    /// over the landmarks they saw; beyond `max_landmarks` landmarks, those unseen longest
    /// are marginalised too.
    MapWindow {
        size: usize,
        fej: bool,
        max_landmarks: Option<usize>,
    },
}

/// Which landmarks leave the window with the oldest pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Retire {
    /// Every landmark the pose anchors (first observed), even if later poses observe it.
    Anchored,
    /// Only anchored landmarks that no remaining pose observes; the others are re-anchored
    /// to their oldest remaining observer. Without a prior this keeps the remaining poses'
    /// observations instead of discarding them with the landmark.
    Unobserved,
}

/// Back-end settings.
#[derive(Debug, Clone)]
pub struct BackendSettings {
    pub horizon: Horizon,
    pub gauge_sigma: [f64; 3],
    /// The sensor model and the square root of its information.
    pub sensor: SensorModel,
    pub observation_sqrt_info: Matrix2<f64>,
    /// Standard deviations of odometry factors (`None`: no odometry factors).
    pub odometry_sigma: Option<[f64; 3]>,
    pub lm: LmConfig,
    /// A state observed again after more than this many steps unseen is a loop closure.
    pub loop_gap: usize,
    /// Keep what [`super::Backend::observability`] needs: a copy of the marginalisation prior
    /// made without the gauge (one more marginalisation per step). Off by default, so
    /// that runs that do not ask for the diagnostic cost what they did.
    pub observability: bool,
    /// Take the marginal covariances ([`super::Backend::covariances_into`]) from the solve's last
    /// linearisation, before the shrink (whose marginalisation leaves the other states'
    /// marginals as they are), instead of relinearising the problem the shrink leaves at the
    /// solved values (the default). With one LM iteration per step that is the information
    /// at the values the step started from. An undamped last solve's factorisation is that
    /// information's; a damped one's is not (a relative damping of 10⁻⁶ shrinks Victoria
    /// Park's heading variance threefold), so its system is factorised again undamped.
    /// Window horizons only.
    pub covariance_from_solve: bool,
}
