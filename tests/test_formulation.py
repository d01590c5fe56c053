"""Where the paper scenario's Gaussian noise acts, and what it gives the stochastic segments (paper Section 4.1).

The paper's ``w`` over-approximates the bounded disturbance ``d``, and ``d`` acts on the velocities
(``|d_vx|, |d_vy| <= 0.1``).  The coarse model has positions only, so its ``w`` enters the positions; the
detailed model of single-model R+SMPC has velocities, so its ``w`` enters there.  The position-noise
reading is kept as the method ``single_rsmpc_position_noise``.
"""

import numpy as np
import pytest


def _closed_form(A, B, K, G, W, steps):
    """``Sigma_k`` of ``e+ = (A - B K) e + G w`` from 0 (paper eq. propagation), written out."""
    Phi, S, out = A - B @ K, np.zeros_like(A), []
    for _ in range(steps + 1):
        out.append(S)
        S = Phi @ S @ Phi.T + G @ W @ G.T
    return np.array(out)


def test_single_model_noise_acts_where_the_disturbance_acts(robot):
    det, gauss = robot.models["detailed"], robot.models["detailed_gaussian"]
    d_rows = {det.state_names[i] for i in np.flatnonzero(det.disturbance.upper)}
    w_rows = {gauss.state_names[i] for i in np.flatnonzero(np.any(gauss.G != 0, axis=1))}
    assert d_rows == w_rows == {"vx", "vy"}
    np.testing.assert_array_equal(gauss.noise_cov, robot.models["coarse"].noise_cov)  # the paper's 0.1 I


def test_single_model_stochastic_covariances_follow_the_velocity_noise(robot):
    """The QP's covariances of single-model R+SMPC are eq. propagation with w on the velocities: the positions get
    variance 0.0042 at Ns (the coarse model's: 0.140 / 0.103), the velocities 0.103."""
    ctrl = robot.controller("single_rsmpc")
    seg = ctrl.horizon.segments[1]
    assert seg.kind == "stochastic" and seg.model.name == "detailed_gaussian"
    G = np.array([[0, 0], [1, 0], [0, 0], [0, 1.0]])
    ref = _closed_form(seg.model.A, seg.model.B, seg.model.gain, G, 0.1 * np.eye(2), 20)[7:]
    np.testing.assert_allclose(ctrl.qp.covariances[1], ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.diag(ref[0])[[0, 2]], 0.004206, rtol=1e-3)
    np.testing.assert_allclose(np.diag(ref[0])[[1, 3]], 0.102875, rtol=1e-3)


def test_position_noise_is_kept_as_an_option(robot):
    ctrl = robot.controller("single_rsmpc_position_noise")
    S = ctrl.qp.covariances[1][0]
    coarse = robot.controller("granularity").qp.covariances[1][0]
    ratio = np.diag(S)[[0, 2]] / np.diag(coarse)
    np.testing.assert_allclose(ratio, [0.3434254 / 0.14028804, 0.3434254 / 0.10304859], rtol=1e-6)
    assert np.all(ratio > 2.4)


# ------------------------------------------------------------------------------ the QP's formulation, item by item
# Written against the public API only (scenario, controller, plan), with the paper's formulas written out here,
# so that the same checks run on earlier versions of the code.
def _paper_cost(horizon, plan) -> float:
    """Paper eq. (modifiedocp): sum over each segment's own inputs of l(x, u), plus the terminal cost."""
    total = 0.0
    for seg, p in zip(horizon.segments, plan):
        c = seg.cost
        r = np.zeros(p.states.shape[1]) if c.reference is None else np.asarray(c.reference)
        e = p.states[:-1] - r
        total += float(np.einsum("ki,ij,kj->", e, c.Q, e) + np.einsum("ki,ij,kj->", p.inputs, c.R, p.inputs))
    c, last = horizon.segments[-1].cost, plan[-1].states[-1]
    r = np.zeros(last.size) if c.reference is None else np.asarray(c.reference)
    V = c.Q if c.terminal is None else c.terminal
    return total + float((last - r) @ V @ (last - r))


def _loop(robot, ctrl, steps):
    det = robot.models["detailed"]
    x, rng, out = np.array(robot.initial_state, dtype=float), np.random.default_rng(7), []
    for k in range(steps):
        u, info = ctrl.step(x, k)
        out.append((k, x.copy(), info))
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return out


@pytest.mark.parametrize("method", ["granularity", "single_rsmpc", "single_rmpc"])
def test_plan_cost_is_the_papers(robot, method):
    """The QP's objective of its plan is the paper's cost of that plan: the input at the switching step Ns is
    costed once, in the first stochastic stage (before: twice in single-model R+SMPC, +||u_Ns||_R^2)."""
    ctrl = robot.controller(method)
    for k, _, info in _loop(robot, ctrl, 8):
        assert info.cost == pytest.approx(_paper_cost(ctrl.horizon, info.plan), rel=1e-9, abs=1e-9), k


def test_switching_input_is_bounded_by_the_stochastic_segment_only(robot):
    """The paper's robust input bounds hold for k <= Ns - 1; u_Ns = v_Ns is bounded by V (|v| <= 3).  Reversing
    at 2 m/s the plan accelerates at the bound: at Ns beyond the robust one (before: held at 2.415 - back-off)."""
    ctrl = robot.controller("single_rsmpc")
    _, info = ctrl.step(np.array([0.0, -2.0, 0.0, 0.0]), 0)
    robust, stoch = info.plan
    bound = 2.4151  # |a_x| <= 3 - h_{-KZ}: the robust input bound of the scenario's tightening (`granmpc sets`: 2.415)
    assert np.all(np.abs(robust.inputs[:, 0]) <= bound + 1e-6)  # k <= Ns - 1: robust
    assert stoch.inputs[0, 0] > bound + 0.1 and stoch.inputs[0, 0] <= 3.0 + 1e-6  # k = Ns: V only


def test_stochastic_ellipse_keeps_the_radius_of_eq_7(robot):
    """Eq. (7) with g = |p - m|^2 - 1: g(z) >= Phi^-1(p) sqrt(grad g^T Sigma grad g), i.e. on the ray from the
    centre r >= q s + sqrt(q^2 s^2 + 1) with s^2 = u^T Sigma u.  Every stochastic step of the granularity plans
    keeps it; the rows that are active keep it with equality (before: the tangent form, 1.270 where eq. (7) asks
    1.306)."""
    from statistics import NormalDist

    ctrl = robot.controller("granularity")
    coarse = robot.models["coarse"]
    ell = next(o for o in robot.obstacles if hasattr(o, "centers"))
    q = NormalDist().inv_cdf(robot.risk)
    Phi, W = coarse.A - coarse.B @ coarse.gain, coarse.G @ coarse.noise_cov @ coarse.G.T
    S, covs = np.zeros((2, 2)), []
    for _ in range(ctrl.horizon.length + 1):  # Sigma_k from 0 (paper: Sigma_Ns pre-computed over Ns steps)
        covs.append(S)
        S = Phi @ S @ Phi.T + W
    active = 0
    for k, _, info in _loop(robot, ctrl, 8):
        stoch = info.plan[1]
        m = ell.centers(stoch.steps)
        r = np.linalg.norm(stoch.states - m, axis=1)
        u = (stoch.states - m) / r[:, None]
        s = np.sqrt(np.einsum("ki,kij,kj->k", u, np.array(covs)[stoch.steps - k], u))
        need = q * s + np.sqrt((q * s) ** 2 + 1)
        assert np.all(r >= need - 1e-3), (k, (r - need).min())
        active += int(np.sum(np.abs(r - need) <= 1e-3))
    assert active >= 3  # the check has active rows to look at
