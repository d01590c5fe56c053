"""Time per QP against the horizon, per back-end: does a QP's cost grow linearly in N?

    python benchmarks/time_per_qp.py [--horizons 40,80,160] [--solvers auto,piqp,daqp] [--steps 40]

For every N and back-end, the three methods' closed loops (the bench's episode, seed 0, single start: every QP
an ordinary one) with the back-end's ``solve`` wrapped to record the CPU time of each QP and whether it was
solved; prints per method and back-end the median CPU time of the solved QPs, the back-end that ``auto``
chose, and the exponent of a least-squares fit of log(median) on log(N) over the horizons.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc.options import Iterations
from granmpc.solvers import QPStatus
from granmpc.study.reproduction.bench import BLAS_THREADS, _steps
from granmpc.study.reproduction.config import METHODS
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario


def per_qp(scen, tt, method: str, N: int, solver: str, steps: int) -> tuple[float, str, int]:
    ctrl = study_controller(scen, method, "paper", tightening=tt, solver=solver, steps=_steps(method, N),
                            iterations=Iterations(side_choice=None))
    backend, times = ctrl.qp.backend, []
    solve = backend.solve

    def timed():
        c0 = time.process_time()
        res = solve()
        if res.status is QPStatus.SOLVED:
            times.append(time.process_time() - c0)
        return res

    backend.solve = timed
    det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(0)
    for k in range(steps):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return float(np.median(times)), str(backend.name), len(times)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizons", default="40,80,160")
    ap.add_argument("--solvers", default="auto,piqp,daqp")
    ap.add_argument("--steps", type=int, default=40)
    a = ap.parse_args(argv)
    scen = load_scenario("robot_paper")
    tt = study_tightening(scen, "paper")
    Ns = [int(n) for n in a.horizons.split(",")]
    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        for solver in a.solvers.split(","):
            for m in METHODS:
                rows = [per_qp(scen, tt, m, N, solver, a.steps) for N in Ns]
                slope = np.polyfit(np.log(Ns), np.log([r[0] for r in rows]), 1)[0] if len(Ns) > 1 else np.nan
                print(f"{solver:<6}{m:<14}" + "  ".join(f"N={N}: {1e3 * r[0]:.3f} ms ({r[1]}, {r[2]} QPs)"
                                                       for N, r in zip(Ns, rows)) + f"  exponent {slope:.2f}",
                      flush=True)


if __name__ == "__main__":
    main()
