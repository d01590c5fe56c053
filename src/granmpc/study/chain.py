"""A generated linear system of any size for the state-dimension sweep of ``granmpc bench --states``.

A chain of ``n / 2`` masses (double integrators, one force input each) coupled to their neighbours
by springs, discretised exactly (zero-order hold, ``dt = 0.1``):

    p_i'' = u_i + c (p_{i-1} - 2 p_i + p_{i+1}),   c = 1,   fixed ends,

with a box disturbance ``|d| <= 0.01`` on every state, ``X = {|p| <= 5, |v| <= 2}``, ``U = {|u| <= 3}``,
stage cost ``||x||² + 0.1 ||u||²``, the LQR gain of that cost, and one robust segment of 15 steps
(tube MPC, no obstacles).  The episode starts with every mass displaced by 1.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from ..controller import Controller
from ..errors import ValidationError
from ..horizon import Cost, Horizon, Segment
from ..models import LinearModel
from ..sets import Box

__all__ = ["chain_model", "chain_controller", "chain_start", "CHAIN_STEPS"]

CHAIN_STEPS = 15  #: robust prediction steps
DT = 0.1
DISTURBANCE = 0.01


def chain_model(n_states: int) -> LinearModel:
    """The ``n_states``-state spring-mass chain (``n_states`` even, >= 2) with its LQR gain."""
    if n_states < 2 or n_states % 2:
        raise ValidationError(f"--states: each entry must be an even number >= 2; got {n_states}")
    m = n_states // 2
    L = -2 * np.eye(m) + np.eye(m, k=1) + np.eye(m, k=-1)
    Ac = np.block([[np.zeros((m, m)), np.eye(m)], [L, np.zeros((m, m))]])
    Bc = np.vstack([np.zeros((m, m)), np.eye(m)])
    E = sla.expm(np.block([[Ac, Bc], [np.zeros((m, n_states + m))]]) * DT)
    A, B = E[:n_states, :n_states], E[:n_states, n_states:]
    Q, R = np.eye(n_states), 0.1 * np.eye(m)
    S = sla.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
    names = tuple(f"p{i}" for i in range(m)) + tuple(f"v{i}" for i in range(m))
    return LinearModel(A, B, K, names, tuple(f"u{i}" for i in range(m)), "chain",
                       disturbance=Box.symmetric(np.full(n_states, DISTURBANCE)))


def chain_controller(n_states: int, **options) -> Controller:
    """Tube MPC on the chain (one robust segment of :data:`CHAIN_STEPS` steps); ``options`` go to the controller."""
    model = chain_model(n_states)
    m = n_states // 2
    X = Box(np.r_[np.full(m, -5.0), np.full(m, -2.0)], np.r_[np.full(m, 5.0), np.full(m, 2.0)])
    U = Box.symmetric(np.full(m, 3.0))
    seg = Segment(model, CHAIN_STEPS, "robust", Cost(np.eye(n_states), 0.1 * np.eye(m)), X, U)
    return Controller(Horizon([seg], []), **options)


def chain_start(n_states: int) -> np.ndarray:
    """Every mass displaced by 1, at rest."""
    return np.r_[np.ones(n_states // 2), np.zeros(n_states // 2)]
