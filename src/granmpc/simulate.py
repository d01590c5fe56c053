"""Closed-loop simulation: the real system ``x_{k+1} = A x_k + B u_k + d_k`` under a controller.

The real system is the first segment's model (the detailed model of the paper, eq.
``detailed_sim``) with the bounded disturbance ``d_k ∈ D`` of that model.  Two disturbance
modes:

* ``"uniform"`` (default): ``d_k`` uniform on the box ``D``, from a seeded generator;
* ``"worst-case"``: an adversary that puts ``d_k`` on a vertex of ``D``, the one that pushes the
  robot's position fastest towards the nearest true constraint (obstacle or position bound);
  components that do not move a position within two steps are set to grow the tube error
  ``x - x_nom`` (a heuristic adversary: the true worst case of a closed loop is a hard problem).

Per step a :class:`Run` records the real state, applied input, nominal state, the planned robust
and stochastic position trajectories, the stage cost ``l(x, u)`` of the paper's cost comparison,
solve time, iterations and status, so that every figure and number of a study can be computed
from the record alone (:meth:`Run.to_frame` / :meth:`Run.from_frame`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._validate import as_vector
from .constraints import EllipseObstacle, LinearRows
from .controller import Controller, Status
from .errors import ValidationError
from .horizon import ROBUST
from .sets import Box
from .solvers import QPStatus

__all__ = ["Run", "simulate", "DISTURBANCE_MODES", "true_violations"]

DISTURBANCE_MODES = ("uniform", "worst-case")

#: constraint violations smaller than this (position units) are numerical noise, not collisions
VIOLATION_TOLERANCE = 1e-7


@dataclass
class Run:
    """Record of one closed-loop simulation (arrays indexed by step ``k = 0 .. T-1``)."""

    method: str
    seed: int
    disturbance_mode: str
    state_names: tuple[str, ...]
    input_names: tuple[str, ...]
    states: np.ndarray  #: (T + 1, n_x) real states x_0 .. x_T
    inputs: np.ndarray  #: (T, n_u) applied inputs
    disturbances: np.ndarray  #: (T, n_x)
    nominal: np.ndarray  #: (T, n_x) optimal initial nominal state x_nom_0* (nan on failure)
    stage_cost: np.ndarray  #: (T,) l(x_k, u_k) = ||x_k - x_ref||_Q + ||u_k||_R (paper Section 4.2)
    solve_time: np.ndarray  #: (T,) seconds of Controller.step
    sqp_iterations: np.ndarray
    qp_iterations: np.ndarray
    status: np.ndarray  #: (T,) Status strings
    qp_status: np.ndarray  #: (T,) QPStatus of the step's last QP
    residual: np.ndarray
    robust_plans: list[np.ndarray] = field(default_factory=list)  #: per step (N_r + 1, 2) nominal positions
    robust_predictions: list[np.ndarray] = field(default_factory=list)  #: from x_k with u = -K x + nu, d = 0
    stochastic_plans: list[np.ndarray] = field(default_factory=list)  #: per step (N_s + 1, 2) positions
    reached_target: bool = False
    labels: dict = field(default_factory=dict)  #: study labels (tightening, margin, run index, ...)

    @property
    def steps(self) -> int:
        return int(self.inputs.shape[0])

    def positions(self, names: tuple[str, str] = ("px", "py")) -> np.ndarray:
        idx = [self.state_names.index(n) for n in names]
        return self.states[:, idx]

    @property
    def fallback_steps(self) -> int:
        """Steps without a feasible plan: the controller applied its fallback input."""
        return int(np.isin(self.status, Status.FAILED).sum())

    @property
    def infeasible_steps(self) -> int:
        """Steps whose last QP was reported infeasible (the linearised OCP had no solution)."""
        return int(np.sum(self.qp_status == QPStatus.INFEASIBLE))

    # ------------------------------------------------------------ tabular form
    def to_frame(self):
        """One row per step (plus a final row with the last state), for Parquet files."""
        import pandas as pd

        T = self.steps
        cols: dict = {"k": np.arange(T + 1)}
        for i, n in enumerate(self.state_names):
            cols[n] = self.states[:, i]
        pad = np.full((1,), np.nan)
        for i, n in enumerate(self.input_names):
            cols[n] = np.r_[self.inputs[:, i], pad]
        for i, n in enumerate(self.state_names):
            cols[f"d_{n}"] = np.r_[self.disturbances[:, i], pad]
            cols[f"nominal_{n}"] = np.r_[self.nominal[:, i], pad]
        cols["stage_cost"] = np.r_[self.stage_cost, pad]
        cols["solve_time_s"] = np.r_[self.solve_time, pad]
        cols["sqp_iterations"] = np.r_[self.sqp_iterations, -1].astype(np.int64)
        cols["qp_iterations"] = np.r_[self.qp_iterations, -1].astype(np.int64)
        cols["status"] = list(self.status) + ["end"]
        cols["qp_status"] = list(self.qp_status) + ["end"]
        cols["residual"] = np.r_[self.residual, pad]
        for name, plans in (("robust_plan", self.robust_plans), ("robust_prediction", self.robust_predictions),
                            ("stochastic_plan", self.stochastic_plans)):
            for c, j in (("px", 0), ("py", 1)):
                col = [p[:, j].tolist() if p is not None and p.size else [] for p in plans]
                cols[f"{name}_{c}"] = col + [[]] * (T + 1 - len(col))
        df = pd.DataFrame(cols)
        df.attrs = {}
        meta = {"method": self.method, "seed": int(self.seed), "disturbance_mode": self.disturbance_mode,
                "reached_target": bool(self.reached_target), **self.labels}
        for key, v in meta.items():
            df[key] = v
        return df

    @classmethod
    def from_frame(cls, df, state_names=("px", "vx", "py", "vy"), input_names=("ax", "ay")) -> Run:
        """Inverse of :meth:`to_frame`."""
        df = df.sort_values("k")
        T = len(df) - 1
        plans = {}
        for name in ("robust_plan", "robust_prediction", "stochastic_plan"):
            xs, ys = df[f"{name}_px"].iloc[:T], df[f"{name}_py"].iloc[:T]
            plans[name] = [np.column_stack([np.asarray(a, float), np.asarray(b, float)]) for a, b in zip(xs, ys)]
        first = df.iloc[0]
        known = {"k", "stage_cost", "solve_time_s", "sqp_iterations", "qp_iterations", "status", "qp_status",
                 "residual",
                 "method", "seed", "disturbance_mode", "reached_target", *state_names, *input_names}
        known |= {f"{p}_{n}" for p in ("d", "nominal") for n in state_names}
        known |= {f"{p}_{c}" for p in plans for c in ("px", "py")}
        labels = {c: (first[c].item() if hasattr(first[c], "item") else first[c]) for c in df.columns
                  if c not in known}
        return cls(
            method=str(first["method"]), seed=int(first["seed"]), disturbance_mode=str(first["disturbance_mode"]),
            state_names=tuple(state_names), input_names=tuple(input_names),
            states=df[list(state_names)].to_numpy(float),
            inputs=df[list(input_names)].to_numpy(float)[:T],
            disturbances=df[[f"d_{n}" for n in state_names]].to_numpy(float)[:T],
            nominal=df[[f"nominal_{n}" for n in state_names]].to_numpy(float)[:T],
            stage_cost=df["stage_cost"].to_numpy(float)[:T], solve_time=df["solve_time_s"].to_numpy(float)[:T],
            sqp_iterations=df["sqp_iterations"].to_numpy()[:T], qp_iterations=df["qp_iterations"].to_numpy()[:T],
            status=df["status"].to_numpy()[:T].astype(str), qp_status=df["qp_status"].to_numpy()[:T].astype(str),
            residual=df["residual"].to_numpy(float)[:T],
            robust_plans=plans["robust_plan"], robust_predictions=plans["robust_prediction"],
            stochastic_plans=plans["stochastic_plan"], reached_target=bool(first["reached_target"]), labels=labels)


def true_violations(states: np.ndarray, scenario, tolerance: float = VIOLATION_TOLERANCE) -> dict[str, np.ndarray]:
    """Per step, by how much the real states violate each true constraint (0 where satisfied).

    Keys: the obstacle names (the ellipse with its true semi-axes, the box with its margin),
    ``"position bounds"`` (state bounds on the obstacle coordinates, the paper's road) and
    ``"other state bounds"``.  Values are ``(T + 1,)`` arrays; an entry is a violation when > 0.
    """
    model = scenario.models[scenario.methods[next(iter(scenario.methods))][0]["model"]]
    names = model.state_names
    out: dict[str, np.ndarray] = {}
    k = np.arange(states.shape[0])
    pos_coords: set[str] = set()
    for ob in scenario.obstacles:
        idx = model.state_index(ob.coordinates)
        pos_coords |= set(ob.coordinates)
        g = ob.distance_function(states[:, idx], k)
        out[ob.name] = np.where(g < -tolerance, -g, 0.0)
    X = scenario.sets[model.name][0]
    rows = LinearRows.from_set(X, model.nx)
    val = states @ rows.N.T
    over = np.maximum(np.maximum(val - rows.upper, rows.lower - val), 0.0)
    over[over < tolerance] = 0.0
    on_pos = np.array([any(names[i] in pos_coords for i in np.flatnonzero(n)) for n in rows.N], dtype=bool)
    out["position bounds"] = over[:, on_pos].max(axis=1, initial=0.0)
    out["other state bounds"] = over[:, ~on_pos].max(axis=1, initial=0.0)
    return out


class _WorstCase:
    """Vertex of the box ``D`` that pushes the position towards the nearest true constraint."""

    def __init__(self, scenario, model):
        self.model = model
        self.obstacles = list(scenario.obstacles)
        coords = self.obstacles[0].coordinates if self.obstacles else tuple(model.state_names[:1])
        self.idx = model.state_index(coords)
        C = np.eye(model.nx)[self.idx]
        self.W = C + C @ model.A  # effect of d_k on the position at k+1 and k+2 (for a double integrator)
        X = scenario.sets[model.name][0]
        rows = LinearRows.from_set(X, model.nx)
        sel = np.array([np.all(np.abs(n[np.setdiff1d(np.arange(model.nx), self.idx)]) == 0) for n in rows.N], bool)
        self.rows = LinearRows(rows.N[sel][:, self.idx], rows.lower[sel], rows.upper[sel]) if sel.any() else None

    def __call__(self, x: np.ndarray, x_nom: np.ndarray | None, k: int, D: Box) -> np.ndarray:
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
        w = self.W.T @ best_n if best_n is not None else np.zeros(self.model.nx)
        err = x - x_nom if x_nom is not None and np.all(np.isfinite(x_nom)) else np.zeros_like(x)
        w = np.where(np.abs(w) > 1e-12, w, err)
        return np.where(w >= 0, D.upper, D.lower)


def _plan_positions(info, controller: Controller, x0: np.ndarray, names=("px", "py")):
    """Robust nominal positions, robust prediction from ``x0`` (d = 0), stochastic positions."""
    rob, pred, sto = [], [], []
    last = x0
    for p, seg in zip(info.plan, controller.horizon.segments):  # the plan lists the segments in order
        m = seg.model
        if not set(names) <= set(m.state_names):
            continue
        idx = m.state_index(names)
        if p.kind == ROBUST:
            rob.append(p.states[:, idx])
            # x_hat_{i+1} = A x_hat_i + B (u_nom_i - K (x_hat_i - x_nom_i)), x_hat_0 = x0
            xh = np.empty_like(p.states)
            xh[0] = last if last.shape == xh[0].shape else p.states[0]
            for i in range(p.inputs.shape[0]):
                u = p.inputs[i] - m.gain @ (xh[i] - p.states[i])
                xh[i + 1] = m.A @ xh[i] + m.B @ u
            last = xh[-1]
            pred.append(xh[:, idx])
        else:
            sto.append(p.states[:, idx])
    def cat(parts):  # consecutive segments share their boundary step
        return np.vstack([parts[0]] + [q[1:] for q in parts[1:]]) if parts else np.zeros((0, 2))

    return cat(rob), cat(pred), cat(sto)


def simulate(scenario, controller: Controller, *, method: str = "", seed: int = 0, disturbance: str = "uniform",
             max_steps: int | None = None, stop_at_target: bool = True, initial_state=None,
             labels: dict | None = None, record_plans: bool = True) -> Run:
    """Run ``controller`` in closed loop on the scenario's real system.

    Parameters
    ----------
    scenario : Scenario
        Gives the real system (the first segment's model with its disturbance set ``D``), the
        obstacles, the start state, the target and the step limit.
    controller : Controller
        Reset before the run (the run does not depend on what the controller did before).
    method : str
        Label stored in the record.
    seed : int
        Seed of the disturbance generator (``numpy.random.default_rng(seed)``).
    disturbance : {"uniform", "worst-case"}
    max_steps : int, optional
        Step limit (default: the scenario's ``max_steps``, 100 = 20 s for the paper).
    stop_at_target : bool
        Stop once the position is within ``scenario.target_radius`` of ``scenario.target``.
    initial_state : array_like, optional
        Default: the scenario's start state.

    Returns
    -------
    Run
    """
    if disturbance not in DISTURBANCE_MODES:
        raise ValidationError(f"disturbance must be one of {DISTURBANCE_MODES}; got {disturbance!r}")
    model = controller.model
    D = model.disturbance if hasattr(model, "disturbance") else None
    if D is None:
        D = Box(np.zeros(model.nx), np.zeros(model.nx))
    if not isinstance(D, Box):
        raise ValidationError(f"simulate draws d_k from a box D; model '{model.name}' has a {type(D).__name__}")
    T = int(scenario.max_steps if max_steps is None else max_steps)
    if T < 1:
        raise ValidationError(f"max_steps must be at least 1; got {T}")
    x = as_vector(scenario.initial_state if initial_state is None else initial_state, "initial_state",
                  size=model.nx).copy()
    rng = np.random.default_rng(seed)
    adversary = _WorstCase(scenario, model) if disturbance == "worst-case" else None
    cost = scenario.costs[model.name]
    target = np.asarray(scenario.target, float)
    tidx = model.state_index(("px", "py")[: target.size]) if target.size else None
    radius = float(getattr(scenario, "target_radius", 0.5))
    controller.reset()
    nx, nu = model.nx, model.nu
    X = np.empty((T + 1, nx))
    U, Dd, Xn = np.empty((T, nu)), np.empty((T, nx)), np.empty((T, nx))
    l_k, t_k, s_it, q_it, res = (np.empty(T) for _ in range(5))
    stat = np.empty(T, dtype=object)
    qstat = np.empty(T, dtype=object)
    rob, pred, sto = [], [], []
    X[0] = x
    reached = False
    steps = T
    for k in range(T):
        u, info = controller.step(x, k)
        U[k] = u
        Xn[k] = info.nominal_state if info.nominal_state is not None else np.nan
        e = x - cost.reference
        l_k[k] = float(e @ cost.Q @ e + u @ cost.R @ u)
        t_k[k], s_it[k], q_it[k], res[k] = info.solve_time, info.sqp_iterations, info.qp_iterations, info.residual
        stat[k] = info.status
        qstat[k] = info.qp_status
        if record_plans:
            if info.feasible:
                r, pr, st = _plan_positions(info, controller, x)
            else:
                r = pr = st = np.zeros((0, 2))
            rob.append(r)
            pred.append(pr)
            sto.append(st)
        if adversary is not None:
            d = adversary(x, Xn[k] if info.feasible else None, k, D)
        else:
            d = rng.uniform(D.lower, D.upper)
        Dd[k] = d
        x = model.A @ x + model.B @ u + d
        X[k + 1] = x
        if tidx is not None and np.linalg.norm(x[tidx] - target) <= radius:
            reached = True
            if stop_at_target:
                steps = k + 1
                break
    n = steps
    return Run(method=method, seed=int(seed), disturbance_mode=disturbance, state_names=tuple(model.state_names),
               input_names=tuple(model.input_names), states=X[: n + 1], inputs=U[:n], disturbances=Dd[:n],
               nominal=Xn[:n], stage_cost=l_k[:n], solve_time=t_k[:n], sqp_iterations=s_it[:n].astype(int),
               qp_iterations=q_it[:n].astype(int), status=stat[:n].astype(str),
               qp_status=qstat[:n].astype(str), residual=res[:n],
               robust_plans=rob, robust_predictions=pred, stochastic_plans=sto, reached_target=reached,
               labels=dict(labels or {}))


def moving_obstacle(scenario) -> EllipseObstacle | None:
    """The first moving ellipse of the scenario (the paper's dynamic obstacle)."""
    for ob in scenario.obstacles:
        if isinstance(ob, EllipseObstacle) and np.any(ob.velocity != 0):
            return ob
    return None
