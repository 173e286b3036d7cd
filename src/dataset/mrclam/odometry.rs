//! MRCLAM's odometry: the velocity commands between two times integrated along their arcs,
//! with the covariance of the motion propagated to first order.

use nalgebra::{Matrix2, Matrix3, Matrix3x2, Vector3};

use super::VelocityCommand;

/// A stretch of time `dt` (s) inside the integration interval during which one command
/// `(v, omega)` holds.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    v: f64,
    omega: f64,
    dt: f64,
}

/// The pieces of `[t0, t1]` covered by each command, in time order. `commands` must be
/// sorted by time (as loaded). Before the first command the robot is taken to be at rest;
/// the last command holds indefinitely; of commands sharing a time stamp the last holds.
fn segments(commands: &[VelocityCommand], t0: f64, t1: f64) -> Vec<Segment> {
    let mut out = Vec::new();
    if !(t0.is_finite() && t1.is_finite()) || t1 <= t0 {
        return out;
    }
    // The command in force at t0 is the last one issued at or before it.
    let first = commands.partition_point(|c| c.t <= t0).saturating_sub(1);
    for (k, c) in commands.iter().enumerate().skip(first) {
        if c.t >= t1 {
            break;
        }
        let start = c.t.max(t0);
        let end = commands.get(k + 1).map_or(t1, |next| next.t.min(t1));
        if end > start {
            out.push(Segment {
                v: c.v,
                omega: c.omega,
                dt: end - start,
            });
        }
    }
    out
}

/// `sin(x) / x`, accurate near 0.
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-4 {
        1.0 - x * x / 6.0
    } else {
        x.sin() / x
    }
}

/// Derivative of [`sinc`], accurate near 0.
fn sinc_derivative(x: f64) -> f64 {
    if x.abs() < 1e-3 {
        -x / 3.0 + x * x * x / 30.0
    } else {
        (x * x.cos() - x.sin()) / (x * x)
    }
}

/// Exact unicycle motion over one segment from `pose`, with the Jacobians of the new pose
/// with respect to the old pose (`F`) and to `(v, omega)` (`G`).
///
/// Driving at `(v, ω)` for `dt` moves along an arc whose chord has length
/// `v dt sinc(ω dt / 2)` and points at the mean heading `θ + ω dt / 2`; this form has no
/// singularity at `ω = 0`.
fn step(pose: Vector3<f64>, s: Segment) -> (Vector3<f64>, Matrix3<f64>, Matrix3x2<f64>) {
    let half = 0.5 * s.omega * s.dt;
    let chord_per_v = s.dt * sinc(half);
    let chord = s.v * chord_per_v;
    let chord_by_omega = s.v * s.dt * sinc_derivative(half) * 0.5 * s.dt;
    let (sin, cos) = (pose.z + half).sin_cos();
    let (dx, dy) = (chord * cos, chord * sin);
    let next = Vector3::new(pose.x + dx, pose.y + dy, pose.z + s.omega * s.dt);
    let f = Matrix3::new(1.0, 0.0, -dy, 0.0, 1.0, dx, 0.0, 0.0, 1.0);
    let g = Matrix3x2::new(
        chord_per_v * cos,
        chord_by_omega * cos - chord * sin * 0.5 * s.dt,
        chord_per_v * sin,
        chord_by_omega * sin + chord * cos * 0.5 * s.dt,
        0.0,
        s.dt,
    );
    (next, f, g)
}

/// Integrates the velocity commands between `t0 < t1` and returns the motion `(dx, dy, dθ)`
/// of the pose at `t1` in the frame of the pose at `t0`, with its covariance.
///
/// Motion model: unicycle; each command holds from its time until the next command's time
/// (the last one indefinitely; before the first one the robot is at rest), and every such
/// piece is integrated exactly along its arc. `dθ` is the integrated heading change, not
/// wrapped, so full turns are kept. `commands` must be sorted by time, as
/// [`Mrclam::load_robot`] returns them.
///
/// Noise model: the velocities actually driven on each piece (a command clipped to
/// `[t0, t1]`) differ from the commanded ones by errors that are constant over the piece,
/// independent between pieces and between `v` and `ω`, zero-mean, with standard deviations
/// `sigma_v` (m/s) and `sigma_omega` (rad/s). The covariance is propagated to first order,
/// `P ← F P Fᵀ + G diag(σ_v², σ_ω²) Gᵀ`, with `F` and `G` the Jacobians of one piece with
/// respect to the pose and to `(v, ω)`. A piece of length `dt` thus adds position variance of
/// order `σ² dt²`: the covariance grows with `t1 - t0` and depends on the command rate.
///
/// If `t1 <= t0` or either time is not finite, the motion and the covariance are zero.
pub fn integrate_odometry(
    commands: &[VelocityCommand],
    t0: f64,
    t1: f64,
    sigma_v: f64,
    sigma_omega: f64,
) -> ([f64; 3], [[f64; 3]; 3]) {
    let noise = Matrix2::new(sigma_v * sigma_v, 0.0, 0.0, sigma_omega * sigma_omega);
    let mut pose = Vector3::zeros();
    let mut cov = Matrix3::zeros();
    for s in segments(commands, t0, t1) {
        let (next, f, g) = step(pose, s);
        cov = f * cov * f.transpose() + g * noise * g.transpose();
        pose = next;
    }
    // Symmetric up to rounding; made exact, which also makes nalgebra's column-major
    // conversion to nested arrays equal to the row-major one.
    let cov = 0.5 * (cov + cov.transpose());
    (pose.into(), cov.into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn cmd(t: f64, v: f64, omega: f64) -> VelocityCommand {
        VelocityCommand { t, v, omega }
    }

    fn assert_close(a: [f64; 3], b: [f64; 3], tol: f64) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= tol, "{a:?} vs {b:?}");
        }
    }

    /// Symmetric and positive semi-definite, up to rounding.
    fn assert_psd(cov: [[f64; 3]; 3]) {
        let m = Matrix3::from(cov);
        assert_eq!(m, m.transpose());
        let scale = m.abs().max().max(f64::MIN_POSITIVE);
        for e in m.symmetric_eigen().eigenvalues.iter() {
            assert!(*e >= -1e-12 * scale, "eigenvalue {e} of {m}");
        }
    }

    #[test]
    fn straight_line() {
        let (d, _) = integrate_odometry(&[cmd(0.0, 1.0, 0.0)], 0.0, 2.0, 0.1, 0.1);
        assert_close(d, [2.0, 0.0, 0.0], 1e-15);
    }

    #[test]
    fn pure_rotation() {
        let (d, _) = integrate_odometry(&[cmd(0.0, 0.0, 0.5)], 0.0, 2.0, 0.1, 0.1);
        assert_close(d, [0.0, 0.0, 1.0], 1e-15);
    }

    #[test]
    fn quarter_circle_matches_the_closed_form() {
        // v = 1, ω = π/2 for 1 s: radius 2/π, ending at (r, r) facing +y.
        let r = 2.0 / PI;
        let one = [cmd(0.0, 1.0, FRAC_PI_2)];
        let (d, _) = integrate_odometry(&one, 0.0, 1.0, 0.0, 0.0);
        assert_close(d, [r, r, FRAC_PI_2], 1e-14);
        // The same arc cut into 100 commands, integrated from the middle of one of them.
        let many: Vec<_> = (0..100)
            .map(|k| cmd(k as f64 * 0.01 - 0.005, 1.0, FRAC_PI_2))
            .collect();
        let (d, _) = integrate_odometry(&many, 0.0, 1.0, 0.0, 0.0);
        assert_close(d, [r, r, FRAC_PI_2], 1e-13);
        // A full circle comes back.
        let (d, _) = integrate_odometry(&one, 0.0, 4.0, 0.0, 0.0);
        assert_close(d, [0.0, 0.0, 2.0 * PI], 1e-14);
    }

    #[test]
    fn commands_hold_until_the_next_and_rest_before_the_first() {
        let cmds = [
            cmd(1.0, 1.0, 0.0),
            cmd(2.0, 3.0, 0.0),
            cmd(2.0, 2.0, 0.0),
            cmd(3.0, 0.0, 0.0),
        ];
        // Rest until 1, then 1 m/s for 1 s, then (of the two commands at t = 2) 2 m/s until 3.
        let (d, _) = integrate_odometry(&cmds, 0.0, 10.0, 0.0, 0.0);
        assert_close(d, [3.0, 0.0, 0.0], 1e-15);
        let (d, _) = integrate_odometry(&cmds, 1.5, 2.5, 0.0, 0.0);
        assert_close(d, [1.5, 0.0, 0.0], 1e-15);
        // The last command holds indefinitely.
        let (d, _) = integrate_odometry(&cmds[..3], 2.0, 5.0, 0.0, 0.0);
        assert_close(d, [6.0, 0.0, 0.0], 1e-15);
    }

    #[test]
    fn motion_is_expressed_in_the_frame_at_t0() {
        // Turn left 90° during [0, 1), then drive straight: seen from t0 = 1 it is along +x.
        let cmds = [cmd(0.0, 0.0, FRAC_PI_2), cmd(1.0, 1.0, 0.0)];
        let (d, _) = integrate_odometry(&cmds, 1.0, 3.0, 0.0, 0.0);
        assert_close(d, [2.0, 0.0, 0.0], 1e-15);
        let (d, _) = integrate_odometry(&cmds, 0.0, 3.0, 0.0, 0.0);
        assert_close(d, [0.0, 2.0, FRAC_PI_2], 1e-15);
    }

    #[test]
    fn degenerate_intervals_give_zero() {
        let cmds = [cmd(0.0, 1.0, 0.3)];
        let zero = ([0.0; 3], [[0.0; 3]; 3]);
        assert_eq!(integrate_odometry(&cmds, 2.0, 2.0, 0.1, 0.1), zero);
        assert_eq!(integrate_odometry(&cmds, 3.0, 2.0, 0.1, 0.1), zero);
        assert_eq!(integrate_odometry(&cmds, f64::NAN, 2.0, 0.1, 0.1), zero);
        assert_eq!(
            integrate_odometry(&cmds, 0.0, f64::INFINITY, 0.1, 0.1),
            zero
        );
        assert_eq!(integrate_odometry(&[], 0.0, 2.0, 0.1, 0.1), zero);
        // Non-finite command times or unsorted commands must not panic.
        let odd = [
            cmd(f64::NAN, 1.0, 0.0),
            cmd(5.0, 1.0, 0.0),
            cmd(1.0, 1.0, 1.0),
        ];
        let _ = integrate_odometry(&odd, 0.0, 10.0, 0.1, 0.1);
    }

    #[test]
    fn straight_line_covariance_matches_the_closed_form() {
        let (sv, sw, t) = (0.1, 0.05, 2.0);
        let (_, cov) = integrate_odometry(&[cmd(0.0, 1.0, 0.0)], 0.0, t, sv, sw);
        let (a, b) = (sv * sv, sw * sw);
        let expected = [
            [a * t * t, 0.0, 0.0],
            [0.0, b * t.powi(4) / 4.0, b * t.powi(3) / 2.0],
            [0.0, b * t.powi(3) / 2.0, b * t * t],
        ];
        for r in 0..3 {
            for c in 0..3 {
                assert!(
                    (cov[r][c] - expected[r][c]).abs() < 1e-15,
                    "{cov:?} vs {expected:?}"
                );
            }
        }
    }

    #[test]
    fn covariance_is_symmetric_psd_and_grows_with_time() {
        let cmds: Vec<_> = (0..200)
            .map(|k| {
                let t = k as f64 * 0.05;
                cmd(t, 0.5 + 0.3 * (0.7 * t).sin(), 0.8 * (0.3 * t).cos())
            })
            .collect();
        let mut last = Matrix3::zeros();
        for k in 1..=40 {
            let t1 = 0.013 + k as f64 * 0.25;
            let (_, cov) = integrate_odometry(&cmds, 0.013, t1, 0.05, 0.02);
            assert_psd(cov);
            let m = Matrix3::from(cov);
            assert!(m.trace() > last.trace(), "trace must grow: {t1}");
            assert!(m[(2, 2)] > last[(2, 2)], "heading variance must grow: {t1}");
            last = m;
        }
    }

    /// The propagated covariance is `J diag(σ²) Jᵀ` with `J` the Jacobian of the motion with
    /// respect to all per-piece velocity errors: checked against finite differences.
    #[test]
    fn covariance_matches_numerical_jacobian() {
        let cmds = [
            cmd(0.0, 0.4, 0.9),
            cmd(0.3, 1.2, -0.4),
            cmd(0.7, 0.0, 2.0),
            cmd(1.1, 0.8, 0.0),
        ];
        let (t0, t1, sv, sw) = (0.1, 1.6, 0.2, 0.1);
        let segs = segments(&cmds, t0, t1);
        assert_eq!(segs.len(), 4);
        let run = |segs: &[Segment]| {
            segs.iter()
                .fold(Vector3::zeros(), |pose, &s| step(pose, s).0)
        };
        let h = 1e-6;
        let mut expected = Matrix3::zeros();
        for k in 0..segs.len() {
            for (which, sigma) in [(0, sv), (1, sw)] {
                let mut plus = segs.clone();
                let mut minus = segs.clone();
                if which == 0 {
                    plus[k].v += h;
                    minus[k].v -= h;
                } else {
                    plus[k].omega += h;
                    minus[k].omega -= h;
                }
                let col = (run(&plus) - run(&minus)) / (2.0 * h);
                expected += sigma * sigma * col * col.transpose();
            }
        }
        let (d, cov) = integrate_odometry(&cmds, t0, t1, sv, sw);
        assert!((Vector3::from(d) - run(&segs)).norm() < 1e-15);
        let diff = (Matrix3::from(cov) - expected).abs().max();
        assert!(diff < 1e-9, "{diff}: {:?} vs {expected}", cov);
    }
}
