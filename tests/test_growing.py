"""The formulation without a tube set in the QP (``tube_set="growing"``): the nominal start at the measured state,
step ``i`` of the first robust segment tightened by the reachable error set ``F_i = D ⊕ Φ D ⊕ … ⊕ Φ^{i-1} D``.

The references here are written from the definition by brute force (every sequence of D's vertices), not from the
zonotope code the tightening uses."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import scipy.linalg as sla

from granmpc import Box, Controller, Cost, Formulation, Horizon, Segment
from granmpc.errors import ValidationError
from granmpc.models import LinearModel, Projection
from granmpc.simulate import DisturbanceMode, simulate, true_violations
from granmpc.study.reproduction.chain import chain_controller
from granmpc.tightening import GrowingTightening

W = np.array([0.05, 0.1])
X_HI, U_HI = np.array([4.0, 1.5]), 2.0
STEPS = 3


def _model() -> LinearModel:
    A, B = np.array([[1.0, 0.5], [0.0, 1.0]]), np.array([[0.125], [0.5]])
    S = sla.solve_discrete_are(A, B, np.eye(2), np.eye(1))
    K = np.linalg.solve(np.eye(1) + B.T @ S @ B, B.T @ S @ A)
    return LinearModel(A, B, K, ("p", "v"), ("a",), "di", disturbance=Box.symmetric(W))


def _support(model, i: int, direction: np.ndarray) -> float:
    """``h_{F_i}(direction)`` by brute force: the best sequence of D's vertices over ``i`` steps."""
    vertices = [np.array(v) * W for v in itertools.product((-1, 1), repeat=2)]
    best = 0.0
    for seq in itertools.product(vertices, repeat=i):
        e = np.zeros(2)
        for d in seq:
            e = model.Phi @ e + d
        best = max(best, float(direction @ e))
    return best


def _controller(**formulation) -> tuple[Controller, LinearModel]:
    m = _model()
    seg = Segment(m, STEPS, "robust", Cost(np.eye(2), np.eye(1)), Box(-X_HI, X_HI), Box.symmetric([U_HI]))
    return Controller(Horizon([seg], []), formulation=Formulation(tube_set="growing", **formulation)), m


def test_each_step_is_tightened_by_its_reachable_error_set():
    """The rows at step i are X ⊖ F_i and U ⊖ (-K F_i), F_i's support by brute force; F_0 = {0}."""
    m = _model()
    tt = GrowingTightening.of(m, STEPS)
    ctrl, _ = _controller()
    seg = ctrl.horizon.segments[0]
    from granmpc.constraints import LinearRows

    X = LinearRows.from_set(seg.state_set, 2)
    _, lo, hi = tt.state_rows(X)
    assert lo.shape == (STEPS + 1, X.count)
    for i in range(STEPS + 1):
        for r, n in enumerate(X.N):
            assert hi[i, r] == pytest.approx(X.upper[r] - _support(m, i, n), abs=1e-12)
            assert lo[i, r] == pytest.approx(X.lower[r] + _support(m, i, -n), abs=1e-12)
    U = LinearRows.from_set(seg.input_set, 1)
    _, ulo, uhi = tt.input_rows(U, m.gain)
    for i in range(STEPS):
        assert uhi[i, 0] == pytest.approx(U_HI - _support(m, i, -m.gain[0]), abs=1e-12)
    assert np.array_equal(hi[0], X.upper) and np.array_equal(uhi[0], U.upper)


def test_the_plan_starts_at_the_measured_state_and_keeps_the_growing_rows():
    """No initial-set rows and no lifting variables: the nominal start is x0 itself; every planned state and input
    meets its step's brute-force bounds; the exact-tube QP of the same horizon has more variables."""
    ctrl, m = _controller()
    exact = Controller(ctrl.horizon, formulation=Formulation(tube_set="exact"))
    assert ctrl.qp.layout.lift_cols.size == 0 and ctrl.qp.n_variables <= exact.qp.n_variables
    x0 = np.array([3.2, 1.0])  # braking hard towards the bound: the tightened rows bind
    u, info = ctrl.step(x0, 0)
    assert info.feasible
    plan = info.plan[0]
    np.testing.assert_allclose(plan.states[0], x0, atol=1e-9)
    np.testing.assert_allclose(u, plan.inputs[0], atol=1e-9)  # e_0 = 0: the applied input is the nominal one
    for i, x in enumerate(plan.states):
        for n, b in ((np.array([1.0, 0]), X_HI[0]), (np.array([0, 1.0]), X_HI[1])):
            assert n @ x <= b - _support(m, i, n) + 1e-6
            assert -n @ x <= b - _support(m, i, -n) + 1e-6
    for i, v in enumerate(plan.inputs):
        assert abs(float(v[0])) <= U_HI - _support(m, i, -m.gain[0]) + 1e-6


def test_the_robot_keeps_every_true_constraint_under_adversaries(robot):
    """Granularity R+SMPC and single-model RMPC on the robot with tube_set = "growing" (no published tightening):
    three adversaries, two starts each, reach the target with every true constraint and |u| <= 3 kept, and each
    planned step's error x_{k+1} - x̄_1 in F_1 = D."""
    scen = robot.with_overrides([("tightening.tube_set", "growing")])
    steps = 0
    for method in ("granularity", "single_rmpc"):
        ctrl = scen.controller(method)
        assert ctrl.qp.tightening[0].growing
        D = ctrl.model.disturbance
        for mode in (DisturbanceMode.WORST_CASE, DisturbanceMode.BANG_BANG, DisturbanceMode.RANDOM_VERTEX):
            for seed in range(2):
                loop = simulate(ctrl, scen.initial_state, scen.max_steps, seed=seed, disturbance=mode,
                                stop=scen.stop_at_target(ctrl.model))
                steps += loop.steps
                assert loop.stopped and loop.fallback_steps == 0
                viol = true_violations(loop.states, ctrl.model, ctrl.obstacles, robot.sets["detailed"][0])
                assert all(int(np.sum(v > 0)) == 0 for v in viol.values()), (method, mode, seed)
                assert np.all(np.abs(loop.inputs) <= 3 + 1e-9)
                for k, plan in enumerate(loop.plans):
                    if plan:
                        assert bool(D.contains(loop.states[k + 1] - plan[0].states[1], tol=1e-7))
    assert steps >= 300


def test_a_large_system_needs_no_tube_set_in_the_qp():
    """The 20-state chain: no lifting variable (the default takes 139 for its reduced Z'), and it plans."""
    grow = chain_controller(20, formulation=Formulation(tube_set="growing"))
    auto = chain_controller(20)
    assert grow.qp.layout.lift_cols.size == 0 and auto.qp.layout.lift_cols.size > 100
    assert grow.qp.n_variables == auto.qp.n_variables - auto.qp.layout.lift_cols.size
    from granmpc.study.reproduction.chain import chain_start

    u, info = grow.step(chain_start(20), 0)
    assert info.feasible and grow.qp.tightening[0].choice.startswith("growing")


def test_what_the_growing_tightening_does_not_combine_with_is_refused(robot):
    with pytest.raises(ValidationError, match="handover"):
        _controller(handover=True)
    with pytest.raises(ValidationError, match="robust_obstacles must be 'support'"):
        Controller(robot.horizon("granularity"), robot.obstacles,
                   formulation=Formulation(tube_set="growing", robust_obstacles="enlarge"))
    m = _model()
    seg = Segment(m, 2, "robust", Cost(np.eye(2), np.eye(1)), Box(-X_HI, X_HI), Box.symmetric([U_HI]))
    with pytest.raises(ValidationError, match="first segment only; segment 1 is robust"):
        Controller(Horizon([seg, seg], [Projection(np.eye(3), m, m)]), formulation=Formulation(tube_set="growing"))
    from granmpc.tightening import RobustTightening

    with pytest.raises(ValidationError, match="depends on the segment's length"):
        RobustTightening.compute(m, tube_set="growing")
