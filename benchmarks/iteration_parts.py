"""Micro-timings of one sequential-convex iteration at a recorded state (granularity, N = 20, side choice).

    python benchmarks/iteration_parts.py [--solver auto]

Thirty closed-loop steps from the paper's start (seed 0), then each part of one iteration timed in a
loop: the obstacle rows, the back-end's solve with and without the linearisation, DAQP's own update and
solve, the residual check; then the last-resort QP and the first step of a fresh controller.  Used for the
per-part figures in CHANGELOG.md (``GRANMPC_KERNEL=numpy`` for the NumPy rows).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario


def per_call_us(f, n: int = 2000) -> float:
    f()
    t0 = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t0) / n * 1e6


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--solver", default="auto")
    a = ap.parse_args(argv)
    scen = load_scenario("robot_paper")
    t0 = time.perf_counter()
    first = study_controller(scen, "granularity", "paper", steps=[7, 13], solver=a.solver, side_choice=False)
    t1 = time.perf_counter()
    first.step(scen.initial_state, 0)
    print(f"first controller of the process: set-up {1e3 * (t1 - t0):.1f} ms, first step"
          f" {1e3 * (time.perf_counter() - t1):.2f} ms")
    ctrl = study_controller(scen, "granularity", "paper", steps=[7, 13], solver=a.solver)
    det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(0)
    for k in range(30):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    qp, k = ctrl.qp, 30
    pts = qp.flat_positions(ctrl.solution)
    res = qp.solve()
    rows = {
        "linearise (obstacle rows, handed over)": lambda: qp.linearise(pts, k),
        "linearise + back-end solve": lambda: (qp.linearise(pts, k), qp.backend.solve()),
        "linearise + checked solve (HorizonQP.solve)": lambda: (qp.linearise(pts, k), qp.solve()),
        "residual check": lambda: qp.residual(res.x),
        "objective": lambda: qp.objective(res.x),
        "set_initial_state (the same state again)": lambda: qp.set_initial_state(x),
        "shifted points, per group then flattened": lambda: qp.flatten(qp.shifted_positions(res.x, 1)),
        "shifted points, flat": lambda: qp.shifted_flat_positions(res.x, 1),
        "does an obstacle row bind (obstacles_unbound)": lambda: qp.obstacles_unbound(res.x, res.y, 1e-6, 1e-3),
    }
    be = qp.backend
    if hasattr(be, "model"):  # DAQP: its own update (a changed matrix) and solve
        rows["DAQP update(A, bounds) + solve"] = lambda: (
            be.model.update(A=be._G, bupper=be._hi_out, blower=be._lo_out), be.model.solve())
    for name, f in rows.items():
        print(f"{name:<48} {per_call_us(f):8.1f} us")
    lr = ctrl.last_resort
    print(f"{'last-resort QP':<48} {per_call_us(lambda: lr.solve(x, k), 20) / 1e3:8.2f} ms")
    print(f"{'controller step (side choice)':<48} {per_call_us(lambda: ctrl.step(x, k), 200) / 1e3:8.2f} ms")


if __name__ == "__main__":
    main()
