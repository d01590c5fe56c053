"""What the default tube set ("auto") chooses, and what it costs against the exact set: set-up and step time.

    python benchmarks/tube_choice.py [--steps 30]

Tube MPC on the generated spring-mass chains of 4, 12 and 20 states (``granmpc.study.reproduction.chain``, one
robust segment,
no obstacles) and the bundled vehicle (granularity R+SMPC) with the tube set left to ``"auto"`` and pinned to
``"exact"`` and to ``"growing"`` (no tube set in the QP), built through the public API with no other option: the
choice and its reason, the set-up time of the
controller (the tube sets computed afresh in a new process per case), the median step time of a closed loop
(seed 0) and its fallback steps.  Each case runs in its own process, so no tube set is reused from a cache.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CASE = r"""
import json, sys, time
import numpy as np
from granmpc import Formulation
from granmpc.simulate import simulate
system, tube, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
t = time.perf_counter()
if system.startswith("chain"):
    from granmpc.study.reproduction.chain import chain_controller, chain_start
    n = int(system[5:])
    ctrl = chain_controller(n, formulation=Formulation(tube_set=tube)) if tube != "auto" else chain_controller(n)
    x0 = chain_start(n)
else:
    from granmpc.study.scenario import load_scenario
    scen = load_scenario("vehicle_overtaking")
    ctrl = scen.controller("granularity", formulation=Formulation(tube_set=tube))
    x0 = scen.initial_state
setup = time.perf_counter() - t
loop = simulate(ctrl, x0, steps, seed=0)
tt = ctrl.qp.tightening[0]
print(json.dumps({"system": system, "tube_set": tube, "choice": tt.choice or tube, "setup_s": setup,
                  "median_ms": 1e3 * float(np.median(loop.solve_time)), "fallback": loop.fallback_steps,
                  "lifting": int(ctrl.qp.layout.lift_cols.size), "variables": int(ctrl.qp.n_variables)}))
"""


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args(argv)
    rows = []
    for system in ("chain4", "chain12", "chain20", "vehicle"):
        for tube in ("auto", "exact", "growing"):
            out = subprocess.run([sys.executable, "-c", CASE, system, tube, str(a.steps)], capture_output=True,
                                 text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            rows.append(r)
            print(f"{system:8s} {tube:6s} set-up {r['setup_s']:6.2f} s  median step {r['median_ms']:8.2f} ms"
                  f"  fallback {r['fallback']}  QP variables {r['variables']} ({r['lifting']} lifting)  {r['choice']}",
                  flush=True)
    for system in ("chain4", "chain12", "chain20", "vehicle"):
        auto, exact, grow = (next(r for r in rows if r["system"] == system and r["tube_set"] == t)
                             for t in ("auto", "exact", "growing"))
        print(f"{system}: auto's median step {auto['median_ms'] / exact['median_ms']:.2f}x the exact set's,"
              f" set-up {auto['setup_s'] / exact['setup_s']:.2f}x; growing's"
              f" {grow['median_ms'] / exact['median_ms']:.2f}x and {grow['setup_s'] / exact['setup_s']:.2f}x")


if __name__ == "__main__":
    main()
