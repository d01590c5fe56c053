"""Controller: one paper step, a three-segment chain, fallback on infeasibility, errors."""

import numpy as np
import pytest

from granmpc import FEASIBLE_STATUSES, Controller, Horizon, Segment, Status
from granmpc.errors import DimensionError, DisturbanceTooLargeError, ValidationError
from granmpc.sets import Box


def test_granularity_step_from_start_is_feasible(robot):
    ctrl = robot.controller("granularity")
    u, info = ctrl.step(robot.initial_state, 0)
    assert info.status in FEASIBLE_STATUSES
    assert info.residual <= ctrl.qp.backoff
    # control law u = -K x0 + nu0 (paper eq. control_rob in granmpc's sign convention)
    x_nom0, nu0 = ctrl.qp.nominal_start(ctrl.solution)
    np.testing.assert_allclose(x_nom0, info.nominal_state)
    np.testing.assert_allclose(u, -robot.models["detailed"].gain @ robot.initial_state + nu0)
    # x0 - x_nom_0 in Z
    assert ctrl.Z.contains(robot.initial_state - info.nominal_state, tol=1e-6)
    assert [p.kind for p in info.plan] == ["robust", "stochastic"]
    assert info.robust_plan.shape == (8, 4) and info.stochastic_plan.shape == (14, 2)
    # the plan heads for the target: positive acceleration in x
    assert u[0] > 1.0


def test_three_segment_chain_builds_and_solves(robot):
    det, mid, coarse = robot.models["detailed"], robot.models["detailed_gaussian"], robot.models["coarse"]
    X, U, _ = robot.sets["detailed"]
    Xg, Ug, _ = robot.sets["detailed_gaussian"]
    Xc, Uc, Rc = robot.sets["coarse"]
    P1 = robot.projections[("detailed", "detailed_gaussian")]
    from granmpc import Projection

    P2 = Projection(robot.projections[("detailed", "coarse")].matrix, mid, coarse)
    hz = Horizon([Segment(det, 5, "robust", robot.costs["detailed"], X, U),
                  Segment(mid, 5, "stochastic", robot.costs["detailed_gaussian"], Xg, Ug),
                  Segment(coarse, 10, "stochastic", robot.costs["coarse"], Xc, Uc, Rc)], [P1, P2], risk=0.8)
    ctrl = Controller(hz, robot.obstacles)
    x = robot.initial_state
    for k in range(3):
        u, info = ctrl.step(x, k)
        assert info.status in FEASIBLE_STATUSES
        assert len(info.plan) == 3
        x = det.A @ x + det.B @ u
    # covariance of the third segment continues the second one through the projection
    S2_end = ctrl.qp.covariances[1][-1]
    T = P2.error_map()
    np.testing.assert_allclose(ctrl.qp.covariances[2][0], T @ S2_end @ T.T)
    # projections hold in the plan: z(coarse, first) = positions of the medium segment's last state
    mid_last = info.plan[1].states[-1]
    np.testing.assert_allclose(info.plan[2].states[0], mid_last[[0, 2]], atol=1e-6)


def test_fallback_applies_shifted_tail_with_tube_feedback(robot):
    ctrl = robot.controller("granularity")
    x = robot.initial_state
    u0, info0 = ctrl.step(x, 0)
    det = robot.models["detailed"]
    x1 = det.A @ x + det.B @ u0
    bad = x1.copy()
    bad[2] = 5.0  # far outside the road: x0 - x_nom0 in Z and x_nom0 in X_bar cannot both hold
    u, info = ctrl.step(bad, 1)
    assert info.status == Status.FALLBACK and not info.feasible
    seg = info0.plan[0]
    # the tube feedback of the plan's step 1, projected onto U = [-3, 3]^2 (it asks for a_y = -18.85)
    np.testing.assert_allclose(u, np.clip(seg.inputs[1] - det.gain @ (bad - seg.states[1]), -3, 3))
    assert info.saturated and "outside U" in info.message
    assert info.fallback_steps == 1 and "plan made at k=0" in info.message
    # once the robust part of the plan is used up, the status says so
    for k in range(2, 9):
        u, info = ctrl.step(bad, k)
    assert info.status == Status.FALLBACK_EXHAUSTED
    # back on the road the controller recovers
    u, info = ctrl.step(x1, 9)
    assert info.status in FEASIBLE_STATUSES


def test_no_plan_first_step_failure(robot):
    """Off the road with no plan: the last-resort QP steers back (inputs in U by construction, not by clipping)."""
    ctrl = robot.controller("single_rmpc")
    u, info = ctrl.step(np.array([0.0, 0.0, 5.0, 0.0]), 0)
    assert info.status == Status.NO_PLAN and "last-resort QP" in info.message
    np.testing.assert_allclose(u, [0.0, -3.0], atol=1e-6)  # full deceleration towards p_y <= 2.5, nothing along x
    assert not info.saturated
    x = np.array([1.0, 2.0, 5.0, -1.0])
    u, info = ctrl.step(x, 1)
    assert info.status == Status.NO_PLAN and np.all(np.abs(u) <= 3 + 1e-9) and not info.saturated


def test_blind_brake_only_when_the_last_resort_fails(robot):
    """If even the last-resort QP cannot be solved, brake to the nearest steady state, projected onto U."""
    ctrl = robot.controller("single_rmpc")
    ctrl.last_resort.solver = "no-such-solver"
    x = np.array([1.0, 2.0, 5.0, -1.0])
    u, info = ctrl.step(x, 1)
    assert info.status == Status.NO_PLAN and "brake" in info.message and "last-resort QP raised" in info.message
    # -K (0, 2, 0, -1) = (-9.34, 4.67) lies outside U = [-3, 3]^2: the applied input is its projection
    brake = -robot.models["detailed"].gain @ np.array([0.0, 2.0, 0.0, -1.0])
    np.testing.assert_allclose(brake, [-9.34, 4.67], atol=1e-9)
    np.testing.assert_allclose(u, [-3.0, 3.0], atol=1e-9)
    assert info.saturated


def test_infeasible_linearisation_is_retried_from_the_cold_start(robot):
    """A guess through the obstacle's robust ellipse gives an infeasible QP; the retry from "hold" solves it."""
    from granmpc.study.reproduction.paper import study_controller

    def bad_guess(k, x0, N):  # every predicted position deep in the box's robust region
        return {("px", "py"): np.tile([13.0, 2.9], (N + 1, 1))}

    ctrl = study_controller(robot, "single_rmpc", "paper-literal", initial_guess=bad_guess)
    u, info = ctrl.step(robot.initial_state, 0)
    assert info.feasible and "re-linearised" in info.message


def test_disturbance_too_large(robot):
    big = robot.with_disturbance([0.0, 1.0, 0.0, 1.0])
    with pytest.raises(DisturbanceTooLargeError, match="disturbance too large for the constraints"):
        big.controller("granularity")


def test_bad_state_and_options(robot):
    ctrl = robot.controller("single_rmpc")
    with pytest.raises(DimensionError, match="state has the wrong length: expected 4, got 2"):
        ctrl.step([0.0, 0.0])
    with pytest.raises(ValidationError, match="robust_obstacles must be one of 'support', 'enlarge'; got 'bigger'"):
        robot.controller("granularity", robust_obstacles="bigger")


def test_enlarge_mode_uses_paper_ellipse(robot):
    ctrl = robot.controller("granularity", robust_obstacles="enlarge")
    rob = [g for g in ctrl.qp.obstacle_rows if g.kind == "robust" and hasattr(g.geometry, "semi_axes")][0]
    r, exact = ctrl.Z.max_norm()
    assert exact
    np.testing.assert_allclose(rob.geometry.semi_axes, 1.0 + r)
    u, info = ctrl.step(robot.initial_state, 0)
    assert info.feasible


def test_clarabel_backend_agrees_with_osqp(robot):
    a = robot.controller("granularity", backoff=0.0)
    b = robot.controller("granularity", backoff=0.0, solver="clarabel")
    x = np.array([3.0, 2.0, 0.2, 0.1])
    ua, ia = a.step(x, 4)
    ub, ib = b.step(x, 4)
    assert ia.cost == pytest.approx(ib.cost, rel=1e-5)
    np.testing.assert_allclose(ua, ub, atol=1e-3)


def test_box_helpers():
    b = Box.symmetric([1.0, 2.0])
    np.testing.assert_allclose(b.lower, [-1, -2])
