//! The window that keeps its map: only poses leave it.
//!
//! The oldest pose is marginalised into the map prior ([`super::map_prior`]) with every
//! factor touching it; its landmarks stay, so a landmark seen again reuses its state and a
//! revisit closes the loop. The window's prior is the map prior's marginal over the states
//! its factors touch; after each solve the rest of the map moves to its conditional mean. At
//! most `max_landmarks` landmarks are kept: beyond that, those unseen longest (and observed
//! by no window pose) are marginalised out of the prior. `W = 1` without a budget is
//! EKF-SLAM's state (one pose and the whole map).

use super::covariance::Covariances;
use super::map_prior::{AbsorbWorkspace, MapPrior, MarginalScratch};
use super::marginalization::Removal;
use super::window::Window;
use crate::solver::{
    joint_block, marginalize, Factor, FactorList, FactorProblem, Key, LinearPrior,
    MarginalWorkspace, SolverWorkspace,
};
use nalgebra::{DMatrix, Matrix2};

/// How a map-keeping window shrinks.
#[derive(Debug, Clone, Copy)]
pub struct MapShrink {
    pub size: usize,
    pub fej: bool,
    pub max_landmarks: Option<usize>,
}

/// The map prior with the keys and version its last marginal was made for.
#[derive(Debug, Clone, Default)]
pub struct MapKeeping {
    pub prior: MapPrior,
    marginal_of: (Vec<Key>, Option<u64>),
}

/// What the map-keeping window computes in, kept from step to step.
#[derive(Debug, Clone, Default)]
pub struct MapWorkspace {
    touching: Vec<Factor>,
    absorb: AbsorbWorkspace,
    scratch: MarginalScratch,
    marginal: MarginalWorkspace,
    touched: Vec<Key>,
    keys: Vec<Key>,
    idx: Vec<usize>,
    unseen: Vec<(usize, usize)>,
    ranges: Vec<(usize, usize)>,
    p_known: DMatrix<f64>,
    map_keys: Vec<Key>,
    spare: LinearPrior,
}

impl MapKeeping {
    /// The window's prior: the map prior's marginal over the states the window's factors
    /// touch (made again only when those keys or the map prior changed).
    pub fn refresh_marginal(&mut self, window: &mut Window, ws: &mut MapWorkspace) {
        ws.touched.clear();
        ws.touched.extend(
            window
                .measurements
                .iter()
                .chain(window.gauge.iter())
                .flat_map(|f| f.keys())
                .flatten(),
        );
        ws.touched.sort_unstable();
        ws.touched.dedup();
        ws.keys.clear();
        ws.keys.extend(
            self.prior
                .keys()
                .iter()
                .copied()
                .filter(|k| ws.touched.binary_search(k).is_ok()),
        );
        let version = Some(self.prior.version());
        if self.marginal_of.1 == version && self.marginal_of.0 == ws.keys {
            return;
        }
        let mut next = window
            .prior
            .take()
            .unwrap_or_else(|| std::mem::take(&mut ws.spare));
        if self.prior.marginal(&ws.keys, &mut next, &mut ws.scratch) {
            window.prior = Some(next);
        } else {
            ws.spare = next;
        }
        self.marginal_of.0.clone_from(&ws.keys);
        self.marginal_of.1 = version;
    }

    /// After a solve: the map outside the window to its mean given the solved window.
    pub fn condition(&self, window: &mut Window, ws: &mut MapWorkspace) {
        if let Some(p) = &window.prior {
            self.prior
                .condition(&p.keys, &mut window.states, &mut ws.scratch);
        }
    }

    /// If the window holds more than `how.size` poses, marginalises the oldest into the map
    /// prior; then, beyond the budget, the landmarks unseen longest. With `gauge_free`, that
    /// prior (in information form) is marginalised too, without the gauge.
    pub fn shrink(
        &mut self,
        window: &mut Window,
        how: MapShrink,
        mut gauge_free: Option<&mut Option<LinearPrior>>,
        ws: &mut MapWorkspace,
        mut ids: Vec<u32>,
    ) -> Option<Removal> {
        if window.states.poses.len() <= how.size {
            return None;
        }
        let (oldest, _) = window.oldest()?;
        let key = Key::Pose(oldest);
        ws.touching.clear();
        ws.touching.extend(
            window
                .measurements
                .iter()
                .chain(window.gauge.iter())
                .filter(|f| f.touches(key))
                .cloned(),
        );
        if let Some(free) = gauge_free.as_deref_mut() {
            let without: Vec<Factor> = ws
                .touching
                .iter()
                .filter(|f| !matches!(f, Factor::PosePrior(_)))
                .cloned()
                .collect();
            marginalise_free(
                window,
                &self.prior,
                &without,
                &[key],
                free,
                &mut ws.marginal,
            );
        }
        self.prior
            .absorb(&window.states, &ws.touching, key, how.fej, &mut ws.absorb);
        window.remove_factors(|f| f.touches(key));
        window.retire_pose(oldest);
        ids.clear();
        if let Some(max) = how.max_landmarks {
            self.evict_beyond(window, max, gauge_free, ws, &mut ids);
        }
        self.refresh_marginal(window, ws);
        Some(Removal {
            pose: oldest,
            landmarks: ids,
            prior_dim: self.prior.dim(),
        })
    }

    /// Marginalises the landmarks beyond `max` that no window pose observes, those unseen
    /// longest first; their IDs into `ids`.
    fn evict_beyond(
        &mut self,
        window: &mut Window,
        max: usize,
        gauge_free: Option<&mut Option<LinearPrior>>,
        ws: &mut MapWorkspace,
        ids: &mut Vec<u32>,
    ) {
        ws.touched.clear();
        ws.touched
            .extend(window.measurements.iter().filter_map(|f| match f {
                Factor::Observation(o) => Some(Key::Landmark(o.landmark)),
                _ => None,
            }));
        ws.touched.sort_unstable();
        ws.touched.dedup();
        let excess = window.states.landmarks.len().saturating_sub(max);
        ws.unseen.clear();
        ws.unseen.extend(
            window
                .states
                .landmarks
                .keys()
                .filter(|&&s| ws.touched.binary_search(&Key::Landmark(s)).is_err())
                .map(|&s| (window.last_seen.get(&s).copied().unwrap_or(0), s)),
        );
        ws.unseen.sort_unstable();
        ws.unseen.truncate(excess);
        ws.keys.clear();
        ws.keys
            .extend(ws.unseen.iter().map(|&(_, s)| Key::Landmark(s)));
        ws.keys.sort_unstable();
        if let Some(free) = gauge_free {
            marginalise_free(window, &self.prior, &[], &ws.keys, free, &mut ws.marginal);
        }
        let gone = &ws.keys;
        self.prior
            .remove(|k| gone.binary_search(&k).is_ok(), &mut ws.idx);
        for &(_, s) in &ws.unseen {
            window.remove_landmark(s, ids);
        }
    }

    /// The covariances of the map's landmarks outside the window into `out` (those it
    /// holds a slot for), given the window's solve of the states it shares with the prior:
    /// their joint covariance from `solver`'s undamped factorisation, which must be current.
    pub fn map_covariances(
        &self,
        window: &Window,
        solver: &mut SolverWorkspace,
        ws: &mut MapWorkspace,
        out: &mut Covariances,
    ) {
        let Some(prior) = &window.prior else {
            return;
        };
        ws.ranges.clear();
        ws.ranges.extend(
            prior
                .keys
                .iter()
                .map(|&k| (solver.layout.offset(k).unwrap_or(0), k.dim())),
        );
        let known = joint_block(
            &solver.normal_equations,
            &solver.factorization,
            &ws.ranges,
            &mut solver.covariance,
            &mut ws.p_known,
        );
        if !known {
            return;
        }
        let layout = &solver.layout;
        ws.map_keys.clear();
        ws.map_keys.extend(
            self.prior
                .keys()
                .iter()
                .copied()
                .filter(|&k| matches!(k, Key::Landmark(_)) && layout.offset(k).is_none()),
        );
        self.prior.posterior_blocks(
            &prior.keys,
            &ws.p_known,
            &ws.map_keys,
            &mut ws.scratch,
            |k, b| {
                if let Key::Landmark(l) = k {
                    if let Some(slot) = out.landmarks.get_mut(&l) {
                        *slot = Some(Matrix2::from_fn(|i, j| b[(i, j)]));
                    }
                }
            },
        );
    }
}

/// The gauge-free prior marginalised with `factors` over `remove`, at the map prior's points.
fn marginalise_free(
    window: &Window,
    map_prior: &MapPrior,
    factors: &[Factor],
    remove: &[Key],
    free: &mut Option<LinearPrior>,
    ws: &mut MarginalWorkspace,
) {
    let p = FactorProblem {
        factors: FactorList::new(factors),
        prior: free.as_ref(),
        fixed: &[],
        points: map_prior.points(),
        eliminate: false,
    };
    let mut next = LinearPrior::default();
    let made = marginalize(&p, &window.states, remove, ws, &mut next);
    *free = made.then_some(next);
}
