"""An independent check of the hand-over's promise on the robot under the paper's published tightening.

If plan k met its hand-over rows, the shifted plan — the robust segment's states and inputs one step on, ended by
the detailed extension the plan handed over — meets every robust row at k + 1 for every d in D.  The rows here are
written from the scenario's published numbers and the model's matrices, not read from the QP: the robust ellipse
(the obstacle's semi-axes + the study's margin, moving with the obstacle), the published robust box,
``|v| <= velocity_max``, ``p_y`` in ``py_bounds``, ``|a| <= input_max``, the dynamics, and the initial set
``x_{k+1} - x̄'_0 ∈ Z`` (Z's H-representation) at every vertex of D.  Without a hand-over, :func:`best_extension`
asks whether any extension on a grid of the tightened input set would have met them (a plan that strands the
next robust segment has none).  Used by ``tests/test_handover.py`` and ``benchmarks/handover.py``.
"""

from __future__ import annotations

import itertools

import numpy as np

from .config import DEFAULT_ELLIPSE_MARGIN

__all__ = ["robust_violation", "shifted_violation", "best_extension"]


def robust_violation(scenario, states: np.ndarray, inputs: np.ndarray, t0: int,
                     ellipse_margin: float = DEFAULT_ELLIPSE_MARGIN) -> np.ndarray:
    """Largest violation of the robust rows by nominal trajectories (``(..., Ns + 1, 4)`` states and ``(..., Ns, 2)``
    inputs, the first state at absolute step ``t0``); one number per trajectory (<= 0: every row holds)."""
    det, P = scenario.models["detailed"], scenario.paper
    ell, box = scenario.obstacles
    parts = [np.abs(states[..., 1:, :] - states[..., :-1, :] @ det.A.T - inputs @ det.B.T).max(axis=(-1, -2)),
             (np.abs(states[..., [1, 3]]) - P["velocity_max"]).max(axis=(-1, -2)),
             (P["py_bounds"][0] - states[..., 2]).max(axis=-1),
             (states[..., 2] - P["py_bounds"][1]).max(axis=-1),
             (np.abs(inputs) - P["input_max"]).max(axis=(-1, -2))]
    t = t0 + np.arange(states.shape[-2])
    pos = states[..., [0, 2]]
    centre = np.asarray(ell.center) + (t * ell.dt)[:, None] * np.asarray(ell.velocity)
    axes = np.asarray(ell.semi_axes) + ellipse_margin
    radius = np.sqrt((((pos - centre) / axes) ** 2).sum(axis=-1))
    parts.append(((1.0 - radius) * axes.min()).max(axis=-1))  # how far inside the robust ellipse (a lower bound)
    lo, hi = np.array(P["box"][0], dtype=float), np.array(P["box"][1], dtype=float)
    parts.append(np.minimum(pos - lo, hi - pos).min(axis=-1).max(axis=-1))  # > 0: inside the published box
    return np.max(np.stack(np.broadcast_arrays(*parts)), axis=0)


def shifted_violation(scenario, Z, x: np.ndarray, u: np.ndarray, plan, k: int) -> float:
    """The shifted plan's largest violation at ``k + 1`` (ended by the extension ``plan`` handed over), over every
    vertex of D; ``Z``: the tube set (anything with ``to_polytope()``)."""
    det = scenario.models["detailed"]
    robust = plan[0]
    states = np.vstack([robust.states[1:], robust.handover_state])
    inputs = np.vstack([robust.inputs[1:], robust.handover_input])
    H = Z.to_polytope()
    worst = float(robust_violation(scenario, states, inputs, k + 1))
    for signs in itertools.product((-1.0, 1.0), repeat=det.nx):
        e = det.A @ x + det.B @ u + np.array(signs) * det.disturbance.upper - states[0]
        worst = max(worst, float((H.H @ e - H.h).max()))
    return worst


def best_extension(scenario, plan, k: int, grid: int = 41) -> float:
    """The least violation at ``k + 1`` over the plan's extensions with inputs on a ``grid x grid`` lattice of the
    tightened input set (> 0: none meets every robust row; a plan without a hand-over)."""
    det, umax = scenario.models["detailed"], scenario.paper["input_max"]
    robust = plan[0]
    a = np.array(list(itertools.product(np.linspace(-umax, umax, grid), repeat=det.nu)))
    ext = robust.states[-1] @ det.A.T + a @ det.B.T
    n = a.shape[0]
    states = np.concatenate([np.broadcast_to(robust.states[1:], (n, *robust.states[1:].shape)), ext[:, None]], axis=1)
    inputs = np.concatenate([np.broadcast_to(robust.inputs[1:], (n, *robust.inputs[1:].shape)), a[:, None]], axis=1)
    return float(robust_violation(scenario, states, inputs, k + 1).min())
