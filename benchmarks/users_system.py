"""A user's system beside the robot: the planar quadrotor of tests/data/quadrotor.toml (written from the scenario
format, the tube set left to the default) against the paper's robot, closed loops interleaved round by round.

    python benchmarks/users_system.py [--rounds 3] [--seed 0]

Each round runs one closed loop of each (granularity R+SMPC, the scenarios' own defaults, BLAS on one thread;
the robot for 40 steps, the quadrotor until it reaches its target or its ``max_steps``) and prints both median
step times, their ratio, the QPs per step, the fallback and relaxed steps and whether the quadrotor reached its
target; the last line gives the median over the rounds of each round's ratio.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc.simulate import simulate
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario

QUADROTOR = Path(__file__).resolve().parents[1] / "tests" / "data" / "quadrotor.toml"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    robot, quad = load_scenario("robot_paper"), load_scenario(QUADROTOR)
    target, radius = np.asarray(quad.target), quad.target_radius
    ratios = []
    with threadpool_limits(limits=1, user_api="blas"):
        for r in range(a.rounds):
            rc, qc = study_controller(robot, "granularity", "paper"), quad.controller("granularity")
            rl = simulate(rc, robot.initial_state, 40, seed=a.seed)
            ql = simulate(qc, quad.initial_state, quad.max_steps, seed=a.seed,
                          stop=lambda x, k: np.hypot(x[0] - target[0], x[2] - target[1]) <= radius)
            tr, tq = float(np.median(rl.solve_time)), float(np.median(ql.solve_time))
            ratios.append(tq / tr)
            print(f"round {r}: robot {1e3 * tr:.3f} ms ({np.mean(rl.scp_iterations):.2f} QPs/step), quadrotor"
                  f" {1e3 * tq:.3f} ms ({np.mean(ql.scp_iterations):.2f} QPs/step, {qc.qp.n_variables} variables,"
                  f" {qc.qp.backend.name}), ratio {tq / tr:.2f}; quadrotor: {len(ql.solve_time)} steps, target"
                  f" {'reached' if ql.stopped else 'NOT reached'}, fallback {ql.fallback_steps}, relaxed"
                  f" {ql.relaxed_steps}", flush=True)
    print(f"median ratio quadrotor / robot over {a.rounds} rounds: {np.median(ratios):.2f}")


if __name__ == "__main__":
    main()
