//! What happens to the oldest pose when a sliding window overflows.
//!
//! Every landmark state is anchored by the pose that first observed it. The oldest pose
//! leaves with the landmarks it anchors (with [`Retire::Unobserved`], only those no remaining
//! pose observes; the others are re-anchored to their oldest remaining observer):
//! - with a prior, every factor touching them (their observations, the gauge, the previous
//!   prior) is marginalised into one new prior by the Schur complement
//!   ([`crate::solver::marginalize`]), at the first-estimate points of the states the old
//!   prior held ([`super::fej`]);
//! - without, those factors are dropped and the oldest remaining pose is held fixed to keep
//!   the gauge.

use super::fej::FejPoints;
use super::settings::Retire;
use super::window::Window;
use crate::solver::{
    marginalize, Factor, FactorList, FactorProblem, Key, LinearPrior, MarginalWorkspace,
};

/// What left the window at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Removal {
    pub pose: usize,
    /// The IDs of the landmarks that left with it.
    pub landmarks: Vec<u32>,
    /// Dimension of the new prior (0 when the information was dropped).
    pub prior_dim: usize,
}

/// How a sliding window shrinks.
#[derive(Debug, Clone, Copy)]
pub struct Shrink {
    pub size: usize,
    pub prior: bool,
    pub retire: Retire,
}

/// What a shrink computes in, kept from step to step.
#[derive(Debug, Clone, Default)]
pub struct ShrinkWorkspace {
    anchored: Vec<usize>,
    observers: Vec<(usize, usize)>,
    removed: Vec<Key>,
    touching: Vec<Factor>,
    marginal: MarginalWorkspace,
    /// The storage of the prior the last shrink replaced.
    spare: LinearPrior,
}

/// If the window holds more than `how.size` poses, removes the oldest with the landmarks
/// that leave with it, marginalised or dropped. With `gauge_free`, that prior is marginalised
/// too, without the gauge (for the observability diagnostic). The removal's ID list is made
/// in the storage of `ids`.
pub fn shrink(
    window: &mut Window,
    how: Shrink,
    fej: &mut FejPoints,
    gauge_free: Option<&mut Option<LinearPrior>>,
    ws: &mut ShrinkWorkspace,
    mut ids: Vec<u32>,
) -> Option<Removal> {
    if window.states.poses.len() <= how.size {
        return None;
    }
    let (oldest, _) = window.oldest()?;
    leaving_landmarks(window, oldest, how.retire, ws);
    ws.removed.clear();
    ws.removed.push(Key::Pose(oldest));
    ws.removed
        .extend(ws.anchored.iter().map(|&s| Key::Landmark(s)));
    let leaving = Leaving {
        pose: oldest,
        landmarks: &ws.anchored,
    };
    ws.touching.clear();
    ws.touching.extend(
        window
            .measurements
            .iter()
            .chain(window.gauge.iter())
            .filter(|f| leaving.touches(f))
            .cloned(),
    );
    let mut prior_dim = 0;
    if how.prior {
        if let Some(free) = gauge_free {
            marginalise_without_gauge(window, fej, free, ws);
        }
        prior_dim = marginalise_into_prior(window, fej, ws);
        fej.refresh(window.prior.as_ref());
    }
    let leaving = Leaving {
        pose: oldest,
        landmarks: &ws.anchored,
    };
    window.remove_factors(|f| leaving.touches(f));
    window.retire_pose(oldest);
    ids.clear();
    for &s in &ws.anchored {
        window.remove_landmark(s, &mut ids);
    }
    if !how.prior {
        window.fixed.clear();
        window
            .fixed
            .extend(window.oldest().map(|(p, _)| Key::Pose(p)));
    }
    Some(Removal {
        pose: oldest,
        landmarks: ids,
        prior_dim,
    })
}

/// The oldest pose and the landmark states (sorted) that leave with it.
struct Leaving<'a> {
    pose: usize,
    landmarks: &'a [usize],
}

impl Leaving<'_> {
    /// Whether `f` touches a state that leaves.
    fn touches(&self, f: &Factor) -> bool {
        let gone = |l: usize| self.landmarks.binary_search(&l).is_ok();
        match f {
            Factor::Observation(o) => o.pose == self.pose || gone(o.landmark),
            Factor::Odometry(o) => o.from == self.pose || o.to == self.pose,
            Factor::PosePrior(p) => p.pose == self.pose,
        }
    }
}

/// The landmark states that leave with `oldest`, sorted, into `ws.anchored`; with
/// [`Retire::Unobserved`] the others it anchors are re-anchored to their oldest remaining
/// observer.
fn leaving_landmarks(window: &mut Window, oldest: usize, retire: Retire, ws: &mut ShrinkWorkspace) {
    ws.anchored.clear();
    let states = &window.states;
    ws.anchored.extend(
        window
            .info
            .iter()
            .filter(|(s, i)| i.anchor == oldest && states.landmarks.contains_key(s))
            .map(|(&s, _)| s),
    );
    if retire == Retire::Anchored {
        return;
    }
    // The oldest remaining observer of each anchored landmark: the first of its
    // (landmark, pose) pairs once they are sorted.
    let anchored = &ws.anchored;
    ws.observers.clear();
    ws.observers
        .extend(window.measurements.iter().filter_map(|f| match f {
            Factor::Observation(o)
                if o.pose != oldest && anchored.binary_search(&o.landmark).is_ok() =>
            {
                Some((o.landmark, o.pose))
            }
            _ => None,
        }));
    ws.observers.sort_unstable();
    ws.observers.dedup_by_key(|&mut (landmark, _)| landmark);
    let (observers, info) = (&ws.observers, &mut window.info);
    ws.anchored.retain(
        |s| match observers.binary_search_by_key(s, |&(landmark, _)| landmark) {
            Ok(at) => {
                if let Some(i) = info.get_mut(s) {
                    i.anchor = observers[at].1;
                }
                false
            }
            Err(_) => true,
        },
    );
}

/// The new prior from the factors touching the removed states and the old prior, into the
/// window; its dimension (its rank), 0 if it holds nothing.
fn marginalise_into_prior(window: &mut Window, fej: &FejPoints, ws: &mut ShrinkWorkspace) -> usize {
    let p = FactorProblem {
        factors: FactorList::new(&ws.touching),
        prior: window.prior.as_ref(),
        fixed: &[],
        points: fej.points(),
        eliminate: false,
    };
    let mut next = std::mem::take(&mut ws.spare);
    let made = marginalize(&p, &window.states, &ws.removed, &mut ws.marginal, &mut next);
    let dim = if made { next.jacobian.nrows() } else { 0 };
    let old = std::mem::replace(&mut window.prior, made.then_some(next));
    ws.spare = old.unwrap_or_default();
    dim
}

/// The same marginalisation without the gauge, of the gauge-free prior, at the same points.
fn marginalise_without_gauge(
    window: &Window,
    fej: &FejPoints,
    free: &mut Option<LinearPrior>,
    ws: &mut ShrinkWorkspace,
) {
    let without: Vec<Factor> = ws
        .touching
        .iter()
        .filter(|f| !matches!(f, Factor::PosePrior(_)))
        .cloned()
        .collect();
    let p = FactorProblem {
        factors: FactorList::new(&without),
        prior: free.as_ref(),
        fixed: &[],
        points: fej.points(),
        eliminate: false,
    };
    let mut next = LinearPrior::default();
    let made = marginalize(&p, &window.states, &ws.removed, &mut ws.marginal, &mut next);
    *free = made.then_some(next);
}
