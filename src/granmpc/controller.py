"""The MPC controller: ``step(state, k) -> (input, StepInfo)`` (paper eq. (23)).

At every step the controller solves eq. (21) by sequential convex programming: the
obstacle constraints are replaced by supporting halfspaces at the current iterate
(:mod:`granmpc.constraints`), the QP (:class:`~granmpc.qp.HorizonQP`, which owns its back-end)
is solved with in-place updated numbers, and the halfspaces are re-linearised at the new solution
until the predicted positions move less than ``scp_tolerance`` (a tolerance that grows along the horizon beyond
``scp_tolerance_steps``) or ``scp_max_iterations`` is reached.  Every QP solution is feasible for the true
non-convex constraints, so the plan of any completed iteration is safe.

The applied input is the paper's ``kappa(x0) = K x0 + nu0*`` in granmpc's sign convention:
``u = -K x0 + nu0*``.  If a QP fails inside a closed loop the controller does not raise: it
applies the shifted tail of its last feasible plan with the tube feedback,
``u = u_nom_i - K (x0 - x_nom_i)``, and says so in :class:`StepInfo`; once that is used up (or
without any plan) it solves the last-resort QP of :mod:`granmpc.fallback`, an evasive or braking
input against the predicted obstacles with inputs in ``U``.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from functools import cached_property

import numpy as np

from ._jit import max_abs_difference
from ._validate import as_vector
from .errors import ValidationError
from .fallback import LastResort
from .horizon import Horizon, SegmentKind, SegmentPlan
from .options import Formulation, Iterations, from_keywords
from .qp import HorizonQP
from .qp.elastic import ElasticQP, ElasticSolution
from .recovery import recover
from .settings import (
    DEFAULT_SOLVER,
    RELINEARISED_DUAL,
    STATE_RANGE,
    SolverName,
)
from .sides import UNBOUND_DUAL, UNBOUND_SLACK, UNOBSTRUCTED_REACH, FlatFrames, side_label
from .solvers import SOLUTION_PRESENT, QPBackend, QPStatus

__all__ = ["Controller", "StepInfo", "Status", "SegmentPlan", "FEASIBLE_STATUSES", "FAILED_STATUSES",
           "RELAXED_STATUSES"]


class Status(StrEnum):
    """Named statuses of a controller step."""

    OPTIMAL = "optimal"  #: sequential-convex iterations converged
    MAX_ITERATIONS = "max_iterations"  #: iteration cap reached; the last plan is feasible
    STALLED = "stalled"  #: a later iteration failed; the previous (feasible) iterate is used
    FALLBACK = "fallback"  #: QP failed; shifted tail of the last feasible plan applied
    FALLBACK_EXHAUSTED = "fallback_exhausted"  #: QP failed, the last plan's robust part used up: last-resort QP
    NO_PLAN = "no_plan"  #: QP failed before any plan existed: last-resort QP (:mod:`granmpc.fallback`)
    RELAXED = "relaxed"  #: a fresh plan that keeps every hard and robust row but violates a chance row (recovery)
    OUT_OF_RANGE = "out_of_range"  #: the measured state is beyond :data:`~granmpc.settings.STATE_RANGE`: no QP

    @property
    def feasible(self) -> bool:
        """Whether a step with this status made a plan of its own."""
        return self in FEASIBLE_STATUSES


FEASIBLE_STATUSES = frozenset({Status.OPTIMAL, Status.MAX_ITERATIONS, Status.STALLED})
"""Statuses of a step that applied a planned input."""
FAILED_STATUSES = frozenset({Status.FALLBACK, Status.FALLBACK_EXHAUSTED, Status.NO_PLAN, Status.OUT_OF_RANGE})
"""Statuses of a step that applied a fallback input."""
RELAXED_STATUSES = frozenset({Status.RELAXED})
"""Statuses of a step that applied a fresh plan whose chance rows do not all hold (never counted as feasible)."""


@dataclass
class StepInfo:
    """What one :meth:`Controller.step` did."""

    status: Status
    input: np.ndarray
    solve_time: float  #: wall time of the whole step, seconds
    scp_iterations: int
    qp_iterations: int
    qp_status: QPStatus
    cost: float = float("nan")  #: optimal cost of eq. (21) (nan on failure)
    nominal_state: np.ndarray | None = None  #: x_nom_0*
    plan: list[SegmentPlan] = field(default_factory=list)
    fallback_steps: int = 0  #: consecutive failed steps so far (0 on success)
    residual: float = float("nan")  #: largest QP row violation of the plan (constraints hold if <= backoff)
    message: str = ""
    saturated: bool = False  #: the input left U and was projected onto it (last resort; never on a planned step)
    side_candidates: int = 0  #: side-choice starts tried in this step (0: side choice off or nothing near)
    #: the side choice's part of ``scp_iterations`` (its starts and their recoveries; the rest is the step's own start,
    #: what a single start would have run at this state)
    side_scp_iterations: int = 0
    side_time: float = 0.0  #: wall time of the side choice in this step, seconds (its part of ``solve_time``)
    side_cpu_time: float = 0.0  #: CPU time of the side choice in this step, seconds
    #: where the plan came from: ``"own"`` (the step's own start: the shifted plan or the cold start, with its retry and
    #: recovery), ``"side"`` (a side-choice start) or ``"recovered side"`` (a side-choice start through the recovery
    #: phase); ``""`` for a step without a plan of its own
    chosen_start: str = ""
    side_source: Callable[[], dict[str, str]] | None = field(default=None, repr=False)  #: computes ``sides``
    recovered: bool = False  #: the recovery phase ran in this step (an infeasible linearisation on the way)
    chance_violation: float = 0.0  #: relaxed plan: sum over violated chance rows of violation / sigma
    largest_chance_slack: float = 0.0  #: relaxed plan: the largest violation / sigma of one chance row
    implied_risk: float = 1.0  #: relaxed plan: smallest per-row probability Phi(Phi^-1(p) - s/sigma) (1: none violated)
    handover_slack: float = 0.0  #: the hand-over rows' largest violation (0: met or none; Formulation.handover)

    @property
    def feasible(self) -> bool:
        """Whether the step made a plan of its own (optimal, capped, stalled or relaxed)."""
        return self.status in FEASIBLE_STATUSES

    @property
    def sqp_iterations(self) -> int:
        """Deprecated name of :attr:`scp_iterations` (the iterations are sequential convex programming)."""
        warnings.warn("StepInfo.sqp_iterations is deprecated; use StepInfo.scp_iterations", DeprecationWarning,
                      stacklevel=2)
        return self.scp_iterations

    @cached_property
    def sides(self) -> dict[str, str]:
        """Obstacle name -> the side the plan passes it on (``"+py"``, ...; computed when first asked for)."""
        return self.side_source() if self.side_source is not None else {}

    @property
    def robust_plan(self) -> np.ndarray | None:
        """States of the robust segments (concatenated), or ``None``."""
        parts = [p.states for p in self.plan if p.kind is SegmentKind.ROBUST]
        return np.vstack(parts) if parts else None

    @property
    def stochastic_plan(self) -> np.ndarray | None:
        """States of the stochastic segments (each in its own model's coordinates), or ``None``."""
        parts = [p.states for p in self.plan if p.kind is SegmentKind.STOCHASTIC]
        return np.vstack(parts) if parts and len({s.shape[1] for s in parts}) == 1 else (parts or None)


@dataclass
class SCPResult:
    """Outcome of one run of sequential-convex iterations."""

    solution: np.ndarray | None  #: the last QP solution (``None``: the first QP had none)
    status: Status | None
    qp_status: QPStatus
    scp_iterations: int
    qp_iterations: int
    message: str = ""  #: what the last failed QP reported
    residual: float = float("nan")  #: largest row violation of ``solution`` (computed by the QP's solve)
    candidates: int = 0  #: side-choice starts tried
    joined: bool = False  #: the run reached a converged plan already known in this step, and stopped there
    duals: np.ndarray | None = None  #: the multipliers of the QP that gave ``solution``
    recovered: bool = False  #: the run went through the recovery phase
    screened_out: bool = False  #: a side-choice start stopped after one QP no better than the best plan so far
    side_scp_iterations: int = 0  #: the side choice's part of ``scp_iterations``
    side_time: tuple[float, float] = (0.0, 0.0)  #: the side choice's wall and CPU seconds
    start: str = "own"  #: which start the plan came from (``StepInfo.chosen_start``)
    violation: ElasticSolution | None = None  #: a relaxed plan's violations (status RELAXED)

    def rank(self, cost: float) -> tuple:
        """Order of plans: a plan meeting every row, then relaxed plans by chance violation, then none; then cost."""
        if self.solution is None:
            return (2, np.inf, np.inf)
        if self.status is Status.RELAXED:
            return (1, self.violation.chance_violation, cost)
        return (0, 0.0, cost)

    def add_effort(self, other: SCPResult) -> None:
        self.scp_iterations += other.scp_iterations
        self.qp_iterations += other.qp_iterations


class Controller:
    """Granularity R+SMPC controller for a :class:`~granmpc.horizon.Horizon`.

    Parameters
    ----------
    horizon : Horizon
    obstacles : sequence of Obstacle
    formulation : Formulation or dict, optional
        How the QP is written (:class:`~granmpc.options.Formulation`: obstacle modes, tube set, epsilon, back-off).
    iterations : Iterations or dict, optional
        How each step iterates (:class:`~granmpc.options.Iterations`: tolerance, cap, warm start, side choice,
        recovery phase and relaxed plans).
    tightening : dict {segment index: RobustTightening}, optional
        Override of the tube sets (default: computed from each robust model's disturbance).
    solver, solver_settings
        The QP back-end, see :class:`~granmpc.qp.HorizonQP`; default :data:`~granmpc.settings.DEFAULT_SOLVER`.
    initial_guess : callable (k, x0, horizon_length) -> dict or None, optional
        Cold-start linearisation positions by obstacle coordinates; default: hold the current position.
    **deprecated
        The flat keywords of earlier versions (``tube_set=``, ``sqp_max_iterations=``, ``side_choice=``, ...,
        :data:`~granmpc.options.DEPRECATED_KEYWORDS`), mapped onto the two groups with a ``DeprecationWarning``.
    """

    def __init__(self, horizon: Horizon, obstacles=(), *, formulation: Formulation | dict | None = None,
                 iterations: Iterations | dict | None = None, tightening=None,
                 solver: SolverName | str | QPBackend = DEFAULT_SOLVER, solver_settings: dict | None = None,
                 initial_guess=None, **deprecated):
        if not isinstance(horizon, Horizon):
            raise ValidationError(f"horizon must be a Horizon; got {type(horizon).__name__}")
        self.formulation, self.iterations = from_keywords(deprecated, formulation, iterations, warn=True)
        self.horizon = horizon
        self.qp = HorizonQP(horizon, obstacles, tightening=tightening, solver=solver, solver_settings=solver_settings,
                            **self.formulation.qp_keywords())
        its = self.iterations
        # the resolved settings the step reads (the option objects are their source)
        self.scp_tolerance = float(its.scp_tolerance)
        self.scp_max_iterations = int(its.scp_max_iterations)
        #: whether the iterations also stop where the last QP's solution solves the QP re-linearised at its own
        #: positions (:meth:`~granmpc.qp.problem.HorizonQP.solves_relinearised`: the same conclusion as a next QP that
        #: moves by at most ``scp_tolerance``); the back-end's :attr:`~granmpc.solvers.base.QPBackend.relinearised_stop`
        #: (PIQP, Clarabel), and settable here (``benchmarks/relinearised_stop.py`` compares both)
        self.relinearised_stop = bool(self.qp.backend.relinearised_stop)
        self.initial_guess = initial_guess
        self.shift_warm_start = its.shift_warm_start
        self.side_choice = its.side_choice
        self.recovery = its.recovery
        self._elastic: ElasticQP | None = None  # the recovery phase's QP (below, or at its first use)
        # basis of the steady states {(x, u): x = A x + B u} of the measured model, for the fallbacks
        m = self.model
        _, sv, Vt = np.linalg.svd(np.hstack([m.A - np.eye(m.nx), m.B]))
        rank = int(np.sum(sv > 1e-10 * max(1.0, sv.max(initial=0.0))))
        self._rest_basis = Vt[rank:].T
        first = [(ob.geometry, ob.margin if ob.kind is SegmentKind.ROBUST else None)
                 for ob in self.qp.obstacle_rows if ob.segment == 0 and not ob.handover]
        self.last_resort = LastResort(horizon, first, self.rest_point)
        # per obstacle: the position columns and horizon steps of all its row groups (for the plan's sides)
        by_obstacle: dict[int, list] = {}
        for ob in self.qp.obstacle_rows:
            entry = by_obstacle.setdefault(id(ob.source), [ob.source, [], []])
            entry[1].append(ob.cols)
            entry[2].append(ob.steps)
        self._side_columns = [(o, np.vstack(c), np.concatenate(t)) for o, c, t in by_obstacle.values()]
        # the side choice's frames (they may run LPs, and load a compiled kernel): built here when it is on, not in
        # the first step; else at its first use
        self._flat_frames = self._new_frames() if self.side_choice is not None and self.qp.obstacle_rows else None
        # the unobstructed plan's QP (eq. (21) without its obstacle rows), whose plan the side choice also pushes
        self._unobstructed = self._unobstructed_qp(solver, solver_settings) if self._flat_frames is not None and \
            self.side_choice.unobstructed else None
        if self.recovery is not None and self.qp.obstacle_rows:
            # the recovery phase's elastic QP and its back-end (DAQP's soft rows or a PIQP instance), set up here
            # rather than in the first step that meets an infeasible linearisation (a fresh controller's first step
            # does, through the side choice)
            self._elastic = ElasticQP(self.qp)
            self._elastic.prepare()
        self._move_scale = move_scale(self.qp.position_steps, its.scp_tolerance_steps)
        # how far the linearisation points moved (compiled where the QP's kernels are), graded along the horizon
        self._difference = max_abs_difference(compiled_kernel=self.qp.compiled_kernels, scale=self._move_scale)
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def model(self):
        """The model of the first segment (whose state is measured)."""
        return self.horizon.segments[0].model

    @property
    def obstacles(self) -> tuple:
        """The obstacles the controller avoids."""
        return self.qp.obstacles

    @property
    def tightening(self) -> dict:
        """The tube sets of the robust segments, by segment index."""
        return self.qp.tightening

    @property
    def Z(self):
        """Tube set of the first robust segment (``None`` without robust segment)."""
        return self.qp.tightening[min(self.qp.tightening)].Z if self.qp.tightening else None

    @property
    def elastic_form(self) -> str | None:
        """How the recovery phase's elastic QP is solved: ``"soft rows"`` (on the QP's own back-end, DAQP's soft
        constraints), ``"slack form"`` (a PIQP instance of its own), ``None`` (no recovery phase or no row to relax)."""
        if self._elastic is None or self._elastic.ns == 0:
            return None
        return "soft rows" if self._elastic.native else "slack form"

    @property
    def solution(self) -> np.ndarray | None:
        """The last successful QP solution (a copy), or ``None``."""
        return None if self._x is None else self._x.copy()

    def reset(self) -> None:
        """Forget the last plan (next step is a cold start)."""
        self._x: np.ndarray | None = None  # last successful QP solution
        self._duals: np.ndarray | None = None  # the multipliers of its last QP
        self._plan: list[SegmentPlan] | None = None
        self._since_plan = 0  # steps since the plan was made
        self._weighed: set[int] = set()  # the obstacles whose sides the last side check weighed
        self._since_check = 0  # steps since that check
        self._recovery_ran = False  # (per step) whether the recovery phase ran
        self._fault = False  # (per step) whether a QP of the back-end failed by a fault (not infeasibility)
        qp = getattr(self, "qp", None)
        if qp is not None:  # the back-ends forget their working sets: a run after reset() is the run of a fresh one
            qp.backend.reset()
            elastic = getattr(self, "_elastic", None)
            if elastic is not None and elastic._backend is not None:
                elastic._backend.reset()
            if getattr(self, "_unobstructed", None) is not None:
                self._unobstructed.backend.reset()

    # ------------------------------------------------------------------ the step
    def step(self, state, k: int = 0) -> tuple[np.ndarray, StepInfo]:
        """Solve eq. (21) at the measured ``state`` and absolute step ``k``.

        Returns
        -------
        input : ndarray
            ``u = -K x0 + nu0*`` (or the fallback input, see :class:`Status`).
        info : StepInfo
        """
        t0 = time.perf_counter()
        x0 = as_vector(state, "state", size=self.model.nx)
        k = _step_index(k)
        if np.abs(x0).max(initial=0.0) > STATE_RANGE:
            u, info = self._out_of_range(x0)
        else:
            u, info = self._plan_step(x0, k)
        u = self._admissible(u, info)
        info.input, info.solve_time = u, time.perf_counter() - t0
        return u, info

    def _plan_step(self, x0: np.ndarray, k: int) -> tuple[np.ndarray, StepInfo]:
        """The iterations from the shifted plan (or the cold start), the retry, the recovery, the side choice."""
        self.qp.set_initial_state(x0)
        self._recovery_ran = self._fault = False
        warm = None
        fresh = self._x is None
        if not fresh:
            points = self.qp.shifted_flat_positions(self._x, self._since_plan + 1)
            if self.shift_warm_start and self._since_plan == 0:
                # the one-step shift matches only a plan made at the previous step (not after a fallback)
                warm = self.qp.shift(self._x)
                self.qp.seed_shifted_duals(self._duals)  # (for an active-set back-end: its working set)
        else:
            points = self._cold_points(x0, k)
        res = self._iterate(points, k, warm)
        retried = False
        if res.solution is None and res.qp_status is QPStatus.INFEASIBLE and (
                self._x is not None or self.initial_guess):
            # the shifted plan (or the user's guess) gave an infeasible linearisation: retry once from
            # the plain cold start (every predicted position at the current one)
            retried = True
            # a fresh attempt: the measured state is handed to the back-end again, as at the start of the
            # step (OSQP's iterates after an infeasible solve depend on it; same numbers, same as a new step)
            self.qp.set_initial_state(x0)
            again = self._iterate(self._cold_points(x0, k, use_guess=False), k, None)
            again.add_effort(res)
            res = again
        if res.solution is None and res.qp_status is QPStatus.INFEASIBLE and self.recovery is not None:
            # an infeasible linearisation (not a fault of the back-end, which stays a failed step)
            res = self._recovered(x0, k, points, res)
        if self.side_choice is not None and self.qp.obstacle_rows:
            # a fresh controller, or one whose own start failed, runs the side choice's starts through the recovery
            recover = self.recovery is not None and (fresh or res.recovered)
            # the sides are weighed without a plan to follow (fresh, after a fallback) or when the own start did not
            # converge; otherwise when an obstacle not weighed comes within reach or the last check is old
            due = fresh or self._since_plan > 0 or retried or res.recovered or res.status is not Status.OPTIMAL
            t0, c0, own = time.perf_counter(), time.process_time(), res.scp_iterations
            res = self._choose_side(x0, k, res, points, recover, due, unobstructed=fresh or res.recovered)
            res.side_scp_iterations = res.scp_iterations - own
            res.side_time = (time.perf_counter() - t0, time.process_time() - c0)
        if res.status is Status.RELAXED and not self.recovery.relaxed_plans:
            res.solution, res.qp_status = None, QPStatus.INFEASIBLE
            res.message = "no plan keeps every chance row; a relaxed one was found, but relaxed plans are off"
        return self._fallback(x0, k, res) if res.solution is None else self._accept(x0, k, res, retried)

    def _out_of_range(self, x0: np.ndarray) -> tuple[np.ndarray, StepInfo]:
        """A state beyond :data:`STATE_RANGE`: no QP is solved; the tube feedback toward the nearest steady state
        (projected onto ``U`` by the step)."""
        if self._plan is not None:
            self._since_plan += 1
        with np.errstate(all="ignore"):
            xs, us = self.rest_point(np.clip(x0, -STATE_RANGE, STATE_RANGE))
            u = us - self.model.gain @ (x0 - xs)
        u = np.nan_to_num(u, nan=0.0, posinf=STATE_RANGE, neginf=-STATE_RANGE)
        i = int(np.argmax(np.abs(x0)))
        msg = (f"state {self.model.state_names[i]} = {x0[i]:.3g} is beyond the range {STATE_RANGE:g} the QP can"
               f" represent: no QP solved; tube feedback toward the nearest steady state")
        return u, StepInfo(Status.OUT_OF_RANGE, u, 0.0, 0, 0, QPStatus.ERROR, plan=self._plan or [],
                           fallback_steps=self._since_plan if self._plan else 1, message=msg)

    # ------------------------------------------------------------------ the recovery phase
    def _recover_from(self, x0: np.ndarray, k: int, points, candidate: bool = False,
                      known: list | None = None, incumbent: tuple | None = None) -> SCPResult:
        """The recovery phase from ``points`` (``candidate``: a side-choice start); the ordinary iterations from where
        it reaches zero slack (``known``: this step's converged plans, where they stop as ``joined``; ``incumbent``:
        screened by one QP against that rank, :meth:`_screened_iterate`; a candidate's run with an incumbent that
        keeps every row gives up where it could only end relaxed, :func:`~granmpc.recovery.recover`)."""
        qp = self.qp
        if self._fault:  # the back-end failed in this step: its failed QPs stay failed steps, as without recovery
            return SCPResult(None, None, QPStatus.ERROR, 0, 0, message="no recovery after a fault of the back-end")
        if self._elastic is None:
            self._elastic = ElasticQP(qp)
        if self._elastic.ns == 0:  # no row to relax: the QP itself is infeasible, nothing to recover
            return SCPResult(None, None, QPStatus.INFEASIBLE, 0, 0, message="no obstacle or chance row to relax")
        self._recovery_ran = True
        rc = self.recovery
        run = recover(qp, self._elastic, rc, qp.flatten(points), k, None, self.scp_tolerance, self._difference,
                      rc.candidate_iterations if candidate else rc.iterations,
                      relaxed_useless=candidate and incumbent is not None and incumbent[0] == 0)
        if run.feasible:
            qp.set_initial_state(x0)  # a fresh attempt, as at the start of the step
            r = self._screened_iterate(run.points, k, run.best.x, known, incumbent)
            if r.solution is None and r.qp_status is QPStatus.INFEASIBLE:
                # (at the back-end's tolerance) the elastic plan meets every row: a plan of its own linearisation;
                # a fault of the back-end stays a failed run
                r = SCPResult(run.best.x, Status.STALLED, QPStatus.SOLVED, r.scp_iterations, r.qp_iterations,
                              residual=run.best.robust_violation)
        elif run.best is not None:
            r = SCPResult(run.best.x, Status.RELAXED, QPStatus.SOLVED, 0, 0, residual=run.best.robust_violation,
                          violation=run.best)
        else:
            r = SCPResult(None, None, QPStatus.INFEASIBLE, 0, 0,
                          message="the recovery phase reached no plan that keeps every robust row")
        r.scp_iterations += run.scp_iterations
        r.qp_iterations += run.qp_iterations
        r.recovered = True
        return r

    def _recovered(self, x0: np.ndarray, k: int, points, failed: SCPResult) -> SCPResult:
        """The recovery phase from the step's own start, then (for a controller with a plan) from the cold start;
        the best plan of them (:meth:`SCPResult.rank`), with the effort of all."""
        starts = [points] if self._x is None else [points, self._cold_points(x0, k, use_guess=False)]
        best, total = failed, SCPResult(None, None, failed.qp_status, 0, 0)
        total.add_effort(failed)
        for pts in starts:
            r = self._recover_from(x0, k, pts)
            total.add_effort(r)
            if self._rank(r) < self._rank(best):
                best = r
            if best.solution is not None and best.status is not Status.RELAXED:
                break
        best.scp_iterations, best.qp_iterations, best.recovered = total.scp_iterations, total.qp_iterations, True
        return best

    def _rank(self, r: SCPResult) -> tuple:
        return r.rank(self.qp.objective(r.solution) if r.solution is not None else np.inf)

    def _admissible(self, u: np.ndarray, info: StepInfo) -> np.ndarray:
        """``u`` itself when it lies in the measured model's input set ``U``, else its projection onto ``U``
        (reported in ``info``).  A planned input lies in ``U`` by the tube (``u - u_nom = -K e``, ``e in Z``);
        the fallbacks' feedback can leave it."""
        U = self.horizon.segments[0].input_set
        if U is None or bool(U.contains(u, tol=1e-9)):
            return u
        v = _project(U, u)
        info.saturated = True
        info.message = (info.message + "; " if info.message else "") + (
            f"input {_numbers(u)} outside U: projected onto U, {_numbers(v)}")
        return v

    def _accept(self, x0, k, res: SCPResult, retried: bool) -> tuple[np.ndarray, StepInfo]:
        best = res.solution
        self._x, self._duals = best, res.duals
        self._plan = self.qp.plan(best, k)
        self._since_plan = 0
        x_nom0, nu0 = self.qp.nominal_start(best)
        u = -self.model.gain @ x0 + nu0
        msg = "re-linearised from the cold start after an infeasible first attempt" if retried else ""
        info = StepInfo(res.status, u, 0.0, res.scp_iterations, res.qp_iterations,
                        res.qp_status, cost=self.qp.objective(best) - self.qp.handover_penalty(best),
                        nominal_state=x_nom0, plan=self._plan, residual=res.residual, message=msg,
                        side_candidates=res.candidates, side_source=lambda: self.sides(best, k),
                        side_scp_iterations=res.side_scp_iterations, side_time=res.side_time[0],
                        side_cpu_time=res.side_time[1], chosen_start=res.start,
                        recovered=self._recovery_ran, handover_slack=self.qp.handover_slack(best))
        if res.recovered:
            info.message = "; ".join(m for m in (msg, "an infeasible linearisation recovered (elastic rows)") if m)
        if res.status is Status.RELAXED:
            v = res.violation
            info.chance_violation, info.largest_chance_slack, info.implied_risk = (
                v.chance_violation, v.largest_chance_slack, v.implied_risk)
            info.message = (f"relaxed plan: every robust row holds; chance rows violated by {v.chance_violation:.3g}"
                            f" standard deviations in all (largest {v.largest_chance_slack:.3g}; smallest implied"
                            f" per-row probability {v.implied_risk:.3g})")
        return u, info

    # ------------------------------------------------------------------ the side choice
    def sides(self, x: np.ndarray, k: int) -> dict[str, str]:
        """The side of every obstacle the plan in the QP solution ``x`` (a step at ``k``) passes on."""
        return {o.name: side_label(o, x[cols], k + steps) for o, cols, steps in self._side_columns}

    def _new_frames(self) -> FlatFrames:
        return FlatFrames([(ob.geometry, ob.steps, ob.source) for ob in self.qp.obstacle_rows])

    @property
    def _frames(self) -> FlatFrames:
        if self._flat_frames is None:
            self._flat_frames = self._new_frames()
        return self._flat_frames

    def _near_obstacles(self, flat: np.ndarray, frames: tuple[np.ndarray, np.ndarray]) -> list:
        """The obstacles within reach of the positions (flat), nearest first, at most ``max_obstacles``
        (``frames``: every point's frame, :meth:`FlatFrames.at`)."""
        sc, near, by_id = self.side_choice, {}, {}
        for ob, c in zip(self.qp.obstacle_rows, self._frames.closeness(flat, *frames).tolist()):
            near[id(ob.source)] = min(near.get(id(ob.source), np.inf), c)
            by_id[id(ob.source)] = ob.source
        ranked = sorted((c, i) for i, c in near.items() if c <= sc.reach)
        return [by_id[i] for _, i in ranked[: sc.max_obstacles]]

    def _choose_side(self, x0, k: int, res: SCPResult, start: list[np.ndarray] | np.ndarray,
                     recover: bool = False, due: bool = True, unobstructed: bool = False) -> SCPResult:
        """Run the iterations from a start on each side of each nearby obstacle; keep the best plan.

        Plans are ordered by :meth:`SCPResult.rank` (every row met, then relaxed by chance violation; then cost).
        The incumbent (``res``, from the shifted plan or the cold start) is replaced only by a better plan, of equal
        rank by a cost lower by more than the hysteresis; the effort of every run is counted in the result.
        ``recover``: a start whose linearisation is infeasible goes through the recovery phase, once every other
        start has run (its run is screened against the best of them, and stops where it joins one of their plans).
        ``due``: the sides must be weighed (no plan was followed); otherwise they are only when an obstacle within
        reach was not weighed at the last check or that check is ``recheck_steps`` old (:mod:`granmpc.sides`).
        ``unobstructed``: the controller has no plan to follow (fresh, or its own start recovered): the unobstructed
        plan's pushes are starts too (:meth:`_side_starts`).
        """
        sc = self.side_choice
        weighed = self._sides_to_weigh(k, res, start, due)
        if weighed is None:
            res.candidates = 0
            return res
        w = _Weighing(self, res)
        deferred = []  # the starts whose first linearisation is infeasible: recovered once the others are weighed
        for pts in self._side_starts(x0, k, res, *weighed, unobstructed=unobstructed):
            r, screened_in = self._run_start(x0, k, pts, res.solution, w.known, w.incumbent)
            w.tried += 1
            res.add_effort(r)
            if recover and r.solution is None and r.qp_status is QPStatus.INFEASIBLE:
                deferred.append(pts)
            elif screened_in:
                w.weigh(r, "side")
        for pts in deferred:
            # the recoveries after every feasible start: screened against the best of them (and joining their plans)
            r = self._recover_from(x0, k, pts, True, w.known, w.incumbent)
            res.add_effort(r)
            if not r.screened_out:
                w.weigh(r, "recovered side")
        chosen = res
        if w.best is not None and _better(w.best_rank, self._rank(res), sc.hysteresis):
            w.best.scp_iterations, w.best.qp_iterations = res.scp_iterations, res.qp_iterations
            w.best.recovered = w.best.recovered or res.recovered
            chosen = w.best
        chosen.candidates = w.tried
        return chosen

    def _side_starts(self, x0, k: int, res: SCPResult, near: list, flat: np.ndarray, frames: tuple,
                     unobstructed: bool = False):
        """The side choice's starts: the plan's points pushed to each side of each nearby obstacle, then
        (``unobstructed``) the unobstructed plan's points near each of them likewise
        (:meth:`_unobstructed_positions`, its QP counted in ``res``), each distinct start once, none that is the
        incumbent's own."""
        started = set()  # the starts run in this step: the same start again would repeat its run
        sc = self.side_choice
        for base in (flat, None) if unobstructed else (flat,):
            if base is None and (base := self._unobstructed_positions(x0, res)) is None:
                return
            within = np.inf if base is flat else UNOBSTRUCTED_REACH
            for o in near:
                for axis in range(o.dim):
                    for sign in (1, -1):
                        pts = self._frames.push(base, *frames, o, axis, sign, sc.clearance, within)
                        if res.solution is not None and np.array_equal(pts, flat):
                            continue  # the incumbent is on that side already: its own start, nothing new
                        if (key := pts.tobytes()) in started:
                            continue  # another obstacle's or axis's push gave this very start
                        started.add(key)
                        yield pts

    def _unobstructed_qp(self, solver, solver_settings) -> HorizonQP:
        """The QP of eq. (21) without obstacle rows: the same tube, cost and layout (the layout does not depend on the
        obstacles, so the controller's QP reads its solutions' positions), on the back-end the controller's own QP
        uses (``"auto"`` would condense a QP without linearised rows up to far larger sizes: a dense copy per
        controller); a back-end given as an instance serves the controller's own QP, this one gets PIQP."""
        own = isinstance(solver, QPBackend)
        name = SolverName.PIQP if own else SolverName(self.qp.backend.name)
        return HorizonQP(self.horizon, (), tightening=self.qp.tightening, solver=name,
                         solver_settings=None if own else solver_settings, **self.formulation.qp_keywords())

    def _unobstructed_positions(self, x0, res: SCPResult) -> np.ndarray | None:
        """The positions (flat, as :meth:`HorizonQP.flat_positions`) of the unobstructed plan at ``x0``: the optimum of
        eq. (21) without the obstacles, the path at the pace the obstacles do not bend.  Its points near an obstacle,
        pushed to each side of it (:meth:`_side_starts`), give starts in classes that the pushes of the incumbent,
        which keep the incumbent's timing, miss: over and then ahead of a moving obstacle that the incumbent waits
        behind (:mod:`granmpc.sides`).  ``None`` without its QP, or where its solve fails."""
        if self._unobstructed is None:
            return None
        self._unobstructed.set_initial_state(x0)
        r = self._unobstructed.solve()
        res.scp_iterations += 1
        res.qp_iterations += r.iterations
        return self.qp.flat_positions(r.x) if r.status in SOLUTION_PRESENT else None

    def _sides_to_weigh(self, k: int, res: SCPResult, start, due: bool):
        """``(near obstacles, flat positions, frames)`` where the sides are to be weighed in this step, else ``None``
        (no obstacle binds the incumbent, or nothing is due: :mod:`granmpc.sides`)."""
        qp = self.qp
        self._since_check += 1
        if res.status in (Status.OPTIMAL, Status.MAX_ITERATIONS) and res.qp_status is QPStatus.SOLVED and \
                res.solution is not None and qp.obstacles_unbound(res.solution, res.duals, UNBOUND_SLACK, UNBOUND_DUAL):
            # (the rows are still those of the incumbent's last QP: its run ended with a solve) no obstacle row
            # binds the incumbent, so it solves the QP without them, a relaxation of every candidate's QP
            return None
        # each group is pushed in the frame of the geometry its rows linearise (a robust segment's given or
        # enlarged obstacle is larger than the obstacle itself); the frames once per step
        frames = self._frames.at(k)
        flat = qp.flat_positions(res.solution) if res.solution is not None else qp.flatten(start)
        near = self._near_obstacles(flat, frames)
        weigh = {id(o) for o in near}
        if not due and weigh <= self._weighed and self._since_check < self.side_choice.recheck_steps:
            return None  # the shifted plan follows the class chosen at the last check
        self._weighed, self._since_check = weigh, 0
        return near, flat, frames

    def _run_start(self, x0, k: int, pts: np.ndarray, warm, known: list,
                   incumbent: tuple | None) -> tuple[SCPResult, bool]:
        """The iterations from one side-choice start (``warm``: the incumbent's solution as primal guess); with an
        ``incumbent`` rank, screened by one QP first: a start no better by then is not converged (returns
        ``(run, False)``)."""
        self.qp.set_initial_state(x0)  # a fresh attempt, as at the start of the step
        r = self._screened_iterate(pts, k, warm, known, incumbent)
        return r, not r.screened_out

    def _screened_iterate(self, points, k: int, warm, known: list | None, incumbent: tuple | None) -> SCPResult:
        """:meth:`_iterate`; with an ``incumbent`` rank, one QP first: a run no better than it by then stops there
        (``screened_out``: the iterations descend, so its converged cost could only be lower than that QP's, but
        it is not run to find out)."""
        if incumbent is None:
            return self._iterate(points, k, warm, known)
        r = self._iterate(points, k, warm, known, 1)
        if r.solution is not None and r.status is Status.MAX_ITERATIONS:
            if not _better(self._rank(r), incumbent, self.side_choice.hysteresis):
                r.screened_out = True
                return r
            if self.scp_max_iterations > 1:  # the start's other iterations, within the same cap as any start's
                rest = self._iterate(self.qp.flat_positions(r.solution), k, r.solution, known,
                                     self.scp_max_iterations - 1)
                rest.add_effort(r)
                r = rest
        return r

    def _iterate(self, points: list[np.ndarray] | np.ndarray, k: int, warm: np.ndarray | None,
                 known: list | None = None, limit: int | None = None) -> SCPResult:
        """Sequential-convex iterations from the linearisation ``points`` (per group, or flat).

        A run ends where a QP's positions moved by at most ``scp_tolerance`` from its linearisation points, or (with
        :attr:`relinearised_stop`) where its solution already solves the QP re-linearised at its own positions.
        ``known``: the positions of this step's converged plans; an iterate whose positions lie within
        ``scp_tolerance`` of one of them ends the run as ``joined`` (its next linearisation would be that plan's
        last one, up to the tolerance the iterations stop at).  ``warm``: the first QP's primal guess.
        """
        qp = self.qp
        out = SCPResult(None, Status.MAX_ITERATIONS, QPStatus.SOLVED, 0, 0)
        points = qp.flatten(points)  # every group's points in one vector: one comparison per iteration
        for _ in range(self.scp_max_iterations if limit is None else min(limit, self.scp_max_iterations)):
            if not qp.linearise(points, k):  # certainly infeasible: as an infeasible QP, without the solve
                out.status = Status.STALLED if out.solution is not None else None
                out.qp_status, out.message = QPStatus.INFEASIBLE, qp.exclusion
                break
            res = qp.solve(warm)
            warm = None
            out.qp_iterations += res.iterations
            out.scp_iterations += 1
            out.qp_status = res.status
            if res.status not in SOLUTION_PRESENT:
                out.status = Status.STALLED if out.solution is not None else None
                out.message = res.message
                self._fault = self._fault or res.status in (QPStatus.ERROR, QPStatus.VIOLATED)
                break
            new = qp.flat_positions(res.x)
            moved = self._difference(new, points)
            out.solution, out.residual, out.duals, linearised_at, points = res.x, res.residual, res.y, points, new
            if moved <= self.scp_tolerance or (self.relinearised_stop and qp.solves_relinearised(
                    res.x, res.y, linearised_at, k, self.scp_tolerance, RELINEARISED_DUAL, self._move_scale)):
                out.status = Status.OPTIMAL
                break
            if known and any(self._difference(new, ep) <= self.scp_tolerance for ep in known):
                out.status, out.joined = Status.OPTIMAL, True
                break
        return out

    def _cold_points(self, x0: np.ndarray, k: int, use_guess: bool = True) -> list[np.ndarray]:
        guess = self.initial_guess(k, x0, self.horizon.length) if self.initial_guess and use_guess else None
        return self.qp.cold_positions(x0, guess)

    # ------------------------------------------------------------------ fallbacks
    def rest_point(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Steady state ``(x_s, u_s)`` (``x_s = A x_s + B u_s``) nearest ``x`` in the state.

        For the robot this is "stand still at the given position": braking instead of chasing a
        plan's final velocity.
        """
        m = self.model
        Nb = self._rest_basis
        if Nb.shape[1] == 0:
            return np.zeros(m.nx), np.zeros(m.nu)
        coef, *_ = np.linalg.lstsq(Nb[: m.nx], x, rcond=None)
        y = Nb @ coef
        return y[: m.nx], y[m.nx:]

    def _fallback(self, x0, k, res: SCPResult) -> tuple[np.ndarray, StepInfo]:
        K = self.model.gain
        qs = f"{res.qp_status} ({res.message})" if res.message else str(res.qp_status)
        if self._plan is not None:
            self._since_plan += 1
        i = self._since_plan
        seg = self._plan[0] if self._plan is not None else None
        if seg is not None and i < seg.inputs.shape[0]:
            u = seg.inputs[i] - K @ (x0 - seg.states[i])
            status, msg = Status.FALLBACK, f"QP {qs}: step {i} of the plan made at k={k - i} applied"
        else:
            status = Status.NO_PLAN if seg is None else Status.FALLBACK_EXHAUSTED
            why = "no earlier plan" if seg is None else f"plan of k={k - i} used up"
            u, msg = self._last_resort(x0, k, f"QP {qs} and {why}")
        info = StepInfo(status, u, 0.0, res.scp_iterations, res.qp_iterations, res.qp_status,
                        plan=self._plan or [], fallback_steps=self._since_plan if self._plan else 1, message=msg,
                        recovered=self._recovery_ran, side_candidates=res.candidates,
                        side_scp_iterations=res.side_scp_iterations, side_time=res.side_time[0],
                        side_cpu_time=res.side_time[1])
        return u, info

    def _last_resort(self, x0, k, why: str) -> tuple[np.ndarray, str]:
        """The last-resort QP against the predicted obstacles; if even that fails, brake to the nearest rest."""
        lr = self.last_resort.solve(x0, k)
        if lr.input is not None:
            return lr.input, f"{why}: {lr.message}"
        xs, us = self.rest_point(x0)
        brake = us - self.model.gain @ (x0 - xs)
        return brake, f"{why}; {lr.message}: tube feedback to the nearest steady state (brake)"


class _Weighing:
    """The side choice's running best in one step: the best plan and its rank, the rank later starts are screened
    against, the positions of the plans converged so far, the starts tried."""

    def __init__(self, ctrl: Controller, res: SCPResult):
        self.ctrl, self.tried = ctrl, 0
        self.best, self.best_rank = None, (3, np.inf, np.inf)
        # each start is screened by one QP against the best plan so far (the incumbent's, where its iterations made
        # one): the iterations descend (each iterate meets the next linearisation), so one QP's cost bounds the
        # start's converged cost above; a start no better than that plan by then is not converged
        self.incumbent = ctrl._rank(res) if res.status in (Status.OPTIMAL, Status.MAX_ITERATIONS) and \
            res.solution is not None else None
        # the positions of this step's converged plans: a start whose iterate reaches one of them within the
        # convergence tolerance would repeat that plan's last iterations, so it stops there (``_iterate``)
        self.known = [ctrl.qp.flat_positions(res.solution)] if res.status is Status.OPTIMAL else []

    def weigh(self, r: SCPResult, start: str) -> None:
        """Take a start's run into account (joined or failed runs are not plans to weigh); ``start``: which kind of
        start it was (:attr:`StepInfo.chosen_start`)."""
        if r.joined or r.solution is None:
            return
        if r.status is Status.OPTIMAL:
            self.known.append(self.ctrl.qp.flat_positions(r.solution))
        if (rank := self.ctrl._rank(r)) < self.best_rank:
            self.best, self.best_rank, r.start = r, rank, start
            if self.incumbent is None or rank < self.incumbent:
                self.incumbent = rank  # the later starts are screened against it


def _better(a: tuple, b: tuple, hysteresis: float) -> bool:
    """Whether the plan of rank ``a`` replaces one of rank ``b`` (:meth:`SCPResult.rank`): a better class, a relaxed
    plan of clearly smaller chance violation, or the same class and a cost lower by more than the hysteresis."""
    if a[0] != b[0]:
        return a[0] < b[0]
    if a[0] == 1 and abs(a[1] - b[1]) > 1e-6 * (1.0 + abs(b[1])):
        return a[1] < b[1]
    return a[2] < b[2] - hysteresis * abs(b[2])


def _numbers(v: np.ndarray) -> str:
    """A short list of numbers for a message (4 significant digits; any magnitude, no overflow)."""
    return "[" + ", ".join(f"{float(x):.4g}" for x in v) + "]"


def _step_index(k) -> int:
    """The absolute step ``k``: a non-negative integer (moving obstacles are placed by it)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 0:
        raise ValidationError(f"k must be a non-negative integer (the absolute time step); got {k!r}")
    return int(k)


def _project(U, u: np.ndarray) -> np.ndarray:
    """The point of the input set nearest ``u`` (a box: clipping; a polytope: a small least-squares problem)."""
    from .sets import Box

    if isinstance(U, Box):
        return np.clip(u, U.lower, U.upper)
    from scipy.optimize import minimize

    fin = np.isfinite(U.h)
    H, h = U.H[fin], U.h[fin]
    res = minimize(lambda v: float((v - u) @ (v - u)), np.zeros_like(u), jac=lambda v: 2 * (v - u),
                   constraints=[{"type": "ineq", "fun": lambda v: h - H @ v, "jac": lambda v: -H}], method="SLSQP")
    return res.x


def move_scale(steps: np.ndarray, full_steps: int | None) -> np.ndarray | None:
    """Per flat position, the factor its move is taken times in the iterations' stop (:class:`Iterations`
    ``scp_tolerance_steps``): ``full_steps / j`` at a horizon step ``j`` beyond ``full_steps``, 1 before it, so that
    step ``j``'s points need only move less than ``scp_tolerance * j / full_steps``; ``None`` where every factor is 1
    (the plain test)."""
    if full_steps is None or steps.size == 0 or steps.max() <= full_steps:
        return None
    return full_steps / np.maximum(steps, full_steps).astype(float)
