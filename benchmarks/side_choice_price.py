"""The price of the side choice: QPs and time per step with the side choice against a single start.

    python benchmarks/side_choice_price.py [--horizons 20,40,80,160] [--steps 40] [--episodes 2] [--json F]

Each horizon's six controllers (three methods, each with the side choice and with a single start) run the
bench's closed-loop episodes interleaved (:func:`granmpc.study.reproduction.bench._episodes`: at every step each
controller steps once on its own trajectory), BLAS on one thread.  Per method and ``N``: QPs per step (mean, p90),
step time (mean, p90; wall and CPU) of both, and their ratios side choice / single start; and the episodes' first
steps (each a fresh controller's): their CPU time with and without the side choice, their share of the side
choice's extra CPU time, and the mean CPU-time ratio over the other steps.  ``same steps``: the side choice's price on
its own closed loop (:func:`granmpc.study.reproduction.bench.side_price`: each step against its own start, what a
single start runs at that state), over all steps and after the first ones.  The side choice weighs
the sides at a fresh start, after a fallback, when the own start did not converge, when an obstacle within reach
was not weighed, and every ``recheck_steps`` steps (:mod:`granmpc.sides`); ``--recheck`` sets that period.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc.options import Iterations
from granmpc.settings import DEFAULT_SOLVER
from granmpc.sides import SideChoice
from granmpc.study.reproduction.bench import BLAS_THREADS, _episodes, _steps, side_price
from granmpc.study.reproduction.config import METHODS
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario


class _Bar:
    def update(self, n):
        pass


def _stats(d: dict) -> dict:
    q, t, c = (np.asarray(d[k], dtype=float) for k in ("scp", "t", "cpu"))
    return {"qps_mean": q.mean(), "qps_p90": float(np.percentile(q, 90)), "time_mean_ms": 1e3 * t.mean(),
            "time_p90_ms": 1e3 * float(np.percentile(t, 90)), "cpu_mean_ms": 1e3 * c.mean(),
            "cpu_p90_ms": 1e3 * float(np.percentile(c, 90)), "fallback_steps": int(np.count_nonzero(
                ~np.asarray(d["planned"], dtype=bool)))}


def price(N: int, steps: int, episodes: int, recheck: int | None, solver: str = DEFAULT_SOLVER) -> list[dict]:
    scen = load_scenario("robot_paper")
    tt = study_tightening(scen, "paper")
    sc = SideChoice() if recheck is None else SideChoice(recheck_steps=recheck)
    ctrls = {(m, side): study_controller(scen, m, "paper", tightening=tt, solver=solver, steps=_steps(m, N),
                                         iterations=Iterations(side_choice=sc if side else None))
             for m in METHODS for side in (True, False)}
    data, _ = _episodes(scen, ctrls, steps, episodes, None, _Bar())
    rows = []
    for m in METHODS:
        a, b = _stats(data[(m, True)]), _stats(data[(m, False)])
        rows.append({"method": m, "N": N, "side_choice": a, "single_start": b,
                     **{f"ratio_{k}": a[k] / b[k] for k in ("qps_mean", "qps_p90", "time_mean_ms", "time_p90_ms",
                                                             "cpu_mean_ms", "cpu_p90_ms")},
                     **_first_steps(data[(m, True)]["cpu"], data[(m, False)]["cpu"], steps),
                     "same_steps": side_price(data[(m, True)]),
                     "same_steps_after_first": side_price(_after_first(data[(m, True)], steps))})
    return rows


def _first(n: int, steps: int) -> np.ndarray:
    """Which of ``n`` interleaved-episode steps are an episode's first (a fresh controller's)."""
    first = np.zeros(n, dtype=bool)
    first[::steps] = True
    return first


def _after_first(d: dict, steps: int) -> dict:
    """``d``'s per-step lists without each episode's first step."""
    keep = ~_first(len(d["scp"]), steps)
    return {k: np.asarray(d[k], dtype=float)[keep] for k in ("scp", "cpu", "t", "side_scp", "side_cpu", "side_t")}


def _first_steps(side, single, steps: int) -> dict:
    """How much of the side choice's extra CPU time the episodes' first steps (fresh controllers) carry, and the
    mean CPU-time ratio over the other steps."""
    a, b = np.asarray(side, dtype=float), np.asarray(single, dtype=float)
    first = _first(a.size, steps)
    extra = float((a - b).sum())
    return {"first_step_share_of_extra": float((a - b)[first].sum()) / extra if extra > 0 else float("nan"),
            "ratio_cpu_mean_after_first": float(a[~first].mean() / b[~first].mean()),
            "first_step_cpu_ms": 1e3 * float(a[first].mean()), "first_step_cpu_ms_single": 1e3 * float(b[first].mean())}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--horizons", default="20,40,80,160")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--recheck", type=int, default=None, help="the side choice's recheck_steps (default: its own)")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = ap.parse_args(argv)
    rows = []
    print(f"{'method':<14}{'N':>4}  QPs/step side (p90) single (p90) ratio mean p90 | time ms side (p90) single (p90)"
          f" ratio mean p90 | CPU ratio mean p90 | fallback | the episodes' first steps (fresh controllers)")
    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        for N in (int(n) for n in a.horizons.split(",")):
            for r in price(N, a.steps, a.episodes, a.recheck):
                rows.append(r)
                s, o = r["side_choice"], r["single_start"]
                print(f"{r['method']:<14}{N:>4}  {s['qps_mean']:5.2f} ({s['qps_p90']:4.1f}) {o['qps_mean']:5.2f}"
                      f" ({o['qps_p90']:4.1f}) {r['ratio_qps_mean']:5.2f} {r['ratio_qps_p90']:5.2f} |"
                      f" {s['time_mean_ms']:6.2f} ({s['time_p90_ms']:6.2f}) {o['time_mean_ms']:6.2f}"
                      f" ({o['time_p90_ms']:6.2f}) {r['ratio_time_mean_ms']:5.2f} {r['ratio_time_p90_ms']:5.2f} |"
                      f" {r['ratio_cpu_mean_ms']:5.2f} {r['ratio_cpu_p90_ms']:5.2f} |"
                      f" {s['fallback_steps']} {o['fallback_steps']} | first steps {r['first_step_cpu_ms']:.1f} /"
                      f" {r['first_step_cpu_ms_single']:.1f} ms, {100 * r['first_step_share_of_extra']:.0f} % of the"
                      f" extra; CPU ratio after them {r['ratio_cpu_mean_after_first']:.2f}", flush=True)
                q, q1 = r["same_steps"], r["same_steps_after_first"]
                print(f"{'':<18}same steps (whole / own start): QPs {q['ratio_qps_mean']:.2f} /"
                      f" {q['ratio_qps_p90']:.2f},"
                      f" CPU {q['ratio_cpu_mean']:.2f} / {q['ratio_cpu_p90']:.2f} (mean / p90); after the first steps:"
                      f" QPs {q1['ratio_qps_mean']:.2f} / {q1['ratio_qps_p90']:.2f},"
                      f" CPU {q1['ratio_cpu_mean']:.2f} / {q1['ratio_cpu_p90']:.2f}", flush=True)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
