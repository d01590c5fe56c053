"""Does the hand-over remove the trap of a long stochastic segment, and what does it cost?  (Its default, by this.)

    python benchmarks/handover.py [--horizons 20,40,80] [--risks 0.8,0.95] [--seeds 3] [--steps 80]

The robot (granularity R+SMPC, Ns = 7, the paper's published tightening), both coarse noises (the paper's 0.1 I and
the derived one), closed loops with the disturbance on a random vertex of D.  Per cell and per setting (hand-over off
or on, recovery phase on or off): fallback steps (stale tail or last resort), relaxed steps, recovered steps, plans
that strand the next robust segment (no extension on a grid of the tightened input set meets the robust rows of
step k + 1; :func:`granmpc.study.reproduction.handover_check.best_extension`), steps whose hand-over rows could
not be met,
the closed-loop cost (sum of the stage cost of the measured states and inputs) and the median step time.  Every
sentence of the conclusion is computed from these numbers.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from granmpc import Formulation, Iterations
from granmpc.study.reproduction.handover_check import best_extension
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario

STRANDED = 1e-2  # a plan strands the next robust segment when its best extension violates a row by more


def episode(scen, ctrl, steps: int, seed: int) -> dict:
    det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(seed)
    Q, R, ref = np.diag([1.0, 0.1, 1.0, 0.1]), 0.1 * np.eye(2), np.array([19.0, 0, 0, 0])
    out = dict(fallback=0, relaxed=0, recovered=0, stranded=0, unmet=0, cost=0.0, times=[])
    ctrl.reset()
    for k in range(steps):
        t = time.perf_counter()
        u, info = ctrl.step(x, k)
        out["times"].append(time.perf_counter() - t)
        out["fallback"] += info.status.value in ("fallback", "fallback_exhausted", "no_plan")
        out["relaxed"] += info.status.value == "relaxed"
        out["recovered"] += bool(info.recovered)
        out["unmet"] += info.handover_slack > 1e-3
        if info.plan and (info.feasible or info.status.value == "relaxed") and info.plan[0].handover_state is None:
            out["stranded"] += best_extension(scen, info.plan, k) > STRANDED
        elif info.plan and info.plan[0].handover_state is not None:
            out["stranded"] += info.handover_slack > STRANDED
        out["cost"] += float((x - ref) @ Q @ (x - ref) + u @ R @ u)
        x = det.A @ x + det.B @ u + rng.choice([-1.0, 1.0], size=det.nx) * det.disturbance.upper
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", default="20,40,80")
    ap.add_argument("--risks", default="0.8,0.95")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=80)
    a = ap.parse_args(argv)
    base = load_scenario("robot_paper")
    settings = [("off", False, True), ("on", True, True), ("off, no recovery", False, False),
                ("on, no recovery", True, False)]
    totals = {name: dict(fallback=0, relaxed=0, recovered=0, stranded=0, unmet=0, cost=0.0, times=[])
              for name, _, _ in settings}
    print(f"{'N':>3} {'p':>5} {'noise':>7} {'hand-over':>17} {'fallback':>8} {'relaxed':>7} {'recovered':>9}"
          f" {'stranded':>8} {'unmet':>5} {'cost':>9} {'median ms':>9}")
    for N in (int(v) for v in a.horizons.split(",")):
        for p in (float(v) for v in a.risks.split(",")):
            for noise in ("paper", "derived"):
                over = [("scenario.risk", p)] + ([("models.coarse.noise_cov", "derived")] if noise == "derived" else [])
                scen = base.with_overrides(over)
                for name, hand, rec in settings:
                    its = Iterations() if rec else Iterations(recovery=False)
                    ctrl = study_controller(scen, "granularity", "paper", steps=[7, N - 7],
                                            formulation=Formulation(handover=hand), iterations=its)
                    cell = dict(fallback=0, relaxed=0, recovered=0, stranded=0, unmet=0, cost=0.0, times=[])
                    for seed in range(a.seeds):
                        r = episode(scen, ctrl, a.steps, seed)
                        for key in cell:
                            cell[key] += r[key]
                    for key in cell:
                        totals[name][key] += cell[key]
                    print(f"{N:>3} {p:>5} {noise:>7} {name:>17} {cell['fallback']:>8} {cell['relaxed']:>7}"
                          f" {cell['recovered']:>9} {cell['stranded']:>8} {cell['unmet']:>5}"
                          f" {cell['cost'] / a.seeds:>9.2f} {1e3 * np.median(cell['times']):>9.3f}", flush=True)
    print()
    for name, t in totals.items():
        print(f"all cells, hand-over {name}: {t['fallback']} fallback, {t['relaxed']} relaxed, {t['recovered']}"
              f" recovered steps, {t['stranded']} stranding plans, {t['unmet']} unmet hand-overs, cost"
              f" {t['cost']:.1f}, median step {1e3 * np.median(t['times']):.3f} ms")
    off, on = totals["off"], totals["on"]
    nof, non = totals["off, no recovery"], totals["on, no recovery"]
    removes = "removes" if non["fallback"] == 0 < nof["fallback"] else "does not remove"
    print(f"Without the recovery phase the hand-over {removes} the trap ({nof['fallback']} fallback steps off,"
          f" {non['fallback']} on); with it, fallback steps {off['fallback']} off and {on['fallback']} on, stranding"
          f" plans {off['stranded']} off and {on['stranded']} on, closed-loop cost"
          f" {100 * (on['cost'] / off['cost'] - 1):+.2f} % and median step time"
          f" {np.median(on['times']) / np.median(off['times']):.2f}x with the hand-over.")


if __name__ == "__main__":
    main()
