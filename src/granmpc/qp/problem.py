"""``HorizonQP``: the sparse QP of one horizon (paper eq. (21)), built valid, owning its back-end.

The pattern of ``P`` and ``A`` is fixed at construction, where the rows that change later (the
initial set and the obstacle halfspaces) get valid numbers for ``x0 = 0`` and a linearisation
at the origin, so the back-end is set up once with a well-posed problem.  Afterwards
:meth:`HorizonQP.set_initial_state` hands the back-end the bounds of the initial rows and
:meth:`HorizonQP.linearise` the coefficients and upper bounds of the obstacle rows — nothing else.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .._jit import CSCGradientNorm, CSCQuadratic, CSCResidual, MovedRows
from ..errors import ValidationError
from ..horizon import Horizon, SegmentPlan
from ..settings import (
    BACKOFF,
    CONDENSED_LIMIT,
    DEFAULT_SOLVER,
    FIXED_ROWS_CONDENSED_LIMIT,
    RESIDUAL_TOLERANCE,
    RPI_EPSILON,
    SCREEN_TOLERANCE,
    ChanceObstacles,
    EnlargementCoordinates,
    RobustObstacles,
    SolverName,
    TubeSet,
    choice,
)
from ..solvers import SOLUTION_PRESENT, QPBackend, QPResult, QPStatus, make_backend
from .obstacles import ShiftTables
from .shift import row_shift
from .structure import QPStructure

__all__ = ["HorizonQP"]


class HorizonQP:
    """Sparse QP of a horizon with fixed pattern and its QP back-end.

    Parameters
    ----------
    horizon : Horizon
    obstacles : sequence of Obstacle
    tightening : dict {segment index: RobustTightening}, optional
        Tube sets of robust segments; computed with :func:`~granmpc.invariant.minimal_rpi` when absent.
    robust_obstacles : RobustObstacles
        ``"support"`` (default): robust obstacle halfspaces tightened by ``h_{CZ}(n)`` (exact for the
        halfspace); ``"enlarge"``: the paper's simplification — ellipses enlarged by ``max ||z||``
        over ``Z``, boxes by ``h_Z`` along each axis.
    enlargement_coordinates : EnlargementCoordinates
        What ``max ||z||`` measures in ``"enlarge"`` mode.
    chance_obstacles : ChanceObstacles
        ``"gradient"`` (default, the paper's eq. (20)): a stochastic obstacle row is the
        first-order cut of the obstacle's function ``g``, tightened by
        ``Phi^{-1}(p) sqrt(grad g^T Sigma grad g) / ||grad g||``; ``"tangent"``: the tangent halfspace
        at the obstacle, tightened along its unit normal.  For an ellipse the paper's form asks for
        a larger distance (measured in ``docs/guarantees.md``); for a box both are the same.
    epsilon : float
        Accuracy of the computed invariant sets.
    tube_set : TubeSet
        ``"auto"`` (default): the exact set where the initial constraint is small
        (:meth:`~granmpc.tightening.RobustTightening.compute`), else ``Z'``, the choice reported in
        ``tightening[j].choice``; ``"exact"``: ``Z`` is the outer epsilon-approximation of the minimal RPI set;
        ``"reduced"``: the certified invariant ``Z' ⊇ Z`` of :mod:`granmpc.reduced` (an invariant
        parallelotope behind a few exact Minkowski terms, or a scaled order-reduced zonotope), with far fewer
        generators to lift in the initial constraint (for large systems); every tightening then uses ``Z'``.
        Ignored for segments whose tightening is given.
    handover : bool
        Add, for every robust segment followed by a stochastic one, the soft hand-over rows
        (:func:`~granmpc.qp.assemble.handover_rows`): the detailed extension ``x̄_{Ns+1} = Phi x̄_Ns + B nu_Ns``
        admissible under the robust rows of step ``Ns + 1``, with one exactly penalised slack
        (:data:`~granmpc.settings.HANDOVER_PENALTY`).  Not in the paper's problem; default off.
    backoff : float
        Every inequality row except those of the initial set ``x0 - x_nom_0 in Z`` is tightened by
        this much more, so that a QP solution accurate to ``backoff`` still satisfies the
        constraints it stands for.  The initial set is exact: under an adversary the error reaches
        ``Z``'s boundary, and a backed-off ``Z`` would leave no feasible nominal start.
    solver : SolverName or QPBackend
        QP back-end by name (``"auto"``, the default: DAQP on the condensed QP when at most
        :data:`~granmpc.settings.CONDENSED_LIMIT` variables are left after the equality rows, or at most
        :data:`~granmpc.settings.FIXED_ROWS_CONDENSED_LIMIT` where no row is linearised (no obstacles), else PIQP;
        ``solver_settings`` are passed to it), or a back-end instance of the
        user's own (see :class:`~granmpc.solvers.base.QPBackend`), not set up yet.
    """

    def __init__(self, horizon: Horizon, obstacles=(), *, tightening=None,
                 robust_obstacles: RobustObstacles | str = RobustObstacles.SUPPORT,
                 enlargement_coordinates: EnlargementCoordinates | str = EnlargementCoordinates.STATE,
                 chance_obstacles: ChanceObstacles | str = ChanceObstacles.GRADIENT,
                 epsilon: float = RPI_EPSILON, backoff: float = BACKOFF,
                 solver: SolverName | str | QPBackend = DEFAULT_SOLVER,
                 solver_settings: dict | None = None, tube_set: TubeSet | str = TubeSet.AUTO,
                 handover: bool = False):
        mode = choice(RobustObstacles, robust_obstacles, "robust_obstacles")
        coords = choice(EnlargementCoordinates, enlargement_coordinates, "enlargement_coordinates")
        chance = choice(ChanceObstacles, chance_obstacles, "chance_obstacles")
        if not (backoff >= 0):
            raise ValidationError(f"backoff must be non-negative; got {backoff}")
        # the fixed data (set-up work, never written by a step), then this QP's per-step state
        st = self.structure = QPStructure(horizon, obstacles, tightening, mode, coords, chance, epsilon, backoff,
                                          tube_set, handover)
        for name in _FIXED:
            setattr(self, name, getattr(st, name))
        # the live numbers of the rows that change per step (the templates' copies) and the scratch they go through
        self.A, self.l, self.u = st.A.copy(), st.l.copy(), st.u.copy()
        self._obstacle_values = np.zeros(self._obstacle_ids.size)
        self._obstacle_upper = np.zeros(self._obstacle_row_ids.size)
        self._relinearised = (np.zeros(self._obstacle_ids.size), np.zeros(self._obstacle_row_ids.size))
        self._x0, self._excluded, self._rows_pending = None, None, False
        # the compiled kernels pay where the sequential-convex iterations solve several QPs a step; a QP without
        # obstacle rows is one convex QP a step, where loading numba (about 0.8 s, 100 MB) would not
        self.compiled_kernels = bool(self.obstacle_rows)
        self._residual = CSCResidual.of(self.A) if self.compiled_kernels else None
        self._objective = CSCQuadratic.of(self.P, self.q, self.cost_constant) if self.compiled_kernels else None
        # the second stop's test (solves_relinearised), compiled where the other kernels are
        self._gradient_columns = (np.setdiff1d(np.arange(self.n_variables), self._handover_cols)
                                  if self._handover_cols.size else None)
        self._gradient_norm = CSCGradientNorm.of(self.P, self.q, self._gradient_columns) if self.compiled_kernels \
            else None
        self._moved_rows = MovedRows.of(self._flat_row_starts, self._obstacle_row_ids, self._flat_cols.size) \
            if self.compiled_kernels else None
        # valid numbers for the rows that change per step: x0 = 0, obstacles linearised at the origin
        self._write_initial(np.zeros(horizon.segments[0].model.nx))
        self._write_obstacles([np.zeros(ob.cols.shape) for ob in self.obstacle_rows], 0)
        if isinstance(solver, QPBackend):
            if solver_settings:
                raise ValidationError("solver_settings apply to a back-end given by name; configure the given"
                                      " back-end instance itself")
            self.backend = solver
            self.backend.setup(self.P, self.q, self.A, self.l, self.u)
        else:
            self.backend = self._setup_backend(choice(SolverName, solver, "solver"), solver_settings or {})
        self._shift = self.layout.primal_shift()
        # the rows' one-stage shift, for a back-end that starts from the shifted working set (set-up work)
        self._row_shift = (row_shift(self.A, self.l, self.u, self._shift, self.obstacle_rows, self.initial_rows)
                           if self.backend.takes_shifted_duals else None)
        self._shifted = ShiftTables(self.obstacle_rows)
        # the back-end places the rows that change per step and per iteration now (set-up work, not a step's)
        self.backend.prepare(self._obstacle_ids, (self.initial_rows, self._obstacle_row_ids))

    @property
    def free_variables(self) -> int:
        """Variables left after the equality rows (the size of the condensed QP)."""
        return int(self.n_variables - np.count_nonzero(np.isfinite(self.l) & (self.l == self.u)))

    def _setup_backend(self, solver: SolverName, settings: dict) -> QPBackend:
        """The back-end by name, set up.  ``"auto"``: DAQP on the condensed QP when it has at most
        :data:`CONDENSED_LIMIT` variables (:data:`FIXED_ROWS_CONDENSED_LIMIT` when no row is ever linearised, so
        that DAQP only receives new bounds and keeps its factorised working set), else PIQP; and PIQP where DAQP
        refuses the condensed QP (a cost that is not positive definite on the free variables, e.g. an unweighted
        state of the initial nominal state)."""
        auto = solver is SolverName.AUTO
        limit = CONDENSED_LIMIT if self.obstacle_rows else FIXED_ROWS_CONDENSED_LIMIT
        small = self.free_variables <= limit
        name = (SolverName.DAQP if small else SolverName.PIQP) if auto else solver
        backend = make_backend(name, **settings)
        try:
            backend.setup(self.P, self.q, self.A, self.l, self.u)
        except ValidationError:
            if not (auto and name is SolverName.DAQP):
                raise
            backend = make_backend(SolverName.PIQP, **settings)
            backend.setup(self.P, self.q, self.A, self.l, self.u)
        return backend

    # ------------------------------------------------------------------ sizes
    @property
    def n_variables(self) -> int:
        """Number of decision variables."""
        return self.layout.n_variables

    @property
    def n_constraints(self) -> int:
        """Number of constraint rows."""
        return self.A.shape[0]

    @property
    def nnz(self) -> int:
        """Non-zeros of the constraint matrix and the cost Hessian."""
        return int(self.A.nnz + self.P.nnz)

    # ------------------------------------------------------------------ per-step updates
    def _write_initial(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.initial.bounds(x0)
        self.l[self.initial_rows] = lo
        self.u[self.initial_rows] = hi
        return lo, hi

    def _halfspaces(self, points: list[np.ndarray] | np.ndarray, k: int, values: np.ndarray,
                    upper: np.ndarray) -> None:
        """Every obstacle row linearised at ``points``: its coefficients into ``values`` (flat, as
        :attr:`obstacle_entry_ids`) and its upper bound into ``upper`` (in place)."""
        if self._fused is not None:  # all groups in one compiled pass
            self._fused(self.flatten(points).reshape(-1, self._fused.d), k, self.backoff, values, upper)
        else:
            if isinstance(points, np.ndarray):
                points = self.unflatten(points)
            for ob, p, vs, us in zip(self.obstacle_rows, points, self._value_slices, self._upper_slices):
                n, c = ob.halfspaces(p, k, self.backoff)
                values[vs] = n.ravel()
                upper[us] = c

    def _write_obstacles(self, points: list[np.ndarray] | np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        values, upper = self._obstacle_values, self._obstacle_upper  # written in place
        self._halfspaces(points, k, values, upper)
        self.A.data[self._obstacle_ids] = values
        self.u[self._obstacle_row_span] = upper
        return values, upper

    def set_initial_state(self, x0: np.ndarray) -> None:
        """Write the measured state into the bounds of the initial rows (and hand them to the back-end, also when
        it is the same state again: a fresh attempt of the side choice; a back-end that would change nothing
        may skip it)."""
        if self._x0 is not None and np.array_equal(x0, self._x0):
            if not self.backend.repeated_bounds_matter:  # the same bounds again would change nothing
                if self._rows_pending:
                    self._excluded = self.excluded_start()
                return
            lo, hi = self._initial_bounds
        else:
            lo, hi = self._initial_bounds = self._write_initial(x0)
            self._x0 = np.array(x0, dtype=float)  # a copy: the screen must not see later changes
            self._x0_screened = [self._x0[idx] for _, _, _, idx, _ in self._screen]  # the positions it reads
        self.backend.update_bounds(self.initial_rows, lower=lo, upper=hi)
        if self._rows_pending:  # the last linearisation was screened for the old state: judge it again
            self._excluded = self.excluded_start()

    def linearise(self, points: list[np.ndarray] | np.ndarray, k: int) -> bool:
        """Set every obstacle row to the supporting halfspace at ``points`` (one (N_j + 1, d) array per group,
        or all of them flat, see :meth:`flatten`).

        ``k`` is the absolute time step of the horizon start (moving obstacles).  Returns ``False``, and hands
        nothing to the back-end, when the linearisation is certainly infeasible (:meth:`excluded_start`).
        """
        self._write_obstacles(points, k)
        self._excluded = self.excluded_start()
        if self._excluded is not None:
            self._rows_pending = True  # written here, handed over only if a solve is asked for after all
            return False
        self._hand_rows()
        return True

    @property
    def obstacle_entry_ids(self) -> np.ndarray:
        """The places in ``A.data`` of every obstacle row's coefficients (what a linearisation changes)."""
        return self._obstacle_ids

    def write_rows(self, points: list[np.ndarray] | np.ndarray, k: int) -> None:
        """Write the obstacle rows linearised at ``points`` into the QP's own matrix and bounds without screening
        them or handing them to the back-end (the recovery phase reads them; the next solve hands them over)."""
        self._write_obstacles(points, k)
        self._excluded = None
        self._rows_pending = True

    def hand_rows(self) -> None:
        """Hand the back-end the rows :meth:`write_rows` wrote, if any are still pending (before a solve of its own that
        does not go through :meth:`solve`: the elastic QP on the back-end's soft rows)."""
        if self._rows_pending:
            self._hand_rows()

    def _hand_rows(self) -> None:
        if self._obstacle_values.size:
            self.backend.update_rows(self._obstacle_ids, self._obstacle_values, self._obstacle_row_ids,
                                     self._obstacle_upper)
        self._rows_pending = False

    @property
    def exclusion(self) -> str | None:
        """Why the last linearisation was ruled out without a solve (:meth:`excluded_start`), or ``None``."""
        return self._excluded

    def excluded_start(self) -> str | None:
        """Why the current obstacle rows leave no initial nominal state, or ``None``.

        A row at the horizon's first step constrains the initial nominal position: ``nᵀ C x̄0 <= c``, and the
        initial rows ask ``x0 - x̄0 ∈ Z`` (``x̄0 = x0`` for a stochastic first segment).  Its smallest value over
        those ``x̄0`` is ``nᵀ C x0 - h_{CZ}(n)``; above ``c`` (by more than
        :data:`~granmpc.settings.SCREEN_TOLERANCE`) no plan exists, whatever the other rows, and the QP need not
        be solved (a side-choice start that puts the present position on the far side of an obstacle).
        """
        if self._x0 is None:
            return None
        for (name, vs, us, _, support), p0 in zip(self._screen, self._x0_screened):
            n, c = self._obstacle_values[vs], self._obstacle_upper[us]
            lowest = float(n @ p0)
            if lowest <= c + SCREEN_TOLERANCE:  # the present position itself is admissible (the usual case)
                continue
            lowest -= float(support(n[None, :])[0]) if support is not None else 0.0
            if lowest > c + SCREEN_TOLERANCE:
                return (f"the row of obstacle {name!r} at the first step excludes every initial nominal state"
                        f" (by {lowest - c:.3g})")
        return None

    def solve(self, warm_start: np.ndarray | None = None) -> QPResult:
        """Solve with the current numbers, optionally from a primal guess.

        Never raises for a fault of the back-end: an exception, a non-finite solution or one that
        violates the rows by more than the back-off (+ :data:`~granmpc.settings.RESIDUAL_TOLERANCE`)
        comes back as a failed result (:attr:`QPStatus.ERROR`, :attr:`QPStatus.VIOLATED`) that says why.
        After a linearisation that :meth:`excluded_start` rules out the result is :attr:`QPStatus.INFEASIBLE`
        without asking the back-end.
        """
        if self._excluded is not None:  # certainly infeasible (see excluded_start): no solve
            return QPResult(np.full(self.n_variables, np.nan), np.zeros(0), QPStatus.INFEASIBLE, 0, float("nan"), 0.0,
                            message=f"not solved: {self._excluded}")
        if self._rows_pending:
            self._hand_rows()
        try:
            if warm_start is not None:
                self.backend.warm_start(warm_start)
            res = self.backend.solve()
        except Exception as exc:  # a back-end fault is a failed QP; KeyboardInterrupt still propagates
            return QPResult(np.full(self.n_variables, np.nan), np.zeros(0), QPStatus.ERROR, 0, float("nan"), 0.0,
                            message=f"back-end {self.backend.name} raised {type(exc).__name__}: {exc}")
        if res.status not in SOLUTION_PRESENT:
            return res
        if res.x.shape != (self.n_variables,) or not np.isfinite(res.x).all():
            res.status, res.message = QPStatus.ERROR, f"back-end {self.backend.name} returned a non-finite solution"
            return res
        res.residual = self.residual(res.x)
        if res.residual > self.backoff + RESIDUAL_TOLERANCE:
            res.status = QPStatus.VIOLATED
            res.message = (f"back-end {self.backend.name} returned a solution that violates its rows by"
                           f" {res.residual:.3g} (back-off {self.backoff:g})")
        return res

    # ------------------------------------------------------------------ reading solutions
    def positions(self, x: np.ndarray) -> list[np.ndarray]:
        """The linearisation points of every obstacle group in ``x``."""
        return [x[ob.cols] for ob in self.obstacle_rows]

    def flat_positions(self, x: np.ndarray) -> np.ndarray:
        """:meth:`positions` of ``x`` flat: every group's ``(N_j + 1, d)`` points raveled, one after the other."""
        return x[self._flat_cols]

    @property
    def position_steps(self) -> np.ndarray:
        """The horizon step (0 to N) of every entry of :meth:`flat_positions`."""
        return np.concatenate([np.repeat(ob.steps, ob.cols.shape[1]) for ob in self.obstacle_rows] or
                              [np.zeros(0, int)])

    def flatten(self, points: list[np.ndarray] | np.ndarray) -> np.ndarray:
        """Per-group points (a list) as one flat vector (as :meth:`flat_positions`); a flat vector as it is."""
        if isinstance(points, np.ndarray):
            return points
        return np.concatenate([np.asarray(p, dtype=float).ravel() for p in points]) if points else np.zeros(0)

    @property
    def flat_slices(self) -> list[slice]:
        """Where each group's points lie in a flat vector (:meth:`flatten`)."""
        return self._flat_slices

    def unflatten(self, flat: np.ndarray) -> list[np.ndarray]:
        """The per-group points of a flat vector (views)."""
        return [flat[s].reshape(ob.cols.shape) for ob, s in zip(self.obstacle_rows, self._flat_slices)]

    def shifted_positions(self, x: np.ndarray, shift: int) -> list[np.ndarray]:
        """Every group's positions ``shift`` steps later in the plan ``x`` (beyond its end: the last planned
        velocity held, see :class:`~granmpc.qp.obstacles.ShiftTables`)."""
        return self._shifted.points(x, shift)

    def shifted_flat_positions(self, x: np.ndarray, shift: int) -> np.ndarray:
        """:meth:`shifted_positions` flat (as :meth:`flatten` gives them)."""
        return self._shifted.flat_points(x, shift)

    def cold_positions(self, x0: np.ndarray, guess: dict | None = None) -> list[np.ndarray]:
        """Linearisation points without a previous plan: ``guess[coordinates]`` (a (k, d) trajectory over the
        horizon's steps) where given, else every predicted position at the measured one."""
        m0 = self.horizon.segments[0].model
        pts = []
        for ob in self.obstacle_rows:
            coords = ob.source.coordinates
            if guess is not None and coords in guess:
                traj = np.asarray(guess[coords], dtype=float)
                pts.append(traj[np.minimum(ob.steps, traj.shape[0] - 1)])
            elif set(coords) <= set(m0.state_names):
                pts.append(np.tile(x0[m0.state_index(coords)], (ob.steps.size, 1)))
            else:
                pts.append(np.zeros((ob.steps.size, len(coords))))
        return pts

    def shift(self, x: np.ndarray) -> np.ndarray:
        """``x`` with every segment's states and inputs moved one step earlier (primal warm start)."""
        return x[self._shift]

    def seed_shifted_duals(self, y: np.ndarray | None) -> None:
        """Hand the back-end, for its next solve, the multipliers ``y`` of the last plan's rows moved one stage on
        (:func:`~granmpc.qp.shift.row_shift`), where it takes them (:attr:`QPBackend.takes_shifted_duals`) and ``y``
        has one multiplier per row."""
        if self._row_shift is not None and y is not None and y.shape == (self.n_constraints,):
            self.backend.warm_start_duals(y[self._row_shift])

    def plan(self, x: np.ndarray, k: int) -> list[SegmentPlan]:
        """The nominal trajectory of every segment in ``x`` (a step at absolute time ``k``)."""
        return self.layout.plan(x, self.horizon, k)

    def nominal_start(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x_nom_0, nu_0)`` of ``x``."""
        return x[self.layout.x_cols[0][0]], x[self.layout.u_cols[0][0]]

    def residual(self, x: np.ndarray) -> float:
        """Largest violation of the current rows by ``x`` (0 when all hold)."""
        if self._residual is not None:
            return self._residual(x, self.l, self.u)
        Ax = self.A @ x
        return float(max(np.max(Ax - self.u, initial=0.0), np.max(self.l - Ax, initial=0.0)))

    def obstacles_unbound(self, x: np.ndarray, y: np.ndarray | None, slack: float, dual: float) -> bool:
        """Whether no obstacle row binds the solution ``x`` (multipliers ``y``) of the current rows: each has more
        than ``slack`` left and a multiplier of at most ``dual`` times the cost's gradient ``|P x + q|_inf`` (the
        scale of an active row's multiplier); ``x`` then also solves the QP without obstacle rows."""
        rows = self._obstacle_row_ids
        if rows.size == 0:
            return True
        if y is None or y.size != self.n_constraints:  # no multipliers to confirm it: do not claim it
            return False
        left = self.u[rows] - self._obstacle_products(x)
        if left.min() <= slack:
            return False
        return bool(np.abs(y[rows]).max() <= dual * self.gradient_norm(x))

    def gradient_norm(self, x: np.ndarray) -> float:
        """``|P x + q|_inf`` over the plan's own variables (the hand-over's slack, whose linear penalty would set the
        scale, left out): the scale of an active row's multiplier."""
        if self._gradient_norm is not None:
            return self._gradient_norm(x)
        g = self.P @ x + self.q
        return float(np.abs(g if self._gradient_columns is None else g[self._gradient_columns]).max(initial=0.0))

    def solves_relinearised(self, x: np.ndarray, y: np.ndarray | None, points: np.ndarray, k: int,
                            tolerance: float, dual: float, scale: np.ndarray | None = None) -> bool:
        """Whether ``x``, the solution (multipliers ``y``) of the rows linearised at the flat ``points``, also solves
        the QP linearised at points within ``tolerance`` of its own positions.

        That QP keeps the rows whose point moved by at most ``tolerance`` and re-linearises the others at ``x``'s
        positions.  ``x`` solves it where every re-linearised row (a) had a multiplier of at most ``dual`` times the
        cost's gradient (:meth:`gradient_norm`, the scale of an active row's multiplier), so that leaving it out moves
        ``x``'s stationarity by no more than that, and (b) holds at ``x`` as re-linearised: ``x`` then meets that
        QP's rows and, to that amount, its optimality conditions with the same multipliers (the new rows' zero), and
        the QP is convex.  The same conclusion as a further iteration that moves by at most ``tolerance`` (the
        sequential-convex stop), without solving it.  It also asks that every other row, re-linearised at ``x``'s
        position, hold there up to the back-off: a binding row linearised up to ``tolerance`` away keeps its cut, but
        the chance margin of its normal can differ there by a few 10⁻⁴ (:mod:`granmpc.qp.obstacles`), which a further
        iteration would mend.  ``scale``: each flat position's move is taken times it (the graded tolerance,
        :meth:`position_steps`)."""
        rows = self._obstacle_row_ids
        if rows.size == 0 or y is None or y.size != self.n_constraints:
            return False
        new = self.flat_positions(x)
        if self._moved_rows is not None:
            worst = self._moved_rows(new, points, y, tolerance, scale)
            moved = self._moved_rows.moved
        else:
            step = np.abs(new - points) if scale is None else np.abs(new - points) * scale
            moved = ~(np.maximum.reduceat(step, self._flat_row_starts) <= tolerance)  # (NaN: moved)
            worst = float(np.abs(y[rows[moved]]).max(initial=-1.0))  # (a NaN multiplier: NaN)
        if worst < 0.0:  # no point moved by more than the tolerance
            return True
        if not worst <= dual * self.gradient_norm(x):
            return False
        values, upper = self._relinearised  # scratch
        self._halfspaces(new, k, values, upper)
        products = np.add.reduceat(values * new, self._flat_row_starts) + self._row_extras(x, new)
        # (and every other row, linearised at x's own point, holds there up to its back-off: the plan meets the
        # obstacle constraints themselves, eq. (20) and (10) at its own points, as a plan that converged further; a
        # chance row near its fixed point asks slightly more, its back-off inside the fixed point's margin)
        return bool(np.all(products[moved] <= upper[moved]) and np.all(products <= upper + self.backoff))

    def _row_extras(self, x: np.ndarray, positions: np.ndarray) -> np.ndarray | float:
        """The obstacle rows' products with ``x`` outside their position entries (a hand-over row's slack);
        ``positions``: ``x``'s flat positions."""
        if self._obstacle_rows_linearised_only:
            return 0.0
        return self._obstacle_products(x) - np.add.reduceat(self._obstacle_values * positions, self._flat_row_starts)

    def _obstacle_products(self, x: np.ndarray) -> np.ndarray:
        """``(A x)`` of the obstacle rows: from their linearised entries alone where those are all their non-zeros."""
        if not self._obstacle_rows_linearised_only:
            return (self.A @ x)[self._obstacle_row_ids]
        entries = self.A.data[self._obstacle_ids] * x[self._obstacle_entry_cols]
        return np.bincount(self._obstacle_entry_rows, entries, minlength=self._obstacle_row_ids.size)

    def handover_slack(self, x: np.ndarray) -> float:
        """The largest slack of the hand-over rows in ``x`` (0 when it met them all, or has none)."""
        return float(np.max(x[self._handover_cols], initial=0.0)) if self._handover_cols.size else 0.0

    def handover_penalty(self, x: np.ndarray) -> float:
        """The hand-over slacks' part of :meth:`objective` at ``x`` (0 without a hand-over)."""
        if self._handover_cols.size == 0:
            return 0.0
        s = x[self._handover_cols]
        linear, quadratic = self._handover_weights
        return float(linear @ s + quadratic @ (s * s))

    def objective(self, x: np.ndarray) -> float:
        """Cost of eq. (21) at ``x`` (including the constant terms)."""
        if self._objective is not None:
            return self._objective(x)
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self.cost_constant)

    def matrices(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """Copies of ``(P, q, A, l, u)`` as they stand (for checks and other solvers)."""
        return self.P.copy(), self.q.copy(), self.A.copy(), self.l.copy(), self.u.copy()


#: the fixed data the QP reads by name (its structure's; the controller and the recovery phase read them too)
_FIXED = ("horizon", "obstacles", "chance_obstacles", "backoff", "tightening", "covariances", "initial", "layout",
          "P", "q", "cost_constant", "_handover_cols", "_handover_weights", "initial_rows", "obstacle_rows",
          "chance_bound_rows", "chance_bound_segments", "_obstacle_ids", "_obstacle_row_ids", "_obstacle_entry_cols",
          "_obstacle_entry_rows", "_obstacle_rows_linearised_only", "_obstacle_row_span", "_value_slices",
          "_upper_slices", "_fused", "_screen", "_flat_cols", "_flat_slices", "_flat_row_starts")
