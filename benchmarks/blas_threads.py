#!/usr/bin/env python3
"""BLAS threads and the timed steps: a loop right after the set-up against one after a pause, and the reference.

    python benchmarks/blas_threads.py [--pause 1.0] [--rounds 2]

*Steps*: the three methods at N = 20 with the side choice (the bench's controllers), set up, then -- after no pause
or after ``--pause`` seconds -- two interleaved 40-step episodes; per step the wall time and the process's CPU time.
Prints the median and p99 of the wall time and how many steps the process spent more than
0.5 ms of CPU beyond the wall time (another of its threads busy beside the step: OpenBLAS's workers spinning
after the set-up's multithreaded products).  Run with the default BLAS threads to see it, with
``OPENBLAS_NUM_THREADS=1`` to see it vanish.

*Reference*: IPOPT on the visited states at N = 20 and 160 (the bench's rule), with the default BLAS threads and
with one (``threadpoolctl``), ``--rounds`` times each, interleaved; prints the median of the successful solves.
Run from the project root (``pip install -e '.[nlp]'``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


class _Quiet:
    def update(self, n):
        pass


def steps(scen, tt, pause: float) -> None:
    import granmpc.study.reproduction.bench as B

    names = [(str(m), "auto") for m in B.METHODS]
    ctrls, _, _ = B._controllers(scen, 20, names, B.TighteningMode.PAPER, tt, 10, side_choice=True)
    time.sleep(pause)
    data, _ = B._episodes(scen, ctrls, 40, 2, None, _Quiet())  # (the bench's interleaved loops)
    w = 1e3 * np.concatenate([d["t"] for d in data.values()])
    p = 1e3 * np.concatenate([d["cpu"] for d in data.values()])
    print(f"pause {pause:.1f} s: wall median {np.median(w):.3f} ms, p99 {np.percentile(w, 99):.2f} ms;"
          f" {int(np.sum(p > w + 0.5))} of {w.size} steps with another thread busy")


def reference(scen, tt, rounds: int) -> None:
    from threadpoolctl import threadpool_limits

    import granmpc.study.reproduction.bench as B

    for N in (20, 160):
        names = [("granularity", "auto")]
        ctrls, _, _ = B._controllers(scen, N, names, B.TighteningMode.PAPER, tt, 10, side_choice=True)
        _, visited = B._episodes(scen, ctrls, 40, 1, names[0], _Quiet())
        for _ in range(rounds):
            for limit in (None, 1):
                if limit:
                    with threadpool_limits(limit, user_api="blas"):
                        row = B._reference_row(scen, N, tt, visited)
                else:
                    row = B._reference_row(scen, N, tt, visited)
                med = row["median_success_step_s"]
                print(f"reference N={N}, BLAS threads {'default' if limit is None else limit}: successful solves"
                      f" {row['successes']}/40" + (f", median {1e3 * med:.1f} ms" if med else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pause", type=float, default=1.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-reference", action="store_true")
    args = ap.parse_args()
    import granmpc.study.reproduction.bench as B
    from granmpc.study.scenario import load_scenario

    scen = load_scenario(B.DEFAULT_SCENARIO)
    tt = B.study_tightening(scen, B.TighteningMode.PAPER)
    for pause in (0.0, args.pause):
        steps(scen, tt, pause)
    if not args.no_reference:
        reference(scen, tt, args.rounds)


if __name__ == "__main__":
    main()
