"""The last resort: an evasive or braking input against the predicted obstacles when no plan is left.

When the QP of eq. ``modifiedocp`` fails and the last plan's robust part is used up (or no plan was
ever made), the controller cannot follow a plan any more.  Braking blindly to a standstill ignores
that a moving obstacle is still moving: a robot that stops in its path is run into.  The last
resort solves instead a small QP of its own, with a back-end instance of its own (so a faulty main
back-end cannot take it down):

* ``M`` steps (the first segment's length) of the measured model from the measured state, no tube;
* inputs in ``U`` (hard, so the applied input is admissible by construction);
* state rows of ``X`` and every obstacle's supporting halfspace at its predicted position (step
  ``k + i``), moved by the tube's position margin ``h_{CZ}(n)`` where the first segment is robust,
  as soft rows: a slack ``s >= 0`` with the cost ``w (s + s^2)``, so the problem always has a
  solution and violates as little as it must;
* the cost ``sum ||x_i - x_s||_Q^2 + ||u_i - u_s||_R^2`` to the steady state ``(x_s, u_s)`` nearest
  the measured state (brake where it is), with the first segment's weights;
* linearised at the braking trajectory, then re-linearised at its own solution (two more times).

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

__all__ = ["LastResort", "LastResortResult"]

#: weight of the slacks of the soft rows (linear and quadratic)
SLACK_WEIGHT = 1e4
#: re-linearisations of the obstacles at the last resort's own solution
RELINEARISATIONS = 2


@dataclass
class LastResortResult:
    input: np.ndarray | None  #: the first input (``None``: the QP failed)
    slack: float  #: largest slack of a soft row (0: every row kept)
    message: str


class LastResort:
    """The last-resort QP of a controller (set up per call: it runs only when everything else failed).

    Parameters
    ----------
    horizon : Horizon
        The controller's horizon: its first segment gives the model, ``U``, ``X``, the weights and ``M``.
    obstacles : sequence of (Obstacle, margin or None)
        The geometry the first segment linearises (the obstacle, or its given or enlarged robust
        geometry) and its position margin (a callable normals -> margins, e.g. ``h_{CZ}(n)``).
    rest_point : callable x -> (x_s, u_s)
    solver : SolverName
        Back-end of the last resort (a fresh instance per call).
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

    # ------------------------------------------------------------------ the problem
    def _columns(self):
        m, M = self.model, self.steps
        nx, nu = m.nx, m.nu
        x = np.arange((M + 1) * nx).reshape(M + 1, nx)
        u = x.size + np.arange(M * nu).reshape(M, nu)
        sx = u.size + x.size + np.arange(M * self.X.count).reshape(M, self.X.count)
        so = x.size + u.size + sx.size + np.arange(M * len(self.obstacles)).reshape(M, len(self.obstacles))
        return x, u, sx, so, x.size + u.size + sx.size + so.size

    def _cost(self, xc, uc, slack, n, xs, us):
        """``½ yᵀ P y + qᵀ y``: distance to the rest point, and ``w (s + s^2)`` on the slacks."""
        Q, R = self.cost.Q, self.cost.R
        T = _Triplets()
        q = np.zeros(n)
        for i in range(self.steps):
            T.block(xc[i + 1], xc[i + 1], 2 * Q)
            T.block(uc[i], uc[i], 2 * R)
            q[xc[i + 1]] = -2 * Q @ xs
            q[uc[i]] = -2 * R @ us
        T.block(slack, slack, 2 * SLACK_WEIGHT * np.eye(slack.size))
        q[slack] = SLACK_WEIGHT
        return T.matrix((n, n)), q

    def _assemble(self, x0, k, points, xs, us):
        m, M = self.model, self.steps
        xc, uc, sxc, soc, n = self._columns()
        slack = np.concatenate([sxc.ravel(), soc.ravel()]).astype(int)
        T, lo, hi, used = _Triplets(), [], [], [0]

        def rows(cols_values, count, lower, upper):
            at = used[0] + np.arange(count)
            used[0] += count
            for cols, vals in cols_values:
                T.block(at, np.asarray(cols), vals)
            lo.append(np.broadcast_to(lower, (count,)).astype(float))
            hi.append(np.broadcast_to(upper, (count,)).astype(float))

        rows([(xc[0], np.eye(m.nx))], m.nx, x0, x0)
        for i in range(M):
            rows([(xc[i + 1], np.eye(m.nx)), (xc[i], -m.A), (uc[i], -m.B)], m.nx, 0.0, 0.0)
            if self.U.count:
                rows([(uc[i], self.U.N)], self.U.count, self.U.lower, self.U.upper)
            if self.X.count:  # lower - s <= N x <= upper + s
                rows([(xc[i + 1], self.X.N), (sxc[i], -np.eye(self.X.count))], self.X.count, -np.inf, self.X.upper)
                rows([(xc[i + 1], self.X.N), (sxc[i], np.eye(self.X.count))], self.X.count, self.X.lower, np.inf)
            for j, (o, idx, margin) in enumerate(zip(self.obstacles, self.index, self.margins)):
                nrm, c = o.supporting_halfspaces(points[j][i + 1][None, :], np.array([k + i + 1]))
                c = c - (margin(nrm) if margin is not None else 0.0)
                rows([(xc[i + 1][idx], nrm), (soc[i, j:j + 1], -np.ones((1, 1)))], 1, -np.inf, c)
        if slack.size:
            rows([(slack, np.eye(slack.size))], slack.size, 0.0, np.inf)
        P, q = self._cost(xc, uc, slack, n, xs, us)
        lo, hi = np.concatenate(lo), np.concatenate(hi)
        return P, q, T.matrix((lo.size, n)), lo, hi, xc, uc, slack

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
        sol = None
        for _ in range(1 + RELINEARISATIONS):
            P, q, A, lo, hi, xc, uc, slack = self._assemble(x0, k, points, xs, us)
            try:
                backend = make_backend(self.solver)
                backend.setup(P, q, A, lo, hi)
                res = backend.solve()
            except Exception as exc:  # the last resort must not raise either
                return LastResortResult(None, np.inf, f"last-resort QP raised {type(exc).__name__}: {exc}")
            if res.status not in SOLUTION_PRESENT or not np.all(np.isfinite(res.x)):
                if sol is None:
                    return LastResortResult(None, np.inf, f"last-resort QP {res.status}")
                break
            sol = res.x
            points = [sol[xc][:, idx] for idx in self.index]
        worst = float(np.max(sol[slack], initial=0.0))
        return LastResortResult(sol[uc[0]], worst, f"last-resort QP: largest slack {worst:.3g}")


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
