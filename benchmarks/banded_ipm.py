#!/usr/bin/env python3
"""A banded interior point against PIQP on the QPs of single-start closed loops (measured, not taken).

    python benchmarks/banded_ipm.py [--cases granularity:80,single_rmpc:80,granularity:160,single_rmpc:160]
                                    [--refine 0|1] [--form kkt|eliminated] [--delta D] [--sigma S] [--s0 S0]
                                    [--z0 Z0] [--eps E] [--gap G] [--parts]

The route to a step linear in the horizon that a Riccati recursion takes, reached from the QP as it is: the KKT
matrix ``[[P + Gᵀ W G + σ I, Aᵀ], [A, −δ I]]`` (``A x = b`` the rows with ``l = u``, ``G`` the others, ``W`` the
interior point's diagonal weights) is quasi-definite (Vanderbei 1995), so its LDLᵀ factor needs no pivoting; in a
reverse Cuthill–McKee order of its rows (set-up work) the factor stays in the rows' envelope (Jennings' method),
``O(N)`` in the horizon with no stage reformulation (the rate rows, the hand-over and the tube's rows stay as they
are).  Each solve runs Mehrotra's predictor-corrector, compiled with numba, with one step of iterative refinement
per solve of the KKT system (``--refine 0``: none); where it does not reach its tolerance the QP goes to PIQP.
``--form eliminated`` factorises the primal block alone, ``H + σI + GᵀWG + AᵀA/δ`` (the equality rows' multipliers
eliminated, as PIQP's ``sparse_ldlt_cond``; ``δ = --delta``, the refinement then corrects toward ``δ = 0``);
``--s0``, ``--z0``: the starting slacks' floor and multipliers; ``--eps``, ``--gap``: the stopping tolerances;
``--parts``: instead, the compiled kernels' own times (assembly, factor, a solve with it, the residuals, a Newton
direction, a product with ``G``) on one QP per case.

For each case (method : N) a 40-step single-start closed loop on PIQP (disturbance seed 0) records every QP the
controller's own back-end is handed (not the recovery's elastic QPs); each is then set up on both back-ends and
solved, and timed three times interleaved (the fastest of three each).  Prints per case the QPs, how many the banded
interior point handed to PIQP, the KKT matrix's bandwidth and envelope, the objectives' largest relative difference,
the iterations per QP and the median time per QP and per iteration of each.  Run from the project root
(``pip install -e '.[test]'``: numba).
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.sparse as sp
from numba import njit
from scipy.sparse.csgraph import reverse_cuthill_mckee
from threadpoolctl import threadpool_limits

from granmpc.errors import ValidationError
from granmpc.solvers.base import QPBackend, QPResult, QPStatus
from granmpc.solvers.piqp import PIQPBackend

#: the largest half-bandwidth of the KKT matrix the banded interior point takes
BANDED_BANDWIDTH = 64


#: integer results of :func:`ipm`
SOLVED, MAX_ITER, FAILED = 0, 1, 2


@njit(cache=True, nogil=True)
def csr_mv(indptr, indices, data, x, out):
    """``out = M x`` for ``M`` in CSR form."""
    for i in range(indptr.size - 1):
        s = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            s += data[p] * x[indices[p]]
        out[i] = s


@njit(cache=True, nogil=True)
def csr_tmv_add(indptr, indices, data, y, out):
    """``out += Mᵀ y`` for ``M`` in CSR form."""
    for i in range(indptr.size - 1):
        yi = y[i]
        if yi != 0.0:
            for p in range(indptr[i], indptr[i + 1]):
                out[indices[p]] += data[p] * yi


@njit(cache=True, nogil=True)
def assemble(flat, base, w, gdata, pair_row, pair_a, pair_b, pair_t):
    """The KKT matrix's envelope: the fixed entries ``base`` plus ``Σ_i w_i g_i g_iᵀ`` (each pair of non-zeros
    ``(a, b)`` of a row ``i`` of ``G`` adds into the envelope's position ``pair_t``)."""
    flat[:] = base
    for t in range(pair_row.size):
        flat[pair_t[t]] += w[pair_row[t]] * gdata[pair_a[t]] * gdata[pair_b[t]]


@njit(cache=True, nogil=True)
def factor(env, rp, first, sign, floor):
    """LDLᵀ of the envelope in place (row by row, Jennings' envelope method: the fill stays in each row's span
    ``first[i] .. i``); a pivot of the wrong sign or smaller than ``floor`` is replaced by ``sign · floor``
    (dynamic regularisation, corrected by the refinement).  Returns how many were."""
    n, replaced = first.size, 0
    for i in range(n):
        fi, ri = first[i], rp[i] - first[i]  # env[ri + j] is the entry (i, j)
        for j in range(fi, i):
            fj, rj = first[j], rp[j] - first[j]
            s = env[ri + j]
            for k in range(max(fi, fj), j):
                s -= env[ri + k] * env[rj + k]
            env[ri + j] = s  # (l_ij d_j for now)
        d = env[ri + i]
        for j in range(fi, i):
            lij = env[ri + j] / env[rp[j] - first[j] + j]
            d -= lij * env[ri + j]
            env[ri + j] = lij
        if sign[i] * d < floor:
            d = sign[i] * floor
            replaced += 1
        env[ri + i] = d
    return replaced


@njit(cache=True, nogil=True)
def band_solve(env, rp, first, r):
    """Solve ``L D Lᵀ v = r`` in place (``r`` in the envelope's order)."""
    n = r.size
    for i in range(n):
        ri, s = rp[i] - first[i], r[i]
        for k in range(first[i], i):
            s -= env[ri + k] * r[k]
        r[i] = s
    for i in range(n):
        r[i] /= env[rp[i] - first[i] + i]
    for i in range(n - 1, -1, -1):
        ri, v = rp[i] - first[i], r[i]
        for k in range(first[i], i):
            r[k] -= env[ri + k] * v


@njit(cache=True, nogil=True)
def kkt_apply(Q, E, G, w, dx, dy, ox, oy, gx):
    """``(ox, oy) = K₀ (dx, dy)`` with the unregularised KKT matrix ``[[H + Gᵀ W G, Aᵀ], [A, 0]]``."""
    csr_mv(Q[0], Q[1], Q[2], dx, ox)
    csr_mv(G[0], G[1], G[2], dx, gx)
    for i in range(gx.size):
        gx[i] *= w[i]
    csr_tmv_add(G[0], G[1], G[2], gx, ox)
    csr_tmv_add(E[0], E[1], E[2], dy, ox)
    csr_mv(E[0], E[1], E[2], dx, oy)


@njit(cache=True, nogil=True)
def kkt_solve(band, perm, Q, E, G, w, rx, ry, dx, dy, work, opt):
    """``(dx, dy)`` from the factor, with ``opt[0]`` steps of iterative refinement on the unregularised matrix; a
    factor of the primal block alone (``perm.size == rx.size``) is of ``H + σI + GᵀWG + AᵀA/δ`` (``δ = opt[1]``)."""
    n, nk, me, refine = rx.size, perm.size, ry.size, int(opt[0])
    r, ox, oy, gx = work[0][:nk], work[1][:n], work[2][:me], work[3][: G[0].size - 1]
    cx, cy = work[10][:n], work[11][:me]
    for it in range(1 + refine):
        for i in range(n):
            cx[i] = rx[i] if it == 0 else rx[i] - ox[i]
        for i in range(me):
            cy[i] = ry[i] if it == 0 else ry[i] - oy[i]
        if nk == n:
            for i in range(me):
                oy[i] = cy[i] / opt[1]
            csr_tmv_add(E[0], E[1], E[2], oy, cx)
        for i in range(nk):
            j = perm[i]
            r[i] = cx[j] if j < n else cy[j - n]
        band_solve(band[0], band[1], band[2], r)
        if nk == n:
            for i in range(n):
                cx[perm[i]] = r[i]
            csr_mv(E[0], E[1], E[2], cx, oy)
            for i in range(n):
                dx[i] = cx[i] if it == 0 else dx[i] + cx[i]
            for i in range(me):
                d = (oy[i] - cy[i]) / opt[1]
                dy[i] = d if it == 0 else dy[i] + d
        else:
            for i in range(nk):
                j = perm[i]
                if j < n:
                    dx[j] = r[i] if it == 0 else dx[j] + r[i]
                else:
                    dy[j - n] = r[i] if it == 0 else dy[j - n] + r[i]
        if it < refine:
            kkt_apply(Q, E, G, w, dx, dy, ox, oy, gx)


@njit(cache=True, nogil=True)
def residuals(Q, E, G, q, b, hl, hu, fl, fu, x, y, sl, zl, su, zu, rd, re, rl, ru, gx):
    """The residuals of the optimality conditions; returns ``(primal, dual, mean complementarity)`` (inf-norms)."""
    csr_mv(Q[0], Q[1], Q[2], x, rd)
    for i in range(rd.size):
        rd[i] += q[i]
    csr_tmv_add(E[0], E[1], E[2], y, rd)
    csr_mv(E[0], E[1], E[2], x, re)
    primal, gap, m = 0.0, 0.0, 0.0
    for i in range(re.size):
        re[i] -= b[i]
        primal = max(primal, abs(re[i]))
    csr_mv(G[0], G[1], G[2], x, gx)
    for i in range(gx.size):
        ru[i] = fu[i] * (gx[i] + su[i] - hu[i])
        rl[i] = fl[i] * (hl[i] - gx[i] + sl[i])
        primal = max(primal, abs(ru[i]), abs(rl[i]))
        gap += fu[i] * su[i] * zu[i] + fl[i] * sl[i] * zl[i]
        m += fu[i] + fl[i]
        gx[i] = zu[i] - zl[i]
    csr_tmv_add(G[0], G[1], G[2], gx, rd)
    dual = 0.0
    for i in range(rd.size):
        dual = max(dual, abs(rd[i]))
    return primal, dual, gap / max(m, 1.0)


@njit(cache=True, nogil=True)
def direction(band, perm, Q, E, G, w, rd, re, rl, ru, rcl, rcu, fl, fu, sl, zl, su, zu, dx, dy, dsl, dzl, dsu,
              dzu, work, opt):
    """The Newton direction for the complementarity right-hand sides ``rcl``, ``rcu``; returns the largest step
    that keeps every slack and multiplier non-negative (``inf`` where none limits it)."""
    v, rx, ry = work[4][: G[0].size - 1], work[5][: rd.size], work[6][: re.size]
    for i in range(v.size):  # (minus the right-hand side's part of the multipliers, through Gᵀ)
        v[i] = (fl[i] * (zl[i] * rl[i] - rcl[i]) / sl[i]) - (fu[i] * (zu[i] * ru[i] - rcu[i]) / su[i])
    for i in range(rx.size):
        rx[i] = -rd[i]
    csr_tmv_add(G[0], G[1], G[2], v, rx)
    for i in range(ry.size):
        ry[i] = -re[i]
    kkt_solve(band, perm, Q, E, G, w, rx, ry, dx, dy, work, opt)
    gdx = work[7][: v.size]
    csr_mv(G[0], G[1], G[2], dx, gdx)
    alpha = np.inf
    for i in range(gdx.size):
        dsu[i] = fu[i] * (-ru[i] - gdx[i])
        dzu[i] = fu[i] * (-rcu[i] - zu[i] * dsu[i]) / su[i]
        dsl[i] = fl[i] * (-rl[i] + gdx[i])
        dzl[i] = fl[i] * (-rcl[i] - zl[i] * dsl[i]) / sl[i]
        for s, ds in ((su[i], dsu[i]), (zu[i], dzu[i]), (sl[i], dsl[i]), (zl[i], dzl[i])):
            if ds < 0.0:
                alpha = min(alpha, -s / ds)
    return alpha


@njit(cache=True, nogil=True)
def start(band, perm, sign, base, pairs, Q, E, G, q, b, hl, hu, fl, fu, x, y, sl, zl, su, zu, w, work, opt):
    """The starting point: ``x`` minimises the cost plus ``½ Σ (g_i x − bound)²`` over both finite bounds of every
    row, subject to ``A x = b``; the slacks are its distances to the bounds, raised to at least ``opt[2]``; the
    multipliers ``opt[3]``."""
    n = x.size
    rx, gx = work[5][:n], work[7][: hl.size]
    for i in range(hl.size):
        w[i] = fu[i] + fl[i]
        gx[i] = fu[i] * hu[i] + fl[i] * hl[i]
    for i in range(n):
        rx[i] = -q[i]
    csr_tmv_add(G[0], G[1], G[2], gx, rx)
    assemble(band[0], base, w, G[2], pairs[0], pairs[1], pairs[2], pairs[3])
    factor(band[0], band[1], band[2], sign, 1e-10)
    kkt_solve(band, perm, Q, E, G, w, rx, b, x, y, work, opt)
    csr_mv(G[0], G[1], G[2], x, gx)
    for i in range(hl.size):
        su[i] = max(hu[i] - gx[i], opt[2]) if fu[i] > 0 else 1.0
        sl[i] = max(gx[i] - hl[i], opt[2]) if fl[i] > 0 else 1.0
        zu[i], zl[i] = fu[i] * opt[3], fl[i] * opt[3]
    for i in range(y.size):
        y[i] = 0.0


@njit(cache=True, nogil=True)
def ipm(band, perm, sign, base, pairs, Q, E, G, q, b, hl, hu, fl, fu, tol, max_iter, x, y, z, work, state):
    """Mehrotra's predictor-corrector on the QP ``min ½ xᵀ H x + qᵀ x, A x = b, hl <= G x <= hu`` (``fl``, ``fu``:
    1 where the bound is finite, the bound 0 where it is not); stops where the primal and dual residuals (inf-norm)
    and the mean complementarity are at most ``tol``; returns ``(status, iterations)``, ``z = z_u − z_l`` the rows'
    multipliers."""
    sl, zl, su, zu, w, rd, re, rl, ru, rcl, rcu, dsl, dzl, dsu, dzu, gx = state
    dx, dy = work[8][: x.size], work[9][: y.size]
    opt = tol[3:]
    start(band, perm, sign, base, pairs, Q, E, G, q, b, hl, hu, fl, fu, x, y, sl, zl, su, zu, w, work, opt)
    for it in range(max_iter + 1):
        primal, dual, mu = residuals(Q, E, G, q, b, hl, hu, fl, fu, x, y, sl, zl, su, zu, rd, re, rl, ru, gx)
        if not (np.isfinite(primal) and np.isfinite(dual) and np.isfinite(mu)):
            return FAILED, it
        if primal <= tol[0] and dual <= tol[1] and mu <= tol[2]:
            for i in range(z.size):
                z[i] = zu[i] - zl[i]
            return SOLVED, it
        if it == max_iter:
            break
        for i in range(w.size):
            w[i] = fu[i] * zu[i] / su[i] + fl[i] * zl[i] / sl[i]
        assemble(band[0], base, w, G[2], pairs[0], pairs[1], pairs[2], pairs[3])
        factor(band[0], band[1], band[2], sign, 1e-12)
        step(band, perm, Q, E, G, w, mu, fl, fu, x, y, state, dx, dy, work, opt)
    return MAX_ITER, max_iter


@njit(cache=True, nogil=True)
def step(band, perm, Q, E, G, w, mu, fl, fu, x, y, state, dx, dy, work, opt):
    """One predictor-corrector step from the current residuals (in ``state``)."""
    sl, zl, su, zu, w_, rd, re, rl, ru, rcl, rcu, dsl, dzl, dsu, dzu, gx = state
    m = 0.0
    for i in range(sl.size):
        rcu[i], rcl[i] = fu[i] * su[i] * zu[i], fl[i] * sl[i] * zl[i]
        m += fu[i] + fl[i]
    a = min(1.0, direction(band, perm, Q, E, G, w, rd, re, rl, ru, rcl, rcu, fl, fu, sl, zl, su, zu, dx, dy, dsl,
                           dzl, dsu, dzu, work, opt))
    mu_aff = 0.0
    for i in range(sl.size):
        mu_aff += (fu[i] * (su[i] + a * dsu[i]) * (zu[i] + a * dzu[i])
                   + fl[i] * (sl[i] + a * dsl[i]) * (zl[i] + a * dzl[i]))
    sigma = min(1.0, (mu_aff / max(m, 1.0) / mu) ** 3) if mu > 0 else 0.0
    for i in range(sl.size):
        rcu[i] = fu[i] * (su[i] * zu[i] + dsu[i] * dzu[i] - sigma * mu)
        rcl[i] = fl[i] * (sl[i] * zl[i] + dsl[i] * dzl[i] - sigma * mu)
    a = direction(band, perm, Q, E, G, w, rd, re, rl, ru, rcl, rcu, fl, fu, sl, zl, su, zu, dx, dy, dsl, dzl,
                  dsu, dzu, work, opt)
    a = min(1.0, 0.99 * a)
    for i in range(x.size):
        x[i] += a * dx[i]
    for i in range(y.size):
        y[i] += a * dy[i]
    for i in range(sl.size):
        su[i] += a * dsu[i]
        zu[i] += a * dzu[i]
        sl[i] += a * dsl[i]
        zl[i] += a * dzl[i]
        su[i], zu[i] = (su[i], zu[i]) if fu[i] > 0 else (1.0, 0.0)
        sl[i], zl[i] = (sl[i], zl[i]) if fl[i] > 0 else (1.0, 0.0)


#: ``form``: ``"kkt"`` (the quasi-definite matrix) or ``"eliminated"`` (the primal block with ``AᵀA/δ``);
#: ``s0``, ``z0``: the starting slacks' floor and the starting multipliers; ``eps_primal``, ``eps_dual``: the
#: residuals' inf-norms (absolute, relative to 1 + the largest bound or linear cost entry); ``eps_gap``: the mean
#: complementarity; ``sigma``, ``delta``: the static regularisation of the primal and dual blocks; ``max_iter``:
#: interior-point iterations before the QP goes to PIQP; ``refine``: steps of iterative refinement per solve of the
#: KKT system (0 or 1)
DEFAULT_SETTINGS = dict(eps_primal=1e-9, eps_dual=1e-9, eps_gap=1e-10, sigma=1e-10, delta=1e-10, max_iter=40,
                        refine=1, form="kkt", s0=1.0, z0=1.0)


def _pattern(M) -> sp.csr_matrix:
    M = sp.csr_matrix(M)
    return sp.csr_matrix((np.ones(M.nnz), M.indices, M.indptr), shape=M.shape)


def _kkt_pattern(P, Ae, G) -> sp.csr_matrix:
    """The pattern of the KKT matrix ``[[P + GᵀG + I, Aeᵀ], [Ae, I]]`` (structural zeros count)."""
    n, me = P.shape[0], Ae.shape[0]
    P, Ae, G = _pattern(P), _pattern(Ae), _pattern(G)
    top = P + P.T + G.T @ G + sp.eye(n)
    return sp.bmat([[top, Ae.T], [Ae, sp.eye(me)]], format="csr")


def _order(K) -> tuple[np.ndarray, int]:
    """A reverse Cuthill–McKee order of ``K`` and the half-bandwidth in it."""
    perm = reverse_cuthill_mckee(sp.csr_matrix(K), symmetric_mode=True).astype(np.int64)
    iperm = np.empty_like(perm)
    iperm[perm] = np.arange(perm.size)
    C = K.tocoo()
    bw = int(np.max(np.abs(iperm[C.row] - iperm[C.col]))) if C.nnz else 0
    return perm, bw


class BandedBackend(QPBackend):  # noqa: B024 - set up like the library's back-ends
    """The banded interior point; see the module docstring."""

    name = "banded"
    relinearised_stop = True  # an interior point: each QP starts afresh, and its multipliers are accurate
    repeated_bounds_matter = False

    def __init__(self, **settings):
        unknown = set(settings) - set(DEFAULT_SETTINGS)
        if unknown:
            raise ValidationError(f"solver_settings: the banded back-end has no setting {sorted(unknown)}; it has"
                                  f" {sorted(DEFAULT_SETTINGS)}")
        self.settings = {**DEFAULT_SETTINGS, **settings}
        self.fallbacks = 0
        self._piqp = None

    def setup(self, P, q, A, l, u):
        self._K = sys.modules[__name__]
        A = sp.csc_matrix(A)
        self._A, self._q = A.copy(), np.array(q, dtype=float)
        self._l, self._u = np.array(l, dtype=float), np.array(u, dtype=float)
        self._P = sp.csc_matrix(P)
        eq = np.isfinite(self._l) & (self._l == self._u)
        self._ieq, self._iin = np.flatnonzero(eq), np.flatnonzero(~eq)
        n, me, mi = A.shape[1], self._ieq.size, self._iin.size
        # G (the inequality rows) in CSR, its data gathered from A.data at each solve (the obstacle rows change)
        ids = sp.csc_matrix((np.arange(A.nnz, dtype=float) + 1.0, A.indices, A.indptr), shape=A.shape)
        Gi = ids[self._iin].tocsr()
        Gi.sort_indices()
        self._gmap = Gi.data.astype(np.int64) - 1
        self._G = (Gi.indptr.astype(np.int64), Gi.indices.astype(np.int64), A.data[self._gmap].astype(float))
        Ae = A[self._ieq].tocsr()
        Ae.sort_indices()
        self._E = (Ae.indptr.astype(np.int64), Ae.indices.astype(np.int64), Ae.data.astype(float))
        Pu = sp.triu(self._P, format="csr")
        Q = (Pu + sp.triu(Pu, 1, format="csr").T).tocsr()
        Q.sort_indices()
        self._Q = (Q.indptr.astype(np.int64), Q.indices.astype(np.int64), Q.data.astype(float))
        elim = self.settings["form"] == "eliminated"
        if elim:
            Pp, Ap, Gp = _pattern(self._P), _pattern(Ae), _pattern(Gi)
            K = (Pp + Pp.T + Gp.T @ Gp + Ap.T @ Ap + sp.eye(n)).tocsr()
        else:
            K = _kkt_pattern(self._P, Ae, Gi)
        perm, bw = _order(K)
        if bw > BANDED_BANDWIDTH:
            raise ValidationError(f"solver 'banded': the KKT matrix's bandwidth is {bw} in its best order found,"
                                  f" above BANDED_BANDWIDTH = {BANDED_BANDWIDTH}")
        self.bandwidth, self._perm = bw, perm
        self._band(K, Pu.tocoo(), Ae, Gi, n, me, elim)
        self._scratch(n, me, mi)

    def _band(self, K, Pu, Ae, Gi, n: int, me: int, elim: bool = False) -> None:
        """The envelope of the KKT matrix ``K`` (its pattern) in the order found; its fixed entries (the cost, the
        equality rows, the regularisation) and where each pair of non-zeros of an inequality row adds into it."""
        nk = n if elim else n + me
        iperm = np.empty(nk, dtype=np.int64)
        iperm[self._perm] = np.arange(nk)
        C = K.tocoo()
        first = np.arange(nk, dtype=np.int64)
        np.minimum.at(first, iperm[C.row], iperm[C.col])
        rp = np.zeros(nk + 1, dtype=np.int64)
        rp[1:] = np.cumsum(np.arange(nk) - first + 1)

        def flat(i, j):
            a, b = iperm[i], iperm[j]
            hi, lo = np.maximum(a, b), np.minimum(a, b)
            return rp[hi] + lo - first[hi]

        base = np.zeros(rp[-1])
        np.add.at(base, flat(Pu.row, Pu.col), Pu.data)
        if elim:
            S = sp.triu(Ae.T @ Ae / self.settings["delta"]).tocoo()
            np.add.at(base, flat(S.row, S.col), S.data)
        else:
            Ae = Ae.tocoo()
            np.add.at(base, flat(Ae.row + n, Ae.col), Ae.data)
            base[flat(np.arange(n, nk), np.arange(n, nk))] -= self.settings["delta"]
        base[flat(np.arange(n), np.arange(n))] += self.settings["sigma"]
        rows, a, b = [], [], []
        for i in range(Gi.shape[0]):
            p = np.arange(Gi.indptr[i], Gi.indptr[i + 1])
            ia, ib = np.triu_indices(p.size)
            rows.append(np.full(ia.size, i))
            a.append(p[ia])
            b.append(p[ib])
        rows, a, b = (np.concatenate(v).astype(np.int64) if v else np.zeros(0, np.int64) for v in (rows, a, b))
        t = flat(Gi.indices[a], Gi.indices[b]).astype(np.int64)
        self._base, self._pairs = base, (rows, a, b, t)
        self._sign = np.where(self._perm < n, 1.0, -1.0)
        self._band_arrays = (np.zeros(rp[-1]), rp, first)
        self.envelope = int(rp[-1])

    def _scratch(self, n: int, me: int, mi: int) -> None:
        size = max(n + me, mi, 1)
        self._work = np.zeros((12, size))
        # sl, zl, su, zu, w, rd, re, rl, ru, rcl, rcu, dsl, dzl, dsu, dzu, gx (rd: one per variable, re: per equality)
        self._state = tuple(np.zeros(n if i == 5 else me if i == 6 else mi) for i in range(16))
        self._x, self._y, self._z = np.zeros(n), np.zeros(me), np.zeros(mi)

    # ------------------------------------------------------------------ updates
    def update_bounds(self, rows, lower=None, upper=None):
        if lower is not None:
            self._l[rows] = lower
        if upper is not None:
            self._u[rows] = upper

    def update_matrix(self, ids, values):
        self._A.data[ids] = values

    def update_cost(self, q: np.ndarray) -> None:
        self._q = np.asarray(q, dtype=float).copy()

    # ------------------------------------------------------------------ solving
    def solve(self) -> QPResult:
        t0 = time.perf_counter()
        G = (self._G[0], self._G[1], self._A.data[self._gmap])
        b = self._l[self._ieq]
        hl, hu = self._l[self._iin], self._u[self._iin]
        fl, fu = np.isfinite(hl).astype(float), np.isfinite(hu).astype(float)
        hl, hu = np.where(fl > 0, hl, 0.0), np.where(fu > 0, hu, 0.0)
        s = self.settings
        scale_p = 1.0 + max(np.max(np.abs(b), initial=0.0), np.max(np.abs(hl), initial=0.0),
                            np.max(np.abs(hu), initial=0.0))
        tol = np.array([s["eps_primal"] * scale_p, s["eps_dual"] * (1.0 + np.max(np.abs(self._q), initial=0.0)),
                        s["eps_gap"], float(s["refine"]), s["delta"], s["s0"], s["z0"]])
        status, iters = self._K.ipm(self._band_arrays, self._perm, self._sign, self._base, self._pairs,
                                    self._Q, self._E, G, self._q, b, hl, hu, fl, fu, tol, int(s["max_iter"]),
                                    self._x, self._y, self._z, self._work, self._state)
        if status != self._K.SOLVED:
            return self._fallback(t0, iters)
        y = np.zeros(self._A.shape[0])
        y[self._ieq], y[self._iin] = self._y, self._z
        x = self._x.copy()
        obj = float(0.5 * x @ (self._P @ x) + self._q @ x)
        return QPResult(x, y, QPStatus.SOLVED, int(iters), obj, time.perf_counter() - t0)

    def _fallback(self, t0: float, iters: int) -> QPResult:
        """The same QP on PIQP (set up with the current numbers)."""
        self.fallbacks += 1
        if self._piqp is None:
            self._piqp = PIQPBackend()
        self._piqp.setup(self._P, self._q, self._A, self._l, self._u)
        res = self._piqp.solve()
        res.iterations += int(iters)
        res.seconds = time.perf_counter() - t0
        res.message = (res.message + "; " if res.message else "") + f"banded: not converged in {iters}, PIQP's result"
        return res


# ---------------------------------------------------------------------- the comparison
def record(method: str, N: int) -> list[tuple]:
    """The QPs (P, q, A, l, u) a 40-step single-start loop on PIQP hands its controller's back-end."""
    from granmpc.study.reproduction.bench import _steps
    from granmpc.study.reproduction.paper import study_controller
    from granmpc.study.scenario import load_scenario

    scen = load_scenario("robot_paper")
    ctrl = study_controller(scen, method, "paper", steps=_steps(method, N), solver="piqp", side_choice=False)
    be, qps, solve = ctrl.qp.backend, [], PIQPBackend.solve
    P, q = ctrl.qp.P.copy(), ctrl.qp.q.copy()

    def recording(self):
        if self is be:
            A = sp.vstack([self._Ae, self._G]).tocsc()
            rows = np.r_[self._ieq, self._iin]
            order = np.argsort(rows)
            qps.append((P, q, A[order], np.r_[self._b, self._hl][order], np.r_[self._b, self._hu][order]))
        return solve(self)

    PIQPBackend.solve = recording
    try:
        det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(0)
        for k in range(40):
            u, _ = ctrl.step(x, k)
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    finally:
        PIQPBackend.solve = solve
    return qps


def compare(method: str, N: int, refine: int, extra=None) -> None:
    qps = record(method, N)
    errs, its, times, fallbacks = [], [], [], 0
    for P, q, A, l, u in qps:
        banded, piqp = BandedBackend(refine=refine, **(extra or {})), PIQPBackend()
        banded.setup(P, q, A, l, u)
        piqp.setup(P, q, A, l, u)
        rb, rp = banded.solve(), piqp.solve()
        if banded.fallbacks:
            fallbacks += 1
            continue
        t = np.zeros((2, 3))
        for rep in range(3):
            for i, be in enumerate((banded, piqp)):
                t0 = time.perf_counter()
                be.solve()
                t[i, rep] = time.perf_counter() - t0
        times.append(t.min(axis=1))
        its.append((rb.iterations, rp.iterations))
        errs.append(abs(rb.objective - rp.objective) / max(1.0, abs(rp.objective)))
    times, its = np.asarray(times), np.asarray(its, dtype=float)
    per_iter = times / its
    print(f"{method} N = {N} ({dict(extra or {}, refine=refine)}): {len(qps)} QPs, {fallbacks} handed to PIQP;"
          f" bandwidth"
          f" {banded.bandwidth}, envelope {banded.envelope}; objectives within {max(errs):.1e} (relative; median"
          f" {np.median(errs):.1e});"
          f" iterations per QP {its[:, 0].mean():.1f} / {its[:, 1].mean():.1f} (banded / PIQP); median ms per QP"
          f" {1e3 * np.median(times[:, 0]):.3f} / {1e3 * np.median(times[:, 1]):.3f} (ratio"
          f" {np.median(times[:, 0] / times[:, 1]):.2f}); median µs per iteration {1e6 * np.median(per_iter[:, 0]):.1f}"
          f" / {1e6 * np.median(per_iter[:, 1]):.1f}", flush=True)


def parts(method: str, N: int, extra: dict) -> None:
    """The kernels' own times on the sixth QP of the loop (its solution's weights), fastest of 300 calls each."""
    K = sys.modules[__name__]
    P, q, A, l, u = record(method, N)[5]
    be = BandedBackend(**extra)
    be.setup(P, q, A, l, u)
    be.solve()
    G = (be._G[0], be._G[1], be._A.data[be._gmap])
    sl, zl, su, zu, w, rd, re, rl, ru, rcl, rcu, dsl, dzl, dsu, dzu, gx = be._state
    hl, hu = be._l[be._iin], be._u[be._iin]
    fl, fu = np.isfinite(hl).astype(float), np.isfinite(hu).astype(float)
    hl, hu, b = np.where(fl > 0, hl, 0.0), np.where(fu > 0, hu, 0.0), be._l[be._ieq]
    s = be.settings
    opt = np.array([float(s["refine"]), s["delta"], s["s0"], s["z0"]])
    env, rp, first = be._band_arrays
    dx, dy = np.zeros(be._x.size), np.zeros(be._y.size)
    calls = {"assembly": (K.assemble, env, be._base, w, G[2], *be._pairs),
             "factor": (K.factor, env, rp, first, be._sign, 1e-12),
             "solve with the factor": (K.band_solve, env, rp, first, np.ones(first.size)),
             "residuals": (K.residuals, be._Q, be._E, G, be._q, b, hl, hu, fl, fu, be._x, be._y, sl, zl, su, zu, rd,
                           re, rl, ru, gx),
             "Newton direction": (K.direction, be._band_arrays, be._perm, be._Q, be._E, G, w, rd, re, rl, ru, rcl, rcu,
                                  fl, fu, sl, zl, su, zu, dx, dy, dsl, dzl, dsu, dzu, be._work, opt),
             "product with G": (K.csr_mv, G[0], G[1], G[2], be._x, gx)}
    out = []
    for name, (f, *args) in calls.items():
        f(*args)
        best = np.inf
        for _ in range(300):
            t0 = time.perf_counter()
            f(*args)
            best = min(best, time.perf_counter() - t0)
        out.append(f"{name} {1e6 * best:.1f} µs")
    print(f"{method} N = {N} ({extra}): envelope {be.envelope}, G {G[2].size} non-zeros; " + ", ".join(out))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--cases", default="granularity:80,single_rmpc:80,granularity:160,single_rmpc:160")
    ap.add_argument("--form", choices=("kkt", "eliminated"), default="kkt")
    ap.add_argument("--eps", type=float, default=1e-9, help="primal and dual tolerance")
    ap.add_argument("--gap", type=float, default=1e-10, help="mean complementarity tolerance")
    ap.add_argument("--s0", type=float, default=1.0, help="the starting slacks' floor")
    ap.add_argument("--z0", type=float, default=1.0, help="the starting multipliers")
    ap.add_argument("--delta", type=float, default=1e-10, help="the dual regularisation")
    ap.add_argument("--sigma", type=float, default=1e-10, help="the primal regularisation")
    ap.add_argument("--refine", type=int, choices=(0, 1), default=1, help="iterative refinement steps per KKT solve")
    ap.add_argument("--parts", action="store_true", help="the kernels' own times on one QP per case instead")
    args = ap.parse_args()
    extra = dict(form=args.form, delta=args.delta, sigma=args.sigma, s0=args.s0, z0=args.z0, eps_primal=args.eps,
                 eps_dual=args.eps, eps_gap=args.gap)
    with threadpool_limits(1, user_api="blas"):
        for case in args.cases.split(","):
            method, N = case.split(":")
            if args.parts:
                parts(method, int(N), dict(extra, refine=args.refine))
            else:
                compare(method, int(N), args.refine, extra)


if __name__ == "__main__":
    main()
