"""Run records of a study: a closed loop plus its labels, and its Parquet form.

A :class:`Run` is a :class:`~granmpc.simulate.ClosedLoop` with the study's labels (method, seed,
tightening, margin, ...) and the planned positions of each step in the scenario's position
coordinates (``("px", "py")`` for the robot): the robust nominal plan, the robust prediction from
the measured state under the tube feedback (``d = 0``) and the stochastic plan.  Every figure and
number of a study is computed from these records alone (:meth:`Run.to_frame` / :meth:`Run.from_frame`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..horizon import SegmentKind
from ..simulate import ClosedLoop, DisturbanceMode, StepCounts, simulate

__all__ = ["Run", "simulate_run", "plan_positions", "run_from_table", "PLAN_KINDS"]

#: the three plan columns of a run file, in this order
PLAN_KINDS = ("robust_plan", "robust_prediction", "stochastic_plan")
_STEP_COLUMNS = ("k", "stage_cost", "solve_time_s", "scp_iterations", "qp_iterations", "status", "qp_status",
                 "residual")
_META_COLUMNS = ("method", "seed", "disturbance_mode", "reached_target")
#: columns of earlier versions, read as their new names (``sqp_iterations``: ``scp_iterations``)
_FORMER_COLUMNS = ("sqp_iterations",)


def _iterations_column(columns) -> str:
    """The column of the sequential-convex iterations (its former name in files of earlier versions)."""
    return "scp_iterations" if "scp_iterations" in columns else "sqp_iterations"


@dataclass
class Run(StepCounts):
    """Record of one closed-loop run of a study (arrays indexed by step ``k = 0 .. T-1``)."""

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
    scp_iterations: np.ndarray
    qp_iterations: np.ndarray
    status: np.ndarray  #: (T,) Status strings
    qp_status: np.ndarray  #: (T,) QPStatus of the step's last QP
    residual: np.ndarray
    robust_plans: list[np.ndarray] = field(default_factory=list)  #: per step (N_r + 1, 2) nominal positions
    robust_predictions: list[np.ndarray] = field(default_factory=list)  #: from x_k with u = -K x + nu, d = 0
    stochastic_plans: list[np.ndarray] = field(default_factory=list)  #: per step (N_s + 1, 2) positions
    reached_target: bool = False
    labels: dict = field(default_factory=dict)  #: study labels (tightening, margin, run index, ...)
    coordinates: tuple[str, str] = ("px", "py")  #: position coordinates of the plans (the scenario's)

    @property
    def steps(self) -> int:
        return int(self.inputs.shape[0])

    def positions(self, names: tuple[str, ...] | None = None) -> np.ndarray:
        """Real positions ``(T + 1, 2)`` in ``names`` (default: the run's position coordinates)."""
        idx = [self.state_names.index(n) for n in (names or self.coordinates)]
        return self.states[:, idx]


    # ------------------------------------------------------------ from a closed loop
    @classmethod
    def from_closed_loop(cls, loop: ClosedLoop, horizon, *, method: str, coordinates: tuple[str, str],
                         labels: dict | None = None) -> Run:
        """The study record of ``loop`` (run on a controller of ``horizon``), plans in ``coordinates``."""
        plans = [plan_positions(p, horizon, x, coordinates) for p, x in zip(loop.plans, loop.states)]
        rob, pred, sto = ([p[i] for p in plans] for i in range(3))
        return cls(method=method, seed=loop.seed, disturbance_mode=str(loop.disturbance_mode),
                   state_names=loop.state_names, input_names=loop.input_names, states=loop.states,
                   inputs=loop.inputs, disturbances=loop.disturbances, nominal=loop.nominal,
                   stage_cost=loop.stage_cost, solve_time=loop.solve_time, scp_iterations=loop.scp_iterations,
                   qp_iterations=loop.qp_iterations, status=loop.status, qp_status=loop.qp_status,
                   residual=loop.residual, robust_plans=rob, robust_predictions=pred, stochastic_plans=sto,
                   reached_target=loop.stopped, labels=dict(labels or {}), coordinates=tuple(coordinates))

    # ------------------------------------------------------------ tabular form
    def _plan_lists(self):
        return zip(PLAN_KINDS, (self.robust_plans, self.robust_predictions, self.stochastic_plans))

    def to_frame(self):
        """One row per step (plus a final row with the last state), for Parquet files: :meth:`to_table` as a
        pandas DataFrame."""
        df = self.to_table().to_pandas()
        df.attrs = {}
        return df

    def to_table(self):
        """One row per step (plus a final row with the last state) as a pyarrow Table, built without pandas (the
        campaign's run files; :meth:`to_frame` for pandas), read back by :func:`run_from_table` and
        ``pandas.read_parquet`` alike."""
        import pyarrow as pa

        def arr(x, kind=None):  # NaN stored as null, as pandas writes it
            return pa.array(x, kind, from_pandas=True)

        T = self.steps
        pad = np.full((1,), np.nan)
        cols: dict = {"k": arr(np.arange(T + 1, dtype=np.int64))}
        for i, n in enumerate(self.state_names):
            cols[n] = arr(np.asarray(self.states[:, i], dtype=float))
        for i, n in enumerate(self.input_names):
            cols[n] = arr(np.r_[self.inputs[:, i], pad])
        for i, n in enumerate(self.state_names):
            cols[f"d_{n}"] = arr(np.r_[self.disturbances[:, i], pad])
            cols[f"nominal_{n}"] = arr(np.r_[self.nominal[:, i], pad])
        cols["stage_cost"] = arr(np.r_[self.stage_cost, pad])
        cols["solve_time_s"] = arr(np.r_[self.solve_time, pad])
        cols["scp_iterations"] = arr(np.r_[self.scp_iterations, -1].astype(np.int64))
        cols["qp_iterations"] = arr(np.r_[self.qp_iterations, -1].astype(np.int64))
        cols["status"] = arr([str(v) for v in self.status] + ["end"], pa.large_string())
        cols["qp_status"] = arr([str(v) for v in self.qp_status] + ["end"], pa.large_string())
        cols["residual"] = arr(np.r_[self.residual, pad])
        for name, plans in self._plan_lists():
            sizes = np.zeros(T + 1, dtype=np.int32)
            sizes[: len(plans)] = [0 if p is None else p.shape[0] for p in plans]
            offsets = pa.array(np.r_[0, np.cumsum(sizes)].astype(np.int32))
            for j, c in enumerate(self.coordinates):
                parts = [p[:, j] for p in plans if p is not None and p.size]
                values = np.concatenate(parts).astype(float) if parts else np.zeros(0)
                cols[f"{name}_{c}"] = pa.ListArray.from_arrays(offsets, pa.array(values, pa.float64()))
        meta = {"method": self.method, "seed": int(self.seed), "disturbance_mode": self.disturbance_mode,
                "reached_target": bool(self.reached_target), **self.labels}
        for key, v in meta.items():
            kind = next((t for cls, t in ((bool, pa.bool_()), (int, pa.int64()), (float, pa.float64()),
                                           (str, pa.large_string())) if isinstance(v, cls)), None)
            cols[key] = arr([v] * (T + 1), kind)
        return pa.table(cols)

    @classmethod
    def from_frame(cls, df) -> Run:
        """Inverse of :meth:`to_frame`; state, input and plan coordinate names are read from the columns."""
        df = df.sort_values("k")
        T = len(df) - 1
        state_names, input_names, coordinates = _frame_names(list(df.columns))
        plans = {}
        for name in PLAN_KINDS:
            parts = [df[f"{name}_{c}"].iloc[:T] for c in coordinates]
            plans[name] = [np.column_stack([np.asarray(a, float) for a in row]) for row in zip(*parts)]
        first = df.iloc[0]
        known = {*_STEP_COLUMNS, *_FORMER_COLUMNS, *_META_COLUMNS, *state_names, *input_names}
        known |= {f"{p}_{n}" for p in ("d", "nominal") for n in state_names}
        known |= {f"{p}_{c}" for p in PLAN_KINDS for c in coordinates}
        labels = {c: (first[c].item() if hasattr(first[c], "item") else first[c]) for c in df.columns
                  if c not in known}
        return cls(
            method=str(first["method"]), seed=int(first["seed"]), disturbance_mode=str(first["disturbance_mode"]),
            state_names=state_names, input_names=input_names,
            states=df[list(state_names)].to_numpy(float),
            inputs=df[list(input_names)].to_numpy(float)[:T],
            disturbances=df[[f"d_{n}" for n in state_names]].to_numpy(float)[:T],
            nominal=df[[f"nominal_{n}" for n in state_names]].to_numpy(float)[:T],
            stage_cost=df["stage_cost"].to_numpy(float)[:T], solve_time=df["solve_time_s"].to_numpy(float)[:T],
            scp_iterations=df[_iterations_column(df.columns)].to_numpy()[:T],
            qp_iterations=df["qp_iterations"].to_numpy()[:T],
            status=df["status"].to_numpy()[:T].astype(str), qp_status=df["qp_status"].to_numpy()[:T].astype(str),
            residual=df["residual"].to_numpy(float)[:T],
            robust_plans=plans["robust_plan"], robust_predictions=plans["robust_prediction"],
            stochastic_plans=plans["stochastic_plan"], reached_target=bool(first["reached_target"]), labels=labels,
            coordinates=coordinates)


def run_from_table(table) -> Run:
    """:meth:`Run.from_frame` of a run file read by pyarrow (``pyarrow.parquet.read_table``), without pandas: the
    same :class:`Run`, several times faster for the thousands of files of a campaign."""
    k = table.column("k").to_numpy()
    if k.size == 0 or np.any(np.diff(k) <= 0):  # not in step order: the general path sorts
        return Run.from_frame(table.to_pandas())
    T = k.size - 1
    state_names, input_names, coordinates = _frame_names(list(table.column_names))

    def num(name: str, dtype=float) -> np.ndarray:
        return np.asarray(table.column(name).to_numpy(), dtype=dtype)

    def block(names) -> np.ndarray:
        return np.column_stack([num(n) for n in names]) if names else np.zeros((T + 1, 0))

    plans = {name: _plan_column(table, name, coordinates, T) for name in PLAN_KINDS}
    known = {*_STEP_COLUMNS, *_FORMER_COLUMNS, *_META_COLUMNS, *state_names, *input_names}
    known |= {f"{p}_{n}" for p in ("d", "nominal") for n in state_names}
    known |= {f"{p}_{c}" for p in PLAN_KINDS for c in coordinates}
    first = {c: _scalar(table.column(c)) for c in table.column_names if c not in known or c in _META_COLUMNS}
    return Run(
        method=str(first["method"]), seed=int(first["seed"]), disturbance_mode=str(first["disturbance_mode"]),
        state_names=state_names, input_names=input_names, states=block(state_names),
        inputs=block(input_names)[:T], disturbances=block([f"d_{n}" for n in state_names])[:T],
        nominal=block([f"nominal_{n}" for n in state_names])[:T], stage_cost=num("stage_cost")[:T],
        solve_time=num("solve_time_s")[:T], scp_iterations=num(_iterations_column(table.column_names), None)[:T],
        qp_iterations=num("qp_iterations", None)[:T],
        status=np.asarray(table.column("status").to_numpy(zero_copy_only=False)[:T]).astype(str),
        qp_status=np.asarray(table.column("qp_status").to_numpy(zero_copy_only=False)[:T]).astype(str),
        residual=num("residual")[:T], robust_plans=plans["robust_plan"],
        robust_predictions=plans["robust_prediction"], stochastic_plans=plans["stochastic_plan"],
        reached_target=bool(first["reached_target"]), labels={c: v for c, v in first.items() if c not in known},
        coordinates=coordinates)


def _plan_column(table, name: str, coordinates: tuple[str, ...], T: int) -> list[np.ndarray]:
    """The first ``T`` plans of one kind: one ``(points, coordinates)`` array per step (views of one block)."""
    if not coordinates:
        return [np.zeros((0, 0)) for _ in range(T)]
    cols = [table.column(f"{name}_{c}").combine_chunks() for c in coordinates]
    offsets = [a.offsets.to_numpy() for a in cols]
    values = [np.asarray(a.flatten().to_numpy(zero_copy_only=False), dtype=float) for a in cols]
    o = offsets[0] - offsets[0][0]
    if all(np.array_equal(p - p[0], o) for p in offsets[1:]):  # every coordinate has each step's points (as written)
        block = np.column_stack(values)
        return [block[o[i]:o[i + 1]] for i in range(T)]
    return [np.column_stack([v[p[i] - p[0]:p[i + 1] - p[0]] for p, v in zip(offsets, values)]) for i in range(T)]


def _scalar(column):
    """The first value of a label column as pandas reads it: a missing number is ``nan``."""
    import pyarrow as pa

    v = column[0].as_py()
    if v is None and (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        return float("nan")
    return v


def _frame_names(columns: list[str]) -> tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]:
    """State, input and plan coordinate names of a run file, from its column layout.

    Layout: ``k``, the states, the inputs, then ``d_<state>``, ``nominal_<state>`` per state, ...
    """
    states = tuple(c[len("nominal_"):] for c in columns if c.startswith("nominal_"))
    first_d = columns.index(f"d_{states[0]}")
    inputs = tuple(columns[1 + len(states): first_d])
    prefix = f"{PLAN_KINDS[0]}_"
    coordinates = tuple(c[len(prefix):] for c in columns if c.startswith(prefix))
    return states, inputs, coordinates


def plan_positions(plan, horizon, x0: np.ndarray, names: tuple[str, ...]):
    """Robust nominal positions, robust prediction from ``x0`` (d = 0) and stochastic positions of a plan.

    ``plan`` lists the segments of ``horizon`` in order; segments whose model has no states
    ``names`` are skipped.  Consecutive segments share their boundary step (kept once).
    """
    rob, pred, sto = [], [], []
    last = x0
    for p, seg in zip(plan, horizon.segments):
        m = seg.model
        if not set(names) <= set(m.state_names):
            continue
        idx = m.state_index(names)
        if seg.kind is SegmentKind.ROBUST:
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
    d = len(names)

    def cat(parts):
        return np.vstack([parts[0]] + [q[1:] for q in parts[1:]]) if parts else np.zeros((0, d))

    return cat(rob), cat(pred), cat(sto)


def simulate_run(scenario, controller, *, method: str = "", seed: int = 0,
                 disturbance: DisturbanceMode | str = DisturbanceMode.UNIFORM, max_steps: int | None = None,
                 initial_state=None, labels: dict | None = None, record_plans: bool = True) -> Run:
    """Closed loop of ``controller`` on the scenario's real system, stopped at the scenario's target.

    The start state and the step limit default to the scenario's; the run stops once the
    position is within ``scenario.target_radius`` of ``scenario.target``
    (:meth:`~granmpc.study.scenario.Scenario.stop_at_target`).
    """
    loop = simulate(controller, scenario.initial_state if initial_state is None else initial_state,
                    scenario.max_steps if max_steps is None else max_steps, seed=seed, disturbance=disturbance,
                    stop=scenario.stop_at_target(controller.model), record_plans=record_plans)
    return Run.from_closed_loop(loop, controller.horizon, method=method, coordinates=scenario.positions,
                                labels=labels)
