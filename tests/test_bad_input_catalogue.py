"""No traceback from any command for any input: a catalogue of bad arguments and files across every command, each
refused with exit code 2 and one line naming the offending argument, key or file, before any work; and an internal
bug is not reported as bad input."""

from __future__ import annotations

import time

import pytest

from granmpc.cli import main
from granmpc.study.scenario import scenario_path

ROBOT = scenario_path("robot_paper").read_text()


def _file(tmp_path, name: str, text: str | bytes) -> str:
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return str(p)


def _robot_with(tmp_path, old: str, new: str, name: str = "bad.toml") -> str:
    assert old in ROBOT, old
    return _file(tmp_path, name, ROBOT.replace(old, new, 1))


def _sweep(tmp_path, body: str) -> str:
    return _file(tmp_path, "bad_sweep.toml", "[sweep]\n" + body)


def _big_model(tmp_path) -> str:
    n = 400
    rows = ", ".join("[" + ", ".join("1.0" if i == j else "0.0" for j in range(n)) + "]" for i in range(n))
    return _file(tmp_path, "big.toml", f'[scenario]\ndt = 0.1\n[models.m]\nkind = "linear"\nA = [{rows}]\n'
                 '[methods.x]\nsegments = []\n')


#: (argv builder, words the one line must hold)
CASES = [
    (lambda t: [], "the following arguments are required"),
    (lambda t: ["nonsense"], "command must be one of"),
    (lambda t: ["run", "no_such_scenario"], "scenario file not found"),
    (lambda t: ["run", "--seed", "-1", "--out", str(t / "o")], "--seed must be a non-negative integer below 2^63"),
    (lambda t: ["run", "--seed", "99999999999999999999999", "--out", str(t / "o")], "--seed must be a non-negative"),
    (lambda t: ["run", "--steps", "1000000000", "--out", str(t / "o")], "--steps: 1000000000 exceeds the limit"),
    (lambda t: ["run", "--steps", "0", "--out", str(t / "o")], "--steps must be a positive integer"),
    (lambda t: ["run", "--steps", "x"], "--steps"),
    (lambda t: ["run", "--method", "nope", "--out", str(t / "o")], "unknown method 'nope'"),
    (lambda t: ["run", "--out", _file(t, "afile", "x")], "--out"),
    (lambda t: ["step", "--state", "1,2"], "--state must have 4 finite entries"),
    (lambda t: ["step", "--state", "a,b,c,d"], "--state"),
    (lambda t: ["step", "--state", "1e400,0,0,0"], "--state must have 4 finite entries"),
    (lambda t: ["step", "--k", "-1"], "--k must be a non-negative integer"),
    (lambda t: ["validate", _file(t, "n.toml", "this is = = not toml")], "not valid TOML"),
    (lambda t: ["validate", _file(t, "b.toml", bytes(range(256)))], "not valid TOML"),
    (lambda t: ["validate", _file(t, "d.toml", "a = " + "[" * 5000 + "]" * 5000)], "nested too deeply"),
    (lambda t: ["validate", _file(t, "e.toml", "a = " + "{b = " * 3000 + "1" + "}" * 3000)], "nested too deeply"),
    (lambda t: ["validate", _file(t, "f.toml", "a = " + "[" * 40 + "]" * 40)], "exceeds the limit of 16 levels"),
    (lambda t: ["validate", _robot_with(t, "[scenario]\n", "[scenario]\nbogus = 1\n")], "unknown key"),
    (lambda t: ["validate", _robot_with(t, "max_steps = ", "max_steps = 1000000000 #")], "scenario.max_steps"),
    (lambda t: ["validate", _robot_with(t, "steps = 13", "steps = 100000")], "exceeds the limit of 1000"),
    (lambda t: ["validate", _robot_with(t, "[[obstacles]]", "[[obstacles]]\n" * 0 + "\n".join(
        ['[[obstacles]]\nkind = "box"\nlower = [30.0, 0.0]\nupper = [31.0, 1.0]'] * 101) + "\n[[obstacles]]")],
     "exceeds the limit of 100 obstacles"),
    (lambda t: ["validate", _big_model(t)], "exceeds the limit of 100 states"),
    (lambda t: ["validate", "--json", "no_such_file.toml"], "scenario file not found"),
    (lambda t: ["run", _robot_with(t, "[methods.single_rmpc]", '[methods."../../evil"]'), "--out", str(t / "o")],
     "method names must be words"),
    (lambda t: ["sets", "--epsilon", "-1"], "epsilon"),
    (lambda t: ["sets", "--epsilon", "nan"], "epsilon"),
    (lambda t: ["sweep", _sweep(t, "methods = []\n")], "[sweep].methods must be a non-empty list"),
    (lambda t: ["sweep", _sweep(t, 'ellipse_margin = "x"\n')], "unknown key in [sweep]: 'ellipse_margin'"),
    (lambda t: ["sweep", _sweep(t, 'name = "../../evil"\n')], "[sweep].name must be a word"),
    (lambda t: ["sweep", _sweep(t, "runs = 1000000000\n")], "exceeds the limit of 200000 runs"),
    (lambda t: ["sweep", _sweep(t, "runs = 1\n" + "".join(
        f'[[axes]]\nname = "a{i}"\nkeys = ["scenario.risk"]\nvalues = [{", ".join(["0.8"] * 100)}]\n'
        for i in range(3)))], "exceeds the limit of 10000 grid points"),
    (lambda t: ["sweep", _sweep(t, 'runs = 1\n[[axes]]\nname = "x"\nkeys = ["scenario.nope"]\nvalues = [1]\n')],
     "axis 'x'"),
    (lambda t: ["sweep", _sweep(t, 'runs = 1\n[[axes]]\nname = "x"\nkeys = ["scenario.risk"]\nvalues = [' +
                                "[" * 3000 + "]" * 3000 + "]\n")], "nested too deeply"),
    (lambda t: ["sweep", "sweep_risk", "--jobs", "0", "--out", str(t / "o")], "--jobs must be at least 1"),
    (lambda t: ["sweep", "sweep_risk", "--scheduler", "tcp://[::1]:notaport", "--out", str(t / "o")],
     "--scheduler must be 'local' or a scheduler address"),
    (lambda t: ["sweep", "no_such_sweep"], "sweep file not found"),
    (lambda t: ["reproduce", "--runs", "1000000000", "--out", str(t / "o")], "exceeds the limit of 200000 runs"),
    (lambda t: ["reproduce", "--runs", "0", "--out", str(t / "o")], "runs (--runs) must be at least 1"),
    (lambda t: ["reproduce", "--tightening", "bogus"], "--tightening must be one of"),
    (lambda t: ["reproduce", "--ellipse-margin", "-1", "--out", str(t / "o")], "ellipse_margin"),
    (lambda t: ["reproduce", "--sweep-margins", "a,b", "--out", str(t / "o")], "--sweep-margins"),
    (lambda t: ["reproduce", "--scenario", "planar_quadrotor", "--out", str(t / "o"), "--quiet"],
     "the paper's study needs the methods"),
    (lambda t: ["reproduce", "--jobs", "0", "--out", str(t / "o")], "--jobs must be at least 1"),
    (lambda t: ["bench", "--steps", "1000000000"], "--steps: 1000000000 exceeds the limit"),
    (lambda t: ["bench", "--reference-steps", "-1"], "--reference-steps must be at least 0"),
    (lambda t: ["bench", "--episodes", "0"], "--episodes must be at least 1"),
    (lambda t: ["bench", "--horizons", "5"], "--horizons"),
    (lambda t: ["bench", "--horizons", "x"], "--horizons must be comma-separated integers"),
    (lambda t: ["bench", "--horizons", "100000"], "exceeds the limit of 1000"),
    (lambda t: ["bench", "--solvers", "nope"], "--solvers must be one of"),
    (lambda t: ["bench", "--states", "3"], "--states"),
]


@pytest.mark.parametrize("case", range(len(CASES)))
def test_bad_input_is_one_line_and_exit_code_two(tmp_path, capsys, case):
    build, words = CASES[case]
    argv = build(tmp_path)
    t0 = time.perf_counter()
    code = main(argv)
    wall = time.perf_counter() - t0
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, (argv, code, err[-2000:])
    assert len(lines) == 1 and "Traceback" not in err, (argv, err[-2000:])
    assert lines[0].startswith("granmpc: error: ") and words in lines[0], (argv, lines[0])
    assert wall < 60, (argv, wall)  # refused before any work


def test_the_catalogue_is_large():
    assert len(CASES) >= 40


def test_an_internal_bug_is_not_reported_as_bad_input(capsys, monkeypatch):
    """A bug inside the library (a KeyError where none belongs) is said to be granmpc's, with its traceback, and
    exits 1: never the one-line 'error:' that means the input was wrong."""
    import granmpc.controller as controller

    def broken(self, *a, **k):
        raise KeyError("planted bug")

    monkeypatch.setattr(controller.Controller, "step", broken)
    code = main(["step"])
    err = capsys.readouterr().err
    assert code == 1 and "granmpc: error:" not in err, err
    assert "internal error" in err and "KeyError: 'planted bug'" in err and "Traceback" in err
