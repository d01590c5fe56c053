"""The ``granmpc`` command.

Sub-commands:

* ``granmpc sets [SCENARIO] [--json] [--epsilon E]`` — the invariant set and the tightened
  constraints the library computes, beside the paper's published values;
* ``granmpc step [SCENARIO] [--method M] [--json]`` — one controller step from the start state.

Bad input gives a one-line message on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from . import __version__
from .errors import ValidationError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="granmpc", description="Combined robust and stochastic MPC for models"
                                " of different granularity (Brüdigam et al., IFAC 2020)")
    p.add_argument("--version", action="version", version=f"granmpc {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sets", help="invariant set Z and tightened constraints vs the paper")
    s.add_argument("scenario", nargs="?", default="robot_paper", help="scenario file or bundled name")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--epsilon", type=float, default=None, help="accuracy of the minimal RPI approximation")
    st = sub.add_parser("step", help="one controller step from the scenario's start state")
    st.add_argument("scenario", nargs="?", default="robot_paper")
    st.add_argument("--method", default="granularity")
    st.add_argument("--json", action="store_true")
    return p


def _cmd_sets(args) -> int:
    from .report_sets import format_report, tightening_report
    from .scenario import load_scenario

    if args.epsilon is not None and not (args.epsilon > 0):
        raise ValidationError(f"--epsilon must be positive; got {args.epsilon}")
    rep = tightening_report(load_scenario(args.scenario), args.epsilon)
    print(json.dumps(rep, indent=2) if args.json else format_report(rep))
    return 0


def _cmd_step(args) -> int:
    from .scenario import load_scenario

    scen = load_scenario(args.scenario)
    ctrl = scen.controller(args.method)
    u, info = ctrl.step(scen.initial_state, 0)
    out = {"method": args.method, "status": info.status, "input": np.round(u, 6).tolist(),
           "nominal_state": None if info.nominal_state is None else np.round(info.nominal_state, 6).tolist(),
           "cost": info.cost, "sqp_iterations": info.sqp_iterations, "qp_iterations": info.qp_iterations,
           "solve_time_s": info.solve_time, "residual": info.residual,
           "n_variables": ctrl.qp.n_variables, "n_constraints": ctrl.qp.n_constraints}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:>15}: {v}")
    return 0 if info.feasible else 1


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"sets": _cmd_sets, "step": _cmd_step}[args.command](args)
    except (ValidationError, OSError) as exc:
        print(f"granmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        print("granmpc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
