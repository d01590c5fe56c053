"""Closed-loop simulation: the real system ``x_{k+1} = A x_k + B u_k + d_k`` under a controller.

The real system is the first segment's model (the detailed model of the paper, eq.
(24)) with the bounded disturbance ``d_k ∈ D`` of that model.  The disturbance
modes (:class:`DisturbanceMode`):

* ``uniform`` (default): ``d_k`` uniform on the box ``D``, one draw
  ``rng.uniform(D.lower, D.upper)`` per step from ``numpy.random.default_rng(seed)``;
* ``worst-case``: an adversary that puts ``d_k`` on a vertex of ``D``, the one that pushes the
  constrained position fastest towards the nearest true constraint (obstacle or a bound of the
  first segment's state set on the position coordinates); components that do not move a position
  within two steps are set to grow the tube error ``x - x_nom`` (a heuristic adversary: the true
  worst case of a closed loop is a hard problem);
* ``vertex-held``, ``random-vertex``, ``bang-bang``: vertices of ``D`` — one held, one drawn per
  step, or one and its opposite alternating — seeded;
* ``out-of-z``: the vertex that pushes the next tube error ``Phi (x - x_nom) + d`` furthest across a
  facet of ``Z`` (the adversary of the tube's own invariance).

Nothing here knows a particular system: the position coordinates are those of the controller's
obstacles, the state set is the first segment's.  Per step, :class:`ClosedLoop` records the real
state, the applied input, the disturbance, the nominal state, the stage cost ``l(x, u)`` of the
first segment's cost, solve time, iterations, statuses and (optionally) the plan.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from ._validate import as_vector
from .constraints import LinearRows
from .controller import FAILED_STATUSES, RELAXED_STATUSES, Controller, SegmentPlan
from .errors import ValidationError
from .sets import Box
from .settings import VIOLATION_TOLERANCE, choice
from .solvers import QPStatus

__all__ = ["ClosedLoop", "StepCounts", "DisturbanceMode", "simulate", "true_violations"]


class DisturbanceMode(StrEnum):
    """How the real system's disturbance ``d_k ∈ D`` is chosen."""

    UNIFORM = "uniform"  #: uniform on the box D, seeded
    WORST_CASE = "worst-case"  #: vertex of D towards the nearest true constraint (:class:`_WorstCase`)
    VERTEX_HELD = "vertex-held"  #: one vertex of D, drawn once (seeded) and held for the whole run
    RANDOM_VERTEX = "random-vertex"  #: a vertex of D drawn afresh at every step (seeded)
    BANG_BANG = "bang-bang"  #: a vertex and its opposite, switching every :data:`BANG_BANG_PERIOD` steps
    OUT_OF_Z = "out-of-z"  #: the vertex that pushes the tube error x - x_nom furthest out of Z (a facet of Z)


#: steps between the switches of the bang-bang adversary
BANG_BANG_PERIOD = 5


_FAILED = [str(s) for s in FAILED_STATUSES]  # np.isin needs a sequence, not a set
_RELAXED = [str(s) for s in RELAXED_STATUSES]


def _fresh(info) -> bool:
    """Whether the step applied a plan of its own (feasible, or relaxed: every robust row kept)."""
    return info.feasible or info.status in RELAXED_STATUSES


class StepCounts:
    """Counts over a record's per-step ``status`` and ``qp_status`` arrays (shared by the study's records)."""

    status: np.ndarray
    qp_status: np.ndarray

    @property
    def sqp_iterations(self) -> np.ndarray:
        """Deprecated name of ``scp_iterations`` (the iterations are sequential convex programming)."""
        warnings.warn(f"{type(self).__name__}.sqp_iterations is deprecated; use .scp_iterations", DeprecationWarning,
                      stacklevel=2)
        return self.scp_iterations

    @property
    def fallback_steps(self) -> int:
        """Steps without a feasible plan: the controller applied its fallback input."""
        return int(np.isin(self.status, _FAILED).sum())

    @property
    def relaxed_steps(self) -> int:
        """Steps that applied a relaxed plan (every robust row kept, not every chance row): neither a fallback step
        nor a feasible one."""
        return int(np.isin(self.status, _RELAXED).sum())

    @property
    def infeasible_steps(self) -> int:
        """Steps whose last QP was reported infeasible (the linearised OCP had no solution)."""
        return int(np.sum(self.qp_status == str(QPStatus.INFEASIBLE)))


@dataclass
class ClosedLoop(StepCounts):
    """Record of one closed-loop simulation (arrays indexed by step ``k = 0 .. T-1``)."""

    seed: int
    disturbance_mode: DisturbanceMode
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    states: np.ndarray  #: (T + 1, n_x) real states x_0 .. x_T
    inputs: np.ndarray  #: (T, n_u) applied inputs
    disturbances: np.ndarray  #: (T, n_x)
    nominal: np.ndarray  #: (T, n_x) optimal initial nominal state x_nom_0* (nan on failure)
    stage_cost: np.ndarray  #: (T,) l(x_k, u_k) = ||x_k - r||_Q + ||u_k||_R of the first segment's cost
    solve_time: np.ndarray  #: (T,) seconds of Controller.step
    scp_iterations: np.ndarray
    qp_iterations: np.ndarray
    status: np.ndarray  #: (T,) Status values (str)
    qp_status: np.ndarray  #: (T,) QPStatus values (str) of the step's last QP
    residual: np.ndarray
    plans: list[list[SegmentPlan]] = field(default_factory=list)  #: per step; [] where the step had no plan
    stopped: bool = False  #: ``stop`` returned true (the run ended early)

    @property
    def steps(self) -> int:
        return int(self.inputs.shape[0])



def _bound_violation(states: np.ndarray, rows: LinearRows, tolerance: float) -> np.ndarray:
    """(T, r) amounts by which the rows are violated (0 where satisfied up to ``tolerance``)."""
    val = states @ rows.N.T
    over = np.maximum(np.maximum(val - rows.upper, rows.lower - val), 0.0)
    over[over < tolerance] = 0.0
    return over


def true_violations(states: np.ndarray, model, obstacles, state_set=None, *,
                    tolerance: float = VIOLATION_TOLERANCE) -> dict[str, np.ndarray]:
    """Per step, by how much the real states violate each true constraint (0 where satisfied).

    Keys: the obstacle names (with their true geometry), ``"position bounds"`` (rows of
    ``state_set`` on the obstacles' coordinates) and ``"other state bounds"``.  Values are
    ``(T + 1,)`` arrays for ``states`` of shape ``(T + 1, n_x)``; an entry is a violation when > 0.
    """
    names = model.state_names
    out: dict[str, np.ndarray] = {}
    k = np.arange(states.shape[0])
    pos_coords: set[str] = set()
    for ob in obstacles:
        idx = model.state_index(ob.coordinates)
        pos_coords |= set(ob.coordinates)
        g = ob.distance_function(states[:, idx], k)
        out[ob.name] = np.where(g < -tolerance, -g, 0.0)
    rows = LinearRows.from_set(state_set, model.nx)
    over = _bound_violation(states, rows, tolerance)
    on_pos = np.array([any(names[i] in pos_coords for i in np.flatnonzero(n)) for n in rows.N], dtype=bool)
    out["position bounds"] = over[:, on_pos].max(axis=1, initial=0.0)
    out["other state bounds"] = over[:, ~on_pos].max(axis=1, initial=0.0)
    return out


class _WorstCase:
    """Vertex of the box ``D`` that pushes the position towards the nearest true constraint."""

    def __init__(self, model, obstacles, state_set):
        self.model = model
        self.obstacles = list(obstacles)
        coords = self.obstacles[0].coordinates if self.obstacles else tuple(model.state_names[:1])
        self.idx = model.state_index(coords)
        C = np.eye(model.nx)[self.idx]
        self.W = C + C @ model.A  # effect of d_k on the position at k+1 and k+2 (for a double integrator)
        rows = LinearRows.from_set(state_set, model.nx)
        others = np.setdiff1d(np.arange(model.nx), self.idx)
        sel = np.array([np.all(np.abs(n[others]) == 0) for n in rows.N], bool)
        self.rows = LinearRows(rows.N[sel][:, self.idx], rows.lower[sel], rows.upper[sel]) if sel.any() else None

    def _nearest(self, x: np.ndarray, k: int) -> np.ndarray | None:
        """Inward normal (in position coordinates) of the true constraint with the smallest gap."""
        p = x[self.idx]
        best_n, best_gap = None, np.inf
        for ob in self.obstacles:
            pi = x[self.model.state_index(ob.coordinates)]
            n, c = ob.supporting_halfspaces(pi[None, :], np.array([k]))
            gap = float(c[0] - n[0] @ pi)
            if gap < best_gap:
                best_n, best_gap = n[0], gap
        if self.rows is not None:
            v = self.rows.N @ p
            for i in range(self.rows.count):
                for sign, bound in ((1.0, self.rows.upper[i]), (-1.0, -self.rows.lower[i])):
                    if np.isfinite(bound):
                        gap = bound - sign * v[i]
                        if gap < best_gap:
                            best_n, best_gap = sign * self.rows.N[i], gap
        return best_n

    def __call__(self, x: np.ndarray, x_nom: np.ndarray | None, k: int, D: Box) -> np.ndarray:
        best_n = self._nearest(x, k)
        w = self.W.T @ best_n if best_n is not None else np.zeros(self.model.nx)
        err = x - x_nom if x_nom is not None and np.all(np.isfinite(x_nom)) else np.zeros_like(x)
        w = np.where(np.abs(w) > 1e-12, w, err)
        return np.where(w >= 0, D.upper, D.lower)


class _Vertices:
    """The seeded vertex adversaries: held, random per step, bang-bang."""

    def __init__(self, mode: DisturbanceMode, rng: np.random.Generator, nx: int):
        self.mode, self.rng = mode, rng
        self.signs = rng.choice([-1.0, 1.0], size=nx)

    def __call__(self, x, x_nom, k: int, D: Box) -> np.ndarray:
        if self.mode is DisturbanceMode.RANDOM_VERTEX:
            signs = self.rng.choice([-1.0, 1.0], size=x.size)
        elif self.mode is DisturbanceMode.BANG_BANG:
            signs = self.signs if (k // BANG_BANG_PERIOD) % 2 == 0 else -self.signs
        else:
            signs = self.signs
        return np.where(signs > 0, D.upper, D.lower)


class _OutOfZ:
    """The vertex of ``D`` that pushes the next tube error ``Phi (x - x_nom) + d`` furthest across a facet of Z."""

    def __init__(self, controller: Controller):
        Z = controller.Z
        P = Z.to_polytope() if Z is not None and hasattr(Z, "to_polytope") else None
        self.H, self.h = (P.H, P.h) if P is not None else (None, None)
        self.Phi = controller.model.Phi

    def __call__(self, x, x_nom, k: int, D: Box) -> np.ndarray:
        e = self.Phi @ (x - x_nom) if x_nom is not None and np.all(np.isfinite(x_nom)) else np.zeros_like(x)
        if self.H is None:
            direction = np.where(np.abs(e) > 0, e, 1.0)
        else:
            push = self.H @ e + D.support(self.H) - self.h  # how far each facet can be crossed
            direction = self.H[int(np.argmax(push))]
        return np.where(direction >= 0, D.upper, D.lower)


def _adversary(mode: DisturbanceMode, controller: Controller, rng: np.random.Generator):
    """The disturbance rule of ``mode`` (``None``: uniform draws)."""
    if mode is DisturbanceMode.UNIFORM:
        return None
    if mode is DisturbanceMode.WORST_CASE:
        return _WorstCase(controller.model, controller.obstacles, controller.horizon.segments[0].state_set)
    if mode is DisturbanceMode.OUT_OF_Z:
        return _OutOfZ(controller)
    return _Vertices(mode, rng, controller.model.nx)


def _disturbance_box(model) -> Box:
    D = getattr(model, "disturbance", None)
    if D is None:
        return Box(np.zeros(model.nx), np.zeros(model.nx))
    if not isinstance(D, Box):
        raise ValidationError(f"simulate draws d_k from a box D; model '{model.name}' has a {type(D).__name__}")
    return D


class _Recorder:
    """Preallocated arrays of a closed loop of at most ``T`` steps."""

    def __init__(self, T: int, nx: int, nu: int, record_plans: bool):
        self.X = np.empty((T + 1, nx))
        self.U, self.D, self.Xn = np.empty((T, nu)), np.empty((T, nx)), np.empty((T, nx))
        self.cost, self.time, self.scp, self.qp, self.res = (np.empty(T) for _ in range(5))
        self.status = np.empty(T, dtype=object)
        self.qp_status = np.empty(T, dtype=object)
        self.plans: list[list[SegmentPlan]] = []
        self.record_plans = record_plans

    def step(self, k: int, u: np.ndarray, info, stage_cost: float) -> None:
        self.U[k] = u
        self.Xn[k] = info.nominal_state if info.nominal_state is not None else np.nan
        self.cost[k] = stage_cost
        self.time[k], self.scp[k], self.qp[k], self.res[k] = (info.solve_time, info.scp_iterations,
                                                              info.qp_iterations, info.residual)
        self.status[k] = str(info.status)
        self.qp_status[k] = str(info.qp_status)
        if self.record_plans:  # a fallback step's plan is an old one: not this step's plan (a relaxed one is fresh)
            self.plans.append(list(info.plan) if _fresh(info) else [])

    def result(self, n: int, seed: int, mode: DisturbanceMode, model, stopped: bool) -> ClosedLoop:
        return ClosedLoop(
            seed=int(seed), disturbance_mode=mode, state_names=tuple(model.state_names),
            input_names=tuple(model.input_names), states=self.X[: n + 1], inputs=self.U[:n],
            disturbances=self.D[:n], nominal=self.Xn[:n], stage_cost=self.cost[:n], solve_time=self.time[:n],
            scp_iterations=self.scp[:n].astype(int), qp_iterations=self.qp[:n].astype(int),
            status=self.status[:n].astype(str), qp_status=self.qp_status[:n].astype(str), residual=self.res[:n],
            plans=self.plans, stopped=stopped)


def simulate(controller: Controller, initial_state, steps: int, *, seed: int = 0,
             disturbance: DisturbanceMode | str = DisturbanceMode.UNIFORM,
             stop: Callable[[np.ndarray, int], bool] | None = None, record_plans: bool = True) -> ClosedLoop:
    """Run ``controller`` in closed loop on the real system of its first segment.

    Parameters
    ----------
    controller : Controller
        Reset before the run (the run does not depend on what the controller did before).
    initial_state : array_like
        ``x_0`` of the first segment's model.
    steps : int
        Step limit ``T >= 1``.
    seed : int
        Seed of the disturbance generator (``numpy.random.default_rng(seed)``).
    disturbance : DisturbanceMode or {"uniform", "worst-case"}
    stop : callable (x, k) -> bool, optional
        Called with each new state ``x_k`` (``k = 1 .. T``); the run ends when it returns true.
    record_plans : bool
        Keep each step's plan (:attr:`ClosedLoop.plans`).

    Returns
    -------
    ClosedLoop
    """
    mode = choice(DisturbanceMode, disturbance, "disturbance")
    model = controller.model
    D = _disturbance_box(model)
    if isinstance(steps, bool) or int(steps) != steps or int(steps) < 1:
        raise ValidationError(f"steps must be a positive integer; got {steps!r}")
    T = int(steps)
    x = as_vector(initial_state, "initial_state", size=model.nx).copy()
    first = controller.horizon.segments[0]
    cost = first.cost
    rng = np.random.default_rng(seed)
    adversary = _adversary(mode, controller, rng)
    controller.reset()
    rec = _Recorder(T, model.nx, model.nu, record_plans)
    rec.X[0] = x
    n, stopped = T, False
    for k in range(T):
        u, info = controller.step(x, k)
        e = x - cost.reference
        rec.step(k, u, info, float(e @ cost.Q @ e + u @ cost.R @ u))
        if adversary is not None:
            d = adversary(x, rec.Xn[k] if _fresh(info) else None, k, D)
        else:
            d = rng.uniform(D.lower, D.upper)
        rec.D[k] = d
        x = model.A @ x + model.B @ u + d
        rec.X[k + 1] = x
        if stop is not None and stop(x, k + 1):
            n, stopped = k + 1, True
            break
    return rec.result(n, seed, mode, model, stopped)
