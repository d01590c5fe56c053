"""What a run of the paper's robot study achieved: the engine's outcome, and whether the robot overtook the moving
obstacle, stopped before the box or waited there.

:func:`outcome` is computed once per run (:func:`outcomes`) and handed to every consumer (the
summary, the similarity of the two R+SMPC methods, the margin sweep, the figures).
"""

from __future__ import annotations

import math

import numpy as np

from .. import outcomes as engine
from ..outcomes import first_box, measured_model, moving_obstacle, violations

__all__ = ["outcome", "outcomes", "moving_obstacle", "violations", "measured_model", "first_box", "side_words",
           "STANDING_SPEED", "BOX_APPROACH", "WAITING_STEPS"]

#: a robot slower than this (m/s) is standing
STANDING_SPEED = 0.1
#: "in front of the box": at most this far (m) left of its left edge
BOX_APPROACH = 2.0
#: a run "waits before the box" when it stands in front of it for at least this many steps
WAITING_STEPS = 5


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
    """Outcome of one run of the robot study: :func:`granmpc.study.outcomes.outcome`, and

    * ``overtook``: at the last step the robot is ahead of the moving obstacle (``p_x`` larger);
    * ``passed`` (the paper's pass): overtook and reached the target region (``target_radius`` around the target);
    * ``stopped_before_box``: the run ended with the robot behind the obstacle and left of the box;
    * ``steps_waiting_before_box``: steps spent standing in front of the box.
    """
    out = engine.outcome(run, scenario)
    p = run.positions()
    ob = moving_obstacle(scenario)
    ob_x = float(ob.centers([run.steps])[0, 0]) if ob is not None else -math.inf
    overtook = bool(p[-1, 0] > ob_x)
    box = first_box(scenario)
    left_of_box = bool(p[-1, 0] < box.lower[0]) if box is not None else False
    out.update({"overtook": overtook, "passed": bool(run.reached_target and overtook),
                "stopped_before_box": bool(not overtook and left_of_box),
                "steps_waiting_before_box": _steps_waiting(run, p, box)})
    return out


def outcomes(runs, scenario) -> list[dict]:
    """:func:`outcome` of each run, in order (compute once, pass on)."""
    return [outcome(r, scenario) for r in runs]
