"""The iterations' tolerance graded along the horizon against the same tolerance at every step, side by side.

    python benchmarks/graded_tolerance.py [--scenario robot_paper] [--methods granularity,single_rsmpc,single_rmpc]
                                          [--horizons 20,40,80,160] [--rounds 2] [--side-choice] [--json FILE]

Two copies of each controller (the paper's robot with its published tightening, or another bundled scenario with
its own; back-end ``auto``, the bench's ``Ns = 7``): one with ``Iterations(scp_tolerance_steps=20)`` (the positions
of a step ``j`` beyond 20 converged to ``10⁻³ j / 20``), one with the default ``scp_tolerance_steps=None``
(``10⁻³`` at every step).  Rounds of two 40-step closed loops each (the bench's
episodes and noise), the copies' steps interleaved in alternating order, after one warm-up round; BLAS on one thread,
CPU time.  Prints per case the QPs per step (mean, median, p90), the median and mean CPU time per step of both, the
closed-loop cost's relative change, the largest difference of the applied inputs and the steps without a plan.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc.options import Iterations
from granmpc.sides import SideChoice
from granmpc.study.reproduction.bench import BLAS_THREADS, _steps
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario

VARIANTS = {"plain": None, "graded": 20}


def _record() -> dict:
    return {"cpu": [], "qps": [], "inputs": [], "cost": 0.0, "no_plan": 0}


def loops(scen, ctrls: dict, records: dict, steps: int = 40) -> None:
    """Two episodes (seeds 0 and 1) of every controller, their steps interleaved in alternating order."""
    det = next(iter(ctrls.values())).model  # (the robot's "detailed" model; the vehicle's "car")
    cost = next(iter(ctrls.values())).horizon.segments[0].cost
    Q, R, r = cost.Q, cost.R, cost.reference
    names = list(ctrls)
    for seed in (0, 1):
        xs = {n: scen.initial_state.copy() for n in names}
        rngs = {n: np.random.default_rng(seed) for n in names}
        for c in ctrls.values():
            c.reset()
        for k in range(steps):
            for n in (names if k % 2 == 0 else names[::-1]):
                x, rec = xs[n], records[n]
                c0 = time.process_time()
                u, info = ctrls[n].step(x, k)
                rec["cpu"].append(time.process_time() - c0)
                rec["qps"].append(info.scp_iterations)
                rec["inputs"].append(u)
                rec["no_plan"] += not info.feasible
                rec["cost"] += float((x - r) @ Q @ (x - r) + u @ R @ u)
                xs[n] = det.A @ x + det.B @ u + rngs[n].uniform(det.disturbance.lower, det.disturbance.upper)


def controller(scen, tt, method: str, N: int, side_choice: bool, full: int | None):
    its = Iterations(side_choice=SideChoice() if side_choice else None, scp_tolerance_steps=full)
    if tt is None:  # (a scenario of its own: its own tightening)
        return scen.controller(method, _steps(method, N), solver="auto", iterations=its)
    return study_controller(scen, method, "paper", tightening=tt, solver="auto", steps=_steps(method, N),
                            iterations=its)


def case(scen, tt, method: str, N: int, rounds: int, side_choice: bool) -> dict:
    ctrls = {name: controller(scen, tt, method, N, side_choice, full) for name, full in VARIANTS.items()}
    loops(scen, ctrls, {n: _record() for n in ctrls})  # warm-up (compiled kernels, caches)
    records = {n: _record() for n in ctrls}
    for _ in range(rounds):
        loops(scen, ctrls, records)
    p, g = records["plain"], records["graded"]
    du = float(max(np.abs(a - b).max() for a, b in zip(p["inputs"], g["inputs"])))
    row = {"scenario": scen.name, "method": method, "N": N, "side_choice": side_choice, "input_difference": du,
           "cost_change": g["cost"] / p["cost"] - 1.0}
    for name, rec in records.items():
        q, c = np.array(rec["qps"]), np.array(rec["cpu"])
        row[name] = {"qps_mean": float(q.mean()), "qps_median": float(np.median(q)),
                     "qps_p90": float(np.percentile(q, 90)), "median_cpu_ms": float(np.median(c) * 1e3),
                     "mean_cpu_ms": float(c.mean() * 1e3), "no_plan": rec["no_plan"]}
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="robot_paper", help="a bundled scenario (robot_paper, vehicle_overtaking)")
    ap.add_argument("--methods", default=None, help="comma-separated (default: the scenario's)")
    ap.add_argument("--horizons", default="20,40,80,160")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--side-choice", action="store_true", help="controllers with the side choice (default: single)")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args(argv)
    scen = load_scenario(a.scenario)
    tt = study_tightening(scen, "paper") if a.scenario == "robot_paper" else None
    methods = a.methods.split(",") if a.methods else list(scen.methods)
    rows = []
    print("| method | N | QPs/step mean: plain → graded | median | p90 | median CPU ms | mean CPU ms | cost change |"
          " largest input difference | steps without a plan |\n|---|---|---|---|---|---|---|---|---|---|")
    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        for N in (int(n) for n in a.horizons.split(",")):
            for method in methods:
                r = case(scen, tt, method, N, a.rounds, a.side_choice)
                rows.append(r)
                p, g = r["plain"], r["graded"]
                print(f"| {method} | {N} | {p['qps_mean']:.2f} → {g['qps_mean']:.2f} | {p['qps_median']:.0f} →"
                      f" {g['qps_median']:.0f} | {p['qps_p90']:.1f} → {g['qps_p90']:.1f} | {p['median_cpu_ms']:.2f} →"
                      f" {g['median_cpu_ms']:.2f} | {p['mean_cpu_ms']:.2f} → {g['mean_cpu_ms']:.2f} |"
                      f" {100 * r['cost_change']:+.2g} % | {r['input_difference']:.1e} |"
                      f" {p['no_plan']}, {g['no_plan']} |", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
