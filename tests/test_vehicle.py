"""The second example (a car with lateral actuator lag overtakes a slower car): nothing below the study is
robot-shaped — the scenario file, the commands and the Python API example all work on it."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from granmpc.cli import main
from granmpc.study.results import Run
from granmpc.study.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("vehicle_example", ROOT / "examples" / "vehicle_overtaking.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_api_example_and_the_scenario_file_are_the_same_system(example):
    car, point, _ = example.models()
    scen = load_scenario("vehicle_overtaking")
    assert np.allclose(scen.models["car"].A, car.A, atol=1e-6) and np.allclose(scen.models["car"].B, car.B, atol=1e-6)
    assert np.allclose(scen.models["car"].gain, car.gain, atol=1e-5)
    # both derive the coarse noise from the detailed model
    assert np.allclose(scen.models["point"].noise_cov, point.noise_cov, rtol=1e-4, atol=1e-12)


def test_the_api_example_overtakes_within_its_limits(example):
    from granmpc.simulate import simulate, true_violations

    ctrl = example.controller()
    loop = simulate(ctrl, np.array([0.0, 10.0, 0.0, 0.0, 0.0]), 40, seed=1)
    slow = ctrl.obstacles[0]
    assert loop.states[-1, 0] > slow.centers([loop.steps])[0, 0] + 10  # well ahead of the slow car
    assert abs(loop.states[-1, 2]) < 0.5  # back in the right lane
    assert loop.fallback_steps == 0
    seg = ctrl.horizon.segments[0]
    viol = true_violations(loop.states, seg.model, ctrl.obstacles, seg.state_set)
    assert "slow car" in viol and all(np.all(np.asarray(v) <= 0) for v in viol.values())
    assert all(seg.input_set.contains(u, tol=1e-9) for u in loop.inputs)


def test_run_validate_and_sets_on_the_vehicle(tmp_path, capsys):
    assert main(["run", "vehicle_overtaking", "--steps", "40", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    record = json.loads(out[out.index("{"):])
    assert record["reached_target"] and record["steps_violating_a_true_constraint"] == 0
    assert (tmp_path / "trajectory.png").stat().st_size > 5000 and (tmp_path / "run.gif").exists()
    run = Run.from_frame(pd.read_parquet(tmp_path / "run.parquet"))
    assert run.state_names == ("px", "vx", "py", "vy", "ay") and run.input_names == ("ax", "ay_cmd")
    assert main(["validate", "vehicle_overtaking"]) == 0
    assert "model car (linear)" in capsys.readouterr().out
    assert main(["sets", "vehicle_overtaking"]) == 0
    table = capsys.readouterr().out
    assert "ay_cmd_nom in" in table and "slow car: robust semi-axes" in table and "|a_nom|" not in table


def test_the_papers_study_refuses_the_vehicle_before_any_run(tmp_path, capsys):
    assert main(["reproduce", "--scenario", "vehicle_overtaking", "--runs", "2", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "lacks ['single_rsmpc']" in err and "granmpc sweep" in err and err.count("\n") == 1
    assert not any((tmp_path / "r").rglob("*.parquet"))
