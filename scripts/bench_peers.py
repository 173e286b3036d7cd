#!/usr/bin/env python3
"""swslam and GTSAM on the same problems, side by side in one run: one table of ratios.

Run through scripts/bench_peers.sh (it makes the venv with scripts/requirements-peers.txt and
builds swslam). Each comparison is measured `--repeats` times, swslam and GTSAM alternating,
and each figure is the median over the repeats of the per-step median (p99 likewise), so a
load change on the machine hits both sides alike.
"""

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
SEED = "experiments/seed.toml"
VP = "experiments/victoria_park.toml"
# One back-end LM iteration per step, and the same undamped with its covariances from that
# iteration (the real-time setting): both experiment files define them.
BUDGET = "window_prior_it1"
REALTIME = "window_prior_rt"


def run(cmd):
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr}")
    return done.stdout


def quantile(values, q):
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def swslam_steps(exe, experiment, variant, tmp, extra=()):
    csv = os.path.join(tmp, "steps.csv")
    run([exe, "bench", experiment, "--variant", variant, "--csv", csv, "--force", *extra])
    with open(csv) as f:
        next(f)
        return [float(line.split(",")[3]) for line in f if line.strip()]


def swslam_solve(exe, args):
    out = run([exe, "solve", *args])
    m = re.search(r"final chi2 ([0-9.e+-]+)\s+iterations (\d+)\s+time ([0-9.]+) s", out)
    if not m:
        sys.exit(f"unexpected solve output: {out}")
    return {"final_chi2": float(m[1]), "iterations": int(m[2]), "seconds": float(m[3])}


def gtsam(g2o, methods):
    out = run([sys.executable, os.path.join(HERE, "bench_gtsam.py"), g2o, "--methods", methods])
    return json.loads(out)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--swslam", required=True)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    exe = os.path.abspath(args.swslam)
    medians = {}  # row -> side -> list of (median, p99)

    def add(row, side, steps):
        medians.setdefault(row, {}).setdefault(side, []).append(
            (statistics.median(steps), quantile(steps, 0.99))
        )

    solves = {"swslam": [], "swslam_grown": [], "gtsam": []}
    used = {}  # (row, side) -> the factorisation GTSAM ran with
    with tempfile.TemporaryDirectory() as tmp:
        graphs = {}
        for name, experiment in [("seed", SEED), ("vp", VP)]:
            out = os.path.join(tmp, name)
            run([exe, "export", experiment, "--format", "g2o", "--out", out, "--force"])
            (g2o,) = [f for f in os.listdir(out) if f.endswith(".g2o")]
            graphs[name] = os.path.join(out, g2o)
        for r in range(args.repeats):
            print(f"repeat {r + 1}/{args.repeats}", file=sys.stderr)
            add("seed window", "swslam", swslam_steps(exe, SEED, "window_prior", tmp))
            add("seed window", BUDGET, swslam_steps(exe, SEED, BUDGET, tmp))
            add("seed window", REALTIME, swslam_steps(exe, SEED, REALTIME, tmp))
            add("seed front-end", "swslam", swslam_steps(exe, SEED, "frontend_only", tmp))
            g = gtsam(graphs["seed"], "ifls,bfls")
            for side in ("ifls", "bfls"):
                add("seed window", side, g[side]["step_seconds"])
                used[("seed window", side)] = g[side]["factorization"]
            add("vp window", "swslam", swslam_steps(exe, VP, "window_prior", tmp))
            add("vp window", BUDGET, swslam_steps(exe, VP, BUDGET, tmp))
            add("vp window", REALTIME, swslam_steps(exe, VP, REALTIME, tmp))
            add("vp map window", "swslam", swslam_steps(exe, VP, "window_map", tmp))
            g = gtsam(graphs["vp"], "ifls,bfls,lm")
            for side in ("ifls", "bfls"):
                add("vp window", side, g[side]["step_seconds"])
                used[("vp window", side)] = g[side]["factorization"]
            solves["gtsam"].append(g["lm"])
            solves["swslam"].append(swslam_solve(exe, [VP]))
            solves["swslam_grown"].append(swslam_solve(exe, [VP, "--chunk", "500"]))

    def fig(row, side):
        values = medians[row][side]
        return (
            statistics.median(v[0] for v in values) * 1e6,
            statistics.median(v[1] for v in values) * 1e6,
        )

    def solve(side):
        runs = solves[side]
        return statistics.median(s["seconds"] for s in runs), runs[0]["final_chi2"]

    print(f"## swslam against GTSAM 4.3 (median of {args.repeats} repeats; µs per step, p99 in brackets)\n")
    print("| problem | swslam | GTSAM | GTSAM / swslam |")
    print("|---|---|---|---|")
    # ISAM2's update makes one relinearisation and one linear solve per step: the
    # one-iteration window is its like-for-like counterpart.
    rows = [
        ("seed.toml, window W = 20", "seed window", "swslam", "window_prior", "IncrementalFixedLagSmoother(20)", "ifls"),
        ("seed.toml, window W = 20", "seed window", BUDGET, BUDGET, "IncrementalFixedLagSmoother(20)", "ifls"),
        ("seed.toml, window W = 20", "seed window", REALTIME, REALTIME, "IncrementalFixedLagSmoother(20)", "ifls"),
        ("seed.toml, window W = 20", "seed window", "swslam", "window_prior", "BatchFixedLagSmoother(20)", "bfls"),
        ("Victoria Park, window W = 20", "vp window", "swslam", "window_prior", "IncrementalFixedLagSmoother(20)", "ifls"),
        ("Victoria Park, window W = 20", "vp window", BUDGET, BUDGET, "IncrementalFixedLagSmoother(20)", "ifls"),
        ("Victoria Park, window W = 20", "vp window", REALTIME, REALTIME, "IncrementalFixedLagSmoother(20)", "ifls"),
        ("Victoria Park, window W = 20", "vp window", "swslam", "window_prior", "BatchFixedLagSmoother(20)", "bfls"),
    ]
    for label, row, side, variant, peer, peer_side in rows:
        s, s99 = fig(row, side)
        g, g99 = fig(row, peer_side)
        f = used[(row, peer_side)].lower().replace("multifrontal_", "")
        print(
            f"| {label} | {variant} {s:.0f} ({s99:.0f}) "
            f"| {peer}, {f} {g:.0f} ({g99:.0f}) | {g / s:.2f} |"
        )
    s, s99 = fig("seed front-end", "swslam")
    print(f"| seed.toml, front-end alone | frontend_only {s:.1f} ({s99:.1f}) | — | — |")
    s, s99 = fig("vp map window", "swslam")
    print(f"| Victoria Park, map-keeping window | window_map {s:.0f} ({s99:.0f}) | — | — |")
    t, chi2 = solve("swslam")
    tg, chi2g = solve("gtsam")
    tc, chi2c = solve("swslam_grown")
    print(
        f"| Victoria Park batch, one LM from dead reckoning | {t:.2f} s, χ² {chi2:.0f} "
        f"| LevenbergMarquardtOptimizer {tg:.2f} s, χ² {chi2g:.0f} | {tg / t:.2f} |"
    )
    print(f"| Victoria Park batch, grown 500 poses at a time | {tc:.2f} s, χ² {chi2c:.1f} | — | — |")


if __name__ == "__main__":
    main()
