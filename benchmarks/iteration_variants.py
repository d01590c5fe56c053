"""Variants of the sequential-convex iterations at long horizons (docs/rejected.md; the chance rows at their fixed point
near it are the library's since, ``CUT_FIXED_POINT_BAND``).

    python benchmarks/iteration_variants.py [--methods granularity,single_rsmpc,single_rmpc] [--horizon 80]
                                            [--seeds 6] [--variants plain,curvature,fixed_point,fixed_point_near]
                                            [--side-choice] [--solver piqp] [--band 0]

Each variant is a controller of the paper's robot (single start unless ``--side-choice``; PIQP unless ``--solver``)
whose iterations are changed from outside, without touching the library:

* ``plain``: the library's iterations (``--band``: with that ``CUT_FIXED_POINT_BAND``; the variants below were
  measured with ``--band 0``, the paper's cut at every point, before the library took the fixed point near it).
* ``curvature``: every QP's cost gains ``1/2 (p - p̂)ᵀ W (p - p̂)`` on each stage's position, with ``W`` the obstacle
  rows' multipliers times the symmetrised Jacobian of their normals (central differences) — the Newton term of the
  stationarity ``∇f + Σ y n(p̂) = 0``, which leaves every fixed point of the iterations where it is.  Per stage it is
  scaled down until the position block of the Hessian keeps ``CURVATURE_FLOOR`` of its own (PIQP needs a convex
  QP).  A step's first QP takes the last plan's multipliers moved one stage on.
* ``fixed_point``: a chance row (the first-order cut of an ellipse, eq. (20)) is linearised not at its point but at
  the point of the same ray from the ellipse's centre where the cut holds with equality at its own point
  (``r* = Mκ + sqrt((Mκ)² + 1)`` in the ellipse's unit coordinates, ``M`` the row's margin and back-off, ``κ`` the
  gradient's scale along the ray): the same normal, and the same row wherever the point is a fixed point already.
* ``fixed_point_near``: the same, only for rows whose point lies within ``NEAR`` (unit coordinates) of ``r*``.
* ``fixed_point_later``: the same for every row, from a run's second QP on (its first QP keeps the paper's cuts).
* ``fixed_point_warm``: the same for every row, except in a fresh controller's step (the cold start's).

Per variant: QPs over ``seeds`` 40-step closed loops (seed i: the bench's noise), their median and mean per step,
steps at the cap of 10 and steps not ``optimal``, QPs the back-end did not solve, and each loop's closed-loop cost
(``Σ ||x - r||²_Q + ||u||²_R`` of the detailed model): equal costs are the same loops.  The variants run partly in
NumPy, so compare their QP counts, not their times.
"""

from __future__ import annotations

import argparse
import types

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from granmpc import settings
from granmpc.constraints import EllipseObstacle
from granmpc.controller import SOLUTION_PRESENT, Status
from granmpc.qp.obstacles import ObstacleRows
from granmpc.qp.shift import row_shift
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario

CURVATURE_FLOOR = 0.05  #: the share of a stage's position block the curvature term leaves
NEAR = 1.0  #: ``fixed_point_near``: rows within this distance of their fixed point (ellipse unit coordinates)
STEP = 1e-6  #: central differences of the normals


class Curvature:
    """The curvature term of ``curvature`` on a controller's PIQP back-end (its ``P`` pattern widened once)."""

    def __init__(self, ctrl):
        qp = self.qp = ctrl.qp
        self.d = qp.obstacle_rows[0].cols.shape[1]
        assert self.d == 2, "the robot's planar positions"
        self.pairs, self.of_row = np.unique(qp._flat_cols.reshape(-1, 2), axis=0, return_inverse=True)
        self.of_row = self.of_row.ravel()
        self.first = np.zeros(len(self.pairs), int)
        self.first[self.of_row[::-1]] = np.arange(len(self.of_row))[::-1]
        P = sp.coo_matrix(qp.P)
        a, b = self.pairs[:, 0], self.pairs[:, 1]
        rows, cols = np.r_[P.row, a, a, b], np.r_[P.col, a, b, b]
        wide = sp.csc_matrix((np.r_[P.data, np.zeros(3 * len(a))], (rows, cols)), shape=P.shape)
        wide.sum_duplicates()
        self.Pt = sp.triu(wide, format="csc")
        self.Pt.sort_indices()
        self.P0 = self.Pt.data.copy()
        self.slots = np.array([[self._slot(i, i), self._slot(i, j), self._slot(j, j)] for i, j in self.pairs])
        dense = sp.csc_matrix(qp.P)
        self.blocks = np.array([dense[np.ix_([i, j], [i, j])].toarray() for i, j in self.pairs])
        self.usable = np.linalg.eigvalsh(self.blocks).min(axis=1) > 1e-9  # a stage without position cost: none
        self.L = np.linalg.cholesky(np.where(self.usable[:, None, None], self.blocks, np.eye(2)))
        self.Li = np.linalg.inv(self.L)
        be = qp.backend
        be.solver.setup(self.Pt, np.asarray(qp.q, float), be._Ae, be._b, be._G, be._hl, be._hu)
        self.shift = row_shift(qp.A, qp.l, qp.u, qp._shift, qp.obstacle_rows, qp.initial_rows)

    def _slot(self, i: int, j: int) -> int:
        lo, hi = self.Pt.indptr[j], self.Pt.indptr[j + 1]
        return lo + int(np.searchsorted(self.Pt.indices[lo:hi], i))

    def term(self, points: np.ndarray, y: np.ndarray, k: int) -> np.ndarray:
        """``W`` per position pair at the flat ``points`` with multipliers ``y`` (clipped, see the module)."""
        qp, rows = self.qp, self.qp._obstacle_row_ids
        R = rows.size
        vals, upper = np.zeros(qp._obstacle_ids.size), np.zeros(R)
        J = np.zeros((R, 2, 2))
        for j in range(2):
            normals = []
            for s in (1.0, -1.0):
                p = points.copy()
                p[j::2] += s * STEP
                qp._halfspaces(p, k, vals, upper)
                normals.append(vals.reshape(R, 2).copy())
            J[:, :, j] = (normals[0] - normals[1]) / (2 * STEP)
        per_row = np.maximum(y[rows], 0.0)[:, None, None] * 0.5 * (J + J.transpose(0, 2, 1))
        W = np.zeros((len(self.pairs), 2, 2))
        np.add.at(W, self.of_row, per_row)
        W[~self.usable] = 0.0
        M = self.Li @ W @ self.Li.transpose(0, 2, 1)
        ev, V = np.linalg.eigh(M)
        ev = np.maximum(ev, -(1.0 - CURVATURE_FLOOR))
        return self.L @ (V * ev[:, None, :]) @ V.transpose(0, 2, 1) @ self.L.transpose(0, 2, 1)

    def apply(self, points: np.ndarray, y: np.ndarray | None, k: int) -> None:
        """Hand the back-end the cost with the curvature term at ``points`` (none without multipliers)."""
        qp, be = self.qp, self.qp.backend
        W = np.zeros((len(self.pairs), 2, 2)) if y is None else self.term(points, y, k)
        self.Pt.data[:] = self.P0
        for c, (i, j) in enumerate(((0, 0), (0, 1), (1, 1))):
            self.Pt.data[self.slots[:, c]] += W[:, i, j]
        q = np.asarray(qp.q, float).copy()
        at = points.reshape(-1, 2)[self.first]
        np.add.at(q, self.pairs.ravel(), -np.einsum("bij,bj->bi", W, at).ravel())
        be.solver.update(P=self.Pt)
        be._c = q
        be._changed.add("c")


def fixed_point_rows(near: float | None, state: dict | None = None):
    """``ObstacleRows.halfspaces`` with the chance rows of an ellipse linearised at their ray's fixed point (with a
    ``state``: only where ``state[state["when"]]``: ``"later"``, a run's QPs after its first; ``"warm"``, a step of a
    controller with a plan)."""
    def halfspaces(self, points, k, backoff):
        normals, upper = ObstacleRows.halfspaces(self, points, k, backoff)
        if not (self.first_order and isinstance(self.geometry, EllipseObstacle)) or (
                state is not None and not state.get(state["when"])):
            return normals, upper
        geo, steps = self.geometry, k + self.steps
        centre, a = geo.centers(steps), geo.semi_axes
        rel = (np.asarray(points, float) - centre) / a
        r = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        small = r < 1e-9
        rel[small] = geo.fallback_direction / a
        r[small] = np.linalg.norm(rel[small], axis=1)
        u = rel / r[:, None]
        kappa = np.linalg.norm(u / a, axis=1)
        M = self.margin(normals) + backoff
        r_star = M * kappa + np.sqrt((M * kappa) ** 2 + 1.0)
        at_fixed = np.einsum("ij,ij->i", normals, centre + r_star[:, None] * u * a)
        use = np.ones(r.size, bool) if near is None else np.abs(r - r_star) <= near
        return normals, np.where(use, at_fixed, upper)
    return halfspaces


def hook_iterations(ctrl, curvature: Curvature | None, counts: dict) -> None:
    """The controller's own iterations (``Controller._iterate``), hooked from outside: each run starts from the seeded
    multipliers (``counts["seed"]``, consumed), the curvature term goes in between each linearisation and its solve
    with the multipliers of the run's last solved QP, ``counts["later"]`` says whether the run has solved a QP, and
    ``counts["unsolved"]`` counts the QPs the back-end did not solve."""
    qp, iterate, linearise, solve = ctrl.qp, ctrl._iterate, ctrl.qp.linearise, ctrl.qp.solve
    run = {}

    def _iterate(points, k, warm, known=None, limit=None):
        run["y"], counts["seed"], counts["later"] = counts.get("seed"), None, False
        return iterate(points, k, warm, known, limit)

    def _linearise(points, k):
        run["points"], run["k"] = points, k
        return linearise(points, k)

    def _solve(warm=None):
        if curvature is not None:
            curvature.apply(run["points"], run["y"], run["k"])
        res = solve(warm)
        if res.status in SOLUTION_PRESENT:
            run["y"], counts["later"] = res.y, True
        else:
            counts["unsolved"] += 1
        return res

    ctrl._iterate, qp.linearise, qp.solve = _iterate, _linearise, _solve


def controller(scen, method: str, N: int, variant: str, side_choice: bool, solver: str = "piqp"):
    steps = [N] if method == "single_rmpc" else [7, N - 7]
    ctrl = study_controller(scen, method, "paper", steps=steps, solver=solver, side_choice=side_choice)
    counts = {"unsolved": 0}
    if variant == "curvature" and solver != "piqp":
        raise SystemExit("the curvature variant needs --solver piqp (it widens PIQP's cost pattern)")
    curvature = Curvature(ctrl) if variant == "curvature" else None
    if variant.startswith("fixed_point"):
        counts["when"] = {"fixed_point_later": "later", "fixed_point_warm": "warm"}.get(variant)
        rows = fixed_point_rows(NEAR if variant == "fixed_point_near" else None,
                                counts if counts["when"] else None)
        for ob in ctrl.qp.obstacle_rows:
            ob.halfspaces = types.MethodType(rows, ob)
        ctrl.qp._fused = None  # (the compiled pass would bypass the rows' own method)
    hook_iterations(ctrl, curvature, counts)
    return ctrl, curvature, counts


def loops(scen, method: str, N: int, variant: str, seeds: int, side_choice: bool, solver: str = "piqp") -> dict:
    ctrl, curvature, counts = controller(scen, method, N, variant, side_choice, solver)
    det, cost = scen.models["detailed"], scen.costs["detailed"]
    qps, not_optimal, costs = [], 0, []
    for seed in range(seeds):
        x, rng, total = scen.initial_state.copy(), np.random.default_rng(seed), 0.0
        ctrl.reset()
        for k in range(40):
            if curvature is not None and ctrl._duals is not None:
                counts["seed"] = ctrl._duals[curvature.shift]
            counts["warm"] = ctrl._x is not None  # (fixed_point_warm: not in a fresh controller's step)
            u, info = ctrl.step(x, k)
            qps.append(info.scp_iterations)
            not_optimal += info.status is not Status.OPTIMAL
            e = x - cost.reference
            total += float(e @ cost.Q @ e + u @ cost.R @ u)
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        costs.append(total)
    q = np.array(qps)
    return dict(qps=int(q.sum()), median=float(np.median(q)), mean=float(q.mean()), cap=int((q >= 10).sum()),
                not_optimal=not_optimal, unsolved=counts["unsolved"], costs=costs)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--methods", default="granularity,single_rsmpc,single_rmpc")
    ap.add_argument("--horizon", type=int, default=80)
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--variants", default="plain,curvature,fixed_point,fixed_point_near")
    ap.add_argument("--side-choice", action="store_true")
    ap.add_argument("--solver", default="piqp", help="the back-end (curvature: PIQP only)")
    ap.add_argument("--band", type=float, default=None,
                    help="granmpc.settings.CUT_FIXED_POINT_BAND for every variant (default: the library's; 0: the"
                         " paper's cut at every point, on which the other variants were measured)")
    a = ap.parse_args(argv)
    scen = load_scenario("robot_paper")
    if a.band is not None:
        settings.CUT_FIXED_POINT_BAND = a.band
    with threadpool_limits(1, user_api="blas"):
        for method in a.methods.split(","):
            for variant in a.variants.split(","):
                r = loops(scen, method, a.horizon, variant, a.seeds, a.side_choice, a.solver)
                print(f"{method:12s} N={a.horizon} {variant:17s} QPs {r['qps']:4d} (per step median {r['median']:.1f},"
                      f" mean {r['mean']:.2f}), at the cap {r['cap']}, not optimal {r['not_optimal']}, unsolved QPs"
                      f" {r['unsolved']}; closed-loop costs " + " ".join(f"{c:.1f}" for c in r["costs"]), flush=True)


if __name__ == "__main__":
    main()
