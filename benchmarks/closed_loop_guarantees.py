#!/usr/bin/env python3
"""Closed loops of the robot's granularity controller at several risks: what the real system does.

    python benchmarks/closed_loop_guarantees.py [--seeds 10] [--adversary-seeds 3] [--steps 100]

The chance constraints of the stochastic segment are open-loop predictions (docs/guarantees.md); the
real system of the paper has a bounded disturbance ``d in D`` and is held by the robust tube of the
first segment.  This script counts, per risk ``p`` (0.8, 0.9, 0.99) and disturbance mode (uniform on
``D``, seeds ``0 .. seeds - 1``; each adversary of ``granmpc.simulate.DisturbanceMode``, seeds
``0 .. adversary-seeds - 1``), from the paper's start: runs, steps, steps whose real state violates a
true constraint (road ``-0.5 <= p_y <= 2.5``, ``|v| <= 3``, ellipse ``a = b = 1``, box grown by the
robot radius), applied inputs outside ``|u| <= 3``, fallback steps (no feasible plan: the paper's
missing recursive feasibility) and runs that reached the target.  The controller is the study's
(``paper`` tightening, PIQP) with the horizon's risk replaced.  Run from the project root.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from granmpc import Controller
from granmpc.options import controller_keywords
from granmpc.simulate import DisturbanceMode, simulate, true_violations
from granmpc.study.reproduction.paper import study_tightening
from granmpc.study.scenario import load_scenario

RISKS = (0.8, 0.9, 0.99)


def controller(robot, p: float) -> Controller:
    h = dataclasses.replace(robot.horizon("granularity"), risk=p)
    return Controller(h, robot.obstacles, tightening={0: study_tightening(robot, "paper")}, solver="piqp",
                      **controller_keywords(robot.tightening))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds of the uniform disturbance")
    ap.add_argument("--adversary-seeds", type=int, default=3, help="seeds of each adversary")
    ap.add_argument("--steps", type=int, default=100, help="step limit of a run")
    args = ap.parse_args()
    robot = load_scenario("robot_paper")
    X = robot.sets["detailed"][0]
    print("| p | disturbance | runs | steps | steps violating a true constraint | inputs outside U |"
          " fallback steps | relaxed steps | reached the target |")
    print("|---|---|---|---|---|---|---|---|---|")
    for p in RISKS:
        ctrl = controller(robot, p)
        stop = robot.stop_at_target(ctrl.model)
        for mode in DisturbanceMode:
            seeds = range(args.seeds if mode is DisturbanceMode.UNIFORM else args.adversary_seeds)
            runs = steps = bad = u_out = fallback = relaxed = reached = 0
            for seed in seeds:
                loop = simulate(ctrl, robot.initial_state, args.steps, seed=seed, disturbance=mode, stop=stop)
                v = true_violations(loop.states, ctrl.model, ctrl.obstacles, X)
                runs += 1
                steps += loop.steps
                bad += int(np.any(np.column_stack(list(v.values())) > 0, axis=1).sum())
                u_out += int(np.any(np.abs(loop.inputs) > 3 + 1e-9, axis=1).sum())
                fallback += loop.fallback_steps
                relaxed += loop.relaxed_steps
                reached += int(loop.stopped)
            print(f"| {p} | {mode} | {runs} | {steps} | {bad} | {u_out} | {fallback} | {relaxed}"
                  f" | {reached} / {runs} |")


if __name__ == "__main__":
    main()
