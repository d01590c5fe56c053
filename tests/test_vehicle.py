"""The second example (a car with lateral actuator lag overtakes a slower car, in road coordinates s, d): nothing
below the study is robot-shaped — the scenario file, the commands, the study figures and the Python API example
all work on a system whose states are not the robot's."""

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
    assert run.state_names == ("s", "vs", "d", "vd", "ad") and run.input_names == ("as", "ad_cmd")
    assert main(["validate", "vehicle_overtaking"]) == 0
    assert "model car (linear)" in capsys.readouterr().out
    assert main(["sets", "vehicle_overtaking"]) == 0
    table = capsys.readouterr().out
    assert "ad_cmd_nom in" in table and "slow car: robust semi-axes" in table and "|a_nom|" not in table


def test_study_figures_and_a_sweep_on_the_vehicle(tmp_path):
    from granmpc.study.reproduction.figures import scenario_figure
    from granmpc.study.sweep import load_sweep, run_sweep

    assert scenario_figure(load_scenario("vehicle_overtaking"), tmp_path / "s.png").stat().st_size > 5000
    p = tmp_path / "v.toml"
    p.write_text('[sweep]\nname = "v"\nscenario = "vehicle_overtaking"\nmethods = ["granularity"]\nruns = 1\n'
                 'max_steps = 4\n[[axes]]\nname = "speed"\nkeys = ["obstacles.0.velocity"]\n'
                 'values = [[6.0, 0.0], [4.0, 0.0]]\n')
    summary = run_sweep(load_sweep(p), tmp_path / "o", jobs=1, progress=False, log=lambda *a: None)
    assert [pt["runs"] for pt in summary["points"]] == [1, 1]


def test_the_papers_study_refuses_the_vehicle_before_any_run(tmp_path, capsys):
    assert main(["reproduce", "--scenario", "vehicle_overtaking", "--runs", "2", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "lacks ['single_rsmpc']" in err and "granmpc sweep" in err and err.count("\n") == 1
    assert not any((tmp_path / "r").rglob("*.parquet"))


BUNDLED = sorted(p.stem for p in (ROOT / "src" / "granmpc" / "study" / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("name", BUNDLED)
def test_every_bundled_scenario_runs_through_the_command(tmp_path, name, capsys):
    """Every scenario file: a short episode through ``granmpc run``, with its GIF (and without, when asked)."""
    assert main(["run", name, "--steps", "4", "--out", str(tmp_path / "a")]) == 0
    assert (tmp_path / "a" / "run.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert main(["run", name, "--steps", "3", "--out", str(tmp_path / "b"), "--no-animation"]) == 0
    assert (tmp_path / "b" / "run.parquet").exists() and not (tmp_path / "b" / "run.gif").exists()
    capsys.readouterr()


@pytest.mark.parametrize("seed", [0, 1])
def test_the_three_level_chain_reaches_the_target_within_the_constraints(robot, seed):
    from granmpc.study.outcomes import input_violations, violations
    from granmpc.study.reproduction.outcomes import outcome
    from granmpc.study.reproduction.paper import study_controller
    from granmpc.study.results import simulate_run

    run = simulate_run(robot, study_controller(robot, "three_level", "paper"), method="three_level", seed=seed,
                       record_plans=False)
    out = outcome(run, robot)
    assert out["passed"] and run.reached_target and out["fallback_steps"] == 0
    assert not any(np.any(np.asarray(v) > 0) for v in violations(run.states, robot, "three_level").values())
    assert input_violations(run, robot) == 0


def test_the_example_script_runs_with_few_steps(example, tmp_path, capsys):
    example.main(["--steps", "12", "--out", str(tmp_path / "v.png")])
    assert "12 steps" in capsys.readouterr().out and (tmp_path / "v.png").stat().st_size > 5000


def test_sets_reports_the_tube_in_use_and_the_reduced_sets_conservatism(capsys):
    """`granmpc sets` says which tube set the scenario uses and what the certified Z' costs against Z."""
    import re

    assert main(["sets", "vehicle_overtaking", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    red = rep["reduced"]
    assert rep["tube_set"] == "reduced" and red["available"] and red["certificate"] <= 1.0
    assert red["generators"] < red["exact_generators"] and 1.0 <= red["support_ratio_mean"] <= red["support_ratio_max"]
    assert main(["sets"]) == 0  # the robot: exact tube, the reduced one reported beside it
    table = capsys.readouterr().out
    assert re.search(r"tube set in use\s+-\s+exact", table) and "reduced Z': support / Z's, mean, max" in table
