"""Constraint tightening of the robust and stochastic segments (paper Section 3).

Robust (tube) segments, paper eq. ``tightcons``: a row ``n^T y <= c`` on the true quantity
becomes ``n^T y_nom <= c - h_S(n)`` on the nominal one, where ``S`` is the set the error
``y - y_nom`` lives in:

* states: ``S = Z``;
* inputs (``u = u_nom - K e`` with granmpc's ``u = -K x + nu``): ``S = -K Z``;
* input rates (``e_k - e_{k-1} = (Phi - I) e_{k-1} + d``): ``S = -K (Phi - I) Z ⊕ -K D``;
* positions (obstacle halfspaces): ``S = C Z`` with ``C`` the position selection.

Stochastic segments, paper eqs. ``probeq``-``probeq_analytic``: ``Pr(n^T xi <= c) >= p`` with
``xi = z + e``, ``e ~ N(0, Sigma_k)`` becomes

    n^T z <= c - Phi^{-1}(p) sqrt(n^T Sigma_k n),

identical to the paper's ``sqrt(2 n^T Sigma n) erfinv(2p - 1)``.  ``Sigma_k`` follows eq.
``propagation``.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erfinv
from scipy.stats import norm

from ._validate import check_probability
from .sets import ConvexSet, Zonotope

__all__ = ["quantile", "paper_quantile", "stochastic_margin", "robust_margin", "ellipse_enlargement",
           "error_input_set", "error_rate_set"]


def quantile(p: float) -> float:
    """``Phi^{-1}(p)``, the standard normal quantile."""
    return float(norm.ppf(check_probability(p)))


def paper_quantile(p: float) -> float:
    """The paper's form ``sqrt(2) erfinv(2p - 1)`` (equal to :func:`quantile`)."""
    return float(np.sqrt(2.0) * erfinv(2.0 * check_probability(p) - 1.0))


def stochastic_margin(p: float, Sigma: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``Phi^{-1}(p) sqrt(n^T Sigma n)`` for each normal (rows) — or per step when ``Sigma`` is (k, d, d)."""
    n = np.atleast_2d(normals)
    S = np.asarray(Sigma, dtype=float)
    if S.ndim == 2:
        var = np.einsum("ij,jk,ik->i", n, S, n)
    else:
        var = np.einsum("ij,ijk,ik->i", n, S, n)
    return quantile(p) * np.sqrt(np.maximum(var, 0.0))


def robust_margin(S: ConvexSet, normals: np.ndarray) -> np.ndarray:
    """``h_S(n)`` for each normal (rows)."""
    return np.atleast_1d(S.support(np.atleast_2d(normals)))


def error_input_set(Z: Zonotope, K: np.ndarray):
    """Set of the input error ``u - u_nom = -K e``, ``e in Z``."""
    return Z.linear_map(-K)


def error_rate_set(Z: Zonotope, D: ConvexSet, Phi: np.ndarray, K: np.ndarray):
    """Set of the input-rate error ``-K (Phi - I) e - K d`` (``e in Z``, ``d in D``)."""
    a = Z.linear_map(-K @ (Phi - np.eye(Phi.shape[0])))
    if isinstance(D, Zonotope):
        return a.minkowski_sum(D.linear_map(-K))
    from .sets import Box

    if isinstance(D, Box):
        return a.minkowski_sum(D.as_zonotope().linear_map(-K)) if np.any(D.upper > D.lower) else a
    return _SumSet(a, D, -K)


class _SumSet(ConvexSet):
    """``A ⊕ M D`` through support functions only."""

    def __init__(self, A: ConvexSet, D: ConvexSet, M: np.ndarray):
        self.A, self.D, self.M = A, D, M
        self.dim = A.dim

    def support(self, directions):
        d = np.atleast_2d(directions)
        out = self.A.support(d) + self.D.support(d @ self.M)
        return out[0] if np.ndim(directions) == 1 else out


def ellipse_enlargement(Z, coordinates=None) -> tuple[float, bool]:
    """The paper's simplified robust ellipse: enlarge by ``max ||z||_2`` over ``Z`` (Section 4.1).

    ``coordinates=None`` measures the full state (what reproduces the paper's 2.10);
    passing the position indices measures the positional part only.
    """
    return Z.max_norm(coordinates)
