"""Closed loops of hand-built tube MPCs: the tube promise under every disturbance mode, closed forms, records."""

import numpy as np
import pytest
import scipy.linalg

from granmpc import (
    Box,
    Controller,
    Cost,
    DimensionError,
    EllipseObstacle,
    Horizon,
    LinearModel,
    Segment,
    ValidationError,
    lqr_gain,
    minimal_rpi,
)
from granmpc.constraints import LinearRows
from granmpc.settings import BACKOFF
from granmpc.simulate import BANG_BANG_PERIOD, ClosedLoop, DisturbanceMode, simulate, true_violations

EPS = 1e-4
TOL = 1e-7  # the accuracy of a QP solution's rows (granmpc.settings.RESIDUAL_TOLERANCE)


# ---------------------------------------------------------------------------- the scalar system


@pytest.mark.parametrize(("a", "b", "K", "w"), [(1.2, 1.0, 0.7, 0.1), (0.9, 1.0, 1.5, 0.05), (1.0, 0.5, 1.8, 0.2)])
def test_minimal_rpi_of_a_scalar_system_is_the_interval_w_over_one_minus_phi(a, b, K, w):
    phi = a - b * K  # 0.5, -0.6, 0.1
    exact = w / (1 - abs(phi))
    res = minimal_rpi([[phi]], Box.symmetric([w]), EPS)
    upper, lower = res.Z.support(np.array([[1.0], [-1.0]]))
    for h in (upper, -lower):
        assert exact - 1e-12 <= abs(h) <= exact + EPS  # contains the mRPI set, within epsilon of it
    assert upper == pytest.approx(exact, rel=1e-12)  # in one dimension the approximation is exact: alpha = |phi|^s
    assert res.error_bound <= EPS and res.alpha == pytest.approx(abs(phi) ** res.s, rel=1e-12)
    assert abs(phi) * upper + w <= upper + 1e-12  # invariance: phi Z + D inside Z


def test_minimal_rpi_of_a_diagonal_system_contains_the_product_of_intervals_within_epsilon():
    phi, w = np.array([0.5, 0.9]), np.array([0.1, 0.02])
    exact = w / (1 - phi)  # (0.2, 0.2)
    res = minimal_rpi(np.diag(phi), Box.symmetric(w), EPS)
    box = res.Z.bounding_box()
    assert np.all(box.upper >= exact - 1e-12) and np.all(box.upper <= exact + EPS)
    np.testing.assert_allclose(box.lower, -box.upper)
    # the corner of the exact box is in Z (a product of intervals: the box itself)
    assert res.Z.contains(exact * [1.0, -1.0]) and not res.Z.contains(exact * [1.0, -1.0] + 2 * EPS)


def _scalar(reference=0.95):
    """x+ = 1.2 x + u + d, |d| <= 0.1, K = 0.7 (Phi = 0.5, Z = [-0.2, 0.2]); X = [-1, 1], U = [-0.8, 0.8]."""
    m = LinearModel([[1.2]], [[1.0]], [[0.7]], ("x",), ("u",), "scalar", disturbance=Box.symmetric([0.1]))
    seg = Segment(m, 6, "robust", Cost([[1.0]], [[0.01]], [reference]), Box([-1.0], [1.0]), Box([-0.8], [0.8]))
    return Controller(Horizon([seg]))


def test_scalar_tube_tightening_is_the_interval_arithmetic_by_hand():
    ctrl = _scalar()
    assert ctrl.Z.support(np.array([1.0])) == pytest.approx(0.2, abs=1e-12)
    tt = ctrl.tightening[0]
    _, lo, hi = tt.state_rows(LinearRows.from_set(Box([-1.0], [1.0]), 1))
    np.testing.assert_allclose([lo[0], hi[0]], [-0.8, 0.8], atol=1e-12)  # X - Z
    _, lo, hi = tt.input_rows(LinearRows.from_set(Box([-0.8], [0.8]), 1), np.array([[0.7]]))
    np.testing.assert_allclose([lo[0], hi[0]], [-0.66, 0.66], atol=1e-12)  # U - K Z = 0.8 - 0.7 * 0.2


@pytest.mark.parametrize("mode", list(DisturbanceMode))
def test_scalar_closed_loop_keeps_nominal_plans_in_the_tightened_sets_and_the_state_in_x(mode):
    # the reference 0.95 lies beyond X - Z = [-0.8, 0.8]: the nominal plans press against 0.8 (less the back-off)
    ctrl = _scalar()
    loop = simulate(ctrl, [-0.9], 25, seed=3, disturbance=mode)
    assert np.all(loop.status == "optimal")
    xs = np.concatenate([p[0].states.ravel() for p in loop.plans])
    us = np.concatenate([p[0].inputs.ravel() for p in loop.plans])
    assert xs.max() == pytest.approx(0.8 - BACKOFF, abs=1e-9) and xs.min() >= -0.8 + BACKOFF - 1e-9
    assert us.max() == pytest.approx(0.66 - BACKOFF, abs=1e-9) and us.min() >= -0.66 + BACKOFF - 1e-9
    assert np.all(np.abs(loop.states) <= 1.0 + 1e-9)  # the real state in X ...
    assert np.all(np.abs(loop.inputs) <= 0.8 + 1e-9)  # ... its input in U
    assert np.all(np.abs(loop.states[:-1, 0] - loop.nominal[:, 0]) <= 0.2 + TOL)  # ... and x - x_nom in Z


def test_the_worst_case_adversary_drives_the_scalar_state_to_the_edge_of_x():
    loop = simulate(_scalar(), [-0.9], 25, seed=0, disturbance="worst-case")
    # the nominal state sits at 0.8 - back-off and the error reaches the edge of Z: x = 1 - back-off, not beyond
    assert loop.states.max() == pytest.approx(1.0 - BACKOFF, abs=1e-6)


# ---------------------------------------------------------------------------- the double integrator

DT = 0.2
A2 = np.array([[1.0, DT], [0.0, 1.0]])
B2 = np.array([[DT**2 / 2], [DT]])
Q2, R2 = np.diag([1.0, 0.1]), np.array([[0.1]])
W = np.array([0.005, 0.02])
X2 = Box([-1.0, -1.0], [2.0, 1.0])
U2 = Box([-2.0], [2.0])


def _double_integrator(reference=(1.8, 0.0), w=W, terminal=None, steps=10, X=X2, U=U2):
    K = lqr_gain(A2, B2, Q2, R2)
    m = LinearModel(A2, B2, K, ("p", "v"), ("a",), "di", disturbance=Box.symmetric(w))
    return Controller(Horizon([Segment(m, steps, "robust", Cost(Q2, R2, list(reference), terminal=terminal), X, U)]))


@pytest.fixture(scope="module")
def tube_mpc():
    return _double_integrator()


@pytest.mark.parametrize("mode", list(DisturbanceMode))
def test_double_integrator_tube_promise_under_every_disturbance_mode(tube_mpc, mode):
    ctrl = tube_mpc
    K, Phi = ctrl.model.gain, ctrl.model.Phi
    Z = ctrl.Z.to_polytope()  # exact H-representation of the planar tube set
    loop = simulate(ctrl, [0.0, 0.0], 40, seed=1, disturbance=mode)
    assert loop.disturbance_mode is DisturbanceMode(mode) and loop.steps == 40
    assert np.all(loop.status == "optimal") and loop.fallback_steps == 0 and loop.infeasible_steps == 0
    # the real state in X, the input in U: no true violation at any step
    assert all(np.all(v == 0) for v in true_violations(loop.states, ctrl.model, [], X2).values())
    assert np.all(U2.contains(loop.inputs, tol=1e-9))
    # the disturbance in D
    assert np.all(np.abs(loop.disturbances) <= W + 1e-15)
    for k in range(loop.steps):
        plan = loop.plans[k][0]
        e = loop.states[k] - loop.nominal[k]
        assert Z.contains(e, tol=TOL)  # x_k in x_nom_k + Z
        np.testing.assert_array_equal(plan.states[0], loop.nominal[k])
        # the applied input is the nominal one with tube feedback, u = u_nom - K (x - x_nom)
        np.testing.assert_allclose(loop.inputs[k], plan.inputs[0] - K @ e, atol=1e-12)
        # the promise for the next step: x_{k+1} = x_nom_1 + Phi e + d lies in x_nom_1 + Z (Phi Z + D in Z)
        e_next = loop.states[k + 1] - plan.states[1]
        np.testing.assert_allclose(e_next, Phi @ e + loop.disturbances[k], atol=1e-12)
        assert Z.contains(e_next, tol=TOL)


def test_each_disturbance_mode_draws_the_pattern_it_names(tube_mpc):
    def run(mode, seed=1):
        return simulate(tube_mpc, [0.0, 0.0], 3 * BANG_BANG_PERIOD, seed=seed, disturbance=mode).disturbances

    def vertices(d):
        return np.all(np.isclose(np.abs(d), W, rtol=0, atol=1e-15))

    uniform = run("uniform")
    assert not vertices(uniform) and np.all(np.abs(uniform) <= W)
    held = run("vertex-held")
    assert vertices(held) and np.all(held == held[0])
    rnd = run("random-vertex")
    assert vertices(rnd) and len({tuple(d) for d in rnd}) > 1
    bang = run("bang-bang")
    assert vertices(bang)
    first = bang[0]
    for k, d in enumerate(bang):
        np.testing.assert_array_equal(d, first if (k // BANG_BANG_PERIOD) % 2 == 0 else -first)
    assert vertices(run("worst-case")) and vertices(run("out-of-z"))
    # seeded: the same seed draws the same disturbances, another seed others
    np.testing.assert_array_equal(run("uniform"), uniform)
    assert not np.array_equal(run("uniform", seed=2), uniform)


def test_zero_disturbance_closed_loop_is_the_lqr_and_converges_to_the_reference():
    # with the terminal weight the Riccati solution P and no active bound, the MPC law is the LQR law
    # u = -K_lqr (x - r) toward the equilibrium r = (1, 0) (A r = r at u = 0), whatever the nominal start
    P = scipy.linalg.solve_discrete_are(A2, B2, Q2, R2)
    K = lqr_gain(A2, B2, Q2, R2)
    r = np.array([1.0, 0.0])
    ctrl = _double_integrator(reference=r, w=[0.0, 0.0], terminal=P, steps=8,
                              X=Box([-5.0, -5.0], [5.0, 5.0]), U=Box([-10.0], [10.0]))
    loop = simulate(ctrl, [0.0, 0.0], 40)
    assert np.all(loop.disturbances == 0.0)
    Phi = A2 - B2 @ K
    exact = np.array([r + np.linalg.matrix_power(Phi, k) @ -r for k in range(41)])
    np.testing.assert_allclose(loop.states, exact, atol=1e-9)
    np.testing.assert_allclose(loop.inputs[:, 0], -(loop.states[:-1] - r) @ K[0], atol=1e-9)
    np.testing.assert_allclose(loop.states[-1], r, atol=1e-4)


def test_the_record_holds_shapes_stage_costs_and_stops_early(tube_mpc):
    loop = simulate(tube_mpc, [0.0, 0.0], 30, seed=4, stop=lambda x, k: x[0] > 1.0)
    assert isinstance(loop, ClosedLoop) and loop.stopped
    n = loop.steps
    assert n < 30 and loop.states.shape == (n + 1, 2) and loop.inputs.shape == (n, 1)
    assert loop.nominal.shape == (n, 2) and len(loop.plans) == n and loop.status.shape == (n,)
    assert loop.states[-1, 0] > 1.0 and np.all(loop.states[:-1, 0] <= 1.0)
    assert loop.state_names == ("p", "v") and loop.input_names == ("a",) and loop.seed == 4
    e = loop.states[:-1] - [1.8, 0.0]
    np.testing.assert_allclose(loop.stage_cost, np.einsum("ki,ij,kj->k", e, Q2, e) + 0.1 * loop.inputs[:, 0] ** 2)
    assert np.all(loop.solve_time > 0) and np.all(loop.scp_iterations >= 1)
    # the next run does not depend on this one: simulate resets the controller, its back-ends' working sets too,
    # so the run is the run of a fresh controller to the last bit
    full = simulate(tube_mpc, [0.0, 0.0], 30, seed=4)
    np.testing.assert_array_equal(full.states[: n + 1], loop.states)
    assert not full.stopped and full.steps == 30


def test_simulate_rejects_bad_arguments_by_name(tube_mpc):
    for steps in (0, 2.5, True):
        with pytest.raises(ValidationError, match="steps must be a positive integer"):
            simulate(tube_mpc, [0.0, 0.0], steps)
    with pytest.raises(ValidationError, match="disturbance must be one of .*'out-of-z'; got 'gusty'"):
        simulate(tube_mpc, [0.0, 0.0], 3, disturbance="gusty")
    with pytest.raises(DimensionError, match="initial_state has the wrong length: expected 2, got 3"):
        simulate(tube_mpc, [0.0, 0.0, 0.0], 3)


# ---------------------------------------------------------------------------- true violations


def test_true_violations_by_hand_with_a_moving_obstacle():
    K = np.kron(np.eye(2), lqr_gain(A2, B2, Q2, R2))
    m = LinearModel(np.kron(np.eye(2), A2), np.kron(np.eye(2), B2), K, ("px", "vx", "py", "vy"), ("ax", "ay"),
                    "planar")
    # a unit disc whose centre is at (k, 0) at step k
    disc = EllipseObstacle([0.0, 0.0], [1.0, 1.0], velocity=[2.0, 0.0], dt=0.5, name="disc", coordinates=("px", "py"))
    X = Box([-np.inf, -1.0, -1.0, -np.inf], [2.5, 1.0, 1.0, np.inf])
    states = np.array([
        [0.0, 0.0, 0.0, 0.0],    # at the centre: 1 inside the disc (g = -1)
        [1.5, 0.0, 0.0, 0.0],    # 0.5 from the centre (1, 0): g = 0.25 - 1
        [5.0, 1.5, 0.0, 0.0],    # outside the disc (centre (2, 0)), beyond px <= 2.5 by 2.5, vx by 0.5
        [2.0, 0.0, 1.2, 7.0],    # outside the disc (centre (3, 0)), beyond py <= 1 by 0.2 (vy is unbounded)
    ])
    out = true_violations(states, m, [disc], X)
    assert set(out) == {"disc", "position bounds", "other state bounds"}
    np.testing.assert_allclose(out["disc"], [1.0, 0.75, 0.0, 0.0])
    np.testing.assert_allclose(out["position bounds"], [0.0, 0.0, 2.5, 0.2])  # the px and py rows
    np.testing.assert_allclose(out["other state bounds"], [0.0, 0.0, 0.5, 0.0])  # the vx row
    # below the tolerance a violation is numerical noise
    quiet = true_violations(np.array([[2.5 + 1e-9, 1.0 + 1e-9, 0.0, 0.0]]), m, [disc], X)
    assert quiet["position bounds"][0] == 0.0 and quiet["other state bounds"][0] == 0.0 and quiet["disc"][0] == 0.0
    # without obstacles no coordinate is a position: every bound counts as another state bound
    alone = true_violations(np.array([[0.0, 0.0, 5.0, 0.0]]), m, [], X)
    assert alone["position bounds"][0] == 0.0 and alone["other state bounds"][0] == pytest.approx(4.0)
