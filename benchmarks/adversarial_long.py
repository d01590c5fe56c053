#!/usr/bin/env python3
"""The adversarial closed loops of ``tests/test_adversarial.py``, scaled up (>= 100 000 steps), in parallel.

    python benchmarks/adversarial_long.py [--starts 170] [--steps 60] [--jobs 2] [--side-choice]

The three methods of the paper's robot (the study's ``paper`` tightening, PIQP) under the five vertex
adversaries of ``granmpc.simulate.DisturbanceMode`` (a vertex of D held, a random vertex per step,
bang-bang, the push towards the nearest true constraint, the push of the tube error out of Z), from the
scenario's start and from random starts whose first QP is feasible (seeded).  Counts per method: runs,
steps, steps violating a true constraint (road, |v| <= 3, the ellipse a = b = 1, the box grown by the
robot radius), steps whose applied input leaves |u| <= 3, planned steps whose next real state leaves
x_nom_1 + Z (to 1e-9 beyond the accepted QP accuracy; relaxed plans included), fallback steps, relaxed steps.
Run from the project root.
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from granmpc.settings import BACKOFF, RESIDUAL_TOLERANCE
from granmpc.simulate import DisturbanceMode, simulate, true_violations
from granmpc.study.reproduction.paper import feasible_starts, study_controller
from granmpc.study.scenario import load_scenario

METHODS = ("granularity", "single_rsmpc", "single_rmpc")
ADVERSARIES = [m for m in DisturbanceMode if m is not DisturbanceMode.UNIFORM]


def _job(args) -> Counter:
    method, mode, count, steps, side_choice = args
    robot = load_scenario("robot_paper")
    ctrl = study_controller(robot, method, "paper", solver="piqp", side_choice=side_choice)
    X = robot.sets["detailed"][0]
    Zp = ctrl.Z.to_polytope()
    c = Counter()
    starts = feasible_starts(robot, ctrl, count, np.random.default_rng([2026, METHODS.index(method)]))
    for seed, x0 in enumerate(starts):
        loop = simulate(ctrl, x0, steps, seed=seed, disturbance=mode, stop=robot.stop_at_target(ctrl.model))
        c["runs"] += 1
        c["steps"] += loop.steps
        v = true_violations(loop.states, ctrl.model, ctrl.obstacles, X)
        c["true constraint"] += int(np.any(np.column_stack(list(v.values())) > 0, axis=1).sum())
        c["inputs outside U"] += int(np.sum(np.any(np.abs(loop.inputs) > 3 + 1e-9, axis=1)))
        for k, plan in enumerate(loop.plans):
            if plan:
                e = loop.states[k + 1] - plan[0].states[1]
                c["tube"] += int(np.any(Zp.H @ e > Zp.h + BACKOFF + RESIDUAL_TOLERANCE + 1e-9))
        c["fallback"] += loop.fallback_steps
        c["relaxed"] += loop.relaxed_steps
        failed = ~np.isin(loop.status, ("optimal", "max_iterations", "stalled", "relaxed"))
        for qs in loop.qp_status[failed]:
            c[f"fallback after QP {qs}"] += 1
    return c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--starts", type=int, default=170, help="starts per (method, adversary), the scenario's first")
    ap.add_argument("--steps", type=int, default=60, help="step limit of a run")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--side-choice", action="store_true", help="controllers with the side choice (default: single)")
    args = ap.parse_args()
    jobs = [(m, a, args.starts, args.steps, args.side_choice) for m in METHODS for a in ADVERSARIES]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = list(pool.map(_job, jobs))
    by = {m: Counter() for m in METHODS}
    for (m, *_), c in zip(jobs, results):
        by[m].update(c)
    keys = ("runs", "steps", "true constraint", "inputs outside U", "tube", "fallback", "relaxed")
    print(f"side choice: {'on' if args.side_choice else 'off'}; {len(ADVERSARIES)} adversaries x {args.starts} starts"
          f" per method; {time.perf_counter() - t0:.0f} s wall on {args.jobs} workers\n")
    print("| method | " + " | ".join(keys) + " |")
    print("|---|" + "---|" * len(keys))
    total = Counter()
    for m in METHODS:
        total.update(by[m])
        print(f"| {m} | " + " | ".join(str(by[m][k]) for k in keys) + " |")
    print("| all | " + " | ".join(str(total[k]) for k in keys) + " |")
    causes = {k: v for k, v in total.items() if k.startswith("fallback after")}
    if causes:
        print("\n" + "; ".join(f"{k}: {v}" for k, v in sorted(causes.items())))


if __name__ == "__main__":
    main()
