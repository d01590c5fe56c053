"""The shifted working set on and off: DAQP's active-set iterations and the step's CPU time, side by side.

    python benchmarks/shifted_working_set.py [--methods granularity,single_rsmpc,single_rmpc] [--horizons 20,40]
                                             [--rounds 4] [--side-choice]

Two copies of each controller (the paper's robot, back-end DAQP), one whose QP hands DAQP the last plan's working
set shifted one stage (``granmpc.qp.shift``, the default) and one without; rounds of two 40-step closed loops each,
the copies interleaved, BLAS on one thread.  Prints the median and mean CPU time per step, the active-set iterations
of the first round's loops and the largest difference of the applied inputs (the same solutions either way).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario


def loop(scen, ctrl, seed: int, steps: int = 40):
    det = scen.models["detailed"]
    x, rng, cpu, inputs, iterations = scen.initial_state.copy(), np.random.default_rng(seed), [], [], 0
    ctrl.reset()
    for k in range(steps):
        c0 = time.process_time()
        u, info = ctrl.step(x, k)
        cpu.append(time.process_time() - c0)
        iterations += info.qp_iterations
        inputs.append(u)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return np.array(cpu), iterations, np.array(inputs)


def compare(scen, method: str, N: int, rounds: int, side_choice: bool) -> str:
    steps = [N] if method == "single_rmpc" else [7, N - 7]
    ctrl = {on: study_controller(scen, method, "paper", steps=steps, solver="daqp", side_choice=side_choice)
            for on in (True, False)}
    ctrl[False].qp._row_shift = None  # the copy without the shifted working set (the QP hands DAQP nothing)
    runs = {True: [], False: []}
    for _ in range(rounds):
        for on in (True, False):
            runs[on] += [loop(scen, ctrl[on], seed) for seed in (0, 1)]
    cpu = {on: 1e3 * np.concatenate([r[0] for r in runs[on]]) for on in runs}
    its = {on: sum(r[1] for r in runs[on][:2]) for on in runs}
    du = max(np.abs(a[2] - b[2]).max() for a, b in zip(runs[True][:2], runs[False][:2]))
    off, on = np.median(cpu[False]), np.median(cpu[True])
    return (f"{method:13s} N = {N:3d}: median step {off:.3f} -> {on:.3f} ms ({on / off:.2f}), mean"
            f" {cpu[False].mean():.3f} -> {cpu[True].mean():.3f} ms; active-set iterations {its[False]} -> {its[True]};"
            f" largest input difference {du:.1e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="granularity,single_rsmpc,single_rmpc")
    ap.add_argument("--horizons", default="20,40")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--side-choice", action="store_true", help="with the side choice (default: a single start)")
    a = ap.parse_args()
    scen = load_scenario("robot_paper")
    print("without -> with the shifted working set (CPU time per step)")
    with threadpool_limits(1, user_api="blas"):
        for N in (int(n) for n in a.horizons.split(",")):
            for method in a.methods.split(","):
                print(compare(scen, method, N, a.rounds, a.side_choice), flush=True)


if __name__ == "__main__":
    main()
