"""The default tube set ("auto"): the exact Z where the QP enforces it cheaply, else a certified reduced Z', the choice
said in one sentence (Controller, ``granmpc validate``); a pinned choice is kept."""

from __future__ import annotations

import numpy as np

from granmpc import Controller, Formulation
from granmpc.cli import main
from granmpc.settings import AUTO_TUBE_GENERATORS, AUTO_TUBE_ROWS, TubeSet
from granmpc.study.reproduction.chain import chain_controller
from granmpc.study.scenario import load_scenario, scenario_path
from granmpc.tightening import RobustTightening, initial_set_size


def test_auto_keeps_the_exact_set_of_the_robot_and_says_so(robot):
    h = robot.horizon("granularity")
    ctrl = Controller(h, robot.obstacles)  # the public API, no options
    assert ctrl.formulation.tube_set is TubeSet.AUTO
    tt = ctrl.qp.tightening[0]
    exact = RobustTightening.compute(h.segments[0].model, tube_set="exact")
    assert tt.reduced is None and np.array_equal(tt.Z.generators, exact.Z.generators)
    kind, size = initial_set_size(tt.Z)
    assert kind == "facets" and size <= AUTO_TUBE_ROWS and tt.choice.startswith(f"exact Z ({size} facets)")


def test_auto_takes_the_certified_reduced_set_of_a_large_system():
    ctrl = chain_controller(12)  # no tube set given: the exact Z has 948 generators
    tt = ctrl.qp.tightening[0]
    exact_size = initial_set_size(tt.rpi.Z)
    assert exact_size[0] == "generators" and exact_size[1] > AUTO_TUBE_GENERATORS
    assert tt.reduced is not None and tt.reduced.certificate <= 1.0 and tt.reduced.support_ratio[1] <= 1.5
    assert tt.Z.order < exact_size[1] / 5
    assert tt.choice.startswith(f"reduced Z' ({tt.Z.order} lifting variables") and f"({exact_size[1]}" in tt.choice
    # the reduced set keeps the QP small: the lifting variables are the reduced set's
    assert ctrl.qp.layout.lift_cols.size == tt.Z.order
    pinned = chain_controller(4, formulation=Formulation(tube_set="exact")).qp.tightening[0]
    assert pinned.reduced is None and pinned.choice == ""


def test_validate_prints_the_choice(tmp_path, capsys):
    text = scenario_path("vehicle_overtaking").read_text()
    assert 'tube_set = "reduced"' in text
    free = tmp_path / "car.toml"
    free.write_text(text.replace('tube_set = "reduced"', ""))
    assert main(["validate", str(free)]) == 0
    out = capsys.readouterr().out
    line = next(s for s in out.splitlines() if "tube set:" in s)
    assert "reduced Z' (" in line and "instead of the exact Z (532 lifting variables)" in line
    assert main(["validate", "robot_paper"]) == 0
    assert "tube set: exact (pinned)" in capsys.readouterr().out
    scen = load_scenario(free)
    assert scen.controller("granularity").qp.tightening[0].reduced is not None
    assert np.isfinite(scen.tube("car").reduced.support_ratio[1])


def test_a_users_quadrotor_flies_with_the_default_tube_set():
    """The planar quadrotor written from the scenario format (tests/data/quadrotor.toml, the tube set left to the
    default): its exact Z has 907 generators and no invariant parallelotope shape exists; the default takes a
    certified Z' and the quadrotor reaches its target over the building with no fallback or relaxed step, its inputs
    in U and no true constraint violated."""
    from pathlib import Path

    from granmpc.simulate import simulate, true_violations

    scen = load_scenario(Path(__file__).parent / "data" / "quadrotor.toml")
    ctrl = scen.controller("granularity")
    tt = ctrl.qp.tightening[0]
    assert tt.reduced is not None and tt.reduced.certificate <= 1.0 and initial_set_size(tt.rpi.Z)[1] > 500
    assert tt.reduced.parallelotope is None  # the linear program alone certified it
    target, radius = np.asarray(scen.target), scen.target_radius
    loop = simulate(ctrl, scen.initial_state, scen.max_steps, seed=0,
                    stop=lambda x, k: np.hypot(x[0] - target[0], x[2] - target[1]) <= radius)
    assert loop.stopped and loop.fallback_steps == 0 and loop.relaxed_steps == 0
    seg = ctrl.horizon.segments[0]
    viol = true_violations(loop.states, seg.model, scen.obstacles, seg.state_set)
    assert {"bird", "building"} <= set(viol) and all(np.all(np.asarray(v) <= 0) for v in viol.values())
    assert all(seg.input_set.contains(u, tol=1e-9) for u in loop.inputs)


def test_a_reduced_set_that_does_not_fit_gives_way_to_the_exact_one():
    """The 4-state chain with |v| <= 0.18: the exact Z (support 0.164 along each velocity) fits, the reduced Z'
    (0.201) would leave no tightened velocity; "auto" then keeps the exact Z and says why, and the step plans."""
    from granmpc import Box, Cost, Horizon, Segment
    from granmpc.study.reproduction.chain import chain_model

    m = chain_model(4)
    X = Box([-5.0, -5.0, -0.18, -0.18], [5.0, 5.0, 0.18, 0.18])
    seg = Segment(m, 15, "robust", Cost(np.eye(4), 0.1 * np.eye(2)), X, Box.symmetric([3.0, 3.0]))
    ctrl = Controller(Horizon([seg], []))
    tt = ctrl.qp.tightening[0]
    assert tt.reduced is None and tt.choice.startswith("exact Z: the reduced Z' does not fit in the constraints")
    assert 'tube_set = "growing" needs no tube set in the QP' in tt.choice  # the offer, said where it falls back
    _, info = ctrl.step(np.array([0.1, -0.1, 0.0, 0.0]), 0)
    assert info.feasible
    grow = Controller(Horizon([seg], []), formulation=Formulation(tube_set="growing"))  # the offer taken
    _, info = grow.step(np.array([0.1, -0.1, 0.0, 0.0]), 0)
    assert info.feasible and grow.qp.layout.lift_cols.size == 0


def test_the_reports_see_the_set_the_controller_uses(tmp_path, capsys):
    """The vehicle with |vd| <= 0.44, between the exact Z's support 0.428 and Z''s 0.452 along vd, the tube set left
    to "auto": the controller, ``Scenario.tube``, ``granmpc validate`` and ``granmpc sets`` all take the exact Z."""
    text = scenario_path("vehicle_overtaking").read_text()
    text = text.replace('tube_set = "reduced"', "").replace("-2.5, -3.0]", "-0.44, -3.0]")
    text = text.replace("2.5, 3.0]", "0.44, 3.0]")
    path = tmp_path / "car.toml"
    path.write_text(text)
    scen = load_scenario(path)
    assert scen.sets["car"][0].upper[3] == 0.44
    ctrl_tube, report_tube = scen.controller("granularity").qp.tightening[0], scen.tube("car")
    for tt in (ctrl_tube, report_tube):
        assert tt.reduced is None and tt.choice.startswith("exact Z: the reduced Z' does not fit")
    assert main(["validate", str(path)]) == 0
    assert "tube set: exact Z: the reduced Z' does not fit" in capsys.readouterr().out
    assert main(["sets", str(path)]) == 0
