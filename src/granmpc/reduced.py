"""A robust positively invariant outer set of few generators: the tube set ``Z'`` for large systems.

The exact tube set of :func:`~granmpc.invariant.minimal_rpi` is a zonotope with ``s`` times as
many generators as the disturbance (2 740 for a 20-state chain), and the QP enforces
``x0 - x_nom_0 ∈ Z`` with one lifting variable per generator.  This module builds a smaller
``Z' ⊇ F_∞`` that is itself robust positively invariant, so it may replace ``Z`` everywhere (tube
feedback, every tightening, the initial constraint):

1. a **parallelotope** ``P = T diag(σ) B_∞`` (``n`` generators, ``2 n`` facets): for a shape
   ``T`` with ``ρ(|T⁻¹ Φ T|) < 1`` the smallest invariant scaling is
   ``σ = (I - |T⁻¹ Φ T|)⁻¹ (|T⁻¹| w + δ)`` for the box ``D = {|d| <= w}`` (``δ`` a tiny positive
   slack), because ``Φ P ⊕ D ⊆ P`` holds exactly when, for every facet normal ``g_i`` (row ``i``
   of ``(T diag σ)⁻¹``), ``h_{ΦP}(g_i) + h_D(g_i) <= 1`` (support functions; ``P`` is given by its
   facets, so this test is necessary and sufficient).  Shapes tried: the real eigenvector basis of
   ``Φ`` (``Re v, Im v`` for a complex pair: there ``|T⁻¹ Φ T|`` is block diagonal with spectral
   radius ``max |Re λ| + |Im λ|``), the principal axes of the exact ``Z``, the coordinate axes; the
   tightest valid one (smallest volume) is kept;
2. optionally ``k`` exact terms in front: ``Z'_k = D ⊕ Φ D ⊕ … ⊕ Φ^{k-1} D ⊕ Φ^k P``, invariant
   because ``Φ Z'_k ⊕ D = F_{k+1} ⊕ Φ^{k+1} P = F_k ⊕ Φ^k (Φ P ⊕ D) ⊆ Z'_k``, and tighter as ``k``
   grows (``Φ^k P → 0``);
3. for large systems, where ``Z'_k`` within the support ratio needs hundreds of generators, an
   **order-reduced zonotope with optimised scaling**: ``Z'_k`` is reduced to :data:`ORDER` ``n``
   generators ``G`` (Girard 2005: the generators with the smallest ``||g||_1 - ||g||_∞`` boxed), and
   a linear program chooses the scaling ``σ >= 0`` of the smallest mean support for which
   ``Z(σ) = G diag(σ) B_∞`` is invariant by the sufficient condition of zonotope containment
   (Sadraddini and Tedrake 2019): ``[Φ G_σ, W] = G_σ Γ`` with every row of ``Γ`` of 1-norm
   ``<= 1``, linear in ``σ`` and ``Γ' = diag(σ) Γ``.  The set is kept when it certifies (below),
   lies within the support ratio and has fewer generators than ``Z'_k``.  Where no shape gives an invariant
   parallelotope (lightly damped modes, for which ``ρ(|T⁻¹ Φ T|) >= 1`` for every ``T`` tried), the same linear
   program starts from the exact partial sum ``F_k`` alone (``k`` = 32, then 64), reduced to ``7 n`` and then
   ``14 n`` generators: the first scaled zonotope that certifies within the support ratio is kept.

The certificates are computed from the final generators, independently of how they were found, and a
set is refused if its certificate fails: (1) for the parallelotope; for the scaled zonotope
:func:`zonotope_certificate`, which repairs the linear program's rounding (``Γ`` plus
``G_σ⁺`` times the residual of ``[Φ G_σ, W] = G_σ Γ``, exact because ``G_σ`` has full row rank)
and takes the largest row 1-norm.  The price is conservatism: the support of ``Z'`` against the
exact ``Z`` in random directions is reported (:attr:`ReducedRPI.support_ratio`, ``granmpc sets``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ._validate import as_matrix
from .errors import StabilityError, ValidationError
from .sets import Box, Zonotope

__all__ = ["ReducedRPI", "reduced_rpi", "parallelotope_certificate", "zonotope_certificate", "support_ratio",
           "ORDER"]

#: generators per state of the order-reduced zonotope (form 3 of the module docstring)
ORDER = 7
#: the scaled zonotope's row budgets are 1 minus this (a margin for the linear program's rounding)
CONTRACTION_MARGIN = 1e-6
#: each column of ``[Φ G, W]`` is written with this many times ``n`` nearest generators (plus the boxed ones)
NEIGHBOURS = 2
#: without an invariant parallelotope: the exact partial sums ``F_k`` tried, and their reduced orders (times ``n``)
FREE_TERMS = (32, 64)
FREE_ORDERS = (ORDER, 2 * ORDER)


@dataclass(frozen=True)
class ReducedRPI:
    """Outcome of :func:`reduced_rpi`."""

    Z: Zonotope  #: the invariant outer set ``Z'_k`` (``n d k + n`` generators)
    parallelotope: Zonotope | None  #: ``P`` (square, invertible generator matrix); ``None`` where none is invariant
    terms: int  #: exact Minkowski terms ``k`` in front of ``Φ^k P``
    shape: str  #: which shape ``T`` gave ``P``
    contraction: float  #: ``ρ(|T⁻¹ Φ T|) < 1`` (``nan`` without a parallelotope)
    certificate: float  #: ``<= 1`` certifies: ``max_i h_{ΦP}(g_i) + h_D(g_i)`` over the facets of ``P``, or (form
    #: ``"scaled zonotope"``) :func:`zonotope_certificate` of ``Z``
    support_ratio: tuple[float, float] | None  #: mean and largest ``h_{Z'}(d) / h_Z(d)`` (``None``: no exact Z)
    seconds: float
    #: ``"terms"`` (``Z'_k`` itself) or ``"scaled zonotope"`` (``Z'_k`` reduced to :data:`ORDER` ``n`` generators,
    #: scaled by the linear program; ``certificate`` is then :func:`zonotope_certificate`'s)
    form: str = "terms"
    #: the scaled zonotope's ``Γ`` (``[Φ G, W] = G Γ``, :func:`zonotope_certificate`): anyone can check it again
    witness: np.ndarray | None = None


def parallelotope_certificate(G: np.ndarray, Phi: np.ndarray, w: np.ndarray) -> float:
    """``max_i h_{ΦP}(g_i) + h_D(g_i)`` for ``P = G B_∞`` and ``D = {|d| <= w}``: ``<= 1`` iff ``Φ P ⊕ D ⊆ P``.

    ``g_i`` are the rows of ``G⁻¹`` (``P = {x : |G⁻¹ x|_∞ <= 1}``); ``h_{ΦP}(g) = ||g Φ G||_1`` and
    ``h_D(g) = |g| w``.
    """
    Gi = np.linalg.inv(G)
    return float(np.max(np.abs(Gi @ Phi @ G).sum(axis=1) + np.abs(Gi) @ w))


def zonotope_certificate(G: np.ndarray, Phi: np.ndarray, w: np.ndarray, Gamma: np.ndarray) -> float:
    """Largest row 1-norm of ``Γ + G⁺ R``, ``R = [Φ G, W] - G Γ`` (``W = diag(w)``): ``<= 1`` certifies
    ``Φ Z ⊕ D ⊆ Z`` for ``Z = G B_∞`` and ``D = {|d| <= w}``.

    ``G`` (``n × p``) must have full row rank; then ``G (Γ + G⁺ R) = [Φ G, W]``, so every point
    ``[Φ G, W] ξ`` (``|ξ|_∞ <= 1``) of ``Φ Z ⊕ D`` is ``G λ`` with ``|λ|_∞ <= 1``.
    """
    n = G.shape[0]
    if np.linalg.matrix_rank(G) < n:
        return float("inf")
    rhs = np.hstack([Phi @ G, np.diag(w)])
    total = Gamma + np.linalg.pinv(G) @ (rhs - G @ Gamma)
    return float(np.abs(total).sum(axis=1).max())


def _girard(G: np.ndarray, order: int) -> np.ndarray:
    """An outer zonotope of ``order`` generators (``>= n``): the largest ``order - n`` by ``||g||_1 - ||g||_∞``
    kept, the others replaced by their bounding box (Girard 2005)."""
    n = G.shape[0]
    score = np.abs(G).sum(axis=0) - np.abs(G).max(axis=0)
    ranked = np.argsort(-score, kind="stable")
    kept, boxed = ranked[: order - n], ranked[order - n:]
    return np.hstack([G[:, kept], np.diag(np.abs(G[:, boxed]).sum(axis=1))])


def _scaled_invariant(Phi: np.ndarray, w: np.ndarray, G: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """``(G diag(σ), Γ)`` of the invariant scaling of smallest mean support (module docstring, form 3), with
    ``[Φ G_σ, W] = G_σ Γ`` up to the solver's tolerance; ``None`` when the linear program finds none.

    Each column of ``[Φ G_σ, W]`` is written with the :data:`NEIGHBOURS` ``n`` generators most parallel to it
    and the ``n`` boxed ones (which span the space): a sparse ``Γ``, a linear program a few times smaller (in
    memory too) than with every generator, at almost the same support (measured: ``docs/performance.md``).
    Solved by PIQP (:func:`_lp`), HiGHS where PIQP does not solve it.
    """
    import scipy.sparse as sp

    n, p = G.shape
    q = p + n  # columns of [Φ G_σ, W]
    PG = Phi @ G
    cols = np.hstack([PG, np.diag(w)])
    unit = [M / np.where(np.linalg.norm(M, axis=0) > 0, np.linalg.norm(M, axis=0), 1.0) for M in (G, cols)]
    cosine = np.abs(unit[0].T @ unit[1])  # (p, q)
    near = np.argsort(-cosine, axis=0, kind="stable")[: NEIGHBOURS * n]  # (K, q)
    allowed = np.zeros((p, q), dtype=bool)
    allowed[near, np.arange(q)] = True
    allowed[p - n:] = True  # the boxed generators (Girard puts them last)
    j, c = np.nonzero(allowed)  # the entries of Γ' = diag(σ) Γ that may be non-zero, split as Γ⁺ - Γ⁻
    m = j.size
    # equality row c n + i:  Σ_j G[i, j] Γ'[j, c] - [c < p] (Φ G)[i, c] σ_c = [c >= p] W[i, c - p]
    ii = np.repeat(np.arange(n)[None, :], m, axis=0)
    r, e = (c[:, None] * n + ii).ravel(), np.repeat(np.arange(m), n)
    v = G[ii, j[:, None]].ravel()
    Gk = sp.csr_matrix((v, (r, e)), shape=(q * n, m))
    cs, ic = np.meshgrid(np.arange(p), np.arange(n), indexing="ij")
    S = sp.csr_matrix((-PG[ic, cs].ravel(), ((cs * n + ic).ravel(), cs.ravel())), shape=(q * n, p))
    b_eq = np.zeros(q * n)
    b_eq[(p + np.arange(n)) * n + np.arange(n)] = w
    budget = sp.csr_matrix((np.ones(m), (j, np.arange(m))), shape=(p, m))
    A_eq = sp.hstack([S, Gk, -Gk], format="csr")
    # row budgets Σ_c |Γ'[j, c]| <= (1 - CONTRACTION_MARGIN) σ_j: a margin well above the solver's rounding, which
    # the certificate then absorbs (_certified)
    A_ub = sp.hstack([-(1 - CONTRACTION_MARGIN) * sp.identity(p), budget, budget], format="csr")
    d = np.random.default_rng(0).normal(size=(200, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cost = np.concatenate([np.abs(d @ G).mean(axis=0), np.zeros(2 * m)])
    x = _lp(cost, A_eq.tocsc(), b_eq, A_ub.tocsc())
    if x is None:
        from scipy.optimize import linprog  # (SciPy's optimiser is slow to import: only where PIQP did not solve)

        res = linprog(cost, A_ub=A_ub, b_ub=np.zeros(p), A_eq=A_eq, b_eq=b_eq, bounds=(0, None), method="highs-ipm")
        if res.status != 0:
            return None
        x = res.x
    sigma = x[:p]
    Gam = np.zeros((p, q))
    Gam[j, c] = x[p: p + m] - x[p + m:]
    keep = sigma > 1e-9 * max(float(sigma.max()), 1e-300)  # (an interior point leaves ~1e-10 where a vertex has 0)
    # Γ = diag(1/σ) Γ' on the kept generators; the columns of dropped ones are zero in [Φ G_σ, W]
    Gamma = Gam[keep] / sigma[keep, None]
    return G[:, keep] * sigma[keep], np.hstack([Gamma[:, :p][:, keep], Gamma[:, p:]])


def _lp(cost: np.ndarray, A_eq, b_eq: np.ndarray, A_ub) -> np.ndarray | None:
    """``argmin cost·x`` s.t. ``A_eq x = b_eq``, ``A_ub x <= 0``, ``x >= 0`` by PIQP's sparse interior point (about
    4 times faster than HiGHS's on the 20-state chain's program: 0.83 against 3.5 s, the same objective to
    1.5e-7), or ``None`` where it does not solve (the caller then asks HiGHS).  Its rounding is repaired by
    :func:`_certified`, which certifies the final set independently."""
    import piqp
    import scipy.sparse as sp

    n = cost.size
    solver = piqp.SparseSolver()
    solver.settings.verbose = False
    try:
        solver.setup(sp.csc_matrix((n, n)), cost, A_eq, b_eq, A_ub, np.full(A_ub.shape[0], -np.inf),
                     np.zeros(A_ub.shape[0]), np.zeros(n), np.full(n, np.inf))
        status = solver.solve()
    except Exception:  # noqa: BLE001 - any failure of the fast path hands the program to HiGHS
        return None
    x = np.asarray(solver.result.x, dtype=float)
    return x if status == piqp.PIQP_SOLVED and np.isfinite(x).all() else None


def _certified(Gs: np.ndarray, Phi: np.ndarray, w: np.ndarray, Gamma: np.ndarray):
    """``(G, Γ, certificate)`` of ``Gs`` scaled by the least ``s >= 1`` whose certificate is ``<= 1`` (the linear
    program's row sums may exceed 1 by its tolerance), or ``None``.

    For ``s Z``, ``[Φ s G, W] = s G [Γ_Φ, Γ_W / s]``: the disturbance part of each row shrinks by ``1/s``, so
    ``s = max_j b_j / (1 - a_j)`` (``a``, ``b``: the row 1-norms of the repaired ``Γ_Φ``, ``Γ_W``) suffices.
    """
    p = Gs.shape[1]
    if np.linalg.matrix_rank(Gs) < Gs.shape[0]:
        return None
    total = Gamma + np.linalg.pinv(Gs) @ (np.hstack([Phi @ Gs, np.diag(w)]) - Gs @ Gamma)
    a, b = np.abs(total[:, :p]).sum(axis=1), np.abs(total[:, p:]).sum(axis=1)
    if np.any(a >= 1):
        return None
    scale = max(1.0, float(np.max(b / (1 - a)))) * (1 + 1e-9)
    G2, Gamma2 = scale * Gs, np.hstack([total[:, :p], total[:, p:] / scale])
    cert = zonotope_certificate(G2, Phi, w, Gamma2)
    return (G2, Gamma2, cert) if cert <= 1.0 else None


def support_ratio(outer: Zonotope, inner: Zonotope, count: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Mean and largest ratio of the supports ``h_outer(d) / h_inner(d)`` over random unit directions."""
    return _RatioTo(inner, count, seed)(outer)


class _RatioTo:
    """:func:`support_ratio` against one ``inner`` set, its supports computed once: the exact ``Z``'s thousands of
    generators make them the cost, and :func:`reduced_rpi` compares several candidates with it."""

    def __init__(self, inner: Zonotope, count: int = 2000, seed: int = 0):
        d = np.random.default_rng(seed).normal(size=(count, inner.dim))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        # in blocks of directions: the products with thousands of generators stay small
        self._blocks = np.array_split(d, max(1, count // 200))
        self._hi = np.concatenate([inner.support(b) for b in self._blocks])
        self._ok = self._hi > 1e-12 * max(1.0, float(np.max(self._hi)))

    def __call__(self, outer: Zonotope) -> tuple[float, float]:
        ho = np.concatenate([outer.support(b) for b in self._blocks])
        r = ho[self._ok] / self._hi[self._ok]
        return float(r.mean()), float(r.max())


def _shapes(Phi: np.ndarray, exact: Zonotope | None) -> dict[str, np.ndarray]:
    """Candidate shapes ``T`` of the parallelotope (well-conditioned, invertible)."""
    n = Phi.shape[0]
    out: dict[str, np.ndarray] = {}
    lam, V = np.linalg.eig(Phi)
    cols = []
    for i in np.argsort(-np.abs(lam)):
        if abs(lam[i].imag) < 1e-12:
            cols.append(V[:, i].real)
        elif lam[i].imag > 0:  # one real 2x2 block per complex pair: Re v, Im v
            cols += [V[:, i].real, V[:, i].imag]
    if len(cols) == n:
        out["real eigenvector basis of Phi"] = np.column_stack(cols)
    if exact is not None and exact.order >= n:
        U, s, _ = np.linalg.svd(exact.generators, full_matrices=False)
        out["principal axes of Z"] = U[:, :n] * s[:n]
    out["coordinate axes"] = np.eye(n)
    return {k: T for k, T in out.items() if np.linalg.cond(T) < 1e8}


def _fit(Phi: np.ndarray, w: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The smallest invariant parallelotope ``T diag(σ) B`` of shape ``T``, and ``ρ(|T⁻¹ Φ T|)`` (None: not < 1)."""
    Ti = np.linalg.inv(T)
    M = np.abs(Ti @ Phi @ T)
    rho = float(np.max(np.abs(np.linalg.eigvals(M))))
    if rho >= 1 - 1e-9:
        return None
    b = np.abs(Ti) @ w
    slack = 1e-9 * max(float(b.max(initial=0.0)), 1e-12)
    sigma = np.linalg.solve(np.eye(T.shape[0]) - M, b + slack)
    return T * sigma, rho


def reduced_rpi(Phi, disturbance: Box, terms: int | None = 0, exact: Zonotope | None = None,
                max_ratio: float = 1.5) -> ReducedRPI:
    """A certified robust positively invariant ``Z'_k = F_k ⊕ Φ^k P`` of ``x+ = Φ x + d``, ``d ∈ D``.

    Parameters
    ----------
    Phi : (n, n) array_like
        Schur-stable closed-loop matrix.
    disturbance : Box
        Symmetric box ``D`` (centred at the origin).
    terms : int or None
        Exact Minkowski terms ``k`` in front of the parallelotope (0: the parallelotope itself,
        enforced by its ``2 n`` facets without any lifting).  ``None``: the smallest ``k`` in
        ``0, 1, 2, 4, 8, ...`` whose largest support ratio against ``exact`` is at most ``max_ratio``
        (needs ``exact``); when that ``Z'_k`` has more than :data:`ORDER` ``n`` generators, the scaled
        zonotope of that order (module docstring, form 3) replaces it if it certifies and keeps the
        largest support ratio within ``max_ratio``.
    exact : Zonotope, optional
        The exact tube set, for the shape "principal axes of Z" and the reported conservatism.

    Raises
    ------
    ValidationError
        When no candidate shape is contractive (``ρ(|T⁻¹ Φ T|) >= 1`` for all), or the certificate fails.
    """
    t0 = time.perf_counter()
    Phi = as_matrix(Phi, "Phi")
    n = Phi.shape[0]
    if float(np.max(np.abs(np.linalg.eigvals(Phi)))) >= 1:
        raise StabilityError("Phi must be Schur stable for a bounded invariant set")
    if not isinstance(disturbance, Box) or not np.allclose(disturbance.lower, -disturbance.upper):
        raise ValidationError("the reduced tube set needs a box disturbance centred at the origin; got"
                              f" {type(disturbance).__name__}")
    if terms is not None and int(terms) < 0:
        raise ValidationError(f"terms must be a non-negative integer; got {terms}")
    w, ratio_to, best = np.asarray(disturbance.upper, dtype=float), _RatioTo(exact) if exact is not None else None, None
    for name, T in _shapes(Phi, exact).items():
        fit = _fit(Phi, w, T)
        if fit is not None and (best is None or abs(np.linalg.det(fit[0])) < abs(np.linalg.det(best[1]))):
            best = (name, *fit)
    if best is None:
        found = _without_parallelotope(Phi, w, ratio_to, max_ratio) if exact is not None and terms is None else None
        if found is None:
            raise ValidationError("no invariant parallelotope found (rho(|T^-1 Phi T|) >= 1 for every shape tried)"
                                  " and no scaled zonotope certified; use the exact tube set")
        k, Zk, ratio, cert, witness = found
        return ReducedRPI(Zk, None, k, "none (no invariant parallelotope)", float("nan"), cert, ratio,
                          time.perf_counter() - t0, "scaled zonotope", witness)
    name, G, rho = best
    cert = parallelotope_certificate(G, Phi, w)
    if not cert <= 1.0 + 1e-12:
        raise ValidationError(f"the reduced tube set failed its invariance certificate ({cert:.6g} > 1)")
    k, Zk, ratio = _terms(Phi, w, G, terms, ratio_to, max_ratio)
    Zs = _scaled_form(Phi, w, Zk, ratio_to, max_ratio) if terms is None and Zk.order > ORDER * n else None
    if Zs is not None:  # form 3: fewer generators within the same support ratio
        Zk, ratio, cert, witness = Zs
        return ReducedRPI(Zk, Zonotope(np.zeros(n), G), k, name, rho, cert, ratio, time.perf_counter() - t0,
                          "scaled zonotope", witness)
    return ReducedRPI(Zk, Zonotope(np.zeros(n), G), k, name, rho, cert, ratio, time.perf_counter() - t0)


def _scaled_form(Phi, w, Zk: Zonotope, ratio_to: _RatioTo, max_ratio: float):
    """``(Z, support ratio, certificate, witness)`` of the scaled zonotope of ``Z'_k`` (module docstring, form 3),
    or ``None`` when it does not certify, leaves ``max_ratio`` or is not smaller.  Only for a zonotope of full
    dimension: its certificate needs generators of full row rank."""
    n = Phi.shape[0]
    if np.linalg.matrix_rank(Zk.generators) < n:
        return None
    scaled = _scaled_invariant(Phi, w, _girard(Zk.generators, ORDER * n))
    done = _certified(scaled[0], Phi, w, scaled[1]) if scaled is not None else None
    if done is None:
        return None
    Zs = Zonotope(np.zeros(n), done[0])
    r = ratio_to(Zs)
    return (Zs, r, done[2], done[1]) if r[1] <= max_ratio and Zs.order < Zk.order else None


def _without_parallelotope(Phi, w, ratio_to: _RatioTo, max_ratio: float):
    """Form 3 from the exact partial sum ``F_k`` alone, where no parallelotope is invariant (lightly damped modes:
    ``ρ(|T⁻¹ Φ T|) >= 1`` for every shape): the generators of ``F_k`` (``k`` in :data:`FREE_TERMS`) reduced to
    ``ORDER n`` and then ``2 ORDER n`` (:data:`FREE_ORDERS`), scaled by the linear program until invariant by the
    containment condition; the first that certifies within ``max_ratio`` is kept.  ``(k, Z, support ratio,
    certificate, witness)`` or ``None``."""
    n = Phi.shape[0]
    for k in FREE_TERMS:
        G = _with_terms(Phi, w, np.zeros((n, 0)), k).generators  # F_k (no parallelotope behind it)
        if G.shape[1] < n or np.linalg.matrix_rank(G) < n:
            continue  # F_k not of full dimension (yet): the certificate needs generators of full row rank
        for order in FREE_ORDERS:
            scaled = _scaled_invariant(Phi, w, _girard(G, order * n))
            done = _certified(scaled[0], Phi, w, scaled[1]) if scaled is not None else None
            if done is None:
                continue
            Z = Zonotope(np.zeros(n), done[0])
            ratio = ratio_to(Z)
            if ratio[1] <= max_ratio:
                return k, Z, ratio, done[2], done[1]
    return None


def _terms(Phi, w, G, terms, ratio_to: _RatioTo | None, max_ratio) -> tuple[int, Zonotope, tuple[float, float] | None]:
    """``k``, ``Z'_k`` and its support ratio against the exact set (``ratio_to``; ``terms=None``: the smallest ``k``
    within ``max_ratio``)."""
    if terms is not None:
        Zk = _with_terms(Phi, w, G, int(terms))
        return int(terms), Zk, ratio_to(Zk) if ratio_to is not None else None
    if ratio_to is None:
        raise ValidationError("terms=None chooses k by the support ratio against the exact set: give exact")
    k = 0
    while True:
        Zk = _with_terms(Phi, w, G, k)
        ratio = ratio_to(Zk)
        if ratio[1] <= max_ratio or k >= 4096:
            return k, Zk, ratio
        k = max(1, 2 * k)


def _with_terms(Phi: np.ndarray, w: np.ndarray, G: np.ndarray, k: int) -> Zonotope:
    """``D ⊕ Φ D ⊕ … ⊕ Φ^{k-1} D ⊕ Φ^k P`` (generators)."""
    gens, Pk = [], np.eye(Phi.shape[0])
    for _ in range(k):
        gens.append(Pk * w)
        Pk = Phi @ Pk
    return Zonotope(np.zeros(Phi.shape[0]), np.hstack([*gens, Pk @ G])).reduced()
