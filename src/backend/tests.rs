//! The back-end's method, tested through its interface: what leaves the window and how, the
//! prior, the map-keeping window, and covariances from the solve.

use super::*;
use crate::config::LmConfig;
use crate::geometry::{observe, SensorModel};
use crate::solver::{Factor, Key, SolveReport};
use crate::sorted_map::SortedMap;
use crate::step::Observation;
use nalgebra::{Matrix2, Vector2, Vector3};
use std::collections::{BTreeMap, BTreeSet};

impl Backend {
    /// Adds pose `k` at `pose` with `observations` (no odometry, landmarks initialised from
    /// their observation); the loop closures.
    fn add(&mut self, k: usize, pose: Pose2, observations: &[Observation]) -> Vec<LoopClosure> {
        let none = SortedMap::new();
        let new = NewPose {
            step: k,
            pose,
            observations,
            odometry: None,
            new_landmarks: &none,
        };
        let mut closures = Vec::new();
        self.add_pose(&new, &mut closures);
        closures
    }

    fn shrink_oldest(&mut self) -> Option<Removal> {
        self.shrink(Vec::new())
    }

    fn covariances(&mut self, scope: Scope) -> Covariances {
        let mut out = Covariances::default();
        self.covariances_into(scope, &mut out);
        out
    }
}

/// A window of `size` poses over noisy x/y observations of a small grid, with or
/// without a prior, landmarks retired as `retire`.
fn backend(size: usize, prior: bool, retire: Retire) -> Backend {
    Backend::new(BackendSettings {
        horizon: Horizon::Window {
            size,
            prior,
            retire,
            fej: true,
        },
        gauge_sigma: [1e-3; 3],
        sensor: SensorModel::Xy,
        observation_sqrt_info: Matrix2::identity() / 0.05,
        odometry_sigma: None,
        lm: LmConfig {
            relative_cost_tolerance: 1e-14,
            step_tolerance: 1e-14,
            ..LmConfig::default()
        },
        loop_gap: size,
        observability: false,
        covariance_from_solve: false,
    })
}

fn truth(k: usize) -> Pose2 {
    Pose2::new(0.5 * k as f64, 0.1 * k as f64, 0.05 * k as f64)
}

/// Landmark ID `i` at `(i mod 6, i div 6)`: a 6 × 3 grid.
fn landmark(id: u32) -> Vector2<f64> {
    Vector2::new(f64::from(id % 6), f64::from(id / 6))
}

/// Observations from pose `k` of the landmarks within 2.5 m, with a deterministic
/// perturbation so that solves move the estimates.
fn observations(k: usize) -> Vec<Observation> {
    (0..18u32)
        .filter(|&id| (landmark(id) - truth(k).translation()).norm() < 2.5)
        .map(|id| {
            let wobble = 0.03 * ((k as f64) * 1.7 + f64::from(id) * 0.9).sin();
            Observation {
                id,
                z: observe(&truth(k), &landmark(id)) + Vector2::new(wobble, -wobble),
            }
        })
        .collect()
}

/// Adds pose `k` (initialised at a perturbed truth) and solves.
fn step(b: &mut Backend, k: usize) -> SolveReport {
    let guess = truth(k).boxplus(&Vector3::new(0.05, -0.03, 0.02));
    b.add(k, guess, &observations(k));
    b.solve()
}

fn observed_poses(b: &Backend) -> BTreeSet<usize> {
    b.window
        .measurements
        .iter()
        .filter_map(|f| match f {
            Factor::Observation(o) => Some(o.pose),
            _ => None,
        })
        .collect()
}

#[test]
fn results_do_not_depend_on_the_kept_solver_storage() {
    // A twin with an empty workspace; the original keeps what its earlier steps filled
    // (compiled problems, normal equations, factorisations, the replaced priors). Both go on
    // alike (the same build computes the same numbers) through the window's shrinks, with
    // first-estimate Jacobians (the prior's points from the last prior) and without (from
    // the states), and without a prior, retiring landmarks no remaining pose observes.
    for (fej, prior, retire) in [
        (true, true, Retire::Anchored),
        (false, true, Retire::Anchored),
        (false, false, Retire::Unobserved),
    ] {
        let mut kept = backend(4, prior, retire);
        if let Horizon::Window { fej: f, .. } = &mut kept.settings.horizon {
            *f = fej;
        }
        for k in 0..6 {
            step(&mut kept, k);
            kept.shrink_oldest();
            kept.covariances(Scope::All);
        }
        let mut fresh = kept.clone();
        fresh.ws = Workspace::default();
        for k in 6..14 {
            let (a, b) = (step(&mut kept, k), step(&mut fresh, k));
            assert_eq!(a, b, "fej {fej}, step {k}");
            assert_eq!(
                kept.shrink_oldest(),
                fresh.shrink_oldest(),
                "fej {fej}, step {k}"
            );
            assert_eq!(
                kept.window.states, fresh.window.states,
                "fej {fej}, step {k}"
            );
            assert_eq!(kept.window.prior, fresh.window.prior, "fej {fej}, step {k}");
            for scope in [Scope::All, Scope::Latest] {
                assert_eq!(
                    kept.covariances(scope),
                    fresh.covariances(scope),
                    "fej {fej}, step {k}"
                );
            }
            fresh.ws = Workspace::default();
        }
    }
}

/// The blocks of `b` and `c` agree to `tol` relative to the largest entry, for every state
/// `b` has a covariance of (which `c` must have too); their number.
fn assert_covariances_agree(b: &Covariances, c: &Covariances, tol: f64) -> usize {
    let mut n = 0;
    let mut check = |x: &[f64], y: &[f64]| {
        let scale = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (u, v) in x.iter().zip(y) {
            assert!((u - v).abs() <= tol * scale, "{x:?} against {y:?}");
        }
        n += 1;
    };
    for (id, block) in b.poses.iter() {
        if let Some(m) = block {
            check(m.as_slice(), c.poses[id].expect("a block").as_slice());
        }
    }
    for (id, block) in b.landmarks.iter() {
        if let Some(m) = block {
            check(m.as_slice(), c.landmarks[id].expect("a block").as_slice());
        }
    }
    n
}

#[test]
fn covariances_from_the_solve_are_the_undamped_information_where_it_linearised() {
    // One LM iteration per step, undamped, its covariances from its solve. A twin that
    // relinearises (the default) but is asked before its solve, at the values the step
    // starts from and with the oldest pose still in, must find the same blocks: the
    // marginalisation leaves the other states' marginals as they are. A second twin
    // whose one iteration is damped moves elsewhere, yet its covariances are the same
    // (its system is factorised again undamped), where its damped factorisation's
    // would not be.
    let mut b = backend(5, true, Retire::Anchored);
    b.settings.covariance_from_solve = true;
    b.settings.lm.max_iterations = 1;
    b.settings.lm.initial_damping = 0.0;
    for k in 0..12 {
        b.set_covariance_scope(if k % 2 == 0 {
            Scope::All
        } else {
            Scope::Latest
        });
        step(&mut b, k);
        b.shrink_oldest();
    }
    for scope in [Scope::All, Scope::Latest] {
        let mut damped = b.clone();
        damped.settings.lm.initial_damping = 1e3;
        let mut relinearised = b.clone();
        relinearised.settings.covariance_from_solve = false;
        let k = 12;
        let guess = truth(k).boxplus(&Vector3::new(0.05, -0.03, 0.02));
        relinearised.add(k, guess, &observations(k));
        let before = relinearised.covariances(scope);
        for x in [&mut b, &mut damped] {
            x.set_covariance_scope(scope);
            step(x, k);
            x.shrink_oldest();
        }
        let (ours, theirs) = (b.covariances(scope), damped.covariances(scope));
        assert!(b.solved_valid && damped.solved_valid);
        assert_ne!(
            b.window.states, damped.window.states,
            "the damped step goes elsewhere"
        );
        let n = assert_covariances_agree(&ours, &before, 1e-9);
        assert_eq!(assert_covariances_agree(&theirs, &before, 1e-9), n);
        let wanted = if scope == Scope::All {
            b.window.states.poses.len() + b.window.states.landmarks.len() - b.window.fixed.len()
        } else {
            1
        };
        assert_eq!(n, wanted, "every free state's block");
        // The fallback: asked for another scope than the solve computed, the back-end
        // relinearises.
        let other = if scope == Scope::All {
            Scope::Latest
        } else {
            Scope::All
        };
        let mut plain = b.clone();
        plain.settings.covariance_from_solve = false;
        assert_eq!(b.covariances(other), plain.covariances(other));
    }
}

#[test]
fn a_window_that_fits_does_not_shrink() {
    let mut b = backend(3, true, Retire::Anchored);
    for k in 0..3 {
        step(&mut b, k);
        assert_eq!(b.shrink_oldest(), None);
    }
    assert_eq!(b.window.states.poses.len(), 3);
    assert!(b.window.prior.is_none());
}

#[test]
fn marginalising_moves_the_oldest_pose_and_its_landmarks_into_the_prior() {
    let mut b = backend(3, true, Retire::Anchored);
    for k in 0..4 {
        step(&mut b, k);
    }
    let anchored: Vec<u32> = b
        .window
        .info
        .values()
        .filter(|i| i.anchor == 0)
        .map(|i| i.id)
        .collect();
    assert!(!anchored.is_empty());
    let removal = b.shrink_oldest().expect("four poses in a window of three");
    assert_eq!(removal.pose, 0);
    let mut ids = removal.landmarks.clone();
    ids.sort_unstable();
    assert_eq!(ids, anchored, "exactly the landmarks pose 0 anchored");
    // The states, the factors and the landmark bookkeeping agree.
    assert_eq!(
        b.window.states.poses.keys().copied().collect::<Vec<_>>(),
        [1, 2, 3]
    );
    assert!(!observed_poses(&b).contains(&0));
    for id in &anchored {
        assert!(
            !b.window.active.contains_key(id),
            "landmark {id} left the window"
        );
    }
    assert!(b
        .window
        .info
        .keys()
        .all(|s| b.window.states.landmarks.contains_key(s)));
    assert!(b.window.gauge.is_none(), "the gauge left with pose 0");
    assert_eq!(b.window.retired, vec![(0, b.trajectory()[0].1)]);
    // The prior spans what the removed factors connected to, and nothing removed.
    let Some(p) = &b.window.prior else {
        panic!("a prior after marginalisation")
    };
    assert_eq!(removal.prior_dim, p.jacobian.nrows());
    assert!(p.keys.iter().all(|k| match k {
        Key::Pose(s) => b.window.states.poses.contains_key(s),
        Key::Landmark(s) => b.window.states.landmarks.contains_key(s),
    }));
    assert!(p.keys.contains(&Key::Pose(1)));
    assert!(
        b.window.fixed.is_empty(),
        "with a prior nothing is held fixed"
    );
    // A landmark seen again after it left gets a new state.
    let id = anchored[0];
    let newest = b.window.info.keys().last().copied().unwrap();
    b.add(
        4,
        truth(4),
        &[Observation {
            id,
            z: observe(&truth(4), &landmark(id)),
        }],
    );
    assert!(b.window.active[&id] > newest, "a new state");
}

#[test]
fn the_prior_holds_the_solution_where_it_was_made() {
    // Marginalising at the optimum loses nothing to first order: solving the smaller
    // problem again leaves every remaining state where it was.
    let mut b = backend(3, true, Retire::Anchored);
    for k in 0..4 {
        step(&mut b, k);
    }
    let before = b.window.states.clone();
    b.shrink_oldest();
    let report = b.solve();
    assert!(!report.stop.is_failure(), "{report:?}");
    for (k, p) in &b.window.states.poses {
        let moved = p.boxminus(&before.poses[k]).amax();
        assert!(moved < 1e-7, "pose {k} moved {moved}");
    }
    for (s, l) in &b.window.states.landmarks {
        assert!(
            (l - before.landmarks[s]).amax() < 1e-7,
            "landmark state {s}"
        );
    }
}

#[test]
fn without_a_prior_the_oldest_remaining_pose_holds_the_gauge() {
    let mut b = backend(3, false, Retire::Unobserved);
    for k in 0..4 {
        step(&mut b, k);
    }
    let removal = b.shrink_oldest().unwrap();
    assert_eq!(removal.prior_dim, 0);
    assert!(b.window.prior.is_none() && b.window.gauge.is_none());
    assert_eq!(b.window.fixed, [Key::Pose(1)]);
    let held = b.window.states.pose(1);
    let report = step(&mut b, 4);
    assert!(!report.stop.is_failure(), "{report:?}");
    assert_eq!(
        b.window.states.pose(1),
        held,
        "the fixed pose does not move"
    );
    // With the gauge held the information matrix is regular: every free state has a
    // covariance.
    let cov = b.covariances(Scope::All);
    assert_eq!(cov.poses[&1], None, "a fixed pose has no covariance");
    for k in 2..5 {
        let c = cov.poses[&k].expect("a free pose has a covariance");
        assert!(
            c.iter().all(|v| v.is_finite()) && c[(0, 0)] > 0.0,
            "{k}: {c}"
        );
    }
    // The next shrink moves the gauge to the next oldest pose.
    b.shrink_oldest();
    assert_eq!(b.window.fixed, [Key::Pose(2)]);
}

#[test]
fn unobserved_retirement_re_anchors_landmarks_later_poses_still_see() {
    let mut b = backend(3, false, Retire::Unobserved);
    for k in 0..4 {
        step(&mut b, k);
    }
    let seen_later: BTreeSet<u32> = (1..4)
        .flat_map(|k| observations(k).into_iter().map(|o| o.id))
        .collect();
    let anchored: Vec<(usize, u32)> = b
        .window
        .info
        .iter()
        .filter(|(_, i)| i.anchor == 0)
        .map(|(&s, i)| (s, i.id))
        .collect();
    assert!(anchored.iter().any(|(_, id)| seen_later.contains(id)));
    let removal = b.shrink_oldest().unwrap();
    for (s, id) in anchored {
        if seen_later.contains(&id) {
            // Kept, re-anchored to its oldest remaining observer, its observations too.
            let first = (1..4).find(|&k| observations(k).iter().any(|o| o.id == id));
            assert_eq!(b.window.info[&s].anchor, first.unwrap(), "landmark {id}");
            assert!(b.window.states.landmarks.contains_key(&s));
            assert!(!removal.landmarks.contains(&id));
        } else {
            assert!(removal.landmarks.contains(&id), "landmark {id} retired");
            assert!(!b.window.states.landmarks.contains_key(&s));
        }
    }
}

#[test]
fn the_departed_landmarks_and_the_window_hold_every_landmarks_last_estimate() {
    // Against every step's map of the window's landmarks kept by ID before its shrink:
    // the departed ones' estimates as they left, with the window's own, are the same
    // map, for landmarks retired with their anchor, with their last observer, and
    // marginalised beyond a map-keeping window's landmark budget.
    let mut budgeted = keeping_the_map(3);
    if let Horizon::MapWindow { max_landmarks, .. } = &mut budgeted.settings.horizon {
        *max_landmarks = Some(4);
    }
    for mut b in [
        backend(3, true, Retire::Anchored),
        backend(3, false, Retire::Unobserved),
        budgeted,
    ] {
        let (mut every_step, mut departed) = (BTreeMap::new(), BTreeMap::new());
        let mut left = 0;
        for k in 0..14 {
            step(&mut b, k);
            every_step.extend(b.landmark_map());
            b.shrink_oldest();
            left += b.departed().len();
            departed.extend(b.departed().iter().copied());
            let mut map = departed.clone();
            map.extend(b.landmark_map());
            assert_eq!(map, every_step, "step {k}");
            // The last sightings are kept for the states there are, no more.
            assert!(
                b.window
                    .last_seen
                    .keys()
                    .all(|s| b.window.states.landmarks.contains_key(s)),
                "step {k}"
            );
        }
        assert!(left >= 4, "{left} landmarks left");
    }
}

fn keeping_the_map(size: usize) -> Backend {
    let mut b = backend(size, true, Retire::Anchored);
    b.settings.horizon = Horizon::MapWindow {
        size,
        fej: true,
        max_landmarks: None,
    };
    b
}

#[test]
fn a_landmark_seen_again_keeps_its_state_only_in_the_map_keeping_window() {
    for keeps in [true, false] {
        let mut b = if keeps {
            keeping_the_map(3)
        } else {
            backend(3, true, Retire::Anchored)
        };
        for k in 0..9 {
            step(&mut b, k);
            b.shrink_oldest();
        }
        // Landmark 0 was last seen from pose 4 and left window_prior's window with pose
        // 0, its anchor; it is observed again at step 9.
        let id = 0u32;
        assert!((5..9).all(|k| !observations(k).iter().any(|o| o.id == id)));
        let before = b.window.active.get(&id).copied();
        let closures = b.add(
            9,
            truth(9),
            &[Observation {
                id,
                z: observe(&truth(9), &landmark(id)),
            }],
        );
        let after = b.window.active[&id];
        if keeps {
            assert_eq!(before, Some(after), "the map keeps landmark 0's state");
            assert!(b.map.prior.contains(Key::Landmark(after)));
            assert_eq!(
                closures,
                [LoopClosure {
                    landmark: id,
                    unseen_steps: 5
                }]
            );
        } else {
            assert_eq!(before, None, "window_prior marginalised it with pose 0");
            assert!(!b.map.prior.contains(Key::Landmark(after)));
            assert!(closures.is_empty(), "a new state closes no loop");
        }
    }
}

#[test]
fn the_map_keeping_window_marginalises_only_poses() {
    let mut b = keeping_the_map(3);
    let mut landmarks = BTreeSet::new();
    for k in 0..6 {
        step(&mut b, k);
        landmarks.extend(observations(k).iter().map(|o| o.id));
        let removal = b.shrink_oldest();
        if k >= 3 {
            let r = removal.expect("one pose leaves per step");
            assert_eq!(r.pose, k - 3);
            assert!(r.landmarks.is_empty(), "no budget: no landmark leaves");
        }
    }
    let kept: BTreeSet<u32> = b.window.active.keys().copied().collect();
    assert_eq!(kept, landmarks, "every landmark ever seen is a state");
    assert_eq!(b.window.states.poses.len(), 3);
    // Without odometry no marginalised factor reaches a window pose: the prior holds the
    // map only.
    assert!(b
        .map
        .prior
        .keys()
        .iter()
        .all(|k| matches!(k, Key::Landmark(_))));
    // Landmarks no window pose observes are in the prior and follow the solve.
    let report = step(&mut b, 6);
    assert!(!report.stop.is_failure(), "{report:?}");
    let cov = b.covariances(Scope::All);
    for s in b.window.states.landmarks.keys() {
        let c = cov.landmarks[s].expect("every map landmark has a covariance");
        assert!(
            c[(0, 0)] > 0.0 && c[(1, 1)] > 0.0,
            "landmark state {s}: {c}"
        );
    }
}
