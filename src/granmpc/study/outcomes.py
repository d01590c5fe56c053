"""What a run of any scenario achieved: the target, the true constraints, the inputs, the failed steps, the cost.

:func:`outcome` is computed once per run (:func:`outcomes`) and handed to every consumer (a sweep's dataset and
summary, the figures).  Nothing here assumes a particular system: the true constraints are the measured model's
state set and the obstacles' true geometry, the target is the scenario's target region.  A study that asks more of
a run (the paper's: did the robot overtake the obstacle, did it stop before the box) adds its own keys on top
(:func:`granmpc.study.reproduction.outcomes.outcome`).
"""

from __future__ import annotations

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle
from ..sides import side_label
from ..simulate import true_violations

__all__ = ["outcome", "outcomes", "moving_obstacle", "violations", "measured_model", "first_box",
           "input_violations", "padded_cost"]


def moving_obstacle(scenario) -> EllipseObstacle | None:
    """The first moving ellipse of the scenario."""
    for ob in scenario.obstacles:
        if isinstance(ob, EllipseObstacle) and np.any(ob.velocity != 0):
            return ob
    return None


def first_box(scenario) -> BoxObstacle | None:
    """The first box obstacle of the scenario."""
    return next((o for o in scenario.obstacles if isinstance(o, BoxObstacle)), None)


def measured_model(scenario, method: str | None = None):
    """The model whose state is measured: the first segment's of ``method`` (default: the first method)."""
    name = method if method in scenario.methods else next(iter(scenario.methods))
    return scenario.models[scenario.methods[name][0]["model"]]


def violations(states: np.ndarray, scenario, method: str | None = None) -> dict[str, np.ndarray]:
    """:func:`~granmpc.simulate.true_violations` of the scenario's true constraints."""
    model = measured_model(scenario, method)
    return true_violations(states, model, scenario.obstacles, scenario.sets[model.name][0])


def padded_cost(run, scenario) -> np.ndarray:
    """Stage costs over the full step limit; after stopping at the target, ``l(x_T, 0)`` per step."""
    T = run.steps
    limit = int(scenario.max_steps)
    padded = np.full(max(limit, T), np.nan)
    padded[:T] = run.stage_cost
    if T < limit and run.method in scenario.methods:
        cost = scenario.costs[measured_model(scenario, run.method).name]
        e = run.states[-1] - cost.reference
        padded[T:] = float(e @ cost.Q @ e)
    return padded


def input_violations(run, scenario) -> int:
    """Steps whose applied input lies outside the measured model's input set ``U`` (beyond 1e-9)."""
    name = measured_model(scenario, run.method).name
    U = scenario.sets[name][1]
    if U is None or run.steps == 0:
        return 0
    return int(np.sum(~np.asarray(U.contains(run.inputs, tol=1e-9))))


def outcome(run, scenario) -> dict:
    """Outcome of one run of any scenario.

    * ``reached_target``: the run stopped in the target region (``target_radius`` around the target);
    * ``passed``: it reached the target and violated no true constraint;
    * ``collision``: the real system violated a true constraint at some step: an obstacle's true geometry or the
      position bounds; ``collision_with`` names them; ``other_state_violation``: another state bound;
    * ``input_violations``: steps whose applied input lies outside ``U`` (the actuator limits);
    * ``obstacle_side``: the faces of the first moving obstacle the real trajectory passed, in order
      (:func:`granmpc.sides.side_label`);
    * ``infeasible_steps``, ``fallback_steps``, ``relaxed_steps``, ``steps``: the run's counters;
    * ``padded_cost``: stage costs over the full step limit; a run that stopped at the target rests there,
      contributing ``l(x_T, 0)`` per remaining step.
    """
    p = run.positions()
    ob = moving_obstacle(scenario)
    viol = violations(run.states, scenario, run.method)
    hit = sorted(name for name, v in viol.items() if name != "other state bounds" and np.any(v > 0))
    return {
        "reached_target": bool(run.reached_target), "passed": bool(run.reached_target and not hit),
        "collision": bool(hit), "collision_with": hit,
        "input_violations": input_violations(run, scenario),
        "other_state_violation": bool(np.any(viol["other state bounds"] > 0)), "final_position": p[-1].tolist(),
        "obstacle_side": side_label(ob, p, np.arange(len(p))) if ob is not None else "",
        "infeasible_steps": run.infeasible_steps, "fallback_steps": run.fallback_steps,
        "relaxed_steps": run.relaxed_steps, "steps": run.steps,
        "padded_cost": padded_cost(run, scenario),
    }


def outcomes(runs, scenario) -> list[dict]:
    """:func:`outcome` of each run, in order (compute once, pass on)."""
    return [outcome(r, scenario) for r in runs]
