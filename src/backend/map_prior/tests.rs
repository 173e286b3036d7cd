//! The map prior against the information form it stands for: absorbing a pose is the Schur
//! complement, removing a landmark is one, and the marginal and conditional are the joint's.

use super::*;
use crate::geometry::{Pose2, SensorModel};
use crate::solver::{
    marginalize, Factor, FactorList, FactorProblem, LinearPrior, MarginalWorkspace,
    ObservationFactor, OdometryFactor, PosePriorFactor,
};
use nalgebra::{Matrix2, Matrix3, Vector2, Vector3};

/// Three poses in a row with odometry, each observing some of five landmarks, the first
/// anchored by a gauge; values perturbed off the measurements.
fn problem() -> (States, Vec<Factor>) {
    let mut s = States::default();
    let truth = |k: usize| Pose2::new(k as f64, 0.2 * k as f64, 0.1 * k as f64);
    let lm = |j: usize| Vector2::new(j as f64 * 0.7, 1.5 - 0.2 * j as f64);
    for k in 0..3 {
        s.poses.insert(
            k,
            truth(k).boxplus(&Vector3::new(0.02, -0.01, 0.01 * k as f64)),
        );
    }
    for j in 0..5 {
        s.landmarks
            .insert(j, lm(j) + Vector2::new(0.03, 0.02 * j as f64));
    }
    let mut f = vec![Factor::PosePrior(PosePriorFactor {
        pose: 0,
        mean: truth(0),
        sqrt_info: Matrix3::identity() * 100.0,
    })];
    for k in 0..2 {
        f.push(Factor::Odometry(OdometryFactor {
            from: k,
            to: k + 1,
            z: truth(k).between(&truth(k + 1)),
            sqrt_info: Matrix3::new(20.0, 2.0, 0.0, 0.0, 30.0, 1.0, 0.0, 0.0, 50.0),
        }));
    }
    for (k, js) in [(0, vec![0, 1, 2]), (1, vec![1, 2, 3]), (2, vec![2, 3, 4])] {
        for j in js {
            f.push(Factor::Observation(ObservationFactor {
                pose: k,
                landmark: j,
                z: SensorModel::Xy.measure(&truth(k), &lm(j)),
                sqrt_info: Matrix2::new(20.0, 1.0, 0.0, 15.0),
                model: SensorModel::Xy,
            }));
        }
    }
    (s, f)
}

fn touching(factors: &[Factor], key: Key) -> Vec<Factor> {
    factors.iter().filter(|f| f.touches(key)).cloned().collect()
}

/// The information-form Schur complement of marginalising `remove` with `factors`, over
/// `keep` in that order.
fn dense(
    states: &States,
    factors: &[Factor],
    remove: &[Key],
    keep: &[Key],
) -> (DMatrix<f64>, DVector<f64>) {
    let none = LinearizationPoints::new();
    let p = FactorProblem {
        factors: FactorList::new(factors),
        prior: None,
        fixed: &[],
        points: &none,
        eliminate: false,
    };
    let mut prior = LinearPrior::default();
    assert!(marginalize(
        &p,
        states,
        remove,
        &mut MarginalWorkspace::default(),
        &mut prior
    ));
    let mut at = std::collections::BTreeMap::new();
    let mut o = 0;
    for k in &prior.keys {
        at.insert(*k, o);
        o += k.dim();
    }
    let idx: Vec<usize> = keep.iter().flat_map(|k| at[k]..at[k] + k.dim()).collect();
    let h = DMatrix::from_fn(idx.len(), idx.len(), |i, j| prior.hessian[(idx[i], idx[j])]);
    // The gradient at the current values: the prior's g₀ at its point, the current values.
    let g = DVector::from_iterator(idx.len(), idx.iter().map(|&i| prior.g0[i]));
    (h, g)
}

impl MapPrior {
    fn indices(&self, keys: &[Key]) -> Vec<usize> {
        let mut out = Vec::new();
        self.indices_into(keys, &mut out);
        out
    }

    fn delta(&self, states: &States, key: Key) -> Vec<f64> {
        let mut d = vec![0.0; key.dim()];
        self.delta_into(states, key, &mut d);
        d
    }
}

#[test]
fn absorbing_a_pose_gives_the_information_of_the_schur_complement() {
    let (s, f) = problem();
    let mut prior = MapPrior::default();
    prior.absorb(
        &s,
        &touching(&f, Key::Pose(0)),
        Key::Pose(0),
        true,
        &mut AbsorbWorkspace::default(),
    );
    let keys = prior.keys().to_vec();
    assert!(!keys.contains(&Key::Pose(0)));
    assert!(keys.contains(&Key::Pose(1)) && keys.contains(&Key::Landmark(2)));
    let (h, _) = prior.information().unwrap();
    let (expected, _) = dense(&s, &touching(&f, Key::Pose(0)), &[Key::Pose(0)], &keys);
    assert!(
        (&h - &expected).amax() < 1e-9 * expected.amax(),
        "{h}\n{expected}"
    );
}

#[test]
fn a_second_pose_updates_the_prior_as_the_joint_schur_complement_does() {
    // Marginalising pose 0, then pose 1 into the covariance-form prior, equals the
    // information-form marginalisation of both at once (a linear-Gaussian identity at one
    // linearisation point: no estimate moves in between).
    let (s, f) = problem();
    let mut prior = MapPrior::default();
    let mut ws = AbsorbWorkspace::default();
    prior.absorb(&s, &touching(&f, Key::Pose(0)), Key::Pose(0), true, &mut ws);
    let f1: Vec<Factor> = f
        .iter()
        .filter(|x| x.touches(Key::Pose(1)) && !x.touches(Key::Pose(0)))
        .cloned()
        .collect();
    prior.absorb(&s, &f1, Key::Pose(1), true, &mut ws);
    let keys = prior.keys().to_vec();
    let both: Vec<Factor> = f
        .iter()
        .filter(|x| x.touches(Key::Pose(0)) || x.touches(Key::Pose(1)))
        .cloned()
        .collect();
    let (expected, expected_g) = dense(&s, &both, &[Key::Pose(0), Key::Pose(1)], &keys);
    let (h, g) = prior.information().unwrap();
    assert!(
        (&h - &expected).amax() < 1e-9 * expected.amax(),
        "{h}\n{expected}"
    );
    assert!((&g - &expected_g).amax() < 1e-7 * expected_g.amax().max(1.0));
}

#[test]
fn removing_a_landmark_is_the_dense_schur_complement() {
    let (s, f) = problem();
    let mut prior = MapPrior::default();
    prior.absorb(
        &s,
        &touching(&f, Key::Pose(0)),
        Key::Pose(0),
        true,
        &mut AbsorbWorkspace::default(),
    );
    let (h, g) = prior.information().unwrap();
    let keys = prior.keys().to_vec();
    let gone = Key::Landmark(1);
    prior.remove(|k| k == gone, &mut Vec::new());
    let (h2, g2) = prior.information().unwrap();
    let mut at = std::collections::BTreeMap::new();
    let mut o = 0;
    for k in &keys {
        at.insert(*k, o);
        o += k.dim();
    }
    let m: Vec<usize> = (at[&gone]..at[&gone] + 2).collect();
    let r: Vec<usize> = keys
        .iter()
        .filter(|&&k| k != gone)
        .flat_map(|k| at[k]..at[k] + k.dim())
        .collect();
    let sub = |a: &[usize], b: &[usize]| DMatrix::from_fn(a.len(), b.len(), |i, j| h[(a[i], b[j])]);
    let hmm_inv = sub(&m, &m).try_inverse().unwrap();
    let schur = sub(&r, &r) - sub(&r, &m) * &hmm_inv * sub(&m, &r);
    let gm = DVector::from_iterator(2, m.iter().map(|&i| g[i]));
    let gr = DVector::from_iterator(r.len(), r.iter().map(|&i| g[i]));
    let gs = gr - sub(&r, &m) * &hmm_inv * gm;
    assert!((&h2 - &schur).amax() < 1e-9 * schur.amax());
    assert!((&g2 - &gs).amax() < 1e-9 * gs.amax().max(1.0));
    assert!(!prior.contains(gone));
}

#[test]
fn the_marginal_and_the_conditional_mean_agree_with_the_joint() {
    let (mut s, f) = problem();
    let mut prior = MapPrior::default();
    prior.absorb(
        &s,
        &touching(&f, Key::Pose(0)),
        Key::Pose(0),
        true,
        &mut AbsorbWorkspace::default(),
    );
    // The marginal over two keys reproduces their block of the covariance.
    let known = [Key::Pose(1), Key::Landmark(2)];
    let mut scratch = MarginalScratch::default();
    let mut lp = LinearPrior::default();
    assert!(prior.marginal(&known, &mut lp, &mut scratch));
    let idx = prior.indices(&known);
    let block = DMatrix::from_fn(idx.len(), idx.len(), |i, j| prior.cov[(idx[i], idx[j])]);
    assert!((&lp.hessian * &block - DMatrix::identity(5, 5)).amax() < 1e-9);
    // Moving the known keys moves the others by the regression on them: the joint's minimum
    // over the rest, which the information form gives as −H_UU⁻¹ (g_U + H_UK δ_K).
    let moved = |s: &mut States, k: Key, d: &[f64]| {
        let v = s.value(k).unwrap().boxplus(d);
        s.set(k, v);
    };
    moved(&mut s, Key::Pose(1), &[0.01, -0.02, 0.005]);
    moved(&mut s, Key::Landmark(2), &[0.03, 0.01]);
    let before = s.clone();
    prior.condition(&known, &mut s, &mut scratch);
    let (h, g) = prior.information().unwrap();
    let rest: Vec<Key> = prior
        .keys()
        .iter()
        .copied()
        .filter(|k| !known.contains(k))
        .collect();
    let ui = prior.indices(&rest);
    let dk = DVector::from_iterator(
        idx.len(),
        known.iter().flat_map(|&k| prior.delta(&before, k)),
    );
    let huu = DMatrix::from_fn(ui.len(), ui.len(), |i, j| h[(ui[i], ui[j])]);
    let huk = DMatrix::from_fn(ui.len(), idx.len(), |i, j| h[(ui[i], idx[j])]);
    let gu = DVector::from_iterator(ui.len(), ui.iter().map(|&i| g[i]));
    let du = -huu.try_inverse().unwrap() * (gu + huk * dk);
    let got = DVector::from_iterator(ui.len(), rest.iter().flat_map(|&k| prior.delta(&s, k)));
    assert!((got - du).amax() < 1e-9);
}
