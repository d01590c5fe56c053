"""The core runs without the study's dependencies; the command line names the extra it lacks."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STUDY_ONLY = ("pandas", "pyarrow", "matplotlib", "tqdm", "threadpoolctl")

_BLOCK = "import sys\nfor m in {mods!r}: sys.modules[m] = None\n"

_STEP = """
import numpy as np
from granmpc import Box, Controller, Cost, EllipseObstacle, GaussianModel, Horizon, LinearModel, Projection, Segment
dt = 0.2
A = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]])
B = np.array([[dt**2 / 2, 0], [dt, 0], [0, dt**2 / 2], [0, dt]])
K = np.array([[3.77, 4.67, 0, 0], [0, 0, 3.77, 4.67]])
detailed = LinearModel(A, B, K, ("px", "vx", "py", "vy"), ("ax", "ay"), "detailed",
                       disturbance=Box.symmetric([0, 0.1, 0, 0.1]))
coarse = GaussianModel(np.eye(2), dt * np.eye(2), np.diag([2.32, 4.14]), ("px", "py"), ("vx", "vy"),
                       "coarse", G=np.eye(2), noise_cov=0.1 * np.eye(2))
M = np.zeros((4, 6)); M[0, 0] = M[1, 2] = M[2, 1] = M[3, 3] = 1
proj = Projection(M, detailed, coarse)
X = Box([-np.inf, -3, -0.5, -3], [np.inf, 3, 2.5, 3]); U = Box([-3, -3], [3, 3])
Xi, V = proj.project_sets(X, U)
horizon = Horizon([
    Segment(detailed, 7, "robust", Cost(np.diag([1, .1, 1, .1]), .1 * np.eye(2), [19, 0, 0, 0]), X, U),
    Segment(coarse, 13, "stochastic", Cost(np.eye(2), .1 * np.eye(2), [19, 0]), Xi, V,
            input_rate=Box([-0.6, -0.6], [0.6, 0.6])),
], [proj], risk=0.8)
ctrl = Controller(horizon, [EllipseObstacle([6, 0], [1, 1], velocity=[0.6, 0], dt=dt, coordinates=("px", "py"))])
u, info = ctrl.step(np.zeros(4), k=0)
assert info.feasible, info.status
assert np.all(np.abs(u) <= 3 + 1e-9), u
loaded = sorted(m for m in {mods!r} if sys.modules.get(m) is not None)
assert not loaded, loaded
print("STEP OK", str(info.status))
"""


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_the_core_dependencies_hold_none_of_the_studys():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = {d.split(">")[0].split("=")[0].split("[")[0].strip().lower() for d in project["dependencies"]}
    assert core == {"numpy", "scipy", "osqp", "piqp", "daqp"}, core
    study = {d.split(">")[0].strip().lower() for d in project["optional-dependencies"]["study"]}
    assert set(STUDY_ONLY) <= study, study


def test_a_controller_steps_with_the_studys_modules_blocked():
    r = _python(_BLOCK.format(mods=STUDY_ONLY) + _STEP.replace("{mods!r}", repr(STUDY_ONLY)))
    assert r.returncode == 0, r.stderr
    assert "STEP OK optimal" in r.stdout, r.stdout


def test_a_command_that_needs_the_study_extra_says_what_to_install_in_one_line(tmp_path):
    code = _BLOCK.format(mods=STUDY_ONLY) + (
        "from granmpc.cli import main\n"
        f"sys.exit(main(['run', 'robot_paper', '--steps', '2', '--out', {str(tmp_path / 'out')!r}]))\n")
    r = _python(code)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert "pip install 'granmpc[study]'" in lines[0], lines[0]
