"""Bad scenario files get one clear error that names the key, expected against actual (and exit 2 on the CLI)."""

import re

import pytest

from granmpc.cli import main
from granmpc.errors import ScenarioError
from granmpc.study.scenario import load_scenario, scenario_path

BASE = scenario_path("robot_paper").read_text()


def _file(tmp_path, old: str, new: str, count: int = 1):
    assert old in BASE, old
    p = tmp_path / "bad.toml"
    p.write_text(BASE.replace(old, new, count))
    return p


CASES = [
    ("dt = 0.2", "dt = nan", r"'scenario\.dt' must be a finite number of seconds in \[1e-06, 100000\]; got nan"),
    ("dt = 0.2", "dt = 1e-9", r"'scenario\.dt' must be a finite number of seconds in \[1e-06, 100000\]; got 1e-09"),
    ("dt = 0.2", "dt = 1e6", r"'scenario\.dt' must be .* got 1000000"),
    ("max_steps = 100 ", "max_steps = nan ", r"'scenario\.max_steps' must be a positive integer; got nan"),
    ("max_steps = 100 ", "max_steps = -5 ", r"'scenario\.max_steps' must be a positive integer; got -5"),
    ("risk = 0.8 ", 'risk = "high" ', r"'scenario\.risk' must be a probability with 0\.5 < risk < 1 .*; got 'high'"),
    ("risk = 0.8 ", "risk = 1.0 ", r"'scenario\.risk' must be a probability with 0\.5 < risk < 1 .*; got 1\.0"),
    ("initial_state = [0.0, 0.0, 0.0, 0.0]", "initial_state = [0.0, 0.0, 0.0]",
     r"'scenario\.initial_state' has 3 entries; method 'granularity' measures the 4 states of model 'detailed'"),
    ("initial_state = [0.0, 0.0, 0.0, 0.0]", "initial_state = [0.0, nan, 0.0, 0.0]",
     r"'scenario\.initial_state' must be finite; got \[0\.0, nan, 0\.0, 0\.0\]"),
    ("A = [[1.0, 0.2, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.2], [0.0, 0.0, 0.0, 1.0]]",
     "A = [[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
     r"models\.detailed: state_names has the wrong length: expected 3 \(A is 3 x 3\), got 4"),
    ("target_radius = 0.5", "target_radiu = 0.5",
     r"unknown key 'scenario\.target_radiu' \(did you mean 'target_radius'\?"),
    ("[models.coarse]\nkind", "[models.coarse]\nknd = 1\nkind",
     r"unknown key 'models\.coarse\.knd' \(did you mean 'kind'\?"),
]


@pytest.mark.parametrize("old, new, message", CASES, ids=[c[1][:24] for c in CASES])
def test_bad_file_names_the_key(tmp_path, old, new, message):
    path = _file(tmp_path, old, new)
    with pytest.raises(ScenarioError, match=message):
        load_scenario(path)


def test_cli_says_it_in_one_line(tmp_path, capsys):
    path = _file(tmp_path, "dt = 0.2", "dt = nan")
    assert main(["sets", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("granmpc: error:") and "'scenario.dt'" in err and "\n" not in err


def test_sets_refuses_an_empty_tightened_set(tmp_path, capsys):
    """Ten times the disturbance: U ⊖ (−K Z) is empty; `granmpc sets` says so and exits 2 (before: it printed
    |a_nom| <= -2.847 and an inverted interval, exit 0)."""
    path = _file(tmp_path, "disturbance = { half_widths = [0.0, 0.1, 0.0, 0.1] }",
                 "disturbance = { half_widths = [0.0, 1.0, 0.0, 1.0] }")
    assert main(["sets", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("granmpc: error:") and "\n" not in err
    assert re.search(r"tightened .*empty", err), err
