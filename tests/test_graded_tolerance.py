"""The iterations' tolerance graded along the horizon (``Iterations.scp_tolerance_steps``, off by default).

Over the first ``scp_tolerance_steps`` horizon steps the positions must move less than ``scp_tolerance``; a later
step ``j``'s less than ``scp_tolerance * j / scp_tolerance_steps``.  At the paper's horizon nothing changes; at a
long horizon the loop solves fewer QPs and applies the same inputs.
"""

import numpy as np
import pytest

from granmpc import Iterations
from granmpc.controller import move_scale
from granmpc.errors import ValidationError
from granmpc.settings import SCP_TOLERANCE_STEPS
from granmpc.study.reproduction.paper import study_controller


def test_the_option_is_checked_and_off_by_default():
    assert Iterations().scp_tolerance_steps is SCP_TOLERANCE_STEPS is None
    assert Iterations(scp_tolerance_steps=40.0).scp_tolerance_steps == 40
    assert Iterations(scp_tolerance_steps=None).scp_tolerance_steps is None
    for bad in (0, -3, 2.5, "20", True):
        with pytest.raises(ValidationError, match="iterations.scp_tolerance_steps"):
            Iterations(scp_tolerance_steps=bad)


def test_the_scale_is_one_up_to_the_full_steps_and_falls_as_one_over_the_step_beyond():
    steps = np.repeat(np.arange(81), 2)  # (two coordinates per step, as the flat positions)
    assert move_scale(steps[:42], 20) is None  # steps 0..20: the plain test, exactly
    assert move_scale(steps, None) is None and move_scale(np.zeros(0, int), 20) is None
    s = move_scale(steps, 20)
    assert np.all(s[:42] == 1.0)
    np.testing.assert_allclose(s[42:], 20.0 / steps[42:], rtol=1e-15)
    # a move of d at step j counts as d * 20 / j: step 80 may move 4e-3 where step 20 may move 1e-3
    assert 4e-3 * s[-1] == pytest.approx(1e-3)


def test_at_the_papers_horizon_the_iterations_are_the_plain_ones(robot):
    """N = 20 (the study): no step beyond 20, so with the option on the stop compares with the compiled plain
    difference; off (the default) at every horizon."""
    assert study_controller(robot, "granularity", "paper", steps=[7, 73])._move_scale is None
    for method in ("granularity", "single_rsmpc", "single_rmpc"):
        ctrl = study_controller(robot, method, "paper", iterations=Iterations(scp_tolerance_steps=20))
        assert ctrl.qp.position_steps.max() == 20 and ctrl._move_scale is None
        assert type(ctrl._difference).__name__ == "CPUDispatcher"


def _loop(robot, steps_option, N=80, steps=30):
    ctrl = study_controller(robot, "single_rmpc", "paper", steps=[N], side_choice=False,
                            iterations=Iterations(side_choice=None, scp_tolerance_steps=steps_option))
    det = robot.models["detailed"]
    x, rng, us, qps, cost = robot.initial_state.copy(), np.random.default_rng(0), [], [], 0.0
    Q, R, r = (ctrl.horizon.segments[0].cost.Q, ctrl.horizon.segments[0].cost.R,
               ctrl.horizon.segments[0].cost.reference)
    for k in range(steps):
        u, info = ctrl.step(x, k)
        assert info.feasible
        us.append(u)
        qps.append(info.scp_iterations)
        cost += (x - r) @ Q @ (x - r) + u @ R @ u
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return ctrl, np.array(us), np.array(qps), cost


def test_a_long_horizon_solves_fewer_qps_for_the_same_inputs(robot):
    """Single-model RMPC at N = 80 (its plans' last points slide along the moving obstacle's far-future position):
    fewer QPs in all and a lower median, the applied inputs and the closed-loop cost the same to the tolerance."""
    graded, u_g, q_g, c_g = _loop(robot, 20)
    plain, u_p, q_p, c_p = _loop(robot, None)
    assert graded._move_scale is not None and plain._move_scale is None
    assert graded._move_scale.min() == pytest.approx(20 / 80)
    assert q_g.sum() < 0.9 * q_p.sum() and np.median(q_g) < np.median(q_p)
    assert np.abs(u_g - u_p).max() <= 1e-3  # the inputs: within the iterations' own tolerance
    assert c_g == pytest.approx(c_p, rel=1e-6)


def test_the_numpy_paths_give_the_same_graded_loop(robot):
    """With the option on, the compiled scaled kernels (the stop's difference, the second stop's moved rows) and their
    NumPy paths make the same loop: the same QPs per step and the same inputs."""
    from granmpc._jit import max_abs_difference

    runs = []
    for numpy_path in (False, True):
        ctrl = study_controller(robot, "single_rmpc", "paper", steps=[80], side_choice=False,
                                iterations=Iterations(side_choice=None, scp_tolerance_steps=20))
        if numpy_path:
            ctrl.qp._moved_rows = ctrl.qp._gradient_norm = None
            ctrl._difference = max_abs_difference(False, ctrl._move_scale)
        det, x, rng, us, qps = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(0), [], []
        for k in range(12):
            u, info = ctrl.step(x, k)
            us.append(u)
            qps.append(info.scp_iterations)
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        runs.append((np.array(us), qps))
    assert runs[0][1] == runs[1][1]
    np.testing.assert_allclose(runs[0][0], runs[1][0], atol=1e-9)
