"""Scenario files (TOML): models, constraints, costs, obstacles and methods in one place.

A scenario file is strict: an unknown key is rejected by its full name (``models.detailed.foo``)
with the list of keys that are allowed there, and every value error names its key.  The paper's
robot study ships as ``robot_paper`` (``src/granmpc/scenarios/robot_paper.toml``).
"""

from __future__ import annotations

import copy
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

__all__ = ["Scenario", "load_scenario", "scenario_path"]

_TOP = {"scenario", "models", "projections", "obstacles", "methods", "tightening", "paper"}
_SCENARIO = {"name", "description", "dt", "initial_state", "max_steps", "risk", "robot_radius", "target",
             "target_radius"}
_MODEL_COMMON = {"kind", "state_names", "input_names", "A", "B", "gain", "state_lower", "state_upper",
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
_TIGHTENING = {"epsilon", "robust_obstacles", "enlargement_coordinates"}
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
        raise ScenarioError(f"{src}: unknown key '{where}.{unknown[0]}' (allowed in '{where}': {sorted(allowed)})"
                            if where else f"{src}: unknown top-level key '{unknown[0]}' (allowed: {sorted(allowed)})")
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
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False)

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

        opts = {**self.tightening, **options}
        return Controller(self.horizon(method, steps), self.obstacles, **opts)

    def with_disturbance(self, half_widths) -> Scenario:
        """A copy whose detailed models use the box disturbance ``|d_j| <= half_widths[j]``."""
        raw = copy.deepcopy(self.raw)
        for m in raw["models"].values():
            if m.get("kind") == "linear" and "disturbance" in m:
                m["disturbance"] = {"half_widths": list(map(float, half_widths))}
        return _build(raw, self.source)


def load_scenario(name_or_path: str | Path = "robot_paper") -> Scenario:
    """Load and validate a scenario file (a path, or the name of a bundled scenario)."""
    path = scenario_path(name_or_path)
    if not path.exists():
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from exc
    return _build(raw, str(path))


def _build(raw: dict, src: str) -> Scenario:
    _keys(raw, _TOP, "", src)
    sc = _keys(_need(raw, "scenario", "", src) if "scenario" in raw else {}, _SCENARIO, "scenario", src)
    if "scenario" not in raw:
        raise ScenarioError(f"{src}: missing table [scenario]")

    def get(key, default=None, where="scenario", table=sc):
        if key not in table and default is None:
            raise ScenarioError(f"{src}: missing key '{where}.{key}'")
        return table.get(key, default)

    try:
        dt = float(get("dt"))
        if dt <= 0:
            raise ValueError
    except (TypeError, ValueError):
        raise ScenarioError(f"{src}: 'scenario.dt' must be a positive number; got {sc.get('dt')!r}") from None

    models: dict[str, Any] = {}
    sets: dict[str, Any] = {}
    costs: dict[str, Cost] = {}
    mtables = _keys(_need(raw, "models", "", src), set(raw["models"]), "models", src)
    for name, t in mtables.items():
        where = f"models.{name}"
        kind = t.get("kind") if isinstance(t, dict) else None
        if kind not in _MODEL:
            raise ScenarioError(f"{src}: '{where}.kind' must be one of {sorted(_MODEL)}; got {kind!r}")
        _keys(t, _MODEL[kind], where, src)
        try:
            common = dict(A=_need(t, "A", where, src), B=_need(t, "B", where, src), gain=t.get("gain"),
                          state_names=t.get("state_names"), input_names=t.get("input_names"), name=name)
            if kind == "linear":
                models[name] = LinearModel(**common, disturbance=_disturbance(t.get("disturbance"), where, src))
            else:
                models[name] = GaussianModel(**common, G=t.get("G"), noise_cov=_need(t, "noise_cov", where, src))
            m = models[name]
            costs[name] = Cost(_need(t, "Q", where, src), _need(t, "R", where, src), t.get("reference"),
                               t.get("terminal"))
        except ScenarioError:
            raise
        except (ValidationError, ValueError, TypeError) as exc:
            raise ScenarioError(f"{src}: {where}: {exc}") from exc
        sets[name] = None  # filled below (projection of constraints needs the projections)

    projections: dict[tuple[str, str], Projection] = {}
    for i, p in enumerate(raw.get("projections", [])):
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

    for name, t in mtables.items():
        where = f"models.{name}"
        m = models[name]
        try:
            base = t.get("project_constraints_from")
            if base is not None:
                if (base, name) not in projections:
                    raise ScenarioError(f"{src}: '{where}.project_constraints_from' = {base!r} needs a projection"
                                        f" from '{base}' to '{name}'")
                bt = mtables[base]
                X0, U0 = _box(bt, "state", models[base].nx, f"models.{base}"), _box(bt, "input", models[base].nu,
                                                                                    f"models.{base}")
                X, U = projections[(base, name)].project_sets(
                    X0 or Box(np.full(models[base].nx, -np.inf), np.full(models[base].nx, np.inf)),
                    U0 or Box(np.full(models[base].nu, -np.inf), np.full(models[base].nu, np.inf)))
                if "state_lower" in t or "input_lower" in t:
                    raise ScenarioError(f"{src}: '{where}' gives both project_constraints_from and explicit bounds")
            else:
                X, U = _box(t, "state", m.nx, where), _box(t, "input", m.nu, where)
            sets[name] = (X, U, _box(t, "input_rate", m.nu, where))
        except ScenarioError:
            raise
        except (ValidationError, ValueError) as exc:
            raise ScenarioError(f"{src}: {where}: {exc}") from exc

    obstacles = []
    for i, o in enumerate(raw.get("obstacles", [])):
        where = f"obstacles[{i}]"
        kind = o.get("kind") if isinstance(o, dict) else None
        if kind not in _OBSTACLE:
            raise ScenarioError(f"{src}: '{where}.kind' must be one of {sorted(_OBSTACLE)}; got {kind!r}")
        _keys(o, _OBSTACLE[kind], where, src)
        coords = tuple(o.get("coordinates", ("px", "py")))
        nm = o.get("name", kind)
        try:
            if kind == "ellipse":
                obstacles.append(EllipseObstacle(_need(o, "center", where, src), _need(o, "semi_axes", where, src),
                                                 o.get("velocity"), dt, name=nm, coordinates=coords))
            elif kind == "box":
                obstacles.append(BoxObstacle(_need(o, "lower", where, src), _need(o, "upper", where, src),
                                             float(o.get("margin", 0.0)), nm, coordinates=coords))
            else:
                obstacles.append(PolytopeObstacle(_need(o, "H", where, src), _need(o, "h", where, src), nm,
                                                  coordinates=coords))
        except (ValidationError, ValueError) as exc:
            raise ScenarioError(f"{src}: {where}: {exc}") from exc

    methods: dict[str, list[dict]] = {}
    for name, mt in _keys(_need(raw, "methods", "", src), set(raw["methods"]), "methods", src).items():
        where = f"methods.{name}"
        _keys(mt, _METHOD, where, src)
        specs = _need(mt, "segments", where, src)
        if not isinstance(specs, list) or not specs:
            raise ScenarioError(f"{src}: '{where}.segments' must be a non-empty list")
        for i, spec in enumerate(specs):
            w = f"{where}.segments[{i}]"
            _keys(spec, _SEGMENT, w, src)
            if _need(spec, "model", w, src) not in models:
                raise ScenarioError(f"{src}: '{w}.model' names unknown model {spec['model']!r}; models:"
                                    f" {sorted(models)}")
            if spec.get("kind") not in ("robust", "stochastic"):
                raise ScenarioError(f"{src}: '{w}.kind' must be 'robust' or 'stochastic'; got {spec.get('kind')!r}")
            if not isinstance(spec.get("steps"), int) or spec["steps"] < 1:
                raise ScenarioError(f"{src}: '{w}.steps' must be a positive integer; got {spec.get('steps')!r}")
        methods[name] = specs

    tightening = dict(_keys(raw.get("tightening", {}), _TIGHTENING, "tightening", src))
    paper = dict(_keys(raw.get("paper", {}), _PAPER, "paper", src))
    try:
        scen = Scenario(
            name=str(sc.get("name", Path(src).stem)), description=str(sc.get("description", "")), dt=dt,
            initial_state=np.array(get("initial_state"), dtype=float), max_steps=int(sc.get("max_steps", 100)),
            risk=float(get("risk")), robot_radius=float(sc.get("robot_radius", 0.0)),
            target=np.array(sc.get("target", []), dtype=float),
            target_radius=float(sc.get("target_radius", 0.5)), models=models, sets=sets, costs=costs,
            projections=projections, obstacles=obstacles, methods=methods, tightening=tightening, paper=paper,
            source=src, raw=raw)
        for name in methods:  # every method must build
            scen.horizon(name)
    except ScenarioError:
        raise
    except (ValidationError, ValueError, TypeError) as exc:
        raise ScenarioError(f"{src}: {exc}") from exc
    return scen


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
