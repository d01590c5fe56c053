"""Where the side choice's time goes, per method: QPs per step, how many are infeasible (solved, or recognised
by the first-step screen without a solve), active-set work.

    python benchmarks/side_choice_effort.py [--horizons 20,40] [--steps 40] [--solver auto]

One closed-loop episode per method and horizon (seed 0, the bench's episode), the back-end's
``solve`` wrapped to count outcomes.  Used for the granularity / single-model ratio in
CHANGELOG.md (2026-12-13): with a condensed QP both methods have the same number of decision variables,
so a difference in time comes from the number of QPs, their outcome and their active-set work.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from granmpc.solvers import QPStatus
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario

METHODS = ("granularity", "single_rsmpc", "single_rmpc")


def effort(scen, method: str, N: int, steps: int, solver: str) -> dict:
    split = [N] if method == "single_rmpc" else [7, N - 7]
    ctrl = study_controller(scen, method, "paper", steps=split, solver=solver)
    backend, log = ctrl.qp.backend, []
    obstacle_rows = ctrl.qp._obstacle_row_ids
    solve = backend.solve

    def counted():
        res = solve()
        log.append((res.status is QPStatus.INFEASIBLE, res.iterations, res.seconds, np.count_nonzero(res.y),
                    np.count_nonzero(res.y[obstacle_rows]) if res.y.size else 0))
        return res

    backend.solve = counted
    screened = [0]
    linearise = ctrl.qp.linearise

    def counted_linearise(points, k):
        handed = linearise(points, k)
        screened[0] += not handed  # certainly infeasible: no QP solved
        return handed

    ctrl.qp.linearise = counted_linearise
    det = scen.models["detailed"]
    x, rng, times, cands = scen.initial_state.copy(), np.random.default_rng(0), [], []
    for k in range(steps):
        t0 = time.perf_counter()
        u, info = ctrl.step(x, k)
        times.append(time.perf_counter() - t0)
        cands.append(info.side_candidates)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    a = np.array(log, dtype=float)
    bad, good = a[a[:, 0] == 1], a[a[:, 0] == 0]
    return {"method": method, "N": N, "backend": str(backend.name), "free_variables": ctrl.qp.free_variables,
            "rows": ctrl.qp.n_constraints, "median_step_ms": 1e3 * float(np.median(times)),
            "candidates_per_step": float(np.mean(cands)), "qps_per_step": len(a) / steps,
            "infeasible_per_step": len(bad) / steps, "screened_per_step": screened[0] / steps,
            "iterations_feasible": float(np.median(good[:, 1])) if len(good) else 0.0,
            "iterations_infeasible": float(np.median(bad[:, 1])) if len(bad) else 0.0,
            "active_rows": float(np.median(good[:, 3])) if len(good) else 0.0,
            "active_obstacle_rows": float(np.median(good[:, 4])) if len(good) else 0.0,
            "solver_ms_per_step": 1e3 * float(a[:, 2].sum()) / steps,
            "infeasible_solver_share": float(bad[:, 2].sum() / a[:, 2].sum()) if len(a) else 0.0}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizons", default="20,40")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--solver", default="auto")
    a = ap.parse_args(argv)
    scen = load_scenario("robot_paper")
    cols = ("method", "N", "backend", "free_variables", "median_step_ms", "candidates_per_step", "qps_per_step",
            "infeasible_per_step", "screened_per_step", "iterations_feasible", "iterations_infeasible", "active_rows",
            "active_obstacle_rows",
            "solver_ms_per_step",
            "infeasible_solver_share")
    print(" | ".join(cols))
    for N in (int(n) for n in a.horizons.split(",")):
        for m in METHODS:
            r = effort(scen, m, N, a.steps, a.solver)
            print(" | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols))


if __name__ == "__main__":
    main()
