"""The MPC controller: ``step(state, k) -> (input, StepInfo)`` (paper eq. ``control_rob``).

At every step the controller solves eq. ``modifiedocp`` by sequential convex programming: the
obstacle constraints are replaced by supporting halfspaces at the current iterate
(:mod:`granmpc.constraints`), the QP is solved with in-place updated numbers, and the halfspaces
are re-linearised at the new solution until the predicted positions move less than
``sqp_tolerance`` or ``sqp_max_iterations`` is reached.  Every QP solution is feasible for the
true non-convex constraints, so the plan of any completed iteration is safe.

The applied input is the paper's ``kappa(x0) = K x0 + nu0*`` in granmpc's sign convention:
``u = -K x0 + nu0*``.  If a QP fails inside a closed loop the controller does not raise: it
applies the shifted tail of its last feasible plan with the tube feedback,
``u = u_nom_i - K (x0 - x_nom_i)``, and says so in :class:`StepInfo`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ._validate import as_vector
from .errors import ValidationError
from .horizon import ROBUST, Horizon
from .qp import HorizonQP
from .solvers import QPStatus, make_backend

__all__ = ["Controller", "StepInfo", "Status", "SegmentPlan"]


class Status:
    """Named statuses of a controller step."""

    OPTIMAL = "optimal"  #: sequential-convex iterations converged
    MAX_ITERATIONS = "max_iterations"  #: iteration cap reached; the last plan is feasible
    STALLED = "stalled"  #: a later iteration failed; the previous (feasible) iterate is used
    FALLBACK = "fallback"  #: QP failed; shifted tail of the last feasible plan applied
    FALLBACK_EXHAUSTED = "fallback_exhausted"  #: QP failed and the last plan's robust part is used up
    NO_PLAN = "no_plan"  #: QP failed before any plan existed; feedback to the nearest steady state (brake)

    FEASIBLE = (OPTIMAL, MAX_ITERATIONS, STALLED)
    FAILED = (FALLBACK, FALLBACK_EXHAUSTED, NO_PLAN)


@dataclass
class SegmentPlan:
    """Planned nominal trajectory of one segment."""

    kind: str
    model: str
    steps: np.ndarray  #: absolute time steps of the states
    states: np.ndarray  #: (N_j + 1, n_x) nominal states (x_nom or z)
    inputs: np.ndarray  #: (N_j, n_u) nominal inputs (u_nom = -K x_nom + nu, or v = -K_c z + c)


@dataclass
class StepInfo:
    """What one :meth:`Controller.step` did."""

    status: str
    input: np.ndarray
    solve_time: float  #: wall time of the whole step, seconds
    sqp_iterations: int
    qp_iterations: int
    qp_status: str
    cost: float = float("nan")  #: optimal cost of eq. modifiedocp (nan on failure)
    nominal_state: np.ndarray | None = None  #: x_nom_0*
    plan: list[SegmentPlan] = field(default_factory=list)
    fallback_steps: int = 0  #: consecutive failed steps so far (0 on success)
    residual: float = float("nan")  #: largest QP row violation of the plan (constraints hold if <= backoff)
    message: str = ""

    @property
    def feasible(self) -> bool:
        return self.status in Status.FEASIBLE

    @property
    def robust_plan(self) -> np.ndarray | None:
        """States of the robust segments (concatenated), or ``None``."""
        parts = [p.states for p in self.plan if p.kind == ROBUST]
        return np.vstack(parts) if parts else None

    @property
    def stochastic_plan(self) -> np.ndarray | None:
        """States of the stochastic segments (each in its own model's coordinates), or ``None``."""
        parts = [p.states for p in self.plan if p.kind != ROBUST]
        return np.vstack(parts) if parts and len({s.shape[1] for s in parts}) == 1 else (parts or None)


class Controller:
    """Granularity R+SMPC controller for a :class:`~granmpc.horizon.Horizon`.

    Parameters
    ----------
    horizon : Horizon
    obstacles : sequence of Obstacle
    tightening : dict {segment index: RobustTightening}, optional
        Override of the tube sets (default: computed from each robust model's disturbance).
    robust_obstacles : {"support", "enlarge"}
        See :class:`~granmpc.qp.HorizonQP`.
    enlargement_coordinates : {"state", "position"}
    epsilon : float
        Accuracy of the minimal RPI approximation.
    solver : {"piqp", "osqp", "clarabel"}
        QP back-end (default ``"piqp"``, chosen by measurement: see ``docs/performance.md``).
    solver_settings : dict, optional
    sqp_tolerance : float
        Stop when the predicted positions move less than this (∞-norm, in position units).
    sqp_max_iterations : int
    initial_guess : callable (k, x0, horizon_length) -> dict or None, optional
        Cold-start linearisation positions; default: hold the current position.
    backoff : float
        Extra tightening of every inequality row against solver inaccuracy (see :class:`HorizonQP`).
    shift_warm_start : bool
        Seed the QP with the previous solution shifted one step (else: OSQP's own warm start with
        the unshifted previous solution).  The obstacle linearisation is always shifted.
    """

    def __init__(self, horizon: Horizon, obstacles=(), *, tightening=None, robust_obstacles: str = "support",
                 enlargement_coordinates: str = "state", epsilon: float = 1e-4, solver: str = "piqp",
                 solver_settings: dict | None = None, sqp_tolerance: float = 1e-3, sqp_max_iterations: int = 10,
                 initial_guess=None, backoff: float = 1e-4, shift_warm_start: bool = True):
        if not isinstance(horizon, Horizon):
            raise ValidationError(f"horizon must be a Horizon; got {type(horizon).__name__}")
        if not (sqp_tolerance > 0):
            raise ValidationError(f"sqp_tolerance must be positive; got {sqp_tolerance}")
        if int(sqp_max_iterations) < 1:
            raise ValidationError(f"sqp_max_iterations must be at least 1; got {sqp_max_iterations}")
        self.horizon = horizon
        self.qp = HorizonQP(horizon, obstacles, tightening, robust_obstacles, enlargement_coordinates, epsilon,
                            backoff)
        self.backend = make_backend(solver, **(solver_settings or {}))
        # placeholder numbers for the rows that are free until the first step (initial set, obstacles),
        # so that every back-end sees finite bounds at set-up; step() overwrites them before any solve
        x_start = np.zeros(self.horizon.segments[0].model.nx)
        self.qp.set_initial_state(x_start)
        self.qp.linearise(np.empty(0), 0, [np.zeros(ob.cols.shape) for ob in self.qp.obstacle_rows])
        self.backend.setup(self.qp.P, self.qp.q, self.qp.A, self.qp.l, self.qp.u)
        self.sqp_tolerance = float(sqp_tolerance)
        self.sqp_max_iterations = int(sqp_max_iterations)
        self.initial_guess = initial_guess
        self.shift_warm_start = bool(shift_warm_start)
        # basis of the steady states {(x, u): x = A x + B u} of the measured model, for the fallbacks
        m = self.model
        _, sv, Vt = np.linalg.svd(np.hstack([m.A - np.eye(m.nx), m.B]))
        rank = int(np.sum(sv > 1e-10 * max(1.0, sv.max(initial=0.0))))
        self._rest_basis = Vt[rank:].T
        self._shift_tables()
        self.reset()

    # ------------------------------------------------------------------ helpers
    @property
    def model(self):
        """The model of the first segment (whose state is measured)."""
        return self.horizon.segments[0].model

    @property
    def Z(self):
        """Tube set of the first robust segment (``None`` without robust segment)."""
        return self.qp.tightening[min(self.qp.tightening)].Z if self.qp.tightening else None

    def reset(self) -> None:
        """Forget the last plan (next step is a cold start)."""
        self._x: np.ndarray | None = None  # last successful QP solution
        self._plan: list[SegmentPlan] | None = None
        self._since_plan = 0  # steps since the plan was made

    def _shift_tables(self) -> None:
        """Per obstacle: the position columns at each absolute horizon step (for shifted warm starts)."""
        by_obstacle: dict[int, dict[int, np.ndarray]] = {}
        for ob in self.qp.obstacle_rows:
            table = by_obstacle.setdefault(id(ob.source), {})
            for t, cols in zip(ob.steps, ob.cols):
                table[int(t)] = cols  # later segments overwrite the shared boundary step
        self._tables = [by_obstacle[id(ob.source)] for ob in self.qp.obstacle_rows]
        self._shift_cache: dict[int, list[np.ndarray]] = {}
        # primal warm start: every segment's states and inputs moved one step earlier (last repeated)
        perm = np.arange(self.qp.n_variables)
        for xc, uc in zip(self.qp.x_cols, self.qp.u_cols):
            perm[xc[:-1].ravel()] = xc[1:].ravel()
            if uc.shape[0] > 1:
                perm[uc[:-1].ravel()] = uc[1:].ravel()
        self._primal_shift = perm

    def _shift_columns(self, shift: int) -> list[np.ndarray]:
        """Column indices (k, d) of each group's positions ``shift`` steps later (computed once per shift)."""
        if shift not in self._shift_cache:
            N = self.horizon.length
            out = []
            for ob, table in zip(self.qp.obstacle_rows, self._tables):
                rows = []
                for t, own in zip(ob.steps, ob.cols):
                    tt = min(int(t) + shift, N)
                    while tt >= 0 and tt not in table:
                        tt -= 1
                    rows.append(table[tt] if tt >= 0 else own)
                out.append(np.array(rows, dtype=int).reshape(ob.cols.shape))
            self._shift_cache[shift] = out
        return self._shift_cache[shift]

    def _shifted_points(self, shift: int) -> list[np.ndarray]:
        return [self._x[cols] for cols in self._shift_columns(shift)]

    def _cold_points(self, x0: np.ndarray, k: int, use_guess: bool = True) -> list[np.ndarray]:
        guess = self.initial_guess(k, x0, self.horizon.length) if self.initial_guess and use_guess else None
        m0 = self.model
        pts = []
        for ob in self.qp.obstacle_rows:
            coords = ob.source.coordinates
            if guess is not None and coords in guess:
                traj = np.asarray(guess[coords], dtype=float)
                pts.append(traj[np.minimum(ob.steps, traj.shape[0] - 1)])
            elif set(coords) <= set(m0.state_names):
                p = x0[m0.state_index(coords)]
                pts.append(np.tile(p, (ob.steps.size, 1)))
            else:
                pts.append(np.zeros((ob.steps.size, len(coords))))
        return pts

    def _extract_plan(self, x: np.ndarray, k: int) -> list[SegmentPlan]:
        plan = []
        for j, (s, k0) in enumerate(zip(self.horizon.segments, self.horizon.starts)):
            X = x[self.qp.x_cols[j]]
            V = x[self.qp.u_cols[j]]
            U = V - X[:-1] @ s.model.gain.T
            plan.append(SegmentPlan(s.kind, s.model.name, k + k0 + np.arange(s.steps + 1), X, U))
        return plan

    # ------------------------------------------------------------------ the step
    def step(self, state, k: int = 0) -> tuple[np.ndarray, StepInfo]:
        """Solve eq. ``modifiedocp`` at the measured ``state`` and absolute step ``k``.

        Returns
        -------
        input : ndarray
            ``u = -K x0 + nu0*`` (or the fallback input, see :class:`Status`).
        info : StepInfo
        """
        t0 = time.perf_counter()
        m0 = self.model
        x0 = as_vector(state, "state", size=m0.nx)
        qp, be = self.qp, self.backend
        qp.set_initial_state(x0)
        if self._x is not None:
            points = self._shifted_points(self._since_plan + 1)
            if self.shift_warm_start and self._since_plan == 0:
                # the one-step shift matches only a plan made at the previous step (not after a fallback)
                be.warm_start(x=self._x[self._primal_shift])
        else:
            points = self._cold_points(x0, k)
        best, status, qp_status, sqp_iters, qp_iters = self._iterate(points, k)
        retried = False
        if best is None and qp_status == QPStatus.INFEASIBLE and (self._x is not None or self.initial_guess):
            # the shifted plan (or the user's guess) gave an infeasible linearisation: retry once from
            # the plain cold start (every predicted position at the current one)
            retried = True
            b2, status, qp_status, s2, q2 = self._iterate(self._cold_points(x0, k, use_guess=False), k)
            best, sqp_iters, qp_iters = b2, sqp_iters + s2, qp_iters + q2
        if best is None:
            return self._fallback(x0, k, t0, sqp_iters, qp_iters, qp_status)
        self._x = best
        self._plan = self._extract_plan(best, k)
        self._since_plan = 0
        first = self.horizon.segments[0]
        x_nom0 = best[qp.x_cols[0][0]]
        nu0 = best[qp.u_cols[0][0]]
        u = -first.model.gain @ x0 + nu0
        info = StepInfo(status, u, time.perf_counter() - t0, sqp_iters, qp_iters, qp_status,
                        cost=qp.objective(best), nominal_state=x_nom0, plan=self._plan, residual=qp.residual(best),
                        message="re-linearised from the cold start after an infeasible first attempt" if retried
                        else "")
        return u, info

    def _iterate(self, points: list[np.ndarray], k: int):
        """Sequential-convex iterations from the linearisation ``points``.

        Returns ``(best, status, qp_status, sqp_iterations, qp_iterations)``; ``best`` is ``None``
        when the first QP has no solution.
        """
        qp, be = self.qp, self.backend
        qp_iters = 0
        sqp_iters = 0
        best = None
        status = Status.MAX_ITERATIONS
        qp_status = QPStatus.SOLVED
        first = True
        for _ in range(self.sqp_max_iterations):
            qp.linearise(best if best is not None else np.empty(0), k, points if best is None else None)
            # l changes only with x0 (first QP of the step); u and A.data with every linearisation
            be.update(l=qp.l if first else None, u=qp.u, Ax=qp.Adata)
            first = False
            res = be.solve()
            qp_iters += res.iterations
            sqp_iters += 1
            qp_status = res.status
            if res.status not in QPStatus.SOLUTION_PRESENT:
                status = Status.STALLED if best is not None else None
                break
            moved = max((float(np.max(np.abs(res.x[ob.cols] - p))) for ob, p in
                         zip(qp.obstacle_rows, points)), default=0.0)
            best = res.x
            points = [best[ob.cols] for ob in qp.obstacle_rows]
            if moved <= self.sqp_tolerance:
                status = Status.OPTIMAL
                break
        return best, status, qp_status, sqp_iters, qp_iters

    def _rest_point(self, x_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Steady state ``(x_s, u_s)`` (``x_s = A x_s + B u_s``) nearest ``x_end`` in the state.

        For the robot this is "stand still at the last planned position": braking instead of
        chasing the plan's final velocity.
        """
        m = self.model
        Nb = self._rest_basis
        if Nb.shape[1] == 0:
            return np.zeros(m.nx), np.zeros(m.nu)
        coef, *_ = np.linalg.lstsq(Nb[: m.nx], x_end, rcond=None)
        y = Nb @ coef
        return y[: m.nx], y[m.nx:]

    def _fallback(self, x0, k, t0, sqp_iters, qp_iters, qp_status) -> tuple[np.ndarray, StepInfo]:
        m0 = self.model
        if self._plan is None:
            xs, us = self._rest_point(x0)
            u = us - m0.gain @ (x0 - xs)
            status, msg = Status.NO_PLAN, (f"QP {qp_status} and no earlier plan: tube feedback to the steady state"
                                           " nearest the current state (brake)")
        else:
            self._since_plan += 1
            i = self._since_plan
            seg = self._plan[0]
            K = m0.gain
            if i < seg.inputs.shape[0]:
                u = seg.inputs[i] - K @ (x0 - seg.states[i])
                status, msg = Status.FALLBACK, f"QP {qp_status}: step {i} of the plan made at k={k - i} applied"
            else:
                xs, us = self._rest_point(seg.states[-1])
                u = us - K @ (x0 - xs)
                status, msg = (Status.FALLBACK_EXHAUSTED,
                               f"QP {qp_status}: plan of k={k - i} used up; tube feedback to the steady state"
                               " nearest its last nominal state")
        info = StepInfo(status, u, time.perf_counter() - t0, sqp_iters, qp_iters, qp_status,
                        plan=self._plan or [], fallback_steps=self._since_plan if self._plan else 1, message=msg)
        return u, info
