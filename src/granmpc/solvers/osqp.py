"""OSQP back-end (ADMM, Stellato et al. 2020): one setup per controller, in-place numeric updates afterwards."""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..settings import SolverName
from .base import ChangeTracker, QPBackend, QPResult, QPStatus

__all__ = ["OSQPBackend", "DEFAULT_SETTINGS"]

#: Settings chosen for the robot problems (tight enough that plans satisfy the constraints to
#: ~1e-6 after polishing; see docs/performance.md for the measurement).
DEFAULT_SETTINGS = dict(eps_abs=1e-6, eps_rel=1e-6, max_iter=10000, polishing=True, warm_starting=True,
                        verbose=False, adaptive_rho=True)

_STATUS = {
    "solved": QPStatus.SOLVED,
    "solved inaccurate": QPStatus.SOLVED_INACCURATE,
    "primal infeasible": QPStatus.INFEASIBLE,
    "primal infeasible inaccurate": QPStatus.INFEASIBLE,
    "dual infeasible": QPStatus.ERROR,
    "dual infeasible inaccurate": QPStatus.ERROR,
    "maximum iterations reached": QPStatus.MAX_ITER,
}


class OSQPBackend(ChangeTracker, QPBackend):
    """OSQP with warm starts; its factorisation is updated in place, never set up again.

    OSQP's interface takes whole bound vectors; the matrix values are handed over whole as well
    (from this back-end's own copy), because OSQP re-scales from its stored, scaled matrix and a
    partial update would leave the other entries with the round-off of that round trip.
    """

    name = SolverName.OSQP

    def __init__(self, **settings):
        import osqp  # noqa: F401 - a dependency; imported here so that the registry stays light

        self.settings = {**DEFAULT_SETTINGS, **settings}

    def setup(self, P, q, A, l, u):
        import osqp

        self._solver = osqp.OSQP()
        self.P_size = P.shape[0]
        self._solver.setup(P=sp.triu(P, format="csc"), q=q, A=sp.csc_matrix(A), l=l, u=u, **self.settings)
        self.track(A, l, u)
        self._failed = False  #: the last solve failed: its iterates are no warm start for the next

    def warm_start(self, x):
        if self._failed:  # the duals of a failed solve are an infeasibility certificate, not a guess
            self._solver.warm_start(x=x, y=np.zeros(self.l.size))
            self._failed = False
        else:
            self._solver.warm_start(x=x)

    def reset(self) -> None:
        self._solver.warm_start(x=np.zeros(self.P_size), y=np.zeros(self.l.size))  # OSQP's first iterate
        self._failed = False

    def solve(self) -> QPResult:
        kw = {}
        if self.changed_l:
            kw["l"] = self.l
        if self.changed_u:
            kw["u"] = self.u
        if self.changed_A:
            kw["Ax"] = self.Ax
        if kw:
            self._solver.update(**kw)
        self.clear()
        if self._failed:  # start afresh after a failed solve (its iterates diverge along a certificate)
            self._solver.warm_start(x=np.zeros(self.P_size), y=np.zeros(self.l.size))
            self._failed = False
        t0 = time.perf_counter()
        res = self._solver.solve(raise_error=False)
        dt = time.perf_counter() - t0
        info = res.info
        name = str(info.status).lower()
        if "interrupted" in name:  # OSQP caught Ctrl-C: never report it as a failed QP
            raise KeyboardInterrupt("OSQP solve interrupted")
        status = _STATUS.get(name, QPStatus.ERROR)
        self._failed = status not in (QPStatus.SOLVED, QPStatus.SOLVED_INACCURATE)
        return QPResult(np.array(res.x), np.array(res.y), status, int(info.iter), float(info.obj_val), dt)
