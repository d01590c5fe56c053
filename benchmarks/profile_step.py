"""Profile a closed-loop episode of the paper's robot (granularity R+SMPC, N = 20 by default).

    python benchmarks/profile_step.py [--steps 100] [--single-start] [--sampling] [--top 25]

cProfile's table (sorted by own time) and, with ``--sampling``, pyinstrument's call tree; the
step times' median first.  Used for the breakdowns ("Profile first") in CHANGELOG.md.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time

import numpy as np

from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario


def episode(ctrl, scen, steps: int, seed: int = 0) -> list[float]:
    det = scen.models["detailed"]
    x, rng, times = scen.initial_state.copy(), np.random.default_rng(seed), []
    ctrl.reset()
    for k in range(steps):
        t0 = time.perf_counter()
        u, _ = ctrl.step(x, k)
        times.append(time.perf_counter() - t0)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return times


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--method", default="granularity")
    ap.add_argument("--N", type=int, default=20)
    ap.add_argument("--solver", default="piqp")
    ap.add_argument("--single-start", action="store_true")
    ap.add_argument("--sampling", action="store_true")
    ap.add_argument("--top", type=int, default=25)
    a = ap.parse_args()
    scen = load_scenario("robot_paper")
    steps = [a.N] if a.method == "single_rmpc" else [7, a.N - 7]
    ctrl = study_controller(scen, a.method, "paper", steps=steps, solver=a.solver, side_choice=not a.single_start)
    episode(ctrl, scen, 5)  # warm-up (imports, first allocations)
    t = episode(ctrl, scen, a.steps)
    print(f"median step {1e3 * np.median(t):.3f} ms, p99 {1e3 * np.percentile(t, 99):.3f} ms over {a.steps} steps")
    pr = cProfile.Profile()
    pr.enable()
    episode(ctrl, scen, a.steps)
    pr.disable()
    pstats.Stats(pr).sort_stats("tottime").print_stats(a.top)
    if a.sampling:
        from pyinstrument import Profiler

        p = Profiler(interval=0.0002)
        p.start()
        episode(ctrl, scen, a.steps)
        p.stop()
        print(p.output_text(unicode=False, color=False, show_all=False))


if __name__ == "__main__":
    main()
