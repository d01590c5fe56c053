"""Monte Carlo campaigns: many closed-loop runs in parallel, one Parquet file per finished run.

A campaign is a list of :class:`RunSpec`, each carrying every setting of its run (method, run
index, seed, disturbance mode, step limit, side choice, QP back-end, scenario, and the controller factory with its
options) and the identity of what it runs on: the scenario file's content hash and
the code version (:func:`code_version`).  Its :attr:`RunSpec.key`, the file stem, spells out every
setting and ends with a digest of all fields, so a saved run is reused only by a spec equal in
every field: after a default, the scenario file or the code changes, no run of another
configuration is silently taken for this one.

The controller of a run is the scenario's own (:meth:`Scenario.controller
<granmpc.study.scenario.Scenario.controller>`) unless the spec names a **controller factory**: a function
``factory(scenario, method, *, solver, side_choice, **options) -> Controller`` given by its import path
``"package.module:function"`` (a path, not an object, so that a spec pickles to any worker and hashes the same in
every process); a study on top of the engine (the paper's reproduction, :mod:`granmpc.study.reproduction`) builds its
controllers so.

:func:`run_campaign` executes the specs that have no file yet in ``DIR/runs/`` — so rerunning an
interrupted campaign completes only the missing runs — in local worker processes, with a
progress bar.  Each run is written atomically (temporary file, then ``os.replace``): a file in
``runs/`` is always complete.  A run that raises is reported in ``DIR/failed/KEY.txt`` (with its
traceback) and does not stop the others.

Seeds: run ``i`` of every method uses the same disturbance seed ``base_seed + i`` (common random
numbers), so the methods are compared on the same disturbance sequences.  Each run loads its
scenario and builds a fresh controller (both cheap against the run), so its result does not
depend on which worker ran it or on the runs before it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from ..errors import ValidationError
from ..settings import SolverName, choice
from ..simulate import DisturbanceMode
from .scenario import DEFAULT_SCENARIO

__all__ = ["RunSpec", "RunSettings", "campaign_specs", "announce", "estimate_seconds", "run_campaign", "run_campaigns",
           "CampaignResult", "CampaignInterrupted", "load_runs", "execute", "code_version", "spec_controller",
           "build_controller", "resolve_factory"]

_FACTORY = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")


@dataclass(frozen=True)
class RunSettings:
    """The settings a campaign's runs share (a study's configuration has them all, under these names)."""

    scenario: str = DEFAULT_SCENARIO  #: scenario file or bundled name
    disturbance: DisturbanceMode = DisturbanceMode.UNIFORM
    max_steps: int | None = None  #: step limit (``None``: the scenario's)
    solver: SolverName = SolverName.AUTO  #: QP back-end of the controllers
    side_choice: bool = True  #: the controllers choose each obstacle's side globally
    base_seed: int = 0  #: seed of run 0 (run ``i``: ``base_seed + i``)


def resolve_factory(path: str):
    """The function a controller factory path ``"package.module:function"`` names; a clear error if none."""
    import importlib

    if not isinstance(path, str) or not _FACTORY.fullmatch(path):
        raise ValidationError(f"a controller factory is 'package.module:function'; got {path!r}")
    module, _, name = path.partition(":")
    try:
        fn = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ValidationError(f"controller factory {path!r} does not import: {exc}") from None
    if not callable(fn):
        raise ValidationError(f"controller factory {path!r} is not a function")
    return fn


def code_version() -> str:
    """``VERSION+HASH``: the package version and a hash of the package's source files (``*.py``, ``*.toml``).

    Compute it once per campaign (it reads every source file) and store it in the specs.
    """
    from .. import __version__

    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for f in sorted(p for ext in ("*.py", "*.toml") for p in root.rglob(ext)):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(f.read_bytes())
    return f"{__version__}+{h.hexdigest()[:12]}"


@dataclass(frozen=True)
class RunSpec:
    """One closed-loop run of a campaign: every setting, and the identity of scenario and code."""

    method: str  #: a method of the scenario
    run: int
    seed: int
    disturbance: DisturbanceMode
    max_steps: int | None  #: step limit (``None``: the scenario's)
    group: str  #: campaign part (``main``, a sweep's grid point, ...), part of the file name
    solver: SolverName  #: QP back-end of the controller
    side_choice: bool  #: the controller chooses each obstacle's side globally (else: a single start)
    scenario: str  #: scenario file or bundled name
    scenario_hash: str  #: sha256 of the scenario file (:attr:`Scenario.content_hash`; with overrides: of both)
    code: str  #: :func:`code_version` of the code that makes the run
    overrides: tuple = ()  #: ((key path, value), ...) applied to the scenario file (a sweep's grid point)
    factory: str = ""  #: controller factory ``"package.module:function"`` (empty: the scenario's own controller)
    options: tuple = ()  #: ((name, value), ...): the factory's keyword options, stored as the run's labels too

    def __post_init__(self) -> None:
        object.__setattr__(self, "overrides", tuple((str(k), _plain(v)) for k, v in self.overrides))
        object.__setattr__(self, "options", tuple((str(k), _plain(v)) for k, v in self.options))
        object.__setattr__(self, "disturbance", choice(DisturbanceMode, self.disturbance, "disturbance"))
        object.__setattr__(self, "solver", choice(SolverName, self.solver, "solver"))
        if self.factory and not _FACTORY.fullmatch(self.factory):
            raise ValidationError(f"factory must be 'package.module:function'; got {self.factory!r}")

    def option(self, name: str, default=None):
        """The factory option ``name`` of this run (``default`` if it has none)."""
        return dict(self.options).get(name, default)

    @cached_property
    def digest(self) -> str:
        """Short hash of every field (scenario hash and code version included)."""
        text = repr(sorted((k, str(v)) for k, v in asdict(self).items()))
        return hashlib.sha256(text.encode()).hexdigest()[:12]

    @cached_property
    def key(self) -> str:
        """File stem, unique per spec: every setting spelled out (the options by value), then :attr:`digest`."""
        steps = "scenario" if self.max_steps is None else str(self.max_steps)
        sides = "sides" if self.side_choice else "single"
        opts = "-".join(_option_text(v) for _, v in self.options) or "own"
        return (f"{self.group}__{self.method}__{opts}__{self.disturbance}__{sides}__{self.solver}__steps-{steps}"
                f"__seed{self.seed}__{Path(self.scenario).stem}__run{self.run:04d}__{self.digest}")

    def labels(self) -> dict:
        """The labels stored in the run's file (the Parquet columns of a run): its options among them."""
        return {"run": self.run, "group": self.group, "solver": str(self.solver),
                "side_choice": bool(self.side_choice), **{k: _label(v) for k, v in self.options}}


def _option_text(v) -> str:
    """An option's value in a file name: every character that is not a letter, digit or one of ``._,=+-`` as ``_``
    (an option is the user's text: no separator may lead the file out of its folder)."""
    text = "none" if v is None else f"{v:.4f}" if isinstance(v, float) else str(v)
    return re.sub(r"[^A-Za-z0-9._,=+-]", "_", text)[:48]


def _label(v):
    """An option as a Parquet column value: ``None`` as NaN (a float column), tuples as text."""
    if v is None:
        return float("nan")
    return json.dumps(v) if isinstance(v, tuple) else v


def campaign_specs(methods, runs: int, settings=None, *, scenario_hash: str | None = None,
                   code: str | None = None, group: str = "main", factory: str = "", options: dict | None = None,
                   base_seed: int | None = None, side_choice: bool | None = None) -> list[RunSpec]:
    """Specs of ``runs`` runs per method (run-major order, so partial campaigns cover all methods).

    ``settings``: a :class:`RunSettings` or any object with its fields (a study's configuration; default
    ``RunSettings()``); ``base_seed`` and ``side_choice`` override its fields of those names.  ``factory`` and
    ``options``: the controller factory and its keyword options (default: the scenario's own controller).
    ``scenario_hash`` and ``code`` identify the scenario file and the code (default: computed here; a caller
    that plans several campaigns computes them once).
    """
    settings = RunSettings() if settings is None else settings
    if isinstance(runs, bool) or int(runs) != runs or int(runs) < 0:
        raise ValidationError(f"runs must be a non-negative integer; got {runs!r}")
    seed0 = settings.base_seed if base_seed is None else int(base_seed)
    if scenario_hash is None:
        from .scenario import load_scenario

        scenario_hash = load_scenario(settings.scenario).content_hash
    code = code_version() if code is None else code
    opts = tuple((options or {}).items())
    return [RunSpec(method=m, run=i, seed=seed0 + i, disturbance=settings.disturbance,
                    max_steps=settings.max_steps, group=group, solver=settings.solver,
                    side_choice=settings.side_choice if side_choice is None else bool(side_choice),
                    scenario=settings.scenario, scenario_hash=scenario_hash, code=code, factory=factory,
                    options=opts)
            for i in range(int(runs)) for m in methods]


@dataclass
class CampaignResult:
    """What :func:`run_campaign` did."""

    done: list[RunSpec] = field(default_factory=list)  #: run now
    skipped: list[RunSpec] = field(default_factory=list)  #: already on disk (and checked to be its result)
    rejected: dict[str, str] = field(default_factory=dict)  #: key -> why its file was moved to rejected/
    failed: dict[str, str] = field(default_factory=dict)  #: key -> one-line error


class CampaignInterrupted(Exception):
    """Raised on Ctrl-C after the finished runs are saved."""

    def __init__(self, result: CampaignResult, total: int):
        self.result = result
        super().__init__(f"interrupted: {len(result.done) + len(result.skipped)} of {total} runs are saved;"
                         " rerun the same command to finish the rest")


def _plain(v):
    """A sweep value as a plain (hashable, JSON-able) Python value."""
    if isinstance(v, (list, tuple)):
        return tuple(_plain(x) for x in v)
    if isinstance(v, np.generic):
        return v.item()
    return v


#: scenarios a worker process has built, by (file, content hash, overrides): runs of one campaign share the
#: parsed file and its tube sets instead of building them for every run (a changed file is a new entry)
_SCENARIOS: dict = {}


def spec_scenario(spec: RunSpec):
    """The scenario of a spec: its file with the spec's overrides applied (built once per process and content)."""
    import hashlib

    from .scenario import load_scenario, scenario_path

    path = scenario_path(spec.scenario)
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        digest = None  # load_scenario says what is wrong with the file
    key = (str(path), digest, repr(spec.overrides))
    scen = _SCENARIOS.get(key) if digest is not None else None
    if scen is None:
        scen = load_scenario(spec.scenario)
        scen = scen.with_overrides(spec.overrides) if spec.overrides else scen
        if len(_SCENARIOS) >= 64:
            _SCENARIOS.clear()
        _SCENARIOS[key] = scen
    return scen


#: fault injection for the tests: the first worker that creates this file kills itself (SIGKILL) mid-run
FAULT_KILL_ONCE = "GRANMPC_FAULT_KILL_WORKER_ONCE"


def _fault_hook() -> None:
    path = os.environ.get(FAULT_KILL_ONCE)
    if not path:
        return
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


def simulate_spec(spec: RunSpec):
    """Simulate one spec; returns the run's table (:meth:`~granmpc.study.results.Run.to_table`; no file written: a
    remote worker calls this).

    BLAS runs on one thread here, whatever the executor (a multi-threaded BLAS sums in another order:
    the same run would differ in the last digits between a laptop's processes and a cluster's workers).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _simulate(spec)


#: a campaign of at least this many runs gets an estimate of its time before it starts
ESTIMATE_FROM_RUNS = 100


def estimate_seconds(specs: list[RunSpec], jobs: int) -> float:
    """An estimate of a campaign's wall time on ``jobs`` workers: one run per method (and controller factory and
    options; at the first grid point that has it) timed here, times the campaign's runs of that method."""
    import time

    from .results import simulate_run

    per_run: dict = {}
    total = 0.0
    for s in specs:
        key = (s.method, s.factory, s.options)
        if key not in per_run:
            scen = spec_scenario(s)
            ctrl = spec_controller(scen, s)
            t0 = time.perf_counter()
            simulate_run(scen, ctrl, method=s.method, seed=s.seed, max_steps=s.max_steps, record_plans=False)
            per_run[key] = time.perf_counter() - t0
        total += per_run[key]
    return total / max(1, jobs)


def announce(specs: list[RunSpec], jobs: int | None, scheduler: str | None, log) -> None:
    """Before a long campaign (:data:`ESTIMATE_FROM_RUNS` runs or more): how many runs and about how long
    (:func:`estimate_seconds`), on ``log``."""
    from .limits import local_jobs

    if len(specs) < ESTIMATE_FROM_RUNS:
        return
    workers = local_jobs(jobs) if scheduler in (None, "local") else (jobs or 1)
    t = estimate_seconds(specs, workers)
    log(f"{len(specs)} runs planned: about {t / 60:.1f} min on {workers} workers (an estimate from one timed run per"
        " method; runs already saved are skipped)")


def build_controller(scen, method: str, *, factory: str = "", options=(), solver, side_choice: bool):
    """A run's controller: ``factory(scen, method, solver=, side_choice=, **options)``, else (no factory) the
    scenario's own."""
    if not factory:
        return scen.controller(method, solver=solver, side_choice=side_choice)
    return resolve_factory(factory)(scen, method, solver=solver, side_choice=side_choice, **dict(options))


def spec_controller(scen, spec: RunSpec):
    """The controller of a spec's run (:func:`build_controller`)."""
    return build_controller(scen, spec.method, factory=spec.factory, options=spec.options, solver=spec.solver,
                            side_choice=spec.side_choice)


def _simulate(spec: RunSpec):
    from .results import simulate_run

    scen = spec_scenario(spec)
    if scen.content_hash != spec.scenario_hash:
        raise ValidationError(f"{scen.source} changed since the campaign was planned (content hash"
                              f" {scen.content_hash[:12]}, spec {spec.scenario_hash[:12]}); plan it again")
    ctrl = spec_controller(scen, spec)
    _fault_hook()
    run = simulate_run(scen, ctrl, method=spec.method, seed=spec.seed, disturbance=spec.disturbance,
                       max_steps=spec.max_steps, labels=spec.labels())
    return run.to_table()


def write_run(frame, spec: RunSpec, runs_dir: str | Path) -> Path:
    """Write a run's table (or frame) to ``runs_dir/KEY.parquet`` atomically, with its provenance; returns its path."""
    out = Path(runs_dir) / f"{spec.key}.parquet"
    tmp = out.with_name(f".{spec.key}.{os.getpid()}.tmp")
    from .lock import writing

    with writing(out):
        _write_with_provenance(frame, tmp, spec)
        os.replace(tmp, out)
    return out


def execute(spec: RunSpec, runs_dir: str | Path) -> Path:
    """Simulate one spec and write ``runs_dir/KEY.parquet`` atomically; returns the path."""
    return write_run(simulate_spec(spec), spec, runs_dir)


#: Parquet metadata keys of a run file: what it is a result of
PROVENANCE = ("granmpc_run_key", "granmpc_scenario_hash", "granmpc_code")


#: Parquet metadata key of the digest of a run file's data (:func:`data_digest`)
DIGEST = "granmpc_data_digest"
#: the columns of a run file that say whose run it is, and the spec's field each must equal on every row
OWN_COLUMNS = (("method", "method"), ("seed", "seed"), ("run", "run"), ("group", "group"))


def data_digest(table) -> str:
    """sha256 of a table's data (its columns by name and value, numbers with their dtype; not its metadata): what a
    run file holds, computed when it is written and checked when it is read."""
    import pyarrow as pa

    h = hashlib.sha256()
    for name in sorted(table.column_names):  # (the values, not the type's spelling: Parquet renames a list's item)
        col = table.column(name)
        h.update(f"{name}\0".encode())
        if pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
            values = np.ascontiguousarray(col.to_numpy(zero_copy_only=False))
            h.update(f"{values.dtype.str}\0".encode())
            h.update(values.tobytes())
            h.update(np.asarray(col.is_null().to_numpy(zero_copy_only=False)).tobytes())
        else:
            h.update(json.dumps(col.to_pylist(), allow_nan=True, default=str).encode())
    return h.hexdigest()


def content_problem(table, spec: RunSpec) -> str | None:
    """Why a run's table is not ``spec``'s run by its own columns (``None``: it is): every row's method, seed, run
    and grid point (``group``) equal the spec's."""
    for column, field_ in OWN_COLUMNS:
        if column not in table.column_names:
            return f"has no column {column!r}"
        want = getattr(spec, field_)
        got = set(table.column(column).to_pylist())
        if got != {want}:
            return f"holds {column} = {sorted(got, key=str)!r} in its own column, not {want!r}"
    return None


def _write_with_provenance(frame, path: Path, spec: RunSpec) -> None:
    """The run's frame as Parquet, its key, scenario hash and code version and the digest of its data in the file's
    metadata; refused (:class:`~granmpc.errors.ValidationError`) if its own columns are not the spec's run (a
    worker's or a cluster's answer is checked like a file before it is written)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = frame if isinstance(frame, pa.Table) else pa.Table.from_pandas(frame, preserve_index=False)
    why = content_problem(table, spec)
    if why is not None:
        raise ValidationError(f"the result handed back for {spec.key} {why}; not written")
    meta = dict(table.schema.metadata or {})
    meta.update({k.encode(): v.encode() for k, v in zip(PROVENANCE, (spec.key, spec.scenario_hash, spec.code))})
    meta[DIGEST.encode()] = data_digest(table).encode()
    # every setting of the run spelled out (the key abbreviates the overrides of a sweep's grid point)
    meta[b"granmpc_run_spec"] = json.dumps(asdict(spec), default=str).encode()
    pq.write_table(table.replace_schema_metadata(meta), path)


def check_run_file(path: Path, spec: RunSpec) -> str | None:
    """Why the file at ``path`` is not the result of ``spec`` (``None``: it is), by its metadata and by its content:
    it does not read whole (footer or data pages damaged), its recorded key, scenario hash or code version differ
    from the spec's, its data do not match the digest written beside them, or its own columns (method, seed, run,
    grid point) are not the spec's.  Damage and mix-ups are what this catches, not forgery: whoever can write the
    folder can write a matching digest."""
    try:
        table = _read(path)
    except Exception as exc:  # any damage: truncated, empty, not Parquet, a page that does not decode
        return _damaged(exc)
    return table_problem(table, spec)


def _read(path: Path):
    """A run file's whole table (``ParquetFile.read``: the table of ``read_table`` without the dataset layer, 2x
    faster)."""
    import pyarrow.parquet as pq

    with pq.ParquetFile(path) as pf:
        return pf.read(use_threads=False)


def table_problem(table, spec: RunSpec) -> str | None:
    """Why a run file's table is not ``spec``'s result (``None``: it is): its metadata (key, scenario hash, code
    version), the digest of its data, its own columns."""
    meta = table.schema.metadata or {}
    why = _provenance_problem(meta, spec)
    if why is not None:
        return why
    recorded = meta.get(DIGEST.encode(), b"").decode()
    if recorded != data_digest(table):
        return f"its data do not match the digest written beside them ({recorded[:12] or 'none'})"
    return content_problem(table, spec)


def _damaged(exc: Exception) -> str:
    return f"does not open as Parquet ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"


def _provenance_problem(meta: dict, spec: RunSpec) -> str | None:
    """Why a file's metadata ``meta`` is not that of ``spec``'s result (``None``: it is)."""
    want = dict(zip(PROVENANCE, (spec.key, spec.scenario_hash, spec.code)))
    for k, v in want.items():
        got = meta.get(k.encode(), b"").decode()
        if got != v:
            return f"records {k} = {got or 'nothing'!r}, not {v!r}"
    return None


def _sort_existing(specs: list[RunSpec], runs_dir: Path, res: CampaignResult) -> list[RunSpec]:
    """Specs still to run: those without a file, and those whose file is not their result (moved to
    ``rejected/``, reported in ``res.rejected``, and recomputed)."""
    todo = []
    for s in specs:
        f = runs_dir / f"{s.key}.parquet"
        if not f.exists():
            todo.append(s)
            continue
        why = check_run_file(f, s)
        if why is None:
            res.skipped.append(s)
            continue
        rejected = runs_dir.parent / "rejected"
        rejected.mkdir(exist_ok=True)
        os.replace(f, rejected / f.name)
        res.rejected[s.key] = why
        todo.append(s)
    return todo


#: seconds between a worker's checks that its parent is alive (where the kernel cannot tell it)
PARENT_POLL_S = 1.0


def _worker_init(parent: int) -> None:
    """Worker initializer: Ctrl-C is handled by the parent, and the worker dies with its parent.

    The worker leaves the terminal's process group (a Ctrl-C there reaches only the parent) and
    ignores SIGINT; OSQP's own interrupt check would otherwise abort a solve mid-run.  Because it
    left the group, a signal to the command's group no longer reaches it: so a daemon thread ends
    the worker once its parent is gone (``getppid`` changes, checked every :data:`PARENT_POLL_S`
    seconds), and a killed ``granmpc`` (SIGKILL included) leaves no worker behind.  (The kernel's
    ``PR_SET_PDEATHSIG`` is not used: it fires when the *thread* that forked the worker ends.)
    """
    import signal
    import threading
    import time

    try:
        if hasattr(os, "setpgrp"):  # (POSIX; on Windows a console's Ctrl-C is ignored below, the watch does the rest)
            os.setpgrp()
    except OSError:  # pragma: no cover - not permitted on some platforms
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    import multiprocessing

    ppid = os.getppid()  # the pool's parent (the command itself, or a fork server)
    if ppid == 1 or (multiprocessing.get_start_method() == "fork" and ppid != parent):
        os._exit(1)  # the command died before this worker started

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="granmpc-parent-watch").start()


def _execute_safe(spec: RunSpec, runs_dir: str):
    try:
        execute(spec, runs_dir)
        return spec, None
    except Exception as exc:  # reported per run, the campaign goes on
        return spec, (f"{type(exc).__name__}: {exc}", traceback.format_exc())


def run_campaign(specs: list[RunSpec], out_dir: str | Path, *, jobs: int | None = None, progress: bool = True,
                 description: str = "runs", scheduler: str | None = None) -> CampaignResult:
    """Run every spec without a file in ``out_dir/runs`` (see module docstring).

    Parameters
    ----------
    specs : list of RunSpec
        Each names its scenario (loaded by the run itself).
    out_dir : path
        Campaign folder; ``runs/`` and ``failed/`` are created inside.
    jobs : int, optional
        Worker processes (default: all cores); ``1`` runs in this process.
    progress : bool
        Show a progress bar (tqdm, on stderr).
    scheduler : str, optional
        Run on Dask (:mod:`granmpc.study.dask_executor`): ``"local"`` starts a ``LocalCluster`` of ``jobs``
        worker processes, ``"tcp://host:port"`` uses an existing cluster; default: local worker processes.
    """
    return run_campaigns({description: (specs, out_dir)}, jobs=jobs, progress=progress, description=description,
                         scheduler=scheduler)[description]


def run_campaigns(parts: dict, *, jobs: int | None = None, progress: bool = True, description: str = "runs",
                  scheduler: str | None = None) -> dict[str, CampaignResult]:
    """Several campaigns (``{name: (specs, out_dir)}``) in one pool of workers and one progress bar, so that no
    core waits at the end of one part while the next could start; returns each part's result."""
    from tqdm.auto import tqdm

    if jobs is not None and int(jobs) < 1:
        raise ValidationError(f"jobs must be at least 1; got {jobs}")
    from .limits import local_jobs

    # local processes beyond the cores only share them (a remote cluster's workers are its own)
    jobs = local_jobs(None if jobs is None else int(jobs)) if scheduler is None or scheduler == "local" else \
        int(jobs or os.cpu_count() or 1)
    keys = [s.key for specs, _ in parts.values() for s in specs]
    if len(set(keys)) != len(keys):
        raise ValidationError("campaign specs must be unique")
    results, todo, books = {}, [], {}
    for name, (specs, out_dir) in parts.items():
        runs_dir = Path(out_dir) / "runs"
        runs_dir.mkdir(parents=True, exist_ok=True)
        for stale in runs_dir.glob(".*.tmp"):  # left by a killed worker: never a finished run
            stale.unlink(missing_ok=True)
        res = results[name] = CampaignResult()
        for s in _sort_existing(specs, runs_dir, res):
            todo.append((s, str(runs_dir)))
            books[s.key] = (res, Path(out_dir) / "failed")
    total = len(keys)
    bar = tqdm(total=total, initial=total - len(todo), desc=description, unit="run", disable=not progress,
               dynamic_ncols=True)
    recorder = _Recorder(books, bar)
    try:
        if scheduler is not None and todo:
            from .dask_executor import run_dask

            run_dask(todo, scheduler, jobs, recorder, simulate_spec, write_run)
        else:
            _run_all(todo, jobs, recorder)
    except KeyboardInterrupt:
        from .._interrupt import acknowledge

        acknowledge()
        bar.close()
        # what is on disk counts (runs finished while the pool shut down included)
        merged = CampaignResult()
        for res in results.values():
            merged.done += res.done
            merged.skipped += res.skipped
        recorded = {s.key for s in merged.done}
        late = [s for s, d in todo if s.key not in recorded and (Path(d) / f"{s.key}.parquet").exists()]
        for s in late:
            books[s.key][0].done.append(s)
        merged.done += late
        raise CampaignInterrupted(merged, total) from None
    bar.close()
    return results


class _Recorder:
    """Books each finished run into its campaign's result (and ``failed/``) and advances the progress bar."""

    def __init__(self, books: dict, bar):
        self.books, self.bar = books, bar

    def __call__(self, spec: RunSpec, err) -> None:
        res, failed_dir = self.books[spec.key]
        if err is None:
            res.done.append(spec)
            (failed_dir / f"{spec.key}.txt").unlink(missing_ok=True)
        else:
            res.failed[spec.key] = err[0]
            failed_dir.mkdir(parents=True, exist_ok=True)
            (failed_dir / f"{spec.key}.txt").write_text(err[1])
        self.bar.update(1)


#: how often a run is restarted after the worker process running it died (killed, out of memory)
WORKER_RETRIES = 3


def _run_all(todo: list[tuple[RunSpec, str]], jobs: int, record: _Recorder) -> None:
    """Execute ``todo`` (spec, runs folder) here (one job or one run) or in a pool of worker processes.

    If a worker process dies the pool breaks; the runs not finished are started again in a new pool
    (at most :data:`WORKER_RETRIES` times each; then they are reported as failed).
    """
    if jobs == 1 or len(todo) <= 1:
        for s, d in todo:
            record(*_execute_safe(s, d))
        return
    left, attempts = list(todo), dict.fromkeys((s.key for s, _ in todo), 0)
    while left:
        left = _pool_round(left, jobs, record)
        for s, _ in left:
            attempts[s.key] += 1
        for s, _ in [t for t in left if attempts[t[0].key] > WORKER_RETRIES]:
            record(s, ("worker died", f"the worker process running {s.key} died {attempts[s.key]} times"
                                      " (killed, or out of memory)"))
        left = [t for t in left if attempts[t[0].key] <= WORKER_RETRIES]


def _pool_round(todo: list[tuple[RunSpec, str]], jobs: int, record: _Recorder) -> list[tuple[RunSpec, str]]:
    """One pool over ``todo``; returns the runs left unfinished when a worker died (empty: all recorded)."""
    with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), initializer=_worker_init,
                             initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(_execute_safe, s, d): (s, d) for s, d in todo}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in finished:
                    item = pending.pop(f)
                    try:
                        record(*f.result())
                    except BrokenProcessPool:
                        pending[f] = item
                        return list(pending.values())
        except KeyboardInterrupt:
            from .._interrupt import acknowledge

            acknowledge()
            _interrupt(pool, pending)
            raise
    return []


#: seconds the runs in progress get to finish and be saved after a Ctrl-C, before their workers are ended (the
#: command's one-line "interrupted" answer comes within about this time)
INTERRUPT_GRACE_S = 1.0


def _interrupt(pool: ProcessPoolExecutor, pending: dict) -> None:
    """Ctrl-C: drop the queued runs, give the running ones :data:`INTERRUPT_GRACE_S` to finish (each saves itself
    atomically), then end the workers; a run cut short is simply not saved and is computed by the next resume."""
    for f in pending:
        f.cancel()
    wait(list(pending), timeout=INTERRUPT_GRACE_S)
    procs = list(getattr(pool, "_processes", {}).values())  # (the executor has no public handle on them)
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(2.0)


def load_runs(out_dir: str | Path, specs: list[RunSpec] | None = None):
    """The recorded runs of a campaign folder, as :class:`~granmpc.study.results.Run` objects.

    With ``specs``, exactly those runs, in that order (missing files raise); otherwise every file.
    """
    from .results import run_from_table

    runs_dir = Path(out_dir) / "runs"
    if specs is None:
        files = sorted(runs_dir.glob("*.parquet"))
        return [run_from_table(_read(f)) for f in files]
    files = [runs_dir / f"{s.key}.parquet" for s in specs]
    missing = [f.name for f in files if not f.exists()]
    if missing:
        raise ValidationError(f"{runs_dir}: {len(missing)} runs missing (first: {missing[0]}); rerun the campaign")
    out = []
    for f, s in zip(files, specs):  # never count a file that is not the spec's result
        try:
            table = _read(f)  # one read: the provenance is in its metadata
        except Exception as exc:
            raise ValidationError(f"{f}: {_damaged(exc)}; rerun the campaign to recompute it") from exc
        why = table_problem(table, s)
        if why is not None:
            raise ValidationError(f"{f}: {why}; rerun the campaign to recompute it")
        out.append(run_from_table(table))
    return out

