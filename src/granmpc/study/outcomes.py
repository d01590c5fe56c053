"""What a run of the robot study achieved: passed, collisions, stopped before the box, padded cost.

:func:`outcome` is computed once per run (:func:`outcomes`) and handed to every consumer (the
summary, the similarity of the two R+SMPC methods, the margin sweep, the figures).
"""

from __future__ import annotations

import math

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle
from ..sides import side_label
from ..simulate import true_violations

__all__ = ["outcome", "outcomes", "moving_obstacle", "violations", "measured_model", "first_box", "side_words",
           "STANDING_SPEED", "BOX_APPROACH", "WAITING_STEPS"]

#: a robot slower than this (m/s) is standing
STANDING_SPEED = 0.1
#: "in front of the box": at most this far (m) left of its left edge
BOX_APPROACH = 2.0
#: a run "waits before the box" when it stands in front of it for at least this many steps
WAITING_STEPS = 5


def moving_obstacle(scenario) -> EllipseObstacle | None:
    """The first moving ellipse of the scenario (the paper's dynamic obstacle)."""
    for ob in scenario.obstacles:
        if isinstance(ob, EllipseObstacle) and np.any(ob.velocity != 0):
            return ob
    return None


def first_box(scenario) -> BoxObstacle | None:
    """The first box obstacle of the scenario (the paper's static box)."""
    return next((o for o in scenario.obstacles if isinstance(o, BoxObstacle)), None)


def measured_model(scenario, method: str | None = None):
    """The model whose state is measured: the first segment's of ``method`` (default: the first method)."""
    name = method if method in scenario.methods else next(iter(scenario.methods))
    return scenario.models[scenario.methods[name][0]["model"]]


def violations(states: np.ndarray, scenario, method: str | None = None) -> dict[str, np.ndarray]:
    """:func:`~granmpc.simulate.true_violations` of the scenario's true constraints."""
    model = measured_model(scenario, method)
    return true_violations(states, model, scenario.obstacles, scenario.sets[model.name][0])


def _padded_cost(run, scenario) -> np.ndarray:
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


def _steps_waiting(run, p: np.ndarray, box) -> int:
    """Steps spent standing within :data:`BOX_APPROACH` in front of the box."""
    if box is None:
        return 0
    names = run.state_names
    speed = (np.linalg.norm(run.states[:, [names.index("vx"), names.index("vy")]], axis=1)
             if {"vx", "vy"} <= set(names) else np.zeros(len(p)))
    return int(np.sum((speed < STANDING_SPEED) & (p[:, 0] < box.lower[0]) & (p[:, 0] > box.lower[0] - BOX_APPROACH)))


def side_words(label: str) -> str:
    """The robot's way past the moving obstacle in words, from a :func:`~granmpc.sides.side_label`."""
    faces = label.split()
    if "+py" in faces:
        return "above"
    if "-py" in faces:
        return "below"
    if faces and set(faces) <= {"-px"}:
        return "behind"
    return label or "unknown"


def outcome(run, scenario) -> dict:
    """Outcome of one run: passed, collisions, stopped before the box, failures, timing, cost.

    * ``overtook``: at the last step the robot is ahead of the moving obstacle (``p_x`` larger);
    * ``passed``: overtook and reached the target region (``target_radius`` around the target);
    * ``collision``: the real robot violated a true constraint at some step: the obstacle ellipse
      with its true semi-axes (a = b = 1), the box enlarged by the robot radius, the position
      (road) bounds; ``collision_with`` names them;
    * ``input_violations``: steps whose applied input lies outside ``U`` (the actuator limits);
    * ``stopped_before_box``: the run ended with the robot behind the obstacle and left of the box;
    * ``obstacle_side``: the faces of the moving obstacle the real trajectory passed, in order
      (:func:`granmpc.sides.side_label`: ``"-px +py +px"`` passed above, ``"-px"`` stayed behind);
    * ``padded_cost``: stage costs over the full step limit; a run that stopped at the target
      rests there, contributing ``l(x_T, 0)`` per remaining step.
    """
    p = run.positions()
    ob = moving_obstacle(scenario)
    T = run.steps
    ob_x = float(ob.centers([T])[0, 0]) if ob is not None else -math.inf
    overtook = bool(p[-1, 0] > ob_x)
    viol = violations(run.states, scenario, run.method)
    hit = sorted(name for name, v in viol.items() if name != "other state bounds" and np.any(v > 0))
    box = first_box(scenario)
    left_of_box = bool(p[-1, 0] < box.lower[0]) if box is not None else False
    return {
        "reached_target": bool(run.reached_target), "overtook": overtook,
        "passed": bool(run.reached_target and overtook), "collision": bool(hit), "collision_with": hit,
        "input_violations": input_violations(run, scenario),
        "other_state_violation": bool(np.any(viol["other state bounds"] > 0)),
        "stopped_before_box": bool(not overtook and left_of_box), "final_position": p[-1].tolist(),
        "obstacle_side": side_label(ob, p, np.arange(len(p))) if ob is not None else "",
        "steps_waiting_before_box": _steps_waiting(run, p, box),
        "infeasible_steps": run.infeasible_steps, "fallback_steps": run.fallback_steps,
        "relaxed_steps": run.relaxed_steps, "steps": T,
        "padded_cost": _padded_cost(run, scenario),
    }


def outcomes(runs, scenario) -> list[dict]:
    """:func:`outcome` of each run, in order (compute once, pass on)."""
    return [outcome(r, scenario) for r in runs]
