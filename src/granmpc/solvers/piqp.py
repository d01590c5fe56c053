"""PIQP back-end (sparse proximal interior point, Schwan et al. 2023), set up once, updated in place.

Rows with ``l = u`` at set-up become the equality block ``A x = b`` (dynamics, projections, the
initial condition); all other rows the two-sided block ``h_l <= G x <= h_u``.  The sparsity
patterns are fixed, so a sequential-convex iteration writes the changed numbers into ``G`` and the
bounds in place, and PIQP re-uses its symbolic factorisation.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from ..errors import ValidationError
from ..settings import SolverName
from .base import QPBackend, QPResult, QPStatus

__all__ = ["PIQPBackend", "DEFAULT_SETTINGS", "CONDENSED_KKT_FILL", "SPARSE_KKT_SOLVERS", "kkt_choice"]

#: eps 1e-6 (absolute and relative) like the OSQP default; the constraint back-off covers it.
#: Re-using the Ruiz preconditioner across the in-place updates saved ~10 % of the step time
#: (docs/performance.md).  ``kkt_solver`` (a name of ``piqp.KKTSolver``) is chosen per QP unless given: see
#: :data:`CONDENSED_KKT_FILL`.
DEFAULT_SETTINGS = dict(eps_abs=1e-6, eps_rel=1e-6, verbose=False, preconditioner_reuse_on_update=True)

#: PIQP solves the KKT system with both row blocks eliminated (``sparse_ldlt_cond``: the matrix ``P + AᵀA + GᵀG``
#: plus diagonals) when that matrix has at most this fraction of the non-zeros of the full KKT matrix, else the full
#: one (``sparse_ldlt``).  Measured (``python benchmarks/piqp_kkt.py``, docs/performance.md): the robot's QPs have
#: 0.34-0.47 and step 4-10 % faster eliminated; the chain's with the reduced tube set 0.84 / 1.17 (4 / 12 states)
#: and 11-13 % slower, with the exact one (the lifted generators of Z all coupled through ``x0 - x̄0 = G ξ``)
#: 12.8 / 21.5 and 64 / 167× slower.
CONDENSED_KKT_FILL = 0.6
#: the KKT solvers of ``piqp.KKTSolver`` that PIQP's sparse interface accepts
SPARSE_KKT_SOLVERS = ("sparse_ldlt", "sparse_ldlt_eq_cond", "sparse_ldlt_ineq_cond", "sparse_ldlt_cond",
                      "sparse_multistage")


class PIQPBackend(QPBackend):
    """PIQP sparse solver; see the module docstring."""

    name = SolverName.PIQP
    relinearised_stop = True  # an interior point: each QP starts afresh, and its multipliers are accurate

    def __init__(self, **settings):
        try:
            import piqp  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ValidationError("solver 'piqp' needs the package: pip install piqp") from exc
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self._given = set(settings)

    def setup(self, P, q, A, l, u, x_lower=None, x_upper=None):
        """As :meth:`QPBackend.setup`; ``x_lower``, ``x_upper``: bounds on the variables themselves (PIQP's own box,
        cheaper than rows of ``A``; ``None``: unbounded)."""
        import piqp

        A = sp.csc_matrix(A)
        l, u = np.asarray(l, dtype=float), np.asarray(u, dtype=float)
        eq = np.isfinite(l) & (l == u)
        n_rows = A.shape[0]
        # where each row lives: in the equality block (>= 0) or the inequality block (< 0: -1 - index)
        self._slot = np.empty(n_rows, dtype=np.int64)
        self._slot[eq] = np.arange(int(eq.sum()))
        self._slot[~eq] = -1 - np.arange(int((~eq).sum()))
        self._ieq, self._iin = np.flatnonzero(eq), np.flatnonzero(~eq)
        # index maps from A.data into the data of the row blocks (patterns are fixed)
        ids = sp.csc_matrix((np.arange(A.nnz, dtype=float) + 1.0, A.indices, A.indptr), shape=A.shape)
        Ae, Ge = ids[eq].tocsc(), ids[~eq].tocsc()
        Ae.sort_indices()
        Ge.sort_indices()
        emap, gmap = Ae.data.astype(np.int64) - 1, Ge.data.astype(np.int64) - 1
        self._in_G = np.full(A.nnz, -1, dtype=np.int64)  # position in G.data of each A entry (-1: in A_eq)
        self._in_G[gmap] = np.arange(gmap.size)
        self._Ae = sp.csc_matrix((A.data[emap], Ae.indices, Ae.indptr), shape=Ae.shape)
        self._G = sp.csc_matrix((A.data[gmap], Ge.indices, Ge.indptr), shape=Ge.shape)
        self._b, self._hl, self._hu = l[self._ieq].copy(), l[self._iin].copy(), u[self._iin].copy()
        self._changed: set[str] = set()
        self._splits: dict = {}  # id(rows) -> (rows, split), for the row arrays the QP hands over every step
        self._positions: dict = {}  # id(ids) -> (ids, positions in G.data)
        self.solver = piqp.SparseSolver()
        settings = {**self.settings}
        if "kkt_solver" not in settings and _can_choose(piqp):
            settings["kkt_solver"] = _fill_choice(P, self._Ae, self._G)
        for k, v in settings.items():
            if k == "kkt_solver" and isinstance(v, str):
                v = _kkt_solver(piqp, v, given=k in self._given)
                if v is None:  # (an older PIQP without it: its own default)
                    continue
            setattr(self.solver.settings, k, v)
        box = {} if x_lower is None and x_upper is None else {
            "x_l": np.full(A.shape[1], -np.inf) if x_lower is None else np.asarray(x_lower, dtype=float),
            "x_u": np.full(A.shape[1], np.inf) if x_upper is None else np.asarray(x_upper, dtype=float)}
        self.solver.setup(sp.triu(sp.csc_matrix(P), format="csc"), np.asarray(q, dtype=float), self._Ae,
                          self._b, self._G, self._hl, self._hu, **box)
        self.n_rows = n_rows

    def _split(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where the given rows live: (positions among ``rows`` and slots) in the equality and inequality blocks.

        The QP hands over the same row arrays at every step, so the split is computed once per array.
        """
        hit = self._splits.get(id(rows))
        if hit is not None and hit[0] is rows:
            return hit[1]
        slot = self._slot[rows]
        e, g = np.flatnonzero(slot >= 0), np.flatnonzero(slot < 0)
        split = (e, slot[e], g, -1 - slot[g])
        self._splits[id(rows)] = (rows, split)
        return split

    def update_bounds(self, rows, lower=None, upper=None):
        e, be, g, bg = self._split(rows)
        if lower is not None:
            lower = lower if np.ndim(lower) else np.full(len(rows), lower)
            if e.size:
                self._b[be] = lower[e]
                self._changed.add("b")
            if g.size:
                self._hl[bg] = lower[g]
                self._changed.add("h_l")
        if upper is not None and g.size:
            self._hu[bg] = (upper if np.ndim(upper) else np.full(len(rows), upper))[g]
            self._changed.add("h_u")

    def update_matrix(self, ids, values):
        hit = self._positions.get(id(ids))
        if hit is not None and hit[0] is ids:
            pos = hit[1]
        else:
            pos = self._in_G[ids]
            if np.any(pos < 0):
                raise ValidationError("PIQP back-end: only inequality rows may change their coefficients")
            self._positions[id(ids)] = (ids, pos)
        self._G.data[pos] = values
        self._changed.add("G")

    def update_cost(self, q: np.ndarray) -> None:
        """A new linear cost term ``q`` (the recovery phase's growing penalty)."""
        self._c = np.asarray(q, dtype=float)
        self._changed.add("c")

    def solve(self) -> QPResult:
        import piqp

        if self._changed:
            data = {"b": self._b, "h_l": self._hl, "h_u": self._hu, "G": self._G, "c": getattr(self, "_c", None)}
            self.solver.update(**{k: data[k] for k in ("c", "b", "h_l", "h_u", "G") if k in self._changed})
            self._changed.clear()
        t0 = time.perf_counter()
        status = self.solver.solve()
        dt = time.perf_counter() - t0
        res = self.solver.result
        st = {piqp.PIQP_SOLVED: QPStatus.SOLVED, piqp.PIQP_PRIMAL_INFEASIBLE: QPStatus.INFEASIBLE,
              piqp.PIQP_MAX_ITER_REACHED: QPStatus.MAX_ITER}.get(status, QPStatus.ERROR)
        y = np.zeros(self.n_rows)
        y[self._ieq] = np.asarray(res.y)
        if hasattr(res, "z_u") and hasattr(res, "z_l"):
            y[self._iin] = np.asarray(res.z_u) - np.asarray(res.z_l)
        return QPResult(np.array(res.x), y, st, int(res.info.iter), float(res.info.primal_obj), dt)


def _kkt_solver(piqp, name: str, given: bool):
    """``piqp.KKTSolver.<name>`` where it is one the sparse interface accepts; else an error if the user asked for
    it, or ``None`` (this PIQP keeps its own default)."""
    have = _sparse_kkt_solvers(piqp)
    if name in have:
        return piqp.KKTSolver.__members__[name]
    if given:
        raise ValidationError(f"solver_settings['kkt_solver']: PIQP {getattr(piqp, '__version__', '?')} has no"
                              f" sparse KKT solver {name!r}; it has {list(have)}")
    return None


def _sparse_kkt_solvers(piqp) -> tuple[str, ...]:
    members = getattr(getattr(piqp, "KKTSolver", None), "__members__", {})
    return tuple(n for n in SPARSE_KKT_SOLVERS if n in members)


def _can_choose(piqp) -> bool:
    """Whether this PIQP has both systems the fill choice picks from."""
    return {"sparse_ldlt", "sparse_ldlt_cond"} <= set(_sparse_kkt_solvers(piqp))


def _pattern(M) -> sp.csc_matrix:
    """The sparsity pattern of ``M`` as ones (structural zeros, e.g. obstacle coefficients not yet written, count)."""
    M = sp.csc_matrix(M)
    return sp.csc_matrix((np.ones(M.nnz), M.indices.copy(), M.indptr.copy()), shape=M.shape)


def kkt_choice(P, A, l, u) -> str | None:
    """The KKT solver PIQP gets for the QP ``(P, A, l, u)`` (as handed to :meth:`PIQPBackend.setup`) unless one is
    given: see :data:`CONDENSED_KKT_FILL`; ``None`` where the installed PIQP has not both (it keeps its default).  A
    caller that sets up QPs of one pattern again and again computes it once and passes it as ``kkt_solver``."""
    import piqp

    if not _can_choose(piqp):
        return None
    A = sp.csc_matrix(A)
    l, u = np.asarray(l, dtype=float), np.asarray(u, dtype=float)
    eq = np.isfinite(l) & (l == u)
    return _fill_choice(P, A[eq], A[~eq])


def _fill_choice(P, Ae, G) -> str:
    """``"sparse_ldlt_cond"`` when ``P + AᵀA + GᵀG`` (upper triangle, diagonal included) has at most
    :data:`CONDENSED_KKT_FILL` times the non-zeros of the full KKT matrix's upper triangle, else ``"sparse_ldlt"``."""
    P, Ae, G = (_pattern(M) for M in (P, Ae, G))
    n = P.shape[0]
    eliminated = sp.triu(P + Ae.T @ Ae + G.T @ G + sp.eye(n), format="csc").nnz
    full = sp.triu(P + sp.eye(n)).nnz + Ae.nnz + G.nnz + Ae.shape[0] + G.shape[0]
    return "sparse_ldlt_cond" if eliminated <= CONDENSED_KKT_FILL * full else "sparse_ldlt"
