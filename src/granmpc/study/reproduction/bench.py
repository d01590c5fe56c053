"""``granmpc bench``: the time of one controller step, by method and horizon, beside an IPOPT reference.

For each horizon ``N`` (``Ns = 7`` fixed, ``Nl = N - 7``; single-model RMPC: ``N`` robust steps)
the three methods run closed-loop robot episodes *interleaved*: at every step ``k`` each method
steps once on its own trajectory (A B C A B C ...), so a drift of the machine's speed hits all
alike.  The time is the wall time of the whole ``Controller.step`` (linearisation, QP updates, all
sequential-convex iterations).  The reference (:class:`~granmpc.solvers.reference.ReferenceNLP`,
IPOPT via CasADi, written from the same horizon declaration, obstacles and tightening as the
granularity controller) solves the granularity OCP at the states the granularity controller
visited, in the same run, warm-started from its own previous solution shifted by one step.
"""

from __future__ import annotations

import gc
import resource
import sys
import time
import tracemalloc

import numpy as np

from ..._jit import kernel_choice
from ...controller import RELAXED_STATUSES
from ...errors import ValidationError
from ...horizon import SegmentKind
from ...options import Iterations
from ...settings import DEFAULT_SOLVER, RPI_EPSILON, SCP_MAX_ITERATIONS
from ...sides import SideChoice
from .config import DEFAULT_SCENARIO, METHODS, TighteningMode
from .paper import study_controller, study_tightening

__all__ = ["bench", "format_bench", "side_price", "REFERENCE_START", "read_frozen_states", "write_frozen_states"]

#: how the bench starts IPOPT at each visited state (a failed solve is no guess: from the one after it, IPOPT rarely
#: recovered — at N = 20, 18 of 40 solves failed that way, and 14 of those 18 states solve from the held start)
REFERENCE_START = ("first state: every state held at x0 (ReferenceNLP's default); then the reference's own"
                   " previous solution shifted one step (last state and input repeated) when that solve succeeded,"
                   " else every state held at x0 again")


def _steps(method: str, N: int, Ns: int = 7) -> list[int]:
    if method == "single_rmpc":
        return [N]
    if N <= Ns:
        raise ValidationError(f"--horizons: N must exceed Ns = {Ns}; got {N}")
    return [Ns, N - Ns]


def _check_arguments(horizons, steps: int, episodes: int) -> list[int]:
    horizons = [int(n) for n in horizons]
    if not horizons or min(horizons) < 8:
        raise ValidationError(f"--horizons must be integers > 7; got {horizons}")
    if steps < 1 or episodes < 1:
        raise ValidationError(f"--steps and episodes must be positive; got {steps}, {episodes}")
    return horizons


#: BLAS threads while the bench runs (see :func:`bench`)
BLAS_THREADS = 1
#: a step whose wall time exceeds its CPU time by more than this was descheduled (the machine, not the controller)
PREEMPTED_S = 1e-3


def _stats(times, scp, qpi, sizes: dict, planned=None, cpu=None, status=None, recovered=None) -> dict:
    """Step-time statistics (wall clock); with ``planned`` (per step: whether it made a plan of its own) also how
    many steps fell back and the median of the planned steps alone (a closed loop that falls back, e.g. a single
    start caught behind an obstacle, runs the last-resort QP at every step); with ``cpu`` (per step: the process's
    CPU time) also its median and p99 and how many steps lost more than :data:`PREEMPTED_S` to the operating system
    (on a shared machine a few descheduled steps set the wall-clock p99 of a short run; the CPU time counts every
    thread of the process, so with a multithreaded BLAS it can exceed the wall time and hide such a step); with
    ``status`` and ``recovered`` (per step) the relaxed steps (counted apart from the fallback steps, never as
    planned) and the steps that went through the recovery phase, with their median and p99 and the median of the
    others."""
    t = np.asarray(times)
    out = {"median_step_s": float(np.median(t)), "p90_step_s": float(np.percentile(t, 90)),
           "p95_step_s": float(np.percentile(t, 95)), "p99_step_s": float(np.percentile(t, 99)),
           "mean_step_s": float(t.mean()), "scp_iterations": float(np.mean(scp)),
           "p90_scp_iterations": float(np.percentile(scp, 90)), "qp_iterations": float(np.mean(qpi)), **sizes,
           "steps": int(t.size)}
    if cpu is not None:
        c = np.asarray(cpu)
        out.update(median_cpu_step_s=float(np.median(c)), mean_cpu_step_s=float(c.mean()),
                   p90_cpu_step_s=float(np.percentile(c, 90)), p99_cpu_step_s=float(np.percentile(c, 99)),
                   preempted_steps=int(np.count_nonzero(t - c > PREEMPTED_S)))
    if planned is not None:
        ok = np.asarray(planned, dtype=bool)
        relaxed = np.isin(np.asarray(status, dtype=str), [str(s) for s in RELAXED_STATUSES]) if status is not None \
            else np.zeros(t.size, dtype=bool)
        out["fallback_steps"] = int(np.count_nonzero(~ok & ~relaxed))
        out["relaxed_steps"] = int(np.count_nonzero(relaxed))
        out["median_planned_step_s"] = float(np.median(t[ok])) if ok.any() else None
    if recovered is not None:
        rec = np.asarray(recovered, dtype=bool)
        out["recovered_steps"] = int(np.count_nonzero(rec))
        out["median_recovery_step_s"] = float(np.median(t[rec])) if rec.any() else None
        out["p99_recovery_step_s"] = float(np.percentile(t[rec], 99)) if rec.any() else None
        out["median_unrecovered_step_s"] = float(np.median(t[~rec])) if (~rec).any() else None
    return out


def _sizes(problem) -> dict:
    """Problem size of a controller's QP (``ctrl.qp``) or of the reference NLP (Jacobian non-zeros)."""
    return {"n_variables": int(problem.n_variables), "n_constraints": int(problem.n_constraints),
            "nnz": int(problem.nnz)}


def _load_kernels(scen, N: int, case: tuple, mode: str, tt) -> float:
    """Seconds to load the compiled kernels (numba compiles them on a first run, then loads them from its cache): one
    controller of ``case`` built untraced and dropped, so that no traced set-up holds numba's compiler (under
    tracemalloc its millions of small allocations cost tens of MB that the set-up itself does not)."""
    t0 = time.perf_counter()
    ctrl = study_controller(scen, case[0], mode, tightening=tt, solver=case[1], steps=_steps(case[0], N))
    del ctrl
    gc.collect()
    return time.perf_counter() - t0


def _controllers(scen, N: int, names, mode: str, tt, scp_max_iterations: int, side_choice: bool = True):
    """The controllers of every (method, solver) case at horizon ``N`` and their set-up peak memory."""
    ctrls, peak, seconds = {}, {}, {}
    for c in names:
        tracemalloc.start()
        t0 = time.perf_counter()
        ctrls[c] = study_controller(scen, c[0], mode, tightening=tt, solver=c[1], steps=_steps(c[0], N),
                                    iterations=Iterations(scp_max_iterations=scp_max_iterations,
                                                          side_choice=SideChoice() if side_choice else None))
        seconds[c] = time.perf_counter() - t0  # (under tracemalloc: an upper bound of the set-up time)
        peak[c] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return ctrls, peak, seconds


def _episodes(scen, ctrls: dict, steps: int, episodes: int, recorded, bar):
    """Interleaved closed loops; returns per case the step times (wall and CPU), iterations, whether each step made a
    plan, the applied inputs, and the states ``recorded`` saw."""
    det = scen.models["detailed"]
    data = {c: {"t": [], "cpu": [], "scp": [], "qp": [], "planned": [], "u": [], "status": [], "recovered": [],
                "side_scp": [], "side_t": [], "side_cpu": []} for c in ctrls}
    visited = []
    for ep in range(episodes):
        xs = {c: scen.initial_state.copy() for c in ctrls}
        rng = {c: np.random.default_rng(ep) for c in ctrls}
        for ctrl in ctrls.values():
            ctrl.reset()
        for k in range(steps):
            for c, ctrl in ctrls.items():
                if ep == 0 and c == recorded:
                    visited.append((k, xs[c].copy()))
                s0, c0 = time.perf_counter(), time.process_time()
                u, info = ctrl.step(xs[c], k)
                data[c]["t"].append(time.perf_counter() - s0)
                data[c]["cpu"].append(time.process_time() - c0)
                data[c]["scp"].append(info.scp_iterations)
                data[c]["qp"].append(info.qp_iterations)
                data[c]["planned"].append(info.feasible)
                data[c]["status"].append(str(info.status))
                data[c]["recovered"].append(info.recovered)
                data[c]["side_scp"].append(info.side_scp_iterations)
                data[c]["side_t"].append(info.side_time)
                data[c]["side_cpu"].append(info.side_cpu_time)
                data[c]["u"].append(u)
                xs[c] = det.A @ xs[c] + det.B @ u + rng[c].uniform(det.disturbance.lower, det.disturbance.upper)
            bar.update(1)
    return data, visited


def _reference_row(scen, N: int, tt, visited) -> dict:
    """IPOPT on the granularity OCP at the visited states, warm-started by :data:`REFERENCE_START`."""
    from ...solvers.reference import ReferenceNLP

    h = scen.horizon("granularity", _steps("granularity", N))
    # the controllers' tube: the published tightening, or the scenario's computed Z (its epsilon)
    robust = {j: tt or scen.tube(s.model.name) for j, s in enumerate(h.segments) if s.kind is SegmentKind.ROBUST}
    nlp = ReferenceNLP(h, scen.obstacles, tightening=robust)
    times, cpu, iters, ok, prev = [], [], [], [], None
    for k, x in visited:
        c0 = time.process_time()
        prev = nlp.solve(x, k, prev if prev is not None and prev.success else None)
        cpu.append(time.process_time() - c0)
        times.append(prev.seconds)
        iters.append(prev.iterations)
        ok.append(prev.success)
    good = np.asarray(ok, dtype=bool)
    return {"method": "granularity", "N": N, "solver": "ipopt",
            **_stats(times, [1] * len(times), iters, _sizes(nlp), cpu=cpu), "successes": int(good.sum()),
            "median_success_step_s": float(np.median(np.asarray(times)[good])) if good.any() else None,
            "median_success_cpu_s": float(np.median(np.asarray(cpu)[good])) if good.any() else None}


def _summary(out: dict, horizons: list[int], reference: bool) -> None:
    """Ratios between methods, speed-ups against the reference and fitted exponents (added to ``out``)."""
    cases, refs, main = out["cases"], out["reference"], out["solvers"][0]

    def pick(method, N, key="median_step_s"):
        return next(c.get(key) for c in cases if c["method"] == method and c["N"] == N and c["solver"] == main)

    out["ratio_granularity_vs_single"] = {str(N): pick("granularity", N) / pick("single_rsmpc", N) for N in horizons}
    out["ratio_granularity_vs_single_mean"] = {
        str(N): pick("granularity", N, "mean_step_s") / pick("single_rsmpc", N, "mean_step_s") for N in horizons}
    if refs:  # against the reference's successful solves (a failed one is no reference), and against all of them
        out["speedup_vs_reference"] = {
            str(m): {str(r["N"]): r["median_success_step_s"] / pick(m, r["N"]) for r in refs
                     if r.get("median_success_step_s")} for m in METHODS}
        out["speedup_vs_reference_cpu"] = {  # (CPU time of both: the reference's successful solves, the steps)
            str(m): {str(r["N"]): r["median_success_cpu_s"] / pick(m, r["N"], "median_cpu_step_s") for r in refs
                     if r.get("median_success_cpu_s") and pick(m, r["N"], "median_cpu_step_s")} for m in METHODS}
        out["speedup_vs_reference_all_solves"] = {
            str(m): {str(r["N"]): r["median_step_s"] / pick(m, r["N"]) for r in refs} for m in METHODS}
    else:
        out["speedup_vs_reference"] = {}
        out["reference_note"] = ("skipped: " + ("--no-reference" if not reference else
                                                "CasADi missing (pip install 'granmpc[nlp]')"))
    if len(horizons) >= 2:
        lx = np.log(horizons)
        out["exponent"] = {str(m): float(np.polyfit(lx, np.log([pick(m, N) for N in horizons]), 1)[0]) for m in METHODS}
        solved = [r for r in refs if r.get("median_success_step_s")]  # (its successful solves, as its speed-ups)
        if len(solved) >= 2:
            out["exponent"]["reference"] = float(np.polyfit(np.log([r["N"] for r in solved]),
                                                            np.log([r["median_success_step_s"] for r in solved]), 1)[0])
            if len(solved) < len(refs):
                out["reference_exponent_horizons"] = [r["N"] for r in solved]
        if refs:
            out["exponent"]["reference_all_solves"] = float(np.polyfit(lx, np.log([r["median_step_s"] for r in refs]),
                                                                       1)[0])


def side_price(d: dict) -> dict:
    """The side choice's price on the steps it ran (``d``: per step ``scp``, ``cpu``, ``t`` and their side-choice
    parts ``side_scp``, ``side_cpu``, ``side_t``): each step's own start (the iterations from the shifted plan or the
    cold start, with its retry and recovery: what a single start runs at that state after that plan) against the
    whole step, mean and p90 over the steps, and their ratios whole / own.  Unlike a closed loop with a single start,
    whose trajectory differs (a single start that stays behind an obstacle steps through cheaper QPs than one that
    passes it), both sides of these ratios are the same steps."""
    out = {}
    for key, part, name in (("scp", "side_scp", "qps"), ("cpu", "side_cpu", "cpu"), ("t", "side_t", "time")):
        whole = np.asarray(d[key], dtype=float)
        own = whole - np.asarray(d[part], dtype=float)
        scale = 1.0 if key == "scp" else 1e3
        mean, p90 = float(own.mean()), float(np.percentile(own, 90))
        out[f"own_{name}_mean"], out[f"own_{name}_p90"] = scale * mean, scale * p90
        out[f"ratio_{name}_mean"] = float(whole.mean()) / mean if mean > 0 else float("nan")
        out[f"ratio_{name}_p90"] = float(np.percentile(whole, 90)) / p90 if p90 > 0 else float("nan")
    return out


def _horizon(scen, N: int, names, tightening, tt, loop: tuple, bar, reference_steps: int | None,
             frozen: dict | None = None):
    """The cases of one horizon ``N`` and, unless ``reference_steps == -1``, its reference row (at ``frozen[N]``,
    the frozen states, where given; the visited states go into ``frozen`` where it has none for ``N``)."""
    steps, episodes, scp_max_iterations, side_choice = loop
    ctrls, peak, seconds = _controllers(scen, N, names, tightening, tt, scp_max_iterations, side_choice)
    data, visited = _episodes(scen, ctrls, steps, episodes, names[0], bar)
    cases = [{"method": c[0], "N": N, "solver": c[1],
              **_stats(d["t"], d["scp"], d["qp"], _sizes(ctrls[c].qp), d["planned"], d["cpu"], d["status"],
                      d["recovered"]),
              "setup_peak_memory_mb": peak[c] / 2**20, "setup_s": seconds[c],
              "backend": str(ctrls[c].qp.backend.name), "elastic_form": ctrls[c].elastic_form,
              **({"side_price": side_price(d)} if side_choice else {})} for c, d in data.items()]
    if reference_steps == -1:
        return cases, []
    del ctrls, data  # (the controllers' memory back before the reference builds its NLP: one peak, not the sum)
    gc.collect()
    if frozen is not None:
        visited = frozen.setdefault(N, visited)
    return cases, [_reference_row(scen, N, tt, visited[: reference_steps or len(visited)])]


def read_frozen_states(path) -> dict[int, list[tuple[int, np.ndarray]]]:
    """The reference's frozen states of a file :func:`write_frozen_states` wrote (``{}``: no such file)."""
    import json
    from pathlib import Path

    path = Path(path)
    if not path.exists():
        return {}
    try:
        raw = json.loads(path.read_text())
        return {int(N): [(int(k), np.asarray(x, dtype=float)) for k, x in rows] for N, rows in raw["states"].items()}
    except (ValueError, KeyError, TypeError) as exc:
        raise ValidationError(f"--reference-states: {path} is not a file of frozen states ({exc})") from None


def write_frozen_states(path, frozen: dict) -> None:
    """Write the reference's states per horizon (``{N: [(k, x), ...]}``) as JSON."""
    import json
    from pathlib import Path

    Path(path).write_text(json.dumps({"about": "states at which granmpc bench times the IPOPT reference, per N:"
                                      " [k, x] pairs, recorded once from the granularity controller's episode 0",
                                      "states": {str(N): [[k, [float(v) for v in x]] for k, x in rows]
                                                 for N, rows in frozen.items()}}, indent=1))


def bench(horizons=(20, 40, 80, 160), steps: int = 40, episodes: int = 2, *, solvers=(DEFAULT_SOLVER,),
          tightening: str = TighteningMode.PAPER, reference: bool = True, reference_steps: int | None = None,
          scenario: str = DEFAULT_SCENARIO, scp_max_iterations: int = SCP_MAX_ITERATIONS,
          side_choice: bool = True, states=(), progress: bool = True, reference_states=None) -> dict:
    """Run the benchmark; returns the JSON object of ``granmpc bench --json``.

    Parameters
    ----------
    horizons : iterable of int
        Total horizons ``N``.
    steps : int
        Closed-loop steps per episode.
    episodes : int
        Episodes per case (disturbance seeds 0, 1, ...).
    solvers : iterable of str
        QP back-ends; every (method, solver) pair is a case.
    reference : bool
        Also time the IPOPT reference (needs the ``nlp`` extra; skipped with a note otherwise).
    reference_steps : int, optional
        Solve the reference at every step of the first ``reference_steps`` steps of episode 0
        (default: all steps of episode 0).
    scp_max_iterations : int
        Sequential-convex iterations per step (10: converged, the library default; 1: real-time
        iteration — every QP solution is feasible for the true constraints, optimality is reached
        over the steps).
    side_choice : bool
        Controllers with the side choice (the library default) or a single start.
    reference_states : path, optional
        A file of frozen states for the reference (:func:`read_frozen_states`): where it holds states for a
        horizon, the reference solves those instead of the states visited in this run (so that runs of different
        controllers or versions time IPOPT on the same problems); the horizons it lacks are recorded into it.
    states : iterable of int
        State dimensions of the generated chain system (:mod:`granmpc.study.reproduction.chain`): tube MPC with the
        exact and the reduced tube set, PIQP and ``auto``, 20 closed-loop steps each (``out["states"]``).

    Everything runs with BLAS on one thread (``out["blas_threads"]``), as the study's workers do: OpenBLAS's
    workers keep spinning for a while after a multithreaded call, so a loop started right after a set-up's large
    products shared the 2 cores with them (11-25 of 240 steps at N = 20, none after a pause); the IPOPT reference
    takes the same time either way (``benchmarks/blas_threads.py``, docs/performance.md).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
        return _bench(horizons, steps, episodes, solvers, tightening, reference, reference_steps, scenario,
                      scp_max_iterations, side_choice, states, progress, reference_states)


def _bench(horizons, steps, episodes, solvers, tightening, reference, reference_steps, scenario, scp_max_iterations,
           side_choice, states, progress, reference_states=None) -> dict:
    from tqdm.auto import tqdm

    from ...solvers.reference import IPOPT_SETTINGS, have_casadi
    from ..scenario import load_scenario

    horizons = _check_arguments(horizons, steps, episodes)
    scen = load_scenario(scenario)
    rpi_seconds = _rpi_seconds(scen)
    tt = study_tightening(scen, tightening)
    do_ref = reference and have_casadi()
    names = [(str(m), s) for s in solvers for m in METHODS]
    kernel_seconds = _load_kernels(scen, horizons[0], names[0], tightening, tt)
    bar = tqdm(total=len(horizons) * episodes * steps, desc="bench", unit="step", disable=not progress,
               dynamic_ncols=True)
    cases, refs = [], []
    frozen = read_frozen_states(reference_states) if reference_states else None
    known = set(frozen or ())
    for N in horizons:
        case, ref = _horizon(scen, N, names, tightening, tt, (steps, episodes, scp_max_iterations, side_choice),
                             bar, reference_steps if do_ref else -1, frozen)
        cases += case
        refs += ref
    bar.close()
    if frozen is not None and set(frozen) != known:
        write_frozen_states(reference_states, frozen)
    horizons_peak, sweep = _peak_mb(), _states(states, progress)  # (in this order: the peak before the sweep)
    out = {"cases": cases, "reference": refs, "rpi_seconds": rpi_seconds, "states": sweep, "peak_rss_mb": _peak_mb(),
           "peak_rss_mb_horizons": horizons_peak, "peak_rss_mb_children": _peak_mb(resource.RUSAGE_CHILDREN),
           "solvers": list(solvers), "tightening": tightening, "steps": steps,
           "episodes": episodes, "scp_max_iterations": scp_max_iterations, "side_choice": bool(side_choice),
           "obstacle_kernel": kernel_choice(), "kernel_load_s": kernel_seconds, "blas_threads": BLAS_THREADS,
           "reference_settings": {"solver": "ipopt", "ipopt": dict(IPOPT_SETTINGS), "start": REFERENCE_START,
                                  "states": ("frozen: " + str(reference_states) + (" (" + ", ".join(
                                      f"N={N}" for N in sorted(set(frozen) - known)) + " recorded in this run)"
                                      if set(frozen) - known else "")) if frozen is not None
                                  else "visited by the granularity controller in episode 0 of this run"}}
    _summary(out, horizons, reference)
    return out


def _memory_line(out: dict) -> str:
    return (f"Z: {out['rpi_seconds'] * 1e3:.1f} ms; peak RSS {out['peak_rss_mb']:.0f} MB"
            f" ({out.get('peak_rss_mb_horizons', out['peak_rss_mb']):.0f} MB before the state sweep);"
            f" obstacle rows: {out.get('obstacle_kernel', 'numpy')}"
            + (f" (kernels loaded in {out['kernel_load_s']:.2f} s, before the set-ups above)"
               if "kernel_load_s" in out else "")
            + (f"; a child process compiled them first (numba's first run here): peak RSS"
               f" {out['peak_rss_mb_children']:.0f} MB" if out.get("peak_rss_mb_children") else ""))


def _peak_mb(who: int = resource.RUSAGE_SELF) -> float:
    """Peak resident memory of this process so far, MB: its own image's (``VmHWM`` where Linux has it, since Linux
    carries ``ru_maxrss`` across ``exec``, so that a bench started by a large process would read that one's peak),
    else ``ru_maxrss`` (bytes on macOS, KiB elsewhere).  ``RUSAGE_CHILDREN``: the largest of its finished child
    processes (the compile of numba's kernels on a first run; an upper bound, from the fork of this process)."""
    if who == resource.RUSAGE_SELF:
        try:
            with open("/proc/self/status") as f:
                return next(int(line.split()[1]) for line in f if line.startswith("VmHWM")) / 1024.0
        except (OSError, StopIteration, ValueError):
            pass
    peak = resource.getrusage(who).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 1024.0


def _rpi_seconds(scen) -> float:
    from ...invariant import minimal_rpi

    model = scen.models["detailed"]
    t0 = time.perf_counter()  # the computation itself, not the process's cache of tube sets
    minimal_rpi(model.Phi, model.disturbance, float(scen.tightening.get("epsilon", RPI_EPSILON)))
    return time.perf_counter() - t0


def _states(states, progress: bool) -> list[dict]:
    from tqdm.auto import tqdm

    from .chain import state_sweep

    states = [int(n) for n in states]
    if not states:
        return []
    with tqdm(total=20 * len(states), desc="states", unit="step", disable=not progress, dynamic_ncols=True) as bar:
        return state_sweep(states, progress=bar)


def _recovery_lines(cases: list[dict]) -> list[str]:
    """The table's sentences on relaxed steps and on steps through the recovery phase (from the cases' counts)."""
    lines = []
    relaxed = [c for c in cases if c.get("relaxed_steps")]
    if relaxed:
        lines.append("relaxed steps (a fresh plan that keeps every robust row but not every chance row; not counted as"
                     " planned): " + "; ".join(f"{c['method']} {c['solver']} N={c['N']}: {c['relaxed_steps']}/"
                                               f"{c['steps']}" for c in relaxed))
    rec = [c for c in cases if c.get("recovered_steps")]
    if rec:
        lines.append("steps through the recovery phase (an infeasible linearisation on the way), their median and p99,"
                     " and the median of the other steps: "
                     + "; ".join(f"{c['method']} {c['solver']} N={c['N']}: {c['recovered_steps']}/{c['steps']},"
                                 f" {1e3 * c['median_recovery_step_s']:.2f} / {1e3 * c['p99_recovery_step_s']:.2f} ms"
                                 + (f", others {1e3 * c['median_unrecovered_step_s']:.3f} ms"
                                    if c["median_unrecovered_step_s"] is not None else "") for c in rec))
    return lines


def _price_lines(cases: list[dict]) -> list[str]:
    """The table's sentence on the side choice's price on the same steps (from the cases' :func:`side_price`)."""
    priced = [c for c in cases if "side_price" in c]
    if not priced:
        return []
    return ["the side choice's price on the same steps (whole step / the step's own start; QPs and CPU time, mean and"
            " p90): " + "; ".join(f"{c['method']} N={c['N']}: QPs {p['ratio_qps_mean']:.2f} / {p['ratio_qps_p90']:.2f},"
                                  f" CPU {p['ratio_cpu_mean']:.2f} / {p['ratio_cpu_p90']:.2f}"
                                  for c in priced for p in [c["side_price"]])]


def format_bench(out: dict) -> str:
    """Plain-text table of a bench result."""
    lines = [f"{'method':<14}{'solver':<8}{'N':>5}{'median ms':>11}{'p95 ms':>9}{'p99 ms':>9}{'CPU p99':>9}"
             f"{'SCP it':>8}{'QP it':>8}{'vars':>7}{'rows':>7}{'fallback':>10}"]
    for c in out["cases"] + out["reference"]:
        cpu = f"{1e3 * c['p99_cpu_step_s']:>9.2f}" if "p99_cpu_step_s" in c else f"{'':>9}"
        lines.append(f"{c['method']:<14}{c['solver']:<8}{c['N']:>5}{1e3 * c['median_step_s']:>11.3f}"
                     f"{1e3 * c['p95_step_s']:>9.2f}{1e3 * c['p99_step_s']:>9.2f}{cpu}{c['scp_iterations']:>8.2f}"
                     f"{c['qp_iterations']:>8.1f}{c['n_variables']:>7}{c['n_constraints']:>7}"
                     + (f"{c['fallback_steps']:>5}/{c['steps']:<4}" if "fallback_steps" in c else ""))
    lost = [c for c in out["cases"] if c.get("preempted_steps")]
    if lost:
        lines.append(f"steps the operating system descheduled (wall time more than {1e3 * PREEMPTED_S:.0f} ms over the"
                     " step's CPU time; 'CPU p99' leaves them out): "
                     + "; ".join(f"{c['method']} {c['solver']} N={c['N']}: {c['preempted_steps']}/{c['steps']}"
                                 for c in lost))
    if all("setup_s" in c for c in out["cases"]):
        lines.append("set-up per case (s, MB traced): " + "; ".join(
            f"{c['method']} {c['solver']} N={c['N']}: {c['setup_s']:.2f}, {c['setup_peak_memory_mb']:.1f}"
            for c in out["cases"]))
    lines += _recovery_lines(out["cases"]) + _price_lines(out["cases"])
    fell = [c for c in out["cases"] if c.get("fallback_steps")]
    if fell:
        lines.append("steps without a plan of their own (fallback or last resort), and the median of the planned ones: "
                     + "; ".join(f"{c['method']} {c['solver']} N={c['N']}: {c['fallback_steps']}/{c['steps']}"
                                 + (f", {1e3 * c['median_planned_step_s']:.3f} ms" if c["median_planned_step_s"]
                                    is not None else "") for c in fell))
    lines.append("ratio granularity / single R+SMPC (medians): "
                 + ", ".join(f"N={k}: {v:.3f}" for k, v in out["ratio_granularity_vs_single"].items()))
    if out.get("reference"):
        lines.append("IPOPT reference, successful solves: " + ", ".join(
            f"N={r['N']}: {r['successes']}/{r['steps']}" + (f" (median {1e3 * r['median_success_step_s']:.1f} ms)"
                                                           if r.get("median_success_step_s") else "")
            for r in out["reference"]))
    every = out.get("speedup_vs_reference_all_solves", {}).get("granularity", {})
    if every:
        solved = out.get("speedup_vs_reference", {}).get("granularity", {})
        lines.append("speed-up vs IPOPT (granularity; against its successful solves, in brackets against all): "
                     + ", ".join(f"N={k}: " + (f"{solved[k]:.1f}x" if k in solved else "none solved")
                                 + f" ({v:.1f}x)" for k, v in every.items()))
    by_cpu = out.get("speedup_vs_reference_cpu", {})
    if any(by_cpu.values()):
        lines.append("speed-up vs IPOPT in CPU time (median of its successful solves / median step): " + "; ".join(
            f"{m} " + ", ".join(f"N={k}: {v:.1f}x" for k, v in d.items()) for m, d in by_cpu.items() if d))
    if "exponent" in out:
        lines.append("fitted exponent (median vs N): " + ", ".join(f"{k} {v:.2f}" for k, v in out["exponent"].items()))
    lines.append(_memory_line(out))
    for r in out.get("states", []):
        ratio = "" if r["support_ratio_max"] is None else (
            f", {r.get('reduced_form', 'terms')}, k = {r['reduced_terms']},"
            f" support ratio mean {r['support_ratio_mean']:.3f}"
            f" max {r['support_ratio_max']:.3f}")
        lines.append(f"chain n={r['states']:>3} tube {r['tube_set']:<8}{r['solver']:<5}({r['backend']}): median"
                     f" {1e3 * r['median_step_s']:.2f} ms, p99 {1e3 * r['p99_step_s']:.2f} ms, {r['n_variables']} vars,"
                     f" {r['tube_generators']} generators{ratio}")
    return "\n".join(lines)


def plot_bench(results: dict[str, dict], path) -> None:
    """Median step time against N (log-log), one line per (method, solver) and the reference.

    ``results`` maps a label (e.g. ``"converged"``, ``"real-time iteration"``) to a bench result;
    each label gets its own line style.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .figures import COLORS, LABELS

    styles = ["-", "--", ":", "-."]
    marks = {"piqp": "o", "osqp": "s", "clarabel": "^"}
    fig, ax = plt.subplots(figsize=(11, 5))
    for (label, out), ls in zip(results.items(), styles):
        main = out["solvers"][0]
        for m in METHODS:
            for s in out["solvers"]:
                rows = sorted((c for c in out["cases"] if c["method"] == m and c["solver"] == s), key=lambda c: c["N"])
                if not rows or (s != main and m != "granularity"):
                    continue
                ax.plot([c["N"] for c in rows], [1e3 * c["median_step_s"] for c in rows], ls=ls,
                        marker=marks.get(s, "o"), color=COLORS[m], mfc="none" if s != main else COLORS[m],
                        label=f"{LABELS[m]}, {s} ({label})")
        rows = sorted((c for c in out["reference"] if c.get("median_success_step_s")), key=lambda c: c["N"])
        if rows:  # (its successful solves: a failed solve is no reference)
            ax.plot([c["N"] for c in rows], [1e3 * c["median_success_step_s"] for c in rows], ls=ls, marker="x",
                    color="k", label=f"IPOPT reference, granularity, successful solves ({label})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("horizon N (Ns = 7)")
    ax.set_ylabel("median time of one controller step [ms]")
    ax.grid(alpha=0.3, which="both")
    ns = sorted({c["N"] for out in results.values() for c in out["cases"]})
    ax.set_xticks(ns, [str(n) for n in ns])
    ax.minorticks_off()
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
