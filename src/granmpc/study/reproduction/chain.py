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

from ...controller import Controller
from ...errors import ValidationError
from ...horizon import Cost, Horizon, Segment
from ...models import LinearModel
from ...options import controller_keywords
from ...sets import Box

__all__ = ["chain_model", "chain_controller", "chain_start", "state_sweep", "CHAIN_STEPS", "SWEEP_CASES"]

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
    return Controller(Horizon([seg], []), **controller_keywords(options))


def chain_start(n_states: int) -> np.ndarray:
    """Every mass displaced by 1, at rest."""
    return np.r_[np.ones(n_states // 2), np.zeros(n_states // 2)]


#: the cases of the state sweep: (tube set, QP back-end)
SWEEP_CASES = (("exact", "piqp"), ("exact", "auto"), ("reduced", "piqp"), ("reduced", "auto"))


def state_sweep(states, steps: int = 20, cases=SWEEP_CASES, progress=None) -> list[dict]:
    """Median controller step of tube MPC on the chain for each state dimension and case (closed loop from
    :func:`chain_start`, uniform disturbance, seed 0); the cases of one dimension step interleaved."""
    import time

    out = []
    for n in states:
        ctrls, setup = {}, {}
        for c in cases:
            t0 = time.perf_counter()
            ctrls[c] = chain_controller(int(n), tube_set=c[0], solver=c[1], side_choice=False)
            setup[c] = time.perf_counter() - t0
        times, cost = _interleaved(int(n), ctrls, steps, progress)
        out += [_sweep_row(int(n), c, ctrl, times[c], cost[c], setup[c]) for c, ctrl in ctrls.items()]
    return out


def _interleaved(n: int, ctrls: dict, steps: int, progress) -> tuple[dict, dict]:
    """Closed loops of every case, stepped A B C A B C ...; step times and summed stage costs per case."""
    import time

    model = chain_model(n)
    xs = {c: chain_start(n) for c in ctrls}
    rng = {c: np.random.default_rng(0) for c in ctrls}
    times = {c: [] for c in ctrls}
    cost = dict.fromkeys(ctrls, 0.0)
    for k in range(steps):
        for c, ctrl in ctrls.items():
            t0 = time.perf_counter()
            u, _ = ctrl.step(xs[c], k)
            times[c].append(time.perf_counter() - t0)
            cost[c] += float(xs[c] @ xs[c] + 0.1 * u @ u)
            xs[c] = model.A @ xs[c] + model.B @ u + rng[c].uniform(-DISTURBANCE, DISTURBANCE, n)
        if progress is not None:
            progress.update(1)
    return times, cost


def _sweep_row(n: int, case, ctrl, times, cost: float, setup: float) -> dict:
    red = ctrl.tightening[0].reduced
    t = np.asarray(times)
    return {"states": n, "inputs": n // 2, "tube_set": case[0], "solver": case[1], "backend": str(ctrl.qp.backend.name),
            "median_step_s": float(np.median(t)), "p99_step_s": float(np.percentile(t, 99)), "steps": int(t.size),
            "setup_s": setup, "n_variables": int(ctrl.qp.n_variables), "n_constraints": int(ctrl.qp.n_constraints),
            "tube_generators": int(getattr(ctrl.Z, "order", 0)), "closed_loop_cost": cost,
            "reduced_terms": None if red is None else red.terms,
            "reduced_shape": None if red is None else red.shape,
            "reduced_form": None if red is None else red.form,
            "support_ratio_mean": None if red is None or red.support_ratio is None else red.support_ratio[0],
            "support_ratio_max": None if red is None or red.support_ratio is None else red.support_ratio[1]}
