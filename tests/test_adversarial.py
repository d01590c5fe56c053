"""Adversarial closed loops: five adversaries, three methods, > 10 000 steps; the robust promises hold.

Adversaries (``granmpc.simulate.DisturbanceMode``): a vertex of D held, a random vertex per step,
bang-bang between a vertex and its opposite, the vertex that pushes towards the nearest true
constraint, and the vertex that pushes the tube error out of Z; from the scenario's start and from
random starts whose first QP is feasible.
"""

from collections import Counter

import numpy as np
import pytest

from granmpc.simulate import DisturbanceMode, simulate, true_violations
from granmpc.study.paper import study_controller

ADVERSARIES = [m for m in DisturbanceMode if m is not DisturbanceMode.UNIFORM]
METHODS = ("granularity", "single_rsmpc", "single_rmpc")
STARTS = 18  #: the scenario's start and 17 random ones per (method, adversary)
STEPS = 60


def _starts(robot, ctrl, rng):
    out = [robot.initial_state.copy()]
    while len(out) < STARTS:
        x = np.array([rng.uniform(0, 3), rng.uniform(0, 1.5), rng.uniform(-0.2, 2.2), rng.uniform(-0.5, 0.5)])
        ctrl.reset()
        if ctrl.step(x, 0)[1].feasible:
            out.append(x)
    return out


@pytest.fixture(scope="module")
def loops(robot):
    rng = np.random.default_rng(2026)
    out = []
    for method in METHODS:
        ctrl = study_controller(robot, method, "paper", solver="piqp")
        starts = _starts(robot, ctrl, rng)
        for mode in ADVERSARIES:
            for seed, x0 in enumerate(starts):
                loop = simulate(ctrl, x0, STEPS, seed=seed, disturbance=mode, stop=robot.stop_at_target(ctrl.model))
                out.append((method, mode, ctrl, loop))
    return out


@pytest.mark.slow
def test_no_true_constraint_input_or_tube_violation(robot, loops):
    total, counts = 0, Counter()
    X = robot.sets["detailed"][0]
    for _method, _mode, ctrl, loop in loops:
        total += loop.steps
        for name, v in true_violations(loop.states, ctrl.model, ctrl.obstacles, X).items():
            counts[name] += int(np.sum(v > 0))  # road, |v|, ellipse a = b = 1, box + robot radius
        counts["|u| > 3"] += int(np.sum(np.abs(loop.inputs) > 3 + 1e-9))
        Zp = ctrl.Z.to_polytope()
        for k, plan in enumerate(loop.plans):  # x_{k+1} - x_nom_1 in Z after every planned step
            if plan:
                counts["tube"] += int(np.any(Zp.H @ (loop.states[k + 1] - plan[0].states[1]) > Zp.h + 1e-9))
    assert total >= 10_000
    assert set(counts) >= {"moving obstacle", "static box", "position bounds", "other state bounds", "tube"}
    assert sum(counts.values()) == 0, dict(counts)


@pytest.mark.slow
def test_no_fallback_under_the_adversaries(loops):
    """The initial set is not backed off: an error on Z's boundary still has a nominal start (before, 485
    fallback steps in these 10 847, in 235 of the 270 runs)."""
    fallbacks = Counter()
    for method, mode, _ctrl, loop in loops:
        fallbacks[method, str(mode)] += loop.fallback_steps
    assert sum(fallbacks.values()) == 0, dict(fallbacks)
