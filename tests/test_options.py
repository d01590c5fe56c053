"""The controller's options in two groups (Formulation, Iterations); the flat keywords of earlier versions are
deprecated aliases that still work."""

import numpy as np
import pytest

from granmpc import Controller, Formulation, Iterations, Recovery, SideChoice
from granmpc.errors import ValidationError
from granmpc.options import DEPRECATED_KEYWORDS, controller_keywords
from granmpc.settings import ChanceObstacles, TubeSet


def test_the_groups_validate_and_convert():
    f = Formulation(tube_set="reduced", chance_obstacles="tangent", backoff=0)
    assert f.tube_set is TubeSet.REDUCED and f.chance_obstacles is ChanceObstacles.TANGENT
    assert f.qp_keywords()["backoff"] == 0
    i = Iterations(scp_max_iterations=1.0, side_choice=False, recovery={"relaxed_plans": False})
    assert i.scp_max_iterations == 1 and i.side_choice is None and i.recovery == Recovery(relaxed_plans=False)
    assert Iterations().side_choice == SideChoice() and Iterations().recovery == Recovery()
    for bad, what in ((dict(tube_set="round"), "formulation.tube_set"), (dict(epsilon=0), "formulation.epsilon"),
                      (dict(backoff=float("nan")), "formulation.backoff")):
        with pytest.raises(ValidationError, match=what):
            Formulation(**bad)
    for bad, what in ((dict(scp_tolerance=-1), "scp_tolerance"), (dict(scp_max_iterations=0), "scp_max_iterations"),
                      (dict(scp_max_iterations=2.5), "scp_max_iterations"), (dict(shift_warm_start="yes"), "shift"),
                      (dict(side_choice="yes"), "side_choice"), (dict(recovery={"iteration": 2}), "allowed keys")):
        with pytest.raises(ValidationError, match=what):
            Iterations(**bad)


def test_the_flat_keywords_are_deprecated_aliases(robot):
    """Every flat keyword of earlier versions warns, names its new place, and sets the same option."""
    h = robot.horizon("single_rmpc")
    new = Controller(h, robot.obstacles, formulation=Formulation(backoff=2e-4),
                     iterations=Iterations(scp_max_iterations=3, side_choice=False, recovery=False))
    with pytest.warns(DeprecationWarning) as caught:
        old = Controller(h, robot.obstacles, backoff=2e-4, sqp_max_iterations=3, side_choice=False, recovery=False)
    messages = [str(w.message) for w in caught]
    assert len(messages) == 4 and "use Controller(iterations=granmpc.Iterations(scp_max_iterations=...))" in \
        "".join(messages) and "use Controller(formulation=granmpc.Formulation(backoff=...))" in "".join(messages)
    assert old.formulation == new.formulation and old.iterations == new.iterations
    assert (old.scp_max_iterations, old.side_choice, old.recovery, old.qp.backoff) == (3, None, None, 2e-4)
    x = robot.initial_state
    assert np.array_equal(old.step(x, 0)[0], new.step(x, 0)[0])
    assert set(DEPRECATED_KEYWORDS) >= {"tube_set", "epsilon", "sqp_tolerance", "shift_warm_start", "recovery"}
    with pytest.raises(ValidationError, match="unknown controller option 'sqp_tol'"):
        Controller(h, robot.obstacles, sqp_tol=1e-3)


def test_scenario_files_and_the_study_map_onto_the_groups_without_a_warning(robot):
    """A scenario's [tightening] table and the study's options use the flat names as their own vocabulary."""
    kw = controller_keywords({"epsilon": 1e-4, "robust_obstacles": "support", "side_choice": False, "solver": "piqp"})
    assert kw["formulation"].epsilon == 1e-4 and kw["iterations"].side_choice is None and kw["solver"] == "piqp"
    ctrl = robot.controller("granularity", sqp_max_iterations=2)  # the warnings filter turns a warning into an error
    assert ctrl.iterations.scp_max_iterations == 2


def test_numpy_numbers_are_accepted_and_explicit_groups_win_over_the_scenario():
    """NumPy scalars are numbers (as the flat keywords always took them); a group object passed to a scenario's
    controller replaces the scenario's own settings, a flat option changes one field of them."""
    from granmpc.study.scenario import load_scenario

    i = Iterations(scp_tolerance=np.float32(1e-3), scp_max_iterations=np.int64(4), shift_warm_start=np.True_)
    assert (i.scp_max_iterations, i.shift_warm_start) == (4, True) and isinstance(i.scp_tolerance, float)
    assert Formulation(epsilon=np.float32(1e-4)).epsilon == pytest.approx(1e-4)
    car = load_scenario("vehicle_overtaking")
    assert car.tightening.get("tube_set") == "reduced"
    assert car.controller("granularity").formulation.tube_set is TubeSet.REDUCED
    explicit = car.controller("granularity", formulation=Formulation(tube_set="exact"))
    assert explicit.formulation.tube_set is TubeSet.EXACT
    assert car.controller("granularity", backoff=2e-4).formulation == Formulation(tube_set="reduced", backoff=2e-4)


def test_the_iterations_are_named_scp_everywhere_and_the_former_names_warn(robot, capsys):
    """One name per concept: the step's record, the closed loop and the bench's flag say ``scp``; the former
    ``sqp`` names still work, with a warning (the attribute) or as an alias (the flag)."""
    import json

    from granmpc.cli import main

    ctrl = robot.controller("granularity")
    _, info = ctrl.step(robot.initial_state, 0)
    assert info.scp_iterations >= 1
    with pytest.warns(DeprecationWarning, match="StepInfo.scp_iterations"):
        assert info.sqp_iterations == info.scp_iterations
    for flag in ("--scp-iterations", "--sqp-iterations"):
        assert main(["bench", "--json", "--quiet", "--no-reference", "--horizons", "20", "--steps", "2",
                     "--episodes", "1", flag, "1"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["scp_max_iterations"] == 1 and "sqp_max_iterations" not in out
