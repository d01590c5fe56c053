"""Scenario loader (strict keys) and the granmpc command line."""

import json
import subprocess
import sys

import numpy as np
import pytest

from granmpc.cli import main
from granmpc.errors import ScenarioError
from granmpc.study.scenario import load_scenario, scenario_path


def test_robot_scenario_numbers(robot):
    det = robot.models["detailed"]
    np.testing.assert_allclose(det.A[0, 1], 0.2)
    np.testing.assert_allclose(det.B[:, 0], [0.02, 0.2, 0, 0])
    np.testing.assert_allclose(det.gain, [[3.77, 4.67, 0, 0], [0, 0, 3.77, 4.67]])
    assert robot.risk == 0.8 and robot.dt == 0.2
    assert [len(robot.horizon(m).segments) for m in ("granularity", "single_rsmpc", "single_rmpc")] == [2, 2, 1]
    assert robot.horizon("granularity").length == 20


def _write(tmp_path, text):
    src = scenario_path("robot_paper").read_text()
    p = tmp_path / "s.toml"
    p.write_text(text(src))
    return p


def test_unknown_key_rejected_by_name(tmp_path):
    p = _write(tmp_path, lambda s: s.replace("[models.coarse]\n", "[models.coarse]\nfoo = 1\n"))
    with pytest.raises(ScenarioError, match=r"unknown key 'models.coarse.foo'"):
        load_scenario(p)
    p = _write(tmp_path, lambda s: s + "\n[extra]\nx = 1\n")
    with pytest.raises(ScenarioError, match="unknown top-level key 'extra'"):
        load_scenario(p)


def test_bad_values_name_their_key(tmp_path):
    p = _write(tmp_path, lambda s: s.replace("risk = 0.8", "risk = 1.2"))
    with pytest.raises(ScenarioError, match=r"'scenario.risk' must be a probability with 0.5 < risk < 1"):
        load_scenario(p)
    p = _write(tmp_path, lambda s: s.replace('model = "coarse", steps = 13', 'model = "nope", steps = 13'))
    with pytest.raises(ScenarioError, match=r"methods.granularity.segments\[1\].model' names unknown model 'nope'"):
        load_scenario(p)
    p = _write(tmp_path, lambda s: s.replace("gain = [[2.32, 0.0], [0.0, 4.14]]", "gain = [[-2.32, 0.0], [0.0, 4.14]]"))
    with pytest.raises(ScenarioError, match="models.coarse: gain does not stabilise"):
        load_scenario(p)


def test_sets_json_both_readings(capsys):
    assert main(["sets", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for key in ("s", "alpha", "epsilon", "hZ", "tightened", "paper"):
        assert key in rep
    assert set(rep["hZ"]) == {"px", "vx", "py", "vy"}
    for key in ("input_max", "velocity_max", "py_bounds", "ellipse_axes", "box"):
        assert key in rep["tightened"] and key in rep["paper"]
    assert rep["paper"]["input_max"] == 1.73
    vel, allst = rep["readings"]["scenario"], rep["readings"]["all_states"]
    assert vel["disturbed_states"] == ["vx", "vy"]
    # reference values from an independent truncated sum of |Phi^i| w (300 terms)
    m = load_scenario().models["detailed"]
    for reading, w in ((vel, [0, 0.1, 0, 0.1]), (allst, [0.1] * 4)):
        h, P = np.zeros(4), np.eye(4)
        for _ in range(300):
            h += np.abs(P) @ np.array(w)
            P = m.Phi @ P
        got = np.array([reading["hZ"][s] for s in ("px", "vx", "py", "vy")])
        assert np.all(got >= h - 1e-6) and np.all(got <= h + reading["epsilon"] + 1e-6)
    # tightened input bound 3 - h_{KZ}(e_1), with h_{KZ} from the same independent sum
    hk, P = 0.0, np.eye(4)
    for _ in range(300):
        hk += np.abs(m.gain[0] @ P) @ np.array([0, 0.1, 0, 0.1])
        P = m.Phi @ P
    assert 3 - hk - vel["epsilon"] * np.abs(m.gain[0]).sum() - 1e-6 <= rep["tightened"]["input_max"] <= 3 - hk + 1e-4


def test_cli_errors_are_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\ndt = 'x'\n")
    r = subprocess.run([sys.executable, "-m", "granmpc.cli", "sets", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("granmpc: error:")
    assert "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "granmpc.cli", "sets", "--epsilon", "-1"], capture_output=True, text=True)
    assert r.returncode == 2 and "--epsilon must be positive" in r.stderr


def test_cli_step(capsys):
    assert main(["step", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["status"] in ("optimal", "max_iterations") and out["n_variables"] > 0


def test_obstacles_get_their_coordinates_and_position_coordinates_are_checked(tmp_path, robot):
    assert robot.positions == ("px", "py") and all(o.coordinates == ("px", "py") for o in robot.obstacles)
    p = _write(tmp_path, lambda s: s.replace("target_radius = 0.5",
                                             'target_radius = 0.5\nposition_coordinates = ["px", "pz"]'))
    with pytest.raises(ScenarioError, match=r"'scenario.position_coordinates' names 'pz', not a state of model"):
        load_scenario(p)
    p = _write(tmp_path, lambda s: s.replace('target = [19.0, 0.0]', 'target = [19.0, 0.0, 1.0]'))
    with pytest.raises(ScenarioError, match=r"'scenario.target' has 3 entries"):
        load_scenario(p)
    p = _write(tmp_path, lambda s: s.replace('kind = "box"', 'kind = "boxy"'))
    with pytest.raises(ScenarioError, match=r"'obstacles\[1\].kind' must be one of \['box', 'ellipse', 'polytope'\]"):
        load_scenario(p)


def test_tube_set_is_computed_once_per_scenario(robot):
    from granmpc.study.reproduction.paper import computed_margin, study_tightening

    tube = robot.tube("detailed")
    assert robot.tube("detailed") is tube and study_tightening(robot, "paper").Z is tube.Z
    assert computed_margin(robot) == pytest.approx(tube.Z.max_norm([0, 2])[0])
    assert robot.tube("detailed", 1e-3) is not tube  # another accuracy is another set
    with pytest.raises(ScenarioError, match="unknown model 'nope'"):
        robot.tube("nope")


def test_content_hash_identifies_the_file(tmp_path, robot):
    import hashlib

    assert robot.content_hash == hashlib.sha256(scenario_path("robot_paper").read_bytes()).hexdigest()
    p = _write(tmp_path, lambda s: s.replace("max_steps = 100", "max_steps = 99"))
    assert load_scenario(p).content_hash != robot.content_hash
    assert robot.with_disturbance([0.1] * 4).content_hash not in ("", robot.content_hash)


def test_cli_choices_come_from_the_registries(capsys):
    assert main(["step", "--method", "nope"]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert main(["bench", "--solvers", "piqp,cplex", "--no-reference"]) == 2
    err = capsys.readouterr().err
    assert "--solvers must be one of 'piqp', 'osqp', 'clarabel', 'daqp', 'auto'; got 'cplex'" in err
    assert err.count("\n") == 1
