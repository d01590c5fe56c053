"""The last resort: an evasive or braking input against the predicted obstacles when no plan is left.

When the QP of eq. (21) fails and the last plan's robust part is used up (or no plan was
ever made), the controller cannot follow a plan any more.  Braking blindly to a standstill ignores
that a moving obstacle is still moving: a robot that stops in its path is run into.  The last
resort solves instead a small QP of its own, with a back-end instance of its own (so a faulty main
back-end cannot take it down):

* ``M`` steps (the first segment's length) of the measured model from the measured state, no tube;
* inputs in ``U`` (hard, so the applied input is admissible by construction);
* state rows of ``X`` and every obstacle's supporting halfspace at its predicted position (step
  ``k + i``), moved by the tube's position margin ``h_{CZ}(n)`` where the first segment is robust,
  as soft rows: a slack ``s >= 0`` with the cost ``w (s + s^2)``, so the problem always has a
  solution and violates as little as it must; the rows of ``X`` weigh 100 times more than the obstacles'
  (:data:`STATE_SLACK_WEIGHT`): a state bound is kept first;
* the cost ``sum ||x_i - x_s||_Q^2 + ||u_i - u_s||_R^2`` to the steady state ``(x_s, u_s)`` nearest
  the measured state (brake where it is), with the first segment's weights;
* linearised at the braking trajectory, then re-linearised at its own solution (two more times); a point that
  lies inside an obstacle is replaced by the measured position (the side the robot is on), so that no halfspace of
  the obstacle's far side pulls the robot through it.

The first input is applied.  This is a best effort without guarantee (no plan exists that the
tube argument covers); the step's :class:`~granmpc.controller.StepInfo` says how large the
largest slack was, i.e. whether the last resort expects to keep every constraint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .constraints import LinearRows
from .horizon import Horizon
from .settings import SolverName
from .solvers import SOLUTION_PRESENT, make_backend
from .solvers.piqp import kkt_choice

__all__ = ["LastResort", "LastResortResult"]

#: weight of the slacks of the soft rows (linear and quadratic)
SLACK_WEIGHT = 1e4
#: weight of the slacks of the state rows X: the most important soft rows (a bound of X is often a hard physical
#: limit, the ground under a quadrotor, the speed a motor can give), so X is kept before an obstacle's margin
STATE_SLACK_WEIGHT = 100 * SLACK_WEIGHT
#: re-linearisations of the obstacles at the last resort's own solution
RELINEARISATIONS = 2


@dataclass
class LastResortResult:
    input: np.ndarray | None  #: the first input (``None``: the QP failed)
    slack: float  #: largest slack of a soft row (0: every row kept)
    message: str


class LastResort:
    """The last-resort QP of a controller: its pattern (rows, Hessian, where the obstacle normals go) is built at the
    first call and kept, its numbers (the measured state, the obstacle rows, the cost's rest point) are written per
    call, each of its QPs is handed to a fresh back-end.

    Parameters
    ----------
    horizon : Horizon
        The controller's horizon: its first segment gives the model, ``U``, ``X``, the weights and ``M``.
    obstacles : sequence of (Obstacle, margin or None)
        The geometry the first segment linearises (the obstacle, or its given or enlarged robust
        geometry) and its position margin (a callable normals -> margins, e.g. ``h_{CZ}(n)``).
    rest_point : callable x -> (x_s, u_s)
    solver : SolverName
        Back-end of the last resort (a fresh instance per QP).
    """

    def __init__(self, horizon: Horizon, obstacles, rest_point, solver: SolverName | str = SolverName.PIQP):
        seg = horizon.segments[0]
        self.model, self.steps, self.cost = seg.model, seg.steps, seg.cost
        self.X = LinearRows.from_set(seg.state_set, seg.model.nx)
        self.U = LinearRows.from_set(seg.input_set, seg.model.nu)
        self.obstacles = [o for o, _ in obstacles]
        self.margins = [m for _, m in obstacles]
        self.index = [seg.model.state_index(o.coordinates) for o in self.obstacles]
        self.rest_point = rest_point
        self.solver = solver
        self._fixed: _Pattern | None = None  # the QP's pattern, built at the first call

    # ------------------------------------------------------------------ the problem
    def _columns(self):
        m, M = self.model, self.steps
        nx, nu = m.nx, m.nu
        x = np.arange((M + 1) * nx).reshape(M + 1, nx)
        u = x.size + np.arange(M * nu).reshape(M, nu)
        sx = u.size + x.size + np.arange(M * self.X.count).reshape(M, self.X.count)
        so = x.size + u.size + sx.size + np.arange(M * len(self.obstacles)).reshape(M, len(self.obstacles))
        return x, u, sx, so, x.size + u.size + sx.size + so.size

    def _hessian(self, xc, uc, slack, n) -> sp.csc_matrix:
        """``P`` of ``½ yᵀ P y + qᵀ y``: distance to the rest point, and ``w (s + s^2)`` on the slacks (``q`` per
        call, :meth:`_numbers`)."""
        Q, R = self.cost.Q, self.cost.R
        T = _Triplets()
        for i in range(self.steps):
            T.block(xc[i + 1], xc[i + 1], 2 * Q)
            T.block(uc[i], uc[i], 2 * R)
        T.block(slack, slack, 2 * np.diag(self._slack_weights(slack.size)))
        return T.matrix((n, n))

    def _slack_weights(self, count: int) -> np.ndarray:
        """The weight of each slack: the state rows' first (:data:`STATE_SLACK_WEIGHT`), then the obstacles'."""
        w = np.full(count, SLACK_WEIGHT)
        w[: self.steps * self.X.count] = STATE_SLACK_WEIGHT
        return w

    def _pattern(self) -> _Pattern:
        """The last resort's QP without its per-call numbers (built at the first call, kept): the matrix with
        placeholder obstacle normals, where those normals and the obstacle rows' bounds go, the fixed Hessian."""
        if self._fixed is not None:
            return self._fixed
        m, M = self.model, self.steps
        xc, uc, sxc, soc, n = self._columns()
        slack = np.concatenate([sxc.ravel(), soc.ravel()]).astype(int)
        T, lo, hi, used = _Triplets(), [], [], [0]
        ob_rows = np.zeros((M, len(self.obstacles)), dtype=int)

        def rows(cols_values, count, lower, upper):
            at = used[0] + np.arange(count)
            used[0] += count
            for cols, vals in cols_values:
                T.block(at, np.asarray(cols), vals)
            lo.append(np.broadcast_to(lower, (count,)).astype(float))
            hi.append(np.broadcast_to(upper, (count,)).astype(float))
            return at

        x0_rows = rows([(xc[0], np.eye(m.nx))], m.nx, 0.0, 0.0)
        for i in range(M):
            rows([(xc[i + 1], np.eye(m.nx)), (xc[i], -m.A), (uc[i], -m.B)], m.nx, 0.0, 0.0)
            if self.U.count:
                rows([(uc[i], self.U.N)], self.U.count, self.U.lower, self.U.upper)
            if self.X.count:  # lower - s <= N x <= upper + s
                rows([(xc[i + 1], self.X.N), (sxc[i], -np.eye(self.X.count))], self.X.count, -np.inf, self.X.upper)
                rows([(xc[i + 1], self.X.N), (sxc[i], np.eye(self.X.count))], self.X.count, self.X.lower, np.inf)
            for j, idx in enumerate(self.index):  # n^T p - s <= c (the normal written per call)
                ob_rows[i, j] = rows([(xc[i + 1][idx], np.ones((1, idx.size))), (soc[i, j:j + 1], -np.ones((1, 1)))],
                                     1, -np.inf, 0.0)[0]
        if slack.size:
            rows([(slack, np.eye(slack.size))], slack.size, 0.0, np.inf)
        A = T.matrix((used[0], n))
        A.sort_indices()
        # where each obstacle row's normal lies in A.data: (steps, obstacles, d) entry positions
        ob_ids = [[[_entry(A, ob_rows[i, j], c) for c in xc[i + 1][idx]] for j, idx in enumerate(self.index)]
                  for i in range(M)]
        P = self._hessian(xc, uc, slack, n)
        per_obstacle = [np.array([ob_ids[i][j] for i in range(M)], dtype=int) for j in range(len(self.index))]
        lo, hi = np.concatenate(lo), np.concatenate(hi)
        # PIQP's KKT solver chosen once for the pattern (the choice costs about a millisecond of sparse products)
        choice = kkt_choice(P, A, lo, hi) if self.solver in (SolverName.PIQP, SolverName.AUTO) else None
        settings = {} if choice is None else {"kkt_solver": choice}
        self._fixed = _Pattern(A, lo, hi, P, xc, uc, slack, x0_rows, ob_rows, per_obstacle, settings)
        return self._fixed

    def _numbers(self, pat: _Pattern, x0, k, points, xs, us):
        """``(A.data, lower, upper, q)`` of one call: the measured state, the obstacle rows at ``points`` (every
        step's halfspace of an obstacle in one call), the cost towards the rest point."""
        data, lo, hi = pat.A.data.copy(), pat.lower.copy(), pat.upper.copy()
        lo[pat.x0_rows] = x0
        hi[pat.x0_rows] = x0
        steps = k + 1 + np.arange(self.steps)
        for j, (o, margin) in enumerate(zip(self.obstacles, self.margins)):
            at = points[j][1:].copy()
            # a point inside the obstacle (a braking path through it, or a solution that broke a soft row) gives the
            # halfspace of its far side, which would pull the robot through: linearise there at the measured
            # position instead, the side the robot is on
            inside = o.distance_function(at, steps) < 0
            at[inside] = x0[self.index[j]]
            nrm, c = o.supporting_halfspaces(at, steps)
            data[pat.ob_ids[j]] = nrm
            hi[pat.ob_rows[:, j]] = c - (margin(nrm) if margin is not None else 0.0)
        q = np.zeros(pat.P.shape[0])
        q[pat.xc[1:]] = -2 * self.cost.Q @ xs
        q[pat.uc] = -2 * self.cost.R @ us
        q[pat.slack] = self._slack_weights(pat.slack.size)
        return data, lo, hi, q

    def _braking(self, x0, xs, us) -> np.ndarray:
        """States of the braking trajectory ``u = u_s - K (x - x_s)`` (the first linearisation points only)."""
        m = self.model
        out = [x0]
        for _ in range(self.steps):
            x = out[-1]
            u = us - m.gain @ (x - xs)
            out.append(m.A @ x + m.B @ u)
        return np.array(out)

    # ------------------------------------------------------------------ solving
    def solve(self, x0: np.ndarray, k: int) -> LastResortResult:
        """The first input of the last-resort QP at the measured ``x0``, absolute step ``k``."""
        xs, us = self.rest_point(x0)
        traj = self._braking(x0, xs, us)
        points = [traj[:, idx] for idx in self.index]
        pat, sol = self._pattern(), None
        for _ in range(1 + RELINEARISATIONS):
            data, lo, hi, q = self._numbers(pat, x0, k, points, xs, us)
            try:
                # a fresh back-end per QP (PIQP's update of the re-linearised rows keeps the first QP's scaling, and
                # its solutions then differ by up to 3e-5 on this badly scaled problem; the two set-ups more cost
                # about 1 ms per call, measured)
                backend = make_backend(self.solver, **pat.settings)
                A = sp.csc_matrix((data, pat.A.indices.copy(), pat.A.indptr.copy()), shape=pat.A.shape)
                backend.setup(pat.P.copy(), q, A, lo, hi)  # (copies: a back-end may tidy its matrices in place)
                res = backend.solve()
            except Exception as exc:  # the last resort must not raise either
                return LastResortResult(None, np.inf, f"last-resort QP raised {type(exc).__name__}: {exc}")
            if res.status not in SOLUTION_PRESENT or not np.all(np.isfinite(res.x)):
                if sol is None:
                    return LastResortResult(None, np.inf, f"last-resort QP {res.status}")
                break
            sol = res.x
            points = [sol[pat.xc][:, idx] for idx in self.index]
        worst = float(np.max(sol[pat.slack], initial=0.0))
        return LastResortResult(sol[pat.uc[0]], worst, f"last-resort QP: largest slack {worst:.3g}")


@dataclass
class _Pattern:
    """What every call of the last resort shares (see :meth:`LastResort._pattern`)."""

    A: sp.csc_matrix  #: the constraint matrix, obstacle normals as placeholders (sorted indices)
    lower: np.ndarray
    upper: np.ndarray
    P: sp.csc_matrix
    xc: np.ndarray
    uc: np.ndarray
    slack: np.ndarray
    x0_rows: np.ndarray
    ob_rows: np.ndarray  #: (steps, obstacles) the row of each obstacle's halfspace
    ob_ids: list  #: per obstacle, (steps, d) positions of its normals in ``A.data``
    settings: dict  #: the back-end's settings for every QP of the pattern


def _entry(A: sp.csc_matrix, row: int, col: int) -> int:
    """The position of entry ``(row, col)`` in ``A.data`` (CSC, sorted indices)."""
    start, stop = A.indptr[col], A.indptr[col + 1]
    pos = start + int(np.searchsorted(A.indices[start:stop], row))
    if pos >= stop or A.indices[pos] != row:
        raise ValueError(f"no entry ({row}, {col}) in the pattern")  # pragma: no cover - built with it
    return pos


class _Triplets:
    """A sparse matrix collected block by block (dense blocks at given rows and columns; zeros left out)."""

    def __init__(self):
        self.rows, self.cols, self.values = [], [], []

    def block(self, rows: np.ndarray, cols: np.ndarray, values) -> None:
        v = np.asarray(values, dtype=float)
        if v.shape != (rows.size, cols.size):
            v = np.broadcast_to(v, (rows.size, cols.size))
        r, c = np.nonzero(v)
        self.rows.append(rows[r])
        self.cols.append(cols[c])
        self.values.append(v[r, c])

    def matrix(self, shape) -> sp.csc_matrix:
        cat = (lambda parts: np.concatenate(parts)) if self.rows else (lambda parts: np.zeros(0))
        return sp.csc_matrix((cat(self.values), (cat(self.rows).astype(int), cat(self.cols).astype(int))), shape=shape)
