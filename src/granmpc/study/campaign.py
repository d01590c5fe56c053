"""Monte Carlo campaigns: many closed-loop runs in parallel, one Parquet file per finished run.

A campaign is a list of :class:`RunSpec` (method, run index, seed, tightening mode, robust
ellipse margin, disturbance mode).  :func:`run_campaign` executes the specs that have no file
yet in ``DIR/runs/`` — so rerunning an interrupted campaign completes only the missing runs —
in local worker processes, with a progress bar.  Each run is written atomically (temporary file,
then ``os.replace``): a file in ``runs/`` is always complete.  A run that raises is reported in
``DIR/failed/KEY.txt`` (with its traceback) and does not stop the others.

Seeds: run ``i`` of every method uses the same disturbance seed ``base_seed + i`` (common random
numbers), so the methods are compared on the same disturbance sequences.  Each run builds a
fresh controller, so its result does not depend on which worker ran it or on the runs before it.
"""

from __future__ import annotations

import os
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ValidationError

__all__ = ["RunSpec", "campaign_specs", "run_campaign", "CampaignResult", "CampaignInterrupted", "load_runs",
           "execute"]


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of a campaign."""

    method: str
    run: int
    seed: int
    tightening: str = "paper"
    ellipse_margin: float | None = None
    disturbance: str = "uniform"
    max_steps: int | None = None
    group: str = "main"  #: campaign part (``main``, ``sweep``, ...), part of the file name
    cold_start: str = "hold"  #: see :data:`granmpc.paper.COLD_STARTS`
    solver: str = "osqp"  #: QP back-end of the controller

    @property
    def key(self) -> str:
        """File stem, unique per spec."""
        m = "default" if self.ellipse_margin is None else f"{self.ellipse_margin:.4f}"
        cs = "" if self.cold_start == "hold" else f"__cs-{self.cold_start}"
        cs += "" if self.solver == "osqp" else f"__{self.solver}"
        return f"{self.group}__{self.method}__{self.tightening}__m{m}__{self.disturbance}{cs}__run{self.run:04d}"

    def labels(self) -> dict:
        return {"run": self.run, "tightening": self.tightening,
                "ellipse_margin": float("nan") if self.ellipse_margin is None else float(self.ellipse_margin),
                "group": self.group, "cold_start": self.cold_start, "solver": self.solver}


def campaign_specs(methods, runs: int, *, tightening: str = "paper", ellipse_margin: float | None = None,
                   disturbance: str = "uniform", base_seed: int = 0, max_steps: int | None = None,
                   group: str = "main", cold_start: str = "hold", solver: str = "osqp") -> list[RunSpec]:
    """Specs of ``runs`` runs per method (run-major order, so partial campaigns cover all methods)."""
    if int(runs) < 0:
        raise ValidationError(f"runs must be non-negative; got {runs}")
    return [RunSpec(m, i, base_seed + i, tightening, ellipse_margin, disturbance, max_steps, group, cold_start,
                    solver)
            for i in range(int(runs)) for m in methods]


@dataclass
class CampaignResult:
    """What :func:`run_campaign` did."""

    done: list[RunSpec] = field(default_factory=list)  #: run now
    skipped: list[RunSpec] = field(default_factory=list)  #: already on disk
    failed: dict[str, str] = field(default_factory=dict)  #: key -> one-line error


class CampaignInterrupted(Exception):
    """Raised on Ctrl-C after the finished runs are saved."""

    def __init__(self, result: CampaignResult, total: int):
        self.result = result
        super().__init__(f"interrupted: {len(result.done) + len(result.skipped)} of {total} runs are saved;"
                         " rerun the same command to finish the rest")


_CACHE: dict = {}


def _scenario(source: str):
    from .scenario import load_scenario

    if source not in _CACHE:
        _CACHE[source] = load_scenario(source)
    return _CACHE[source]


def execute(spec: RunSpec, scenario_source: str, runs_dir: str | Path) -> Path:
    """Simulate one spec and write ``runs_dir/KEY.parquet`` atomically; returns the path."""
    from .paper import study_controller, study_tightening
    from ..simulate import simulate

    scen = _scenario(scenario_source)
    tkey = (scenario_source, spec.tightening, spec.ellipse_margin)
    if tkey not in _CACHE:
        _CACHE[tkey] = study_tightening(scen, spec.tightening, spec.ellipse_margin)
    ctrl = study_controller(scen, spec.method, spec.tightening, spec.ellipse_margin, tightening=_CACHE[tkey],
                            cold_start=spec.cold_start, solver=spec.solver)
    run = simulate(scen, ctrl, method=spec.method, seed=spec.seed, disturbance=spec.disturbance,
                   max_steps=spec.max_steps, labels=spec.labels())
    out = Path(runs_dir) / f"{spec.key}.parquet"
    tmp = out.with_name(f".{spec.key}.{os.getpid()}.tmp")
    run.to_frame().to_parquet(tmp, index=False)
    os.replace(tmp, out)
    return out


def _ignore_sigint() -> None:
    """Worker initializer: Ctrl-C is handled by the parent, which lets running runs finish.

    The worker leaves the terminal's process group (a Ctrl-C there reaches only the parent) and
    ignores SIGINT; OSQP's own interrupt check would otherwise abort a solve mid-run.
    """
    import signal

    try:
        os.setpgrp()
    except OSError:  # pragma: no cover - not permitted on some platforms
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _execute_safe(spec: RunSpec, scenario_source: str, runs_dir: str):
    try:
        execute(spec, scenario_source, runs_dir)
        return spec, None
    except Exception as exc:  # reported per run, the campaign goes on
        return spec, (f"{type(exc).__name__}: {exc}", traceback.format_exc())


def run_campaign(specs: list[RunSpec], out_dir: str | Path, scenario_source: str = "robot_paper", *,
                 jobs: int | None = None, progress: bool = True, description: str = "runs") -> CampaignResult:
    """Run every spec without a file in ``out_dir/runs`` (see module docstring).

    Parameters
    ----------
    specs : list of RunSpec
    out_dir : path
        Campaign folder; ``runs/`` and ``failed/`` are created inside.
    scenario_source : str
        Scenario name or path (loaded once per worker).
    jobs : int, optional
        Worker processes (default: all cores); ``1`` runs in this process.
    progress : bool
        Show a progress bar (tqdm, on stderr).
    """
    from tqdm.auto import tqdm

    if jobs is not None and int(jobs) < 1:
        raise ValidationError(f"jobs must be at least 1; got {jobs}")
    jobs = int(jobs or os.cpu_count() or 1)
    keys = [s.key for s in specs]
    if len(set(keys)) != len(keys):
        raise ValidationError("campaign specs must be unique")
    runs_dir = Path(out_dir) / "runs"
    failed_dir = Path(out_dir) / "failed"
    runs_dir.mkdir(parents=True, exist_ok=True)
    for stale in runs_dir.glob(".*.tmp"):  # left by a killed worker: never a finished run
        stale.unlink(missing_ok=True)
    res = CampaignResult()
    todo = []
    for s in specs:
        (res.skipped if (runs_dir / f"{s.key}.parquet").exists() else todo).append(s)
    bar = tqdm(total=len(specs), initial=len(res.skipped), desc=description, unit="run", disable=not progress,
               dynamic_ncols=True)

    def record(spec, err):
        if err is None:
            res.done.append(spec)
            (failed_dir / f"{spec.key}.txt").unlink(missing_ok=True)
        else:
            res.failed[spec.key] = err[0]
            failed_dir.mkdir(parents=True, exist_ok=True)
            (failed_dir / f"{spec.key}.txt").write_text(err[1])
        bar.update(1)

    try:
        if jobs == 1 or len(todo) <= 1:
            for s in todo:
                record(*_execute_safe(s, scenario_source, str(runs_dir)))
        else:
            with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), initializer=_ignore_sigint) as pool:
                pending = {pool.submit(_execute_safe, s, scenario_source, str(runs_dir)) for s in todo}
                try:
                    while pending:
                        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
                        for f in finished:
                            record(*f.result())
                except KeyboardInterrupt:
                    # drop the queued runs, let the running ones finish and be saved
                    for f in pending:
                        f.cancel()
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
    except KeyboardInterrupt:
        bar.close()
        # what is on disk counts (runs finished while the pool shut down included)
        recorded = {s.key for s in res.done}
        res.done += [s for s in todo if s.key not in recorded and (runs_dir / f"{s.key}.parquet").exists()]
        raise CampaignInterrupted(res, len(specs)) from None
    bar.close()
    return res


def load_runs(out_dir: str | Path, specs: list[RunSpec] | None = None):
    """The recorded runs of a campaign folder (``results``), as :class:`~granmpc.simulate.Run` objects.

    With ``specs``, exactly those runs, in that order (missing files raise); otherwise every file.
    """
    import pandas as pd

    from ..simulate import Run

    runs_dir = Path(out_dir) / "runs"
    if specs is None:
        files = sorted(runs_dir.glob("*.parquet"))
    else:
        files = [runs_dir / f"{s.key}.parquet" for s in specs]
        missing = [f.name for f in files if not f.exists()]
        if missing:
            raise ValidationError(f"{runs_dir}: {len(missing)} runs missing (first: {missing[0]}); rerun the campaign")
    return [Run.from_frame(pd.read_parquet(f)) for f in files]

