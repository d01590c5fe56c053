#!/usr/bin/env python3
"""Whether this code's closed loops are bit-identical to an earlier commit's: the bench's episodes of every method,
with the side choice and with a single start, compared input by input.

    python benchmarks/same_loops.py 763d011 [--horizons 20,80] [--steps 40] [--episodes 2]

The earlier commit's ``src/`` is exported with ``git archive`` (as :mod:`compare_commits` does) and both versions
run the bench's interleaved episodes (:func:`granmpc.study.reproduction.bench._episodes`, BLAS on one thread) in
their own processes; each prints, per controller, a SHA-256 of its applied inputs and of its sequential-convex
iteration counts.  A change meant to leave the plans alone (a report, a faster equivalent computation) shows here as
every line equal; the script exits 1 when any differs.  Run from the project root.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from compare_commits import _export, child_env  # noqa: E402

_RUN = r"""
import hashlib, sys
import numpy as np
from threadpoolctl import threadpool_limits
from granmpc.options import Iterations
from granmpc.sides import SideChoice
from granmpc.study.reproduction.bench import _episodes, _steps
from granmpc.study.reproduction.config import METHODS
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario


class Bar:
    def update(self, n):
        pass


horizons, steps, episodes = [int(n) for n in sys.argv[1].split(",")], int(sys.argv[2]), int(sys.argv[3])
scen = load_scenario("robot_paper")
tt = study_tightening(scen, "paper")
with threadpool_limits(1, user_api="blas"):
    for N in horizons:
        ctrls = {(m, s): study_controller(scen, m, "paper", tightening=tt, steps=_steps(m, N),
                                          iterations=Iterations(side_choice=SideChoice() if s else None))
                 for m in METHODS for s in (True, False)}
        data, _ = _episodes(scen, ctrls, steps, episodes, None, Bar())
        for (m, s), d in data.items():
            u = hashlib.sha256(np.asarray(d["u"], dtype=float).tobytes()).hexdigest()[:16]
            it = hashlib.sha256(np.asarray(d["scp"], dtype=np.int64).tobytes()).hexdigest()[:16]
            print(f"N={N} {m} {'side choice' if s else 'single start'}: inputs {u} iterations {it}")
"""


def _loops(src: Path, args) -> list[str]:
    out = subprocess.run([sys.executable, "-c", _RUN, args.horizons, str(args.steps), str(args.episodes)],
                         check=True, env=child_env(src), capture_output=True, text=True).stdout
    return out.splitlines()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rev", help="the earlier commit (e.g. 763d011)")
    p.add_argument("--horizons", default="20,80")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--episodes", type=int, default=2)
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old = _loops(_export(args.rev, Path(tmp)), args)
    new = _loops(Path("src").resolve(), args)
    same = 0
    for a, b in zip(old, new):
        equal = a == b
        same += equal
        was = "" if equal else f"   ({args.rev}: {a.split(': ', 1)[1]})"
        print(("same    " if equal else "DIFFERS ") + b + was)
    print(f"{same} of {len(new)} closed loops bit-identical to {args.rev}")
    return 0 if same == len(new) == len(old) else 1


if __name__ == "__main__":
    sys.exit(main())
