"""The elastic QP of the recovery phase: the linearised and chance rows of a :class:`HorizonQP` made soft.

When a linearisation of the obstacle rows leaves the QP of eq. (21) without a solution (a
start on the wrong side of an obstacle, a plan whose stochastic tail runs through a gap that the robust
tightening closes once those steps become robust), the sequential-convex iterations have nothing to
continue from.  The recovery phase solves instead the same QP with an exact ℓ1 penalty on the rows that
come from linearising a non-convex or stochastic constraint, and re-linearises at its solution with a
growing penalty — the penalty convex–concave procedure of Lipp & Boyd (2016, *Variations and extension
of the convex–concave procedure*, Optim. Eng. 17, Algorithm 3.1) applied to the reverse-convex obstacle
rows, whose supporting halfspaces are the convex–concave procedure's linearisations:

* **hard** (as in the QP): the dynamics, the projections, the initial set ``x0 - x̄0 ∈ Z``, the
  tightened state, input and rate rows of the robust segments, the input rows of the stochastic ones;
* **robust obstacle rows** (eq. (10)): ``nᵀ y - s <= c``, ``s >= 0``, weight ``robust_weight · τ``
  per unit of position;
* **chance rows** (the stochastic segments' obstacle rows, eq. (16) with eq. (20), and their state rows,
  eq. (20)): ``nᵀ y - σ s <= c`` with ``σ = √(nᵀ Σ_k n)`` the row's standard deviation, so
  that ``s`` is the violation in standard deviations, weight ``τ``.

The weights order the priorities (hard rows, then robust obstacle rows, then chance rows, then cost) as far
as an exact penalty can: ``robust_weight`` is far above the chance rows' weight, which grows with ``τ`` until
it exceeds every multiplier of the QP (then a feasible linearisation gives a zero-slack solution: the
penalty is exact).  Any solution meets every hard row; one with zero robust slack meets every robust row,
so the tube's guarantee for the robust segments holds for it whatever its chance slacks.

Where the QP's own back-end solves soft rows itself (``QPBackend.takes_soft_rows``: DAQP, whose soft constraints
price a row's violation ``v`` by ``w v + ½ q v²`` in its dual active set, with no slack variable), the elastic QP
goes to it: per unit of violation ``v = c s`` (``c`` the slack's coefficient, 1 or ``σ``) the weight ``w / c`` and
the regularisation ``ε / c²`` of the slack form below — the same problem (``tests/test_recovery.py`` checks both
forms against an independent solve), at a fraction of the interior point's time (a fresh controller's first step
at N = 20 in about half the time: docs/performance.md).  Else it goes to a PIQP instance of its own (an interior
point method takes the LP-like penalty terms well and needs no positive definite Hessian), set up with the
controller (:meth:`ElasticQP.prepare`) and afterwards handed only the changed numbers; the slacks' ``s >= 0`` are
PIQP's own variable bounds, not rows (3–7 % of a fresh step's time at N = 20 to 160, the same iterations:
docs/rejected.md lists the KKT choices measured beside it).
The robust rows' weight per unit of position is
``robust_weight · τ / min(1, σ_min)`` with ``σ_min`` the
smallest chance row's standard deviation (at least :data:`ROBUST_SIGMA_FLOOR`), so that a robust row stays
``robust_weight`` times dearer than any chance row per unit of position.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtr, ndtri

from ..horizon import SegmentKind
from ..settings import RESIDUAL_TOLERANCE, SolverName
from ..solvers import SOLUTION_PRESENT, QPStatus, make_backend

__all__ = ["ElasticQP", "ElasticSolution", "SIGMA_FLOOR", "ROBUST_SIGMA_FLOOR", "SLACK_REGULARISATION"]

#: a chance row's standard deviation is taken at least this large (a row with no spread would make a violation free)
SIGMA_FLOOR = 1e-6
#: the robust rows' weight follows the smallest chance row's standard deviation down to this (beyond it the
#: weights would spoil the QP's conditioning)
ROBUST_SIGMA_FLOOR = 1e-3
#: quadratic weight on the slacks (keeps the elastic QP strictly convex in them)
SLACK_REGULARISATION = 1e-6


@dataclass
class ElasticSolution:
    """One solve of the elastic QP."""

    x: np.ndarray | None  #: the QP's variables (no slacks); ``None`` when the solve failed
    status: QPStatus
    iterations: int
    robust_violation: float  #: largest violation of a robust row (position units; <= backoff: every robust row holds)
    chance_violation: float  #: sum over chance rows of violation / sigma
    largest_chance_slack: float  #: the largest violation / sigma of one chance row
    implied_risk: float  #: the smallest per-row probability Phi(Phi^-1(p) - s / sigma) of a violated chance row
    message: str = ""

    def robust_feasible(self, backoff: float) -> bool:
        return self.x is not None and self.robust_violation <= backoff + RESIDUAL_TOLERANCE

    def feasible(self, backoff: float) -> bool:
        """Every row of the QP holds (each row as the QP's own solve checks it: up to the back-off)."""
        return self.robust_feasible(backoff) and self.chance_violation == 0.0


class ElasticQP:
    """The elastic form of a :class:`~granmpc.qp.HorizonQP` (see the module docstring).

    Parameters
    ----------
    qp : HorizonQP
        The QP whose rows it reads at every solve (its current linearisation and initial bounds).
    robust_weight : float
        Weight of a robust obstacle row's slack relative to a chance row's at the same ``τ``.
    """

    def __init__(self, qp, robust_weight: float = 1e3):
        self.qp = qp
        self.robust_weight = float(robust_weight)
        n, m = qp.n_variables, qp.n_constraints
        hz = qp.horizon
        robust_rows, chance_groups = [], []
        for g, ob in enumerate(qp.obstacle_rows):
            if ob.handover:  # soft already (the hand-over's own slack)
                continue
            if ob.kind is SegmentKind.ROBUST:
                robust_rows.append(ob.rows)
            else:
                chance_groups.append(g)
        self.robust_rows = np.concatenate(robust_rows or [np.zeros(0, int)]).astype(np.int64)
        # the chance obstacle rows: their sigma changes with the linearisation
        self._chance_groups = chance_groups
        self.chance_obstacle_rows = np.concatenate(
            [qp.obstacle_rows[g].rows for g in chance_groups] or [np.zeros(0, int)]).astype(np.int64)
        # the stochastic segments' state rows: fixed normals, fixed sigma (two-sided)
        fixed_rows, fixed_sigma = qp.chance_bound_rows
        self.chance_bound_rows = fixed_rows
        self._fixed_sigma = np.maximum(fixed_sigma, SIGMA_FLOOR)
        upper_rows = [self.robust_rows, self.chance_obstacle_rows,
                      fixed_rows[np.isfinite(qp.u[fixed_rows])]]
        lower_rows = fixed_rows[np.isfinite(qp.l[fixed_rows])]
        self._upper = np.concatenate(upper_rows)
        self._lower = lower_rows
        self._n_robust = self.robust_rows.size
        self._n_chance_ob = self.chance_obstacle_rows.size
        rows = np.concatenate([self._upper, self._lower])
        ns = rows.size
        self.n, self.m, self.ns = n, m, ns
        self._robust_slack = np.arange(ns) < self._n_robust  # the slacks of robust rows (the others: chance rows)
        self._slack_rows = rows
        self._sign = np.concatenate([-np.ones(self._upper.size), np.ones(self._lower.size)])
        # per chance slack (in the order of the slacks after the robust ones): Phi^-1(p) of its segment's risk
        obstacle_risk = [hz.segment_risk(ob.segment) for g in chance_groups for ob in [qp.obstacle_rows[g]]
                         for _ in ob.rows]
        fixed_risk = np.array([hz.segment_risk(j) for j in qp.chance_bound_segments], dtype=float)
        risks = np.concatenate([np.asarray(obstacle_risk, dtype=float), fixed_risk[np.isfinite(qp.u[fixed_rows])],
                                fixed_risk[np.isfinite(qp.l[fixed_rows])]])
        self._quantiles = ndtri(risks)
        self._hard = np.ones(m, dtype=bool)
        self._hard[rows] = False
        # the slack columns: one entry each, in its row (``s >= 0`` is a bound on the variable, PIQP's own box)
        self._indptr = np.concatenate([qp.A.indptr, qp.A.nnz + np.arange(1, ns + 1)])
        self._indices = np.concatenate([qp.A.indices, rows])
        self._P = sp.block_diag([qp.P, sp.identity(ns, format="csc") * SLACK_REGULARISATION], format="csc")
        self._backend = None
        #: the QP's own back-end solves the elastic QP on soft rows of its own (DAQP's soft constraints: the same
        #: penalties per unit of violation, no slack variables), else a PIQP instance of the elastic QP's own does
        self.native = qp.backend.takes_soft_rows and ns > 0
        self._soft_ready = False
        # what changes between solves: the obstacle rows' entries (their places in A.data, the same in the elastic
        # matrix: its slack columns come after the QP's) and the slacks' coefficients
        self._obstacle_ids = qp.obstacle_entry_ids
        self._changing = np.concatenate([self._obstacle_ids, qp.A.nnz + np.arange(ns)]).astype(np.int64)
        self._all_rows = np.arange(m)
        self._x_lower = np.concatenate([np.full(n, -np.inf), np.zeros(ns)])  # s >= 0; the QP's variables free

    # ------------------------------------------------------------------ the current sigmas
    def _sigmas(self) -> np.ndarray:
        """The standard deviation of every slack's row at the current linearisation (1 for robust rows)."""
        qp = self.qp
        parts = [np.ones(self._n_robust)]
        for g in self._chance_groups:
            ob = qp.obstacle_rows[g]
            normals = qp.A.data[ob.entry_ids]  # (k, d): the cut's unit normals
            cov = ob.margin.covariances
            parts.append(np.sqrt(np.maximum(np.einsum("ij,ijk,ik->i", normals, cov, normals), 0.0)))
        fixed = self._fixed_sigma
        up = np.isfinite(qp.u[self.chance_bound_rows])
        lo = np.isfinite(qp.l[self.chance_bound_rows])
        parts += [fixed[up], fixed[lo]]
        return np.maximum(np.concatenate(parts), SIGMA_FLOOR)

    def _setup(self, coef: np.ndarray, q: np.ndarray, l: np.ndarray, u: np.ndarray):
        data = np.concatenate([self.qp.A.data, coef])
        A = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.m, self.n + self.ns))
        backend = make_backend(SolverName.PIQP)
        backend.setup(self._P, q, A, l, u, x_lower=self._x_lower)
        self._backend = backend
        return backend

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The elastic QP's row bounds: the QP's rows as they are (``s >= 0`` bounds the slacks themselves)."""
        return self.qp.l, self.qp.u

    def prepare(self) -> None:
        """Set the back-end's soft rows (:attr:`native`) or the PIQP instance up now (at the controller's set-up), so
        that no step pays for it: the numbers are the QP's present ones and a unit penalty; every solve hands over its
        own."""
        if self.native:
            if not self._soft_ready:
                self.qp.backend.soft_rows(self._upper, self._lower)
                self._soft_ready = True
        elif self._backend is None and self.ns:
            self._setup(self._sign, np.concatenate([self.qp.q, np.ones(self.ns)]), *self._bounds())

    def _solve_soft(self, weight: np.ndarray, sigma: np.ndarray, restart: bool) -> ElasticSolution:
        """The elastic QP on the back-end's own soft rows: per unit of a row's violation ``v = c s`` (``c``: 1 for a
        robust row, ``σ`` for a chance row) the slack's weight ``w / c`` and its regularisation ``ε / c²`` — the same
        objective as the slack form's ``w s + ½ ε s²``."""
        qp, nu = self.qp, self._upper.size
        self.prepare()
        qp.hand_rows()
        c = np.where(self._robust_slack, 1.0, sigma)
        w, quad = weight / c, SLACK_REGULARISATION / (c * c)
        try:
            res = qp.backend.solve_soft(w[:nu], w[nu:], quad[:nu], quad[nu:], restart)
        except Exception as exc:  # a back-end fault is a failed solve
            return _raised(qp.backend.name, exc)
        return _unusable(res) or self.measure(res.x, res.status, res.iterations, sigma)

    def solve(self, tau: float, warm: np.ndarray | None = None) -> ElasticSolution:
        """Solve the elastic QP with the chance rows' weight ``tau`` at the QP's current rows and bounds (``warm``: the
        last solution of the same run; ``None`` at a run's first solve).

        The PIQP instance is set up at the first solve (unless :meth:`prepare` did) and afterwards handed only what
        changes: the obstacle rows'
        coefficients, the chance slacks' ``σ``, every row's bounds, the penalty.  On the back-end's soft rows
        (:attr:`native`) a run's first solve starts from the working set of the back-end's last optimum."""
        sigma = self._sigmas()
        coef = self._sign * np.where(self._robust_slack, 1.0, sigma)
        chance_sigma = sigma[self._n_robust:]
        scale = 1.0 / min(1.0, max(float(chance_sigma.min(initial=1.0)), ROBUST_SIGMA_FLOOR))
        weight = np.where(self._robust_slack, self.robust_weight * tau * scale, tau)
        if self.native:
            soft = self._solve_soft(weight, sigma, warm is None)
            if soft.x is not None:
                return soft
            # the soft rows gave no solution (an iteration limit, a fault): this solve goes to the slack form on PIQP
            fallback = self._solve_slack(coef, weight, warm, sigma)
            fallback.iterations += soft.iterations
            fallback.message = "; ".join(m for m in (f"after the soft rows ({soft.message})", fallback.message) if m)
            return fallback
        return self._solve_slack(coef, weight, warm, sigma)

    def _solve_slack(self, coef: np.ndarray, weight: np.ndarray, warm: np.ndarray | None,
                     sigma: np.ndarray) -> ElasticSolution:
        """The elastic QP in its slack form on the PIQP instance of its own (set up at its first use)."""
        qp, n, ns = self.qp, self.n, self.ns
        q = np.concatenate([qp.q, weight])
        l, u = self._bounds()
        try:
            if self._backend is None:
                backend = self._setup(coef, q, l, u)
            else:
                backend = self._backend
                backend.update_matrix(self._changing, np.concatenate([qp.A.data[self._obstacle_ids], coef]))
                backend.update_bounds(self._all_rows, lower=l, upper=u)
                backend.update_cost(q)
            if warm is not None:
                backend.warm_start(np.concatenate([warm, np.zeros(ns)]))
            res = backend.solve()
        except Exception as exc:  # a back-end fault is a failed solve; the next one sets up afresh
            self._backend = None
            return _raised("PIQP", exc)
        return _unusable(res) or self.measure(res.x[:n], res.status, res.iterations, sigma)

    def measure(self, x: np.ndarray, status: QPStatus = QPStatus.SOLVED, iterations: int = 0,
                sigma: np.ndarray | None = None) -> ElasticSolution:
        """How far ``x`` violates the QP's current rows: the hard rows (returned as ``robust_violation`` when larger
        than the robust rows' violation: either way the plan is not robust-feasible), the robust and the chance
        rows."""
        qp = self.qp
        sigma = self._sigmas() if sigma is None else sigma
        Ax = qp.A @ x
        over = np.maximum(Ax - qp.u, 0.0)
        under = np.maximum(qp.l - Ax, 0.0)
        hard = float(max(over[self._hard].max(initial=0.0), under[self._hard].max(initial=0.0)))
        robust = float(over[self.robust_rows].max(initial=0.0))
        viol = np.concatenate([over[self._upper], under[self._lower]])[self._n_robust:] / sigma[self._n_robust:]
        viol = np.where(viol * sigma[self._n_robust:] <= qp.backoff + RESIDUAL_TOLERANCE, 0.0, viol)
        violated = viol > 0
        implied = ndtr(self._quantiles[violated] - viol[violated])
        return ElasticSolution(x, status, iterations, max(hard, robust), float(viol.sum()),
                               float(viol.max(initial=0.0)), float(implied.min(initial=1.0)))


def _raised(who, exc: Exception) -> ElasticSolution:
    """The failed solve of a back-end that raised."""
    return ElasticSolution(None, QPStatus.ERROR, 0, np.inf, np.inf, np.inf, 0.0,
                           f"elastic QP: {who} raised {type(exc).__name__}: {exc}")


def _unusable(res) -> ElasticSolution | None:
    """The failed solve for a back-end result without a usable solution (none, or not finite), else ``None``."""
    if res.status in SOLUTION_PRESENT and np.isfinite(res.x).all():
        return None
    return ElasticSolution(None, res.status if res.status not in SOLUTION_PRESENT else QPStatus.ERROR,
                           res.iterations, np.inf, np.inf, np.inf, 0.0, f"elastic QP: {res.message}")
