"""``report.md`` and the figures of ``granmpc reproduce``: every claim of the paper beside its measurement.

Every number written here comes from the recorded runs (``summary`` and the sweep table are
computed from the Parquet files by :mod:`granmpc.reproduce`) or from the library's tightening
(:func:`granmpc.report_sets.tightening_report`); the paper's values come from the scenario's
``[paper]`` table.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .paper import METHODS, computed_margin, literal_margin
from .tightening_report import tightening_report

__all__ = ["write_report", "write_figures", "claims"]

SNAPSHOTS = {"granularity": (8, 16, 23), "single_rmpc": (8,)}


def _sample(runs, method):
    """The sample run of a method: run index 0 (the paper shows one example simulation)."""
    cand = sorted((r for r in runs if r.method == method), key=lambda r: int(r.labels.get("run", 0)))
    return cand[0] if cand else None


def write_figures(out: Path, scen, runs_by: dict, extra: dict, animations: bool = True) -> list[Path]:
    from . import figures as F
    from .reproduce import outcome

    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    made = [F.scenario_figure(scen, fig_dir / "scenario.png")]
    main = runs_by["main"]
    for method, ks in SNAPSHOTS.items():
        run = _sample(main, method)
        if run is None:
            continue
        for k in ks:
            made.append(F.step_figure(run, scen, k, fig_dir / f"{method}_k{k:02d}.png"))
    by = {m: [r for r in main if r.method == m] for m in METHODS}
    costs = {m: [outcome(r, scen)["padded_cost"] for r in by[m]] for m in METHODS}
    limit = int(scen.max_steps)
    made.append(F.cost_figure(by, costs, fig_dir / "cost.png", limit))
    if by["single_rsmpc"]:
        made.append(F.solve_time_figure(by, fig_dir / "solve_time.png", limit))
    if "sweep" in extra:
        made.append(F.margin_sweep_figure(extra["sweep"], fig_dir / "margin_sweep.png", extra["band"],
                                          extra["summary"].get("ellipse_margin"), literal_margin(scen),
                                          computed_margin(scen)))
    if animations:
        for m in METHODS:
            run = _sample(main, m)
            if run is not None:
                made.append(F.animate_run(run, scen, fig_dir / f"{m}.gif"))
    return made


def _yes(ok: bool) -> str:
    return "yes" if ok else "**no**"


def claims(summary: dict, scen, extra: dict) -> list[tuple[str, str, str, str, str]]:
    """Rows (claim, paper, measured, holds, explanation) of the report's claim table."""
    M = summary["methods"]
    g, s, r = M["granularity"], M["single_rsmpc"], M["single_rmpc"]
    sim = summary.get("similarity", {})
    rows = []

    above = extra.get("cold-start-above", {})
    ab_main = above.get(summary["tightening"], {}).get("methods") if above else None
    ab_lit = above.get("paper-literal", {}).get("methods") if above else None

    def fallback_text(m):
        st = ", ".join(f"{v} {k}" for k, v in sorted(m.get("fallback_qp_status", {}).items()))
        return f"{m['fallback_steps']} fallback steps in {m['runs_with_fallback']} runs (last QP status: {st})"

    def passing(name, m):
        ok = m["passed"] == m["runs"] and m["fallback_steps"] == 0 and m["collisions"] == 0
        why = ""
        if not ok:
            parts = []
            if m["passed"] < m["runs"]:
                parts.append(f"{m['runs'] - m['passed']} runs did not pass.")
            if m["fallback_steps"]:
                parts.append(fallback_text(m) + ".")
                if m["infeasible_steps"] == 0:
                    parts.append("No QP was infeasible: OSQP stopped at its iteration limit, a solver effect;"
                                 " the controller applied its fallback (the shifted tail of the last plan) and"
                                 " recovered at the next step.")
                else:
                    parts.append("Infeasible QPs: without a terminal set the short robust segment is not"
                                 " recursively feasible (paper Section 3.5); see the margin sweep.")
            why = " ".join(parts)
        rows.append((f"{name} passes the moving obstacle in all runs without feasibility issues",
                     "100 of 100", f"{m['passed']} of {m['runs']} passed; {m['fallback_steps']} fallback steps,"
                     f" {m['infeasible_steps']} infeasible QPs, {m['collisions']} collisions", _yes(ok), why))

    passing("Granularity R+SMPC", g)
    passing("Single-model R+SMPC", s)
    rel = abs(g["mean_stage_cost"] - s["mean_stage_cost"]) / max(s["mean_stage_cost"], 1e-12)
    ok = rel <= 0.05 and g["passed"] == s["passed"]
    rows.append(("Single-model R+SMPC gives a trajectory and cost similar to granularity R+SMPC",
                 "similar trajectory, equal cost (Fig. 5)",
                 f"mean stage cost {g['mean_stage_cost']:.2f} vs {s['mean_stage_cost']:.2f} ({100 * rel:.1f} %"
                 f" apart); same-seed position gap median {sim.get('median_position_gap', float('nan')):.2f} m,"
                 f" max {sim.get('max_position_gap', float('nan')):.2f} m",
                 _yes(ok), "" if ok else "The two stochastic segments differ in their dynamics and noise model;"
                 " see the cost figure."))
    ok = r["passed"] == 0
    why = "" if ok else "With this tightening the robust ellipse is small enough for RMPC to overtake; see the sweep."
    if ab_main is not None and r["passed"] < r["runs"]:
        a = ab_main["single_rmpc"]
        why += (f" Started from a path above the obstacle (cold start `above`) RMPC passes in {a['passed']} of"
                f" {a['runs']} runs" + (": robust constraints over the whole horizon do allow passing here; with the"
                                        " default cold start the first plan stays behind the obstacle and the"
                                        " sequential-convex iterations keep that local optimum."
                                        if a["passed"] else "."))
    rows.append(("Single-model RMPC never passes the moving obstacle", "0 of 100",
                 f"{r['passed']} of {r['runs']} passed", _yes(ok), why.strip()))
    ok = r["stopped_before_box"] == r["runs"]
    fp = r.get("mean_final_position") or [float("nan")] * 2
    rows.append(("Single-model RMPC stops in front of the static box", "yes (Fig. 4)",
                 f"{r['stopped_before_box']} of {r['runs']} runs ended behind the obstacle and left of the box;"
                 f" {r.get('runs_waiting_before_box', 0)} stood >= 1 s in front of it; mean final position"
                 f" ({fp[0]:.1f}, {fp[1]:.2f})", _yes(ok),
                 "" if ok else "RMPC does not pass, but it does not stop either: it follows the obstacle at a"
                 " distance through the gap below the box (the mean final position is behind the obstacle, right of"
                 " the box's left edge). The paper's text shows only step k = 8."))
    ok = r["mean_stage_cost"] > g["mean_stage_cost"]
    rows.append(("RMPC's cost stays higher than granularity R+SMPC's", "yes (Fig. 5)",
                 f"mean stage cost {r['mean_stage_cost']:.2f} vs {g['mean_stage_cost']:.2f}", _yes(ok), ""))
    T = summary["solve_time_ratio"]
    ok = T <= 0.73
    rows.append(("Granularity R+SMPC needs 73 % of the single-model R+SMPC computation time", "73 %",
                 f"{100 * T:.0f} % (means over all steps: {1e3 * g['mean_solve_time_s']:.2f} ms vs"
                 f" {1e3 * s['mean_solve_time_s']:.2f} ms)", _yes(ok),
                 "" if ok else "granmpc's sparse QP grows only linearly with the horizon and the long segment"
                 " is a small part of it; the coarse model saves less than in the paper's dense fmincon NLP."))
    rows.append(("Time per step (MATLAB fmincon, single-model R+SMPC)", "3.2 s",
                 f"{1e3 * s['mean_solve_time_s']:.2f} ms mean, {1e3 * s['median_solve_time_s']:.2f} ms median"
                 " (granmpc, OSQP)", "n/a", "Different software and machine; shown for scale."))
    # published tightened values vs computed
    rep = tightening_report(scen)
    P = scen.paper
    vel = rep["readings"]["scenario"]["tightened"]
    allr = rep["readings"].get("all_states", {}).get("tightened", {})
    expl = {
        "input_max": "Computed from Z: |a| <= 3 - h_KZ. No box D on any subset of the states gives 1.73 with the"
                     " printed K.",
        "velocity_max": "Computed: 3 - h_Z(v). The published 2.26 implies h_Z(v) = 0.74.",
        "py_bounds": "Computed: bounds moved by h_Z(p_y). The published values imply h_Z(p_y) = 0.28.",
        "ellipse_axes": "The published 2.10 is 1 + max ||z|| over the full state of a Z with h_Z(p) = 0.28 and"
                        " h_Z(v) = 0.74 (1 + sqrt(2 (0.28^2 + 0.74^2)) = 2.12), i.e. it mixes velocity"
                        " into a position margin; granmpc tightens each halfspace by the support function of"
                        " C Z (positions only).",
        "box": "Computed: the enlarged box grown by h_Z along each axis.",
    }
    labels = {"input_max": "|a_nom| <=", "velocity_max": "|v_nom| <=", "py_bounds": "p_y,nom in",
              "ellipse_axes": "robust ellipse a = b", "box": "robust box corners"}

    def f(v):
        if isinstance(v, list):
            return "(" + ", ".join(f(x) for x in v) + ")"
        return f"{v:.3g}" if isinstance(v, float) else str(v)

    for key, lab in labels.items():
        pv, cv = P.get(key), vel.get(key)
        same = cv is not None and np.allclose(np.asarray(pv, float), np.asarray(cv, float), atol=0.01)
        rows.append((f"Published tightened value {lab}", f(pv),
                     f"{f(cv)} (d on vx, vy); {f(allr.get(key, '-'))} (d on all states)", _yes(same),
                     "" if same else expl[key]))
    lit = extra.get("paper-literal")
    if lit is not None:
        L = lit["methods"]
        lg = L["granularity"]
        fpl = lg.get("mean_final_position") or [float("nan")] * 2
        why = ("Issue 3 item 6: to be ahead of the obstacle where the box region starts (x = 10.2) the robot would"
               " have to get there by t = 4.1 s; from rest with |a| <= 1.73 and |v| <= 2.26 it needs 5.2 s."
               f" Measured for granularity R+SMPC: {lg.get('runs_waiting_before_box', 0)} of {lg['runs']} runs stand"
               " >= 1 s in front of the box (what the paper reports for RMPC), then follow the obstacle below the"
               f" box; {lg['reached_target']} reach the target within 20 s (mean final position ({fpl[0]:.1f},"
               f" {fpl[1]:.2f}), beside the obstacle at x = 18); {lg['infeasible_steps']} infeasible QPs.")
        if ab_lit is not None:
            why += (" Started from a path above the obstacle, "
                    + ", ".join(f"{m} passes {ab_lit[m]['passed']} of {ab_lit[m]['runs']}" for m in METHODS)
                    + ": not a local optimum of the solver.")
        rows.append(("With every published value as printed (--tightening paper-literal) the R+SMPC methods pass",
                     "100 of 100", f"granularity {L['granularity']['passed']} of {L['granularity']['runs']},"
                     f" single R+SMPC {L['single_rsmpc']['passed']} of {L['single_rsmpc']['runs']},"
                     f" RMPC {L['single_rmpc']['passed']} of {L['single_rmpc']['runs']}",
                     _yes(L["granularity"]["passed"] == L["granularity"]["runs"]), why))
    return rows


def _table(head, rows) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(out)


def write_report(out: Path, scen, runs_by: dict, summary: dict, extra: dict, figures: bool = True,
                 animations: bool = True) -> Path:
    """Write ``report.md`` (and the figures) into ``out``."""
    out = Path(out)
    if figures:
        write_figures(out, scen, runs_by, extra, animations)
    M = summary["methods"]
    lines = ["# Reproduction of Brüdigam et al. (IFAC 2020), Section 4", ""]
    margin = summary.get("ellipse_margin")
    lines += [f"Tightening: `{summary['tightening']}`"
              + (f" with robust ellipse margin {margin:g} (semi-axes {1 + margin:g}; the paper publishes 2.10)"
                 if margin is not None else "")
              + f"; QP back-end `{summary.get('solver', 'osqp')}`; {summary['runs']} runs per method;"
              " simulation time of this invocation"
              f" {extra.get('wall_time_s', 0):.0f} s (runs saved by earlier invocations are reused).", ""]
    if margin is not None:
        lines += ["**Deviation from the paper.** The published robust ellipse a = b = 2.10 is replaced by"
                  f" {1 + margin:g}: read literally, the published values leave no way past the obstacle (see"
                  " the sweep below and the `paper-literal` row). All other published tightened values are"
                  " used as printed; the tube set Z of the initial constraint is computed from D.", ""]
    lines += ["## The paper's claims", "", _table(["claim", "paper", "measured", "holds", "explanation"],
                                                  claims(summary, scen, extra)), ""]
    head = ["method", "runs", "passed", "collisions", "infeasible QPs", "fallback steps", "stopped before box",
            "mean solve [ms]", "median solve [ms]", "mean stage cost"]
    rows = [[m, M[m]["runs"], M[m]["passed"], M[m]["collisions"], M[m]["infeasible_steps"], M[m]["fallback_steps"],
             M[m]["stopped_before_box"], f"{1e3 * M[m]['mean_solve_time_s']:.2f}",
             f"{1e3 * M[m]['median_solve_time_s']:.2f}", f"{M[m]['mean_stage_cost']:.2f}"] for m in METHODS]
    lines += ["## Summary (`summary.json`)", "", _table(head, rows), "",
              f"Solve-time ratio granularity / single-model R+SMPC (means): {summary['solve_time_ratio']:.3f}", ""]
    others = dict(summary.get("other_tightening_modes", {}))
    for mode, S in extra.get("cold-start-above", {}).items():
        others[f"{mode}, cold start above"] = S
    if others:
        lines += ["## Other tightening modes and the cold start above the obstacle", ""]
        rows = []
        for mode, S in others.items():
            for m in METHODS:
                x = S["methods"][m]
                rows.append([mode, m, x["runs"], x["passed"], x["collisions"], x["fallback_steps"],
                             x["stopped_before_box"], f"{x['mean_stage_cost']:.2f}"])
        lines += [_table(["tightening", "method", "runs", "passed", "collisions", "fallback steps",
                          "stopped before box", "mean stage cost"], rows), ""]
    if "sweep" in extra:
        table = extra["sweep"]
        margins = sorted({d["margin"] for d in table})
        rows = []
        for mg in margins:
            cells = {d["method"]: d for d in table if d["margin"] == mg}
            rows.append([f"{mg:.3g}"] + [f"{cells[m]['passed']}/{cells[m]['runs']}"
                                          + (f" ({cells[m]['runs_with_fallback']} fb)"
                                             if cells[m]["runs_with_fallback"] else "") for m in METHODS]
                        + ["yes" if mg in extra["band"] else ""])
        lines += ["## Where the paper's numbers lead: sweep of the robust ellipse margin", "",
                  "Pass counts per margin (other values as published; `fb`: runs with fallback steps). The band"
                  " is where both R+SMPC methods pass in at least 90 % of the runs and RMPC in none.", "",
                  _table(["margin", *METHODS, "in band"], rows), "",
                  f"Band: {', '.join(f'{b:g}' for b in extra['band']) or 'empty'}; default margin {margin}"
                  + (" (inside the band)" if margin in extra["band"] else " (**not inside the measured band**)"
                     if margin is not None else ""), "",
                  "![margin sweep](figures/margin_sweep.png)", ""]
    lines += ["## Figures", ""]
    for name, cap in (("scenario", "Setup"), ("granularity_k08", "Granularity R+SMPC, k = 8"),
                      ("granularity_k16", "k = 16"), ("granularity_k23", "k = 23"),
                      ("single_rmpc_k08", "Single-model RMPC, k = 8"), ("cost", "Mean stage cost per step"),
                      ("solve_time", "Solve time per step, normalised")):
        if (out / "figures" / f"{name}.png").exists():
            lines += [f"![{cap}](figures/{name}.png)", ""]
    for m in METHODS:
        if (out / "figures" / f"{m}.gif").exists():
            lines += [f"![{m} animation](figures/{m}.gif)", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
