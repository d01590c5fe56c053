"""Where every quantity of eq. (21) lives in the QP's decision vector, and how to read a plan back.

Decision variables, per segment ``j`` with model ``(A_j, B_j, K_j)`` and ``N_j`` steps:

* nominal states ``x_nom`` (robust) or ``z`` (stochastic) at steps ``k_j .. k_j + N_j``;
* decision inputs ``nu`` (robust, ``u_nom = -K x_nom + nu``) or ``c`` (stochastic,
  ``v = -K_c z + c``) at steps ``k_j .. k_j + N_j - 1`` — the paper's sequence ``V``;
* if the projection to the next segment uses the input, one extra ``nu`` at step ``k_j + N_j``
  (the paper's ``nu_Ns``, needed "only to compute the projection");
* for a robust first segment whose tube set is enforced by a lifting (a zonotope without
  H-representation, a hull sum), the lifting variables of ``x0 - x_nom_0 in Z``;
* with the hand-over (:attr:`~granmpc.options.Formulation.handover`), per robust segment followed by a
  stochastic one: the detailed extension ``x_nom_{Ns+1}``, its input ``nu_Ns`` (the projection's extra
  input where there is one) and one slack of the soft hand-over rows (:class:`HandOver`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..horizon import Horizon, SegmentKind, SegmentPlan

__all__ = ["Layout", "HandOver", "handover_segments"]


def handover_segments(horizon: Horizon) -> list[int]:
    """The robust segments followed by a stochastic one (where a hand-over applies)."""
    segs = horizon.segments
    return [j for j in range(len(segs) - 1)
            if segs[j].kind is SegmentKind.ROBUST and segs[j + 1].kind is SegmentKind.STOCHASTIC]


@dataclass(frozen=True)
class HandOver:
    """Columns of the hand-over of robust segment ``segment`` to the stochastic segment after it."""

    segment: int
    x_cols: np.ndarray  #: (n_x,) the detailed extension x_nom_{Ns+1} = Phi x_nom_Ns + B nu_Ns
    u_cols: np.ndarray  #: (n_u,) nu_Ns (shared with the projection where it uses the input)
    slack_col: int  #: the slack of every hand-over row of this segment (an exact l-infinity penalty)
    own_input: bool  #: ``u_cols`` are the hand-over's own (not the projection's extra input)


@dataclass(frozen=True)
class Layout:
    """Column indices of the decision vector (built once per QP)."""

    x_cols: tuple[np.ndarray, ...]  #: per segment, (N_j + 1, n_x) columns of the nominal states
    u_cols: tuple[np.ndarray, ...]  #: per segment, (N_j, n_u) columns of the decision inputs
    u_end_cols: tuple[np.ndarray | None, ...]  #: per segment, the extra input at its last step (or None)
    lift_cols: np.ndarray  #: lifting variables of the initial set
    n_variables: int
    hand_overs: tuple[HandOver, ...] = ()  #: the hand-over columns (empty unless asked for)

    @classmethod
    def of(cls, horizon: Horizon, lift_size: int, handover: bool = False) -> Layout:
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
        col += lift_size
        hands = []
        for j in (handover_segments(horizon) if handover else ()):
            m = segs[j].model
            xh = np.arange(col, col + m.nx)
            col += m.nx
            own = u_end[j] is None
            if own:
                uh = np.arange(col, col + m.nu)
                col += m.nu
            else:
                uh = u_end[j]
            hands.append(HandOver(j, xh, uh, col, own))
            col += 1
        return cls(tuple(x_cols), tuple(u_cols), tuple(u_end), lift, col, tuple(hands))

    def primal_shift(self) -> np.ndarray:
        """Permutation that moves every segment's states and inputs one step earlier (last repeated)."""
        perm = np.arange(self.n_variables)
        for xc, uc in zip(self.x_cols, self.u_cols):
            perm[xc[:-1].ravel()] = xc[1:].ravel()
            if uc.shape[0] > 1:
                perm[uc[:-1].ravel()] = uc[1:].ravel()
        for h in self.hand_overs:  # the robust segment's new last step is the extension it handed over
            perm[self.x_cols[h.segment][-1]] = h.x_cols
            perm[self.u_cols[h.segment][-1]] = h.u_cols
        return perm

    def plan(self, x: np.ndarray, horizon: Horizon, k: int) -> list[SegmentPlan]:
        """The nominal trajectory of every segment in the solution ``x`` of a step at absolute time ``k``."""
        out = []
        for j, (s, k0) in enumerate(zip(horizon.segments, horizon.starts)):
            X = x[self.x_cols[j]]
            U = x[self.u_cols[j]] - X[:-1] @ s.model.gain.T
            out.append(SegmentPlan(s.kind, s.model.name, k + k0 + np.arange(s.steps + 1), X, U))
        for h in self.hand_overs:
            p, gain = out[h.segment], horizon.segments[h.segment].model.gain
            p.handover_state, p.handover_input = x[h.x_cols], x[h.u_cols] - gain @ p.states[-1]
        return out
