"""Outer ε-approximation of the minimal robust positively invariant (mRPI) set.

Implements Algorithm 1 of Raković, Kerrigan, Kouramas & Mayne (2005), "Invariant
approximations of the minimal robust positively invariant set", IEEE TAC 50(3), for the error
dynamics of the paper, eq. (6): ``eps_{k+1} = Phi eps_k + d_k``, ``d_k in D``.

With ``F_s = D ⊕ Phi D ⊕ ... ⊕ Phi^{s-1} D`` and, for ``D = {d : f_i^T d <= g_i}``,

* ``alpha(s) = max_i h_D((Phi^s)^T f_i) / g_i``                        (eq. (11) of Raković),
* ``M(s) = max_j max(h_{F_s}(e_j), h_{F_s}(-e_j))``                      (eq. (13) of Raković),

the smallest ``s`` with ``alpha(s) <= eps / (eps + M(s))`` gives

    Z = (1 - alpha)^{-1} F_s,    Phi Z ⊕ D ⊆ Z,    F_inf ⊆ Z ⊆ F_inf ⊕ B_inf(eps).

``Z`` is kept exact: a zonotope (generators ``(1-alpha)^{-1} Phi^i G_D``) when ``D`` is a box,
a :class:`~granmpc.sets.HullSum` of vertex sets when ``D`` is a general polytope.

The algorithm needs ``0 in int(D)``.  A disturbance that acts on some states only (for example
the robot's velocities, paper Section 4.1) has an empty interior; it is then inflated by a box
of half-width ``delta = eps / (2 sum_i ||Phi^i||_inf)`` in the flat directions and the algorithm
is run with ``eps / 2``.  The result is RPI for the true ``D`` (it is RPI for the larger set)
and still within ``eps`` of the true mRPI set, because the inflation adds at most ``eps / 2``
to every support along the axes.  The inflation is reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ._validate import as_matrix
from .errors import StabilityError, ValidationError
from .sets import Box, ConvexSet, HullSum, Polytope, Zonotope, polytope_vertices
from .settings import RPI_EPSILON

__all__ = ["RPIResult", "minimal_rpi"]


@dataclass(frozen=True)
class RPIResult:
    """Outcome of :func:`minimal_rpi`.

    Attributes
    ----------
    Z : Zonotope or HullSum
        The RPI outer ε-approximation of the minimal RPI set.
    s : int
        Number of Minkowski terms reached.
    alpha : float
        Reached ``alpha(s)``, with ``Phi^s D ⊆ alpha D``.
    epsilon : float
        The requested accuracy (∞-norm).
    error_bound : float
        ``alpha / (1 - alpha) * M(s)`` (plus the inflation's share), guaranteed ``<= epsilon``.
    inflation : float
        Half-width ``delta`` added to the flat directions of ``D`` (0 when ``D`` has an interior).
    seconds : float
        Wall time of the computation.
    """

    Z: Zonotope | HullSum
    s: int
    alpha: float
    epsilon: float
    error_bound: float
    inflation: float
    seconds: float


def minimal_rpi(Phi, disturbance: ConvexSet, epsilon: float = RPI_EPSILON, max_terms: int = 2000) -> RPIResult:
    """Outer ε-approximation of the minimal RPI set of ``x+ = Phi x + d``, ``d in D``.

    Parameters
    ----------
    Phi : (n, n) array_like
        Stable closed-loop matrix (``Phi = A - B K`` in granmpc's sign convention).
    disturbance : Box or Polytope
        The disturbance set ``D``; it must contain the origin.
    epsilon : float
        Accuracy in the ∞-norm: ``Z ⊆ F_inf ⊕ {|x|_inf <= epsilon}``.
    max_terms : int
        Upper limit on ``s``; reaching it raises :class:`ValidationError`.

    Returns
    -------
    RPIResult
    """
    t0 = time.perf_counter()
    Phi = as_matrix(Phi, "Phi")
    n = Phi.shape[0]
    if Phi.shape != (n, n):
        raise ValidationError(f"Phi must be square; got shape {Phi.shape}")
    rho = float(np.max(np.abs(np.linalg.eigvals(Phi))))
    if rho >= 1:
        raise StabilityError(f"Phi must be Schur stable for a bounded invariant set: spectral radius {rho:.6g}"
                             " >= 1")
    if not (np.isfinite(epsilon) and epsilon > 0):
        raise ValidationError(f"epsilon must be a positive number; got {epsilon}")
    if disturbance.dim != n:
        raise ValidationError(f"disturbance has dimension {disturbance.dim}; Phi needs {n}")

    if isinstance(disturbance, Box):
        return _rpi_box(Phi, disturbance, epsilon, max_terms, t0)
    if isinstance(disturbance, Polytope):
        return _rpi_polytope(Phi, disturbance, epsilon, max_terms, t0)
    raise ValidationError("disturbance must be a Box or a Polytope (H-representation); got"
                          f" {type(disturbance).__name__}")


def _power_sum_inf(Phi: np.ndarray) -> float:
    """``sum_{i>=0} ||Phi^i||_inf`` (until the terms are negligible)."""
    total, M = 0.0, np.eye(Phi.shape[0])
    for _ in range(100000):
        norm = np.abs(M).sum(axis=1).max()
        total += norm
        if norm < 1e-14 * total:
            break
        M = Phi @ M
    return total


def _rpi_box(Phi: np.ndarray, D: Box, epsilon: float, max_terms: int, t0: float) -> RPIResult:
    lo, hi = D.lower, D.upper
    if np.any(lo > 0) or np.any(hi < 0):
        raise ValidationError(f"disturbance must contain the origin; got the box [{lo.tolist()}, {hi.tolist()}]")
    if not np.allclose(lo, -hi):
        # an asymmetric box containing the origin: treat as a general polytope
        return _rpi_polytope(Phi, D, epsilon, max_terms, t0)
    w = hi.copy()
    eps_run, delta = epsilon, 0.0
    if np.any(w <= 0):
        delta = epsilon / (2.0 * _power_sum_inf(Phi))
        w = np.where(w <= 0, delta, w)
        eps_run = epsilon / 2.0
    n = Phi.shape[0]
    # F_s generators grow by Phi^i diag(w); supports along the axes accumulate as |Phi^i| w
    gens = []
    M_pos = np.zeros(n)  # h_{F_s}(e_j) (= h_{F_s}(-e_j) by symmetry)
    P = np.eye(n)  # Phi^s
    for s in range(1, max_terms + 1):
        gens.append(P * w)  # Phi^{s-1} diag(w)
        M_pos += np.abs(P) @ w
        P = Phi @ P
        # alpha(s) = max_j h_D(P^T e_j) / w_j with h_D(y) = sum |y| w
        alpha = float(np.max((np.abs(P) @ w) / w))
        M = float(M_pos.max())
        if alpha < 1 and alpha <= eps_run / (eps_run + M):
            bound = alpha / (1 - alpha) * M + (epsilon - eps_run)
            G = np.hstack(gens) / (1 - alpha)
            Z = Zonotope(np.zeros(n), G).reduced()
            return RPIResult(Z, s, alpha, epsilon, bound, delta, time.perf_counter() - t0)
    raise ValidationError(f"minimal_rpi did not reach epsilon={epsilon} within max_terms={max_terms}"
                          " (Phi is close to unstable); raise max_terms or epsilon")


def _rpi_polytope(Phi: np.ndarray, D: Polytope, epsilon: float, max_terms: int, t0: float) -> RPIResult:
    F, g = D.H, D.h
    if not np.all(np.isfinite(g)):
        raise ValidationError("disturbance polytope must be bounded (all offsets finite)")
    if np.any(g < -1e-12):
        raise ValidationError("disturbance must contain the origin: some rows have f_i^T 0 = 0 > g_i;"
                              f" offsets {g.tolist()}")
    eps_run, delta = epsilon, 0.0
    if np.any(g <= 1e-12):
        delta = epsilon / (2.0 * _power_sum_inf(Phi))
        g = g + delta * np.abs(F).sum(axis=1)
        eps_run = epsilon / 2.0
    Dp = Polytope(F, g)
    V = polytope_vertices(Dp).T  # (n, q)
    n = Phi.shape[0]
    terms = []
    M_plus = np.zeros(n)
    M_minus = np.zeros(n)
    P = np.eye(n)
    for s in range(1, max_terms + 1):
        Vi = P @ V
        terms.append(Vi)
        M_plus += Vi.max(axis=1)
        M_minus += (-Vi).max(axis=1)
        P = Phi @ P
        # alpha(s) = max_i h_D(P^T f_i) / g_i, h_D via the vertices
        alpha = float(np.max(((F @ P) @ V).max(axis=1) / g))
        M = float(max(M_plus.max(), M_minus.max()))
        if alpha < 1 and alpha <= eps_run / (eps_run + M):
            bound = alpha / (1 - alpha) * M + (epsilon - eps_run)
            Z = HullSum(tuple(t / (1 - alpha) for t in terms))
            return RPIResult(Z, s, alpha, epsilon, bound, delta, time.perf_counter() - t0)
    raise ValidationError(f"minimal_rpi did not reach epsilon={epsilon} within max_terms={max_terms}"
                          " (Phi is close to unstable); raise max_terms or epsilon")
