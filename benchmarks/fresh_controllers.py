"""Fresh controllers at recorded closed-loop states against the multi-start reference NLP.

    python benchmarks/fresh_controllers.py [--off] [--tolerance 0.01] [--horizon N]

At the states of :data:`granmpc.study.reproduction.side_check.FRESH_SEEDS` x
:data:`~granmpc.study.reproduction.side_check.FRESH_STEPS`
(the study controller's own closed loops, three methods, 81 states), a controller is made fresh and asked for one
step; its plan is priced and checked by the reference NLP, against the best IPOPT run over the starts above, below,
behind, two random walks and the held state.  ``--off``: the same with the recovery phase off (the iterations as
they were before it).  ``--horizon N``: the controllers and the reference NLP over ``N`` steps (``Ns = 7`` robust
ones, as ``granmpc bench``; single-model RMPC robust throughout) at the same states, recorded in the study's closed
loops.  Prints the share within the tolerance and every state outside it, computed from the run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from granmpc.study.reproduction.bench import _steps
from granmpc.study.reproduction.side_check import FRESH_SEEDS, check_fresh, fresh_states
from granmpc.study.scenario import load_scenario


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--off", action="store_true", help="the recovery phase off")
    ap.add_argument("--tolerance", type=float, default=0.01)
    ap.add_argument("--horizon", type=int, default=None, help="N of the fresh controllers (default: the study's)")
    a = ap.parse_args()
    robot = load_scenario("robot_paper")
    opts = {"recovery": False} if a.off else {}
    t0 = time.perf_counter()
    rows = []
    for method in ("granularity", "single_rsmpc", "single_rmpc"):
        for seed in FRESH_SEEDS:
            steps = {} if a.horizon is None else {"steps": _steps(method, a.horizon)}
            rows += check_fresh(robot, method, fresh_states(robot, method, seed), seed, **opts, **steps)
    ref = [r for r in rows if np.isfinite(r.best)]
    good = [r for r in ref if r.within <= a.tolerance]
    missing = [r for r in ref if not r.feasible]
    print(f"recovery {'off' if a.off else 'on'}: {len(good)} of {len(ref)} states within {100 * a.tolerance:g} % of"
          f" the best reference start ({100 * len(good) / max(len(ref), 1):.1f} %); {len(missing)} without a plan"
          f" the reference's constraints accept; {len(rows) - len(ref)} states where no reference start converged"
          f" [{time.perf_counter() - t0:.0f} s]")
    statuses: dict[str, int] = {}
    for r in rows:
        statuses[r.status] = statuses.get(r.status, 0) + 1
    print("statuses of the fresh steps: " + ", ".join(f"{k} {v}" for k, v in sorted(statuses.items())))
    starts: dict[str, int] = {}
    for r in rows:
        starts[r.start or "no plan"] = starts.get(r.start or "no plan", 0) + 1
    print("where the fresh plans came from (the step's own start, a side-choice start, one through the recovery"
          " phase): " + ", ".join(f"{k} {v}" for k, v in sorted(starts.items())))
    for r in ref:
        if r.within > a.tolerance:
            print(f"  {r.method:13s} seed {r.seed} k = {r.k:2d}: {r.status:16s} cost {r.cost:9.2f} vs {r.best:9.2f}"
                  f" ({r.best_guess}); " + (f"+{100 * r.within:.2f} %" if np.isfinite(r.within) else
                                            "no plan the reference accepts"))


if __name__ == "__main__":
    main()
