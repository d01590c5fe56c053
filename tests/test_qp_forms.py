"""The QP's other forms against independent CVXPY solutions of the paper's OCP (eq. ``modifiedocp``).

The robot exercises the H-representation of ``Z``; here the lifting of a coupled 3-D zonotope, the
hull lifting of a polytopic disturbance, a stochastic first segment and robust input-rate
tightening, each written directly from the paper (tube sets through their support functions only).
"""

import cvxpy as cp
import numpy as np
import pytest
from scipy.stats import norm

from granmpc import (
    Box,
    Controller,
    Cost,
    Formulation,
    GaussianModel,
    Horizon,
    HullSum,
    LinearModel,
    Polytope,
    Segment,
    Zonotope,
    lqr_gain,
)


def _robust_reference(model, Z, X: Box, U: Box, rate: Box | None, cost: Cost, N: int, x0):
    """min sum l(x_nom, u_nom) + V_f s.t. x0 - x_nom_0 in Z, nominal dynamics, X ⊖ Z, U ⊖ K Z, rates."""
    A, B, K, D = model.A, model.B, model.gain, model.disturbance
    nx, nu = B.shape
    x = cp.Variable((N + 1, nx))
    u = cp.Variable((N, nu))
    e = x0 - x[0]
    if isinstance(Z, Zonotope):
        lam = cp.Variable(Z.order)
        cons = [e == Z.center + Z.generators @ lam, cp.abs(lam) <= 1]
    else:
        ws = [cp.Variable(p.shape[1], nonneg=True) for p in Z.points]
        cons = [e == sum(p @ w for p, w in zip(Z.points, ws))] + [cp.sum(w) == 1 for w in ws]
    eye, eu = np.eye(nx), np.eye(nu)
    x_hi, x_lo = X.upper - Z.support(eye), X.lower + Z.support(-eye)
    u_hi, u_lo = U.upper - Z.support(-eu @ K), U.lower + Z.support(eu @ K)  # error -K e
    for k in range(N):
        cons += [x[k + 1] == A @ x[k] + B @ u[k], u[k] <= u_hi, u[k] >= u_lo]
    for k in range(N + 1):
        fin_hi, fin_lo = np.isfinite(x_hi), np.isfinite(x_lo)
        cons += [x[k][fin_hi] <= x_hi[fin_hi], x[k][fin_lo] >= x_lo[fin_lo]]
    if rate is not None:
        M = -K @ (model.Phi - eye)  # rate error -K (Phi - I) e - K d
        h = lambda n: Z.support(n @ M) + D.support(n @ -K)  # noqa: E731
        r_hi = rate.upper - np.array([h(eu[i]) for i in range(nu)])
        r_lo = rate.lower + np.array([h(-eu[i]) for i in range(nu)])
        for k in range(1, N):
            cons += [u[k] - u[k - 1] <= r_hi, u[k] - u[k - 1] >= r_lo]
    obj = sum(cp.quad_form(x[k] - cost.reference, cost.Q) + cp.quad_form(u[k], cost.R) for k in range(N))
    obj += cp.quad_form(x[N] - cost.reference, cost.terminal)
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == "optimal"
    return prob.value, x.value, u.value


def _check(ctrl, value, xr, ur, x0):
    u0, info = ctrl.step(x0, 0)
    assert info.feasible
    assert info.cost == pytest.approx(value, rel=1e-5, abs=1e-7)
    np.testing.assert_allclose(info.plan[0].states, xr, atol=1e-4)
    np.testing.assert_allclose(info.plan[0].inputs, ur, atol=1e-4)
    return info


def test_zonotope_lifting_of_a_coupled_tube():
    """A 3-state chain with a full box D: Z has no planar blocks, so x0 - x_nom_0 in Z is lifted (x = G lam)."""
    A = np.array([[1, 0.1, 0], [0, 1, 0.1], [0, 0, 1]])
    B = np.array([[0.0], [0.0], [0.1]])
    K = lqr_gain(A, B, np.eye(3), np.eye(1))
    m = LinearModel(A, B, K, disturbance=Box.symmetric([0.01, 0.01, 0.01]))
    X, U = Box([-1, -1, -1], [1, 1, 1]), Box([-5], [5])
    cost = Cost(np.eye(3), 0.1 * np.eye(1), [0.5, 0, 0])
    ctrl = Controller(Horizon([Segment(m, 8, "robust", cost, X, U)]), formulation=Formulation(backoff=0.0))
    Z = ctrl.Z
    assert isinstance(Z, Zonotope) and Z.to_polytope() is None  # the lifted form is the one exercised
    assert ctrl.qp.layout.lift_cols.size == Z.order
    x0 = np.array([-0.6, 0.3, -0.2])
    info = _check(ctrl, *_robust_reference(m, Z, X, U, None, cost, 8, x0), x0)
    assert Z.contains(x0 - info.nominal_state, tol=1e-6)


def test_hull_lifting_of_a_polytopic_disturbance_with_rate_tightening():
    """A diamond D gives Z as a HullSum (convex weights per hull); robust input-rate rows are tightened."""
    A = np.array([[1, 0.1], [0, 1]])
    B = np.array([[0.005], [0.1]])
    K = lqr_gain(A, B, np.eye(2), np.eye(1))
    D = Polytope([[1, 1], [1, -1], [-1, 1], [-1, -1]], [0.02, 0.02, 0.02, 0.02])
    m = LinearModel(A, B, K, disturbance=D)
    X, U, rate = Box([-1, -2], [1, 2]), Box([-4], [4]), Box([-0.5], [0.5])
    cost = Cost(np.diag([1.0, 0.1]), 0.01 * np.eye(1), [0.8, 0])
    ctrl = Controller(Horizon([Segment(m, 10, "robust", cost, X, U, rate)]), formulation=Formulation(backoff=0.0))
    assert isinstance(ctrl.Z, HullSum)
    x0 = np.array([-0.5, 0.0])
    value, xr, ur = _robust_reference(m, ctrl.Z, X, U, rate, cost, 10, x0)
    _check(ctrl, value, xr, ur, x0)
    # the rate bound binds at its tightened value 0.5 - 0.0695 (so its tightening is what the comparison checks)
    assert np.max(np.abs(np.diff(ur[:, 0]))) == pytest.approx(0.4305, abs=1e-3)


def test_stochastic_first_segment_starts_at_the_measured_state():
    """z_0 = x0 (paper Assumption 2: e_0 = 0) and chance-tightened rows with Sigma_k from Sigma_0 = 0."""
    dt = 0.2
    m = GaussianModel(np.eye(2), dt * np.eye(2), np.diag([2.0, 3.0]), noise_cov=0.05 * np.eye(2))
    Xi, V = Box([-np.inf, -0.5], [np.inf, 0.6]), Box([-2, -2], [2, 2])
    cost = Cost(np.eye(2), 0.1 * np.eye(2), [3.0, 1.0])
    N, p = 12, 0.9
    ctrl = Controller(Horizon([Segment(m, N, "stochastic", cost, Xi, V)], risk=p), formulation=Formulation(backoff=0.0))
    x0 = np.array([0.0, 0.0])
    # independent: the covariance recursion and the quantile written out
    Phi = m.A - m.B @ m.gain
    S, marg = np.zeros((2, 2)), []
    for _ in range(N + 1):
        marg.append(norm.ppf(p) * np.sqrt(S[1, 1]))
        S = Phi @ S @ Phi.T + m.noise_cov
    z, c = cp.Variable((N + 1, 2)), cp.Variable((N, 2))
    v = [-m.gain @ z[k] + c[k] for k in range(N)]
    cons = [z[0] == x0] + [z[k + 1] == Phi @ z[k] + m.B @ c[k] for k in range(N)]
    cons += [cp.abs(v[k]) <= 2 for k in range(N)]
    cons += [z[k, 1] <= 0.6 - marg[k] for k in range(N + 1)] + [z[k, 1] >= -0.5 + marg[k] for k in range(N + 1)]
    obj = sum(cp.quad_form(z[k] - cost.reference, cost.Q) + cp.quad_form(v[k], cost.R) for k in range(N))
    prob = cp.Problem(cp.Minimize(obj + cp.quad_form(z[N] - cost.reference, cost.terminal)), cons)
    prob.solve(solver=cp.CLARABEL)
    ur = np.array([-m.gain @ z.value[k] + c.value[k] for k in range(N)])
    info = _check(ctrl, prob.value, z.value, ur, x0)
    np.testing.assert_allclose(info.plan[0].states[0], x0, atol=1e-9)
    assert np.max(info.plan[0].states[:, 1]) > 0.6 - marg[-1] - 1e-3  # the chance-tightened bound is active


def test_opposite_facets_of_z_share_one_two_sided_row():
    """A zonotope's facets come in opposite pairs: the initial constraint has one two-sided row per pair, and
    a point satisfies the rows exactly when it is in the polytope (an unpaired facet stays one-sided)."""
    from granmpc.qp.assemble import paired_facets

    rng = np.random.default_rng(3)
    P = Zonotope(np.zeros(2), rng.standard_normal((2, 5))).to_polytope()
    H, h, g = paired_facets(P.H, P.h)
    assert H.shape[0] * 2 == P.H.shape[0] and np.isfinite(g).all()
    Hx, hx = np.vstack([P.H, [[1.0, 1.0]]]), np.r_[P.h, 0.3]  # one more facet, without an opposite
    H2, h2, g2 = paired_facets(Hx, hx)
    assert H2.shape[0] == H.shape[0] + 1 and np.isinf(g2).sum() == 1
    for pt in rng.uniform(-4, 4, (2000, 2)):
        inside = bool(np.all(Hx @ pt <= hx))
        v = H2 @ pt
        assert inside == bool(np.all((v <= h2) & (v >= -g2)))
