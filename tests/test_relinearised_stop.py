"""The sequential-convex iterations' second stop: a QP solution that already solves the re-linearised QP.

:meth:`HorizonQP.solves_relinearised` claims that the last solution ``x`` solves the QP whose rows are re-linearised
at ``x``'s own positions wherever its point moved by more than the tolerance.  Checked against an independent solve
of that QP (PIQP afresh), against a claim it must refuse (an active row moved), and in closed loop against the
iterations without it.
"""

import numpy as np
import pytest

from granmpc.settings import RELINEARISED_DUAL
from granmpc.study.reproduction.paper import study_controller

N = 80  #: a horizon on PIQP (``auto``), where the stop is on


def _controller(scen, stop: bool, solver: str = "auto"):
    ctrl = study_controller(scen, "granularity", "paper", steps=[7, N - 7], solver=solver, side_choice=False)
    assert ctrl.relinearised_stop  # on by default for PIQP (auto beyond DAQP's horizons) and Clarabel
    ctrl.relinearised_stop = stop
    return ctrl


def _moved_rows(qp, x, points, tol, scale=None):
    """Per flat entry: whether its row's point moved by more than ``tol`` (as the stop measures it: each entry's move
    times ``scale``, the tolerance graded along the horizon)."""
    step = np.abs(qp.flat_positions(x) - points) * (1.0 if scale is None else scale)
    per_row = np.maximum.reduceat(step, qp._flat_row_starts) > tol
    sizes = np.diff(np.r_[qp._flat_row_starts, points.size])
    return np.repeat(per_row, sizes)


def _record_claims(scen, det, steps=30, solver="auto"):
    """Run the granularity loop and record every iterate the stop accepted: (k, x, points it was linearised at)."""
    ctrl = _controller(scen, True, solver)
    qp, claims = ctrl.qp, []
    test = qp.solves_relinearised

    def recorded(x, y, points, k, tolerance, dual, scale=None):
        ok = test(x, y, points, k, tolerance, dual, scale)
        if ok and len(claims) < 6:
            claims.append((k, qp._x0.copy(), x.copy(), points.copy(), qp.objective(x)))
        return ok

    qp.solves_relinearised = recorded
    x, rng = scen.initial_state.copy(), np.random.default_rng(0)
    for k in range(steps):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return ctrl, claims


@pytest.mark.parametrize("solver", ["auto", "clarabel"])
def test_an_accepted_iterate_solves_the_relinearised_qp(robot, solver):
    """Each claim of PIQP's (auto at N = 80) or Clarabel's loop against PIQP's own solve of the QP it is about."""
    scen, det = robot, robot.models["detailed"]
    ctrl, claims = _record_claims(scen, det, solver=solver)
    assert len(claims) >= 3, "the loop should end some steps on the new stop"
    tol = ctrl.scp_tolerance
    qp = ctrl.qp if solver == "auto" else _controller(scen, True, "piqp").qp  # (an independent PIQP solve)
    for k, x0, x, points, cost in claims:
        qp.set_initial_state(x0)
        moved = _moved_rows(qp, x, points, tol, ctrl._move_scale)
        assert moved.any()
        # the QP the claim is about: moved rows at x's positions, the others where they were linearised
        qp.linearise(np.where(moved, qp.flat_positions(x), points), k)
        res = qp.solve()
        assert res.status.name == "SOLVED"
        assert qp.objective(res.x) == pytest.approx(cost, rel=1e-7)  # (an independent solve: PIQP on that QP)
        assert qp.residual(x) <= 1e-8  # and x meets every one of its rows


def test_an_active_row_that_moved_is_refused(robot):
    scen = robot
    ctrl = _controller(scen, True)
    qp = ctrl.qp
    res = _converged(ctrl, scen)
    x, y = res.solution, res.duals
    points = qp.flat_positions(x)
    rows = qp._obstacle_row_ids
    gradient = np.abs(qp.P @ x + qp.q).max()
    active = np.flatnonzero(np.abs(y[rows]) > 1e3 * RELINEARISED_DUAL * gradient)
    assert active.size, "the bench's first state has obstacle rows that bind"
    assert qp.solves_relinearised(x, y, points, 0, ctrl.scp_tolerance, RELINEARISED_DUAL)  # nothing moved
    moved = points.copy()
    start = qp._flat_row_starts[active[0]]
    moved[start] += 0.1  # that row's linearisation point, not x's position
    assert not qp.solves_relinearised(x, y, moved, 0, ctrl.scp_tolerance, RELINEARISED_DUAL)
    inactive = np.flatnonzero(np.abs(y[rows]) < 1e-3 * RELINEARISED_DUAL * gradient)
    free = points.copy()
    free[qp._flat_row_starts[inactive[-1]]] += 0.1  # a row that does not bind (its re-linearisation at x holds)
    verdicts = [qp.solves_relinearised(x, y, p, 0, ctrl.scp_tolerance, RELINEARISED_DUAL) for p in (moved, free)]
    assert verdicts == [False, True]
    qp._moved_rows = qp._gradient_norm = None  # the NumPy path: the same verdicts
    assert [qp.solves_relinearised(x, y, p, 0, ctrl.scp_tolerance, RELINEARISED_DUAL) for p in (moved, free)] == \
        verdicts


def _converged(ctrl, scen):
    """A converged run at the bench's first state (from the cold start's points, iterated on to convergence)."""
    qp = ctrl.qp
    qp.set_initial_state(scen.initial_state.copy())
    res = ctrl._iterate(qp.cold_positions(scen.initial_state.copy(), None), 0, None)
    for _ in range(3):
        if res.status.name == "OPTIMAL":
            break
        res = ctrl._iterate(qp.flat_positions(res.solution), 0, None)
    assert res.solution is not None
    return res


def test_the_loop_with_the_stop_keeps_the_plans_and_solves_fewer_qps(robot):
    scen, det = robot, robot.models["detailed"]
    runs = {}
    for stop in (True, False):
        ctrl = _controller(scen, stop)
        x, rng, us, qps = scen.initial_state.copy(), np.random.default_rng(0), [], 0
        for k in range(30):
            u, info = ctrl.step(x, k)
            us.append(u)
            qps += info.scp_iterations
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        runs[stop] = np.array(us), qps
    (u_new, q_new), (u_old, q_old) = runs[True], runs[False]
    assert q_new < q_old
    np.testing.assert_allclose(u_new, u_old, atol=1e-2)  # the same plans up to the iterations' tolerance


def test_the_rows_products_count_a_hand_over_rows_slack(robot):
    """With the hand-over option its rows carry a slack besides their position entries: the test's products of the
    rows re-linearised at other points (position entries and the rest) equal those rows' own products ``A' x``."""
    from granmpc import Formulation

    scen = robot
    ctrl = study_controller(scen, "granularity", "paper", steps=[7, N - 7], solver="auto", side_choice=False,
                            formulation=Formulation(handover=True))
    qp = ctrl.qp
    assert not qp._obstacle_rows_linearised_only and ctrl.relinearised_stop
    ctrl.step(scen.initial_state.copy(), 0)
    x = ctrl.solution.copy()
    x[qp._handover_cols] += 0.5  # a slack that counts
    new = qp.flat_positions(x)
    other = new + 0.05  # points other than those the rows are linearised at now
    values, upper = np.zeros(qp._obstacle_ids.size), np.zeros(qp._obstacle_row_ids.size)
    qp._halfspaces(other, 0, values, upper)
    assert np.abs(values - qp._obstacle_values).max() > 1e-3
    relinearised = qp.A.copy()
    relinearised.data[qp._obstacle_ids] = values
    ours = np.add.reduceat(values * new, qp._flat_row_starts) + qp._row_extras(x, new)
    np.testing.assert_allclose(ours, (relinearised @ x)[qp._obstacle_row_ids], rtol=0, atol=1e-12)
