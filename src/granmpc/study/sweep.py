"""``granmpc sweep SWEEP.toml``: a parameter sweep over a scenario's keys, on local processes or Dask.

A sweep file names a base scenario, the methods, the seeded runs per grid point and the axes of the
grid, each axis by the scenario format's dotted key paths (``docs/scenario-format.md``)::

    [sweep]
    name = "sweep_risk"
    scenario = "robot_paper"          # a file or a bundled name
    methods = ["granularity", "single_rsmpc", "single_rmpc"]
    runs = 10                         # seeded runs per grid point and method (seeds base_seed, base_seed + 1, ...)
    # optional: a controller factory "package.module:function" and its options (default: the scenario's own)
    controller = "mylab.controllers:tuned"    # called as tuned(scenario, method, solver=, side_choice=, **options)
    options = { horizon_scale = 2 }

    [[axes]]
    name = "risk"
    keys = ["scenario.risk"]
    values = [0.6, 0.7, 0.8, 0.9, 0.95, 0.99]

    [[axes]]                          # several keys move together: one value per key
    name = "Ns"
    keys = ["methods.granularity.segments.0.steps", "methods.granularity.segments.1.steps"]
    values = [[3, 17], [5, 15]]

The grid is the product of the axes.  A method that an axis does not affect (a key under another
method's table, a risk for a method without stochastic segments, a model it does not use) skips that
axis: it runs once per value of the others, and the sweep says so.  Every run is a
:class:`~granmpc.study.campaign.RunSpec` with the grid point's overrides, so resume, provenance and
the rejection of damaged or foreign files are those of every campaign.  Outputs in ``--out``:
``runs/`` (one Parquet file per run), ``runs.parquet`` (one row per run: the tidy dataset),
``points.csv`` (a summary per grid point and method), ``summary.json`` and ``figures/``.
"""

from __future__ import annotations

import itertools
import json
import re
import time
from dataclasses import dataclass, replace
from pathlib import Path

from ..errors import ScenarioError, ValidationError
from ..settings import SolverName, choice
from ..simulate import DisturbanceMode
from .campaign import RunSettings, announce, build_controller, resolve_factory

__all__ = ["Axis", "Sweep", "load_sweep", "sweep_specs", "run_sweep", "sweep_path", "BUNDLED"]

BUNDLED = Path(__file__).with_name("sweeps")
_SWEEP_KEYS = {"name", "description", "scenario", "methods", "runs", "base_seed", "controller", "options",
               "solver", "side_choice", "max_steps", "disturbance"}
_TOP_KEYS = {"sweep", "axes"}
_AXIS_KEYS = {"name", "keys", "values", "labels", "cause"}
_AXIS_REQUIRED = ("name", "keys", "values")
#: a key path of an axis that sets an option of the sweep's controller factory instead of a scenario key
OPTION_PREFIX = "options."
_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


@dataclass(frozen=True)
class Axis:
    """One axis of the grid: its name, the key paths it sets, and per value one entry per key; optionally the
    values' names in reports (``labels``) and what the axis stands for when a cell's outcome changes along it
    (``cause``, e.g. "the coarse noise")."""

    name: str
    keys: tuple[str, ...]
    values: tuple[tuple, ...]
    labels: tuple[str, ...] = ()
    cause: str = ""

    def shown(self, i: int) -> str:
        """Value ``i`` as a report writes it: its label, else the value."""
        return self.labels[i] if self.labels else json.dumps(self.label(i))

    def scenario_keys(self) -> list[tuple[int, str]]:
        """The (position, key path) of the keys that set the scenario (not a factory option)."""
        return [(j, k) for j, k in enumerate(self.keys) if not k.startswith(OPTION_PREFIX)]

    def label(self, i: int):
        """The value to show for index ``i`` (the first key's value)."""
        v = self.values[i][0]
        return list(v) if isinstance(v, tuple) else v

    def token(self, i: int) -> str:
        """Index ``i`` in a grid point's name: ``name=value`` (``risk=0.8``) where every value of the axis is a
        number or a word and the axis's values give distinct names, else ``name#i`` (matrices, long values)."""
        names = [_token(row[0]) for row in self.values]
        if None in names or len(set(names)) != len(names):
            return f"{self.name}#{i}"
        return f"{self.name}={names[i]}"

    def tidy(self, i: int):
        """The value of index ``i`` in the tidy dataset: the number or string itself, or, if any value of the axis
        is an array (a matrix), the JSON text of each (one column type per axis)."""
        if any(isinstance(row[0], (list, tuple)) for row in self.values):
            return json.dumps(self.label(i), separators=(",", ":"))
        return self.label(i)


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep file."""

    name: str
    description: str
    scenario: str
    methods: tuple[str, ...]
    runs: int
    config: RunSettings  #: the settings every run shares
    axes: tuple[Axis, ...]
    source: str
    factory: str = ""  #: the controller factory (empty: the scenario's own controller)
    options: tuple = ()  #: ((name, value), ...): the factory's options


def _token(v) -> str | None:
    """A value as it appears in a file name, or None if it does not fit one."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, int | float):
        return f"{v:.6g}"
    if isinstance(v, str) and _NAME.fullmatch(v) and len(v) <= 24:
        return v
    if isinstance(v, tuple) and 0 < len(v) <= 4 and all(isinstance(x, int | float) and not isinstance(x, bool)
                                                        for x in v):
        return ",".join(f"{x:.6g}" for x in v)  # a short vector: a velocity, a centre
    return None


def sweep_path(name_or_path: str | Path) -> Path:
    """A sweep file's path: the given path, else the bundled sweep of that name."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return BUNDLED / f"{name_or_path}.toml"


def _unknown(table: dict, allowed: set, where: str, src: str) -> None:
    import difflib

    for k in table:
        if k not in allowed:
            hint = difflib.get_close_matches(k, sorted(allowed), n=1)
            raise ScenarioError(f"{src}: unknown key {where}{k!r}" + (f" (did you mean {hint[0]!r}?)" if hint else "")
                                + f"; allowed: {sorted(allowed)}")


def _axis(i: int, t, src: str) -> Axis:
    where = f"axes[{i}]"
    if not isinstance(t, dict):
        raise ScenarioError(f"{src}: {where} must be a table with name, keys and values")
    _unknown(t, _AXIS_KEYS, f"in {where}: ", src)
    for k in _AXIS_REQUIRED:
        if k not in t:
            raise ScenarioError(f"{src}: {where} needs the key {k!r}")
    name, keys, values = t["name"], t["keys"], t["values"]
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ScenarioError(f"{src}: {where}.name must be a word (letters, digits, _); got {name!r}")
    keys = [keys] if isinstance(keys, str) else keys
    if not keys or not all(isinstance(k, str) for k in keys):
        raise ScenarioError(f"{src}: {where}.keys must be key paths (strings); got {t['keys']!r}")
    if not isinstance(values, list) or not values:
        raise ScenarioError(f"{src}: {where}.values must be a non-empty list; got {values!r}")
    rows = []
    for j, v in enumerate(values):
        row = v if len(keys) > 1 else [v]
        if not isinstance(row, list) or len(row) != len(keys):
            raise ScenarioError(f"{src}: {where}.values[{j}] must have one entry per key ({len(keys)}); got {v!r}")
        rows.append(tuple(tuple(x) if isinstance(x, list) else x for x in row))
    labels, cause = t.get("labels", []), t.get("cause", "")
    if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels) or (labels and len(labels) !=
                                                                                       len(rows)):
        raise ScenarioError(f"{src}: {where}.labels must be one string per value ({len(rows)}); got {labels!r}")
    if not isinstance(cause, str):
        raise ScenarioError(f"{src}: {where}.cause must be a string; got {cause!r}")
    return Axis(name, tuple(keys), tuple(rows), tuple(labels), cause)


def load_sweep(name_or_path: str | Path) -> Sweep:
    """Parse and check a sweep file (every key path is applied to the base scenario once, so a wrong one fails
    here, before any run)."""
    path = sweep_path(name_or_path)
    if not path.exists():
        raise ScenarioError(f"sweep file not found: {path}")
    src = str(path)
    from .scenario import read_toml

    raw = read_toml(path.read_bytes(), src)
    _unknown(raw, _TOP_KEYS, "", src)
    sw = raw.get("sweep")
    if not isinstance(sw, dict):
        raise ScenarioError(f"{src}: missing table [sweep]")
    _unknown(sw, _SWEEP_KEYS, "in [sweep]: ", src)
    axes = tuple(_axis(i, t, src) for i, t in enumerate(raw.get("axes", [])))
    if len({a.name for a in axes}) != len(axes):
        raise ScenarioError(f"{src}: axis names must differ; got {[a.name for a in axes]}")
    _grid_size(axes, sw, src)
    sweep = _sweep(sw, axes, src, path.stem)
    _check_axes(sweep)
    return sweep


def _grid_size(axes, sw: dict, src: str) -> None:
    """The grid's points and its runs against the limits (:mod:`granmpc.study.limits`), before anything is planned
    (every method counted as running every point: an upper bound)."""
    import math

    from .limits import check

    points = math.prod(len(a.values) for a in axes)
    runs = sw.get("runs", 10)
    methods = sw.get("methods")
    try:
        check("grid_points", points, "[[axes]]")
        if isinstance(runs, int) and not isinstance(runs, bool):
            check("runs", runs * points * (len(methods) if isinstance(methods, list) and methods else 1),
                  "[sweep].runs x grid points x methods")
    except ValidationError as exc:
        raise ScenarioError(f"{src}: {exc}") from None


def _sweep(sw: dict, axes, src: str, stem: str) -> Sweep:
    from .scenario import load_scenario

    scenario = sw.get("scenario", "robot_paper")
    if not isinstance(scenario, str):
        raise ScenarioError(f"{src}: [sweep].scenario must be a scenario file or bundled name; got {scenario!r}")
    scen = load_scenario(scenario)
    # the defaults fit the scenario: its own methods and its own controllers
    methods = sw.get("methods", list(scen.methods))
    if not isinstance(methods, list) or not methods or not all(isinstance(m, str) for m in methods):
        raise ScenarioError(f"{src}: [sweep].methods must be a non-empty list of the scenario's method names"
                            f" ({sorted(scen.methods)}); got {methods!r}")
    methods = tuple(methods)
    word = re.sub(r"\W", "_", stem)
    name = sw.get("name", word if _NAME.match(word) else "sweep_" + word)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ScenarioError(f"{src}: [sweep].name must be a word (letters, digits, _: it names files); got {name!r}")
    for m in methods:
        if m not in scen.methods:
            raise ScenarioError(f"{src}: [sweep].methods: unknown method {m!r}; the scenario has"
                                f" {sorted(scen.methods)}")
    runs = sw.get("runs", 10)
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise ScenarioError(f"{src}: [sweep].runs must be a positive integer; got {runs!r}")
    try:
        config = RunSettings(solver=choice(SolverName, sw.get("solver", RunSettings.solver), "[sweep].solver"),
                             side_choice=_setting(sw, "side_choice", bool, True),
                             max_steps=_setting(sw, "max_steps", int, None, 1),
                             disturbance=choice(DisturbanceMode, sw.get("disturbance", "uniform"),
                                                "[sweep].disturbance"),
                             base_seed=_setting(sw, "base_seed", int, 0, 0), scenario=scenario)
        factory, options = _factory(sw, scen, methods, config)
    except ValidationError as exc:
        raise ScenarioError(f"{src}: {exc}") from exc
    return Sweep(name, str(sw.get("description", "")), scenario, methods, runs, config, axes, src, factory, options)


def _factory(sw: dict, scen, methods, config: RunSettings) -> tuple[str, tuple]:
    """``[sweep].controller`` and ``[sweep].options``, checked by building each method's controller once (a wrong
    option fails here, before any run)."""
    factory, options = sw.get("controller", ""), sw.get("options", {})
    if not isinstance(options, dict):
        raise ValidationError(f"[sweep].options must be a table of the controller factory's options; got {options!r}")
    if options and not factory:
        raise ValidationError("[sweep].options needs [sweep].controller (the scenario's own controller takes none)")
    if not factory:
        return "", ()
    resolve_factory(factory)  # (a path that does not import is named as such)
    for m in methods:
        try:
            build_controller(scen, m, factory=factory, options=options, solver=config.solver,
                             side_choice=config.side_choice)
        except TypeError as exc:
            raise ValidationError(f"[sweep].options {sorted(options)} do not fit {factory!r}: {exc}") from None
        except ValidationError as exc:
            raise ValidationError(f"[sweep].controller {factory!r} with options {options}, method {m!r}: {exc}"
                                  ) from None
    return factory, tuple(options.items())


def _setting(sw: dict, key: str, kind: type, default, least=None):
    """``[sweep].key`` checked for its type (``kind``: bool, int or float) and lower bound, or ``default``."""
    v = sw.get(key, default)
    if v is default:
        return v
    names = {bool: "true or false", int: "an integer", float: "a number"}
    ok = isinstance(v, bool) if kind is bool else (not isinstance(v, bool) and isinstance(v, int | float)
                                                   and (kind is float or isinstance(v, int)))
    if not ok or (least is not None and not v >= least):
        bound = f" >= {least}" if least is not None and kind is not bool else ""
        raise ValidationError(f"[sweep].{key} must be {names[kind]}{bound}; got {v!r}")
    return kind(v)


def _check_axes(sweep: Sweep) -> None:
    """Every value of every axis applied to the base scenario (alone), and every option value to the controller
    factory (one method's controller built): a wrong key or value fails by its axis."""
    from .scenario import load_scenario

    scen = load_scenario(sweep.scenario)
    for a in sweep.axes:
        if len(a.scenario_keys()) < len(a.keys) and not sweep.factory:
            raise ScenarioError(f"{sweep.source}: axis {a.name!r} sets a controller option ({OPTION_PREFIX}...);"
                                " that needs [sweep].controller")
        for j in range(len(a.values)):
            try:
                scen.with_overrides([(k, a.values[j][i]) for i, k in a.scenario_keys()])
                if len(a.scenario_keys()) < len(a.keys):
                    build_controller(scen, sweep.methods[0], factory=sweep.factory,
                                     options=dict(sweep.options) | point_options(a, j), solver=sweep.config.solver,
                                     side_choice=sweep.config.side_choice)
            except TypeError as exc:
                raise ScenarioError(f"{sweep.source}: axis {a.name!r}, value {j} ({a.label(j)!r}): the controller"
                                    f" factory takes no such option: {exc}") from None
            except (ScenarioError, ValidationError) as exc:
                raise ScenarioError(f"{sweep.source}: axis {a.name!r}, value {j} ({a.label(j)!r}): {exc}") from None


def point_options(axis: Axis, i: int) -> dict:
    """The controller options value ``i`` of ``axis`` sets (its ``options.NAME`` keys)."""
    return {k[len(OPTION_PREFIX):]: axis.values[i][j] for j, k in enumerate(axis.keys) if k.startswith(OPTION_PREFIX)}


def affects(axis: Axis, method: str, scen) -> bool:
    """Does the axis change ``method``'s runs?  Not when every key lies under another method's table, sets
    the risk of a method without stochastic segments, or sets a model the method does not use."""
    specs = scen.methods[method]
    used = {s["model"] for s in specs}
    stochastic = any(s["kind"] == "stochastic" for s in specs)
    for key in axis.keys:
        if key.startswith(OPTION_PREFIX):
            return True
        parts = key.split(".")
        if parts[0] == "methods" and len(parts) > 1 and parts[1] != method:
            continue
        if key == "scenario.risk" and not stochastic:
            continue
        if parts[0] == "models" and len(parts) > 1 and parts[1] not in used:
            continue
        return True
    return False


def grid(sweep: Sweep, method: str, scen) -> tuple[list[Axis], list[tuple[int, ...]]]:
    """The axes that affect ``method`` and the index tuples of its grid points over them."""
    axes = [a for a in sweep.axes if affects(a, method, scen)]
    return axes, list(itertools.product(*(range(len(a.values)) for a in axes)))


def sweep_specs(sweep: Sweep) -> tuple[list, dict]:
    """Every run of the sweep and, per run key, its grid point ``{axis name: value index}`` (skipped axes absent)."""
    from .campaign import campaign_specs, code_version
    from .scenario import load_scenario

    scen = load_scenario(sweep.scenario)
    code = code_version()
    specs, points = [], {}
    for m in sweep.methods:
        axes, idx = grid(sweep, m, scen)
        for point in idx:
            overrides = tuple((k, a.values[i][j]) for a, i in zip(axes, point) for j, k in a.scenario_keys())
            options = dict(sweep.options)
            for a, i in zip(axes, point):
                options |= point_options(a, i)
            derived = scen.with_overrides(overrides) if overrides else scen
            group = "-".join([sweep.name, *(a.token(i) for a, i in zip(axes, point))])
            for s in campaign_specs((m,), sweep.runs, sweep.config, scenario_hash=derived.content_hash, code=code,
                                    factory=sweep.factory, options=options,
                                    group=group):
                s = replace(s, overrides=overrides)
                specs.append(s)
                points[s.key] = {a.name: i for a, i in zip(axes, point)}
    return specs, points


def skipped_axes(sweep: Sweep) -> dict[str, list[str]]:
    """Per method, the axes it skips (the method does not use what they set)."""
    from .scenario import load_scenario

    scen = load_scenario(sweep.scenario)
    return {m: [a.name for a in sweep.axes if not affects(a, m, scen)] for m in sweep.methods}


def run_sweep(sweep: Sweep, out_dir: str | Path, *, jobs: int | None = None, scheduler: str | None = None,
              progress: bool = True, log=print) -> dict:
    """Run (or resume) the sweep; write the dataset, the per-point summary, the report and the figures; return the
    summary.  The folder is locked while it runs (:func:`~granmpc.study.lock.folder_lock`): a second sweep, study or
    episode on it is refused, naming this one."""

    from .lock import folder_lock

    out = Path(out_dir)
    with folder_lock(out, f"granmpc sweep {sweep.name}"):
        return _run_sweep(sweep, out, jobs, scheduler, progress, log)


def _run_sweep(sweep: Sweep, out: Path, jobs, scheduler, progress: bool, log) -> dict:
    from .campaign import run_campaign
    from .sweep_data import write_outputs

    specs, points = sweep_specs(sweep)
    announce(specs, jobs, scheduler, log)
    skipped = skipped_axes(sweep)
    for m, names in skipped.items():
        if names:
            log(f"{m} skips the axis {', '.join(names)}: the method does not use what it sets")
    t0 = time.perf_counter()
    res = run_campaign(specs, out, jobs=jobs, progress=progress, description=sweep.name, scheduler=scheduler)
    wall = time.perf_counter() - t0
    log(f"{sweep.name}: {len(res.done)} runs done, {len(res.skipped)} already saved, {len(res.failed)} failed"
        + (f", {len(res.rejected)} files rejected and recomputed" if res.rejected else ""))
    if res.failed:
        key, msg = next(iter(res.failed.items()))
        raise ValidationError(f"{len(res.failed)} runs failed (first: {key}: {msg}); tracebacks in {out}/failed/;"
                              " the finished runs are saved, rerun to retry the failed ones")
    summary = write_outputs(sweep, out, specs, points, wall=wall, executor=scheduler or "local processes",
                            done=len(res.done), skipped=skipped)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    log(f"wrote {out / 'runs.parquet'}, {out / 'points.csv'}, {out / 'report.md'}, {out / 'summary.json'} and"
        f" {out / 'figures'}"
        f" ({wall:.1f} s for {len(res.done)} runs)")
    return summary
