"""The sparse QP of one horizon (paper eq. ``modifiedocp``): built once, updated in place.

Decision variables, per segment ``j`` with model ``(A_j, B_j, K_j)`` and ``N_j`` steps:

* nominal states ``x_nom`` (robust) or ``z`` (stochastic) at steps ``k_j .. k_j + N_j``;
* decision inputs ``nu`` (robust, ``u_nom = -K x_nom + nu``) or ``c`` (stochastic,
  ``v = -K_c z + c``) at steps ``k_j .. k_j + N_j - 1`` — the paper's sequence ``V``;
* if the projection to the next segment uses the input, one extra ``nu`` at step ``k_j + N_j``
  (the paper's ``nu_Ns``, needed "only to compute the projection");
* for a robust first segment, the lifting variables of ``x0 - x_nom_0 in Z``: ``lam in [-1, 1]^m``
  with ``x0 - x_nom_0 = G lam`` (zonotope ``Z``, exact), or the convex weights of a
  :class:`~granmpc.sets.HullSum`; an H-polytope ``Z`` needs no lifting.

The initial nominal state ``x_nom_0`` is thus a decision variable, as in the paper (Mayne, Seron
& Raković 2005).  Constraint rows (``l <= A y <= u``): initial set, dynamics (eq.
``nominalsys``/``decomp``), projections, tightened state/input/rate rows and one row per
(segment, step, obstacle) for the linearised obstacle halfspace.  The pattern of ``P`` and ``A``
is fixed at construction; per step only ``l``/``u`` of the initial rows change, and per
sequential-convex iteration the obstacle rows' coefficients (``A`` data) and bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .constraints import LinearRows, Obstacle
from .errors import ValidationError
from .horizon import ROBUST, STOCHASTIC, Horizon
from .invariant import RPIResult, minimal_rpi
from .sets import ConvexSet, HullSum, Polytope, Zonotope
from .tightening import error_input_set, error_rate_set, quantile

__all__ = ["HorizonQP", "RobustTightening", "ObstacleRows"]

#: regularisation on the lifting variables of ``x0 - x_nom_0 in Z`` (they are not unique)
LIFT_REGULARISATION = 1e-8


class _Builder:
    """COO accumulator that remembers where each entry lands in the CSC data array."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.count = 0

    def add(self, rows, cols, vals) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.int64).ravel()
        cols = np.asarray(cols, dtype=np.int64).ravel()
        vals = np.broadcast_to(np.asarray(vals, dtype=float), rows.shape).ravel()
        ids = np.arange(self.count, self.count + rows.size)
        self.rows.append(rows)
        self.cols.append(cols)
        self.vals.append(vals.copy())
        self.count += rows.size
        return ids

    def block(self, row0: int, cols: np.ndarray, M: np.ndarray, keep_zeros: bool = False) -> np.ndarray:
        """Dense block ``M`` at rows ``row0..`` and the given column indices."""
        M = np.atleast_2d(M)
        r, c = np.nonzero(np.ones_like(M, dtype=bool) if keep_zeros else M != 0)
        return self.add(row0 + r, np.asarray(cols)[c], M[r, c])

    def build(self, shape: tuple[int, int], sum_duplicates: bool = False) -> tuple[sp.csc_matrix, np.ndarray]:
        rows = np.concatenate(self.rows) if self.rows else np.zeros(0, dtype=np.int64)
        cols = np.concatenate(self.cols) if self.cols else np.zeros(0, dtype=np.int64)
        vals = np.concatenate(self.vals) if self.vals else np.zeros(0)
        if sum_duplicates:
            M = sp.coo_matrix((vals, (rows, cols)), shape=shape).tocsc()
            M.sum_duplicates()
            return M, np.zeros(0, dtype=np.int64)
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


@dataclass(frozen=True)
class RobustTightening:
    """What a robust segment is tightened with: the tube set ``Z`` (and how it was obtained).

    By default the nominal constraints are computed from ``Z`` (paper Section 3.1:
    ``X ⊖ Z``, ``U ⊖ K Z`` and the obstacle halfspaces moved by ``h_{CZ}``).  Published or
    hand-made tightened constraints can be given instead; ``Z`` is then still the set of the
    initial constraint ``x_0 - x_nom_0 ∈ Z`` and of the tube feedback, and the given values
    replace the computed ones unchanged (no further tightening).

    Parameters
    ----------
    Z : ConvexSet
        Tube set (robust positively invariant for ``Phi`` and the disturbance).
    rpi : RPIResult, optional
        How ``Z`` was computed.
    state_set, input_set, rate_set : Box or Polytope, optional
        Tightened nominal state set, nominal input set (on ``u_nom = -K x_nom + nu``) and input-rate set.
    obstacles : dict {obstacle name: Obstacle}, optional
        Geometry the nominal positions must avoid, used without further margin (e.g. the
        paper's enlarged ellipse ``a = b = 2.10`` and box).  Obstacles not named keep the
        computed margin.
    """

    Z: ConvexSet
    rpi: RPIResult | None = None
    state_set: ConvexSet | None = None
    input_set: ConvexSet | None = None
    rate_set: ConvexSet | None = None
    obstacles: dict | None = None

    @classmethod
    def compute(cls, model, epsilon: float = 1e-4) -> RobustTightening:
        res = minimal_rpi(model.Phi, model.disturbance, epsilon)
        return cls(res.Z, res)


@dataclass
class ObstacleRows:
    """Rows of one (segment, obstacle) pair: one halfspace per predicted step."""

    segment: int
    obstacle: Obstacle  # geometry used for linearisation (possibly enlarged)
    source: Obstacle  # the user's obstacle
    rows: np.ndarray  # constraint row indices (k,)
    data_ids: np.ndarray  # positions of the coefficients in A.data (k, d)
    cols: np.ndarray  # variable columns of the positions (k, d)
    steps: np.ndarray  # step offsets within the horizon (k,)
    kind: str
    margin_gens: np.ndarray | None = None  # robust: generators of C Z (d, m)
    margin_set: ConvexSet | None = None  # robust, non-zonotope Z
    cov: np.ndarray | None = None  # stochastic: per step position covariance (k, d, d)
    quantile: float = 0.0

    def margins(self, normals: np.ndarray) -> np.ndarray:
        if self.kind == ROBUST:
            if self.margin_gens is not None:
                return np.abs(normals @ self.margin_gens).sum(axis=1)
            if self.margin_set is not None:
                return np.atleast_1d(self.margin_set.support(normals))
            return np.zeros(normals.shape[0])
        var = np.einsum("ij,ijk,ik->i", normals, self.cov, normals)
        return self.quantile * np.sqrt(np.maximum(var, 0.0))


class HorizonQP:
    """Sparse QP of a horizon with fixed pattern (see module docstring).

    Parameters
    ----------
    horizon : Horizon
    obstacles : sequence of Obstacle
    tightening : dict {segment index: RobustTightening}, optional
        Tube sets of robust segments; computed with :func:`~granmpc.invariant.minimal_rpi` when absent.
    robust_obstacles : {"support", "enlarge"}
        ``"support"`` (default): robust obstacle halfspaces tightened by ``h_{CZ}(n)`` (exact for the
        halfspace); ``"enlarge"``: the paper's simplification — ellipses enlarged by ``max ||z||``
        over ``Z`` (full state, reproduces the published 2.10), boxes by ``h_Z`` along each axis.
    enlargement_coordinates : {"state", "position"}
        What ``max ||z||`` measures in ``"enlarge"`` mode.
    epsilon : float
        Accuracy of the computed invariant sets.
    backoff : float
        Every inequality row is tightened by this much more, so that a QP solution accurate to
        ``backoff`` (OSQP's tolerance) still satisfies the constraints it stands for.
    """

    def __init__(self, horizon: Horizon, obstacles=(), tightening=None, robust_obstacles: str = "support",
                 enlargement_coordinates: str = "state", epsilon: float = 1e-4, backoff: float = 1e-4):
        if robust_obstacles not in ("support", "enlarge"):
            raise ValidationError(f"robust_obstacles must be 'support' or 'enlarge'; got {robust_obstacles!r}")
        if enlargement_coordinates not in ("state", "position"):
            raise ValidationError("enlargement_coordinates must be 'state' or 'position'; got"
                                  f" {enlargement_coordinates!r}")
        self.horizon = horizon
        self.obstacles = tuple(obstacles)
        for i, o in enumerate(self.obstacles):
            if not isinstance(o, Obstacle):
                raise ValidationError(f"obstacles[{i}] must be an Obstacle; got {type(o).__name__}")
        self.robust_obstacles = robust_obstacles
        if not (backoff >= 0):
            raise ValidationError(f"backoff must be non-negative; got {backoff}")
        self.backoff = float(backoff)
        self.enlargement_coordinates = enlargement_coordinates
        segs = horizon.segments
        tightening = dict(tightening or {})
        self.tightening: dict[int, RobustTightening] = {}
        for j, s in enumerate(segs):
            if s.kind == ROBUST:
                self.tightening[j] = tightening.get(j) or RobustTightening.compute(s.model, epsilon)
        self.covariances = self._covariances()
        self._layout()
        self._assemble()

    # ------------------------------------------------------------------ set-up
    def _covariances(self) -> dict[int, np.ndarray]:
        """Error covariances of stochastic segments over their steps (paper eq. ``propagation``)."""
        out: dict[int, np.ndarray] = {}
        segs, starts = self.horizon.segments, self.horizon.starts
        for j, s in enumerate(segs):
            if s.kind != STOCHASTIC:
                continue
            if j == 0:
                start = None
            elif segs[j - 1].kind == STOCHASTIC:
                T = self.horizon.projections[j - 1].error_map()
                start = T @ out[j - 1][-1] @ T.T
            else:
                # paper: Sigma_Ns pre-computed with the segment's own recursion from Sigma_0 = 0
                start = s.model.covariances(starts[j])[-1]
            out[j] = s.model.covariances(s.steps, initial=start)
        return out

    def _layout(self) -> None:
        segs = self.horizon.segments
        col = 0
        self.x_cols: list[np.ndarray] = []
        self.u_cols: list[np.ndarray] = []
        self.u_end_cols: list[np.ndarray | None] = []
        for j, s in enumerate(segs):
            nx, nu, N = s.model.nx, s.model.nu, s.steps
            self.x_cols.append(np.arange(col, col + (N + 1) * nx).reshape(N + 1, nx))
            col += (N + 1) * nx
            self.u_cols.append(np.arange(col, col + N * nu).reshape(N, nu))
            col += N * nu
            if j < len(segs) - 1 and self.horizon.projections[j].uses_input:
                self.u_end_cols.append(np.arange(col, col + nu))
                col += nu
            else:
                self.u_end_cols.append(None)
        first = segs[0]
        self.lift = None
        self.lift_cols = np.zeros(0, dtype=int)
        if first.kind == ROBUST:
            Z = self.tightening[0].Z
            H_rep = Z.to_polytope() if isinstance(Z, Zonotope) else None
            if H_rep is not None:
                # exact and free of the degenerate lifting variables (better conditioned QP)
                self.lift = ("polytope", H_rep)
                m = 0
            elif isinstance(Z, Zonotope):
                self.lift = ("zonotope", Z)
                m = Z.order
            elif isinstance(Z, HullSum):
                self.lift = ("hull", Z)
                m = sum(p.shape[1] for p in Z.points)
            elif isinstance(Z, Polytope):
                self.lift = ("polytope", Z)
                m = 0
            else:
                raise ValidationError(f"tube set of type {type(Z).__name__} cannot be enforced in the QP")
            self.lift_cols = np.arange(col, col + m)
            col += m
        self.n_variables = col

    def _assemble(self) -> None:
        hz = self.horizon
        segs = hz.segments
        n = self.n_variables
        Pb = _Builder()
        qv = np.zeros(n)
        const = 0.0
        # ---------------- cost (paper eq. modifiedocp, objective)
        for j, s in enumerate(segs):
            m, c = s.model, s.cost
            K = m.gain
            Qx = c.Q + K.T @ c.R @ K
            Qxu = -K.T @ c.R
            for i in range(s.steps):
                xc, uc = self.x_cols[j][i], self.u_cols[j][i]
                _quad(Pb, xc, xc, 2 * Qx)
                _quad(Pb, xc, uc, 2 * Qxu)
                _quad(Pb, uc, xc, 2 * Qxu.T)
                _quad(Pb, uc, uc, 2 * c.R)
                qv[xc] += -2 * c.Q @ c.reference
                const += float(c.reference @ c.Q @ c.reference)
            if self.u_end_cols[j] is not None:
                xc, uc = self.x_cols[j][-1], self.u_end_cols[j]
                _quad(Pb, xc, xc, 2 * K.T @ c.R @ K)
                _quad(Pb, xc, uc, 2 * Qxu)
                _quad(Pb, uc, xc, 2 * Qxu.T)
                _quad(Pb, uc, uc, 2 * c.R)
        last = segs[-1]
        xN = self.x_cols[-1][-1]
        T = last.cost.terminal
        _quad(Pb, xN, xN, 2 * T)
        qv[xN] += -2 * T @ last.cost.reference
        const += float(last.cost.reference @ T @ last.cost.reference)
        if self.lift_cols.size:
            Pb.add(self.lift_cols, self.lift_cols, 2 * LIFT_REGULARISATION)
        self.P, _ = Pb.build((n, n), sum_duplicates=True)
        self.q = qv
        self.cost_constant = const

        # ---------------- constraints
        Ab = _Builder()
        lo: list[float] = []
        hi: list[float] = []
        row = 0

        def add_rows(count: int, lower, upper) -> np.ndarray:
            nonlocal row
            r = np.arange(row, row + count)
            lo.extend(np.broadcast_to(lower, (count,)).tolist())
            hi.extend(np.broadcast_to(upper, (count,)).tolist())
            row += count
            return r

        first = segs[0]
        nx0 = first.model.nx
        # initial condition
        x0c = self.x_cols[0][0]
        if self.lift is None:
            # stochastic first segment: z_0 = x_0 (e_0 = 0, paper Assumption 2)
            self.init_rows = add_rows(nx0, 0.0, 0.0)
            Ab.block(self.init_rows[0], x0c, np.eye(nx0))
            self.init_kind = "equal"
        else:
            kind, Z = self.lift
            if kind == "zonotope":
                # x0 - x_nom_0 = c + G lam  <=>  x_nom_0 + G lam = x0 - c
                self.init_rows = add_rows(nx0, 0.0, 0.0)
                Ab.block(self.init_rows[0], x0c, np.eye(nx0))
                Ab.block(self.init_rows[0], self.lift_cols, Z.generators)
                self.init_offset = Z.center
                r = add_rows(Z.order, -1.0, 1.0)
                Ab.add(r, self.lift_cols, 1.0)
                self.init_kind = "zonotope"
            elif kind == "hull":
                self.init_rows = add_rows(nx0, 0.0, 0.0)
                Ab.block(self.init_rows[0], x0c, np.eye(nx0))
                Ab.block(self.init_rows[0], self.lift_cols, np.hstack(Z.points))
                self.init_offset = np.zeros(nx0)
                start = 0
                for p in Z.points:
                    cols = self.lift_cols[start:start + p.shape[1]]
                    r = add_rows(1, 1.0, 1.0)
                    Ab.add(np.full(cols.size, r[0]), cols, 1.0)
                    start += p.shape[1]
                r = add_rows(self.lift_cols.size, 0.0, np.inf)
                Ab.add(r, self.lift_cols, 1.0)
                self.init_kind = "zonotope"
            else:
                # H (x0 - x_nom_0) <= h  <=>  H x_nom_0 >= H x0 - h
                fin = np.isfinite(Z.h)
                self.init_H, self.init_h = Z.H[fin], Z.h[fin]
                self.init_rows = add_rows(self.init_H.shape[0], -np.inf, np.inf)
                Ab.block(self.init_rows[0], x0c, self.init_H)
                self.init_kind = "polytope"

        # dynamics: x_{i+1} - Phi x_i - B nu_i = 0
        for j, s in enumerate(segs):
            m = s.model
            for i in range(s.steps):
                r = add_rows(m.nx, 0.0, 0.0)
                Ab.block(r[0], self.x_cols[j][i + 1], np.eye(m.nx))
                Ab.block(r[0], self.x_cols[j][i], -m.Phi)
                Ab.block(r[0], self.u_cols[j][i], -m.B)

        # projections (paper eq. modifiedocp: (z, v)_Ns = Proj(x_nom, K x_nom + nu)_Ns, c = v - K_c z)
        for j, P in enumerate(hz.projections):
            src, dst = segs[j].model, segs[j + 1].model
            Px, Pu = P.state_part
            Qx, Qu = P.input_part
            K = src.gain
            xe = self.x_cols[j][-1]
            ue = self.u_end_cols[j]
            z0 = self.x_cols[j + 1][0]
            c0 = self.u_cols[j + 1][0]
            # z0 - (Px - Pu K) x_end - Pu nu_end = 0
            r = add_rows(dst.nx, 0.0, 0.0)
            Ab.block(r[0], z0, np.eye(dst.nx))
            Ab.block(r[0], xe, -(Px - Pu @ K))
            if ue is not None:
                Ab.block(r[0], ue, -Pu)
            # -K_c z0 + c0 - (Qx - Qu K) x_end - Qu nu_end = 0
            r = add_rows(dst.nu, 0.0, 0.0)
            Ab.block(r[0], c0, np.eye(dst.nu))
            Ab.block(r[0], np.concatenate([z0, xe]), np.hstack([-dst.gain, -(Qx - Qu @ K)]))
            if ue is not None:
                Ab.block(r[0], ue, -Qu)

        # state, input and rate rows, tightened per segment kind
        self.state_rows: dict[int, tuple[np.ndarray, LinearRows, np.ndarray, np.ndarray]] = {}
        for j, s in enumerate(segs):
            m = s.model
            K = m.gain
            X = LinearRows.from_set(s.state_set, m.nx)
            U = LinearRows.from_set(s.input_set, m.nu)
            Rr = LinearRows.from_set(s.input_rate, m.nu)
            if s.kind == ROBUST:
                tt = self.tightening[j]
                Z = tt.Z
                if tt.state_set is not None:
                    X = LinearRows.from_set(tt.state_set, m.nx)
                    xlo, xhi = X.lower, X.upper
                else:
                    xlo, xhi = X.tightened(Z)
                _check_fit(X, xlo, xhi, "state", m.name, j)
                if tt.input_set is not None:
                    U = LinearRows.from_set(tt.input_set, m.nu)
                    ulo, uhi = U.lower, U.upper
                else:
                    ulo, uhi = U.tightened(error_input_set(Z, K) if isinstance(Z, Zonotope) else _MappedSet(Z, -K))
                _check_fit(U, ulo, uhi, "input", m.name, j)
                if tt.rate_set is not None:
                    Rr = LinearRows.from_set(tt.rate_set, m.nu)
                    rlo, rhi = Rr.lower, Rr.upper
                elif Rr.count:
                    rate_set = (error_rate_set(Z, m.disturbance, m.Phi, K) if isinstance(Z, Zonotope)
                                else _MappedSet(Z, -K @ (m.Phi - np.eye(m.nx))))
                    rlo, rhi = Rr.tightened(rate_set)
                    _check_fit(Rr, rlo, rhi, "input rate", m.name, j)
                else:
                    rlo, rhi = Rr.lower, Rr.upper
                xlo_k = np.tile(xlo, (s.steps + 1, 1))
                xhi_k = np.tile(xhi, (s.steps + 1, 1))
            else:
                qnt = quantile(hz.segment_risk(j))
                S = self.covariances[j]
                marg = qnt * np.sqrt(np.maximum(np.einsum("rj,kjl,rl->kr", X.N, S, X.N), 0.0))
                xlo_k = X.lower + marg
                xhi_k = X.upper - marg
                ulo, uhi = U.lower, U.upper  # nominal input constraint, as in the paper
                rlo, rhi = Rr.lower, Rr.upper
            rows_j = []
            for i in range(s.steps + 1):
                if X.count:
                    r = add_rows(X.count, xlo_k[i], xhi_k[i])
                    Ab.block(r[0], self.x_cols[j][i], X.N)
                    rows_j.append(r)
            self.state_rows[j] = (np.concatenate(rows_j) if rows_j else np.zeros(0, int), X, xlo_k, xhi_k)
            u_steps = [(self.x_cols[j][i], self.u_cols[j][i]) for i in range(s.steps)]
            if self.u_end_cols[j] is not None:
                u_steps.append((self.x_cols[j][-1], self.u_end_cols[j]))
            if U.count:
                for xc, uc in u_steps:
                    r = add_rows(U.count, ulo, uhi)
                    Ab.block(r[0], np.concatenate([xc, uc]), np.hstack([-U.N @ K, U.N]))
            if Rr.count:
                for i in range(1, len(u_steps)):
                    (xa, ua), (xb, ub) = u_steps[i - 1], u_steps[i]
                    r = add_rows(Rr.count, rlo, rhi)
                    Ab.block(r[0], np.concatenate([xb, ub, xa, ua]),
                             np.hstack([-Rr.N @ K, Rr.N, Rr.N @ K, -Rr.N]))

        # obstacle rows: coefficients placeholders (1.0) updated at every iteration
        self.obstacle_rows: list[ObstacleRows] = []
        starts = hz.starts
        for j, s in enumerate(segs):
            m = s.model
            for o in self.obstacles:
                if not set(o.coordinates) <= set(m.state_names):
                    continue
                idx = m.state_index(o.coordinates, "obstacle coordinates")
                cols = self.x_cols[j][:, idx]  # (N_j + 1, d)
                k = s.steps + 1
                r = add_rows(k, -np.inf, np.inf)
                ids = Ab.add(np.repeat(r, len(idx)), cols.ravel(), 1.0).reshape(k, len(idx))
                steps = starts[j] + np.arange(k)
                C = np.eye(m.nx)[idx]
                if s.kind == ROBUST:
                    tt = self.tightening[j]
                    Z = tt.Z
                    geom, gens, mset = o, None, None
                    given = (tt.obstacles or {}).get(o.name)
                    if given is not None:
                        if tuple(given.coordinates) != tuple(o.coordinates):
                            raise ValidationError(f"tightening.obstacles[{o.name!r}] lives in {given.coordinates};"
                                                  f" the obstacle in {o.coordinates}")
                        geom = given
                    elif self.robust_obstacles == "enlarge":
                        coords = None if self.enlargement_coordinates == "state" else idx
                        radius, _ = Z.max_norm(coords)
                        per_axis = Z.support(C)
                        geom = o.enlarged(per_axis, radius)
                    elif isinstance(Z, Zonotope):
                        gens = (C @ Z.generators)
                    else:
                        mset = _MappedSet(Z, C)
                    self.obstacle_rows.append(ObstacleRows(j, geom, o, r, ids, cols, steps, ROBUST,
                                                           margin_gens=gens, margin_set=mset))
                else:
                    S = self.covariances[j]
                    Sp = np.einsum("ia,kab,jb->kij", C, S, C)
                    self.obstacle_rows.append(ObstacleRows(j, o, o, r, ids, cols, steps, STOCHASTIC,
                                                           cov=Sp, quantile=quantile(hz.segment_risk(j))))
        self.n_constraints = row
        self.A, self._pos = Ab.build((row, n))
        self.Adata = self.A.data  # view, updated in place
        self.l = np.array(lo)
        self.u = np.array(hi)
        self.inequality = self.l < self.u
        self.u[self.inequality & np.isfinite(self.u)] -= self.backoff
        self.l[self.inequality & np.isfinite(self.l)] += self.backoff
        for ob in self.obstacle_rows:
            ob.data_ids = self._pos[ob.data_ids]

    # ------------------------------------------------------------------ per-step updates
    def set_initial_state(self, x0: np.ndarray) -> None:
        """Write the measured state into the bounds of the initial rows."""
        r = self.init_rows
        if self.init_kind == "equal":
            self.l[r] = x0
            self.u[r] = x0
        elif self.init_kind == "zonotope":
            self.l[r] = x0 - self.init_offset
            self.u[r] = x0 - self.init_offset
        else:
            self.l[r] = self.init_H @ x0 - self.init_h + self.backoff
            self.u[r] = np.inf

    def linearise(self, iterate: np.ndarray, k: int, points: list[np.ndarray] | None = None) -> None:
        """Set every obstacle row to the supporting halfspace at the iterate's positions.

        Parameters
        ----------
        iterate : (n_variables,) ndarray
            Current primal iterate (positions are read from it unless ``points`` is given).
        k : int
            Absolute time step of the horizon start (moving obstacles).
        points : list of (N_j + 1, d) arrays, optional
            Linearisation points per obstacle-row group (overrides the iterate).
        """
        for g, ob in enumerate(self.obstacle_rows):
            p = iterate[ob.cols] if points is None else points[g]
            normals, offsets = ob.obstacle.supporting_halfspaces(p, k + ob.steps)
            self.Adata[ob.data_ids] = normals
            self.u[ob.rows] = offsets - ob.margins(normals) - self.backoff

    def residual(self, x: np.ndarray) -> float:
        """Largest violation of the current rows by ``x`` (0 when all hold)."""
        Ax = self.A @ x
        return float(max(np.max(Ax - self.u, initial=0.0), np.max(self.l - Ax, initial=0.0)))

    def objective(self, x: np.ndarray) -> float:
        """Cost of eq. ``modifiedocp`` at ``x`` (including the constant terms)."""
        return float(0.5 * x @ (self.P @ x) + self.q @ x + self.cost_constant)


class _MappedSet(ConvexSet):
    """``M S`` through support functions."""

    def __init__(self, S: ConvexSet, M: np.ndarray):
        self.S, self.M = S, np.asarray(M, dtype=float)
        self.dim = self.M.shape[0]

    def support(self, directions):
        d = np.asarray(directions, dtype=float)
        return self.S.support(d @ self.M)


def _quad(Pb: _Builder, rows: np.ndarray, cols: np.ndarray, M: np.ndarray) -> None:
    M = np.atleast_2d(M)
    r, c = np.nonzero(M != 0)
    if r.size:
        Pb.add(np.asarray(rows)[r], np.asarray(cols)[c], M[r, c])


def _check_fit(rows: LinearRows, lo: np.ndarray, hi: np.ndarray, what: str, model: str, j: int) -> None:
    """Paper Section 3.1: ``Z ⊂ int(X)`` and ``K Z ⊂ int(U)``; otherwise no nominal trajectory exists.

    Checked as "the tightened set has a non-empty interior" (``Z`` fits in the interior of ``X``
    up to a translation), which equals the paper's condition when ``X`` is centred on the origin.
    """
    from .errors import DisturbanceTooLargeError

    bad = lo >= hi
    if not bad.any() and rows.count and not _has_interior(rows.N, lo, hi):
        raise DisturbanceTooLargeError(
            f"disturbance too large for the constraints: in segment {j} (model '{model}') the tightened {what}"
            " set has an empty interior; the tube set does not fit in the interior of the"
            f" {what} set (paper: Z ⊂ int(X), K Z ⊂ int(U))")
    if bad.any():
        i = int(np.argmax(bad))
        width = rows.upper[i] - rows.lower[i]
        raise DisturbanceTooLargeError(
            f"disturbance too large for the constraints: in segment {j} (model '{model}') the {what} row"
            f" {rows.N[i].tolist()} with bounds [{rows.lower[i]}, {rows.upper[i]}] (width {width:.4g}) is"
            f" tightened to the empty interval [{lo[i]:.4g}, {hi[i]:.4g}]; the tube set does not fit in the"
            f" interior of the {what} set (paper: Z ⊂ int(X), K Z ⊂ int(U))")


def _has_interior(N: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether ``{y : lo <= N y <= hi}`` has a ball of positive radius inside (Chebyshev LP)."""
    from scipy.optimize import linprog

    norms = np.linalg.norm(N, axis=1)
    up, dn = np.isfinite(hi), np.isfinite(lo)
    A = np.vstack([np.hstack([N[up], norms[up, None]]), np.hstack([-N[dn], norms[dn, None]])])
    b = np.concatenate([hi[up], -lo[dn]])
    n = N.shape[1]
    res = linprog(np.r_[np.zeros(n), -1.0], A_ub=A, b_ub=b, bounds=[(None, None)] * n + [(0, 1.0)],
                  method="highs")
    return bool(res.status == 0 and -res.fun > 1e-12)
