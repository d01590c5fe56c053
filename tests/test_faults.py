"""Promises off the happy path: back-end faults are failed QPs, inputs stay in U, bad arguments are refused."""

import numpy as np
import pytest

from granmpc import FAILED_STATUSES, Controller, EllipseObstacle, Status
from granmpc.errors import ValidationError
from granmpc.solvers import PIQPBackend, QPStatus
from granmpc.solvers.base import QPBackend
from granmpc.study.reproduction.paper import study_controller

#: the recorded pass of these tests (robust ellipse margin 0.3: the robot overtakes the obstacle close to it)
MARGIN = 0.3


class Faulty(QPBackend):
    """PIQP with injected faults: ``mode`` 'raise', 'nan', 'violate' or 'flaky' (every fifth solve raises)."""

    def __init__(self, mode: str):
        self.inner, self.mode, self.solves = PIQPBackend(), mode, 0
        self.name = self.inner.name

    def setup(self, P, q, A, l, u):
        self.inner.setup(P, q, A, l, u)

    def update_bounds(self, rows, lower=None, upper=None):
        self.inner.update_bounds(rows, lower, upper)

    def update_matrix(self, ids, values):
        self.inner.update_matrix(ids, values)

    def solve(self):
        self.solves += 1
        if self.mode == "raise" or (self.mode == "flaky" and self.solves % 5 == 0):
            raise RuntimeError("injected fault")
        res = self.inner.solve()
        if self.mode == "nan":
            res.x = np.full_like(res.x, np.nan)
        elif self.mode == "violate":
            res.x = res.x + 0.05  # every row off by up to ~0.1: far beyond the back-off of 1e-4
        return res


def _recorded_pass(robot, steps=14):
    """The state of a healthy granularity closed loop in the middle of the pass (robot and obstacle moving)."""
    ctrl = study_controller(robot, "granularity", "paper", MARGIN, solver="piqp")
    det, x = robot.models["detailed"], robot.initial_state.copy()
    rng = np.random.default_rng(3)
    for k in range(steps):
        u, info = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return x, steps


def _loop(robot, ctrl, x, k0, steps, seed=4):
    det = robot.models["detailed"]
    rng = np.random.default_rng(seed)
    infos, states = [], [x]
    for k in range(k0, k0 + steps):
        u, info = ctrl.step(x, k)
        infos.append(info)
        assert np.all(np.abs(u) <= 3 + 1e-9), (k, info.status, u)  # every applied input in U
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        states.append(x)
    return infos, np.array(states)


@pytest.mark.parametrize("mode, status, text", [("raise", QPStatus.ERROR, "raised RuntimeError: injected fault"),
                                                ("nan", QPStatus.ERROR, "non-finite solution"),
                                                ("violate", QPStatus.VIOLATED, "violates its rows")])
def test_back_end_faults_are_failed_qps(robot, mode, status, text):
    """A back-end that raises, returns NaN or a solution off its rows: the loop goes on, on the fallback path."""
    x, k0 = _recorded_pass(robot)
    healthy = study_controller(robot, "granularity", "paper", MARGIN, solver="piqp")
    healthy.step(x, k0)  # a plan exists: the faults hit a controller mid-pass
    ctrl = study_controller(robot, "granularity", "paper", MARGIN, solver=Faulty(mode))
    infos, states = _loop(robot, ctrl, x, k0, 6)
    for info in infos:
        assert info.status in FAILED_STATUSES and not info.feasible
        assert info.qp_status == status and text in info.message
        assert np.all(np.isfinite(info.input))


def test_flaky_back_end_keeps_the_loop_safe(robot):
    """Every fifth solve raises: steps that lose their QP fall back; every input in U, no collision."""
    x, k0 = _recorded_pass(robot)
    ctrl = study_controller(robot, "granularity", "paper", MARGIN, solver=Faulty("flaky"))
    infos, states = _loop(robot, ctrl, x, k0, 40)
    assert any(i.feasible for i in infos)
    ell = next(o for o in robot.obstacles if isinstance(o, EllipseObstacle))
    g = ell.distance_function(states[:, [0, 2]], k0 + np.arange(len(states)))
    assert g.min() >= 0  # the true ellipse a = b = 1 is never entered
    assert np.all((-0.5 <= states[:, 2]) & (states[:, 2] <= 2.5))


def test_step_index_must_be_a_non_negative_integer(robot):
    ctrl = robot.controller("single_rmpc")
    for bad in (-1, 2.5, float("nan"), "3", True):
        with pytest.raises(ValidationError, match="k must be a non-negative integer"):
            ctrl.step(robot.initial_state, bad)
    u, info = ctrl.step(robot.initial_state, np.int64(0))
    assert info.feasible


def test_obstacle_on_coordinates_no_model_has_is_refused(robot):
    stray = EllipseObstacle([6, 0], [1, 1], coordinates=("x", "y"), name="stray")
    with pytest.raises(ValidationError, match="obstacle 'stray' lives in the coordinates \\['x', 'y'\\]"):
        Controller(robot.horizon("granularity"), [*robot.obstacles, stray])


def test_outcome_counts_inputs_outside_u(robot):
    """The study counts steps whose applied input left U (a record from before saturation, or a user's loop)."""
    from granmpc.study.outcomes import outcome
    from granmpc.study.results import simulate_run

    run = simulate_run(robot, robot.controller("single_rmpc"), method="single_rmpc", seed=0, max_steps=5)
    assert outcome(run, robot)["input_violations"] == 0
    run.inputs[1:3, 0] = [-13.0, 3.5]  # what the fallback applied before inputs were kept in U
    assert outcome(run, robot)["input_violations"] == 2


@pytest.mark.parametrize("mode", ["raise", "nan"])
@pytest.mark.parametrize("steps", [24, 26])
def test_last_resort_evades_the_moving_obstacle(robot, mode, steps):
    """The back-end dies just after the robot overtook the moving obstacle (robot ahead of it, close, both moving):
    no plan is ever made again.  The last-resort QP, with a back-end of its own, keeps every input in U and moves
    out of the obstacle's way; braking blindly to a standstill there is run into (measured: the true ellipse
    a = b = 1 entered, g = -0.52 and -0.87)."""
    x, k0 = _recorded_pass(robot, steps)
    ell = next(o for o in robot.obstacles if isinstance(o, EllipseObstacle))
    box = next(o for o in robot.obstacles if o is not ell)
    gaps = {}
    for last_resort in (True, False):
        # (the recovery phase off: it has a PIQP instance of its own and can make a plan where every QP of the step
        # was ruled out by the first-step screen before reaching the faulty back-end; this tests the last resort)
        ctrl = study_controller(robot, "granularity", "paper", MARGIN, solver=Faulty(mode), recovery=False)
        if not last_resort:
            ctrl.last_resort.solver = "none"  # the last resort fails: the blind brake remains
        infos, states = _loop(robot, ctrl, x, k0, 30)
        assert all(i.status is Status.NO_PLAN for i in infos)
        assert all(("last-resort QP: largest slack" in i.message) == last_resort for i in infos)
        gaps[last_resort] = ell.distance_function(states[:, [0, 2]], k0 + np.arange(len(states))).min()
        if last_resort:
            assert box.distance_function(states[:, [0, 2]], 0).min() >= 0
            assert np.all((-0.5 <= states[:, 2]) & (states[:, 2] <= 2.5))
            assert not any(i.saturated for i in infos)  # in U by construction
    assert gaps[True] > 0.5 and gaps[False] < 0  # the last resort keeps clear; the blind brake is run into


def test_the_last_resort_keeps_its_pattern_and_not_one_calls_numbers(robot):
    """The last resort builds its QP's pattern at the first call and writes each call's numbers into it: after calls
    at other states (another obstacle position, another rest point) it gives the input of a fresh last resort."""
    x, k = _recorded_pass(robot, 24)
    fresh = study_controller(robot, "granularity", "paper", MARGIN, solver="piqp").last_resort.solve(x, k)
    used = study_controller(robot, "granularity", "paper", MARGIN, solver="piqp").last_resort
    for other, at in (([3.0, 1.0, 0.5, -1.0], 5), ([12.0, -2.0, 2.0, 0.5], 40)):
        assert used.solve(np.array(other), at).input is not None
    again = used.solve(x, k)
    assert fresh.input is not None
    np.testing.assert_allclose(again.input, fresh.input, rtol=0, atol=1e-12)
    assert again.slack == pytest.approx(fresh.slack, abs=1e-12)
    # each obstacle row acts on the step's position columns and that step's slack only: n·p - s, checked from the
    # assembled matrix against random vectors, not from the pattern's own bookkeeping of where the normals went
    pat = used._pattern()
    traj = used._braking(x, *used.rest_point(x))
    data, _, hi, _ = used._numbers(pat, x, k, [traj[:, i] for i in used.index], *used.rest_point(x))
    import scipy.sparse as sp

    A = sp.csc_matrix((data, pat.A.indices, pat.A.indptr), shape=pat.A.shape)
    xc, _, _, soc, n_cols = used._columns()
    steps = k + 1 + np.arange(used.steps)

    def points(ob, idx):  # the braking path's positions, those inside the obstacle replaced by the measured one
        p = traj[1:, idx].copy()
        p[ob.distance_function(p, steps) < 0] = x[idx]
        return p

    assert any(np.any(ob.distance_function(traj[1:, idx], steps) < 0) for ob, idx in zip(used.obstacles, used.index))
    rng = np.random.default_rng(0)
    for _ in range(3):
        y = rng.normal(size=n_cols)
        Ay = A @ y
        for j, (ob, idx) in enumerate(zip(used.obstacles, used.index)):
            n, c = ob.supporting_halfspaces(points(ob, idx), steps)
            want = np.einsum("ij,ij->i", n, y[xc[1:][:, idx]]) - y[soc[:, j]]
            np.testing.assert_allclose(Ay[pat.ob_rows[:, j]], want, rtol=1e-12, atol=1e-12)
    # and their bounds are the obstacles' halfspaces at the points of this call, moved by the tube's margin
    for j, (ob, margin) in enumerate(zip(used.obstacles, used.margins)):
        n, c = ob.supporting_halfspaces(points(ob, used.index[j]), steps)
        np.testing.assert_array_equal(data[pat.ob_ids[j]], n)
        np.testing.assert_array_equal(hi[pat.ob_rows[:, j]], c - margin(n))
