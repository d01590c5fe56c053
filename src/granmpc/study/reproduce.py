"""``granmpc reproduce``: the paper's simulation study (Section 4) from one command.

Parts, each a campaign of :mod:`granmpc.campaign` in its own folder ``DIR/<part>/runs``:

* ``main``: every method ``runs`` times under the chosen tightening mode (default ``paper``);
* ``sweep``: the robust ellipse margin swept over a grid (``sweep_runs`` runs per margin and
  method, paper values otherwise), to find the band of margins in which both R+SMPC methods pass
  and single-model RMPC does not (issue 3, item 6); its largest margin is the published one;
* ``paper-literal`` and ``computed``: the other two tightening modes with ``side_runs`` runs each;
* ``cold-start-above``: the main tightening and the literal one with the sequential-convex
  solver's first step started from a path above the obstacle (``side_runs`` runs each), which
  separates local optima of the solver from what the constraints allow.

Everything in ``summary.json`` and ``report.md`` is computed from the Parquet files of the runs
(:func:`summarize`), never from constants, so an interrupted or resumed study reports the same.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from .campaign import campaign_specs, load_runs, run_campaign
from ..constraints import BoxObstacle
from ..controller import Status
from ..errors import ValidationError
from .paper import (
    DEFAULT_ELLIPSE_MARGIN,
    METHODS,
    TIGHTENING_MODES,
    computed_margin,
    literal_margin,
)
from ..simulate import moving_obstacle, true_violations

__all__ = ["outcome", "summarize", "sweep_table", "band", "reproduce", "SWEEP_MARGINS", "study_specs"]

#: Robust ellipse margins of the sweep (the published 1.10 is appended; the computed one prepended).
SWEEP_MARGINS = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)

#: a method "passes" at a margin of the sweep when at least this share of its runs passes
PASS_SHARE = 0.9


# ---------------------------------------------------------------------------------------------- per run
def outcome(run, scenario) -> dict:
    """Outcome of one run: passed, collisions, stopped before the box, failures, timing, cost.

    * ``overtook``: at the last step the robot is ahead of the moving obstacle (``p_x`` larger);
    * ``passed``: overtook and reached the target region (``target_radius`` around the target);
    * ``collision``: the real robot violated a true constraint at some step: the obstacle ellipse
      with its true semi-axes (a = b = 1), the box enlarged by the robot radius, the position
      (road) bounds; ``collision_with`` names them;
    * ``stopped_before_box``: the run ended with the robot behind the obstacle and left of the box;
    * ``padded_cost``: stage costs over the full step limit; a run that stopped at the target
      rests there, contributing ``l(x_T, 0)`` per remaining step.
    """
    p = run.positions()
    ob = moving_obstacle(scenario)
    T = run.steps
    ob_x = float(ob.centers([T])[0, 0]) if ob is not None else -math.inf
    overtook = bool(p[-1, 0] > ob_x)
    viol = true_violations(run.states, scenario)
    hit = sorted(name for name, v in viol.items() if name != "other state bounds" and np.any(v > 0))
    box = next((o for o in scenario.obstacles if isinstance(o, BoxObstacle)), None)
    left_of_box = bool(p[-1, 0] < box.lower[0]) if box is not None else False
    # steps spent standing (speed < 0.1) within 2 m in front of the box
    names = run.state_names
    speed = np.linalg.norm(run.states[:, [names.index("vx"), names.index("vy")]], axis=1) if {"vx", "vy"} <= set(
        names) else np.zeros(len(p))
    waiting = int(np.sum((speed < 0.1) & (p[:, 0] < box.lower[0]) & (p[:, 0] > box.lower[0] - 2.0))
                  ) if box is not None else 0
    model = scenario.models[scenario.methods[run.method][0]["model"]] if run.method in scenario.methods else None
    cost = scenario.costs[model.name] if model is not None else None
    limit = int(scenario.max_steps)
    padded = np.full(max(limit, T), np.nan)
    padded[:T] = run.stage_cost
    if T < limit and cost is not None:
        e = run.states[-1] - cost.reference
        padded[T:] = float(e @ cost.Q @ e)
    return {
        "reached_target": bool(run.reached_target), "overtook": overtook,
        "passed": bool(run.reached_target and overtook), "collision": bool(hit), "collision_with": hit,
        "other_state_violation": bool(np.any(viol["other state bounds"] > 0)),
        "stopped_before_box": bool(not overtook and left_of_box), "final_position": p[-1].tolist(),
        "steps_waiting_before_box": waiting,
        "infeasible_steps": run.infeasible_steps, "fallback_steps": run.fallback_steps, "steps": T,
        "padded_cost": padded,
    }


# ---------------------------------------------------------------------------------------------- summary
def _method_summary(runs, outs) -> dict:
    times = np.concatenate([r.solve_time for r in runs]) if runs else np.zeros(0)
    costs = np.concatenate([o["padded_cost"] for o in outs]) if outs else np.zeros(0)
    return {
        "runs": len(runs),
        "passed": int(sum(o["passed"] for o in outs)),
        "overtook": int(sum(o["overtook"] for o in outs)),
        "collisions": int(sum(o["collision"] for o in outs)),
        "infeasible_steps": int(sum(o["infeasible_steps"] for o in outs)),
        "fallback_steps": int(sum(o["fallback_steps"] for o in outs)),
        "mean_solve_time_s": float(times.mean()) if times.size else float("nan"),
        "median_solve_time_s": float(np.median(times)) if times.size else float("nan"),
        "mean_stage_cost": float(np.nanmean(costs)) if costs.size else float("nan"),
        "stopped_before_box": int(sum(o["stopped_before_box"] for o in outs)),
        "runs_waiting_before_box": int(sum(o["steps_waiting_before_box"] >= 5 for o in outs)),
        "reached_target": int(sum(o["reached_target"] for o in outs)),
        "runs_with_fallback": int(sum(o["fallback_steps"] > 0 for o in outs)),
        "collision_with": sorted({n for o in outs for n in o["collision_with"]}),
        "fallback_qp_status": {str(k): int(v) for k, v in zip(*np.unique(
            np.concatenate([r.qp_status[np.isin(r.status, Status.FAILED)] for r in runs] or [np.zeros(0, str)]),
            return_counts=True))},
        "mean_final_position": (np.mean([o["final_position"] for o in outs], axis=0).round(3).tolist()
                                if outs else None),
        "p95_solve_time_s": float(np.percentile(times, 95)) if times.size else float("nan"),
        "steps": int(times.size),
    }


def summarize(runs, scenario, tightening: str) -> dict:
    """``summary.json`` of a set of runs (issue 3, item 5), computed from the records alone."""
    by = {m: [r for r in runs if r.method == m] for m in METHODS}
    outs = {m: [outcome(r, scenario) for r in by[m]] for m in METHODS}
    methods = {m: _method_summary(by[m], outs[m]) for m in METHODS}
    g, s = methods["granularity"]["mean_solve_time_s"], methods["single_rsmpc"]["mean_solve_time_s"]
    counts = {m: methods[m]["runs"] for m in METHODS}
    return {"runs": max(counts.values()) if counts else 0, "tightening": tightening, "methods": methods,
            "solve_time_ratio": float(g / s) if s and np.isfinite(s) else float("nan")}


def similarity(runs, scenario) -> dict:
    """Granularity vs single-model R+SMPC on the same seeds: trajectory distance and cost difference."""
    g = {r.seed: r for r in runs if r.method == "granularity"}
    s = {r.seed: r for r in runs if r.method == "single_rsmpc"}
    dists, rel = [], []
    for seed in sorted(set(g) & set(s)):
        a, b = g[seed].positions(), s[seed].positions()
        n = min(len(a), len(b))
        dists.append(float(np.max(np.linalg.norm(a[:n] - b[:n], axis=1))))
        ca, cb = outcome(g[seed], scenario)["padded_cost"], outcome(s[seed], scenario)["padded_cost"]
        rel.append(float(abs(np.nanmean(ca) - np.nanmean(cb)) / max(np.nanmean(cb), 1e-12)))
    return {"pairs": len(dists), "max_position_gap": float(np.max(dists)) if dists else float("nan"),
            "median_position_gap": float(np.median(dists)) if dists else float("nan"),
            "max_relative_cost_difference": float(np.max(rel)) if rel else float("nan")}


def sweep_table(runs, scenario) -> list[dict]:
    """Per (margin, method): runs, passed, pass rate, runs with fallback steps."""
    rows = {}
    for r in runs:
        m = float(r.labels["ellipse_margin"])
        o = outcome(r, scenario)
        row = rows.setdefault((m, r.method), {"margin": m, "method": r.method, "runs": 0, "passed": 0,
                                              "runs_with_fallback": 0, "stopped_before_box": 0})
        row["runs"] += 1
        row["passed"] += int(o["passed"])
        row["runs_with_fallback"] += int(o["fallback_steps"] > 0)
        row["stopped_before_box"] += int(o["stopped_before_box"])
    out = sorted(rows.values(), key=lambda d: (d["margin"], METHODS.index(d["method"])))
    for d in out:
        d["pass_rate"] = d["passed"] / d["runs"] if d["runs"] else float("nan")
    return out


def band(table: list[dict], share: float = PASS_SHARE) -> list[float]:
    """Margins at which both R+SMPC methods pass in ``share`` of the runs and RMPC in none."""
    by = {}
    for d in table:
        by.setdefault(d["margin"], {})[d["method"]] = d["pass_rate"]
    return [m for m, r in sorted(by.items())
            if r.get("granularity", 0) >= share and r.get("single_rsmpc", 0) >= share and r.get("single_rmpc", 1) == 0]


# ---------------------------------------------------------------------------------------------- study
def study_specs(scenario, *, runs: int, tightening: str, ellipse_margin: float | None, sweep_runs: int,
                side_runs: int, disturbance: str = "uniform", max_steps: int | None = None,
                sweep_margins=None, solver: str = "osqp") -> dict:
    """The campaign specs of every part of the study, by part name.

    The sweep covers ``sweep_margins`` (default :data:`SWEEP_MARGINS`) plus the margin computed
    from ``D`` and the published one.
    """
    parts = {"main": campaign_specs(METHODS, runs, tightening=tightening,
                                    ellipse_margin=ellipse_margin if tightening == "paper" else None,
                                    disturbance=disturbance, max_steps=max_steps, solver=solver, group="main")}
    if sweep_runs:
        grid = SWEEP_MARGINS if sweep_margins is None else tuple(float(m) for m in sweep_margins)
        margins = sorted({round(computed_margin(scenario), 4), *grid, round(literal_margin(scenario), 4)})
        parts["sweep"] = [s for m in margins for s in campaign_specs(
            METHODS, sweep_runs, tightening="paper", ellipse_margin=m, disturbance=disturbance,
            max_steps=max_steps, solver=solver, group="sweep", base_seed=1000)]
    if side_runs:
        for mode in TIGHTENING_MODES:
            if mode != tightening:
                parts[mode] = campaign_specs(METHODS, side_runs, tightening=mode, disturbance=disturbance,
                                             max_steps=max_steps, solver=solver, group=mode)
        above = []
        for mode in dict.fromkeys((tightening, "paper-literal")):
            above += campaign_specs(METHODS, side_runs, tightening=mode,
                                    ellipse_margin=ellipse_margin if mode == "paper" else None,
                                    disturbance=disturbance, max_steps=max_steps, solver=solver,
                                    group="cold-start-above", cold_start="above")
        parts["cold-start-above"] = above
    return parts


def reproduce(out_dir: str | Path = "granmpc-paper", *, runs: int = 100, jobs: int | None = None,
              tightening: str = "paper", ellipse_margin: float | None = None, sweep_runs: int = 10,
              side_runs: int = 10, disturbance: str = "uniform", max_steps: int | None = None,
              scenario: str = "robot_paper", progress: bool = True, figures: bool = True,
              animations: bool = True, sweep_margins=None, solver: str = "osqp", log=print) -> dict:
    """Run (or resume) the whole study and write ``summary.json``, ``report.md`` and ``figures/``.

    Returns the summary dictionary.  Finished runs are never recomputed: rerunning the same call
    after an interruption completes only the missing runs.
    """
    from .scenario import load_scenario

    if tightening not in TIGHTENING_MODES:
        raise ValidationError(f"--tightening must be one of {TIGHTENING_MODES}; got {tightening!r}")
    for name, v in (("--runs", runs), ("--sweep-runs", sweep_runs), ("--side-runs", side_runs)):
        if int(v) < 0:
            raise ValidationError(f"{name} must be non-negative; got {v}")
    if runs < 1:
        raise ValidationError(f"--runs must be at least 1; got {runs}")
    if solver not in ("osqp", "piqp", "clarabel"):
        raise ValidationError(f"--solver must be 'osqp', 'piqp' or 'clarabel'; got {solver!r}")
    scen = load_scenario(scenario)
    if ellipse_margin is None:
        ellipse_margin = DEFAULT_ELLIPSE_MARGIN
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    config = {"scenario": scen.source if scenario != "robot_paper" else "robot_paper", "tightening": tightening,
              "ellipse_margin": ellipse_margin, "disturbance": disturbance, "max_steps": max_steps,
              "solver": solver}
    cfg_file = out / "config.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        diff = {k: (old.get(k), v) for k, v in config.items() if old.get(k) != v}
        if diff:
            k, (a, b) = next(iter(diff.items()))
            raise ValidationError(f"{out}: holds a study with {k} = {a!r}, not {b!r}; use another --out")
    cfg_file.write_text(json.dumps(config, indent=2))
    parts = study_specs(scen, runs=runs, tightening=tightening, ellipse_margin=ellipse_margin,
                        sweep_runs=sweep_runs, side_runs=side_runs, disturbance=disturbance, max_steps=max_steps,
                        sweep_margins=sweep_margins, solver=solver)
    t0 = time.perf_counter()
    failed = {}
    for part, specs in parts.items():
        res = run_campaign(specs, out / part, scenario, jobs=jobs, progress=progress, description=part)
        failed.update(res.failed)
        log(f"{part}: {len(res.done)} runs done, {len(res.skipped)} already saved, {len(res.failed)} failed")
    wall = time.perf_counter() - t0
    if failed:
        key, msg = next(iter(failed.items()))
        raise ValidationError(f"{len(failed)} runs failed (first: {key}: {msg}); tracebacks in {out}/*/failed/;"
                              " the finished runs are saved, rerun to retry the failed ones")
    runs_by = {part: load_runs(out / part, specs) for part, specs in parts.items()}
    summary = summarize(runs_by["main"], scen, tightening)
    summary["ellipse_margin"] = ellipse_margin if tightening == "paper" else None
    summary["solver"] = solver
    summary["similarity"] = similarity(runs_by["main"], scen)
    extra = {"summary": summary, "wall_time_s": wall}
    if "sweep" in runs_by:
        table = sweep_table(runs_by["sweep"], scen)
        extra["sweep"] = table
        extra["band"] = band(table)
        summary["band"] = extra["band"]
    for mode in TIGHTENING_MODES:
        if mode in runs_by:
            extra[mode] = summarize(runs_by[mode], scen, mode)
    if "cold-start-above" in runs_by:
        extra["cold-start-above"] = {mode: summarize([r for r in runs_by["cold-start-above"]
                                                      if r.labels["tightening"] == mode], scen, mode)
                                     for mode in dict.fromkeys((tightening, "paper-literal"))}
        summary["cold_start_above"] = extra["cold-start-above"]
    summary["other_tightening_modes"] = {m: extra[m] for m in TIGHTENING_MODES if m in extra}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    from .report import write_report

    write_report(out, scen, runs_by, summary, extra, figures=figures, animations=animations)
    log(f"wrote {out / 'summary.json'}, {out / 'report.md'} and {out / 'figures'} ({wall:.0f} s of simulation)")
    return summary
