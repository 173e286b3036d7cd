#!/usr/bin/env python3
"""GTSAM on swslam's problems: the peer half of scripts/bench_peers.sh.

Reads a measurement graph written by `swslam export EXPERIMENT --format g2o` (VERTEX_SE2 in
step order with the front-end's initial values, VERTEX_XY, EDGE_SE2 odometry, EDGE_SE2_XY
observations, FIX for the gauge) and times, per step, what a user of GTSAM would run:

  ifls   IncrementalFixedLagSmoother(lag): update + calculateEstimate per step
  bfls   BatchFixedLagSmoother(lag):       update + calculateEstimate per step
  lm     LevenbergMarquardtOptimizer over the whole graph from dead reckoning

The factors have the same count and sizes as swslam's: an x/y observation with covariance C
becomes a BearingRangeFactor2D whose (bearing, range) covariance is J C Jᵀ (its first-order
equivalent; exact in distribution for an isotropic C up to the linearisation of atan2), an
odometry edge a BetweenFactorPose2 with the edge's information, the fixed pose a
PriorFactorPose2 with σ = (0.001, 0.001, 0.001) as swslam's gauge. Each step adds the new
pose (initial value: the front-end's, as swslam's window starts from), the landmarks first
seen from it (their first observation) and that step's factors; every landmark observed at
the step gets the step as its timestamp, so a fixed-lag smoother keeps what swslam's window
keeps: the last `lag` poses and the landmarks they see.

Prints one JSON object: per method, the per-step times (seconds) and the final χ² (twice
GTSAM's error) of the estimate.
"""

import argparse
import json
import math
import sys
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

GAUGE_SIGMA = 1e-3


def read_g2o(path):
    poses, landmarks, odometry, observations, fixed = {}, {}, [], [], []
    with open(path) as f:
        for number, line in enumerate(f, 1):
            t = line.split()
            if not t:
                continue
            kind = t[0]
            if kind == "VERTEX_SE2":
                poses[int(t[1])] = tuple(map(float, t[2:5]))
            elif kind == "VERTEX_XY":
                landmarks[int(t[1])] = tuple(map(float, t[2:4]))
            elif kind == "EDGE_SE2":
                i, j = int(t[1]), int(t[2])
                z = tuple(map(float, t[3:6]))
                a = list(map(float, t[6:12]))  # upper triangle, row by row
                info = np.array(
                    [[a[0], a[1], a[2]], [a[1], a[3], a[4]], [a[2], a[4], a[5]]]
                )
                odometry.append((i, j, z, info))
            elif kind == "EDGE_SE2_XY":
                i, j = int(t[1]), int(t[2])
                z = (float(t[3]), float(t[4]))
                a = list(map(float, t[5:8]))
                info = np.array([[a[0], a[1]], [a[1], a[2]]])
                observations.append((i, j, z, info))
            elif kind == "FIX":
                fixed.extend(int(v) for v in t[1:])
            else:
                sys.exit(f"{path}:{number}: unexpected {kind}")
    return poses, landmarks, odometry, observations, fixed


def bearing_range(z, info):
    """The (bearing, range) measurement and noise model equivalent to an x/y one."""
    x, y = z
    r = math.hypot(x, y)
    # d(bearing, range)/d(x, y)
    jac = np.array([[-y / (r * r), x / (r * r)], [x / r, y / r]])
    cov = jac @ np.linalg.inv(info) @ jac.T
    return gtsam.Rot2.fromAngle(math.atan2(y, x)), r, gtsam.noiseModel.Gaussian.Covariance(cov)


class Problem:
    """The graph cut into steps: what each new pose brings."""

    def __init__(self, path):
        poses, landmarks, odometry, observations, fixed = read_g2o(path)
        self.poses, self.landmarks = poses, landmarks
        self.ids = sorted(poses)
        by_pose = {i: [] for i in self.ids}
        for i, j, z, info in observations:
            by_pose[i].append((j, z, info))
        into = {j: (i, z, info) for i, j, z, info in odometry}
        self.steps = []
        seen = set()
        for k in self.ids:
            factors = gtsam.NonlinearFactorGraph()
            if k in fixed:
                factors.add(
                    gtsam.PriorFactorPose2(
                        X(k),
                        gtsam.Pose2(*poses[k]),
                        gtsam.noiseModel.Isotropic.Sigma(3, GAUGE_SIGMA),
                    )
                )
            if k in into:
                i, z, info = into[k]
                factors.add(
                    gtsam.BetweenFactorPose2(
                        X(i), X(k), gtsam.Pose2(*z), gtsam.noiseModel.Gaussian.Information(info)
                    )
                )
            new, observed = [], []
            for j, z, info in by_pose[k]:
                b, r, noise = bearing_range(z, info)
                factors.add(gtsam.BearingRangeFactor2D(X(k), L(j), b, r, noise))
                observed.append(j)
                if j not in seen:
                    seen.add(j)
                    new.append(j)
            self.steps.append((k, factors, new, observed))

    def dead_reckoning(self):
        """Odometry composed from the first pose; landmarks at their first observation."""
        values = gtsam.Values()
        graph = gtsam.NonlinearFactorGraph()
        current = {}
        placed = set()
        for k, factors, _, _ in self.steps:
            graph.push_back(factors)
            pose = gtsam.Pose2(*self.poses[k])
            for f in range(factors.size()):
                factor = factors.at(f)
                if isinstance(factor, gtsam.BetweenFactorPose2):
                    i = gtsam.Symbol(factor.keys()[0]).index()
                    pose = current[i].compose(factor.measured())
            current[k] = pose
            values.insert(X(k), pose)
            for f in range(factors.size()):
                factor = factors.at(f)
                if isinstance(factor, gtsam.BearingRangeFactor2D):
                    j = gtsam.Symbol(factor.keys()[1]).index()
                    if j not in placed:
                        placed.add(j)
                        m = factor.measured()
                        b, r = m.bearing(), m.range()
                        values.insert(L(j), pose.transformFrom(gtsam.Point2(r * b.c(), r * b.s())))
        return graph, values


def fixed_lag(problem, smoother):
    """Per-step times. A landmark seen again after the smoother marginalised it comes back as
    a new variable at its last estimate (the smoother keeps no value for it)."""
    times, graph = [], gtsam.NonlinearFactorGraph()
    estimate = gtsam.Values()
    last = dict(problem.landmarks)
    for k, factors, new, observed in problem.steps:
        values = gtsam.Values()
        values.insert(X(k), gtsam.Pose2(*problem.poses[k]))
        for j in sorted(set(observed)):
            if j in new or not estimate.exists(L(j)):
                values.insert(L(j), gtsam.Point2(*last[j]))
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        stamps.insert((X(k), float(k)))
        for j in set(observed):
            stamps.insert((L(j), float(k)))
        graph.push_back(factors)
        start = time.perf_counter()
        smoother.update(factors, values, stamps)
        estimate = smoother.calculateEstimate()
        times.append(time.perf_counter() - start)
        for j in observed:
            last[j] = tuple(estimate.atPoint2(L(j)))
    return times, estimate


def with_fallback(problem, make, factorizations):
    """Per-step times with the first factorisation that GTSAM does not reject as
    indeterminate, and its name."""
    for name in factorizations:
        try:
            times, _ = fixed_lag(problem, make(name))
            return times, name
        except RuntimeError as e:
            if name == factorizations[-1] or "Indeterminate" not in str(e):
                raise
    raise AssertionError("unreachable")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("g2o")
    p.add_argument("--lag", type=int, default=20, help="poses kept (swslam's W)")
    p.add_argument(
        "--methods", default="ifls,bfls", help="comma separated: ifls, bfls, lm"
    )
    p.add_argument("--max-iterations", type=int, default=100)
    p.add_argument("--relative-tolerance", type=float, default=1e-8)
    args = p.parse_args()
    problem = Problem(args.g2o)
    # Keys stamped k are kept while k > latest - lag: `lag` poses, like swslam's W.
    lag = args.lag - 0.5
    out = {"file": args.g2o, "poses": len(problem.steps), "lag": args.lag}
    for method in args.methods.split(","):
        if method == "ifls":
            # ISAM2's default Cholesky first; Victoria Park has steps whose fixed-lag system
            # is too poorly conditioned for it (IndeterminateLinearSystem near a pose), and
            # then QR is what a GTSAM user switches to.
            def ifls(factorization):
                params = gtsam.ISAM2Params()
                params.setFactorization(factorization)
                return gtsam.IncrementalFixedLagSmoother(lag, params)

            times, used = with_fallback(problem, ifls, ["CHOLESKY", "QR"])
        elif method == "bfls":
            # The same fallback: its LM's multifrontal Cholesky, then QR.
            def bfls(solver):
                params = gtsam.LevenbergMarquardtParams()
                params.setLinearSolverType(solver)
                return gtsam.BatchFixedLagSmoother(lag, params)

            times, used = with_fallback(
                problem, bfls, ["MULTIFRONTAL_CHOLESKY", "MULTIFRONTAL_QR"]
            )
        if method in ("ifls", "bfls"):
            out[method] = {"step_seconds": times, "factorization": used}
        elif method == "lm":
            graph, initial = problem.dead_reckoning()
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(args.max_iterations)
            params.setRelativeErrorTol(args.relative_tolerance)
            params.setAbsoluteErrorTol(0.0)
            start = time.perf_counter()
            optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
            result = optimizer.optimize()
            seconds = time.perf_counter() - start
            out[method] = {
                "seconds": seconds,
                "initial_chi2": 2 * graph.error(initial),
                "final_chi2": 2 * graph.error(result),
                "iterations": optimizer.iterations(),
            }
        else:
            sys.exit(f"unknown method {method}")
    json.dump(out, sys.stdout)
    print()


if __name__ == "__main__":
    main()
