"""The iterations' second stop (the last solution already solves the re-linearised QP) on and off, side by side.

    python benchmarks/relinearised_stop.py [--methods granularity,single_rsmpc,single_rmpc] [--horizons 80,160]
                                           [--rounds 3] [--side-choice] [--json FILE]

Two copies of each controller (the paper's robot, back-end ``auto``: PIQP at the default horizons, where the stop is
on by default; DAQP at N <= 40, where this script forces it on), one with ``relinearised_stop`` and one without;
rounds of two 40-step closed loops each (the bench's episodes and noise), the copies' loops interleaved in
alternating order, BLAS on one thread.  Prints per case the
QPs per step, the total and median CPU time per step of both and their ratio (pooled over the rounds, and the range
of the per-round ratios), the QPs per step of the first round's loops in step order, and the largest difference of
the applied inputs (the iterations' tolerance bounds it for one step; a single start's loop may then drift).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from threadpoolctl import threadpool_limits

from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario


def loop(scen, ctrl, seed: int, steps: int = 40):
    det = scen.models["detailed"]
    x, rng, cpu, inputs, qps = scen.initial_state.copy(), np.random.default_rng(seed), [], [], []
    ctrl.reset()
    for k in range(steps):
        c0 = time.process_time()
        u, info = ctrl.step(x, k)
        cpu.append(time.process_time() - c0)
        qps.append(info.scp_iterations)
        inputs.append(u)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return np.array(cpu), np.array(qps), np.array(inputs)


def compare(scen, method: str, N: int, rounds: int, side_choice: bool) -> dict:
    steps = [N] if method == "single_rmpc" else [7, N - 7]
    ctrl = {}
    for on in (True, False):
        ctrl[on] = study_controller(scen, method, "paper", steps=steps, solver="auto", side_choice=side_choice)
        ctrl[on].relinearised_stop = on
    cpu = {True: [], False: []}
    qps, inputs = {}, {}
    for r in range(rounds):
        for seed in (0, 1):
            for on in ((True, False) if (r + seed) % 2 == 0 else (False, True)):
                c, q, u = loop(scen, ctrl[on], seed)
                cpu[on].append(c)
                if r == 0:
                    qps.setdefault(on, []).append(q)
                    inputs.setdefault(on, []).append(u)
    per_round = {on: np.array([c.sum() for c in cpu[on]]).reshape(rounds, 2).sum(1) for on in cpu}
    ratios = per_round[True] / per_round[False]
    allc = {on: np.concatenate(cpu[on]) for on in cpu}
    return {"method": method, "N": N, "side_choice": side_choice,
            "qps_per_step": {str(on): float(np.mean(np.concatenate(qps[on]))) for on in qps},
            "qps_in_step_order": {str(on): [int(v) for v in np.concatenate(qps[on])] for on in qps},
            "total_cpu_ratio": float(per_round[True].sum() / per_round[False].sum()),
            "round_ratios": [float(v) for v in ratios],
            "median_cpu_ms": {str(on): 1e3 * float(np.median(allc[on])) for on in allc},
            "mean_cpu_ms": {str(on): 1e3 * float(allc[on].mean()) for on in allc},
            "max_input_difference": float(np.abs(np.concatenate(inputs[True]) - np.concatenate(inputs[False])).max())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="granularity,single_rsmpc,single_rmpc")
    ap.add_argument("--horizons", default="80,160")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--side-choice", action="store_true")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    a = ap.parse_args()
    scen = load_scenario("robot_paper")
    out = []
    with threadpool_limits(1, user_api="blas"):
        for N in (int(v) for v in a.horizons.split(",")):
            for m in a.methods.split(","):
                r = compare(scen, m, N, a.rounds, a.side_choice)
                out.append(r)
                q, md, mn = r["qps_per_step"], r["median_cpu_ms"], r["mean_cpu_ms"]
                print(f"{m:13s} N = {N:3d}: QPs per step {q['False']:.2f} -> {q['True']:.2f}; CPU total ratio"
                      f" {r['total_cpu_ratio']:.3f} (rounds {min(r['round_ratios']):.3f}-{max(r['round_ratios']):.3f});"
                      f" median {md['False']:.2f} -> {md['True']:.2f} ms, mean {mn['False']:.2f} -> {mn['True']:.2f}"
                      f" ms; largest input difference {r['max_input_difference']:.1e}")
                print("    QPs per step (round 1, off / on):", r["qps_in_step_order"]["False"], "/",
                      r["qps_in_step_order"]["True"])
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"about": "benchmarks/relinearised_stop.py: the stop on (True) and off (False)",
                       "cases": out}, f, indent=1)


if __name__ == "__main__":
    main()
