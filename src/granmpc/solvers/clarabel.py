"""Clarabel back-end (interior point, Goulart & Chen 2024): an independent check; re-solves from scratch."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import ValidationError
from ..settings import SolverName
from .base import ChangeTracker, QPBackend, QPResult, QPStatus

__all__ = ["ClarabelBackend"]


class ClarabelBackend(ChangeTracker, QPBackend):
    """Clarabel; rows with ``l = u`` become equalities.  Extra ``granmpc[clarabel]``."""

    name = SolverName.CLARABEL
    relinearised_stop = True  # an interior point: each QP starts afresh, and its multipliers are accurate

    def __init__(self, **settings):
        try:
            import clarabel  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ValidationError("solver 'clarabel' needs the extra: pip install 'granmpc[clarabel]'") from exc
        self.settings = {"verbose": False, **settings}

    def setup(self, P, q, A, l, u):
        self.P = sp.triu(sp.csc_matrix(P), format="csc")
        self.q = np.array(q, dtype=float)
        self.A = sp.csc_matrix(A).copy()
        self.track(self.A, l, u)

    def solve(self) -> QPResult:
        import clarabel

        self.A.data[:] = self.Ax
        self.clear()
        t0 = time.perf_counter()
        eq = np.isclose(self.l, self.u) & np.isfinite(self.l)
        up = ~eq & np.isfinite(self.u)
        lo = ~eq & np.isfinite(self.l)
        A = sp.vstack([self.A[eq], self.A[up], -self.A[lo]], format="csc")
        b = np.concatenate([self.u[eq], self.u[up], -self.l[lo]])
        cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + lo.sum()))]
        settings = clarabel.DefaultSettings()
        for k, v in self.settings.items():
            setattr(settings, k, v)
        sol = clarabel.DefaultSolver(self.P, self.q, A, b, cones, settings).solve()
        dt = time.perf_counter() - t0
        status = str(sol.status)
        st = QPStatus.SOLVED if status == "Solved" else (
            QPStatus.SOLVED_INACCURATE if "Almost" in status else
            QPStatus.INFEASIBLE if "Infeasible" in status else QPStatus.ERROR)
        y = np.zeros(self.A.shape[0])
        z = np.array(sol.z)
        ne, nu_ = int(eq.sum()), int(up.sum())
        y[eq] = z[:ne]
        y[up] += z[ne:ne + nu_]
        y[lo] -= z[ne + nu_:]
        return QPResult(np.array(sol.x), y, st, int(sol.iterations), float(sol.obj_val), dt)
