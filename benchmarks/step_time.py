"""Median time of one controller step for the robot scenario (granularity vs single-model R+SMPC).

Closed-loop episodes with uniform disturbances on D; the two methods are stepped interleaved
(A B A B ...) on their own trajectories so that drifts of the machine's speed hit both alike.
Usage: python benchmarks/step_time.py [--steps 60] [--episodes 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from granmpc.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--methods", default="granularity,single_rsmpc,single_rmpc")
    args = ap.parse_args()
    scen = load_scenario("robot_paper")
    det = scen.models["detailed"]
    methods = args.methods.split(",")
    times = {m: [] for m in methods}
    iters = {m: [] for m in methods}
    status = {m: {} for m in methods}
    for ep in range(args.episodes):
        ctrls = {m: scen.controller(m) for m in methods}
        xs = {m: scen.initial_state.copy() for m in methods}
        rng = {m: np.random.default_rng(ep) for m in methods}
        for k in range(args.steps):
            for m in methods:
                t0 = time.perf_counter()
                u, info = ctrls[m].step(xs[m], k)
                times[m].append(time.perf_counter() - t0)
                iters[m].append(info.sqp_iterations)
                status[m][info.status] = status[m].get(info.status, 0) + 1
                d = rng[m].uniform(det.disturbance.lower, det.disturbance.upper)
                xs[m] = det.A @ xs[m] + det.B @ u + d
    out = {m: {"median_step_s": float(np.median(times[m])), "p95_step_s": float(np.percentile(times[m], 95)),
               "p99_step_s": float(np.percentile(times[m], 99)), "mean_step_s": float(np.mean(times[m])),
               "mean_sqp_iterations": float(np.mean(iters[m])), "steps": len(times[m]), "status": status[m]}
           for m in methods}
    if "granularity" in out and "single_rsmpc" in out:
        out["ratio_median_granularity_vs_single_rsmpc"] = (out["granularity"]["median_step_s"]
                                                          / out["single_rsmpc"]["median_step_s"])
        out["ratio_mean_granularity_vs_single_rsmpc"] = (out["granularity"]["mean_step_s"]
                                                        / out["single_rsmpc"]["mean_step_s"])
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
