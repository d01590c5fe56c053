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
   grows (``Φ^k P → 0``).

The certificate (1) is computed in :func:`reduced_rpi` from the final generators, independently
of how ``σ`` was found, and the set is refused if it fails.  The price is conservatism: the
support of ``Z'`` against the exact ``Z`` in random directions is reported
(:attr:`ReducedRPI.support_ratio`, ``granmpc sets``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ._validate import as_matrix
from .errors import StabilityError, ValidationError
from .sets import Box, Zonotope

__all__ = ["ReducedRPI", "reduced_rpi", "parallelotope_certificate", "support_ratio"]


@dataclass(frozen=True)
class ReducedRPI:
    """Outcome of :func:`reduced_rpi`."""

    Z: Zonotope  #: the invariant outer set ``Z'_k`` (``n d k + n`` generators)
    parallelotope: Zonotope  #: ``P`` (square, invertible generator matrix)
    terms: int  #: exact Minkowski terms ``k`` in front of ``Φ^k P``
    shape: str  #: which shape ``T`` gave ``P``
    contraction: float  #: ``ρ(|T⁻¹ Φ T|) < 1``
    certificate: float  #: ``max_i h_{ΦP}(g_i) + h_D(g_i)`` over the facets of ``P``; ``<= 1`` certifies
    support_ratio: tuple[float, float] | None  #: mean and largest ``h_{Z'}(d) / h_Z(d)`` (``None``: no exact Z)
    seconds: float


def parallelotope_certificate(G: np.ndarray, Phi: np.ndarray, w: np.ndarray) -> float:
    """``max_i h_{ΦP}(g_i) + h_D(g_i)`` for ``P = G B_∞`` and ``D = {|d| <= w}``: ``<= 1`` iff ``Φ P ⊕ D ⊆ P``.

    ``g_i`` are the rows of ``G⁻¹`` (``P = {x : |G⁻¹ x|_∞ <= 1}``); ``h_{ΦP}(g) = ||g Φ G||_1`` and
    ``h_D(g) = |g| w``.
    """
    Gi = np.linalg.inv(G)
    return float(np.max(np.abs(Gi @ Phi @ G).sum(axis=1) + np.abs(Gi) @ w))


def support_ratio(outer: Zonotope, inner: Zonotope, count: int = 2000, seed: int = 0) -> tuple[float, float]:
    """Mean and largest ratio of the supports ``h_outer(d) / h_inner(d)`` over random unit directions."""
    d = np.random.default_rng(seed).normal(size=(count, outer.dim))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # in blocks of directions: the products with thousands of generators stay small
    hi = np.concatenate([inner.support(b) for b in np.array_split(d, max(1, count // 200))])
    ho = np.concatenate([outer.support(b) for b in np.array_split(d, max(1, count // 200))])
    ok = hi > 1e-12 * max(1.0, float(np.max(hi)))
    r = ho[ok] / hi[ok]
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
        (needs ``exact``).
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
    w = np.asarray(disturbance.upper, dtype=float)
    best = None
    for name, T in _shapes(Phi, exact).items():
        fit = _fit(Phi, w, T)
        if fit is not None and (best is None or abs(np.linalg.det(fit[0])) < abs(np.linalg.det(best[1]))):
            best = (name, *fit)
    if best is None:
        raise ValidationError("no invariant parallelotope found (rho(|T^-1 Phi T|) >= 1 for every shape tried);"
                              " use the exact tube set")
    name, G, rho = best
    cert = parallelotope_certificate(G, Phi, w)
    if not cert <= 1.0 + 1e-12:
        raise ValidationError(f"the reduced tube set failed its invariance certificate ({cert:.6g} > 1)")
    k, Zk, ratio = _terms(Phi, w, G, terms, exact, max_ratio)
    return ReducedRPI(Zk, Zonotope(np.zeros(n), G), k, name, rho, cert, ratio, time.perf_counter() - t0)


def _terms(Phi, w, G, terms, exact, max_ratio) -> tuple[int, Zonotope, tuple[float, float] | None]:
    """``k``, ``Z'_k`` and its support ratio against ``exact`` (``terms=None``: the smallest ``k`` within
    ``max_ratio``)."""
    if terms is not None:
        Zk = _with_terms(Phi, w, G, int(terms))
        return int(terms), Zk, support_ratio(Zk, exact) if exact is not None else None
    if exact is None:
        raise ValidationError("terms=None chooses k by the support ratio against the exact set: give exact")
    k = 0
    while True:
        Zk = _with_terms(Phi, w, G, k)
        ratio = support_ratio(Zk, exact)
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
