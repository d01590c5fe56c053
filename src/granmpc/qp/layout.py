"""Where every quantity of eq. ``modifiedocp`` lives in the QP's decision vector, and how to read a plan back.

Decision variables, per segment ``j`` with model ``(A_j, B_j, K_j)`` and ``N_j`` steps:

* nominal states ``x_nom`` (robust) or ``z`` (stochastic) at steps ``k_j .. k_j + N_j``;
* decision inputs ``nu`` (robust, ``u_nom = -K x_nom + nu``) or ``c`` (stochastic,
  ``v = -K_c z + c``) at steps ``k_j .. k_j + N_j - 1`` — the paper's sequence ``V``;
* if the projection to the next segment uses the input, one extra ``nu`` at step ``k_j + N_j``
  (the paper's ``nu_Ns``, needed "only to compute the projection");
* for a robust first segment whose tube set is enforced by a lifting (a zonotope without
  H-representation, a hull sum), the lifting variables of ``x0 - x_nom_0 in Z``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..horizon import Horizon, SegmentPlan

__all__ = ["Layout"]


@dataclass(frozen=True)
class Layout:
    """Column indices of the decision vector (built once per QP)."""

    x_cols: tuple[np.ndarray, ...]  #: per segment, (N_j + 1, n_x) columns of the nominal states
    u_cols: tuple[np.ndarray, ...]  #: per segment, (N_j, n_u) columns of the decision inputs
    u_end_cols: tuple[np.ndarray | None, ...]  #: per segment, the extra input at its last step (or None)
    lift_cols: np.ndarray  #: lifting variables of the initial set
    n_variables: int

    @classmethod
    def of(cls, horizon: Horizon, lift_size: int) -> Layout:
        col = 0
        x_cols, u_cols, u_end = [], [], []
        segs = horizon.segments
        for j, s in enumerate(segs):
            nx, nu, N = s.model.nx, s.model.nu, s.steps
            x_cols.append(np.arange(col, col + (N + 1) * nx).reshape(N + 1, nx))
            col += (N + 1) * nx
            u_cols.append(np.arange(col, col + N * nu).reshape(N, nu))
            col += N * nu
            if j < len(segs) - 1 and horizon.projections[j].uses_input:
                u_end.append(np.arange(col, col + nu))
                col += nu
            else:
                u_end.append(None)
        lift = np.arange(col, col + lift_size)
        return cls(tuple(x_cols), tuple(u_cols), tuple(u_end), lift, col + lift_size)

    def primal_shift(self) -> np.ndarray:
        """Permutation that moves every segment's states and inputs one step earlier (last repeated)."""
        perm = np.arange(self.n_variables)
        for xc, uc in zip(self.x_cols, self.u_cols):
            perm[xc[:-1].ravel()] = xc[1:].ravel()
            if uc.shape[0] > 1:
                perm[uc[:-1].ravel()] = uc[1:].ravel()
        return perm

    def plan(self, x: np.ndarray, horizon: Horizon, k: int) -> list[SegmentPlan]:
        """The nominal trajectory of every segment in the solution ``x`` of a step at absolute time ``k``."""
        out = []
        for j, (s, k0) in enumerate(zip(horizon.segments, horizon.starts)):
            X = x[self.x_cols[j]]
            U = x[self.u_cols[j]] - X[:-1] @ s.model.gain.T
            out.append(SegmentPlan(s.kind, s.model.name, k + k0 + np.arange(s.steps + 1), X, U))
        return out
