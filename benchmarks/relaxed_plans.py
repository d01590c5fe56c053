"""Whether a relaxed plan may be applied (``Iterations(recovery={"relaxed_plans": ...})``): closed loops both ways.

    python benchmarks/relaxed_plans.py [--risks 0.99,0.999,0.9999] [--seeds 5] [--switch 14] [--steps 100]

Granularity and single-model R+SMPC on the paper's robot (paper tightening, N = 20), ``d`` uniform on ``D``: the
study's controller (p = 0.8) runs to step ``--switch`` (mid-pass, beside the moving obstacle), then a controller
made there at a higher risk takes over (a mode switch) until the target or ``--steps``. From the paper's start no
closed loop at these risks ever needs a relaxed plan (it waits behind the obstacle with feasible plans); switched
in mid-pass it may. Per (method, risk, relaxed plans on/off): relaxed steps, fallback steps (stale tail, last
resort), runs that reached the target, steps with a true constraint violated, projected inputs, mean steps run. The
verdict line is computed from these counts.
"""

from __future__ import annotations

import argparse

import numpy as np

from granmpc import FAILED_STATUSES
from granmpc.controller import RELAXED_STATUSES
from granmpc.study.outcomes import violations
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario


def _cell(scen, base, method: str, relaxed: bool, seeds: int, switch: int, steps: int) -> dict:
    c = {"relaxed": 0, "fallback": 0, "reached": 0, "violating": 0, "inputs": 0, "steps": []}
    det = base.models["detailed"]
    stop = scen.stop_at_target(det)
    for seed in range(seeds):
        first = study_controller(base, method, "paper")
        x, rng = base.initial_state.copy(), np.random.default_rng(seed)
        states = [x]
        ctrl = None
        for k in range(steps):
            if k == switch:
                ctrl = study_controller(scen, method, "paper", recovery={"relaxed_plans": relaxed})
            u, info = (ctrl or first).step(x, k)
            if ctrl is not None:
                c["relaxed"] += info.status in RELAXED_STATUSES
                c["fallback"] += info.status in FAILED_STATUSES
                c["inputs"] += bool(info.saturated)
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
            states.append(x)
            if stop(x, k + 1):
                c["reached"] += 1
                break
        viol = violations(np.array(states), scen, method)
        c["violating"] += int(np.any(np.column_stack(list(viol.values())) > 0, axis=1).sum())
        c["steps"].append(len(states) - 1)
    c["steps"] = float(np.mean(c["steps"]))
    return c


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--risks", default="0.99,0.999,0.9999")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--switch", type=int, default=14)
    ap.add_argument("--methods", default="granularity,single_rsmpc")
    a = ap.parse_args()
    robot = load_scenario("robot_paper")
    print(f"{'method':<14}{'p':>8}{'relaxed':>9}{'relaxed st':>11}{'fallback':>9}{'reached':>8}"
          f"{'violating':>10}{'U':>4}{'steps':>9}")
    totals = {True: np.zeros(4), False: np.zeros(4)}
    for method in a.methods.split(","):
        for p in (float(v) for v in a.risks.split(",")):
            scen = robot.with_overrides([("scenario.risk", p)])
            for relaxed in (True, False):
                c = _cell(scen, robot, method, relaxed, a.seeds, a.switch, a.steps)
                totals[relaxed] += [c["fallback"], c["relaxed"], c["violating"], c["reached"]]
                print(f"{method:<14}{p:>8g}{'on' if relaxed else 'off':>9}{c['relaxed']:>11}{c['fallback']:>9}"
                      f"{c['reached']:>8}{c['violating']:>10}{c['inputs']:>4}{c['steps']:>9.1f}")
    on, off = totals[True], totals[False]
    print(f"all cells: relaxed plans on: {on[0]:.0f} fallback steps, {on[1]:.0f} relaxed steps, {on[2]:.0f} steps"
          f" violating a true constraint, {on[3]:.0f} runs reached the target; off: {off[0]:.0f}, {off[1]:.0f},"
          f" {off[2]:.0f}, {off[3]:.0f}")


if __name__ == "__main__":
    main()
