"""PIQP back-end (sparse proximal interior point, Schwan et al. 2023), set up once, updated in place.

Rows with ``l = u`` at set-up become the equality block ``A x = b`` (dynamics, projections, the
initial condition); all other rows the two-sided block ``h_l <= G x <= h_u``.  The sparsity
patterns are fixed, so a sequential-convex iteration only writes new numbers into ``G`` and the
bounds, and PIQP re-uses its symbolic factorisation.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import ValidationError
from .base import QPBackend, QPResult, QPStatus

__all__ = ["PIQPBackend"]

#: eps 1e-6 (absolute and relative) like the OSQP default; the constraint back-off covers it.
#: Re-using the Ruiz preconditioner across the in-place updates saved ~10 % of the step time
#: (docs/performance.md).
DEFAULT_SETTINGS = dict(eps_abs=1e-6, eps_rel=1e-6, verbose=False, preconditioner_reuse_on_update=True)


class PIQPBackend(QPBackend):
    """PIQP sparse solver; see the module docstring."""

    name = "piqp"

    def __init__(self, **settings):
        try:
            import piqp  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ValidationError("solver 'piqp' needs the extra: pip install 'granmpc[piqp]'") from exc
        self.settings = {**DEFAULT_SETTINGS, **settings}

    def setup(self, P, q, A, l, u):
        import piqp

        A = sp.csc_matrix(A)
        l = np.asarray(l, dtype=float)
        u = np.asarray(u, dtype=float)
        self.eq = np.isfinite(l) & (l == u)
        self._ieq, self._iin = np.flatnonzero(self.eq), np.flatnonzero(~self.eq)  # row indices, once
        # index maps from A.data into the data of the row blocks (patterns are fixed)
        ids = sp.csc_matrix((np.arange(A.nnz, dtype=float) + 1.0, A.indices, A.indptr), shape=A.shape)
        Ae, Ge = ids[self.eq].tocsc(), ids[~self.eq].tocsc()
        Ae.sort_indices()
        Ge.sort_indices()
        self._emap = Ae.data.astype(np.int64) - 1
        self._gmap = Ge.data.astype(np.int64) - 1
        self._Ae = sp.csc_matrix((A.data[self._emap], Ae.indices, Ae.indptr), shape=Ae.shape)
        self._G = sp.csc_matrix((A.data[self._gmap], Ge.indices, Ge.indptr), shape=Ge.shape)
        self.solver = piqp.SparseSolver()
        for k, v in self.settings.items():
            setattr(self.solver.settings, k, v)
        self.solver.setup(sp.triu(sp.csc_matrix(P), format="csc"), np.asarray(q, dtype=float), self._Ae,
                          l[self._ieq], self._G, l[self._iin], u[self._iin])
        self.n_rows = A.shape[0]

    def update(self, q=None, l=None, u=None, Ax=None):
        kw = {}
        if q is not None:
            kw["c"] = np.asarray(q, dtype=float)
        if l is not None:
            l = np.asarray(l, dtype=float)
            kw["b"] = l[self._ieq]
            kw["h_l"] = l[self._iin]
        if u is not None:
            kw["h_u"] = np.asarray(u, dtype=float)[self._iin]
        if Ax is not None:
            np.take(Ax, self._gmap, out=self._G.data)  # same pattern: only the numbers change
            kw["G"] = self._G
        if kw:
            self.solver.update(**kw)

    def solve(self) -> QPResult:
        import piqp

        t0 = time.perf_counter()
        status = self.solver.solve()
        dt = time.perf_counter() - t0
        res = self.solver.result
        if status == piqp.PIQP_SOLVED:
            st = QPStatus.SOLVED
        elif status == piqp.PIQP_PRIMAL_INFEASIBLE:
            st = QPStatus.INFEASIBLE
        elif status == piqp.PIQP_MAX_ITER_REACHED:
            st = QPStatus.MAX_ITER
        else:
            st = QPStatus.ERROR
        y = np.zeros(self.n_rows)
        y[self._ieq] = np.asarray(res.y)
        if hasattr(res, "z_u") and hasattr(res, "z_l"):
            y[self._iin] = np.asarray(res.z_u) - np.asarray(res.z_l)
        return QPResult(np.array(res.x), y, st, int(res.info.iter), float(res.info.primal_obj), dt)
