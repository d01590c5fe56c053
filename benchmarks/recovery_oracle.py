"""How cheap the side choice could be with a perfect guide to its recoveries: a bound measured on its own steps.

    python benchmarks/recovery_oracle.py [--horizons 20,40,80,160] [--steps 40] [--episodes 2] [--json F]

The side choice's price (``benchmarks/side_choice_price.py``, "same steps") is each step against its own start.
Most of it is the fresh first step's recoveries of side-choice starts (:mod:`granmpc.recovery`).  This script runs
the bench's closed-loop episodes (the paper's robot, each episode from a fresh controller, BLAS on one thread) with
the side choice, and records, at every step, each candidate start's recovery run: its CPU time, its QPs, and whether
it gave the plan the step returned.  An oracle that knew beforehand which recovery gives the chosen plan would run
only that one and skip the others.  The script reports, per method and ``N``:

* the side choice's price as measured (whole step / own start, mean CPU time and QPs);
* the same price without the recoveries that did not give the chosen plan. This is a lower bound for any rule
  that prunes recoveries and still finds every plan the side choice finds now;
* the share of the fresh steps' CPU time those recoveries take.

The oracle is measurement only.  It reads the controller's recoveries through a wrapper of
``Controller._recover_from``; the library has no such mode.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc import controller as _controller
from granmpc.options import Iterations
from granmpc.sides import SideChoice
from granmpc.study.reproduction.bench import BLAS_THREADS, _steps
from granmpc.study.reproduction.config import METHODS
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario

_runs: list[dict] = []  # the side-choice starts of the step in progress: their recoveries and ordinary runs
_recover, _start = _controller.Controller._recover_from, _controller.Controller._run_start


def _recording(self, x0, k, points, candidate=False, known=None, incumbent=None):
    c0 = time.process_time()
    r = _recover(self, x0, k, points, candidate, known, incumbent)
    if candidate:
        _runs.append(_run(r, time.process_time() - c0, "recovered side"))
    return r


def _recording_start(self, x0, k, pts, warm, known, incumbent):
    c0 = time.process_time()
    r, screened_in = _start(self, x0, k, pts, warm, known, incumbent)
    _runs.append(_run(r, time.process_time() - c0, "side"))
    return r, screened_in


def _run(r, cpu: float, kind: str) -> dict:
    return {"cpu": cpu, "qps": r.scp_iterations, "result": r, "kind": kind,
            "plan": r.solution is not None and not r.joined and not r.screened_out}


def _chosen(ctrl, info) -> dict | None:
    """The first side-choice run of this step that gave the plan it returned (``None``: the own start's plan)."""
    if str(info.chosen_start) not in ("side", "recovered side") or ctrl.solution is None:
        return None
    cost = ctrl.qp.objective(ctrl.solution)
    return next((r for r in _runs if r["kind"] == str(info.chosen_start) and r["plan"] and
                 abs(ctrl.qp.objective(r["result"].solution) - cost) <= 1e-9 * max(1.0, abs(cost))), None)


def _bounds(ctrl, info) -> tuple[float, int, float, int]:
    """CPU seconds and QPs the two oracles skip in this step: (1) the candidate recoveries that did not give the
    chosen plan; (2) every side-choice run's QPs after its first, except the run that gave the chosen plan."""
    chosen = _chosen(ctrl, info)
    rec = [r for r in _runs if r["kind"] == "recovered side" and r is not chosen]
    w1_cpu, w1_qps = sum(r["cpu"] for r in rec), sum(r["qps"] for r in rec)
    rest = [r for r in _runs if r is not chosen and r["qps"] > 1]
    w2_cpu = sum(r["cpu"] * (1 - 1 / r["qps"]) for r in rest)  # (its first QP at the run's mean QP time)
    return w1_cpu, w1_qps, w2_cpu, sum(r["qps"] - 1 for r in rest)


def _loop(scen, ctrl, steps: int, episodes: int) -> dict:
    det = scen.models["detailed"]
    rows = {k: [] for k in ("cpu", "qps", "side_cpu", "side_qps", "waste_cpu", "waste_qps", "one_cpu", "one_qps",
                            "first")}
    for ep in range(episodes):
        x, rng = scen.initial_state.copy(), np.random.default_rng(ep)
        ctrl.reset()
        for k in range(steps):
            _runs.clear()
            c0 = time.process_time()
            u, info = ctrl.step(x, k)
            cpu = time.process_time() - c0
            w_cpu, w_qps, one_cpu, one_qps = _bounds(ctrl, info)
            for key, v in (("cpu", cpu), ("qps", info.scp_iterations), ("side_cpu", info.side_cpu_time),
                           ("side_qps", info.side_scp_iterations), ("waste_cpu", w_cpu), ("waste_qps", w_qps),
                           ("one_cpu", one_cpu), ("one_qps", one_qps), ("first", k == 0)):
                rows[key].append(v)
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return {k: np.asarray(v, dtype=float) for k, v in rows.items()}


def _row(method: str, N: int, d: dict) -> dict:
    own_cpu, own_qps = d["cpu"] - d["side_cpu"], d["qps"] - d["side_qps"]
    first = d["first"].astype(bool)
    return {"method": method, "N": N,
            "ratio_cpu_mean": d["cpu"].mean() / own_cpu.mean(),
            "oracle_ratio_cpu_mean": (d["cpu"] - d["waste_cpu"]).mean() / own_cpu.mean(),
            "ratio_qps_mean": d["qps"].mean() / own_qps.mean(),
            "oracle_ratio_qps_mean": (d["qps"] - d["waste_qps"]).mean() / own_qps.mean(),
            "one_qp_ratio_cpu_mean": (d["cpu"] - d["one_cpu"]).mean() / own_cpu.mean(),
            "one_qp_ratio_qps_mean": (d["qps"] - d["one_qps"]).mean() / own_qps.mean(),
            "fresh_step_cpu_ms": 1e3 * d["cpu"][first].mean(),
            "fresh_step_waste_share": d["waste_cpu"][first].sum() / d["cpu"][first].sum(),
            "waste_share_of_side_cpu": d["waste_cpu"].sum() / max(d["side_cpu"].sum(), 1e-12)}


def _measure(a) -> list[dict]:
    scen = load_scenario("robot_paper")
    tt = study_tightening(scen, "paper")
    rows = []
    print(f"{'method':<14}{'N':>4}  CPU ratio mean: measured oracle one-QP | QPs ratio mean: measured oracle"
          f" one-QP | fresh step ms, share the oracle skips")
    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        for N in (int(n) for n in a.horizons.split(",")):
            for m in METHODS:
                ctrl = study_controller(scen, m, "paper", tightening=tt, steps=_steps(m, N),
                                        iterations=Iterations(side_choice=SideChoice()))
                r = _row(str(m), N, _loop(scen, ctrl, a.steps, a.episodes))
                rows.append(r)
                print(f"{r['method']:<14}{N:>4}  {r['ratio_cpu_mean']:24.2f} {r['oracle_ratio_cpu_mean']:6.2f}"
                      f" {r['one_qp_ratio_cpu_mean']:6.2f} | {r['ratio_qps_mean']:24.2f}"
                      f" {r['oracle_ratio_qps_mean']:6.2f} {r['one_qp_ratio_qps_mean']:6.2f} |"
                      f" {r['fresh_step_cpu_ms']:8.1f}  {100 * r['fresh_step_waste_share']:4.0f} %", flush=True)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", default="20,40,80,160")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    a = ap.parse_args(argv)
    _controller.Controller._recover_from, _controller.Controller._run_start = _recording, _recording_start
    try:
        rows = _measure(a)
    finally:  # (the controller's own methods back, for a caller that goes on in this process)
        _controller.Controller._recover_from, _controller.Controller._run_start = _recover, _start
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
