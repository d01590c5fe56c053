"""``report.md`` and the figures of ``granmpc reproduce``: every claim of the paper beside its measurement.

Every number *and every explanatory sentence* written here is computed from the recorded runs
(``summary`` and the sweep table, computed from the Parquet files by
:mod:`granmpc.study.reproduction.reproduce`), from the scenario, or from the library's tightening
(:func:`granmpc.study.tightening_report.tightening_report`); the paper's values come from the
scenario's ``[paper]`` table.  A sentence that would state something the data do not show is
left out rather than written as fixed text.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...simulate import DisturbanceMode
from ..tightening_report import tightening_report
from .config import METHODS, ColdStart, StudyConfig, single_start_label
from .outcomes import WAITING_STEPS, first_box, moving_obstacle
from .paper import computed_margin, literal_margin

__all__ = ["write_report", "write_figures", "FigureDrawing", "claims"]

SNAPSHOTS = {"granularity": (8, 16, 23), "single_rmpc": (8,)}
#: largest relative difference of the mean stage costs at which two methods' costs count as equal
SIMILAR_COST = 0.05


def _sample(runs, method):
    """The sample run of a method: run index 0 (the paper shows one example simulation)."""
    cand = sorted((r for r in runs if r.method == method), key=lambda r: int(r.labels.get("run", 0)))
    return cand[0] if cand else None


class FigureDrawing:
    """The report's figures, drawn in worker processes (one per core) while the study goes on.

    :meth:`start` hands over the figures that need only the main part's sample runs (the animations, the
    snapshots, the scenario) as soon as those runs are loaded; :meth:`finish` adds the figures of the tables
    (cost, solve time, margin sweep) and waits for all.  Use it as a context manager: the workers are shut
    down whatever happens.
    """

    def __init__(self, out: Path, scen, animations: bool = True):
        self.dir, self.scen, self.animations = Path(out) / "figures", scen, animations
        self.dir.mkdir(parents=True, exist_ok=True)
        self._pool, self._futures, self._done = None, [], []

    def __enter__(self) -> FigureDrawing:
        return self

    def __exit__(self, kind, *exc) -> None:
        if self._pool is None:
            return
        if kind is None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        else:  # an error or a Ctrl-C: end the figure workers now, not after the figures they are drawing
            from ..._interrupt import acknowledge
            from ..campaign import _interrupt

            if kind is KeyboardInterrupt:
                acknowledge()

            _interrupt(self._pool, {f: None for f in self._futures})
        self._pool = None

    def _submit(self, jobs: list) -> None:
        if self._pool is None and not self._futures:
            self._pool = _figure_pool()
        if self._pool is None:
            self._done += [f(*args) for f, args in jobs]
        else:
            self._futures += [self._pool.submit(f, *args) for f, args in jobs]

    def start(self, main: list) -> None:
        """The figures of the main part's sample runs and of the scenario."""
        from . import figures as F

        d, scen = self.dir, self.scen
        jobs = [(F.animate_run, (run, scen, d / f"{m}.gif")) for m in METHODS
                if self.animations and (run := _sample(main, m)) is not None]
        jobs.append((F.scenario_figure, (scen, d / "scenario.png")))
        for method, ks in SNAPSHOTS.items():
            run = _sample(main, method)
            if run is not None:
                jobs += [(F.step_figure, (run, scen, k, d / f"{method}_k{k:02d}.png")) for k in ks]
        self._submit(jobs)

    def finish(self, runs_by: dict, outs_by: dict, extra: dict) -> list[Path]:
        """The figures of the tables; waits for every figure and returns their paths."""
        from . import figures as F

        d, scen = self.dir, self.scen
        pairs = list(zip(runs_by["main"], outs_by["main"]))
        by = {m: [r for r, _ in pairs if r.method == m] for m in METHODS}
        costs = {m: [o["padded_cost"] for r, o in pairs if r.method == m] for m in METHODS}
        limit = int(scen.max_steps)
        jobs = [(F.cost_figure, (by, costs, d / "cost.png", limit))]
        if by["single_rsmpc"]:
            jobs.append((F.solve_time_figure, (by, d / "solve_time.png", limit)))
        if "sweep" in extra:
            jobs.append((F.margin_sweep_figure, (extra["sweep"], d / "margin_sweep.png", extra["band"],
                                                 extra["summary"].get("ellipse_margin"), literal_margin(scen),
                                                 computed_margin(scen))))
        self._submit(jobs)
        paths, self._done = self._done + [f.result() for f in self._futures], []
        self._futures = []
        return paths


def write_figures(out: Path, scen, runs_by: dict, outs_by: dict, extra: dict, animations: bool = True) -> list[Path]:
    """Every figure of the report into ``out/figures`` (``outs_by``: the outcomes of ``runs_by``), in worker
    processes (:class:`FigureDrawing`)."""
    with FigureDrawing(out, scen, animations) as drawing:
        drawing.start(runs_by["main"])
        return drawing.finish(runs_by, outs_by, extra)


def _figure_pool():
    """A process pool of one worker per core (``None`` on one core: the figures are drawn in this process), whose
    workers end with the command however it ends (the campaign's worker initializer: they watch their parent)."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    from ..campaign import _worker_init

    workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    if workers < 2:
        return None
    return ProcessPoolExecutor(max_workers=workers, initializer=_worker_init, initargs=(os.getpid(),))


def _yes(ok: bool) -> str:
    return "yes" if ok else "**no**"


def _counts_text(counts: dict) -> str:
    return ", ".join(f"{v} {k}" for k, v in sorted(counts.items())) or "none"


def _join(parts) -> str:
    return " ".join(p for p in parts if p)


# ---------------------------------------------------------------------------------------------- claims
def _fallback_text(m: dict, solver: str) -> str:
    """What the fallback steps of one method were, from their recorded statuses."""
    if not m["fallback_steps"]:
        return ""
    qp = m.get("fallback_qp_status", {})
    parts = [f"{m['fallback_steps']} fallback steps in {m['runs_with_fallback']} runs (controller status:"
             f" {_counts_text(m.get('fallback_status', {}))}; last QP status: {_counts_text(qp)})."]
    if m["infeasible_steps"] == 0:
        limit = "max_iter" in qp
        parts.append(f"No QP was infeasible: {solver} returned"
                     + (" at its iteration limit (status max_iter)" if limit and len(qp) == 1 else
                        f" the statuses {_counts_text(qp)}")
                     + (", a solver effect" if set(qp) <= {"max_iter", "solved_inaccurate"} else "") + ".")
    else:
        parts.append(f"{m['infeasible_steps']} QPs in {m.get('runs_with_infeasible', '?')} runs were infeasible"
                     " (the linearised problem had no solution at the measured state); without a terminal set the"
                     " short robust segment is not guaranteed to stay feasible (paper Section 3.5).")
    streak, unrecovered = m.get("max_fallback_streak"), m.get("runs_ending_in_fallback", 0)
    if streak:
        parts.append(f"At most {streak} consecutive fallback steps"
                     + (f"; {unrecovered} runs ended in a fallback step." if unrecovered else
                        "; every run returned to a feasible plan."))
    return " ".join(parts)


def _passing_rows(summary: dict, extra: dict) -> list[tuple]:
    """Both R+SMPC methods pass in every run without fallback steps or collisions."""
    rows = []
    for name, key in (("Granularity R+SMPC", "granularity"), ("Single-model R+SMPC", "single_rsmpc")):
        m = summary["methods"][key]
        relaxed = m.get("relaxed_steps", 0)
        ok = m["passed"] == m["runs"] and m["fallback_steps"] == 0 and relaxed == 0 and m["collisions"] == 0
        why = "" if ok else _join([f"{m['runs'] - m['passed']} runs did not pass." if m["passed"] < m["runs"] else "",
                                   _fallback_text(m, summary["solver"]),
                                   f"{m['collisions']} runs collided ({', '.join(m['collision_with'])})."
                                   if m["collisions"] else "",
                                   f"{relaxed} steps applied a relaxed plan (every robust row kept, a chance row"
                                   " violated)." if relaxed else "",
                                   "See the margin sweep." if "sweep" in extra and m["infeasible_steps"] else ""])
        rows.append((f"{name} passes the moving obstacle in all runs without feasibility issues",
                     "100 of 100", f"{m['passed']} of {m['runs']} passed; {m['fallback_steps']} fallback steps,"
                     f" {relaxed} relaxed steps,"
                     f" {m['infeasible_steps']} infeasible QPs, {m['collisions']} collisions", _yes(ok), why))
    return rows


def _stochastic_models(scen, method: str) -> str:
    models = [scen.models[s["model"]] for s in scen.methods.get(method, []) if s["kind"] == "stochastic"]
    return ", ".join(f"'{m.name}' ({m.nx} states)" for m in models) or "none"


def _similarity_row(summary: dict, scen) -> tuple:
    """Single-model R+SMPC is similar to granularity R+SMPC in trajectory and cost."""
    g, s = summary["methods"]["granularity"], summary["methods"]["single_rsmpc"]
    sim = summary.get("similarity", {})
    rel = abs(g["mean_stage_cost"] - s["mean_stage_cost"]) / max(s["mean_stage_cost"], 1e-12)
    ok = rel <= SIMILAR_COST and g["passed"] == s["passed"]
    why = "" if ok else _join([
        f"The mean stage costs differ by {100 * rel:.1f} % (equal here: at most {100 * SIMILAR_COST:g} %)."
        if rel > SIMILAR_COST else "",
        f"{g['passed']} vs {s['passed']} runs passed." if g["passed"] != s["passed"] else "",
        f"The stochastic segments run on {_stochastic_models(scen, 'granularity')} and"
        f" {_stochastic_models(scen, 'single_rsmpc')}; see the cost figure."])
    return ("Single-model R+SMPC gives a trajectory and cost similar to granularity R+SMPC",
            "similar trajectory, equal cost (Fig. 5)",
            f"mean stage cost {g['mean_stage_cost']:.2f} vs {s['mean_stage_cost']:.2f} ({100 * rel:.1f} %"
            f" apart); same-seed position gap median {sim.get('median_position_gap', float('nan')):.2f} m,"
            f" max {sim.get('max_position_gap', float('nan')):.2f} m", _yes(ok), why)


def _ways(m: dict) -> str:
    """How a method's runs got past the moving obstacle, from their trajectories (``ways_past_obstacle``)."""
    ways = m.get("ways_past_obstacle") or {}
    return ", ".join(f"{v} {k}" for k, v in sorted(ways.items(), key=lambda kv: -kv[1])) or "-"


def _start_name(summary: dict) -> str:
    return "with the side choice" if summary.get("side_choice", True) else "with a single start"


def _rmpc_pass_row(summary: dict, extra: dict) -> tuple:
    """Single-model RMPC never passes: with the side choice, and with a single start (as fmincon) from two starts."""
    r = summary["methods"]["single_rmpc"]
    ok = r["passed"] == 0
    mode = summary["tightening"]
    margin = summary.get("ellipse_margin")
    where = f"tightening `{mode}`" + (f", robust ellipse margin {margin:g}" if margin is not None else "")
    parts = [f"{_start_name(summary).capitalize()} ({where}) RMPC passes in {r['passed']} of {r['runs']} runs;"
             f" its trajectories pass the moving obstacle: {_ways(r)}."]
    single = {cold: extra.get("single-start", {}).get(single_start_label(mode, cold), {}).get("methods")
              for cold in ColdStart}
    hold, above = single[ColdStart.HOLD], single[ColdStart.ABOVE]
    if hold is not None:
        h = hold["single_rmpc"]
        parts.append(f"With a single start of the sequential-convex iterations (as the paper's fmincon) from the"
                     f" default cold start it passes in {h['passed']} of {h['runs']} ({_ways(h)})"
                     + (f", from a path above the obstacle in {above['single_rmpc']['passed']} of"
                        f" {above['single_rmpc']['runs']}" if above is not None else "") + ".")
        best = max([r["passed"] / max(r["runs"], 1)] + ([above["single_rmpc"]["passed"]
                                                          / max(above["single_rmpc"]["runs"], 1)]
                                                         if above is not None else []))
        if h["passed"] < h["runs"] and best > 0:
            parts.append("The constraints allow passing, so a run that does not pass from the default start ends in"
                         " a local optimum of the iterations, not at an infeasible problem.")
    sweep_pass = sorted({d["margin"] for d in extra.get("sweep", []) if d["method"] == "single_rmpc"
                         and d["pass_rate"] >= extra.get("pass_share", 1.0)})
    if sweep_pass:
        parts.append(f"In the sweep RMPC passes in at least {100 * extra.get('pass_share', 1.0):g} % of the runs at"
                     f" margins {', '.join(f'{x:.3g}' for x in sweep_pass)}.")
    return ("Single-model RMPC never passes the moving obstacle", "0 of 100",
            f"{r['passed']} of {r['runs']} passed ({_start_name(summary)})", _yes(ok), " ".join(parts))


def _where_it_ended(m: dict, scen) -> str:
    """Where a method's runs ended, relative to the box and the obstacle, from the summary."""
    box = first_box(scen)
    fp = m.get("mean_final_position") or [float("nan")] * 2
    if box is None or not np.all(np.isfinite(fp)):
        return ""
    side = ("left of the box" if fp[0] < box.lower[0] else "right of the box" if fp[0] > box.upper[0] else
            "below the box" if fp[1] < box.lower[1] else "above the box")
    return (f"The mean final position ({fp[0]:.1f}, {fp[1]:.2f}) is {side} (x from {box.lower[0]:g} to"
            f" {box.upper[0]:g}, y from {box.lower[1]:g} to {box.upper[1]:g}); {m['runs'] - m['overtook']} of"
            f" {m['runs']} runs ended behind the obstacle.")


def _rmpc_rows(summary: dict, scen, extra: dict) -> list[tuple]:
    """RMPC never passes, stops in front of the box, and its cost stays higher."""
    g, r = summary["methods"]["granularity"], summary["methods"]["single_rmpc"]
    rows = [_rmpc_pass_row(summary, extra)]
    ok = r["stopped_before_box"] == r["runs"]
    fp = r.get("mean_final_position") or [float("nan")] * 2
    why = "" if ok else _join([
        "RMPC does not pass, but it does not stop in front of the box either:" if r["passed"] == 0 else "",
        f"{r['runs'] - r['stopped_before_box']} runs did not end behind the obstacle and left of the box.",
        _where_it_ended(r, scen),
        f"The paper shows RMPC only at step k = {', '.join(map(str, SNAPSHOTS['single_rmpc']))}."])
    rows.append(("Single-model RMPC stops in front of the static box", "yes (Fig. 4)",
                 f"{r['stopped_before_box']} of {r['runs']} runs ended behind the obstacle and left of the box;"
                 f" {r.get('runs_waiting_before_box', 0)} stood >= {WAITING_STEPS * scen.dt:g} s in front of it;"
                 f" mean final position ({fp[0]:.1f}, {fp[1]:.2f})", _yes(ok), why))
    ok = r["mean_stage_cost"] > g["mean_stage_cost"]
    rows.append(("RMPC's cost stays higher than granularity R+SMPC's", "yes (Fig. 5)",
                 f"mean stage cost {r['mean_stage_cost']:.2f} vs {g['mean_stage_cost']:.2f}", _yes(ok), ""))
    return rows


def _prediction_variables(scen, method: str) -> int:
    """States and inputs of every segment of a method's horizon (the size of its QP's main block)."""
    h = scen.horizon(method)
    return sum((s.steps + 1) * s.model.nx + s.steps * s.model.nu for s in h.segments)


def _timing_rows(summary: dict, scen) -> list[tuple]:
    """The solve-time ratio of the two R+SMPC methods, and the time per step."""
    g, s = summary["methods"]["granularity"], summary["methods"]["single_rsmpc"]
    solver = summary["solver"]
    T = summary["solve_time_ratio"]
    paper_ratio = float(scen.paper.get("time_ratio", float("nan")))
    ok = T <= paper_ratio
    vg, vs = _prediction_variables(scen, "granularity"), _prediction_variables(scen, "single_rsmpc")
    why = "" if ok else (
        f"The coarse model shrinks the prediction variables to {vg} from {vs} ({100 * vg / vs:.0f} %); with"
        f" {solver} the mean QP iterations per step are {g.get('mean_qp_iterations', float('nan')):.1f} vs"
        f" {s.get('mean_qp_iterations', float('nan')):.1f}, and the time per step is {100 * T:.0f} % of the"
        f" single model's, not {100 * paper_ratio:.0f} %.")
    rows = [(f"Granularity R+SMPC needs {100 * paper_ratio:.0f} % of the single-model R+SMPC computation time",
             f"{100 * paper_ratio:.0f} %",
             f"{100 * T:.0f} % (means over all steps: {1e3 * g['mean_solve_time_s']:.2f} ms vs"
             f" {1e3 * s['mean_solve_time_s']:.2f} ms)", _yes(ok), why)]
    step = scen.paper.get("step_time_s")
    if step is not None:
        rows.append(("Time per step (MATLAB fmincon, single-model R+SMPC)", f"{step:g} s",
                     f"{1e3 * s['mean_solve_time_s']:.2f} ms mean, {1e3 * s['median_solve_time_s']:.2f} ms median"
                     f" (granmpc, {solver})", "n/a", "Different software and machine; shown for scale."))
    return rows


def _fmt(v) -> str:
    if isinstance(v, list | tuple):
        return "(" + ", ".join(_fmt(x) for x in v) + ")"
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def _implied(scen, rep: dict) -> dict:
    """The margins h_Z the published values imply against the scenario's untightened constraints."""
    name = rep["model"]
    m = scen.models[name]
    X, U, _ = scen.sets[name]
    P = scen.paper
    iv, iy = m.state_names.index("vx"), m.state_names.index("py")
    h_v = float(X.upper[iv] - P["velocity_max"])
    h_p = float(P["py_bounds"][0] - X.lower[iy])
    return {"h_KZ": float(U.upper[0] - P["input_max"]), "h_v": h_v, "h_p": h_p,
            "state_norm": float(np.sqrt(2 * (h_p**2 + h_v**2))), "v_bound": float(X.upper[iv]),
            "u_bound": float(U.upper[0]), "py": (float(X.lower[iy]), float(X.upper[iy]))}


def _readings_give(rep: dict, key: str, value) -> list[str]:
    """The disturbance readings whose computed ``key`` equals the published ``value`` (to 0.01)."""
    return [name for name, r in rep["readings"].items() if r["tightened"].get(key) is not None
            and np.allclose(np.asarray(r["tightened"][key], float), np.asarray(value, float), atol=0.01)]


def _published_explanations(scen, rep: dict) -> dict[str, str]:
    """Why a published tightened value differs from the computed one, from the computed numbers."""
    imp = _implied(scen, rep)
    gives = _readings_give(rep, "input_max", scen.paper["input_max"])
    hz = rep["readings"]["scenario"]["hZ"]
    box = first_box(scen)
    axes = np.asarray(scen.paper["ellipse_axes"], float)
    ell = moving_obstacle(scen)
    true_axis = float(ell.semi_axes[0]) if ell is not None else 1.0
    mode = scen.tightening.get("robust_obstacles", "support")
    grow = np.asarray(scen.paper["box"][1], float) - box.upper if box is not None else np.full(2, np.nan)
    per_axis = next((o["support_along_axes"] for o in rep["readings"]["scenario"]["tightened"]["obstacles"]
                     if box is not None and o["name"] == box.name), None)
    return {
        "input_max": f"Computed: |a| <= {imp['u_bound']:g} - h_KZ. The published value implies h_KZ ="
                     f" {imp['h_KZ']:.2f}; " + (f"the reading {', '.join(gives)} gives it." if gives else
                                             f"none of the {len(rep['readings'])} disturbance readings gives it"
                                             " with the printed K."),
        "velocity_max": f"Computed: {imp['v_bound']:g} - h_Z(v) with h_Z(v) = {hz['vx']:.3f}. The published value"
                        f" implies h_Z(v) = {imp['h_v']:.2f}.",
        "py_bounds": f"Computed: bounds ({imp['py'][0]:g}, {imp['py'][1]:g}) moved by h_Z(p_y) = {hz['py']:.3f}."
                     f" The published values imply h_Z(p_y) = {imp['h_p']:.2f}.",
        "ellipse_axes": f"The published {_fmt(axes.tolist())} is {true_axis:g} + max ||z|| over the full state of a"
                        f" Z with h_Z(p) = {imp['h_p']:.2f} and h_Z(v) = {imp['h_v']:.2f}: {true_axis:g} +"
                        f" sqrt(2 ({imp['h_p']:.2f}^2 + {imp['h_v']:.2f}^2)) = {true_axis + imp['state_norm']:.2f},"
                        " i.e. it mixes velocity into a position margin; granmpc (robust_obstacles ="
                        f" {mode}) " + ("tightens each halfspace by the support function of C Z (positions only)."
                                        if mode == "support" else "enlarges the ellipse by max ||z||."),
        "box": f"The published corners grow the box by {_fmt(grow.round(3).tolist())}; computed: grown by h_Z"
               f" along each axis, {_fmt(per_axis) if per_axis is not None else '-'}.",
    }


def _published_value_rows(scen) -> list[tuple]:
    """Each published tightened value beside the two computed readings."""
    rep = tightening_report(scen)
    P = scen.paper
    vel = rep["readings"]["scenario"]["tightened"]
    allr = rep["readings"].get("all_states", {}).get("tightened", {})
    expl = _published_explanations(scen, rep)
    labels = {"input_max": "|a_nom| <=", "velocity_max": "|v_nom| <=", "py_bounds": "p_y,nom in",
              "ellipse_axes": "robust ellipse a = b", "box": "robust box corners"}
    rows = []
    for key, lab in labels.items():
        pv, cv = P.get(key), vel.get(key)
        same = cv is not None and np.allclose(np.asarray(pv, float), np.asarray(cv, float), atol=0.01)
        rows.append((f"Published tightened value {lab}", _fmt(pv),
                     f"{_fmt(cv)} (d on vx, vy); {_fmt(allr.get(key, '-'))} (d on all states)", _yes(same),
                     "" if same else expl[key]))
    return rows


def _literal_deadline(scen) -> tuple[float, float, float]:
    """Why the literal values block: (x where the robust box starts, latest time to be there, earliest arrival).

    To pass between the robust ellipse (published semi-axes ``(a, b)``, centre ``c0 + v t`` on
    ``y = c_y``) and the robust box (lower-left corner ``(x_b, y_b)``), the robot at ``(x_b, y_b)``
    must be outside the ellipse: ``x_b - c_x(t) >= a sqrt(1 - ((y_b - c_y) / b)^2)``.  From rest
    with ``|a_x| <= input_max`` and ``|v_x| <= velocity_max`` (accelerate, then coast) it needs
    ``v / a + (x_b - x_0 - v^2 / (2 a)) / v`` seconds (if it reaches the speed limit).
    """
    P = scen.paper
    ell = moving_obstacle(scen)
    (xb, yb), _ = P["box"]
    a, b = np.asarray(P["ellipse_axes"], float)
    dx = a * np.sqrt(max(0.0, 1 - ((yb - ell.center[1]) / b) ** 2))
    deadline = (xb - dx - ell.center[0]) / ell.velocity[0]
    acc, vmax = float(P["input_max"]), float(P["velocity_max"])
    dist = xb - float(scen.initial_state[0])
    ramp = vmax**2 / (2 * acc)
    needed = vmax / acc + (dist - ramp) / vmax if dist > ramp else float(np.sqrt(2 * dist / acc))
    return float(xb), float(deadline), float(needed)


def _literal_row(summary: dict, scen, extra: dict) -> list[tuple]:
    """With every published value as printed, do the R+SMPC methods pass?"""
    lit = extra.get("paper-literal")
    if lit is None:
        return []
    L = lit["methods"]
    lg = L["granularity"]
    xb, deadline, needed = _literal_deadline(scen)
    P = scen.paper
    ell = moving_obstacle(scen)
    limit = int(extra.get("max_steps") or scen.max_steps)  # the study's step limit
    horizon_s = limit * scen.dt
    fpl = lg.get("mean_final_position") or [float("nan")] * 2
    why = _join([
        f"To be ahead of the obstacle where the robust box starts (x = {xb:g}) the robot would"
        f" have to get there by t = {deadline:.1f} s; from rest with |a| <= {P['input_max']:g} and |v| <="
        f" {P['velocity_max']:g} it needs {needed:.1f} s.",
        f"Measured for granularity R+SMPC: {lg.get('runs_waiting_before_box', 0)} of {lg['runs']} runs stand"
        f" >= {WAITING_STEPS * scen.dt:g} s in front of the box (what the paper reports for RMPC);"
        f" {lg['reached_target']} reach the target within {horizon_s:g} s (mean final position ({fpl[0]:.1f},"
        f" {fpl[1]:.2f}); the obstacle is at x = {ell.centers([limit])[0, 0]:g} at {horizon_s:g} s);"
        f" {lg['infeasible_steps']} infeasible QPs."])
    ab = extra.get("single-start", {}).get(single_start_label("paper-literal", ColdStart.ABOVE), {}).get("methods")
    if ab is not None:
        passes = ", ".join(f"{m} passes {ab[m]['passed']} of {ab[m]['runs']}" for m in METHODS)
        why += (f" Started from a path above the obstacle, {passes}"
                + (": no start passes, so the block is not a local optimum of the solver."
                   if not any(ab[m]["passed"] for m in METHODS) else "."))
    ok = lg["passed"] == lg["runs"]
    return [("With every published value as printed (--tightening paper-literal) the R+SMPC methods pass",
             "100 of 100", f"granularity {lg['passed']} of {lg['runs']},"
             f" single R+SMPC {L['single_rsmpc']['passed']} of {L['single_rsmpc']['runs']},"
             f" RMPC {L['single_rmpc']['passed']} of {L['single_rmpc']['runs']}", _yes(ok), why)]


def claims(summary: dict, scen, extra: dict) -> list[tuple[str, str, str, str, str]]:
    """Rows (claim, paper, measured, holds, explanation) of the report's claim table."""
    return (_passing_rows(summary, extra) + [_similarity_row(summary, scen)] + _rmpc_rows(summary, scen, extra)
            + _timing_rows(summary, scen) + _published_value_rows(scen) + _literal_row(summary, scen, extra))


# ---------------------------------------------------------------------------------------------- report.md
def _table(head, rows) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(out)


def _header(summary: dict, scen, extra: dict, config: StudyConfig) -> list[str]:
    margin = summary.get("ellipse_margin")
    ell = moving_obstacle(scen)
    true_axis = float(ell.semi_axes[0]) if ell is not None else 1.0
    published = _fmt(scen.paper.get("ellipse_axes", "-"))
    mode = "" if config.disturbance is DisturbanceMode.UNIFORM else f"; disturbance `{config.disturbance}`"
    lines = [f"Tightening: `{summary['tightening']}`"
             + (f" with robust ellipse margin {margin:g} (semi-axes {true_axis + margin:g}; the paper publishes"
                f" {published})" if margin is not None else "")
             + f"; QP back-end `{summary['solver']}`{mode}; {summary['runs']} runs per method;"
             f" simulation time of this invocation {extra.get('wall_time_s', 0):.0f} s (runs saved by earlier"
             " invocations are reused).", ""]
    if margin is not None:
        lit = extra.get("paper-literal", {}).get("methods")
        why = ""
        if lit is not None:
            counts = ", ".join(f"{m} passes {lit[m]['passed']} of {lit[m]['runs']}" for m in METHODS)
            why = f": with every published value as printed {counts} (the `paper-literal` row)"
        lines += [f"**Deviation from the paper.** The published robust ellipse {published} is replaced by"
                  f" {true_axis + margin:g}{why}; see the sweep below. All other published tightened values are"
                  " used as printed; the tube set Z of the initial constraint is computed from D.", ""]
    lines += [f"Controllers: {_start_name(summary)} (each obstacle's side chosen from several starts, the library's"
              " default)" if summary.get("side_choice", True) else
              "Controllers: a single start of the sequential-convex iterations (no side choice).", ""]
    return lines


def _summary_section(summary: dict) -> list[str]:
    M = summary["methods"]
    head = ["method", "runs", "passed", "collisions", "inputs outside U", "infeasible QPs", "fallback steps",
            "relaxed steps", "stopped before box", "mean solve [ms]", "median solve [ms]", "mean stage cost"]
    rows = [[m, M[m]["runs"], M[m]["passed"], M[m]["collisions"], M[m]["input_violation_steps"],
             M[m]["infeasible_steps"], M[m]["fallback_steps"], M[m].get("relaxed_steps", 0),
             M[m]["stopped_before_box"], f"{1e3 * M[m]['mean_solve_time_s']:.2f}",
             f"{1e3 * M[m]['median_solve_time_s']:.2f}", f"{M[m]['mean_stage_cost']:.2f}"] for m in METHODS]
    return ["## Summary (`summary.json`)", "", _table(head, rows), "",
            f"Solve-time ratio granularity / single-model R+SMPC (means): {summary['solve_time_ratio']:.3f}", ""]


def _other_modes_section(summary: dict, extra: dict) -> list[str]:
    others = dict(summary.get("other_tightening_modes", {}))
    for label, S in extra.get("single-start", {}).items():
        others[label] = S
    if not others:
        return []
    rows = []
    for mode, S in others.items():
        for m in METHODS:
            x = S["methods"][m]
            rows.append([mode, m, x["runs"], x["passed"], x["collisions"], x["input_violation_steps"],
                         x["fallback_steps"], x.get("relaxed_steps", 0), x["stopped_before_box"], _ways(x),
                         f"{x['mean_stage_cost']:.2f}"])
    return ["## Other tightening modes, and a single start of the iterations", "",
            _table(["tightening", "method", "runs", "passed", "collisions", "inputs outside U", "fallback steps",
                    "relaxed steps",
                    "stopped before box", "way past the obstacle", "mean stage cost"], rows), ""]


def _sweep_cell(d: dict) -> str:
    notes = [f"{d[k]} {label}" for k, label in (("runs_with_fallback", "fb"), ("collisions", "coll"),
                                                  ("input_violation_steps", "u∉U")) if d.get(k)]
    return f"{d['passed']}/{d['runs']}" + (f" ({', '.join(notes)})" if notes else "")


def _sweep_section(summary: dict, extra: dict) -> list[str]:
    if "sweep" not in extra:
        return []
    table, margin = extra["sweep"], summary.get("ellipse_margin")
    rows = []
    for mg in sorted({d["margin"] for d in table}):
        cells = {d["method"]: d for d in table if d["margin"] == mg}
        rows.append([f"{mg:.3g}"] + [_sweep_cell(cells[m]) for m in METHODS] + ["yes" if mg in extra["band"] else ""])
    share = 100 * extra["pass_share"]
    closest = extra.get("closest_passing_margin")
    lit = extra.get("literal_margin")
    all_pass = [mg for mg in sorted({d["margin"] for d in table})
                if all(d["pass_rate"] >= extra["pass_share"] for d in table if d["margin"] == mg)]
    notes = [f"Band (the paper's contrast: both R+SMPC methods pass in at least {share:g} % of the runs, RMPC in"
             f" none): {', '.join(f'{b:g}' for b in extra['band']) or 'empty'}."]
    if all_pass:
        notes.append(f"All three methods pass in at least {share:g} % of the runs at margins"
                     f" {', '.join(f'{b:g}' for b in all_pass)}.")
    if closest is not None and lit is not None:
        notes.append(f"The margin nearest the published {lit:.3g} at which both R+SMPC methods pass in at least"
                     f" {share:g} % of the runs without a fallback step in any: {closest:g}.")
    if margin is not None:
        notes.append(f"This study's margin: {margin:g}"
                     + (" (inside the band)." if margin in extra["band"] else
                        " (the margin nearest the published one at which both R+SMPC methods pass)."
                        if closest is not None and abs(margin - closest) < 1e-9 else
                        " (**neither in the band nor the margin nearest the published one that passes**)."))
    return ["## Where the paper's numbers lead: sweep of the robust ellipse margin", "",
            "Pass counts per margin (other values as published; `fb`: runs with fallback steps, `coll`: runs with"
            " a collision, `u∉U`: steps whose input left the actuator limits).", "",
            _table(["margin", *METHODS, "in band"], rows), "", " ".join(notes), "",
            "![margin sweep](figures/margin_sweep.png)", ""]


def _figures_section(out: Path) -> list[str]:
    lines = ["## Figures", ""]
    for name, cap in (("scenario", "Setup"), ("granularity_k08", "Granularity R+SMPC, k = 8"),
                      ("granularity_k16", "k = 16"), ("granularity_k23", "k = 23"),
                      ("single_rmpc_k08", "Single-model RMPC, k = 8"), ("cost", "Mean stage cost per step"),
                      ("solve_time", "Solve time per step, normalised")):
        if (out / "figures" / f"{name}.png").exists():
            lines += [f"![{cap}](figures/{name}.png)", ""]
    for m in METHODS:
        if (out / "figures" / f"{m}.gif").exists():
            lines += [f"![{m} animation](figures/{m}.gif)", ""]
    return lines


def write_report(out: Path, scen, runs_by: dict, outs_by: dict, summary: dict, extra: dict,
                 config: StudyConfig, drawing: FigureDrawing | None = None) -> Path:
    """Write ``report.md`` (and, with ``config.figures``, the figures) into ``out``; ``drawing``: the figures
    started already (:meth:`FigureDrawing.start`), finished here."""
    out = Path(out)
    if drawing is not None:
        drawing.finish(runs_by, outs_by, extra)
    elif config.figures:
        write_figures(out, scen, runs_by, outs_by, extra, config.draw_animations)
    lines = ["# Reproduction of Brüdigam et al. (IFAC 2020), Section 4", ""]
    lines += _header(summary, scen, extra, config)
    lines += ["## The paper's claims", "", _table(["claim", "paper", "measured", "holds", "explanation"],
                                                  claims(summary, scen, extra)), ""]
    lines += _summary_section(summary) + _other_modes_section(summary, extra) + _sweep_section(summary, extra)
    lines += _figures_section(out)
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
