"""The hand-over option: if plan k met its hand-over rows, the shifted plan keeps every robust row at k + 1.

The robot at N = 40 (Ns = 7: the horizon at which a long stochastic segment strands the robust one), the paper's
published tightening, a closed loop with the disturbance on a vertex of D at every step; the check
(:mod:`granmpc.study.reproduction.handover_check`) is written from the published numbers and the model's matrices, not
from the
QP's rows.  Without the hand-over the promise fails: some plan has no extension at all that meets the robust rows.
"""

from __future__ import annotations

import numpy as np
import pytest

from granmpc import Formulation
from granmpc.study.reproduction.handover_check import best_extension, shifted_violation
from granmpc.study.reproduction.paper import study_controller

TOLERANCE = 1e-3  # the rows hold up to the back-off (1e-4) and the solver's accuracy


def _episode(scen, ctrl, steps: int = 60, seed: int = 0):
    det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(seed)
    ctrl.reset()
    for k in range(steps):
        u, info = ctrl.step(x, k)
        yield k, x, u, info
        x = det.A @ x + det.B @ u + rng.choice([-1.0, 1.0], size=det.nx) * det.disturbance.upper


@pytest.fixture(scope="module")
def trap_controllers(robot):
    return {hand: study_controller(robot, "granularity", "paper", steps=[7, 33],
                                   formulation=Formulation(handover=hand)) for hand in (True, False)}


def test_the_shifted_plan_keeps_every_robust_row_when_the_hand_over_held(robot, trap_controllers):
    ctrl = trap_controllers[True]
    Z = ctrl.qp.tightening[0].Z
    checked, worst = 0, 0.0
    for k, x, u, info in _episode(robot, ctrl):
        assert info.feasible, (k, info.status, info.message)
        if info.handover_slack > TOLERANCE:  # reported, and the promise is not made for this plan
            continue
        checked += 1
        worst = max(worst, shifted_violation(robot, Z, x, u, info.plan, k))
    assert checked >= 55  # the hand-over rows held at (nearly) every step (59 of 60 when measured)
    assert worst <= TOLERANCE, worst


def test_without_the_hand_over_a_plan_strands_the_next_robust_segment(robot, trap_controllers):
    stranded = [k for k, x, u, info in _episode(robot, trap_controllers[False])
                if info.feasible and best_extension(robot, info.plan, k) > 10 * TOLERANCE]
    assert stranded, "every plan had a robust extension: the hand-over's promise would not be tested"


def test_the_hand_over_is_off_by_default_and_reported_zero_without_it(robot):
    ctrl = study_controller(robot, "granularity", "paper")
    assert ctrl.formulation.handover is False
    _, info = ctrl.step(robot.initial_state, 0)
    assert info.handover_slack == 0.0 and info.plan[0].handover_state is None


@pytest.mark.parametrize("solver", ["daqp", "piqp", "osqp"])
def test_every_back_end_plans_the_same_extension(robot, solver):
    """The hand-over's rows and slack on each back-end (DAQP takes the condensed QP, its Hessian kept definite)."""
    ref = study_controller(robot, "granularity", "paper", formulation=Formulation(handover=True), solver="piqp")
    ctrl = study_controller(robot, "granularity", "paper", formulation=Formulation(handover=True), solver=solver)
    x = np.array([4.0, 1.0, 0.3, 0.2])
    _, a = ref.step(x, 10)
    _, b = ctrl.step(x, 10)
    assert a.feasible and b.feasible and a.handover_slack == pytest.approx(0.0, abs=1e-6)
    ra, rb = a.plan[0], b.plan[0]
    det = robot.models["detailed"]
    assert np.allclose(rb.handover_state, det.A @ rb.states[-1] + det.B @ rb.handover_input, atol=1e-5)
    assert np.allclose(ra.states, rb.states, atol=2e-3) and b.cost == pytest.approx(a.cost, rel=1e-4)


def test_chains_and_the_vehicle_run_with_the_hand_over():
    """A robust segment before two stochastic ones gets one hand-over; the vehicle (another system) keeps its rows."""
    from granmpc.simulate import simulate
    from granmpc.study.scenario import load_scenario

    robot = load_scenario("robot_paper")
    chain = robot.controller("three_level", formulation=Formulation(handover=True))
    assert [h.segment for h in chain.qp.layout.hand_overs] == [0]
    loop = simulate(chain, robot.initial_state, 40, seed=0)
    assert loop.fallback_steps == 0
    car = load_scenario("vehicle_overtaking")
    ctrl = car.controller(next(iter(car.methods)), formulation=Formulation(handover=True))
    assert ctrl.qp.layout.hand_overs
    loop = simulate(ctrl, car.initial_state, 30, seed=1)
    assert loop.fallback_steps == 0 and loop.relaxed_steps == 0


def test_a_scenario_file_turns_the_hand_over_on_and_a_wrong_value_is_named(tmp_path):
    from granmpc.errors import ScenarioError
    from granmpc.study.scenario import load_scenario, scenario_path

    text = scenario_path("robot_paper").read_text()
    anchor = 'enlargement_coordinates = "state"'
    on = tmp_path / "on.toml"
    on.write_text(text.replace(anchor, anchor + "\nhandover = true"))
    assert load_scenario(on).controller("granularity").qp.layout.hand_overs
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(anchor, anchor + "\nhandover = 1"))
    with pytest.raises(ScenarioError, match="'tightening.handover' must be true or false; got 1"):
        load_scenario(bad)
