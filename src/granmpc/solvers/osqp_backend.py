"""OSQP back-end: one setup per controller, in-place numeric updates afterwards."""

from __future__ import annotations

import time

import numpy as np
import osqp
import scipy.sparse as sp

from .base import QPBackend, QPResult, QPStatus

__all__ = ["OSQPBackend", "DEFAULT_SETTINGS"]

#: Settings chosen for the robot problems (tight enough that plans satisfy the constraints to
#: ~1e-6 after polishing; see docs/performance.md for the measurement).
DEFAULT_SETTINGS = dict(
    eps_abs=1e-6,
    eps_rel=1e-6,
    max_iter=10000,
    polishing=True,
    warm_starting=True,
    verbose=False,
    adaptive_rho=True,
)

_STATUS = {
    "solved": QPStatus.SOLVED,
    "solved inaccurate": QPStatus.SOLVED_INACCURATE,
    "primal infeasible": QPStatus.INFEASIBLE,
    "primal infeasible inaccurate": QPStatus.INFEASIBLE,
    "dual infeasible": QPStatus.ERROR,
    "dual infeasible inaccurate": QPStatus.ERROR,
    "maximum iterations reached": QPStatus.MAX_ITER,
}


class OSQPBackend(QPBackend):
    """OSQP (Stellato et al. 2020) with warm starts and in-place matrix updates."""

    name = "osqp"

    def __init__(self, **settings):
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._solver: osqp.OSQP | None = None

    def setup(self, P, q, A, l, u):
        self._solver = osqp.OSQP()
        self._solver.setup(P=sp.triu(P, format="csc"), q=q, A=sp.csc_matrix(A), l=l, u=u, **self.settings)

    def update(self, q=None, l=None, u=None, Ax=None):
        kw = {}
        if q is not None:
            kw["q"] = q
        if l is not None:
            kw["l"] = l
        if u is not None:
            kw["u"] = u
        if Ax is not None:
            kw["Ax"] = Ax
        self._solver.update(**kw)

    def warm_start(self, x=None, y=None):
        kw = {}
        if x is not None:
            kw["x"] = x
        if y is not None:
            kw["y"] = y
        if kw:
            self._solver.warm_start(**kw)

    def solve(self) -> QPResult:
        t0 = time.perf_counter()
        res = self._solver.solve(raise_error=False)
        dt = time.perf_counter() - t0
        info = res.info
        name = str(info.status).lower()
        if "interrupted" in name:  # OSQP caught Ctrl-C: never report it as a failed QP
            raise KeyboardInterrupt("OSQP solve interrupted")
        status = _STATUS.get(name, QPStatus.ERROR)
        return QPResult(np.array(res.x), np.array(res.y), status, int(info.iter), float(info.obj_val), dt)
