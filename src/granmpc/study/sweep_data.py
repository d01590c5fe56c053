"""The outputs of a sweep: the tidy dataset of all runs, the summary per grid point, and the figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["tidy_runs", "point_summary", "write_outputs"]

#: the per-point columns of ``points.csv``
POINT_COLUMNS = ("runs", "pass_rate", "collisions", "input_violation_steps", "violation_rate", "mean_cost",
                 "step_ms_p50", "step_ms_p95", "step_ms_p99", "fallback_steps", "relaxed_steps")


def _row(spec, run, out: dict, scen, sweep, point: dict) -> dict:
    from .outcomes import violations

    viol = violations(run.states, scen, run.method)
    broken = np.zeros(run.states.shape[0], dtype=bool)
    for v in viol.values():
        broken |= np.asarray(v) > 0
    row = {"method": spec.method, "run": spec.run, "seed": spec.seed, "point": spec.group}
    for a in sweep.axes:
        row[a.name] = a.tidy(point[a.name]) if a.name in point else None  # None: the method skips the axis
    t = np.asarray(run.solve_time, dtype=float)
    row.update({"passed": out["passed"], "collision": out["collision"], "input_violations": out["input_violations"],
                "violation_rate": float(broken[1:].mean()) if broken.size > 1 else 0.0,
                "mean_cost": float(np.mean(out["padded_cost"])), "steps": out["steps"],
                "fallback_steps": out["fallback_steps"], "relaxed_steps": out["relaxed_steps"],
                "infeasible_steps": out["infeasible_steps"],
                "obstacle_side": out["obstacle_side"],
                "step_ms_median": float(1e3 * np.median(t)) if t.size else float("nan"),
                "step_ms_p95": float(1e3 * np.percentile(t, 95)) if t.size else float("nan"), "key": spec.key})
    return row


def tidy_runs(sweep, out_dir: Path, specs, points: dict):
    """One row per run: method, seed, the grid point's axis values, the outcome, the cost and the step times."""
    import pandas as pd

    from .campaign import load_runs, spec_scenario
    from .outcomes import outcome

    runs = load_runs(out_dir, specs)
    scenarios: dict = {}
    rows = []
    for spec, run in zip(specs, runs):
        scen = scenarios.get(spec.overrides)
        if scen is None:
            scen = scenarios[spec.overrides] = spec_scenario(spec)
        rows.append(_row(spec, run, outcome(run, scen), scen, sweep, points[spec.key]))
    frame = pd.DataFrame(rows)
    return frame, {spec.key: np.asarray(run.solve_time, dtype=float) for spec, run in zip(specs, runs)}


def point_summary(frame, times: dict, sweep):
    """Per (grid point, method): pass rate, collisions, input-limit violations, true-constraint violation rate,
    mean cost, step-time percentiles over all steps of its runs."""
    import pandas as pd

    rows = []
    for (point, method), g in frame.groupby(["point", "method"], sort=False):
        t = 1e3 * np.concatenate([times[k] for k in g["key"]])
        rows.append({"point": point, "method": method, **{a.name: g[a.name].iloc[0] for a in sweep.axes},
                     "runs": len(g), "pass_rate": float(g["passed"].mean()), "collisions": int(g["collision"].sum()),
                     "input_violation_steps": int(g["input_violations"].sum()),
                     "violation_rate": float(g["violation_rate"].mean()), "mean_cost": float(g["mean_cost"].mean()),
                     "step_ms_p50": float(np.median(t)), "step_ms_p95": float(np.percentile(t, 95)),
                     "step_ms_p99": float(np.percentile(t, 99)), "fallback_steps": int(g["fallback_steps"].sum()),
                     "relaxed_steps": int(g["relaxed_steps"].sum())})
    return pd.DataFrame(rows)


def _num(v):
    """A grid value as written (``5``, not ``5.0``: pandas makes integer columns with gaps float)."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


def _plot(points, sweep, axis, path: Path) -> Path:
    """Pass rate and mean cost against one axis, a line per method (and per value of the other axes)."""
    from .plotting import method_color, pyplot

    plt = pyplot()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11.5, 3.8))
    others = [a for a in sweep.axes if a is not axis]
    styles = ["-", "--", ":", "-.", (0, (3, 1, 1, 1)), (0, (5, 2))]
    # methods kept apart where their values coincide (all passing, say): each its own hollow marker, the first
    # the largest and its line the widest, so coinciding points show as nested rings, never hidden
    markers = ["o", "s", "^", "D", "v", "P"]
    for mi, (method, g) in enumerate(points.groupby("method", sort=False)):
        mark = {"marker": markers[mi % len(markers)], "ms": 11 - 2.5 * (mi % 4), "mfc": "none",
                "lw": 3.0 - 0.7 * (mi % 4), "alpha": 0.85}
        keys = [o.name for o in others if g[o.name].notna().any()]
        groups = g.groupby(keys, sort=False, dropna=False) if keys else [((), g)]
        for j, (val, h) in enumerate(groups):
            val = val if isinstance(val, tuple) else (val,)
            label = method + "".join(f", {k} = {_num(v)}" for k, v in zip(keys, val))
            if h[axis.name].isna().all():  # the method skips this axis: one value for all of it
                for ax, col in ((a1, "pass_rate"), (a2, "mean_cost")):
                    ax.axhline(float(h[col].iloc[0]), color=method_color(mi), ls=styles[j % len(styles)],
                               lw=1, alpha=0.7, label=label + f" (skips {axis.name})")
                continue
            h = h.sort_values(axis.name)
            listed = h[axis.name].map(lambda v: isinstance(v, list)).any()
            x = [str(v) for v in h[axis.name]] if listed else h[axis.name]
            for ax, col in ((a1, "pass_rate"), (a2, "mean_cost")):
                ax.plot(x, h[col], color=method_color(mi), ls=styles[j % len(styles)], label=label, **mark)
    a1.set_ylabel("pass rate")
    a1.set_ylim(-0.05, 1.05)
    a2.set_ylabel("mean stage cost")
    for ax in (a1, a2):
        ax.set_xlabel(axis.name)
        ax.grid(alpha=0.3)
    a2.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)
    fig.suptitle(f"{sweep.name}: pass rate and cost against {axis.name}")
    fig.tight_layout(rect=(0, 0, 0.83, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_outputs(sweep, out: Path, specs, points: dict, *, wall: float, executor: str, done: int,
                  skipped: dict) -> dict:
    """``runs.parquet``, ``points.csv``, ``report.md`` (:mod:`~granmpc.study.sweep_report`) and
    ``figures/sweep_<axis>.png``; returns the summary."""
    frame, times = tidy_runs(sweep, out, specs, points)
    from .lock import writing

    with writing(out / "runs.parquet"):
        frame.to_parquet(out / "runs.parquet", index=False)
    summary_points = point_summary(frame, times, sweep)
    with writing(out / "points.csv"):
        summary_points.to_csv(out / "points.csv", index=False)
    fig_dir = out / "figures"
    fig_dir.mkdir(exist_ok=True)
    figures = [str(_plot(summary_points, sweep, a, fig_dir / f"sweep_{a.name}.png")) for a in sweep.axes]
    from .sweep_report import cells, explanations, write_report

    table = cells(sweep, summary_points, specs, points)
    report = write_report(sweep, table, out / "report.md")
    axes = {a.name: {"keys": list(a.keys), "values": [a.label(i) for i in range(len(a.values))]} for a in sweep.axes}
    return {"report": str(report), "not_clean": explanations(sweep, table), "sweep": sweep.name,
            "source": sweep.source, "scenario": sweep.scenario, "methods": list(sweep.methods),
            "runs_per_point": sweep.runs, "axes": axes, "skipped_axes": skipped, "total_runs": len(specs),
            "runs_computed": done, "wall_s": wall, "executor": executor,
            "points": summary_points.to_dict(orient="records"), "figures": figures}
