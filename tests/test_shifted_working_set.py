"""The shifted working set: DAQP's start for a step's first QP from the last plan's active rows one stage on."""

import numpy as np
import pytest
import scipy.sparse as sp

import granmpc.solvers.condensed as condensed
from granmpc.study.reproduction.paper import study_controller


def _loop(robot, ctrl, steps=40, seed=0):
    det = robot.models["detailed"]
    x, rng, inputs, iterations = robot.initial_state.copy(), np.random.default_rng(seed), [], 0
    ctrl.reset()
    for k in range(steps):
        u, info = ctrl.step(x, k)
        inputs.append(u)
        iterations += info.qp_iterations
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return np.array(inputs), iterations


def _rmpc(robot, N=40):
    return study_controller(robot, "single_rmpc", "paper", steps=[N], solver="daqp", side_choice=False)


def test_every_row_of_a_stage_stands_for_the_same_row_one_stage_later(robot):
    """The row map read off the layout: an inequality row on the states and inputs of stage ``s`` alone takes the
    multiplier of the row with the same coefficients on stage ``s + 1`` (in the same order; the last stage its own);
    each obstacle row its obstacle's row of the next predicted step."""
    qp = _rmpc(robot).qp
    A = sp.csr_matrix(qp.A)
    A.sort_indices()
    xc, uc = qp.layout.x_cols[0], qp.layout.u_cols[0]
    stage = np.full(qp.n_variables, -1)
    for s in range(xc.shape[0]):
        stage[xc[s]] = s
    for s in range(uc.shape[0]):
        stage[uc[s]] = s
    by_stage: dict[int, list[int]] = {}
    skip = set(qp._obstacle_row_ids.tolist()) | set(np.asarray(qp.initial_rows).tolist())
    for i in range(A.shape[0]):
        cols = A.indices[A.indptr[i]:A.indptr[i + 1]]
        st = set(stage[cols].tolist())
        if qp.l[i] < qp.u[i] and len(st) == 1 and -1 not in st and i not in skip:
            by_stage.setdefault(st.pop(), []).append(i)
    N = uc.shape[0]
    assert len(by_stage) == N + 1 and len({len(by_stage[s]) for s in range(N)}) == 1
    for s in range(N - 1):  # the stages with inputs, each onto the next
        for r, t in zip(by_stage[s], by_stage[s + 1]):
            assert qp._row_shift[r] == t
            np.testing.assert_array_equal(A[r].data, A[t].data)
    assert all(qp._row_shift[r] == r for r in by_stage[N])  # the last state's rows: their own
    for ob in qp.obstacle_rows:
        nxt = dict(zip(ob.steps.tolist(), ob.rows.tolist()))
        for r, t in zip(ob.rows, ob.steps):
            assert qp._row_shift[r] == nxt.get(int(t) + 1, r)


def test_the_shifted_start_halves_the_active_set_iterations_of_single_model_rmpc(robot, monkeypatch):
    """Single-model RMPC at N = 40 (its plan waits behind the moving obstacle, with dozens of active rows): the
    same inputs with and without the shifted start, and at most 60 % of the active-set iterations with it
    (measured: 2 718 against 5 479 over 40 steps)."""
    with_shift = _loop(robot, _rmpc(robot))
    monkeypatch.setattr(condensed.DAQPBackend, "takes_shifted_duals", False)
    without = _loop(robot, _rmpc(robot))
    np.testing.assert_allclose(with_shift[0], without[0], atol=1e-8)
    assert with_shift[1] <= 0.6 * without[1]


def test_a_useless_shifted_start_costs_at_most_its_cap_and_backs_off(robot):
    """A guess that is far from the optimum's working set (every inequality row active) ends after
    ``SHIFT_ITERATIONS``; the solve goes on from the unshifted start to the same solution, and the next guesses are
    skipped."""
    ctrl = _rmpc(robot)
    ctrl.step(robot.initial_state, 0)
    qp, be = ctrl.qp, ctrl.qp.backend
    qp.linearise(qp.positions(ctrl.solution), 0)
    good = qp.solve()
    be._unshifted_iterations = condensed.SHIFT_WORTH + 1  # (as after an expensive unshifted start)
    be.warm_start_duals(np.where(qp.l < qp.u, 1.0, 0.0))
    assert be._guess is not None
    again = qp.solve()
    np.testing.assert_allclose(again.x, good.x, atol=1e-9)
    assert again.iterations <= condensed.SHIFT_ITERATIONS + good.iterations + 2
    assert be._shift_failures == 1 and be._shift_skip == 2
    be.warm_start_duals(np.zeros(qp.n_constraints))
    assert be._guess is None and be._shift_skip == 1


@pytest.mark.parametrize("method", ["granularity", "single_rsmpc"])
def test_the_shifted_start_leaves_the_other_methods_plans_unchanged(robot, method, monkeypatch):
    """Where the guess is tried and fails or is not tried at all, the closed loop is the one without it."""
    make = lambda: study_controller(robot, method, "paper", steps=[7, 33], solver="daqp", side_choice=False)  # noqa: E731
    with_shift = _loop(robot, make(), steps=30)
    monkeypatch.setattr(condensed.DAQPBackend, "takes_shifted_duals", False)
    without = _loop(robot, make(), steps=30)
    np.testing.assert_allclose(with_shift[0], without[0], atol=1e-8)
