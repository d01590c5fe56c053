"""``granmpc reproduce``: the paper's simulation study (Section 4) from one command.

Parts, each a campaign of :mod:`granmpc.study.campaign` in its own folder ``DIR/<part>/runs``:

* ``main``: every method ``runs`` times under the chosen tightening mode (default ``paper``);
* ``sweep``: the robust ellipse margin swept over a grid (``sweep_runs`` runs per margin and
  method, paper values otherwise), to find the band of margins in which both R+SMPC methods pass
  and single-model RMPC does not; its largest margin is the published one;
* ``paper-literal`` and ``computed``: the other two tightening modes with ``side_runs`` runs each;
* ``single-start``: the main tightening and the literal one with a single start of the
  sequential-convex iterations (no side choice, as the paper's fmincon), from the default cold
  start ("hold the current position") and from a path above the obstacle (``side_runs`` runs
  each): what the paper's method reaches from one start, beside what the constraints allow.

Everything in ``summary.json`` and ``report.md`` is computed from the Parquet files of the runs
(:func:`summarize`), never from constants, so an interrupted or resumed study reports the same.
"""

from __future__ import annotations

import json
import os
import time
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from ...controller import FAILED_STATUSES
from ...errors import ValidationError
from ..campaign import RunSpec, campaign_specs, code_version, load_runs, run_campaigns
from .config import METHODS, ColdStart, StudyConfig, TighteningMode, single_start_label
from .outcomes import WAITING_STEPS, outcomes, side_words
from .paper import PAPER_FACTORY, computed_margin, literal_margin, paper_options

__all__ = ["summarize", "similarity", "sweep_table", "band", "closest_passing_margin", "reproduce", "study_specs"]

_FAILED = [str(s) for s in FAILED_STATUSES]


# ---------------------------------------------------------------------------------------------- summary
def _counts(values) -> dict[str, int]:
    values = np.asarray(values, dtype=str)
    return {str(k): int(v) for k, v in zip(*np.unique(values, return_counts=True))}


def _fallback_summary(runs) -> dict:
    """How the fallback steps of a method's runs went: statuses, last QP statuses, longest streak."""
    failed = [np.isin(r.status, _FAILED) for r in runs]
    streak = 0
    for f in failed:
        run_len = 0
        for bad in f:
            run_len = run_len + 1 if bad else 0
            streak = max(streak, run_len)
    return {
        "fallback_qp_status": _counts(np.concatenate([r.qp_status[f] for r, f in zip(runs, failed)] or [[]])),
        "fallback_status": _counts(np.concatenate([r.status[f] for r, f in zip(runs, failed)] or [[]])),
        "max_fallback_streak": int(streak),
        "runs_ending_in_fallback": int(sum(bool(f.size and f[-1]) for f in failed)),
    }


def _method_summary(runs, outs) -> dict:
    times = np.concatenate([r.solve_time for r in runs]) if runs else np.zeros(0)
    costs = np.concatenate([o["padded_cost"] for o in outs]) if outs else np.zeros(0)
    qp_its = np.concatenate([r.qp_iterations for r in runs]) if runs else np.zeros(0)
    return {
        "runs": len(runs),
        "passed": int(sum(o["passed"] for o in outs)),
        "overtook": int(sum(o["overtook"] for o in outs)),
        "collisions": int(sum(o["collision"] for o in outs)),
        "input_violation_steps": int(sum(o["input_violations"] for o in outs)),
        "infeasible_steps": int(sum(o["infeasible_steps"] for o in outs)),
        "runs_with_infeasible": int(sum(o["infeasible_steps"] > 0 for o in outs)),
        "fallback_steps": int(sum(o["fallback_steps"] for o in outs)),
        "relaxed_steps": int(sum(o.get("relaxed_steps", 0) for o in outs)),
        "mean_solve_time_s": float(times.mean()) if times.size else float("nan"),
        "median_solve_time_s": float(np.median(times)) if times.size else float("nan"),
        "mean_stage_cost": float(np.nanmean(costs)) if costs.size else float("nan"),
        "stopped_before_box": int(sum(o["stopped_before_box"] for o in outs)),
        "runs_waiting_before_box": int(sum(o["steps_waiting_before_box"] >= WAITING_STEPS for o in outs)),
        "reached_target": int(sum(o["reached_target"] for o in outs)),
        "runs_with_fallback": int(sum(o["fallback_steps"] > 0 for o in outs)),
        "collision_with": sorted({n for o in outs for n in o["collision_with"]}),
        **_fallback_summary(runs),
        "mean_final_position": (np.mean([o["final_position"] for o in outs], axis=0).round(3).tolist()
                                if outs else None),
        "p95_solve_time_s": float(np.percentile(times, 95)) if times.size else float("nan"),
        "mean_qp_iterations": float(qp_its.mean()) if qp_its.size else float("nan"),
        "steps": int(times.size),
        "ways_past_obstacle": _counts([side_words(o["obstacle_side"]) for o in outs]) if outs else {},
    }


def _paired(runs, outs) -> list:
    runs, outs = list(runs), list(outs)
    if len(runs) != len(outs):
        raise ValidationError(f"expected one outcome per run; got {len(runs)} runs and {len(outs)} outcomes")
    return list(zip(runs, outs))


def summarize(runs, outs, tightening: TighteningMode | str) -> dict:
    """``summary.json`` of a set of runs, from the records and their outcomes alone.

    ``outs`` holds the :func:`~granmpc.study.outcomes.outcome` of each run, in the same order.
    """
    pairs = _paired(runs, outs)
    by = {m: [(r, o) for r, o in pairs if r.method == m] for m in METHODS}
    methods = {str(m): _method_summary([r for r, _ in by[m]], [o for _, o in by[m]]) for m in METHODS}
    g, s = methods["granularity"]["mean_solve_time_s"], methods["single_rsmpc"]["mean_solve_time_s"]
    counts = [x["runs"] for x in methods.values()]
    return {"runs": max(counts) if counts else 0, "tightening": str(tightening), "methods": methods,
            "solve_time_ratio": float(g / s) if s and np.isfinite(s) else float("nan")}


def similarity(runs, outs) -> dict:
    """Granularity vs single-model R+SMPC on the same seeds: trajectory distance and cost difference."""
    pairs = _paired(runs, outs)
    g = {r.seed: (r, o) for r, o in pairs if r.method == "granularity"}
    s = {r.seed: (r, o) for r, o in pairs if r.method == "single_rsmpc"}
    dists, rel = [], []
    for seed in sorted(set(g) & set(s)):
        (ra, oa), (rb, ob) = g[seed], s[seed]
        a, b = ra.positions(), rb.positions()
        n = min(len(a), len(b))
        dists.append(float(np.max(np.linalg.norm(a[:n] - b[:n], axis=1))))
        ca, cb = oa["padded_cost"], ob["padded_cost"]
        rel.append(float(abs(np.nanmean(ca) - np.nanmean(cb)) / max(np.nanmean(cb), 1e-12)))
    return {"pairs": len(dists), "max_position_gap": float(np.max(dists)) if dists else float("nan"),
            "median_position_gap": float(np.median(dists)) if dists else float("nan"),
            "max_relative_cost_difference": float(np.max(rel)) if rel else float("nan")}


def sweep_table(runs, outs) -> list[dict]:
    """Per (margin, method): runs, passed, pass rate, collisions, input-limit violations, runs with fallback steps."""
    rows = {}
    for r, o in _paired(runs, outs):
        m = float(r.labels["ellipse_margin"])
        row = rows.setdefault((m, r.method), {"margin": m, "method": r.method, "runs": 0, "passed": 0,
                                              "collisions": 0, "input_violation_steps": 0,
                                              "runs_with_fallback": 0, "stopped_before_box": 0})
        row["runs"] += 1
        row["passed"] += int(o["passed"])
        row["collisions"] += int(o["collision"])
        row["input_violation_steps"] += int(o["input_violations"])
        row["runs_with_fallback"] += int(o["fallback_steps"] > 0)
        row["stopped_before_box"] += int(o["stopped_before_box"])
    out = sorted(rows.values(), key=lambda d: (d["margin"], METHODS.index(d["method"])))
    for d in out:
        d["pass_rate"] = d["passed"] / d["runs"] if d["runs"] else float("nan")
    return out


def band(table: list[dict], share: float) -> list[float]:
    """Margins at which both R+SMPC methods pass in ``share`` of the runs and RMPC in none."""
    by = {}
    for d in table:
        by.setdefault(d["margin"], {})[d["method"]] = d["pass_rate"]
    return [m for m, r in sorted(by.items())
            if r.get("granularity", 0) >= share and r.get("single_rsmpc", 0) >= share and r.get("single_rmpc", 1) == 0]


def closest_passing_margin(table: list[dict], share: float, published: float) -> float | None:
    """The margin nearest the published one at which both R+SMPC methods pass as the paper says.

    "As the paper says": in at least ``share`` of the runs, and without a fallback step in any run
    (the paper: "successfully passes ... without feasibility issues").  The study's ``paper`` mode
    replaces the published robust ellipse margin by this one: it deviates from the paper as little
    as the scenario allows while keeping the paper's headline result.  ``None`` when no margin of
    the sweep does.
    """
    by: dict[float, dict[str, dict]] = {}
    for d in table:
        by.setdefault(d["margin"], {})[d["method"]] = d
    ok = [m for m, r in by.items() if all(k in r and r[k]["pass_rate"] >= share and r[k]["runs_with_fallback"] == 0
                                          for k in ("granularity", "single_rsmpc"))]
    return min(ok, key=lambda m: abs(m - published)) if ok else None


# ---------------------------------------------------------------------------------------------- study
def _single_start_modes(config: StudyConfig) -> tuple[TighteningMode, ...]:
    """Tightening modes of the single-start part: the main one and the literal one."""
    return tuple(dict.fromkeys((config.tightening, TighteningMode.PAPER_LITERAL)))



def study_specs(scenario, config: StudyConfig, *, code: str | None = None) -> dict[str, list[RunSpec]]:
    """The campaign specs of every part of the study, by part name.

    The sweep covers ``config.sweep_margins`` plus the margin computed from ``D`` and the
    published one.  ``code`` is the :func:`~granmpc.study.campaign.code_version` (computed here
    when not given).
    """
    ident = {"scenario_hash": scenario.content_hash, "code": code_version() if code is None else code,
             "factory": PAPER_FACTORY}
    parts = {"main": campaign_specs(METHODS, config.runs, config, group="main",
                                    options=paper_options(config.tightening, config.ellipse_margin), **ident)}
    if config.sweep_runs:
        margins = sorted({round(computed_margin(scenario), 4), *config.sweep_margins,
                          round(literal_margin(scenario), 4)})
        parts["sweep"] = [s for m in margins for s in campaign_specs(
            METHODS, config.sweep_runs, config, options=paper_options(TighteningMode.PAPER, m), group="sweep",
            base_seed=config.sweep_seed, **ident)]
    if config.side_runs:
        for mode in TighteningMode:
            if mode is not config.tightening:
                parts[str(mode)] = campaign_specs(METHODS, config.side_runs, config, group=str(mode),
                                                  options=paper_options(mode, config.ellipse_margin), **ident)
        parts["single-start"] = [s for mode in _single_start_modes(config) for cold in ColdStart
                                 for s in campaign_specs(METHODS, config.side_runs, config, group="single-start",
                                                         options=paper_options(mode, config.ellipse_margin, cold),
                                                         side_choice=False, **ident)]
    return parts


def _check_folder(out: Path, config: StudyConfig, scenario_source: str) -> None:
    """``config.json`` of the folder: a folder holds one study; refuse another configuration."""
    stored = config.stored(scenario_source)
    cfg_file = out / "config.json"
    if cfg_file.exists():
        old = json.loads(cfg_file.read_text())
        diff = {k: (old.get(k), v) for k, v in stored.items() if old.get(k) != v}
        if diff:
            k, (a, b) = next(iter(diff.items()))
            raise ValidationError(f"{out}: holds a study with {k} = {a!r}, not {b!r}; use another --out")
    cfg_file.write_text(json.dumps(stored, indent=2))


def _check_study_scenario(scen, config: StudyConfig) -> None:
    """The paper's study needs its three methods and, for the published tightening, the ``[paper]`` values: say so
    before any run (another system's comparison is a sweep: ``granmpc sweep`` with a sweep file without axes)."""
    from .paper import study_tightening

    missing = [str(m) for m in METHODS if m not in scen.methods]
    hint = ("; for your own system compare methods with `granmpc sweep FILE` (a sweep file without axes is a"
            " Monte Carlo comparison) or run one episode with `granmpc run`")
    if missing:
        raise ValidationError(f"{scen.source}: the paper's study needs the methods {list(map(str, METHODS))};"
                              f" the scenario lacks {missing}{hint}")
    for mode in {config.tightening} | ({TighteningMode.PAPER_LITERAL} if config.sweep_runs else set()):
        try:
            study_tightening(scen, mode)
        except ValidationError as exc:
            raise ValidationError(f"{exc} (or use --tightening computed){hint}") from None


def _run_parts(out: Path, parts: dict, config: StudyConfig, progress: bool, log,
               scheduler: str | None = None) -> tuple[float, dict]:
    """Run every part's campaign; returns the wall time and the throughput.  Raises after all parts if runs
    failed."""
    from ..campaign import announce

    announce([s for specs in parts.values() for s in specs], config.jobs, scheduler, log)
    t0 = time.perf_counter()
    # every part in one pool: no core waits at the end of a part
    results = run_campaigns({part: (specs, out / part) for part, specs in parts.items()}, jobs=config.jobs,
                            progress=progress, description="study", scheduler=scheduler)
    failed, done = {}, 0
    for part, res in results.items():
        failed.update(res.failed)
        done += len(res.done)
        log(f"{part}: {len(res.done)} runs done, {len(res.skipped)} already saved, {len(res.failed)} failed"
            + (f", {len(res.rejected)} files rejected and recomputed (moved to {out / part / 'rejected'};"
               f" first: {next(iter(res.rejected.values()))})" if res.rejected else ""))
    if failed:
        key, msg = next(iter(failed.items()))
        raise ValidationError(f"{len(failed)} runs failed (first: {key}: {msg}); tracebacks in {out}/*/failed/;"
                              " the finished runs are saved, rerun to retry the failed ones")
    wall = time.perf_counter() - t0
    cores = int(config.jobs or os.cpu_count() or 1)
    return wall, {"runs_computed": done, "wall_s": wall, "workers": cores,
                  "runs_per_second_per_core": done / wall / cores if done and wall > 0 else None}


def _summaries(runs_by: dict, outs_by: dict, config: StudyConfig, literal: float) -> tuple[dict, dict]:
    """``summary.json`` and the extra tables of the report, from the runs and their outcomes."""
    summary = summarize(runs_by["main"], outs_by["main"], config.tightening)
    extra: dict = {"summary": summary, "literal_margin": literal}
    summary["ellipse_margin"] = config.ellipse_margin if config.tightening is TighteningMode.PAPER else None
    summary["solver"] = str(config.solver)
    summary["side_choice"] = config.side_choice
    summary["similarity"] = similarity(runs_by["main"], outs_by["main"])
    if "sweep" in runs_by:
        table = sweep_table(runs_by["sweep"], outs_by["sweep"])
        extra["sweep"] = table
        extra["band"] = band(table, config.pass_share)
        extra["pass_share"] = config.pass_share
        summary["band"] = extra["band"]
        summary["closest_passing_margin"] = extra["closest_passing_margin"] = closest_passing_margin(
            table, config.pass_share, extra["literal_margin"])
    for mode in TighteningMode:
        if str(mode) in runs_by:
            extra[str(mode)] = summarize(runs_by[str(mode)], outs_by[str(mode)], mode)
    if "single-start" in runs_by:
        pairs = list(zip(runs_by["single-start"], outs_by["single-start"]))
        extra["single-start"] = {
            single_start_label(mode, cold): summarize(*_unzip([p for p in pairs if p[0].labels["tightening"] == mode
                                                               and p[0].labels["cold_start"] == cold]), mode)
            for mode in _single_start_modes(config) for cold in ColdStart}
        summary["single_start"] = extra["single-start"]
    summary["other_tightening_modes"] = {str(m): extra[str(m)] for m in TighteningMode if str(m) in extra}
    return summary, extra


def _unzip(pairs: list) -> tuple[list, list]:
    return [r for r, _ in pairs], [o for _, o in pairs]


def reproduce(out_dir: str | Path, config: StudyConfig | None = None, *, progress: bool = True, log=print,
              scheduler: str | None = None) -> dict:
    """Run (or resume) the whole study and write ``summary.json``, ``report.md`` and ``figures/``.

    Returns the summary dictionary.  Finished runs are never recomputed: rerunning the same call
    after an interruption completes only the missing runs.  Each run's outcome is computed once
    and handed to the summary, the sweep table and the figures.  ``scheduler``: run on Dask (``"local"`` or a
    scheduler address, :func:`~granmpc.study.campaign.run_campaign`), as ``granmpc sweep`` does.  The folder is
    locked while it runs (:func:`~granmpc.study.lock.folder_lock`).
    """
    from ..lock import folder_lock
    from ..scenario import load_scenario

    config = StudyConfig() if config is None else config
    if not isinstance(config, StudyConfig):
        raise ValidationError(f"config must be a StudyConfig; got {type(config).__name__}")
    scen = load_scenario(config.scenario)
    out = Path(out_dir)
    with folder_lock(out, "granmpc reproduce"):
        return _reproduce(out, scen, config, progress, log, scheduler)


def _reproduce(out: Path, scen, config: StudyConfig, progress: bool, log, scheduler: str | None) -> dict:
    from .report import FigureDrawing, write_report

    _check_folder(out, config, scen.source)
    _check_study_scenario(scen, config)
    parts = study_specs(scen, config)
    wall, throughput = _run_parts(out, parts, config, progress, log, scheduler)
    with FigureDrawing(out, scen, config.draw_animations) if config.figures else nullcontext() as drawing:
        runs_by = {"main": load_runs(out / "main", parts["main"])}
        if drawing is not None:  # the sample runs' figures are drawn while the other parts are read
            drawing.start(runs_by["main"])
        runs_by |= {part: load_runs(out / part, specs) for part, specs in parts.items() if part != "main"}
        outs_by = {part: outcomes(runs, scen) for part, runs in runs_by.items()}
        summary, extra = _summaries(runs_by, outs_by, config, literal_margin(scen))
        extra["wall_time_s"] = wall
        summary["throughput"] = throughput
        extra["max_steps"] = config.max_steps if config.max_steps is not None else scen.max_steps
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        write_report(out, scen, runs_by, outs_by, summary, extra, config, drawing)
    rate = throughput["runs_per_second_per_core"]
    written = f"{out / 'summary.json'}, {out / 'report.md'}" + (f" and {out / 'figures'}" if config.figures else "")
    log(f"wrote {written} ({wall:.0f} s of simulation"
        + (f"; {throughput['runs_computed']} runs, {rate:.2f} runs per second per core on"
           f" {throughput['workers']} workers)" if rate else ")"))
    return summary
