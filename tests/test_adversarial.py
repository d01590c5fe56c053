"""Adversarial closed loops: five adversaries, three methods, > 10 000 steps; the robust promises hold.

Adversaries (``granmpc.simulate.DisturbanceMode``): a vertex of D held, a random vertex per step,
bang-bang between a vertex and its opposite, the vertex that pushes towards the nearest true
constraint, and the vertex that pushes the tube error out of Z; from the scenario's start and from
random starts whose first QP is feasible.

The main set runs the controllers with a single start (no side choice, about nine times faster per
step); the side choice only picks among plans that satisfy the same rows, and a smaller set with
the side choice on checks the states it leads to.
"""

from collections import Counter

import numpy as np
import pytest

from granmpc.simulate import DisturbanceMode, simulate, true_violations
from granmpc.study.reproduction.paper import feasible_starts, study_controller

ADVERSARIES = [m for m in DisturbanceMode if m is not DisturbanceMode.UNIFORM]
METHODS = ("granularity", "single_rsmpc", "single_rmpc")
STARTS = 18  #: the scenario's start and 17 random ones per (method, adversary)
SIDE_CHOICE_STARTS = 4  #: with the side choice on: the scenario's start and 3 random ones
STEPS = 60


def _loops(robot, side_choice: bool, count: int):
    rng = np.random.default_rng(2026)
    out = []
    for method in METHODS:
        ctrl = study_controller(robot, method, "paper", solver="piqp", side_choice=side_choice)
        starts = feasible_starts(robot, ctrl, count, rng)
        for mode in ADVERSARIES:
            for seed, x0 in enumerate(starts):
                loop = simulate(ctrl, x0, STEPS, seed=seed, disturbance=mode, stop=robot.stop_at_target(ctrl.model))
                out.append((method, mode, ctrl, loop))
    return out


@pytest.fixture(scope="module", params=[False, True], ids=["single start", "side choice"])
def loops(robot, request):
    return _loops(robot, request.param, SIDE_CHOICE_STARTS if request.param else STARTS), request.param


@pytest.mark.slow
def test_no_true_constraint_input_or_tube_violation(robot, loops):
    loops, side_choice = loops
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
    assert total >= (2_000 if side_choice else 10_000)
    assert set(counts) >= {"moving obstacle", "static box", "position bounds", "other state bounds", "tube"}
    assert sum(counts.values()) == 0, dict(counts)


@pytest.mark.slow
def test_no_fallback_under_the_adversaries(loops):
    """The initial set is not backed off: an error on Z's boundary still has a nominal start (before, with the
    back-off on its rows: 485 fallback steps in 10 847 steps of these loops at margin 0.3, in 235 of 270 runs)."""
    loops, _ = loops
    fallbacks = Counter()
    for method, mode, _ctrl, loop in loops:
        fallbacks[method, str(mode)] += loop.fallback_steps
    assert sum(fallbacks.values()) == 0, dict(fallbacks)
