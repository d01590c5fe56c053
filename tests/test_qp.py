"""The QP against an independent CVXPY formulation, and plans against the true non-convex constraints."""

import cvxpy as cp
import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.stats import norm

from granmpc.constraints import BoxObstacle, EllipseObstacle


def _independent_granularity_qp(robot, ctrl, x0, points, k=0):
    """Paper eq. (modifiedocp) for the robot written directly in CVXPY (u_nom as variables)."""
    det, coarse = robot.models["detailed"], robot.models["coarse"]
    Ns, Nl = 7, 13
    Z = ctrl.tightening[0].Z
    G = Z.generators
    hz = np.abs(G).sum(axis=1)  # support along the axes (symmetric)
    hkz = np.abs(det.gain @ G).sum(axis=1)
    Cp = G[[0, 2]]  # position part of Z
    cd, cc = robot.costs["detailed"], robot.costs["coarse"]
    x = cp.Variable((Ns + 1, 4))
    u = cp.Variable((Ns, 2))
    lam = cp.Variable(G.shape[1])
    z = cp.Variable((Nl + 1, 2))
    v = cp.Variable((Nl, 2))
    cons = [x0 - x[0] == G @ lam, cp.abs(lam) <= 1]
    for i in range(Ns):
        cons += [x[i + 1] == det.A @ x[i] + det.B @ u[i], cp.abs(u[i]) <= 3 - hkz]
    for i in range(Ns + 1):
        cons += [cp.abs(x[i, [1, 3]]) <= 3 - hz[[1, 3]], x[i, 2] <= 2.5 - hz[2], x[i, 2] >= -0.5 + hz[2]]
    cons += [z[0] == x[Ns, [0, 2]], v[0] == x[Ns, [1, 3]]]
    Phi_c = coarse.A - coarse.B @ coarse.gain
    S = np.zeros((2, 2))
    covs = []
    for _ in range(Ns):  # Sigma_Ns pre-computed from 0 (paper)
        S = Phi_c @ S @ Phi_c.T + coarse.noise_cov
    for _ in range(Nl + 1):
        covs.append(S)
        S = Phi_c @ S @ Phi_c.T + coarse.noise_cov
    q = norm.ppf(robot.risk)
    for i in range(Nl):
        cons += [z[i + 1] == z[i] + 0.2 * v[i], cp.abs(v[i]) <= 3]
        if i:
            cons += [cp.abs(v[i] - v[i - 1]) <= 0.6]
    for i in range(Nl + 1):
        m = q * np.sqrt(covs[i][1, 1])
        cons += [z[i, 1] <= 2.5 - m, z[i, 1] >= -0.5 + m]
    # obstacles, linearised at the given points (the same geometry the controller uses)
    for o, pts in zip(robot.obstacles, points):
        rob, sto = pts
        n, c = o.supporting_halfspaces(rob, k + np.arange(Ns + 1))
        for i in range(Ns + 1):
            cons += [n[i] @ x[i, [0, 2]] <= c[i] - np.abs(n[i] @ Cp).sum()]
        if isinstance(o, EllipseObstacle):  # paper eq. (7): g linearised at the point, gamma from its gradient
            m = o.centers(k + Ns + np.arange(Nl + 1))
            for i in range(Nl + 1):
                rel = (sto[i] - m[i]) / o.semi_axes
                g, grad = rel @ rel - 1, 2 * rel / o.semi_axes
                cons += [g + grad @ (z[i] - sto[i]) >= q * np.sqrt(grad @ covs[i] @ grad)]
            continue
        n, c = o.supporting_halfspaces(sto, k + Ns + np.arange(Nl + 1))  # a box: g is linear on each face
        for i in range(Nl + 1):
            cons += [n[i] @ z[i] <= c[i] - q * np.sqrt(n[i] @ covs[i] @ n[i])]
    cost = 0
    for i in range(Ns):
        cost += cp.quad_form(x[i] - cd.reference, cd.Q) + cp.quad_form(u[i], cd.R)
    for i in range(Nl):
        cost += cp.quad_form(z[i] - cc.reference, cc.Q) + cp.quad_form(v[i], cc.R)
    cost += cp.quad_form(z[Nl] - cc.reference, cc.terminal)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    return prob.value, x.value, u.value, z.value


@pytest.mark.parametrize("x0", [np.zeros(4), np.array([4.0, 2.0, 0.6, 0.3]), np.array([8.5, 1.5, 1.8, 0.0])])
def test_qp_matches_independent_cvxpy_solution(robot, x0):
    ctrl = robot.controller("granularity", backoff=0.0)
    ctrl.step(x0, 5)
    sol = ctrl.solution
    # re-linearise at the converged iterate and solve once more
    qp = ctrl.qp
    qp.linearise(qp.positions(sol), 5)
    res = qp.solve()
    assert res.status == "solved"
    points = []
    for o in robot.obstacles:
        groups = [g for g in qp.obstacle_rows if g.source is o]
        points.append((sol[groups[0].cols], sol[groups[1].cols]))
    val, xr, ur, zr = _independent_granularity_qp(robot, ctrl, x0, points, k=5)
    # stated tolerance: relative 1e-5 on the objective, 2e-3 on the trajectories (OSQP eps 1e-6)
    assert qp.objective(res.x) == pytest.approx(val, rel=1e-5)
    plan = qp.plan(res.x, 5)
    np.testing.assert_allclose(plan[0].states, xr, atol=2e-3)
    np.testing.assert_allclose(plan[1].states, zr, atol=2e-3)
    np.testing.assert_allclose(plan[0].inputs, ur, atol=2e-3)


def _polygon_distance(point, verts):
    """Euclidean distance from a point to a convex polygon (0 inside)."""
    n = len(verts)
    inside = True
    best = np.inf
    for i in range(n):
        a, b = verts[i], verts[(i + 1) % n]
        e = b - a
        if e[0] * (point[1] - a[1]) - e[1] * (point[0] - a[0]) < 0:
            inside = False
        t = np.clip(np.dot(point - a, e) / max(np.dot(e, e), 1e-300), 0, 1)
        best = min(best, np.linalg.norm(point - (a + t * e)))
    return 0.0 if inside else best


def _box_overlaps(center, gens, lo, hi, tol):
    """Whether center + gens @ lam (|lam| <= 1) meets the interior of [lo, hi] (shrunk by tol)."""
    m = gens.shape[1]
    A = np.vstack([gens, -gens])
    b = np.concatenate([hi - tol - center, center - lo - tol])
    res = linprog(np.zeros(m), A_ub=A, b_ub=b, bounds=[(-1, 1)] * m, method="highs")
    return res.status == 0


@pytest.mark.parametrize("method", ["granularity", "single_rsmpc", "single_rmpc"])
def test_closed_loop_plans_and_real_robot_satisfy_true_constraints(robot, method):
    ctrl = robot.controller(method)
    det = robot.models["detailed"]
    Z = ctrl.Z
    Gp = Z.generators[[0, 2]]
    from granmpc.sets import Zonotope

    tube = Zonotope(np.zeros(2), Gp).vertices_2d()
    ell = next(o for o in robot.obstacles if isinstance(o, EllipseObstacle))
    box = next(o for o in robot.obstacles if isinstance(o, BoxObstacle))
    rng = np.random.default_rng(0)
    x = robot.initial_state.copy()
    tol = 1e-6
    for k in range(35):
        u, info = ctrl.step(x, k)
        assert info.feasible, info.message
        assert info.residual <= ctrl.qp.backoff
        assert np.all(np.abs(u) <= 3 + 1e-9)
        for seg in info.plan:
            pos = seg.states[:, [0, 2]] if seg.states.shape[1] == 4 else seg.states
            if seg.kind == "robust":
                for p, t in zip(pos, seg.steps):
                    # the whole tube p + C Z stays outside the ellipse and the box (robust constraint)
                    assert _polygon_distance(ell.centers([t])[0], p + tube) >= 1.0 - tol
                    assert not _box_overlaps(p, Gp, box.lower, box.upper, tol)
            else:
                assert np.all(ell.distance_function(pos, seg.steps) >= -tol)
                assert np.all(box.distance_function(pos, seg.steps) >= -tol)
        d = rng.uniform(det.disturbance.lower, det.disturbance.upper)
        x = det.A @ x + det.B @ u + d
        p = x[[0, 2]][None]
        assert ell.distance_function(p, [k + 1])[0] >= 0
        assert box.distance_function(p, [k + 1])[0] >= 0
        assert -0.5 <= x[2] <= 2.5 and np.all(np.abs(x[[1, 3]]) <= 3)


def test_a_screened_linearisation_is_infeasible_and_judged_again_for_a_new_state(robot):
    """Pushing the moving obstacle's points ahead of it puts the robot's present position behind a row at the
    first step: ``linearise`` says so, hands nothing over, ``solve`` answers INFEASIBLE without the back-end;
    a measured state ahead of the obstacle is judged again and solved with the rows written."""
    from granmpc.controller import Controller
    from granmpc.sides import pushed
    from granmpc.solvers import QPStatus

    ctrl = Controller(robot.horizon("granularity"), robot.obstacles, solver="daqp")
    qp, x0 = ctrl.qp, robot.initial_state.copy()
    ctrl.step(x0, 0)
    moving = max(robot.obstacles, key=lambda o: float(np.abs(getattr(o, "velocity", np.zeros(1))).max()))
    pts = [pushed(g.geometry, p, g.steps, 0, +1) if g.source is moving else p
           for g, p in zip(qp.obstacle_rows, qp.positions(ctrl.solution))]
    qp.set_initial_state(x0)
    solves = []
    backend_solve = qp.backend.solve
    qp.backend.solve = lambda: solves.append(1) or backend_solve()
    assert qp.linearise(pts, 0) is False and "first step" in qp.excluded_start()
    res = qp.solve()
    assert res.status is QPStatus.INFEASIBLE and "not solved" in res.message and solves == []
    ahead = x0.copy()
    ahead[0] = moving.center[0] + 3 * moving.semi_axes[0]  # the robot in front of the obstacle
    qp.set_initial_state(ahead)
    assert qp.excluded_start() is None
    qp.solve()
    assert solves == [1] and not qp._rows_pending  # the written rows handed over, then solved


@pytest.mark.parametrize("method", ["granularity", "single_rmpc"])
def test_flat_shifted_positions_and_obstacle_products_are_the_per_group_ones(robot, method):
    """The shifted linearisation points gathered flat are the per-group shifted points flattened, bit for bit, for
    every shift (beyond the plan's end too); the obstacle rows' products from their entries are ``(A x)`` of them."""
    from granmpc.study.reproduction.paper import study_controller

    ctrl = study_controller(robot, method, "paper")
    ctrl.step(robot.initial_state, 0)
    qp, x = ctrl.qp, ctrl.solution
    for shift in (1, 2, 5, qp.horizon.length + 3):
        np.testing.assert_array_equal(qp.shifted_flat_positions(x, shift), qp.flatten(qp.shifted_positions(x, shift)))
    rng = np.random.default_rng(2)
    y = rng.normal(size=x.size)
    np.testing.assert_allclose(qp._obstacle_products(y), (qp.A @ y)[qp._obstacle_row_ids], rtol=1e-14, atol=1e-13)
    assert qp._obstacle_rows_linearised_only
