"""Reference NLP: the same OCP with the exact non-linear obstacle constraints, solved by IPOPT (CasADi).

Optional extra ``granmpc[nlp]``.  The reference is written the way a do-mpc user or the paper's
authors would write the OCP: one non-linear program over the whole horizon, solved by an
interior-point NLP solver.  It shares with :class:`~granmpc.qp.HorizonQP` the decision vector,
the cost, every linear row (initial set, dynamics, projections, tightened bounds, the back-off)
and the obstacle *functions*; only the obstacle rows differ.  Where the QP has, per
sequential-convex iteration, the supporting halfspace at the iterate ``p_hat``,

    n(p_hat)^T p <= c(p_hat) - margin(n(p_hat)),

the NLP has the same expression with ``p_hat = p``, i.e. the exact non-convex constraint:

* ellipse (radial projection, as the QP): ``g(p)^T (p - q(p)) >= margin(g(p))``, with ``q(p)`` the
  radial projection of ``p`` on the ellipse and ``g(p)`` the unit outward normal there (for a
  circle: ``|p - m| - a >= margin``);
* box: signed distance to the box ``>= margin(g(p))``, ``g`` the unit direction from the closest box
  point (the Euclidean distance to a convex set is continuously differentiable outside it).

``margin`` is the robust ``sum |g^T C G|`` of the zonotope ``Z`` or the stochastic
``Phi^{-1}(p) sqrt(g^T Sigma_k g)``.  At a converged sequential-convex solution the QP's rows
coincide with these constraints, so both methods should find the same local optimum.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle
from ..errors import ValidationError
from ..horizon import ROBUST

__all__ = ["ReferenceNLP", "NLPResult", "have_casadi"]


def have_casadi() -> bool:
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass
class NLPResult:
    x: np.ndarray
    objective: float
    status: str
    success: bool
    iterations: int
    seconds: float


class ReferenceNLP:
    """IPOPT reference for a controller's OCP (see module docstring).

    Parameters
    ----------
    controller : Controller
        Its :class:`~granmpc.qp.HorizonQP` defines the problem.
    ipopt_options : dict, optional
        Extra IPOPT options (``ipopt.tol`` etc. without the ``ipopt.`` prefix).
    """

    def __init__(self, controller, ipopt_options: dict | None = None):
        try:
            import casadi as ca
        except ImportError as exc:
            raise ValidationError("the reference NLP needs CasADi: pip install 'granmpc[nlp]'") from exc
        qp = controller.qp
        self.qp = qp
        n = qp.n_variables
        y = ca.SX.sym("y", n)
        kpar = ca.SX.sym("k")
        P = ca.DM(qp.P.tocsc())
        obj = 0.5 * ca.dot(y, ca.mtimes(P, y)) + ca.dot(ca.DM(qp.q), y) + qp.cost_constant
        obstacle_rows = np.zeros(qp.n_constraints, dtype=bool)
        for ob in qp.obstacle_rows:
            obstacle_rows[ob.rows] = True
        self.lin_rows = np.flatnonzero(~obstacle_rows)
        A_lin = qp.A[self.lin_rows]
        g_parts = [ca.mtimes(ca.DM(A_lin.tocsc()), y)]
        for ob in qp.obstacle_rows:
            g_parts.append(self._obstacle_expr(ca, y, kpar, ob))
        g = ca.vertcat(*g_parts)
        self.n_obstacle = int(g.shape[0] - self.lin_rows.size)
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 1000,
                "ipopt.tol": 1e-8}
        for k, v in (ipopt_options or {}).items():
            opts[f"ipopt.{k}"] = v
        self.solver = ca.nlpsol("granmpc_reference", "ipopt", {"x": y, "f": obj, "g": g, "p": kpar}, opts)
        self.backoff = qp.backoff

    @staticmethod
    def _margin(ca, ob, gvec, i):
        if ob.kind == ROBUST:
            if ob.margin_gens is not None:
                return ca.sum1(ca.fabs(ca.mtimes(ca.DM(ob.margin_gens.T), gvec)))
            if ob.margin_set is not None:
                raise ValidationError("the reference NLP supports zonotope tube sets only")
            return 0
        S = ca.DM(ob.cov[i])
        return ob.quantile * ca.sqrt(ca.mtimes([gvec.T, S, gvec]) + 1e-16)

    def _obstacle_expr(self, ca, y, kpar, ob):
        geo = ob.obstacle
        out = []
        for i, (cols, step) in enumerate(zip(ob.cols, ob.steps)):
            p = y[[int(c) for c in cols]]
            if isinstance(geo, EllipseObstacle):
                m = ca.DM(geo.center) + (kpar + float(step)) * geo.dt * ca.DM(geo.velocity)
                a = ca.DM(geo.semi_axes)
                rel = (p - m) / a
                r = ca.sqrt(ca.sumsqr(rel) + 1e-16)
                u = rel / r
                q = m + u * a
                gv = u / a
                gv = gv / ca.norm_2(gv)
                out.append(ca.dot(gv, p - q) - self._margin(ca, ob, gv, i))
            elif isinstance(geo, BoxObstacle):
                lo, hi = ca.DM(geo.lower), ca.DM(geo.upper)
                c, half = (lo + hi) / 2, (hi - lo) / 2
                d = ca.fabs(p - c) - half
                dpos = ca.fmax(d, 0)
                outside = ca.sqrt(ca.sumsqr(dpos) + 1e-16) - 1e-8
                inside = ca.fmin(ca.mmax(d), 0)
                q = ca.fmin(ca.fmax(p, lo), hi)
                diff = p - q
                gv = diff / (ca.sqrt(ca.sumsqr(diff)) + 1e-12)
                out.append(outside + inside - self._margin(ca, ob, gv, i))
            else:
                raise ValidationError(f"the reference NLP supports ellipse and box obstacles; got"
                                      f" {type(geo).__name__}")
        return ca.vertcat(*out)

    def solve(self, state, k: int, initial_guess: np.ndarray) -> NLPResult:
        """Solve the OCP at the measured ``state`` and absolute step ``k`` from ``initial_guess``."""
        qp = self.qp
        qp.set_initial_state(np.asarray(state, dtype=float))
        lbg = np.concatenate([qp.l[self.lin_rows], np.full(self.n_obstacle, self.backoff)])
        ubg = np.concatenate([qp.u[self.lin_rows], np.full(self.n_obstacle, np.inf)])
        t0 = time.perf_counter()
        sol = self.solver(x0=np.asarray(initial_guess, dtype=float), lbg=lbg, ubg=ubg, p=float(k))
        dt = time.perf_counter() - t0
        st = self.solver.stats()
        return NLPResult(np.array(sol["x"]).ravel(), float(sol["f"]), str(st.get("return_status")),
                         bool(st.get("success")), int(st.get("iter_count", -1)), dt)
