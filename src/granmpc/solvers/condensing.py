"""Condensing: the QP's equality rows eliminated once, as one reduction with its inverse.

The sparse problem ``min ½ xᵀ P x + qᵀ x, l <= A x <= u`` has equality rows ``A_e x = b`` (the dynamics, the
projections, the initial condition) whose coefficients never change; only their right-hand side does (the measured
state).  :class:`Condensation` eliminates them once:

    x = N v + x_p(b),    N an orthonormal basis of ker A_e,   x_p(b) = A_e⁺ b,

and with the Cholesky factor ``R`` of the (fixed) reduced Hessian ``Nᵀ P N = Rᵀ R`` and the change of variables
``v = R⁻¹ w`` the reduced QP is

    min ½ wᵀ w + (Tᵀ (P x_p + q))ᵀ w   s.t.   l_i - A_i x_p <= (A_i T) w <= u_i - A_i x_p,
    x = T w + x_p,   T = N R⁻¹,

a QP of identity Hessian in as many variables as the equality rows leave free.  The reduction maps the sparse
QP's numbers to the reduced one's (:meth:`particular`, :meth:`linear_cost`, :meth:`rows`, :meth:`offsets`,
:meth:`constant`) and its inverse maps a reduced solution back (:meth:`expand`); a dense back-end
(:class:`~granmpc.solvers.condensed.DAQPBackend`) only translates between them and its solver, writing the
changed rows in place.
"""

from __future__ import annotations

import numpy as np

from ..errors import ValidationError

__all__ = ["Condensation", "null_space", "inverse_factor"]


class Condensation:
    """The elimination of the equality rows ``A_e x = b`` of a QP with Hessian ``P`` and linear cost ``q``.

    Parameters
    ----------
    P : (n, n) ndarray
        The full (symmetric, dense) Hessian.
    q : (n,) ndarray
    Ae : (m_e, n) ndarray
        The equality rows (their right-hand side changes, their coefficients do not).
    """

    def __init__(self, P: np.ndarray, q: np.ndarray, Ae: np.ndarray):
        self.P, self.q = P, np.asarray(q, dtype=float)
        self.N, self.pinv = null_space(Ae)
        self.T = self.N @ inverse_factor(self.N.T @ P @ self.N)  #: ``x = T w + x_p``
        self.TtP, self.Ttq = self.T.T @ P, self.T.T @ self.q

    @property
    def size(self) -> int:
        """Variables of the reduced QP."""
        return self.T.shape[1]

    def particular(self, b: np.ndarray) -> np.ndarray:
        """``x_p(b) = A_e⁺ b``, the point every feasible ``x`` differs from by a vector of ``ker A_e``."""
        return self.pinv @ b

    def linear_cost(self, xp: np.ndarray) -> np.ndarray:
        """The reduced QP's linear cost ``Tᵀ (P x_p + q)``."""
        return self.TtP @ xp + self.Ttq

    def constant(self, xp: np.ndarray) -> float:
        """The sparse objective's part that does not depend on ``w`` (so a reduced objective is the sparse one)."""
        return float(0.5 * xp @ (self.P @ xp) + self.q @ xp)

    def rows(self, Ain: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The reduced rows ``A_i T`` of inequality rows ``A_i``."""
        return np.matmul(Ain, self.T, out=out)

    def offsets(self, Ain: np.ndarray, xp: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``A_i x_p``, by which the rows' bounds move."""
        return np.matmul(Ain, xp, out=out)

    def expand(self, w: np.ndarray, xp: np.ndarray) -> np.ndarray:
        """The inverse: the sparse QP's ``x = T w + x_p`` of a reduced solution ``w``."""
        x = self.T @ w
        x += xp
        return x


def null_space(Ae: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """An orthonormal basis of ``ker Ae`` and the pseudo-inverse ``Ae⁺`` (one SVD)."""
    n = Ae.shape[1]
    if Ae.shape[0] == 0:
        return np.eye(n), np.zeros((n, 0))
    U, s, Vt = np.linalg.svd(Ae)
    rank = int(np.sum(s > 1e-10 * max(1.0, s.max(initial=0.0))))
    N = Vt[rank:].T
    pinv = Vt[:rank].T @ np.diag(1.0 / s[:rank]) @ U[:, :rank].T
    if N.shape[1] == 0:
        raise ValidationError("DAQP back-end: the equality rows fix every variable (nothing left to optimise)")
    return N, pinv


def inverse_factor(H: np.ndarray) -> np.ndarray:
    """``R⁻¹`` of the Cholesky factor ``H = Rᵀ R`` of the reduced Hessian (which must be positive definite)."""
    import scipy.linalg as sla

    H = 0.5 * (H + H.T)
    try:
        R = sla.cholesky(H, lower=False)
    except np.linalg.LinAlgError as exc:
        raise ValidationError("DAQP back-end: the cost is not positive definite on the variables left after the"
                              " equality rows (every input and the initial nominal state must carry cost);"
                              " use solver 'piqp'") from exc
    cond = np.linalg.cond(R)
    if not np.isfinite(cond) or cond > 1e7:
        raise ValidationError(f"DAQP back-end: the reduced cost is ill-conditioned (condition of its factor"
                              f" {cond:.3g} > 1e7, e.g. lifting variables of the tube set); use solver 'piqp'")
    return sla.solve_triangular(R, np.eye(R.shape[0]), lower=False)
