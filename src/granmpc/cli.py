"""The ``granmpc`` command.

Sub-commands:

* ``granmpc sets [SCENARIO] [--json] [--epsilon E]`` — the invariant set and the tightened
  constraints the library computes, beside the paper's published values;
* ``granmpc run [SCENARIO] [--method M] [--seed S] [--steps N] [--out DIR]`` — one closed-loop
  episode of any scenario file: its record, a trajectory figure and an animation;
* ``granmpc validate [SCENARIO] [--json]`` — check a scenario file and print what the method computes
  from it (Z, the tightened sets, the covariance at the switch, the QP sizes) without running;
* ``granmpc step [SCENARIO] [--method M] [--state X] [--k K] [--json]`` — one controller step;
* ``granmpc reproduce [--runs 100] [--out DIR] [--jobs N] [--tightening paper]`` — the paper's
  simulation study (Section 4): Monte Carlo campaign, margin sweep, ``summary.json``, ``report.md``
  and figures; resumes an interrupted study.

Bad input gives a one-line message on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_early(signum, frame) -> None:  # pragma: no cover - exercised by the interrupt tests
    """Ctrl-C before :func:`main` has begun (the command's own start): the one line, no traceback."""
    os.write(2, b"granmpc: interrupted\n")
    os._exit(130)


if os.path.basename(sys.argv[0]) in ("granmpc", "granmpc.exe", "granmpc-script.py") or __name__ == "__main__":
    # the command itself is starting (not a program that imports this module): from here to main()'s own handling
    signal.signal(signal.SIGINT, _interrupted_early)

import argparse  # noqa: E402
import json  # noqa: E402
import re  # noqa: E402

from . import __version__  # noqa: E402
from .errors import ValidationError  # noqa: E402

# (nothing heavier at module level: the command's own imports run inside main(), where a Ctrl-C is one line)

__all__ = ["main"]

_INVALID_CHOICE = re.compile(r"argument (?P<opt>[^:]+): invalid choice: (?P<got>.+?) \(choose from (?P<allowed>.*)\)$")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are :class:`ValidationError` (one line on stderr, exit code 2)."""

    def error(self, message: str):
        m = _INVALID_CHOICE.match(message)
        if m:
            opt = m["opt"].split("/")[-1]
            allowed = ", ".join(repr(v.strip(" '\"")) for v in m["allowed"].split(","))
            message = f"{opt} must be one of {allowed}; got {m['got']}"
        raise ValidationError(message)


def _values(enum) -> list[str]:
    return [str(m) for m in enum]


def _reproduce_parser(sub) -> None:
    from .settings import SolverName
    from .simulate import DisturbanceMode
    from .study.reproduction.config import StudyConfig, TighteningMode

    d = StudyConfig()  # the study's defaults, written once in granmpc.study.reproduction.config
    r = sub.add_parser("reproduce", help="the paper's simulation study: campaign, sweep, report and figures")
    r.add_argument("--runs", type=int, help=f"Monte Carlo runs per method (default {d.runs})")
    r.add_argument("--out", default="granmpc-paper", help="study folder (default ./granmpc-paper)")
    r.add_argument("--jobs", type=int, help="worker processes (default: all cores)")
    r.add_argument("--scheduler", default=None, help="'local' (a Dask LocalCluster) or a Dask scheduler address"
                   " tcp://host:port (extra granmpc[dask]); default: local worker processes")
    r.add_argument("--tightening", choices=_values(TighteningMode), help=f"robust tightening (default {d.tightening})")
    r.add_argument("--ellipse-margin", type=float,
                   help=f"robust ellipse margin of --tightening paper (default {d.ellipse_margin:g})")
    r.add_argument("--sweep-runs", type=int,
                   help=f"runs per margin and method of the sweep (default {d.sweep_runs}; 0: skip)")
    r.add_argument("--sweep-margins", help="margins of the sweep, comma-separated (default "
                   f"{','.join(f'{m:g}' for m in d.sweep_margins)})")
    r.add_argument("--side-runs", type=int, help="runs per method of the other two tightening modes and of the"
                   f" single-start part (default {d.side_runs}; 0: skip)")
    r.add_argument("--single-start", action="store_true", help="main part and sweep with a single start of the"
                   " sequential-convex iterations (no side choice), as the paper's fmincon")
    r.add_argument("--disturbance", choices=_values(DisturbanceMode), help=f"default {d.disturbance}")
    r.add_argument("--solver", choices=_values(SolverName),
                   help=f"QP back-end of the study (default {d.solver}, the solver its margin band was measured with)")
    r.add_argument("--max-steps", type=int, help="step limit per run (default: the scenario's)")
    r.add_argument("--scenario", help=f"scenario file or bundled name (default {d.scenario})")
    r.add_argument("--no-figures", action="store_true", help="skip figures and animations")
    r.add_argument("--no-animations", action="store_true", help="skip the GIF animations")
    r.add_argument("--quiet", action="store_true", help="no progress bars")


def _bench_parser(sub) -> None:
    from .settings import DEFAULT_SOLVER, SCP_MAX_ITERATIONS, SolverName

    b = sub.add_parser("bench", help="time of one controller step by method and horizon, vs an IPOPT reference")
    b.add_argument("--json", action="store_true", help="print the JSON object")
    b.add_argument("--horizons", default="20,40,80,160", help="total horizons N (Ns = 7), comma-separated")
    b.add_argument("--steps", type=int, default=40, help="closed-loop steps per episode (default 40)")
    b.add_argument("--episodes", type=int, default=2, help="episodes per case (default 2)")
    b.add_argument("--solvers", default=str(DEFAULT_SOLVER),
                   help=f"QP back-ends ({', '.join(_values(SolverName))}), comma-separated (first: the main one)")
    b.add_argument("--no-reference", action="store_true", help="skip the IPOPT reference")
    b.add_argument("--reference-steps", type=int, default=None, help="reference solves per horizon (default: all"
                   " steps of episode 0)")
    b.add_argument("--scp-iterations", "--sqp-iterations", dest="scp_iterations", type=int,
                   default=SCP_MAX_ITERATIONS, help=f"sequential-convex iterations per step (default"
                   f" {SCP_MAX_ITERATIONS} = converged; 1 = real-time iteration; --sqp-iterations: its former name)")
    b.add_argument("--reference-states", default=None, help="a JSON file of frozen states for the IPOPT reference:"
                   " the horizons it holds are solved at its states, those it lacks are recorded into it")
    b.add_argument("--single-start", action="store_true", help="controllers without the side choice")
    b.add_argument("--states", default="", help="state dimensions of the generated chain system (tube MPC,"
                   " exact and reduced tube set), comma-separated even numbers, e.g. 4,12,20")
    b.add_argument("--out", default=None, help="also write the JSON object to this file")
    b.add_argument("--plot", default=None, help="also draw the median step against N into this PNG file")
    b.add_argument("--quiet", action="store_true", help="no progress bar")


def _parser() -> argparse.ArgumentParser:
    from .study.reproduction.config import DEFAULT_SCENARIO, Method

    p = _Parser(prog="granmpc", description="Combined robust and stochastic MPC for models"
                " of different granularity (Brüdigam et al., IFAC 2020)")
    p.add_argument("--version", action="version", version=f"granmpc {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sets", help="invariant set Z and tightened constraints vs the paper")
    s.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or bundled name")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--epsilon", type=float, default=None, help="accuracy of the minimal RPI approximation")
    va = sub.add_parser("validate", help="check a scenario file and print what it computes, without running")
    va.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or bundled name")
    va.add_argument("--json", action="store_true", help="print one JSON object")
    ru = sub.add_parser("run", help="one closed-loop episode of a scenario: record, figure, animation")
    ru.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO, help="scenario file or bundled name")
    ru.add_argument("--method", default=None, help="a method of the scenario (default: its first)")
    ru.add_argument("--seed", type=int, default=0, help="disturbance seed (default 0)")
    ru.add_argument("--steps", type=int, default=None, help="step limit (default: the scenario's max_steps)")
    ru.add_argument("--out", default="granmpc-run", help="output folder (default ./granmpc-run)")
    ru.add_argument("--no-animation", action="store_true", help="skip the GIF")
    st = sub.add_parser("step", help="one controller step (from the scenario's start state, or a given one)")
    st.add_argument("scenario", nargs="?", default=DEFAULT_SCENARIO)
    st.add_argument("--state", default=None, help="measured state, comma-separated (default: the scenario's start)")
    st.add_argument("--k", type=int, default=0, help="absolute time step (moving obstacles; default 0)")
    # a user's scenario may define other methods: checked against the loaded scenario, not a fixed list
    st.add_argument("--method", default=str(Method.GRANULARITY),
                    help=f"a method of the scenario (the paper's: {', '.join(_values(Method))})")
    st.add_argument("--json", action="store_true")
    _reproduce_parser(sub)
    _bench_parser(sub)
    sw = sub.add_parser("sweep", help="a parameter sweep over a scenario's keys (local processes or Dask)")
    sw.add_argument("sweep", help="sweep file or bundled name (e.g. sweep_risk)")
    sw.add_argument("--out", default=None, help="output folder (default ./granmpc-sweep-NAME)")
    sw.add_argument("--jobs", type=int, default=None, help="worker processes (default: all cores)")
    sw.add_argument("--scheduler", default=None, help="'local' (a Dask LocalCluster) or a Dask scheduler address"
                    " tcp://host:port (extra granmpc[dask]); default: local worker processes")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _cmd_sets(args) -> int:
    from .study.scenario import load_scenario
    from .study.tightening_report import format_report, tightening_report

    if args.epsilon is not None and not (args.epsilon > 0):
        raise ValidationError(f"--epsilon must be positive; got {args.epsilon}")
    rep = tightening_report(load_scenario(args.scenario), args.epsilon)
    print(json.dumps(rep, indent=2) if args.json else format_report(rep))
    return 0


def _cmd_validate(args) -> int:
    from .study.scenario import load_scenario
    from .study.validate import format_validation, validate

    rep = validate(load_scenario(args.scenario))
    print(json.dumps(rep, indent=2) if args.json else format_validation(rep))
    for p in rep["start_problems"]:
        print(f"granmpc: warning: {p}", file=sys.stderr)
    return 1 if rep["start_problems"] else 0


def _cmd_run(args) -> int:
    from .study.episode import run_episode
    from .study.limits import check
    from .study.scenario import load_scenario

    if args.steps is not None and args.steps < 1:
        raise ValidationError(f"--steps must be a positive integer; got {args.steps}")
    if args.steps is not None:
        check("steps", args.steps, "--steps")
    _seed(args.seed)
    scen = load_scenario(args.scenario)
    method = args.method or next(iter(scen.methods))
    _output_folder(args.out)
    from .study.lock import folder_lock

    with folder_lock(args.out, f"granmpc run {scen.name}"):
        summary = run_episode(scen, method, seed=args.seed, steps=args.steps, out=args.out,
                              animation=not args.no_animation, log=lambda *a: print(*a, file=sys.stderr))
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_step(args) -> int:
    import numpy as np

    from .study.scenario import load_scenario

    scen = load_scenario(args.scenario)
    ctrl = scen.controller(args.method)
    x = scen.initial_state if args.state is None else np.array(_floats(args.state, "--state"))
    if x.size != ctrl.model.nx or not np.all(np.isfinite(x)):
        raise ValidationError(f"--state must have {ctrl.model.nx} finite entries ({', '.join(ctrl.model.state_names)});"
                              f" got {x.tolist()}")
    if args.k < 0:
        raise ValidationError(f"--k must be a non-negative integer; got {args.k}")
    u, info = ctrl.step(x, args.k)
    out = {"method": args.method, "k": args.k, "state": np.round(x, 6).tolist(), "status": info.status,
           "input": np.round(u, 6).tolist(), "sides": info.sides,
           "nominal_state": None if info.nominal_state is None else np.round(info.nominal_state, 6).tolist(),
           "cost": info.cost, "scp_iterations": info.scp_iterations, "qp_iterations": info.qp_iterations,
           "solve_time_s": info.solve_time, "residual": info.residual,
           "n_variables": ctrl.qp.n_variables, "n_constraints": ctrl.qp.n_constraints}
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            print(f"{k:>15}: {v}")
    return 0 if info.feasible else 1


def _floats(text: str, name: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValidationError(f"{name} must be comma-separated numbers; got {text!r}") from None


def _study_config(args):
    """The :class:`~granmpc.study.reproduction.config.StudyConfig` of the given options (the others keep its
    defaults)."""
    from .study.reproduction.config import StudyConfig

    given = {name: getattr(args, name) for name in ("runs", "jobs", "tightening", "ellipse_margin", "sweep_runs",
                                                     "side_runs", "disturbance", "max_steps", "scenario", "solver")
             if getattr(args, name) is not None}
    if args.sweep_margins is not None:
        given["sweep_margins"] = _floats(args.sweep_margins, "--sweep-margins")
    return StudyConfig(**given, figures=not args.no_figures, animations=not args.no_animations,
                       side_choice=not args.single_start)


def _cmd_reproduce(args) -> int:
    from .study.campaign import CampaignInterrupted
    from .study.reproduction.reproduce import reproduce

    if args.jobs is not None and args.jobs < 1:
        raise ValidationError(f"--jobs must be at least 1; got {args.jobs}")
    _cap_jobs(args)
    config = _study_config(args)
    _check_scheduler(args.scheduler)
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    try:
        _output_folder(args.out)
        summary = reproduce(args.out, config, progress=not args.quiet, log=log, scheduler=args.scheduler)
    except CampaignInterrupted as exc:
        print(f"granmpc: {exc}", file=sys.stderr)
        return 130
    M = summary["methods"]
    print(f"{'method':<14}{'runs':>6}{'passed':>8}{'collisions':>12}{'fallback':>10}{'relaxed':>9}{'before box':>12}"
          f"{'mean ms':>10}{'cost':>9}")
    for m, x in M.items():
        print(f"{m:<14}{x['runs']:>6}{x['passed']:>8}{x['collisions']:>12}{x['fallback_steps']:>10}"
              f"{x.get('relaxed_steps', 0):>9}"
              f"{x['stopped_before_box']:>12}{1e3 * x['mean_solve_time_s']:>10.2f}{x['mean_stage_cost']:>9.2f}")
    print(f"solve-time ratio granularity / single_rsmpc: {summary['solve_time_ratio']:.3f};"
          f" report: {args.out}/report.md")
    return 0


def _check_scheduler(scheduler: str | None) -> None:
    """``--scheduler``: ``local`` or a well-formed address, checked before any work."""
    if scheduler is not None and scheduler != "local":
        from .study.dask_executor import scheduler_address

        scheduler_address(scheduler)


def _cmd_sweep(args) -> int:
    from .study.campaign import CampaignInterrupted
    from .study.sweep import load_sweep, run_sweep

    if args.jobs is not None and args.jobs < 1:
        raise ValidationError(f"--jobs must be at least 1; got {args.jobs}")
    _cap_jobs(args)
    _check_scheduler(args.scheduler)
    sweep = load_sweep(args.sweep)
    out = args.out or f"granmpc-sweep-{sweep.name}"
    _output_folder(out)
    log = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    try:
        summary = run_sweep(sweep, out, jobs=args.jobs, scheduler=args.scheduler, progress=not args.quiet, log=log)
    except CampaignInterrupted as exc:
        print(f"granmpc: {exc}", file=sys.stderr)
        return 130
    w = 2 + max([5, *(len(p["point"]) for p in summary["points"])])
    m = 2 + max([6, *(len(p["method"]) for p in summary["points"])])
    print(f"{'point':<{w}}{'method':<{m}}{'runs':>5}{'pass':>6}{'collisions':>11}{'cost':>9}{'p50 ms':>8}")
    for p in summary["points"]:
        print(f"{p['point']:<{w}}{p['method']:<{m}}{p['runs']:>5}{p['pass_rate']:>6.2f}{p['collisions']:>11}"
              f"{p['mean_cost']:>9.2f}{p['step_ms_p50']:>8.2f}")
    print(f"{summary['total_runs']} runs, {summary['wall_s']:.1f} s ({summary['executor']}); {out}/points.csv")
    return 0


def _cmd_bench(args) -> int:
    from .settings import SolverName, choice
    from .study.reproduction.bench import bench, format_bench

    try:
        horizons = [int(h) for h in args.horizons.split(",") if h.strip()]
    except ValueError:
        raise ValidationError(f"--horizons must be comma-separated integers; got {args.horizons!r}") from None
    solvers = tuple(s.strip() for s in args.solvers.split(",") if s.strip())
    if args.scp_iterations < 1:
        raise ValidationError(f"--scp-iterations must be at least 1; got {args.scp_iterations}")
    from .study.limits import check

    for option, value, least in (("--steps", args.steps, 1), ("--episodes", args.episodes, 1),
                                 ("--reference-steps", args.reference_steps, 0)):
        if value is not None and value < least:
            raise ValidationError(f"{option} must be at least {least}; got {value}")
    check("steps", args.steps, "--steps")
    check("runs", args.episodes * max(len(horizons), 1), "--episodes x --horizons")
    for h in horizons:
        check("horizon", h, "--horizons")
    if not solvers:
        raise ValidationError("--solvers must name at least one back-end")
    solvers = tuple(str(choice(SolverName, s, "--solvers")) for s in solvers)
    try:
        states = [int(n) for n in args.states.split(",") if n.strip()]
    except ValueError:
        raise ValidationError(f"--states must be comma-separated even integers; got {args.states!r}") from None
    bad = [n for n in states if n < 2 or n % 2]
    if bad:
        raise ValidationError(f"--states: each entry must be an even number >= 2; got {bad}")
    for option, path in (("--out", args.out), ("--plot", args.plot), ("--reference-states", args.reference_states)):
        if path and not os.path.isdir(os.path.dirname(os.path.abspath(path))):
            raise ValidationError(f"{option}: the folder {os.path.dirname(path)!r} does not exist")
    out = bench(horizons, args.steps, args.episodes, solvers=solvers, reference=not args.no_reference,
                reference_steps=args.reference_steps, scp_max_iterations=args.scp_iterations,
                side_choice=not args.single_start, states=states, progress=not (args.quiet or args.json),
                reference_states=args.reference_states)
    text = json.dumps(out, indent=2)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    if args.plot:
        from .study.reproduction.bench import plot_bench

        plot_bench({"side choice" if not args.single_start else "single start": out}, args.plot)
    print(text if args.json else format_bench(out))
    return 0


def _cap_jobs(args) -> None:
    """``--jobs`` of local processes capped at the cores, with a note on standard error."""
    if args.jobs is not None and args.scheduler in (None, "local"):
        from .study.limits import local_jobs

        args.jobs = local_jobs(args.jobs, log=lambda m: print(f"granmpc: {m}", file=sys.stderr))


def _seed(seed: int) -> None:
    """``--seed``: a non-negative integer NumPy can seed with."""
    if not 0 <= seed < 2**63:
        raise ValidationError(f"--seed must be a non-negative integer below 2^63; got {seed}")


def _output_folder(path, option: str = "--out") -> None:
    """Refuse an output folder that is a file, lies under a file, or cannot be written (before any work)."""
    import os
    from pathlib import Path

    p = Path(path)
    for q in (p, *p.parents):
        if q.exists():
            if not q.is_dir():
                raise ValidationError(f"{option}: {str(q)!r} is a file, not a folder"
                                      + (f" (in {str(p)!r})" if q != p else ""))
            if not os.access(q, os.W_OK | os.X_OK):
                raise ValidationError(f"{option}: cannot write in the folder {str(q)!r}")
            return


#: the optional dependencies the commands import, by the extra that installs them
_EXTRAS = {"pandas": "study", "pyarrow": "study", "matplotlib": "study", "tqdm": "study", "threadpoolctl": "study",
           "PIL": "study", "dask": "dask", "distributed": "dask", "casadi": "nlp", "control": "control",
           "clarabel": "clarabel"}


def main(argv: list[str] | None = None) -> int:
    """The ``granmpc`` command: parse ``argv`` (default ``sys.argv[1:]``), run the subcommand, return its exit code;
    bad input is one line on standard error and exit code 2, never a traceback."""
    from . import _interrupt

    _interrupt.reset()
    previous, hook = signal.getsignal(signal.SIGINT), sys.unraisablehook
    if previous is _interrupted_early or previous is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)  # from here a Ctrl-C is handled below (and never lost)
        sys.unraisablehook = _unraisable
    try:
        return _main(argv)
    finally:
        if signal.getsignal(signal.SIGINT) is _on_sigint:
            signal.signal(signal.SIGINT, signal.default_int_handler if previous is _interrupted_early else previous)
            sys.unraisablehook = hook


def _unraisable(info) -> None:
    """A Ctrl-C that Python could not raise (it landed in a callback) is delivered again (:func:`_on_sigint`), not
    printed as "Exception ignored"; anything else is reported as Python would."""
    if not isinstance(info.exc_value, KeyboardInterrupt):
        sys.__unraisablehook__(info)


def _on_sigint(signum, frame) -> None:
    """Ctrl-C during the command: a ``KeyboardInterrupt`` here, and again every quarter second until code that
    handles it has taken it (:mod:`granmpc._interrupt`: one raised where Python ignores exceptions is lost)."""
    import threading

    if not any(t.name == "granmpc-interrupt" for t in threading.enumerate()):
        threading.Thread(target=_redeliver, daemon=True, name="granmpc-interrupt").start()
    raise KeyboardInterrupt


def _redeliver() -> None:
    import _thread
    import time

    from . import _interrupt

    for _ in range(40):
        time.sleep(0.25)
        if _interrupt.acknowledged():
            return
        _thread.interrupt_main()


def _main(argv: list[str] | None) -> int:
    from . import _interrupt

    try:
        args = _parser().parse_args(argv)
        return {"sets": _cmd_sets, "step": _cmd_step, "reproduce": _cmd_reproduce, "run": _cmd_run,
                "sweep": _cmd_sweep,
                "validate": _cmd_validate,
                "bench": _cmd_bench}[args.command](args)
    except ValidationError as exc:
        print(f"granmpc: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # one line, without the errno number
        where = f": {exc.filename}" if exc.filename else ""
        print(f"granmpc: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = _EXTRAS.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise  # a missing module no extra provides is a bug, not the user's set-up
        print(f"granmpc: error: this command needs {exc.name!r}, which granmpc's {extra!r} extra installs:"
              f" pip install 'granmpc[{extra}]'", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # pragma: no cover
        _interrupt.acknowledge()
        print("granmpc: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a bug of granmpc's, never reported as the user's bad input
        import traceback

        traceback.print_exc()
        print(f"granmpc: internal error (a bug in granmpc, not in the input; please report it with the traceback"
              f" above): {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
