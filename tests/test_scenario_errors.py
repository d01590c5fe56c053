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


# more mistakes a user makes, each with the part of the message that names the key (or the set it tightens)
MORE = [
    ('gain = [[3.77, 4.67, 0.0, 0.0], [0.0, 0.0, 3.77, 4.67]]',
     'gain = [[3.77, 4.67, 0.0, 0.0]]',
     'models.detailed: gain'),
    ('gain = [[3.77, 4.67, 0.0, 0.0], [0.0, 0.0, 3.77, 4.67]]',
     'gain = [[-3.77, -4.67, 0.0, 0.0], [0.0, 0.0, -3.77, -4.67]]',
     'models.detailed: gain does not stabilise'),
    ('disturbance = { half_widths = [0.0, 0.1, 0.0, 0.1] }',
     'disturbance = { half_widths = [0.0, 0.1, 0.0] }',
     'models.detailed: disturbance has dimension 3'),
    ('disturbance = { half_widths = [0.0, 0.1, 0.0, 0.1] }',
     'disturbance = { half_widths = [0.0, -0.1, 0.0, 0.1] }',
     'models.detailed: half_widths must be non-negative'),
    ('disturbance = { half_widths = [0.0, 0.1, 0.0, 0.1] }',
     'disturbance = { half_width = [0.0, 0.1, 0.0, 0.1] }',
     "'models.detailed.disturbance.half_width'"),
    ('state_lower = [-inf, -3.0, -0.5, -3.0]',
     'state_lower = [-inf, -3.0, -0.5]',
     "'models.detailed.state_lower/upper'"),
    ('state_lower = [-inf, -3.0, -0.5, -3.0]',
     'state_lower = [-inf, -3.0, 2.6, -3.0]',
     'models.detailed: Box lower bound exceeds upper bound'),
    ('Q = [[1.0, 0.0, 0.0, 0.0], [0.0, 0.1, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.1]]\nR = [[0.1, 0.0], [0.0, 0.1]]\nreference = [19.0',  # noqa: E501
     'Q = [[1.0]]\nR = [[0.1, 0.0], [0.0, 0.1]]\nreference = [19.0',
     "'models.detailed.Q' must be 4 x 4"),
    ('noise_cov = [[0.1, 0.0], [0.0, 0.1]]\ngain = [[2.32',
     'noise_cov = [[0.1, 0.05], [0.0, 0.1]]\ngain = [[2.32',
     'models.coarse: noise_cov must be symmetric'),
    ('noise_cov = [[0.1, 0.0], [0.0, 0.1]]\ngain = [[2.32',
     'noise_cov = [[-0.1, 0.0], [0.0, 0.1]]\ngain = [[2.32',
     'models.coarse: noise_cov must be positive semidefinite'),
    ('noise_cov = [[0.1, 0.0], [0.0, 0.1]]\ngain = [[2.32',
     'noise_cov = "guess"\ngain = [[2.32',
     '\'models.coarse.noise_cov\' must be a matrix or "derived"'),
    ('matrix = [[1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 0], [0, 0, 0, 1, 0, 0]]\n\n[[projections]]\nsource = "detailed"\ntarget = "detailed_gaussian"',  # noqa: E501
     'matrix = [[1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0], [0, 1, 0, 0, 0, 0]]\n\n[[projections]]\nsource = "detailed"\ntarget = "detailed_gaussian"',  # noqa: E501
     'projections[0]: projection matrix has the wrong number of rows'),
    ('source = "detailed"\ntarget = "coarse"',
     'source = "detailled"\ntarget = "coarse"',
     "'projections[0].source' names unknown model 'detailled'"),
    ('kind = "ellipse"',
     'kind = "circle"',
     "'obstacles[0].kind' must be one of"),
    ('semi_axes = [1.0, 1.0]',
     'semi_axes = [1.0, -1.0]',
     'obstacles[0]: semi_axes must be positive'),
    ('coordinates = ["px", "py"]\n\n[[obstacles]]',
     'coordinates = ["px", "pz"]\n\n[[obstacles]]',
     "'obstacles[0].coordinates'"),
    ('{ model = "detailed", steps = 20, kind = "robust" }',
     '{ model = "detaild", steps = 20, kind = "robust" }',
     "'methods.single_rmpc.segments[0].model' names unknown model 'detaild'"),
    ('{ model = "detailed", steps = 20, kind = "robust" }',
     '{ model = "detailed", steps = 20, kind = "robst" }',
     "'methods.single_rmpc.segments[0].kind' must be"),
    ('{ model = "detailed", steps = 20, kind = "robust" }',
     '{ model = "detailed", steps = 0, kind = "robust" }',
     "'methods.single_rmpc.segments[0].steps' must be a positive integer"),
    ('target = [19.0, 0.0]',
     'target = [19.0]',
     "'scenario.target' has 1 entries"),
    ('epsilon = 1e-4',
     'epsilon = -1e-4',
     "'tightening.epsilon' must be a positive number"),
    ('robust_obstacles = "support"',
     'robust_obstacles = "enlargee"',
     "'tightening.robust_obstacles' must be one of"),
    ('project_constraints_from = "detailed"',
     'project_constraints_from = "nowhere"',
     "'models.coarse.project_constraints_from' = 'nowhere'"),
    ('[scenario]',
     '[scenario',
     'not valid TOML'),
    ('{ model = "detailed", steps = 20, kind = "robust" }',
     '{ model = "detailed", steps = 20, kind = "robust", risk = 1.5 }',
     "'methods.single_rmpc.segments[0].risk'"),
    ('{ model = "detailed", steps = 20, kind = "robust" }',
     '{ model = "coarse", steps = 20, kind = "robust" }',
     'a robust segment needs a model of kind "linear"'),
    ('state_names = ["px", "vx", "py", "vy"]\ninput_names = ["ax", "ay"]\nA = [[1.0, 0.2',
     'state_names = ["px", "vx", "px", "vy"]\ninput_names = ["ax", "ay"]\nA = [[1.0, 0.2',
     'models.detailed: state_names must be unique'),
    ('tube_set = "exact"',
     'tube_set = "smaller"',
     "'tightening.tube_set' must be one of"),
    ('dt = 0.2',
     'dt = "0.2"',
     "'scenario.dt' must be a finite number"),
    ('input_lower = [-3.0, -3.0]',
     'input_lower = [3.0, -3.0]',
     'the input row [1.0, 0.0] with bounds [3.0, 3.0]'),
    ('velocity = [0.6, 0.0]',
     'velocity = [0.6]',
     'obstacles[0]: velocity has the wrong length'),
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


@pytest.mark.parametrize("old, new, expect, regex", [(*c, True) for c in CASES] + [(*c, False) for c in MORE],
                         ids=[f"case{i}" for i in range(len(CASES) + len(MORE))])
def test_every_bad_file_is_one_line_and_exit_2_through_the_command(tmp_path, capsys, old, new, expect, regex):
    """Each case through ``main(argv)`` (in-process): exit 2, one line on stderr that names the key, no traceback."""
    path = _file(tmp_path, old, new)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("granmpc: error:") and err.count("\n") == 1 and "Traceback" not in err
    if regex:  # CASES hold regular expressions
        assert re.search(expect, err), err
    else:
        assert expect in err, err
