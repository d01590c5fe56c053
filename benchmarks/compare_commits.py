#!/usr/bin/env python3
"""``granmpc bench`` of an earlier commit beside the working tree's, in one command, on one machine.

    python benchmarks/compare_commits.py 289e61b [--horizons 20,40] [--steps 40] [--episodes 2] [--rounds 2]
                                         [--single-start] [--cpu]

The earlier commit's ``src/`` is exported with ``git archive`` into a temporary folder and its own
``granmpc bench`` runs from there (``PYTHONPATH``), alternating with the current code round by round
(old, new, new, old, ...) so that a drift of the machine's speed hits both alike.  Prints the median
step time per (method, N, solver) of both — the median over the rounds of each round's median — and
their ratio; where the current code reports it, also the median of its steps that did not run the recovery phase
(``median_unrecovered_step_s``: the steps whose work both versions share) and its ratio to the old median, and the
median and p99 of the recovery steps; ``--out`` writes the JSON.  Run from the project root.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from io import BytesIO
from pathlib import Path

import numpy as np


def _export(rev: str, dest: Path) -> Path:
    data = subprocess.run(["git", "archive", rev, "src"], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    return dest / "src"


def child_env(src: Path) -> dict:
    """The environment of a child process that imports granmpc from ``src``, BLAS and OpenMP on one thread."""
    return {**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


def _bench(src: Path, args, out: Path) -> dict:
    env = child_env(src)
    cmd = [sys.executable, "-m", "granmpc.cli", "bench", "--json", "--quiet", "--no-reference",
           "--horizons", args.horizons, "--steps", str(args.steps), "--episodes", str(args.episodes),
           "--solvers", args.solvers, "--out", str(out)] + (["--single-start"] if args.single_start else [])
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text())


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rev", help="the earlier commit (e.g. 289e61b)")
    p.add_argument("--horizons", default="20,40")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--solvers", default="piqp")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--single-start", action="store_true", help="controllers without the side choice")
    p.add_argument("--cpu", action="store_true", help="compare the CPU-time medians (median_cpu_step_s)")
    p.add_argument("--out", default=None)
    args = p.parse_args()
    field = "median_cpu_step_s" if args.cpu else "median_step_s"
    here = Path("src").resolve()
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        old = _export(args.rev, Path(tmp))
        for r in range(args.rounds):
            order = [("old", old), ("new", here)] if r % 2 == 0 else [("new", here), ("old", old)]
            for label, src in order:
                runs[label].append(_bench(src, args, Path(tmp) / f"{label}{r}.json"))
                print(f"round {r + 1}/{args.rounds}: {label} done", file=sys.stderr)
    rows = []
    for case in runs["new"][0]["cases"]:
        key = (case["method"], case["N"], case["solver"])

        def med(label, key=key):
            return float(np.median([c[field] for res in runs[label] for c in res["cases"]
                                    if (c["method"], c["N"], c["solver"]) == key]))

        def newest(field, key=key):
            vals = [c.get(field) for res in runs["new"] for c in res["cases"]
                    if (c["method"], c["N"], c["solver"]) == key]
            vals = [v for v in vals if v is not None]
            return float(np.median(vals)) if vals else float("nan")

        row = {"method": key[0], "N": key[1], "solver": key[2], "old_median_s": med("old"),
               "new_median_s": med("new"), "ratio_new_over_old": med("new") / med("old"),
               "new_unrecovered_median_s": newest("median_unrecovered_step_s"),
               "new_recovery_median_s": newest("median_recovery_step_s"),
               "new_recovery_p99_s": newest("p99_recovery_step_s"), "recovered_steps": newest("recovered_steps")}
        row["ratio_unrecovered_over_old"] = row["new_unrecovered_median_s"] / row["old_median_s"]
        rows.append(row)
    print(f"{'method':<14}{'N':>5}{'solver':>8}{'old ms':>10}{'new ms':>10}{'new/old':>9}{'new, no recovery':>18}"
          f"{'ratio':>7}{'recovery steps: n, median, p99 ms':>36}")
    for r in rows:
        print(f"{r['method']:<14}{r['N']:>5}{r['solver']:>8}{1e3 * r['old_median_s']:>10.3f}"
              f"{1e3 * r['new_median_s']:>10.3f}{r['ratio_new_over_old']:>9.3f}"
              f"{1e3 * r['new_unrecovered_median_s']:>18.3f}{r['ratio_unrecovered_over_old']:>7.3f}"
              f"{r['recovered_steps']:>14.0f}{1e3 * r['new_recovery_median_s']:>11.2f}"
              f"{1e3 * r['new_recovery_p99_s']:>11.2f}")
    if args.out:
        Path(args.out).write_text(json.dumps({"rev": args.rev, "rounds": args.rounds, "steps": args.steps,
                                              "episodes": args.episodes, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
