"""The last-resort QP on hand-built double integrators: closed-form answers, and how a controller falls back to it."""

import numpy as np
import pytest

from granmpc import FAILED_STATUSES, Box, BoxObstacle, Controller, Cost, Horizon, LinearModel, Segment, Status, lqr_gain
from granmpc.fallback import LastResort
from granmpc.simulate import simulate

DT = 0.2
A1 = np.array([[1.0, DT], [0.0, 1.0]])
B1 = np.array([[DT**2 / 2], [DT]])
Q1, R1 = np.diag([1.0, 0.1]), np.array([[0.1]])
STEPS = 6


def _line(steps=STEPS):
    """A 1-D double integrator (p, v), |a| <= 1, with one robust segment."""
    m = LinearModel(A1, B1, lqr_gain(A1, B1, Q1, R1), ("p", "v"), ("a",), "line",
                    disturbance=Box.symmetric([0.0, 0.01]))
    seg = Segment(m, steps, "robust", Cost(Q1, R1, [5.0, 0.0]), Box([-10.0, -3.0], [10.0, 3.0]), Box([-1.0], [1.0]))
    return Horizon([seg])


def _at_rest(x):
    """The steady state of a double integrator nearest x: the same position, at rest, no input."""
    return np.array([x[0], 0.0]), np.zeros(1)


def _batch_lq(x0, xs, M=STEPS):
    """The first input of min sum_{i=1..M} ||x_i - xs||_Q^2 + sum_{i<M} ||u_i||_R^2 for x+ = A x + B u (no bounds)."""
    Sx = np.vstack([np.linalg.matrix_power(A1, i) for i in range(1, M + 1)])
    Su = np.zeros((2 * M, M))
    for i in range(1, M + 1):
        for j in range(i):
            Su[2 * (i - 1):2 * i, j:j + 1] = np.linalg.matrix_power(A1, i - 1 - j) @ B1
    Qb, Rb = np.kron(np.eye(M), Q1), np.kron(np.eye(M), R1)
    u = -np.linalg.solve(Su.T @ Qb @ Su + Rb, Su.T @ Qb @ (Sx @ x0 - np.tile(xs, M)))
    return u[0]


def test_without_obstacles_the_last_resort_is_the_finite_horizon_lq_toward_rest():
    lr = LastResort(_line(), [], _at_rest)
    for x0 in (np.array([0.0, 0.3]), np.array([1.0, -0.4]), np.array([-2.0, 0.1])):
        res = lr.solve(x0, 0)
        assert abs(res.input[0]) < 1.0  # the bound is not active: the unconstrained answer
        assert res.input[0] == pytest.approx(_batch_lq(x0, _at_rest(x0)[0]), abs=1e-6)
        assert res.slack == pytest.approx(0.0, abs=1e-8)


def test_an_unavoidable_wall_costs_the_least_slack_full_braking_leaves():
    # a wall p >= 3 moved by a margin of 2.5: the robot must stay below 0.5 but, from v = 1.5 at full braking
    # (|a| <= 1), reaches p_6 = 1.5 * 1.2 - 1.2^2 / 2 = 1.08 at the last step: the slack is 1.08 - 0.5 = 0.58
    wall = BoxObstacle([3.0], [10.0], coordinates=("p",), name="wall")
    x0 = np.array([0.0, 1.5])
    free = LastResort(_line(), [(wall, None)], _at_rest).solve(x0, 0)
    assert free.slack == pytest.approx(0.0, abs=1e-8)  # without the margin it stops before the wall
    lr = LastResort(_line(), [(wall, lambda n: np.full(len(n), 2.5))], _at_rest)
    res = lr.solve(x0, 0)
    assert res.input[0] == pytest.approx(-1.0, abs=1e-6)  # full braking, on the bound of U
    assert res.slack == pytest.approx(1.08 - 0.5, abs=1e-6)
    assert "largest slack 0.58" in res.message
    again = lr.solve(x0, 0)  # the kept pattern, fresh back-ends: the same answer
    np.testing.assert_array_equal(again.input, res.input)
    assert again.slack == res.slack


# ---------------------------------------------------------------------------- through the controller


def _planar(steps=8):
    """A planar double integrator (px, vx, py, vy), |a| <= 1, a wall across the road at px in [2.5, 8]."""
    A, B = np.kron(np.eye(2), A1), np.kron(np.eye(2), B1)
    Q = np.diag([1.0, 0.1, 1.0, 0.1])
    m = LinearModel(A, B, lqr_gain(A, B, Q, 0.1 * np.eye(2)), ("px", "vx", "py", "vy"), ("ax", "ay"), "robot",
                    disturbance=Box.symmetric([0.0, 0.02, 0.0, 0.02]))
    X = Box([-np.inf, -4.0, -3.0, -4.0], [np.inf, 4.0, 3.0, 4.0])
    U = Box([-1.0, -1.0], [1.0, 1.0])
    hz = Horizon([Segment(m, steps, "robust", Cost(Q, 0.1 * np.eye(2), [10.0, 0.0, 0.0, 0.0]), X, U)])
    wall = BoxObstacle([2.5, -10.0], [8.0, 10.0], coordinates=("px", "py"), name="wall")
    return Controller(hz, [wall]), U


def test_the_rest_point_of_a_double_integrator_is_the_position_at_rest():
    ctrl, _ = _planar()
    xs, us = ctrl.rest_point(np.array([1.5, 2.0, -0.5, -1.0]))
    np.testing.assert_allclose(xs, [1.5, 0.0, -0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(us, [0.0, 0.0], atol=1e-12)


def test_heading_into_a_wall_without_a_plan_the_last_resort_brakes_within_u():
    # from vx = 3 at |a| <= 1 the robot needs 4.5 m to stop, the wall is 2.5 m ahead: no plan exists at any step
    ctrl, U = _planar()
    loop = simulate(ctrl, [0.0, 3.0, 0.0, 0.0], 14, seed=0)
    assert set(loop.status) == {str(Status.NO_PLAN)}
    assert loop.fallback_steps == loop.steps == 14 and loop.relaxed_steps == 0
    assert np.all(U.contains(loop.inputs, tol=1e-9))  # every input admissible
    np.testing.assert_allclose(loop.inputs[:, 0], -1.0, atol=1e-6)  # full braking at every step
    vx = loop.states[:, 1]
    assert np.all(np.diff(vx) < -0.15)  # the speed drops by dt * 1 less the disturbance (at most 0.02) per step
    assert vx[-1] < 0.4
    assert np.all(np.abs(loop.states[:, 2]) < 0.1)  # straight at the wall: no reason to swerve
    np.testing.assert_array_equal(loop.nominal, np.full((14, 4), np.nan))  # no nominal state without a plan
    assert loop.plans == [[]] * 14


def test_a_failed_step_follows_the_last_plan_then_the_last_resort():
    ctrl, U = _planar(steps=8)
    u0, info0 = ctrl.step(np.zeros(4), 0)
    assert info0.feasible
    plan = info0.plan[0]
    K = ctrl.model.gain
    fast = np.array([0.0, 3.0, 0.0, 0.0])  # too fast to stop before the wall: every QP from here fails
    saturated = []
    for k in range(1, 8):
        u, info = ctrl.step(fast, k)
        assert info.status is Status.FALLBACK and info.status in FAILED_STATUSES
        assert info.fallback_steps == k
        expected = plan.inputs[k] - K @ (fast - plan.states[k])  # the shifted plan with tube feedback
        np.testing.assert_allclose(u, np.clip(expected, U.lower, U.upper), atol=1e-12)
        assert info.saturated == (not U.contains(expected, tol=1e-9))
        saturated.append(info.saturated)
        assert info.plan[0] is plan
    assert all(saturated)  # the tube feedback on a 3 m/s error leaves U: projected onto it
    u, info = ctrl.step(fast, 8)  # the plan's robust part (8 inputs) is used up
    assert info.status is Status.FALLBACK_EXHAUSTED
    assert "last-resort QP" in info.message
    np.testing.assert_allclose(u, ctrl.last_resort.solve(fast, 8).input, atol=1e-12)
    assert U.contains(u, tol=1e-9) and u[0] == pytest.approx(-1.0, abs=1e-6)


def test_a_braking_path_through_an_obstacle_does_not_pull_the_robot_through_it():
    """A unit disc 1 m ahead of a robot at 3 m/s: the braking path runs past the disc's centre, whose far-side
    halfspace would ask for p_x >= 2; the last resort linearises such points at the measured position and brakes."""
    from granmpc import EllipseObstacle

    A, B = np.kron(np.eye(2), A1), np.kron(np.eye(2), B1)
    Q = np.diag([1.0, 0.1, 1.0, 0.1])
    m = LinearModel(A, B, lqr_gain(A, B, Q, 0.1 * np.eye(2)), ("px", "vx", "py", "vy"), ("ax", "ay"), "robot",
                    disturbance=Box.symmetric([0.0, 0.02, 0.0, 0.02]))
    X = Box([-np.inf, -4.0, -3.0, -4.0], [np.inf, 4.0, 3.0, 4.0])
    hz = Horizon([Segment(m, 8, "robust", Cost(Q, 0.1 * np.eye(2), [10.0, 0.0, 0.0, 0.0]), X,
                          Box([-1.0, -1.0], [1.0, 1.0]))])
    disc = EllipseObstacle([1.3, 0.0], [1.0, 1.0], coordinates=("px", "py"), name="disc")

    def at_rest(x):
        return np.array([x[0], 0.0, x[2], 0.0]), np.zeros(2)

    res = LastResort(hz, [(disc, None)], at_rest).solve(np.array([0.0, 3.0, 0.0, 0.0]), 0)
    assert res.input[0] == pytest.approx(-1.0, abs=1e-6)  # full braking, never toward the far side
