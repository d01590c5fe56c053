"""An independent reference of the OCP (paper eq. (21)), solved by IPOPT through CasADi.

Optional extra ``granmpc[nlp]``.  The reference is written from the declaration only — the
:class:`~granmpc.horizon.Horizon` (segments, costs, sets, projections), the models, the obstacles
and the tube sets — and follows the paper's OCP literally.  It uses nothing of the QP
(:mod:`granmpc.qp`), the controller or the margin helpers of :mod:`granmpc.tightening`: a reference
that checks the code must not be built from the code it checks.  Every margin is computed here
from the sets (support functions) and the covariances by their own recursion.

Formulation, in granmpc's sign convention (``u = -K x + nu``, ``Phi = A - B K``):

* variables of segment ``j`` (``N_j`` steps): nominal states at its ``N_j + 1`` steps and decision
  inputs (``nu`` or ``c``) at its ``N_j`` steps; if the projection to segment ``j + 1`` uses the
  input, the paper's extra ``nu_Ns``, used only in the projection ("necessary only to compute"
  eq. (3e)): no cost, no robust bound (the paper bounds ``u_k`` for ``k <= Ns - 1``;
  its image ``v_Ns`` is bounded by the next segment's input set);
* initial set ``x0 - x_nom_0 ∈ Z`` for a robust first segment (H-representation, or the
  zonotope lifting ``x0 - x_nom_0 = c + G lam``, ``|lam| <= 1``); ``z_0 = x0`` for a stochastic one;
* cost ``sum_j sum_{i < N_j} ||x_i - r_j||^2_{Q_j} + ||u_i||^2_{R_j}`` over each segment's own
  inputs ``u = -K x + nu`` plus ``||x_N - r||^2_T`` of the last segment (``||x||_Q^2 = x^T Q x``);
* dynamics ``x+ = Phi x + B nu``; projection ``(z, v)_Ns = Proj(x_Ns, u_Ns)``, ``c_Ns = v_Ns + K_c z_Ns``;
* robust segments (eq. (10)): ``X ⊖ Z`` on all states, ``U ⊖ (-K Z)`` on the nominal inputs,
  input rates tightened by ``-K (Phi - I) Z ⊕ -K D``, obstacles ``n^T (p - q(p)) >= h_{CZ}(n)``
  (``q`` the radial projection on the ellipse, ``n`` the unit outward normal there; for a box the
  signed distance with ``n`` the direction from the closest box point); published tightened sets
  and obstacles (:class:`~granmpc.tightening.RobustTightening`) replace these unchanged;
* stochastic segments (eq. (20), eq. (14)): ``g(z) >= gamma`` with
  ``gamma = sqrt(2 grad g^T Sigma_k grad g) erfinv(2p - 1)`` for the linear rows of ``Xi`` and for
  the obstacles with the ellipse's own ``g = sum ((p - m) / a)^2 - 1`` (paper eq. (25)) and
  ``grad g = 2 (p - m) / a^2``; a box uses its signed distance and unit gradient.  ``V`` bounds the
  nominal inputs ``v``.  ``Sigma_k`` starts from ``Sigma_Ns`` pre-computed from ``Sigma_0 = 0``
  (paper Section 3.3), or from the previous stochastic segment's end covariance mapped by the
  projection's state-error map ``P_x - P_u K``.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import erfinv

from ..constraints import BoxObstacle, EllipseObstacle, Obstacle
from ..errors import ValidationError
from ..horizon import Horizon, SegmentKind, SegmentPlan
from ..invariant import minimal_rpi
from ..sets import ConvexSet, HullSum, Polytope, Zonotope
from ..settings import RPI_EPSILON

if TYPE_CHECKING:  # the type only; none of its methods is called
    from ..tightening import RobustTightening

__all__ = ["IPOPT_SETTINGS", "WARM_START_RULE", "ReferenceNLP", "ReferenceResult", "Comparison",
           "compare", "have_casadi"]

#: pinned IPOPT settings of the reference (reported by :attr:`ReferenceNLP.settings`)
IPOPT_SETTINGS: dict[str, Any] = {"tol": 1e-8, "max_iter": 1000, "print_level": 0}
#: how :meth:`ReferenceNLP.solve` starts IPOPT
WARM_START_RULE = ("given plans as they are; a previous ReferenceResult shifted one step per segment (last state"
                   " and input repeated); none: every state held at x0 (projected into later models), inputs 0")
#: added under every square root (non-differentiable at 0)
SMOOTHING = 1e-16


def have_casadi() -> bool:
    """Whether CasADi (the ``nlp`` extra) is installed."""
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class ReferenceResult:
    """Outcome of :meth:`ReferenceNLP.solve`."""

    objective: float
    plan: list[SegmentPlan]
    nominal_state: np.ndarray
    success: bool
    status: str
    iterations: int
    seconds: float

    def shifted(self) -> list[SegmentPlan]:
        """The plan moved one step earlier per segment, last state and input repeated (a warm start)."""
        def sh(a):
            return np.vstack([a[1:], a[-1:]]) if a.shape[0] > 1 else a.copy()

        return [SegmentPlan(p.kind, p.model, p.steps + 1, sh(p.states), sh(p.inputs)) for p in self.plan]


@dataclass(frozen=True)
class Comparison:
    """A controller plan against a reference result (:func:`compare`)."""

    objective: float  #: the controller's objective
    reference_objective: float
    state_differences: tuple[float, ...]  #: per segment, largest ``|x_ctrl - x_ref|``
    input_differences: tuple[float, ...]  #: per segment, largest ``|u_ctrl - u_ref|`` (nominal inputs)

    @property
    def objective_difference(self) -> float:
        """Relative difference ``(J_ctrl - J_ref) / |J_ref|``."""
        return (self.objective - self.reference_objective) / max(abs(self.reference_objective), 1e-12)

    @property
    def max_state_difference(self) -> float:
        return max(self.state_differences, default=0.0)

    def agrees(self, objective_tol: float = 0.01, state_tol: float = np.inf) -> bool:
        """Whether the objectives agree to ``objective_tol`` (relative) and the states to ``state_tol``."""
        return abs(self.objective_difference) <= objective_tol and self.max_state_difference <= state_tol


def compare(plan, result: ReferenceResult, cost: float | None = None) -> Comparison:
    """Compare a controller plan with a reference result.

    Parameters
    ----------
    plan : StepInfo or list of plan segments
        A ``StepInfo`` (its ``plan`` and ``cost`` are used) or a list of items with ``states``
        and ``inputs`` (nominal inputs).
    result : ReferenceResult
    cost : float, optional
        The controller's objective (required when ``plan`` is a list).
    """
    if hasattr(plan, "plan"):
        cost = plan.cost if cost is None else cost
        plan = plan.plan
    if cost is None:
        raise ValidationError("compare: give the controller's objective (cost=) with a plan list")
    if len(plan) != len(result.plan):
        raise ValidationError(f"compare: the plan has {len(plan)} segments, the reference {len(result.plan)}")
    dx = tuple(float(np.max(np.abs(np.asarray(a.states) - b.states))) for a, b in zip(plan, result.plan))
    du = tuple(float(np.max(np.abs(np.asarray(a.inputs) - b.inputs))) for a, b in zip(plan, result.plan))
    return Comparison(float(cost), result.objective, dx, du)


# ---------------------------------------------------------------------------- set-up helpers
def _finite_rows(S: Polytope | None, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``H x <= h`` of a Box/Polytope with finite offset (none for ``None``)."""
    if S is None:
        return np.zeros((0, dim)), np.zeros(0)
    if not isinstance(S, Polytope) or S.dim != dim:
        raise ValidationError(f"constraint set must be a Box or Polytope of dimension {dim}; got {S!r}")
    keep = np.isfinite(S.h)
    return S.H[keep], S.h[keep]


def _support(S: ConvexSet, directions: np.ndarray) -> np.ndarray:
    return np.atleast_1d(S.support(directions)) if directions.shape[0] else np.zeros(0)


def _covariance_run(model, steps: int, start: np.ndarray) -> np.ndarray:
    """``Sigma_0 .. Sigma_steps`` of paper eq. (14): ``Sigma+ = Phi Sigma Phi^T + G Sigma_w G^T``."""
    Phi = model.A - model.B @ model.gain
    W = model.G @ model.noise_cov @ model.G.T
    out = [start]
    for _ in range(steps):
        out.append(Phi @ out[-1] @ Phi.T + W)
    return np.array(out)


@dataclass
class _ObstacleTerm:
    """How one obstacle constrains one segment's positions."""

    obstacle: Obstacle  #: the geometry used (the given tightened one, or the user's)
    name: str
    index: np.ndarray  #: position coordinates in the model's state
    rule: str  #: "exact" (g >= 0), "robust" (>= h_{CZ}(n)) or "chance" (>= gamma, eq. (20))
    margin_set: ConvexSet | None = None  #: robust: C Z (zonotope reduced, or HullSum)
    covariances: np.ndarray | None = None  #: chance: (N_j + 1, d, d) position covariances
    scale: float = 0.0  #: chance: erfinv(2p - 1)


@dataclass
class _SegmentData:
    """The numbers of one segment (everything the NLP needs besides the symbols)."""

    kind: SegmentKind
    name: str
    N: int
    start: int
    K: np.ndarray
    Phi: np.ndarray
    B: np.ndarray
    cost: Any
    state_H: np.ndarray
    state_h: np.ndarray  #: (N + 1, r): one offset per step (chance margins change with the step)
    input_H: np.ndarray
    input_h: np.ndarray
    rate_H: np.ndarray
    rate_h: np.ndarray
    Z: ConvexSet | None = None
    obstacles: list[_ObstacleTerm] = field(default_factory=list)


class ReferenceNLP:
    """IPOPT reference of paper eq. (21) for a horizon (see the module docstring).

    Parameters
    ----------
    horizon : Horizon
    obstacles : sequence of EllipseObstacle or BoxObstacle
        Applied at every step of every segment whose model has the obstacle's coordinates.
    tightening : dict {segment index: RobustTightening}, optional
        Tube set ``Z`` and optional published tightened sets / obstacle geometry of robust
        segments (read as data; used unchanged).  Default: ``Z`` from
        :func:`~granmpc.invariant.minimal_rpi` with :data:`~granmpc.settings.RPI_EPSILON`.
    ipopt_options : dict, optional
        IPOPT options (without the ``ipopt.`` prefix) over :data:`IPOPT_SETTINGS`.
    """

    def __init__(self, horizon: Horizon, obstacles: Sequence[Obstacle] = (), *,
                 tightening: dict[int, RobustTightening] | None = None, ipopt_options: dict | None = None):
        try:
            import casadi as ca
        except ImportError as exc:
            raise ValidationError("the reference NLP needs CasADi: pip install 'granmpc[nlp]'") from exc
        if not isinstance(horizon, Horizon):
            raise ValidationError(f"horizon must be a Horizon; got {type(horizon).__name__}")
        self.horizon = horizon
        self.obstacles = tuple(obstacles)
        for o in self.obstacles:
            if not isinstance(o, (EllipseObstacle, BoxObstacle)):
                raise ValidationError(f"the reference NLP supports EllipseObstacle and BoxObstacle; got"
                                      f" {type(o).__name__} {getattr(o, 'name', '')!r}")
        self._options = {**IPOPT_SETTINGS, **(ipopt_options or {})}
        self._covariances: dict[int, np.ndarray] = {}  # stochastic segments: Sigma_k over their steps
        self._segs = [self._segment_data(j, (tightening or {}).get(j)) for j in range(len(horizon.segments))]
        self._build(ca)

    # ------------------------------------------------------------------ numbers of the segments
    def _segment_data(self, j: int, tt: RobustTightening | None) -> _SegmentData:
        hz = self.horizon
        s = hz.segments[j]
        m = s.model
        K = m.gain
        Phi = m.A - m.B @ K
        Hx, hx = _finite_rows(s.state_set, m.nx)
        Hu, hu = _finite_rows(s.input_set, m.nu)
        Hr, hr = _finite_rows(s.input_rate, m.nu)
        sd = _SegmentData(s.kind, m.name, s.steps, hz.starts[j], K, Phi, m.B, s.cost, Hx, np.tile(hx, (s.steps + 1, 1)),
                          Hu, hu, Hr, hr)
        if s.kind == SegmentKind.ROBUST:
            self._robust_rows(sd, m, tt)
        else:
            self._chance_rows(sd, j)
        return sd

    def _robust_rows(self, sd: _SegmentData, m, tt: RobustTightening | None) -> None:
        """Paper eq. (10): ``X ⊖ Z``, ``U ⊖ (-K Z)``, rates ``⊖ (-K (Phi - I) Z ⊕ -K D)``."""
        Z = tt.Z if tt is not None else minimal_rpi(sd.Phi, m.disturbance, RPI_EPSILON).Z
        sd.Z = Z
        if tt is not None and tt.state_set is not None:
            sd.state_H, h = _finite_rows(tt.state_set, m.nx)
            sd.state_h = np.tile(h, (sd.N + 1, 1))
        else:
            sd.state_h = sd.state_h - _support(Z, sd.state_H)
        if tt is not None and tt.input_set is not None:
            sd.input_H, sd.input_h = _finite_rows(tt.input_set, m.nu)
        else:
            sd.input_h = sd.input_h - _support(Z, sd.input_H @ -sd.K)
        if tt is not None and tt.rate_set is not None:
            sd.rate_H, sd.rate_h = _finite_rows(tt.rate_set, m.nu)
        elif sd.rate_H.shape[0]:
            M = -sd.K @ (sd.Phi - np.eye(m.nx))
            sd.rate_h = sd.rate_h - _support(Z, sd.rate_H @ M) - _support(m.disturbance, sd.rate_H @ -sd.K)
        given = (tt.obstacles or {}) if tt is not None else {}
        for o in self._obstacles_of(m):
            idx = m.state_index(o.coordinates, "obstacle coordinates")
            if o.name in given:
                g = given[o.name]
                if not isinstance(g, (EllipseObstacle, BoxObstacle)) or tuple(g.coordinates) != tuple(o.coordinates):
                    raise ValidationError(f"tightening.obstacles[{o.name!r}] must be an ellipse or box in"
                                          f" {o.coordinates}; got {g!r}")
                sd.obstacles.append(_ObstacleTerm(g, o.name, idx, "exact"))
                continue
            C = np.eye(m.nx)[idx]
            if isinstance(Z, Zonotope):
                CZ: ConvexSet = Z.linear_map(C).reduced()
            elif isinstance(Z, HullSum):
                CZ = Z.linear_map(C)
            else:
                raise ValidationError(f"robust obstacle margins need a Zonotope or HullSum tube set; got"
                                      f" {type(Z).__name__} (give tightening.obstacles instead)")
            sd.obstacles.append(_ObstacleTerm(o, o.name, idx, "robust", margin_set=CZ))

    def _chance_rows(self, sd: _SegmentData, j: int) -> None:
        """Paper eq. (20) on the rows of ``Xi`` and the obstacles (``Sigma_k``: eq. (14))."""
        hz = self.horizon
        m = hz.segments[j].model
        S = _covariance_run(m, sd.N, self._start_covariance(j))
        self._covariances[j] = S
        scale = float(erfinv(2.0 * hz.segment_risk(j) - 1.0))
        var = np.einsum("rj,kjl,rl->kr", sd.state_H, S, sd.state_H)
        sd.state_h = sd.state_h - np.sqrt(2.0 * np.maximum(var, 0.0)) * scale
        for o in self._obstacles_of(m):
            idx = m.state_index(o.coordinates, "obstacle coordinates")
            Sp = S[:, idx][:, :, idx]
            sd.obstacles.append(_ObstacleTerm(o, o.name, idx, "chance", covariances=Sp, scale=scale))

    def _start_covariance(self, j: int) -> np.ndarray:
        """``Sigma`` at the first step of stochastic segment ``j`` (paper Section 3.3)."""
        hz = self.horizon
        m = hz.segments[j].model
        if j == 0:
            return np.zeros((m.nx, m.nx))  # e_0 = 0 (paper Assumption 2)
        prev = hz.segments[j - 1]
        if prev.kind == SegmentKind.STOCHASTIC:
            P = hz.projections[j - 1]
            Px = P.matrix[: m.nx, : prev.model.nx]
            Pu = P.matrix[: m.nx, prev.model.nx:]
            T = Px - Pu @ prev.model.gain
            return T @ self._covariances[j - 1][-1] @ T.T
        # pre-computed with the segment's own recursion from Sigma_0 = 0 over the steps before it
        return _covariance_run(m, hz.starts[j], np.zeros((m.nx, m.nx)))[-1]

    def _obstacles_of(self, model) -> list[Obstacle]:
        return [o for o in self.obstacles if set(o.coordinates) <= set(model.state_names)]

    # ------------------------------------------------------------------ the symbolic problem
    def _layout(self) -> None:
        """Column ranges of the decision vector: per segment states, decision inputs, extra ``nu_Ns``; lifting."""
        col = 0
        self._cols = []
        for j, s in enumerate(self.horizon.segments):
            nx, nu, N = s.model.nx, s.model.nu, s.steps
            xs = (col, col + (N + 1) * nx)
            vs = (xs[1], xs[1] + N * nu)
            col = vs[1]
            extra = None
            if j < len(self._segs) - 1 and self.horizon.projections[j].uses_input:
                extra = (col, col + nu)
                col += nu
            self._cols.append((xs, vs, extra))
        self._lift = self._lifting()
        self._lift_cols = (col, col + self._lift[1])
        self.n_variables = self._lift_cols[1]

    def _lifting(self) -> tuple[str, int, Any]:
        """How ``x0 - x_nom_0 ∈ Z`` is written: ("none"|"H"|"zonotope"|"hull", number of lifting variables, data)."""
        first = self._segs[0]
        if first.kind != SegmentKind.ROBUST:
            return ("none", 0, None)
        Z = first.Z
        if isinstance(Z, Zonotope):
            H = Z.to_polytope()
            if H is not None:
                return ("H", 0, _finite_rows(H, Z.dim))
            return ("zonotope", Z.order, Z)
        if isinstance(Z, HullSum):
            return ("hull", sum(p.shape[1] for p in Z.points), Z)
        if isinstance(Z, Polytope):
            return ("H", 0, _finite_rows(Z, Z.dim))
        raise ValidationError(f"tube set of type {type(Z).__name__} cannot be written as a constraint")

    def _symbols(self, ca, y):
        """Per segment: states (nx, N+1), decision inputs (nu, N), nominal inputs (nu, N), extra nu_Ns or None."""
        out = []
        for sd, s, (xs, vs, extra) in zip(self._segs, self.horizon.segments, self._cols):
            X = ca.reshape(y[xs[0]:xs[1]], s.model.nx, sd.N + 1)
            V = ca.reshape(y[vs[0]:vs[1]], s.model.nu, sd.N)
            U = V - ca.mtimes(ca.DM(sd.K), X[:, : sd.N])
            E = y[extra[0]:extra[1]] if extra is not None else None
            out.append((X, V, U, E))
        return out

    def _build(self, ca) -> None:
        self._layout()
        y = ca.SX.sym("y", self.n_variables)
        nx0 = self.horizon.segments[0].model.nx
        x0 = ca.SX.sym("x0", nx0)
        kpar = ca.SX.sym("k")
        syms = self._symbols(ca, y)
        eqs = [self._initial_equalities(ca, y, syms[0][0][:, 0], x0)]
        ineq = [self._initial_inequalities(ca, syms[0][0][:, 0], x0)]
        for j, (X, V, U, E) in enumerate(syms):
            sd = self._segs[j]
            eqs.append(ca.vec(X[:, 1:] - ca.mtimes(ca.DM(sd.Phi), X[:, :-1]) - ca.mtimes(ca.DM(sd.B), V)))
            if j + 1 < len(syms):
                eqs.append(self._projection(ca, j, X[:, -1], E, syms[j + 1][0][:, 0], syms[j + 1][2][:, 0]))
            ineq.extend(expr for _, expr in self._segment_constraints(ca, j, X, U, kpar))
        g_eq, g_in = ca.vertcat(*eqs), ca.vertcat(*ineq)
        g = ca.vertcat(g_eq, g_in)
        self._lbg = np.concatenate([np.zeros(g_eq.shape[0]), np.zeros(g_in.shape[0])])
        self._ubg = np.concatenate([np.zeros(g_eq.shape[0]), np.full(g_in.shape[0], np.inf)])
        self.n_constraints = int(g.shape[0])
        self.nnz = int(ca.jacobian(g, y).nnz())  #: non-zeros of the constraint Jacobian
        self._lbx, self._ubx = np.full(self.n_variables, -np.inf), np.full(self.n_variables, np.inf)
        a, b = self._lift_cols
        self._lbx[a:b] = -1.0 if self._lift[0] == "zonotope" else 0.0
        self._ubx[a:b] = 1.0
        f = self._cost_expr(ca, [(X, U) for X, _, U, _ in syms])
        opts = {"print_time": False, "ipopt.sb": "yes", **{f"ipopt.{k}": v for k, v in self._options.items()}}
        self._solver = ca.nlpsol("granmpc_reference", "ipopt", {"x": y, "f": f, "g": g,
                                                                 "p": ca.vertcat(x0, kpar)}, opts)
        self._checkers = self._plan_functions(ca)

    def _initial_equalities(self, ca, y, xbar0, x0):
        kind, _, data = self._lift
        a, b = self._lift_cols
        if kind == "none":
            return xbar0 - x0  # z_0 = x_0 (e_0 = 0)
        if kind == "zonotope":
            return x0 - xbar0 - ca.DM(data.center) - ca.mtimes(ca.DM(data.generators), y[a:b])
        if kind == "hull":
            parts = [x0 - xbar0 - ca.mtimes(ca.DM(np.hstack(data.points)), y[a:b])]
            start = a
            for p in data.points:  # convex weights of each point set sum to one
                parts.append(ca.sum1(y[start:start + p.shape[1]]) - 1)
                start += p.shape[1]
            return ca.vertcat(*parts)
        return ca.SX(0, 1)

    def _initial_inequalities(self, ca, xbar0, x0):
        if self._lift[0] != "H":
            return ca.SX(0, 1)
        H, h = self._lift[2]
        return ca.DM(h) - ca.mtimes(ca.DM(H), x0 - xbar0)  # H (x0 - x_nom_0) <= h

    def _projection(self, ca, j: int, x_end, extra, z0, v0):
        """``(z, v)_Ns = Proj(x_Ns, u_Ns)`` with ``u_Ns = -K x_Ns + nu_Ns`` (``c_Ns = v_Ns + K_c z_Ns``)."""
        P = self.horizon.projections[j]
        src = self.horizon.segments[j].model
        Mx, Mu = P.matrix[:, : src.nx], P.matrix[:, src.nx:]
        image = ca.mtimes(ca.DM(Mx), x_end)
        if extra is not None:
            image += ca.mtimes(ca.DM(Mu), extra - ca.mtimes(ca.DM(src.gain), x_end))
        return ca.vertcat(z0, v0) - image

    def _cost_expr(self, ca, parts):
        """Paper eq. (21) objective over each segment's own stages, terminal cost of the last."""
        f = 0
        for sd, (X, U) in zip(self._segs, parts):
            c = sd.cost
            Q, R, r = ca.DM(c.Q), ca.DM(c.R), ca.DM(c.reference)
            for i in range(sd.N):
                f += ca.bilin(Q, X[:, i] - r, X[:, i] - r) + ca.bilin(R, U[:, i], U[:, i])
        last = self._segs[-1].cost
        e = parts[-1][0][:, -1] - ca.DM(last.reference)
        return f + ca.bilin(ca.DM(last.terminal), e, e)

    def _segment_constraints(self, ca, j: int, X, U, kpar) -> list[tuple[str, Any]]:
        """``(name, expr)`` pairs of segment ``j``, every ``expr >= 0`` (states X, nominal inputs U)."""
        sd = self._segs[j]
        out = []
        if sd.state_H.shape[0]:
            out.append((f"state[{j}]", ca.vec(ca.DM(sd.state_h.T) - ca.mtimes(ca.DM(sd.state_H), X))))
        if sd.input_H.shape[0]:
            out.append((f"input[{j}]", ca.vec(ca.repmat(ca.DM(sd.input_h), 1, sd.N)
                                              - ca.mtimes(ca.DM(sd.input_H), U))))
        if sd.rate_H.shape[0] and sd.N > 1:
            dU = U[:, 1:] - U[:, :-1]
            out.append((f"rate[{j}]", ca.vec(ca.repmat(ca.DM(sd.rate_h), 1, sd.N - 1)
                                             - ca.mtimes(ca.DM(sd.rate_H), dU))))
        for term in sd.obstacles:
            vals = [self._obstacle_value(ca, term, X[[int(i) for i in term.index], i], kpar + sd.start + i, i)
                    for i in range(sd.N + 1)]
            out.append((f"obstacle[{j}] {term.name}", ca.vertcat(*vals)))
        return out

    @staticmethod
    def _obstacle_value(ca, term: _ObstacleTerm, p, step, i: int):
        """The obstacle row at one step (``>= 0`` outside, with the term's margin)."""
        o = term.obstacle
        if isinstance(o, EllipseObstacle):
            m = ca.DM(o.center) + step * o.dt * ca.DM(o.velocity)
            a = ca.DM(o.semi_axes)
            if term.rule == "chance":  # paper eq. (20) with g of eq. (25)
                g = ca.sumsqr((p - m) / a) - 1
                grad = 2 * (p - m) / (a * a)
                return g - ca.sqrt(2 * ca.bilin(ca.DM(term.covariances[i]), grad, grad) + SMOOTHING) * term.scale
            if term.rule == "exact":
                return ca.sumsqr((p - m) / a) - 1
            rel = (p - m) / a
            u = rel / ca.sqrt(ca.sumsqr(rel) + SMOOTHING)
            q = m + u * a  # radial projection of p onto the ellipse
            n = u / a
            n = n / ca.sqrt(ca.sumsqr(n) + SMOOTHING)  # unit outward normal at q
            return ca.dot(n, p - q) - _support_sym(ca, term.margin_set, n)
        lo, hi = ca.DM(o.lower), ca.DM(o.upper)
        d = ca.fabs(p - (lo + hi) / 2) - (hi - lo) / 2
        dist = ca.sqrt(ca.sumsqr(ca.fmax(d, 0)) + SMOOTHING) - np.sqrt(SMOOTHING) + ca.fmin(ca.mmax(d), 0)
        if term.rule == "exact":
            return dist
        diff = p - ca.fmin(ca.fmax(p, lo), hi)
        n = diff / ca.sqrt(ca.sumsqr(diff) + SMOOTHING)  # unit direction from the closest box point
        if term.rule == "chance":
            return dist - ca.sqrt(2 * ca.bilin(ca.DM(term.covariances[i]), n, n) + SMOOTHING) * term.scale
        return dist - _support_sym(ca, term.margin_set, n)

    # ------------------------------------------------------------------ evaluation on a given plan
    def _plan_functions(self, ca) -> list[tuple[list[str], Any, Any]]:
        """Per segment: constraint names, ``f(X, U, k) -> rows`` and ``cost(X, U)`` (CasADi functions)."""
        out = []
        parts = []
        for j, (sd, s) in enumerate(zip(self._segs, self.horizon.segments)):
            X = ca.SX.sym("X", s.model.nx, sd.N + 1)
            U = ca.SX.sym("U", s.model.nu, sd.N)
            k = ca.SX.sym("k")
            rows = self._segment_constraints(ca, j, X, U, k)
            out.append(([n for n, _ in rows], ca.Function(f"rows{j}", [X, U, k], [e for _, e in rows])))
            parts.append((X, U))
        self._cost_fn = ca.Function("cost", [v for XU in parts for v in XU], [self._cost_expr(ca, parts)])
        return out

    def _plan_arrays(self, plan) -> list[tuple[np.ndarray, np.ndarray]]:
        if len(plan) != len(self._segs):
            raise ValidationError(f"plan has {len(plan)} segments; the horizon has {len(self._segs)}")
        out = []
        for j, (p, s) in enumerate(zip(plan, self.horizon.segments)):
            X, U = np.asarray(p.states, dtype=float), np.asarray(p.inputs, dtype=float)
            if X.shape != (s.steps + 1, s.model.nx) or U.shape != (s.steps, s.model.nu):
                raise ValidationError(f"plan[{j}]: states {X.shape} and inputs {U.shape}; expected"
                                      f" {(s.steps + 1, s.model.nx)} and {(s.steps, s.model.nu)}")
            out.append((X, U))
        return out

    def objective(self, plan) -> float:
        """The paper's objective (eq. (21)) of a plan (items with ``states``, nominal ``inputs``)."""
        args = [a.T for XU in self._plan_arrays(plan) for a in XU]
        return float(self._cost_fn(*args))

    def constraint_values(self, plan, k: int, state=None) -> dict[str, float]:
        """Smallest value of each group of the reference's exact constraints on a plan (``>= 0``: satisfied).

        Groups: ``state[j]``, ``input[j]``, ``rate[j]``, ``obstacle[j] <name>`` (the rows of
        :meth:`solve`), ``dynamics[j]`` and ``projection[j]`` (minus the largest residual of
        ``x+ = A x + B u`` and of the projection, which for an input-using projection is minimised
        over the unknown ``u_Ns``), and ``initial`` (``x0 - x_nom_0 ∈ Z``: its H-rows, or one minus
        the gauge of a lifted ``Z``) when ``state`` is given.

        Parameters
        ----------
        plan : list of plan segments
            Items with ``states`` (N_j + 1, n_x) and nominal ``inputs`` (N_j, n_u).
        k : int
            Absolute step of the plan's first state.
        state : array_like, optional
            The measured state ``x0``.
        """
        arrays = self._plan_arrays(plan)
        out: dict[str, float] = {}
        for j, ((names, fn), (X, U), s) in enumerate(zip(self._checkers, arrays, self.horizon.segments)):
            for name, vals in zip(names, fn(X.T, U.T, float(k))):
                v = vals.full().ravel()
                out[name] = float(v.min()) if v.size else np.inf
            m = s.model
            res = X[1:] - X[:-1] @ m.A.T - U @ m.B.T
            out[f"dynamics[{j}]"] = -float(np.max(np.abs(res), initial=0.0))
            if j + 1 < len(arrays):
                out[f"projection[{j}]"] = -self._projection_residual(j, X[-1], *arrays[j + 1])
        if state is not None:
            out["initial"] = self._initial_value(np.asarray(state, dtype=float), arrays[0][0][0])
        return out

    def _projection_residual(self, j: int, x_end, Z, V) -> float:
        P = self.horizon.projections[j]
        nx = self.horizon.segments[j].model.nx
        Mx, Mu = P.matrix[:, :nx], P.matrix[:, nx:]
        target = np.concatenate([Z[0], V[0]]) - Mx @ x_end
        if P.uses_input:
            u, *_ = np.linalg.lstsq(Mu, target, rcond=None)
            target = target - Mu @ u
        return float(np.max(np.abs(target)))

    def _initial_value(self, x0, xbar0) -> float:
        kind, _, data = self._lift
        if kind == "none":
            return -float(np.max(np.abs(xbar0 - x0)))
        if kind == "H":
            H, h = data
            return float(np.min(h - H @ (x0 - xbar0)))
        return 1.0 - _gauge(data, x0 - xbar0)  # lifted zonotope or HullSum: 1 - gauge of x0 - x_nom_0

    # ------------------------------------------------------------------ solving
    @property
    def settings(self) -> dict[str, Any]:
        """The IPOPT options in use (pinned :data:`IPOPT_SETTINGS` and any overrides)."""
        return dict(self._options)

    def solve(self, state, k: int, initial_guess=None) -> ReferenceResult:
        """Solve eq. (21) at the measured ``state`` and absolute step ``k``.

        Parameters
        ----------
        state : (n_x,) array_like
        k : int
            Absolute time step (position of moving obstacles).
        initial_guess : list of plan segments or ReferenceResult, optional
            A plan (items with ``states`` and nominal ``inputs``, e.g. the controller's
            ``StepInfo.plan``) is used as it is; a previous :class:`ReferenceResult` is shifted one
            step (:meth:`ReferenceResult.shifted`); ``None`` holds ``x0`` (see :data:`WARM_START_RULE`).
        """
        x0 = np.asarray(state, dtype=float).ravel()
        nx0 = self.horizon.segments[0].model.nx
        if x0.shape != (nx0,):
            raise ValidationError(f"state must have {nx0} entries; got {x0.size}")
        if isinstance(initial_guess, ReferenceResult):
            initial_guess = initial_guess.shifted()
        y0 = self._pack(initial_guess if initial_guess is not None else self._hold(x0, k), x0)
        t0 = time.perf_counter()
        sol = self._solver(x0=y0, p=np.r_[x0, float(k)], lbg=self._lbg, ubg=self._ubg, lbx=self._lbx, ubx=self._ubx)
        seconds = time.perf_counter() - t0
        st = self._solver.stats()
        plan = self._unpack(sol["x"].full().ravel(), k)
        return ReferenceResult(float(sol["f"]), plan, plan[0].states[0].copy(), bool(st.get("success")),
                               str(st.get("return_status")), int(st.get("iter_count", -1)), seconds)

    def _hold(self, x0: np.ndarray, k: int) -> list[SegmentPlan]:
        """Every state at ``x0`` (mapped by the projections with zero input), inputs zero."""
        out, x = [], x0
        for j, (s, k0) in enumerate(zip(self.horizon.segments, self.horizon.starts)):
            if j:
                x, _ = self.horizon.projections[j - 1](x)
            out.append(SegmentPlan(s.kind, s.model.name, k + k0 + np.arange(s.steps + 1),
                                        np.tile(x, (s.steps + 1, 1)), np.zeros((s.steps, s.model.nu))))
        return out

    def _pack(self, plan, x0: np.ndarray) -> np.ndarray:
        arrays = self._plan_arrays(plan)
        y = np.zeros(self.n_variables)
        for j, ((X, U), sd, (xs, vs, extra)) in enumerate(zip(arrays, self._segs, self._cols)):
            y[xs[0]:xs[1]] = X.ravel()
            y[vs[0]:vs[1]] = (U + X[:-1] @ sd.K.T).ravel()  # nu = u_nom + K x_nom
            if extra is not None:  # u_Ns that best reproduces the next segment's first state and input
                P = self.horizon.projections[j]
                nx = X.shape[1]
                Zn, Vn = arrays[j + 1]
                u, *_ = np.linalg.lstsq(P.matrix[:, nx:], np.r_[Zn[0], Vn[0]] - P.matrix[:, :nx] @ X[-1], rcond=None)
                y[extra[0]:extra[1]] = u + sd.K @ X[-1]
        kind, _, data = self._lift
        a, b = self._lift_cols
        if kind == "zonotope":
            lam, *_ = np.linalg.lstsq(data.generators, x0 - arrays[0][0][0] - data.center, rcond=None)
            y[a:b] = np.clip(lam, -1.0, 1.0)
        elif kind == "hull":
            y[a:b] = np.concatenate([np.full(p.shape[1], 1.0 / p.shape[1]) for p in data.points])
        return y

    def _unpack(self, y: np.ndarray, k: int) -> list[SegmentPlan]:
        out = []
        for sd, s, (xs, vs, _) in zip(self._segs, self.horizon.segments, self._cols):
            X = y[xs[0]:xs[1]].reshape(sd.N + 1, s.model.nx)
            V = y[vs[0]:vs[1]].reshape(sd.N, s.model.nu)
            out.append(SegmentPlan(s.kind, s.model.name, k + sd.start + np.arange(sd.N + 1), X,
                                        V - X[:-1] @ sd.K.T))
        return out


def _support_sym(ca, S: ConvexSet, n):
    """Support function ``h_S(n)`` as a CasADi expression (zonotope: smoothed ``|.|``; HullSum: max)."""
    if isinstance(S, Zonotope):
        t = ca.mtimes(ca.DM(S.generators).T, n)
        return ca.dot(ca.DM(S.center), n) + ca.sum1(ca.sqrt(t * t + SMOOTHING))
    return sum(ca.mmax(ca.mtimes(ca.DM(p).T, n)) for p in S.points)


def _gauge(S: Zonotope | HullSum, e: np.ndarray) -> float:
    """Smallest ``t`` with ``e ∈ c + t (S - c)`` (``e ∈ S`` iff ``t <= 1``), by a linear program."""
    from scipy.linalg import block_diag
    from scipy.optimize import linprog

    if isinstance(S, Zonotope):  # G lam = e - c, |lam_i| <= t
        G, m = S.generators, S.order
        A_eq, b_eq = np.hstack([G, np.zeros((S.dim, 1))]), e - S.center
        A_ub = np.vstack([np.hstack([np.eye(m), -np.ones((m, 1))]), np.hstack([-np.eye(m), -np.ones((m, 1))])])
        res = linprog(np.r_[np.zeros(m), 1.0], A_ub=A_ub, b_ub=np.zeros(2 * m), A_eq=A_eq, b_eq=b_eq,
                      bounds=[(None, None)] * m + [(0, None)], method="highs")
    else:  # V w = e, w >= 0, the weights of each point set sum to t (every conv V_i holds the origin)
        V = np.hstack(S.points)
        blocks = block_diag(*[np.ones((1, p.shape[1])) for p in S.points])
        A_eq = np.vstack([np.hstack([V, np.zeros((S.dim, 1))]), np.hstack([blocks, -np.ones((len(S.points), 1))])])
        res = linprog(np.r_[np.zeros(V.shape[1]), 1.0], A_eq=A_eq, b_eq=np.r_[e, np.zeros(len(S.points))],
                      bounds=(0, None), method="highs")
    return float(res.fun) if res.status == 0 else np.inf
