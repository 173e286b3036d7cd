//! Covariance recovery: the marginal covariances of the window's states, blocks of `H⁻¹` of
//! its problem (prior included) from an undamped factorisation ([`crate::solver::covariance`]).
//!
//! By default the problem the shrink leaves is linearised again at the solved values. A
//! real-time variant takes them from its solve instead ([`super::BackendSettings::
//! covariance_from_solve`]): the solve's last linearisation, factorised again undamped when
//! its last factorisation was damped.

use super::window::Window;
use crate::solver::{marginal_blocks, Factor, Key, SolverWorkspace};
use crate::sorted_map::SortedMap;
use nalgebra::{DMatrixView, Matrix2, Matrix3};

/// Which marginal covariances a step computes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scope {
    /// Every state: the window's ellipses and the landmark NEES.
    All,
    /// The latest pose and the landmarks it observes.
    LatestAndItsLandmarks,
    /// The latest pose only: what a consumer of the online estimate needs.
    Latest,
}

/// Marginal covariances by state id, `None` for a state without one (fixed, or singular).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Covariances {
    pub poses: SortedMap<usize, Option<Matrix3<f64>>>,
    pub landmarks: SortedMap<usize, Option<Matrix2<f64>>>,
}

impl Covariances {
    /// Every key of `wanted` without a block.
    pub fn reset(&mut self, wanted: &[Key]) {
        self.poses.clear();
        self.landmarks.clear();
        for &k in wanted {
            match k {
                Key::Pose(p) => {
                    self.poses.insert(p, None);
                }
                Key::Landmark(l) => {
                    self.landmarks.insert(l, None);
                }
            }
        }
    }

    /// Sets `key`'s block from `b`, symmetrised.
    pub fn set(&mut self, key: Key, b: DMatrixView<'_, f64>) {
        let at = |i: usize, j: usize| 0.5 * (b[(i, j)] + b[(j, i)]);
        match key {
            Key::Pose(p) => {
                self.poses.insert(p, Some(Matrix3::from_fn(at)));
            }
            Key::Landmark(l) => {
                self.landmarks.insert(l, Some(Matrix2::from_fn(at)));
            }
        }
    }
}

/// The states whose covariances `scope` names, in key order, into `wanted`.
pub fn wanted_keys(window: &Window, scope: Scope, wanted: &mut Vec<Key>) {
    wanted.clear();
    if scope == Scope::All {
        wanted.extend(window.states.poses.keys().map(|&k| Key::Pose(k)));
        wanted.extend(window.states.landmarks.keys().map(|&k| Key::Landmark(k)));
        return;
    }
    let Some((latest, _)) = window.latest() else {
        return;
    };
    wanted.push(Key::Pose(latest));
    if scope == Scope::LatestAndItsLandmarks {
        let start = wanted.len();
        wanted.extend(window.measurements.iter().filter_map(|f| match f {
            Factor::Observation(o) if o.pose == latest => Some(Key::Landmark(o.landmark)),
            _ => None,
        }));
        wanted[start..].sort_unstable();
        let mut seen = start;
        for i in start..wanted.len() {
            if i == start || wanted[i] != wanted[seen - 1] {
                wanted[seen] = wanted[i];
                seen += 1;
            }
        }
        wanted.truncate(seen);
    }
}

/// The lists a covariance recovery fills, kept from step to step.
#[derive(Debug, Clone, Default)]
pub struct KeyLists {
    pub wanted: Vec<Key>,
    free: Vec<Key>,
    ranges: Vec<(usize, usize)>,
}

/// The blocks of the keys of `wanted` that are free in the problem last compiled in `ws`,
/// from an undamped factorisation of `ws`'s normal equations (the one it holds if it is
/// undamped, else a new one), into `out`, every wanted key reset first. False, with no block
/// set, if the system is singular or a block is not finite.
pub fn blocks_into(ws: &mut SolverWorkspace, lists: &mut KeyLists, out: &mut Covariances) -> bool {
    let KeyLists {
        wanted,
        free,
        ranges,
    } = lists;
    out.reset(wanted);
    free.clear();
    ranges.clear();
    for &k in wanted.iter() {
        if let Some(o) = ws.layout.offset(k) {
            free.push(k);
            ranges.push((o, k.dim()));
        }
    }
    if ranges.is_empty() {
        return true;
    }
    let ne = &ws.normal_equations;
    if ws.factorization.mu() != Some(0.0) && !ws.factorization.factor(ne, 0.0) {
        return false;
    }
    marginal_blocks(ne, &ws.factorization, ranges, &mut ws.covariance, |i, b| {
        out.set(free[i], b)
    })
}
