"""Scenario files (TOML): models, constraints, costs, obstacles and methods in one place.

``[scenario] position_coordinates`` (default ``["px", "py"]``) names the states the target, the
recorded plans and obstacles without their own ``coordinates`` are in.

A scenario file is strict: an unknown key is rejected by its full name (``models.detailed.foo``)
with the list of keys that are allowed there, and every value error names its key.  The paper's
robot study ships as ``robot_paper`` (``src/granmpc/study/scenarios/robot_paper.toml``).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle, PolytopeObstacle
from ..errors import ScenarioError, ValidationError
from ..horizon import Cost, Horizon, Segment
from ..models import GaussianModel, LinearModel, Projection
from ..sets import Box, Polytope
from ..settings import RPI_EPSILON
from ..tightening import RobustTightening, fitted_tube

__all__ = ["Scenario", "load_scenario", "scenario_path"]

#: a name that becomes part of a file name: a word
_WORD = re.compile(r"[A-Za-z][A-Za-z0-9_-]{0,63}")
#: the bundled scenario a command runs when none is named (the paper's robot)
DEFAULT_SCENARIO = "robot_paper"
_TOP = {"scenario", "models", "projections", "obstacles", "methods", "tightening", "paper"}
_SCENARIO = {"name", "description", "dt", "initial_state", "max_steps", "risk", "robot_radius", "target",
             "target_radius", "position_coordinates"}
#: the file format's position coordinates (of the target, the plans and obstacles without ``coordinates``)
DEFAULT_POSITIONS = ("px", "py")
_MODEL_COMMON = {"kind", "state_names", "input_names", "A", "B", "gain", "continuous", "discretisation", "units",
                 "state_lower", "state_upper",
                 "input_lower", "input_upper", "input_rate_lower", "input_rate_upper", "Q", "R", "reference",
                 "terminal", "project_constraints_from"}
_MODEL = {"linear": _MODEL_COMMON | {"disturbance"}, "gaussian": _MODEL_COMMON | {"G", "noise_cov"}}
_DISTURBANCE = {"half_widths", "lower", "upper", "H", "h"}
_PROJECTION = {"source", "target", "matrix"}
_OBSTACLE = {"ellipse": {"kind", "name", "center", "velocity", "semi_axes", "coordinates"},
             "box": {"kind", "name", "lower", "upper", "margin", "coordinates"},
             "polytope": {"kind", "name", "H", "h", "coordinates"}}
_METHOD = {"segments", "description"}
_SEGMENT = {"model", "steps", "kind", "risk"}
_TIGHTENING = {"epsilon", "robust_obstacles", "enlargement_coordinates", "tube_set", "handover"}
_PAPER = {"input_max", "velocity_max", "py_bounds", "ellipse_axes", "box", "step_time_s", "time_ratio"}


def scenario_path(name_or_path: str | Path) -> Path:
    """Path of a scenario: a file path, or the name of a bundled scenario (``robot_paper``)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    bundled = resources.files("granmpc.study") / "scenarios" / f"{name_or_path}.toml"
    return Path(str(bundled))


def _keys(table: Any, allowed: set[str], where: str, src: str) -> dict:
    if not isinstance(table, dict):
        raise ScenarioError(f"{src}: '{where}' must be a table; got {type(table).__name__}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        close = difflib.get_close_matches(unknown[0], sorted(allowed), n=1)
        hint = f"did you mean '{close[0]}'? " if close else ""
        raise ScenarioError(f"{src}: unknown key '{where}.{unknown[0]}' ({hint}allowed in '{where}': {sorted(allowed)})"
                            if where else f"{src}: unknown top-level key '{unknown[0]}' ({hint}allowed:"
                            f" {sorted(allowed)})")
    return table


def _need(table: dict, key: str, where: str, src: str):
    if key not in table:
        raise ScenarioError(f"{src}: missing key '{where}.{key}'")
    return table[key]


@dataclass
class Scenario:
    """A loaded scenario; build horizons and controllers for its methods."""

    name: str
    description: str
    dt: float
    initial_state: np.ndarray
    max_steps: int
    risk: float
    robot_radius: float
    target: np.ndarray
    target_radius: float
    models: dict[str, LinearModel | GaussianModel]
    sets: dict[str, tuple[Box | Polytope | None, Box | Polytope | None, Box | None]]
    costs: dict[str, Cost]
    projections: dict[tuple[str, str], Projection]
    obstacles: list
    methods: dict[str, list[dict]]
    tightening: dict = field(default_factory=dict)
    paper: dict = field(default_factory=dict)
    #: per model, the unit of each named state and input (``units`` of its table; figures label their axes with it)
    units: dict = field(default_factory=dict)
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False)
    positions: tuple[str, ...] = DEFAULT_POSITIONS  #: position coordinates (target, plans)
    content_hash: str = ""  #: sha256 of the scenario file's bytes (of the derivation for a copy)

    def tube(self, model: str, epsilon: float | None = None, tube_set: str | None = None) -> RobustTightening:
        """The computed tube set ``Z`` of ``model`` (computed once per process, :meth:`RobustTightening.compute`):
        the minimal RPI approximation, or the certified reduced ``Z'`` where ``[tightening] tube_set = "reduced"`` (or
        where ``"auto"``, the default, chooses it).

        ``epsilon`` and ``tube_set`` default to the scenario's ``[tightening]`` values.
        """
        eps = float(self.tightening.get("epsilon", RPI_EPSILON) if epsilon is None else epsilon)
        form = str(self.tightening.get("tube_set", "auto") if tube_set is None else tube_set)
        if model not in self.models:
            raise ScenarioError(f"unknown model {model!r}; the scenario defines {sorted(self.models)}")
        m = self.models[model]
        X, U, R = self.sets.get(model, (None, None, None))
        if form == "growing":  # no tube set in the QP: the reports show the exact Z, for reference, and say so
            exact = RobustTightening.compute(m, eps, "exact")
            return dataclasses.replace(exact, choice="growing (pinned): no tube set in the QP, each robust step i"
                                                     " tightened by its reachable error set F_i; the exact Z shown"
                                                     " for reference only")
        return fitted_tube(RobustTightening.compute(m, eps, form), m, X, U, R)

    def stop_at_target(self, model):
        """``stop(x, k)`` for :func:`granmpc.simulate.simulate`: the position of ``model``'s state ``x``
        is within ``target_radius`` of ``target`` (``None`` without a target)."""
        if not self.target.size:
            return None
        idx = model.state_index(self.positions)
        target, radius = self.target.copy(), float(self.target_radius)

        def stop(x: np.ndarray, k: int) -> bool:
            return bool(np.linalg.norm(x[idx] - target) <= radius)

        return stop

    def horizon(self, method: str, steps: list[int] | None = None) -> Horizon:
        """The horizon chain of ``method`` (optionally with other segment lengths)."""
        if method not in self.methods:
            raise ScenarioError(f"unknown method {method!r}; the scenario defines {sorted(self.methods)}")
        specs = self.methods[method]
        if steps is not None and len(steps) != len(specs):
            raise ScenarioError(f"steps: method {method!r} has {len(specs)} segments; got {len(steps)} lengths")
        segs, projs = [], []
        for i, spec in enumerate(specs):
            name = spec["model"]
            X, U, Rr = self.sets[name]
            segs.append(Segment(self.models[name], int(steps[i] if steps else spec["steps"]), spec["kind"],
                                self.costs[name], X, U, Rr, spec.get("risk")))
            if i:
                key = (specs[i - 1]["model"], name)
                if key not in self.projections:
                    raise ScenarioError(f"{self.source}: method {method!r} needs a projection from '{key[0]}' to"
                                        f" '{key[1]}'; add it to [[projections]]")
                projs.append(self.projections[key])
        return Horizon(segs, projs, risk=self.risk)

    def controller(self, method: str, steps: list[int] | None = None, **options):
        """A :class:`~granmpc.controller.Controller` for ``method`` with the scenario's tightening settings."""
        from ..controller import Controller
        from ..options import controller_keywords

        try:
            return Controller(self.horizon(method, steps), self.obstacles,
                              **controller_keywords(options, base=controller_keywords(self.tightening)))
        except ScenarioError:
            raise
        except ValidationError as exc:  # the file and the method that ask for what cannot be built (same class)
            try:
                named = type(exc)(f"{self.source}: method {method!r}: {exc}")
            except TypeError:  # pragma: no cover - a class that takes more than a message
                named = ScenarioError(f"{self.source}: method {method!r}: {exc}")
            raise named from None

    def with_overrides(self, overrides) -> Scenario:
        """A copy with values replaced at dotted key paths (:func:`set_key`), validated like a file.

        ``overrides``: ``((path, value), ...)``.  The copy's :attr:`content_hash` is derived from this one's and
        the overrides, so a run of it is told apart from a run of the file itself.
        """
        raw = copy.deepcopy(self.raw)
        items = tuple((str(k), _nested(v, tuple)) for k, v in overrides)  # one spelling, one hash
        for k, v in items:
            set_key(raw, k, _nested(v, list))
        derived = hashlib.sha256(f"{self.content_hash}:overrides={items!r}".encode())
        return _build(raw, self.source, derived.hexdigest())

    def with_disturbance(self, half_widths) -> Scenario:
        """A copy whose detailed models use the box disturbance ``|d_j| <= half_widths[j]``."""
        raw = copy.deepcopy(self.raw)
        for m in raw["models"].values():
            if m.get("kind") == "linear" and "disturbance" in m:
                m["disturbance"] = {"half_widths": list(map(float, half_widths))}
        derived = hashlib.sha256(f"{self.content_hash}:disturbance={list(map(float, half_widths))}".encode())
        return _build(raw, self.source, derived.hexdigest())


def _nested(v, kind):
    """``v`` with every list and tuple in it (nested ones too) turned into ``kind``."""
    return kind(_nested(x, kind) for x in v) if isinstance(v, (list, tuple)) else v


def set_key(raw: dict, path: str, value, where: str = "") -> None:
    """Set the value at a dotted key path of a scenario's tables (``"scenario.risk"``,
    ``"methods.granularity.segments.0.steps"``: an integer indexes an array of tables) in place.

    Every table on the way must exist (the final key may be new: the loader then checks that it is a key
    of the format); a wrong step names the path and the keys that are there.
    """
    parts = path.split(".")
    node = raw
    for i, part in enumerate(parts[:-1]):
        here = ".".join(parts[: i + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ScenarioError(f"{where}key path {path!r}: {here!r} needs an index below {len(node)}")
            node = node[int(part)]
        elif isinstance(node, dict) and part in node:
            node = node[part]
        else:
            have = sorted(node) if isinstance(node, dict) else []
            hint = difflib.get_close_matches(part, have, n=1)
            raise ScenarioError(f"{where}key path {path!r}: no table {here!r}"
                                + (f" (did you mean {hint[0]!r}?)" if hint else f"; there: {have}"))
    last = parts[-1]
    if isinstance(node, list):
        if not last.isdigit() or int(last) >= len(node):
            raise ScenarioError(f"{where}key path {path!r}: the last step needs an index below {len(node)}")
        node[int(last)] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ScenarioError(f"{where}key path {path!r}: {'.'.join(parts[:-1])!r} is a value, not a table")


def load_scenario(name_or_path: str | Path = DEFAULT_SCENARIO) -> Scenario:
    """Load and validate a scenario file (a path, or the name of a bundled scenario)."""
    path = scenario_path(name_or_path)
    if not path.exists():
        raise ScenarioError(f"scenario file not found: {path}")
    data = path.read_bytes()
    raw = read_toml(data, path)
    return _build(raw, str(path), hashlib.sha256(data).hexdigest())


def read_toml(data: bytes, path) -> dict:
    """A TOML document, or a one-line :class:`ScenarioError` naming the file: not UTF-8, not TOML, or nested
    deeper than the ``nesting`` limit (:mod:`granmpc.study.limits`; a deeper document would exhaust the parser's
    recursion)."""
    from .limits import check_nesting

    try:
        raw = tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise ScenarioError(f"{path}: nested too deeply to parse (arrays or tables inside one another)") from None
    try:
        check_nesting(raw, str(path))
    except ValidationError as exc:
        raise ScenarioError(str(exc)) from None
    return raw


def _sizes(raw: dict, src: str) -> None:
    """The sizes a scenario asks for, against the limits (:mod:`granmpc.study.limits`), before anything is built:
    the obstacles, each model's states, each method's horizon, the step limit."""
    from .limits import check

    try:
        obstacles = raw.get("obstacles", [])
        check("obstacles", len(obstacles) if isinstance(obstacles, list) else 0, "obstacles")
        for name, t in (raw.get("models") or {}).items():
            A = t.get("A") if isinstance(t, dict) else None
            if isinstance(A, list):
                check("states", len(A), f"models.{name}.A")
        for name, t in (raw.get("methods") or {}).items():
            segs = t.get("segments") if isinstance(t, dict) else None
            steps = [g.get("steps") for g in segs if isinstance(g, dict)] if isinstance(segs, list) else []
            check("horizon", sum(v for v in steps if isinstance(v, int) and not isinstance(v, bool)),
                  f"methods.{name}.segments")
        ms = (raw.get("scenario") or {}).get("max_steps") if isinstance(raw.get("scenario"), dict) else None
        if isinstance(ms, int) and not isinstance(ms, bool):
            check("steps", ms, "scenario.max_steps")
    except ValidationError as exc:
        raise ScenarioError(f"{src}: {exc}") from None


def _build(raw: dict, src: str, content_hash: str = "") -> Scenario:
    """Validate the tables of a scenario file in order and assemble the :class:`Scenario`."""
    _keys(raw, _TOP, "", src)
    _sizes(raw, src)
    if "scenario" not in raw:
        raise ScenarioError(f"{src}: missing table [scenario]")
    sc = _keys(raw["scenario"], _SCENARIO, "scenario", src)
    dt = _dt(sc, src)
    positions = tuple(sc.get("position_coordinates", DEFAULT_POSITIONS))
    mtables = _keys(_need(raw, "models", "", src), set(raw["models"]), "models", src)
    models, costs = _models(mtables, src, dt)
    projections = _projections(raw.get("projections", []), models, src)
    models, projections = _derive_noise(raw, mtables, models, projections, src)
    sets = {name: _constraint_sets(name, t, mtables, models, projections, src) for name, t in mtables.items()}
    units = {name: _units(t, models[name], f"models.{name}", src) for name, t in mtables.items()}
    states = {n for m in models.values() for n in m.state_names}
    obstacles = [_obstacle(i, o, dt, positions, src, states) for i, o in enumerate(raw.get("obstacles", []))]
    methods = _methods(_keys(_need(raw, "methods", "", src), set(raw["methods"]), "methods", src), models, src)
    methods = _gaussian_copies(methods, models, costs, sets, projections)
    tightening = _tightening(dict(_keys(raw.get("tightening", {}), _TIGHTENING, "tightening", src)), src)
    paper = dict(_keys(raw.get("paper", {}), _PAPER, "paper", src))
    try:
        scen = Scenario(
            name=str(sc.get("name", Path(src).stem)), description=str(sc.get("description", "")), dt=dt,
            initial_state=_initial_state(sc, methods, models, src),
            max_steps=_max_steps(sc, src), risk=_risk(sc, src),
            robot_radius=float(sc.get("robot_radius", 0.0)), target=np.array(sc.get("target", []), dtype=float),
            target_radius=float(sc.get("target_radius", 0.5)), models=models, sets=sets, costs=costs,
            projections=projections, obstacles=obstacles, methods=methods, tightening=tightening, paper=paper,
            units=units,
            source=src, raw=raw, positions=positions, content_hash=content_hash)
        for name in methods:  # every method must build
            scen.horizon(name)
    except ScenarioError:
        raise
    except (ValidationError, ValueError, TypeError) as exc:
        raise ScenarioError(f"{src}: {exc}") from exc
    _check_positions(scen)
    return scen


def _scenario_key(sc: dict, key: str, src: str):
    if key not in sc:
        raise ScenarioError(f"{src}: missing key 'scenario.{key}'")
    return sc[key]


#: the sampling times a scenario may have, seconds (outside: a unit error, not a system)
DT_RANGE = (1e-6, 1e5)


def _dt(sc: dict, src: str) -> float:
    value = _scenario_key(sc, "dt", src)
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not (ok and DT_RANGE[0] <= value <= DT_RANGE[1]):
        raise ScenarioError(f"{src}: 'scenario.dt' must be a finite number of seconds in [{DT_RANGE[0]:g},"
                            f" {DT_RANGE[1]:g}]; got {value!r}")
    return float(value)


def _max_steps(sc: dict, src: str) -> int:
    value = sc.get("max_steps", 100)
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ScenarioError(f"{src}: 'scenario.max_steps' must be a positive integer; got {value!r}")
    return int(value)


def _risk(sc: dict, src: str) -> float:
    value = _scenario_key(sc, "risk", src)
    if isinstance(value, bool) or not isinstance(value, int | float) or not (0.5 < value < 1):
        raise ScenarioError(f"{src}: 'scenario.risk' must be a probability with 0.5 < risk < 1 (chance"
                            f" constraints tighten only for p > 0.5); got {value!r}")
    return float(value)


def _initial_state(sc: dict, methods: dict, models: dict, src: str) -> np.ndarray:
    """``scenario.initial_state``: finite, one entry per state of every method's measured model."""
    value = _scenario_key(sc, "initial_state", src)
    try:
        x = np.array(value, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ScenarioError(f"{src}: 'scenario.initial_state' must be a list of numbers; got {value!r}") from None
    if not np.all(np.isfinite(x)):
        raise ScenarioError(f"{src}: 'scenario.initial_state' must be finite; got {x.tolist()}")
    for name, specs in methods.items():
        m = models[specs[0]["model"]]
        if x.size != m.nx:
            raise ScenarioError(f"{src}: 'scenario.initial_state' has {x.size} entries; method {name!r} measures"
                                f" the {m.nx} states of model '{m.name}' {list(m.state_names)}")
    return x


def _models(mtables: dict, src: str, dt: float) -> tuple[dict[str, Any], dict[str, Cost]]:
    """``[models.*]``: the models and their costs (constraint sets come after the projections); a model with
    ``continuous = true`` is discretised with the scenario's ``dt`` (:func:`_discretised`), ``gain = "lqr"`` (or a
    table of LQR weights) computed on the discrete model."""
    models: dict[str, Any] = {}
    costs: dict[str, Cost] = {}
    for name, t in mtables.items():
        where = f"models.{name}"
        kind = t.get("kind") if isinstance(t, dict) else None
        if kind not in _MODEL:
            raise ScenarioError(f"{src}: '{where}.kind' must be one of {sorted(_MODEL)}; got {kind!r}")
        _keys(t, _MODEL[kind], where, src)
        try:
            A, B, extra = _discretised(t, kind, where, src, dt)
            common = dict(A=A, B=B, gain=_gain(t, A, B, where, src), state_names=t.get("state_names"),
                          input_names=t.get("input_names"), name=name)
            if kind == "linear":
                models[name] = LinearModel(**common, disturbance=extra.get(
                    "disturbance", _disturbance(t.get("disturbance"), where, src)))
            else:
                models[name] = GaussianModel(**common, G=extra.get("G", t.get("G")),
                                             noise_cov=extra.get("noise_cov", _noise(t, where, src)))
            m = models[name]
            _check_stable(m, t, where, src)
            for key, n in (("Q", m.nx), ("R", m.nu)):
                shape = np.shape(_need(t, key, where, src))
                if shape != (n, n):
                    raise ScenarioError(f"{src}: '{where}.{key}' must be {n} x {n} (the model's"
                                        f" {'states' if key == 'Q' else 'inputs'}); got the shape {shape}")
            costs[name] = Cost(t["Q"], t["R"], t.get("reference"), t.get("terminal"))
        except ScenarioError:
            raise
        except (ValidationError, ValueError, TypeError) as exc:
            raise ScenarioError(f"{src}: {where}: {exc}") from exc
    return models, costs


def _check_stable(m, t: dict, where: str, src: str) -> None:
    """A detailed model with a disturbance needs a stabilising gain (the tube set ``Z`` and the derived noise are
    bounded only for a Schur-stable ``Phi = A - B K``): a one-line error naming ``gain``, not a failure later.  (A
    coarse model needs none: its covariance is propagated over a finite horizon.)"""
    if not isinstance(m, LinearModel) or m.disturbance is None:
        return
    rho = float(np.max(np.abs(np.linalg.eigvals(m.Phi))))
    if rho >= 1:
        given = "without a gain (K = 0, Phi = A)" if "gain" not in t else "with its gain"
        raise ScenarioError(f"{src}: '{where}.gain': Phi = A - B K has spectral radius {rho:.6g} >= 1 {given}; a"
                            " model with a disturbance needs a stabilising gain: a matrix K, or \"lqr\" (the LQR"
                            " gain of the model's Q and R)")


def _discretised(t: dict, kind: str, where: str, src: str, dt: float) -> tuple[Any, Any, dict]:
    """``(A, B, extra)``: the table's matrices, or with ``continuous = true`` their zero-order-hold discretisation
    over ``dt`` (:func:`~granmpc.models.zero_order_hold`), the disturbance box sampled
    (:func:`~granmpc.models.sampled_disturbance`, an over-approximation) and the noise's spectral density
    ``noise_cov`` sampled (:func:`~granmpc.models.sampled_noise_cov`, Van Loan; then ``G`` is the identity)."""
    from ..models import sampled_disturbance, sampled_noise_cov, zero_order_hold

    A, B = _need(t, "A", where, src), _need(t, "B", where, src)
    continuous = t.get("continuous", False)
    if not isinstance(continuous, bool):
        raise ScenarioError(f"{src}: '{where}.continuous' must be true or false; got {continuous!r}")
    method = t.get("discretisation", "zoh")
    if method != "zoh":
        raise ScenarioError(f"{src}: '{where}.discretisation' must be \"zoh\" (zero-order hold); got {method!r}")
    if not continuous:
        if "discretisation" in t:
            raise ScenarioError(f"{src}: '{where}.discretisation' applies to a model with continuous = true")
        return A, B, {}
    Ac = np.asarray(A, dtype=float)
    Ad, Bd = zero_order_hold(Ac, B, dt)
    extra: dict = {}
    spec = t.get("disturbance")
    if kind == "linear" and spec is not None:
        if set(spec) != {"half_widths"}:
            raise ScenarioError(f"{src}: '{where}.disturbance' of a continuous-time model must be given by"
                                f" half_widths (|w(t)| <= half_widths); got the keys {sorted(spec)}")
        extra["disturbance"] = sampled_disturbance(Ac, spec["half_widths"], dt)
    if kind == "gaussian" and not isinstance(t.get("noise_cov"), str):
        S = _need(t, "noise_cov", where, src)
        extra["noise_cov"] = sampled_noise_cov(Ac, t.get("G"), S, dt)
        extra["G"] = None  # (the sampled noise enters every state)
    return Ad, Bd, extra


def _units(t: dict, model, where: str, src: str) -> dict[str, str]:
    """``units``: a table from the model's state and input names to unit strings (``{ x = "m", vx = "m/s" }``)."""
    u = t.get("units", {})
    if not isinstance(u, dict):
        raise ScenarioError(f"{src}: '{where}.units' must be a table of names to units; got {u!r}")
    names = set(model.state_names) | set(model.input_names)
    for k, v in u.items():
        if k not in names:
            raise ScenarioError(f"{src}: '{where}.units.{k}': {k!r} is not a state or input of the model;"
                                f" they are {sorted(names)}")
        if not isinstance(v, str):
            raise ScenarioError(f"{src}: '{where}.units.{k}' must be a string; got {v!r}")
    return dict(u)


def _gain(t: dict, A, B, where: str, src: str):
    """``gain``: a matrix, ``"lqr"`` (the LQR gain of the model's own stage cost ``Q``, ``R``) or a table ``{Q, R}``
    of LQR weights."""
    from ..models import lqr_gain

    g = t.get("gain")
    if isinstance(g, str):
        if g != "lqr":
            raise ScenarioError(f"{src}: '{where}.gain' must be a matrix, \"lqr\" or a table {{Q, R}}; got {g!r}")
        return lqr_gain(A, B, _need(t, "Q", where, src), _need(t, "R", where, src))
    if isinstance(g, dict):
        _keys(g, {"Q", "R"}, f"{where}.gain", src)
        return lqr_gain(A, B, _need(g, "Q", f"{where}.gain", src), _need(g, "R", f"{where}.gain", src))
    return g


def _tightening(t: dict, src: str) -> dict:
    """``[tightening]``: each value checked by its key."""
    from ..settings import EnlargementCoordinates, RobustObstacles, TubeSet

    if "epsilon" in t:
        e = t["epsilon"]
        if isinstance(e, bool) or not isinstance(e, (int, float)) or not (math.isfinite(e) and e > 0):
            raise ScenarioError(f"{src}: 'tightening.epsilon' must be a positive number; got {e!r}")
    for key, enum in (("robust_obstacles", RobustObstacles), ("enlargement_coordinates", EnlargementCoordinates),
                      ("tube_set", TubeSet)):
        if key in t and t[key] not in {str(m) for m in enum}:
            raise ScenarioError(f"{src}: 'tightening.{key}' must be one of {[str(m) for m in enum]}; got {t[key]!r}")
    if "handover" in t and not isinstance(t["handover"], bool):
        raise ScenarioError(f"{src}: 'tightening.handover' must be true or false; got {t['handover']!r}")
    return t


def _noise(t: dict, where: str, src: str):
    """``noise_cov``: a matrix, or ``"derived"`` (a zero placeholder until the projections exist)."""
    noise = _need(t, "noise_cov", where, src)
    if not isinstance(noise, str):
        return noise
    if noise != "derived":
        raise ScenarioError(f"{src}: '{where}.noise_cov' must be a matrix or \"derived\"; got {noise!r}")
    G = np.eye(len(t["A"])) if t.get("G") is None else np.asarray(t["G"], dtype=float)
    return np.zeros((G.shape[1], G.shape[1]))


def _derive_noise(raw: dict, mtables: dict, models: dict, projections: dict, src: str) -> tuple[dict, dict]:
    """Models with ``noise_cov = "derived"`` get :func:`~granmpc.models.derived_noise_cov` from the projection into
    them from a model with a disturbance (then the projections are built again with the new models)."""
    import dataclasses

    from ..models import derived_noise_cov

    derived = [n for n, t in mtables.items() if isinstance(t, dict) and t.get("noise_cov") == "derived"]
    if not derived:
        return models, projections
    models = dict(models)
    for name in derived:
        into = [p for (a, b), p in projections.items() if b == name and getattr(models[a], "disturbance", None)]
        if not into:
            raise ScenarioError(f"{src}: 'models.{name}.noise_cov' = \"derived\" needs a [[projections]] entry into"
                                f" '{name}' from a model with a disturbance")
        try:
            cov = derived_noise_cov(into[0], models[name].G)
        except ValidationError as exc:
            raise ScenarioError(f"{src}: 'models.{name}.noise_cov' = \"derived\": {exc}") from exc
        models[name] = dataclasses.replace(models[name], noise_cov=cov)
    return models, _projections(raw.get("projections", []), models, src)


def _projections(tables: list, models: dict, src: str) -> dict[tuple[str, str], Projection]:
    """``[[projections]]``: one projection per (source, target) pair of models."""
    projections: dict[tuple[str, str], Projection] = {}
    for i, p in enumerate(tables):
        where = f"projections[{i}]"
        _keys(p, _PROJECTION, where, src)
        s, g = _need(p, "source", where, src), _need(p, "target", where, src)
        for key, val in (("source", s), ("target", g)):
            if val not in models:
                raise ScenarioError(f"{src}: '{where}.{key}' names unknown model {val!r}; models: {sorted(models)}")
        try:
            projections[(s, g)] = Projection(_need(p, "matrix", where, src), models[s], models[g])
        except (ValidationError, ValueError) as exc:
            raise ScenarioError(f"{src}: {where}: {exc}") from exc
    return projections


def _unbounded(dim: int) -> Box:
    return Box(np.full(dim, -np.inf), np.full(dim, np.inf))


def _constraint_sets(name: str, t: dict, mtables: dict, models: dict, projections: dict, src: str):
    """State, input and input-rate sets of model ``name`` (explicit bounds, or projected from another model)."""
    where = f"models.{name}"
    m = models[name]
    try:
        base = t.get("project_constraints_from")
        if base is not None:
            if (base, name) not in projections:
                raise ScenarioError(f"{src}: '{where}.project_constraints_from' = {base!r} needs a projection"
                                    f" from '{base}' to '{name}'")
            bt, bm = mtables[base], models[base]
            X0, U0 = _box(bt, "state", bm.nx, f"models.{base}"), _box(bt, "input", bm.nu, f"models.{base}")
            X, U = projections[(base, name)].project_sets(X0 or _unbounded(bm.nx), U0 or _unbounded(bm.nu))
            if "state_lower" in t or "input_lower" in t:
                raise ScenarioError(f"{src}: '{where}' gives both project_constraints_from and explicit bounds")
        else:
            X, U = _box(t, "state", m.nx, where), _box(t, "input", m.nu, where)
        return X, U, _box(t, "input_rate", m.nu, where)
    except ScenarioError:
        raise
    except (ValidationError, ValueError) as exc:
        raise ScenarioError(f"{src}: {where}: {exc}") from exc


def _obstacle(i: int, o: Any, dt: float, positions: tuple[str, ...], src: str, known: set | None = None):
    """``[[obstacles]]`` entry ``i``: an ellipse, box or polytope in its ``coordinates``."""
    where = f"obstacles[{i}]"
    kind = o.get("kind") if isinstance(o, dict) else None
    if kind not in _OBSTACLE:
        raise ScenarioError(f"{src}: '{where}.kind' must be one of {sorted(_OBSTACLE)}; got {kind!r}")
    _keys(o, _OBSTACLE[kind], where, src)
    common = {"coordinates": tuple(o.get("coordinates", positions)), "name": o.get("name", kind)}
    if known is not None and not set(common["coordinates"]) <= known:
        raise ScenarioError(f"{src}: '{where}.coordinates' {list(common['coordinates'])} are not states of any model"
                            f" (unknown: {sorted(set(common['coordinates']) - known)}; states: {sorted(known)})")
    try:
        if kind == "ellipse":
            return EllipseObstacle(center=_need(o, "center", where, src), semi_axes=_need(o, "semi_axes", where, src),
                                   velocity=o.get("velocity"), dt=dt, **common)
        if kind == "box":
            return BoxObstacle(lower=_need(o, "lower", where, src), upper=_need(o, "upper", where, src),
                               margin=float(o.get("margin", 0.0)), **common)
        return PolytopeObstacle(H=_need(o, "H", where, src), h=_need(o, "h", where, src), **common)
    except (ValidationError, ValueError) as exc:
        raise ScenarioError(f"{src}: {where}: {exc}") from exc


def _methods(tables: dict, models: dict, src: str) -> dict[str, list[dict]]:
    """``[methods.*]``: each method's list of segments (model, steps, kind, optional risk)."""
    methods: dict[str, list[dict]] = {}
    for name, mt in tables.items():
        where = f"methods.{name}"
        if not _WORD.fullmatch(name):  # a method's name is part of its runs' file names
            raise ScenarioError(f"{src}: method names must be words (a letter, then letters, digits, _ or -);"
                                f" got [methods.{name!r}]")
        _keys(mt, _METHOD, where, src)
        specs = _need(mt, "segments", where, src)
        if not isinstance(specs, list) or not specs:
            raise ScenarioError(f"{src}: '{where}.segments' must be a non-empty list")
        for i, spec in enumerate(specs):
            _segment(spec, f"{where}.segments[{i}]", models, src)
        methods[name] = specs
    return methods


def _gaussian_copies(methods: dict, models: dict, costs: dict, sets: dict, projections: dict) -> dict:
    """Single-model R+SMPC in one line: a stochastic segment on a linear model runs on that model's Gaussian copy
    (:meth:`~granmpc.models.GaussianModel.copy_of`: the same matrices and gain, the noise derived from its
    disturbance), named ``"<model> (Gaussian copy)"``, with its cost and constraint sets, the identity projection
    from the model and the model's own projections to and from other models.  The methods' segments come back
    naming the copy (the file's tables are not changed)."""
    out = {}
    for method, specs in methods.items():
        renamed = []
        for spec in specs:
            name = spec["model"]
            if spec["kind"] == "stochastic" and isinstance(models[name], LinearModel):
                copy = f"{name} (Gaussian copy)"
                if copy not in models:
                    models[copy] = GaussianModel.copy_of(models[name], name=copy)
                    costs[copy], sets[copy] = costs[name], sets[name]
                    for (a, b), P in list(projections.items()):
                        if b == name:
                            projections[(a, copy)] = Projection(P.matrix, P.source, models[copy])
                        if a == name:
                            projections[(copy, b)] = Projection(P.matrix, models[copy], P.target)
                    projections[(name, copy)] = Projection.identity(models[name], models[copy])
                spec = dict(spec, model=copy)
            renamed.append(spec)
        out[method] = renamed
    return out


def _segment(spec: Any, w: str, models: dict, src: str) -> None:
    _keys(spec, _SEGMENT, w, src)
    if _need(spec, "model", w, src) not in models:
        raise ScenarioError(f"{src}: '{w}.model' names unknown model {spec['model']!r}; models: {sorted(models)}")
    if spec.get("kind") not in ("robust", "stochastic"):
        raise ScenarioError(f"{src}: '{w}.kind' must be 'robust' or 'stochastic'; got {spec.get('kind')!r}")
    if not isinstance(spec.get("steps"), int) or spec["steps"] < 1:
        raise ScenarioError(f"{src}: '{w}.steps' must be a positive integer; got {spec.get('steps')!r}")
    model = models[spec["model"]]
    if spec["kind"] == "robust" and not isinstance(model, LinearModel):
        raise ScenarioError(f"{src}: '{w}': a robust segment needs a model of kind \"linear\" (with a disturbance);"
                            f" '{spec['model']}' is gaussian")
    if spec["kind"] == "stochastic" and isinstance(model, LinearModel) and model.disturbance is None:
        raise ScenarioError(f"{src}: '{w}': a stochastic segment on the linear model '{spec['model']}' runs on its"
                            f" Gaussian copy, whose noise comes from the model's disturbance: give the model a"
                            f" disturbance, or name a model of kind \"gaussian\"")
    if "risk" in spec:
        r = spec["risk"]
        if isinstance(r, bool) or not isinstance(r, (int, float)) or not (0.5 < r < 1):
            raise ScenarioError(f"{src}: '{w}.risk' must be a probability with 0.5 < risk < 1; got {r!r}")


def _check_positions(scen: Scenario) -> None:
    """The position coordinates name states of every measured model, one per target coordinate."""
    where = f"{scen.source}: 'scenario.position_coordinates'"
    for method, specs in scen.methods.items():
        m = scen.models[specs[0]["model"]]
        bad = [c for c in scen.positions if c not in m.state_names]
        if bad:
            raise ScenarioError(f"{where} names {bad[0]!r}, not a state of model '{m.name}' (method {method!r});"
                                f" states: {list(m.state_names)}")
    if scen.target.size and scen.target.size != len(scen.positions):
        raise ScenarioError(f"{scen.source}: 'scenario.target' has {scen.target.size} entries; the position"
                            f" coordinates {list(scen.positions)} need {len(scen.positions)}")


def _disturbance(spec, where: str, src: str):
    if spec is None:
        return None
    w = f"{where}.disturbance"
    _keys(spec, _DISTURBANCE, w, src)
    if "half_widths" in spec:
        return Box.symmetric(spec["half_widths"])
    if "lower" in spec or "upper" in spec:
        return Box(_need(spec, "lower", w, src), _need(spec, "upper", w, src))
    if "H" in spec:
        return Polytope(spec["H"], _need(spec, "h", w, src))
    raise ScenarioError(f"{src}: '{w}' needs half_widths, lower/upper or H/h")


def _box(t: dict, prefix: str, dim: int, where: str) -> Box | None:
    lo, hi = t.get(f"{prefix}_lower"), t.get(f"{prefix}_upper")
    if lo is None and hi is None:
        return None
    lo = np.full(dim, -np.inf) if lo is None else np.asarray(lo, dtype=float)
    hi = np.full(dim, np.inf) if hi is None else np.asarray(hi, dtype=float)
    if lo.shape != (dim,) or hi.shape != (dim,):
        raise ScenarioError(f"'{where}.{prefix}_lower/upper' must have {dim} entries; got {lo.size} and {hi.size}")
    return Box(lo, hi)
