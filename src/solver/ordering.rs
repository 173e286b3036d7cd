//! Where each free state goes in the stacked tangent vector, and so in the normal equations.
//!
//! The states split into a *reduced* part, solved densely, and the landmarks that only
//! observations touch, which are *eliminated* by the Schur complement (each is coupled to the
//! poses that observe it and to nothing else, so its 2 × 2 block inverts on its own):
//!
//! ```text
//! δ = [ poses | landmarks a prior couples | eliminated landmarks ]
//!       └───────── reduced ──────────┘
//! ```
//!
//! The poses come first, in step order, so that the reduced system is nearly banded where
//! odometry chains them (its factor then stays in the envelope, [`super::cholesky`]). A
//! reduced part too large to be dense ([`DENSE_MAX_DIM`]) makes the whole system sparse.

/// Reduced systems up to this dimension are factorised densely.
pub const DENSE_MAX_DIM: usize = 300;

/// What the ordering needs to know of a state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// No factor touches it, or it is held fixed.
    Fixed,
    /// A pose.
    Pose,
    /// A landmark that a prior couples to other states.
    Coupled,
    /// A landmark that only observations touch.
    Observed,
}

/// The offsets of one problem's states (by slot: poses, then landmarks) and the system's
/// shape.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Ordering {
    pub pose_offsets: Vec<Option<usize>>,
    pub landmark_offsets: Vec<Option<usize>>,
    /// Dimension of the whole system.
    pub dim: usize,
    /// Dimension of its reduced part; the eliminated landmarks follow, two entries each.
    pub reduced_dim: usize,
    /// Whether the system is solved whole with a sparse factorisation (no elimination).
    pub sparse: bool,
}

impl Ordering {
    /// The offsets of states with the given roles (poses by slot, landmarks by slot), in
    /// place; without `eliminate`, every landmark is in the reduced part (a small system
    /// read whole).
    pub fn assign(&mut self, poses: &[Role], landmarks: &[Role], eliminate: bool) {
        let (po, lo) = (&mut self.pose_offsets, &mut self.landmark_offsets);
        po.clear();
        po.resize(poses.len(), None);
        lo.clear();
        lo.resize(landmarks.len(), None);
        let reduced = |r: Role| r == Role::Coupled || (!eliminate && r == Role::Observed);
        let mut at = 0;
        let mut place = |offsets: &mut [Option<usize>],
                         roles: &[Role],
                         dim: usize,
                         wanted: &dyn Fn(Role) -> bool| {
            for (o, _) in offsets.iter_mut().zip(roles).filter(|(_, r)| wanted(**r)) {
                *o = Some(at);
                at += dim;
            }
            at
        };
        place(po, poses, 3, &|r| r == Role::Pose);
        self.reduced_dim = place(lo, landmarks, 2, &reduced);
        let at = place(lo, landmarks, 2, &|r| eliminate && r == Role::Observed);
        self.dim = at;
        self.sparse = self.reduced_dim > DENSE_MAX_DIM;
    }

    /// The number of eliminated landmarks.
    pub fn eliminated_landmarks(&self) -> usize {
        if self.sparse {
            0
        } else {
            (self.dim - self.reduced_dim) / 2
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_then_coupled_landmarks_then_the_observed_landmarks() {
        let mut o = Ordering::default();
        let poses = [Role::Fixed, Role::Pose, Role::Pose];
        let landmarks = [Role::Observed, Role::Coupled, Role::Fixed, Role::Observed];
        o.assign(&poses, &landmarks, true);
        assert_eq!(o.landmark_offsets, [Some(8), Some(6), None, Some(10)]);
        assert_eq!(o.pose_offsets, [None, Some(0), Some(3)]);
        assert_eq!((o.reduced_dim, o.dim, o.sparse), (8, 12, false));
        assert_eq!(o.eliminated_landmarks(), 2);
        // More poses than a dense reduced system holds: the whole system is sparse.
        o.assign(&[Role::Pose; 101], &landmarks, true);
        assert!(o.sparse && o.eliminated_landmarks() == 0);
        // Without elimination every landmark is in the reduced part.
        o.assign(&poses, &landmarks, false);
        assert_eq!((o.reduced_dim, o.dim), (12, 12));
        assert_eq!(o.landmark_offsets, [Some(6), Some(8), None, Some(10)]);
    }
}
