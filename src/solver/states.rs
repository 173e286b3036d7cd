//! The unknowns: poses and landmarks, each named by a [`Key`], with their values and the
//! manifold operations `⊞` and `⊟` on them.
//!
//! A pose lives on SE(2) as `(x, y, θ)` and moves by `x ⊞ δ = (x + δx, y + δy, wrap(θ + δθ))`;
//! a landmark is a point of the plane and moves by addition. `a ⊟ b` is the tangent vector
//! (3 or 2 entries) that takes `b` to `a`.

use crate::geometry::Pose2;
use crate::sorted_map::SortedMap;
use nalgebra::{Vector2, Vector3};

/// A state variable: a pose (by step index) or a landmark (by state id).
///
/// Landmark state ids are distinct from landmark IDs: a landmark seen again after its state
/// left the window gets a new state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Key {
    Pose(usize),
    Landmark(usize),
}

impl Key {
    /// Tangent-space dimension.
    pub fn dim(self) -> usize {
        match self {
            Key::Pose(_) => 3,
            Key::Landmark(_) => 2,
        }
    }
}

/// The value of one state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value {
    Pose(Pose2),
    Landmark(Vector2<f64>),
}

impl Value {
    /// `self ⊟ base` into `out` (3 entries for a pose, 2 for a landmark).
    pub fn boxminus_into(&self, base: &Value, out: &mut [f64]) {
        match (self, base) {
            (Value::Pose(a), Value::Pose(b)) => out.copy_from_slice(a.boxminus(b).as_slice()),
            (Value::Landmark(a), Value::Landmark(b)) => out.copy_from_slice((a - b).as_slice()),
            _ => panic!("a pose and a landmark have no difference"),
        }
    }

    /// `self ⊞ δ`, `delta` holding the value's tangent dimension.
    pub fn boxplus(&self, delta: &[f64]) -> Value {
        match self {
            Value::Pose(p) => Value::Pose(p.boxplus(&Vector3::new(delta[0], delta[1], delta[2]))),
            Value::Landmark(l) => Value::Landmark(l + Vector2::new(delta[0], delta[1])),
        }
    }

    /// The entries `(x, y, θ)` or `(x, y)`, for the generators of rigid motions.
    pub fn coordinates(&self) -> [f64; 3] {
        match self {
            Value::Pose(p) => [p.x, p.y, p.theta],
            Value::Landmark(l) => [l.x, l.y, 0.0],
        }
    }
}

/// Linearisation points that Jacobians must use instead of the current values (FEJ).
pub type LinearizationPoints = SortedMap<Key, Value>;

/// The values of every state of a problem, by key.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct States {
    pub poses: SortedMap<usize, Pose2>,
    pub landmarks: SortedMap<usize, Vector2<f64>>,
}

impl States {
    pub fn pose(&self, k: usize) -> Pose2 {
        self.poses[&k]
    }

    pub fn landmark(&self, k: usize) -> Vector2<f64> {
        self.landmarks[&k]
    }

    /// The value of `key`, if it is a state.
    pub fn value(&self, key: Key) -> Option<Value> {
        match key {
            Key::Pose(k) => self.poses.get(&k).copied().map(Value::Pose),
            Key::Landmark(k) => self.landmarks.get(&k).copied().map(Value::Landmark),
        }
    }

    /// Sets the value of `key`; a key without a state is ignored.
    pub fn set(&mut self, key: Key, value: Value) {
        match (key, value) {
            (Key::Pose(k), Value::Pose(p)) => {
                if let Some(x) = self.poses.get_mut(&k) {
                    *x = p;
                }
            }
            (Key::Landmark(k), Value::Landmark(l)) => {
                if let Some(x) = self.landmarks.get_mut(&k) {
                    *x = l;
                }
            }
            _ => panic!("{key:?} set to a value of the other kind"),
        }
    }

    /// The value of `key` where its Jacobians are taken: its point in `points` if it has one,
    /// else its current value.
    pub fn jacobian_point(&self, key: Key, points: &LinearizationPoints) -> Option<Value> {
        points.get(&key).copied().or_else(|| self.value(key))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxminus_wraps_the_heading_and_boxplus_undoes_it() {
        let a = Value::Pose(Pose2::new(1.0, 2.0, 3.1));
        let b = Value::Pose(Pose2::new(0.5, 2.5, -3.1));
        let mut d = [0.0; 3];
        a.boxminus_into(&b, &mut d);
        assert!(
            (d[2] - (6.2 - 2.0 * std::f64::consts::PI)).abs() < 1e-12,
            "{d:?}"
        );
        let Value::Pose(back) = b.boxplus(&d) else {
            unreachable!()
        };
        assert!((back.boxminus(&Pose2::new(1.0, 2.0, 3.1))).norm() < 1e-12);
        let l = Value::Landmark(Vector2::new(1.0, -1.0));
        let mut e = [0.0; 2];
        l.boxplus(&[0.5, 0.25]).boxminus_into(&l, &mut e);
        assert_eq!(e, [0.5, 0.25]);
    }
}
