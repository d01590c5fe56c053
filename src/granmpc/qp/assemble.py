"""Assembly of the QP of eq. (21): cost, initial set, dynamics, projections and bounds.

Each block is one short function that appends its entries and rows to a :class:`Rows`
accumulator; the order of the calls in :class:`~granmpc.qp.problem.HorizonQP` fixes the row order.
All numbers here are set-up work, done once per QP.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import scipy.sparse as sp

from ..constraints import LinearRows
from ..errors import ValidationError
from ..horizon import Horizon, SegmentKind
from ..sets import HullSum, Polytope, Zonotope
from ..settings import HANDOVER_PENALTY, LIFT_REGULARISATION
from ..tightening import ChanceMargin, RobustTightening, quantile
from .layout import Layout

__all__ = ["Entries", "Rows", "InitialForm", "InitialSet", "initial_set", "paired_facets", "cost", "dynamics",
           "projections", "bounds", "handover_rows"]


class Entries:
    """COO accumulator that remembers where each entry lands in the CSC data array."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.count = 0

    def add(self, rows, cols, vals) -> np.ndarray:
        """Entries at ``(rows, cols)``; returns their ids (positions in the order of addition)."""
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        vals = np.broadcast_to(np.asarray(vals, dtype=float), rows.shape).ravel()
        ids = np.arange(self.count, self.count + rows.size)
        self.rows.append(rows)
        self.cols.append(cols)
        self.vals.append(vals.copy())
        self.count += rows.size
        return ids

    def block(self, row0: int, cols: np.ndarray, M: np.ndarray) -> np.ndarray:
        """The non-zeros of a dense block ``M`` at rows ``row0..`` and the given columns."""
        M = np.atleast_2d(M)
        r, c = np.nonzero(M != 0)
        return self.add(row0 + r, np.asarray(cols)[c], M[r, c])

    def quad(self, rows: np.ndarray, cols: np.ndarray, M: np.ndarray) -> None:
        """A cost block ``M`` at the given row and column indices (non-zeros only)."""
        M = np.atleast_2d(M)
        r, c = np.nonzero(M != 0)
        if r.size:
            self.add(np.asarray(rows)[r], np.asarray(cols)[c], M[r, c])

    def _arrays(self):
        if not self.rows:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0)
        return np.concatenate(self.rows), np.concatenate(self.cols), np.concatenate(self.vals)

    def summed(self, shape: tuple[int, int]) -> sp.csc_matrix:
        """The matrix with duplicate entries summed (the cost Hessian)."""
        rows, cols, vals = self._arrays()
        M = sp.coo_matrix((vals, (rows, cols)), shape=shape).tocsc()
        M.sum_duplicates()
        return M

    def pattern(self, shape: tuple[int, int]) -> tuple[sp.csc_matrix, np.ndarray]:
        """The CSC matrix and, per entry id, its position in ``data`` (duplicates are an error)."""
        rows, cols, vals = self._arrays()
        order = np.lexsort((rows, cols))  # CSC order: by column, then row
        key = cols[order] * shape[0] + rows[order]
        if np.any(np.diff(key) == 0):
            raise RuntimeError("duplicate entry in the constraint matrix pattern")  # pragma: no cover
        indptr = np.zeros(shape[1] + 1, dtype=np.int64)
        np.add.at(indptr, cols + 1, 1)
        indptr = np.cumsum(indptr)
        M = sp.csc_matrix((vals[order], rows[order], indptr), shape=shape)
        position = np.empty(order.size, dtype=np.int64)
        position[order] = np.arange(order.size)
        return M, position


class Rows:
    """Constraint rows ``l <= A y <= u`` in the making."""

    def __init__(self) -> None:
        self.entries = Entries()
        self.lower: list[float] = []
        self.upper: list[float] = []

    @property
    def count(self) -> int:
        return len(self.lower)

    def add(self, count: int, lower, upper) -> np.ndarray:
        """``count`` new rows with the given bounds (broadcast); returns their indices."""
        r = np.arange(self.count, self.count + count)
        self.lower.extend(np.broadcast_to(lower, (count,)).tolist())
        self.upper.extend(np.broadcast_to(upper, (count,)).tolist())
        return r

    def block(self, row0: int, cols, M) -> np.ndarray:
        return self.entries.block(row0, cols, M)


# ---------------------------------------------------------------------------------------------- initial set
class InitialForm(StrEnum):
    """How ``x0 - x_nom_0 in Z`` (or ``z_0 = x0``) is written."""

    EQUAL = "equal"  #: stochastic first segment: z_0 = x0 (e_0 = 0, paper Assumption 2)
    LIFTED = "lifted"  #: x_nom_0 + G lam = x0 - c with lam in a simple set (zonotope or hull sum)
    POLYTOPE = "polytope"  #: H x0 - h <= H x_nom_0 <= H x0 + g (H-representation of Z, opposite facets paired)


@dataclass(frozen=True)
class InitialSet:
    """The tube set ``Z`` of the initial constraint in the form the QP enforces it."""

    form: InitialForm
    Z: object = None
    H: np.ndarray | None = None
    h: np.ndarray | None = None
    g: np.ndarray | None = None  #: polytope: the opposite facet's offset of each row (inf where there is none)
    offset: np.ndarray | None = None

    @property
    def lift_size(self) -> int:
        if self.form is not InitialForm.LIFTED:
            return 0
        if isinstance(self.Z, Zonotope):
            return self.Z.order
        return sum(p.shape[1] for p in self.Z.points)

    def bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bounds ``(l, u)`` of the initial rows for the measured state ``x0``.

        No back-off: the tube needs ``x0 - x_nom_0 in Z`` itself, and an adversary can drive the
        error onto ``Z``'s boundary, where a tightened ``Z`` would leave no nominal start at all.
        """
        if self.form is InitialForm.EQUAL:
            return x0, x0
        if self.form is InitialForm.LIFTED:
            return x0 - self.offset, x0 - self.offset
        Hx = self.H @ x0
        return Hx - self.h, Hx + self.g


def initial_set(horizon: Horizon, tightening: dict[int, RobustTightening]) -> InitialSet:
    """The form of the initial constraint (an exact H-representation of ``Z`` when there is one)."""
    first = horizon.segments[0]
    if first.kind is SegmentKind.STOCHASTIC or tightening[0].growing:  # (growing: the nominal start is x0 itself)
        return InitialSet(InitialForm.EQUAL)
    Z = tightening[0].Z
    P = Z.to_polytope() if isinstance(Z, Zonotope) else Z if isinstance(Z, Polytope) else None
    if P is not None:
        # exact and free of the degenerate lifting variables (better conditioned QP)
        fin = np.isfinite(P.h)
        H, h, g = paired_facets(P.H[fin], P.h[fin])
        return InitialSet(InitialForm.POLYTOPE, P, H, h, g)
    if isinstance(Z, Zonotope):
        return InitialSet(InitialForm.LIFTED, Z, offset=Z.center)
    if isinstance(Z, HullSum):
        return InitialSet(InitialForm.LIFTED, Z, offset=np.zeros(first.model.nx))
    raise ValidationError(f"tube set of type {type(Z).__name__} cannot be enforced in the QP")


def paired_facets(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``H x <= h`` as two-sided rows ``-g <= H' x <= h'``: a facet whose exact negative is also a facet (every
    facet of a zonotope, e.g. ``Z``) joins it in one row, so the QP has half the rows, the same set.

    Returns ``(H', h', g)`` with ``g = inf`` for a row without its opposite.  Only exact negatives are paired
    (``-0.0`` counts as ``0.0``), so nothing is rounded.
    """
    first: dict[bytes, int] = {}
    keep, opposite = [], []
    for i, row in enumerate(H + 0.0):
        j = first.get((-row + 0.0).tobytes())
        if j is not None and opposite[j] is None:
            opposite[j] = i
            continue
        first.setdefault(row.tobytes(), len(keep))
        keep.append(i)
        opposite.append(None)
    g = np.array([np.inf if o is None else h[o] for o in opposite], dtype=float)
    return H[keep], h[keep], g


def initial_rows(R: Rows, init: InitialSet, layout: Layout, nx: int) -> np.ndarray:
    """Rows of the initial constraint (bounds written per step by :meth:`InitialSet.bounds`)."""
    x0c = layout.x_cols[0][0]
    if init.form is InitialForm.POLYTOPE:
        rows = R.add(init.H.shape[0], -np.inf, np.inf)
        R.block(rows[0], x0c, init.H)
        return rows
    rows = R.add(nx, 0.0, 0.0)
    R.block(rows[0], x0c, np.eye(nx))
    if init.form is InitialForm.EQUAL:
        return rows
    lift = layout.lift_cols
    if isinstance(init.Z, Zonotope):
        R.block(rows[0], lift, init.Z.generators)
        R.entries.add(R.add(init.Z.order, -1.0, 1.0), lift, 1.0)
        return rows
    R.block(rows[0], lift, np.hstack(init.Z.points))  # convex weights of each hull
    start = 0
    for p in init.Z.points:
        cols = lift[start:start + p.shape[1]]
        r = R.add(1, 1.0, 1.0)
        R.entries.add(np.full(cols.size, r[0]), cols, 1.0)
        start += p.shape[1]
    R.entries.add(R.add(lift.size, 0.0, np.inf), lift, 1.0)
    return rows


# ---------------------------------------------------------------------------------------------- cost
def cost(horizon: Horizon, layout: Layout) -> tuple[sp.csc_matrix, np.ndarray, float]:
    """``(P, q, constant)`` of the objective of eq. (21): ``½ yᵀ P y + qᵀ y + constant``."""
    Pb = Entries()
    q = np.zeros(layout.n_variables)
    const = 0.0
    segs = horizon.segments
    for j, s in enumerate(segs):
        c, K = s.cost, s.model.gain
        Qx, Qxu = c.Q + K.T @ c.R @ K, -K.T @ c.R
        for xc, uc in zip(layout.x_cols[j][:-1], layout.u_cols[j]):
            _stage(Pb, xc, uc, 2 * Qx, 2 * Qxu, 2 * c.R)
            q[xc] += -2 * c.Q @ c.reference
            const += float(c.reference @ c.Q @ c.reference)
        if layout.u_end_cols[j] is not None:
            # nu_Ns only feeds the projection: its input is costed once, by the next segment's first stage
            # (paper eq. (21)); components the projection ignores get a regularisation (else free)
            Mu = horizon.projections[j].matrix[:, s.model.nx:]
            free = layout.u_end_cols[j][~np.any(Mu != 0, axis=0)]
            if free.size:
                Pb.add(free, free, 2 * LIFT_REGULARISATION)
    last = segs[-1].cost
    xN = layout.x_cols[-1][-1]
    Pb.quad(xN, xN, 2 * last.terminal)
    q[xN] += -2 * last.terminal @ last.reference
    const += float(last.reference @ last.terminal @ last.reference)
    if layout.lift_cols.size:
        Pb.add(layout.lift_cols, layout.lift_cols, 2 * LIFT_REGULARISATION)
    if layout.hand_overs:
        # the hand-over's slack: an exact penalty (its weight, in units of the Hessian's largest diagonal entry,
        # above the rows' multipliers) with a quadratic term that keeps the Hessian positive definite
        P0 = Pb.summed((layout.n_variables, layout.n_variables))
        scale = float(max(np.abs(P0.diagonal()).max(initial=0.0), 1.0))
        for h in layout.hand_overs:
            q[h.slack_col] = HANDOVER_PENALTY * scale
            Pb.add([h.slack_col], [h.slack_col], 2 * scale)
            if h.own_input:  # nu_Ns only enters the hand-over rows: a regularisation, as for the lifting
                Pb.add(h.u_cols, h.u_cols, 2 * LIFT_REGULARISATION)
    return Pb.summed((layout.n_variables, layout.n_variables)), q, const


def _stage(Pb: Entries, xc, uc, Pxx, Pxu, Puu) -> None:
    Pb.quad(xc, xc, Pxx)
    Pb.quad(xc, uc, Pxu)
    Pb.quad(uc, xc, Pxu.T)
    Pb.quad(uc, uc, Puu)


# ---------------------------------------------------------------------------------------------- equalities
def dynamics(R: Rows, horizon: Horizon, layout: Layout) -> None:
    """``x_{i+1} - Phi x_i - B nu_i = 0`` per segment (paper eq. (5b), eq. (13a))."""
    for j, s in enumerate(horizon.segments):
        m = s.model
        for i in range(s.steps):
            r = R.add(m.nx, 0.0, 0.0)
            R.block(r[0], layout.x_cols[j][i + 1], np.eye(m.nx))
            R.block(r[0], layout.x_cols[j][i], -m.Phi)
            R.block(r[0], layout.u_cols[j][i], -m.B)


def projections(R: Rows, horizon: Horizon, layout: Layout) -> None:
    """``(z, v)_Ns = Proj(x_nom, -K x_nom + nu)_Ns`` and ``c_Ns = v_Ns + K_c z_Ns`` (eq. (21f), eq. (21g))."""
    segs = horizon.segments
    for j, P in enumerate(horizon.projections):
        dst = segs[j + 1].model
        (Px, Pu), (Qx, Qu), K = P.state_part, P.input_part, segs[j].model.gain
        xe, ue = layout.x_cols[j][-1], layout.u_end_cols[j]
        z0, c0 = layout.x_cols[j + 1][0], layout.u_cols[j + 1][0]
        # z0 - (Px - Pu K) x_end - Pu nu_end = 0
        r = R.add(dst.nx, 0.0, 0.0)
        R.block(r[0], z0, np.eye(dst.nx))
        R.block(r[0], xe, -(Px - Pu @ K))
        if ue is not None:
            R.block(r[0], ue, -Pu)
        # -K_c z0 + c0 - (Qx - Qu K) x_end - Qu nu_end = 0
        r = R.add(dst.nu, 0.0, 0.0)
        R.block(r[0], c0, np.eye(dst.nu))
        R.block(r[0], np.concatenate([z0, xe]), np.hstack([-dst.gain, -(Qx - Qu @ K)]))
        if ue is not None:
            R.block(r[0], ue, -Qu)


# ---------------------------------------------------------------------------------------------- bounds
@dataclass(frozen=True)
class SegmentBounds:
    """Tightened state, input and rate rows of one segment (per-step state bounds; the input and rate bounds the same
    at every step, or per step — ``(N_j, rows)``, ``(N_j - 1, rows)`` — for the growing tightening)."""

    X: LinearRows
    x_lower: np.ndarray  #: (N_j + 1, rows)
    x_upper: np.ndarray
    U: LinearRows
    u_lower: np.ndarray
    u_upper: np.ndarray
    rate: LinearRows
    rate_lower: np.ndarray
    rate_upper: np.ndarray


def segment_bounds(horizon: Horizon, j: int, tightening: dict[int, RobustTightening],
                   covariances: dict[int, np.ndarray]) -> SegmentBounds:
    """Robust rows tightened by the tube (eq. (10)), stochastic state rows by the chance margin."""
    s = horizon.segments[j]
    m = s.model
    X = LinearRows.from_set(s.state_set, m.nx)
    U = LinearRows.from_set(s.input_set, m.nu)
    Rr = LinearRows.from_set(s.input_rate, m.nu)
    if s.kind is SegmentKind.ROBUST:
        X, xlo, xhi, U, ulo, uhi, Rr, rlo, rhi = tightening[j].fitted_rows(X, U, Rr, m, j)
        # per step (the same bounds at every step, or step i's own for the growing tightening)
        xlo, xhi = (np.broadcast_to(v, (s.steps + 1, X.count)).copy() for v in (xlo, xhi))
        return SegmentBounds(X, xlo, xhi, U, ulo, uhi, Rr, rlo, rhi)
    marg = ChanceMargin(quantile(horizon.segment_risk(j)), covariances[j]).grid(X.N)
    # inputs: the nominal input constraint, as in the paper
    return SegmentBounds(X, X.lower + marg, X.upper - marg, U, U.lower, U.upper, Rr, Rr.lower, Rr.upper)


def bounds(R: Rows, horizon: Horizon, layout: Layout, b: SegmentBounds, j: int) -> None:
    """The rows of :func:`segment_bounds` at every step of segment ``j``.

    Inputs and rates at the segment's own steps ``k_j .. k_j + N_j - 1`` only: the extra ``nu_Ns`` at its
    end is bounded, as the next segment's first input, by that segment's rows (the paper's robust
    bounds hold for ``k <= Ns - 1``).
    """
    K = horizon.segments[j].model.gain
    if b.X.count:
        for i, xc in enumerate(layout.x_cols[j]):
            r = R.add(b.X.count, b.x_lower[i], b.x_upper[i])
            R.block(r[0], xc, b.X.N)
    steps = list(zip(layout.x_cols[j][:-1], layout.u_cols[j]))
    # (one row of bounds per step: the same at every step, or per step for the growing tightening)
    ulo, uhi = (np.broadcast_to(v, (len(steps), b.U.count)) for v in (b.u_lower, b.u_upper))
    rlo, rhi = (np.broadcast_to(v, (max(len(steps) - 1, 0), b.rate.count)) for v in (b.rate_lower, b.rate_upper))
    if b.U.count:
        for (xc, uc), lo, hi in zip(steps, ulo, uhi):
            r = R.add(b.U.count, lo, hi)
            R.block(r[0], np.concatenate([xc, uc]), np.hstack([-b.U.N @ K, b.U.N]))
    if b.rate.count:
        N = b.rate.N
        for (xa, ua), (xb, ub), lo, hi in zip(steps[:-1], steps[1:], rlo, rhi):
            r = R.add(b.rate.count, lo, hi)
            R.block(r[0], np.concatenate([xb, ub, xa, ua]), np.hstack([-N @ K, N, N @ K, -N]))


def handover_rows(R: Rows, horizon: Horizon, layout: Layout, tightening: dict[int, RobustTightening]) -> np.ndarray:
    """The soft hand-over rows of every robust segment followed by a stochastic one; returns the slacks' rows.

    The detailed extension ``x̄_{Ns+1} = Phi x̄_Ns + B nu_Ns`` (an equality), and with one slack ``s >= 0`` per
    segment the robust rows of that step: ``x̄_{Ns+1}`` in the tightened ``X``, ``ū_Ns = -K x̄_Ns + nu_Ns`` in the
    tightened ``U`` and its rate from ``ū_{Ns-1}`` in the tightened rate set (eq. (10)), each side of a
    row moved by ``s`` (its obstacle rows, in :func:`~granmpc.qp.obstacles.obstacle_rows`, likewise).  What the
    next step's robust segment inherits when the shifted plan moves one step on.
    """
    slack_rows = []
    for h in layout.hand_overs:
        j = h.segment
        m = horizon.segments[j].model
        K, xe, ue = m.gain, layout.x_cols[j][-1], h.u_cols
        r = R.add(m.nx, 0.0, 0.0)
        R.block(r[0], h.x_cols, np.eye(m.nx))
        R.block(r[0], xe, -m.Phi)
        R.block(r[0], ue, -m.B)
        b = segment_bounds(horizon, j, tightening, {})
        _soft(R, h.x_cols, b.X.N, b.x_lower[-1], b.x_upper[-1], h.slack_col)
        _soft(R, np.concatenate([xe, ue]), np.hstack([-b.U.N @ K, b.U.N]), b.u_lower, b.u_upper, h.slack_col)
        if b.rate.count:
            N = b.rate.N
            xa, ua = layout.x_cols[j][-2], layout.u_cols[j][-1]
            _soft(R, np.concatenate([xe, ue, xa, ua]), np.hstack([-N @ K, N, N @ K, -N]), b.rate_lower,
                  b.rate_upper, h.slack_col)
        s = R.add(1, 0.0, np.inf)
        R.entries.add(s, [h.slack_col], 1.0)
        slack_rows.append(s)
    return np.concatenate(slack_rows or [np.zeros(0, int)]).astype(np.int64)


def _soft(R: Rows, cols: np.ndarray, M: np.ndarray, lower: np.ndarray, upper: np.ndarray, slack: int) -> None:
    """Rows ``lower - s <= M y`` and ``M y - s <= upper`` (only the finite sides)."""
    M = np.atleast_2d(M)
    for sign, bound in ((1.0, upper), (-1.0, -np.asarray(lower, dtype=float))):
        bound = np.broadcast_to(np.asarray(bound, dtype=float), (M.shape[0],))
        keep = np.isfinite(bound)
        if not keep.any():
            continue
        r = R.add(int(keep.sum()), -np.inf, bound[keep])
        R.block(r[0], cols, sign * M[keep])
        R.entries.add(r, np.full(r.size, slack), -1.0)
