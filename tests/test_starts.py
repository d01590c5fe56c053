"""Starts nobody would choose: validate says what is wrong with an initial state; run says how the run went."""

from __future__ import annotations

import json
import re

import pytest

from granmpc.cli import main
from granmpc.study.scenario import load_scenario, scenario_path
from granmpc.study.validate import start_problems, validate


def _quadrotor_at(tmp_path, state) -> str:
    text = scenario_path("planar_quadrotor").read_text()
    text = re.sub(r"initial_state = \[[^\]]*\]", f"initial_state = {json.dumps(state)}", text)
    p = tmp_path / "quad.toml"
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize("state, words", [
    ([6.5, 0.0, 1.0, 0.0, 0.0, 0.0], "lies inside obstacle 'building' at k = 0"),
    ([0.0, 0.0, -0.2, 0.0, 0.0, 0.0], "outside X: state 'z' = -0.2 not in [0, 6]"),
    ([0.0, 3.5, 1.0, 0.0, 0.0, 0.0], "outside X: state 'vx' = 3.5 not in [-3, 3]"),
])
def test_validate_says_what_is_wrong_with_the_initial_state(tmp_path, capsys, state, words):
    path = _quadrotor_at(tmp_path, state)
    problems = start_problems(load_scenario(path), {})
    assert any(words in p for p in problems), problems
    assert main(["validate", path]) == 1  # checked, and a problem found
    out, err = capsys.readouterr()
    assert f"start: {problems[0]}" in out and f"granmpc: warning: {problems[0]}" in err
    assert "Traceback" not in err


def test_a_start_inside_the_building_has_no_plan_and_the_run_says_how_it_went(tmp_path, capsys):
    path = _quadrotor_at(tmp_path, [6.5, 0.0, 1.0, 0.0, 0.0, 0.0])
    rep = validate(load_scenario(path))
    assert any("method 'granularity' makes no plan from the initial state" in p for p in rep["start_problems"])
    assert main(["run", path, "--steps", "3", "--out", str(tmp_path / "r"), "--no-animation"]) == 0
    _, err = capsys.readouterr()
    line = next(ln for ln in err.splitlines() if ln.startswith("granularity: 3 steps"))
    assert "fallback steps: 3" in line and "steps violating a true constraint: " in line, line


def test_a_good_start_passes_every_check(capsys):
    assert validate(load_scenario("planar_quadrotor"))["start_problems"] == []
    assert main(["validate", "planar_quadrotor"]) == 0
    assert "start: inside X, outside every obstacle, every method plans" in capsys.readouterr().out


@pytest.mark.parametrize("noise", ['"derived"', "[[0.01, 0.0], [0.0, 0.01]]"])
def test_a_detailed_model_without_its_gain_is_named_in_one_line(tmp_path, capsys, noise):
    text = scenario_path("planar_quadrotor").read_text()
    text = re.sub(r'\ngain = "lqr" .*\n', "\n", text, count=1)
    text = text.replace('noise_cov = "derived"', f"noise_cov = {noise}")
    p = tmp_path / "nogain.toml"
    p.write_text(text)
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "'models.quad.gain': Phi = A - B K has spectral radius 1 >= 1 without a gain" in err, err


def test_a_coarse_model_without_a_gain_runs_and_a_too_large_disturbance_is_named(tmp_path, capsys):
    """A coarse model needs no gain (its covariance is propagated over a finite horizon), with its noise derived or
    given; a disturbance too large for the constraints is one line naming the file and the method."""
    text = scenario_path("planar_quadrotor").read_text()
    no_gain = text.replace('noise_cov = "derived"      # from the quadrotor\'s disturbance through the projection\n'
                           'gain = "lqr"\n', 'noise_cov = "derived"\n')
    assert no_gain != text
    given = no_gain.replace('noise_cov = "derived"', "noise_cov = [[0.01, 0.0], [0.0, 0.01]]")
    for name, body in (("derived.toml", no_gain), ("given.toml", given)):
        p = tmp_path / name
        p.write_text(body)
        assert main(["validate", str(p)]) == 0, capsys.readouterr().err
        capsys.readouterr()
    big = text.replace("half_widths = [0.0, 0.5, 0.0, 0.5, 0.0, 0.0]", "half_widths = [0.0, 50.0, 0.0, 50.0, 0.0, 0.0]")
    p = tmp_path / "big.toml"
    p.write_text(big)
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(p) in err and "method 'granularity': disturbance too large for the" in err, err
