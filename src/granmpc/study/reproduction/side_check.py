"""Is the controller's plan the global optimum?  Its cost against the reference NLP started from many guesses.

At recorded closed-loop states of the paper's robot, the controller's plan (from its own closed loop,
with its own history) is compared with the best of IPOPT runs of the independent reference NLP
(:class:`~granmpc.solvers.reference.ReferenceNLP`, the same eq. (21)) started from guesses
that pass the moving obstacle above, below, stay behind it, and from random ones.  A plan is
*globally good* when its cost is at most the best IPOPT cost times ``1 + tolerance``.

``python -m granmpc.study.reproduction.side_check`` prints the table for the side choice on and off (needs the
``nlp`` extra).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import numpy as np

from ...horizon import SegmentPlan
from .paper import study_controller, study_tightening

__all__ = ["GUESSES", "guesses", "recorded_states", "check_states", "StateCheck", "FreshCheck", "fresh_states",
           "check_fresh", "FRESH_SEEDS", "FRESH_STEPS"]

#: the multi-start guesses of the reference NLP
GUESSES = ("above", "below", "behind", "random 1", "random 2")
SPEED = 2.0  #: m/s of the guessed paths towards the target
CLEARANCE = 1.3  #: distance of the guessed paths from the moving obstacle's centre (its semi-axes are 1)


def _paths(scenario, x0: np.ndarray, k: int, N: int, rng) -> dict[str, np.ndarray]:
    """(N + 1, 2) guessed position paths by name."""
    dt = scenario.dt
    ell = next(o for o in scenario.obstacles if hasattr(o, "centers"))
    m = ell.centers(k + np.arange(N + 1))
    p0, target = x0[[0, 2]], np.asarray(scenario.target, dtype=float)
    t = np.arange(N + 1) * dt
    dist = np.linalg.norm(target - p0)
    frac = np.minimum(1.0, SPEED * t / max(dist, 1e-9))[:, None]
    straight = p0 + frac * (target - p0)
    near = np.abs(straight[:, 0] - m[:, 0]) < 2.0
    above, below, behind = straight.copy(), straight.copy(), straight.copy()
    above[near, 1] = np.maximum(above[near, 1], m[near, 1] + 1.25)
    below[near, 1] = np.minimum(below[near, 1], m[near, 1] - 1.25)
    behind[:, 0] = np.minimum(behind[:, 0], m[:, 0] - CLEARANCE)
    out = {"above": above, "below": below, "behind": behind}
    for name in GUESSES[3:]:
        walk = straight + np.cumsum(rng.normal(0, 0.3, (N + 1, 2)), axis=0) * [0.3, 1.0]
        out[name] = walk
    return out


def _plan(horizon, path: np.ndarray, k: int) -> list[SegmentPlan]:
    """A plan for ``horizon`` that follows the position path (velocities and inputs by differences)."""
    dt = 0.2
    vel = np.vstack([np.diff(path, axis=0) / dt, np.zeros((1, 2))])
    acc = np.vstack([np.diff(vel, axis=0) / dt, np.zeros((1, 2))])
    out = []
    for s, k0 in zip(horizon.segments, horizon.starts):
        idx = np.arange(k0, k0 + s.steps + 1)
        names = s.model.state_names
        cols = {"px": path[idx, 0], "py": path[idx, 1], "vx": vel[idx, 0], "vy": vel[idx, 1]}
        X = np.column_stack([cols[n] for n in names])
        U = vel[idx[:-1]] if s.model.input_names[0].startswith("v") else acc[idx[:-1]]
        out.append(SegmentPlan(s.kind, s.model.name, k + idx, X, U))
    return out


def guesses(scenario, horizon, x0: np.ndarray, k: int, seed: int = 0) -> dict[str, list[SegmentPlan]]:
    """The multi-start plans of :data:`GUESSES` at the state ``x0`` and step ``k``."""
    rng = np.random.default_rng([seed, k])
    return {name: _plan(horizon, p, k) for name, p in _paths(scenario, x0, k, horizon.length, rng).items()}


def recorded_states(scenario, method: str, seed: int, side_choice: bool, every: int = 2, **options):
    """``(k, x, info)`` every ``every`` steps of a closed loop of the study's controller (``d`` uniform on
    ``D``, seeded), until the target is reached."""
    ctrl = study_controller(scenario, method, "paper", side_choice=side_choice, **options)
    model = ctrl.model
    D = model.disturbance
    rng = np.random.default_rng(seed)
    stop = scenario.stop_at_target(model)
    x, out = scenario.initial_state.copy(), []
    for k in range(scenario.max_steps):
        u, info = ctrl.step(x, k)
        if k % every == 0 and info.feasible:
            out.append((k, x.copy(), info))
        x = model.A @ x + model.B @ u + rng.uniform(D.lower, D.upper)
        if stop(x, k + 1):
            break
    return out


@dataclass
class StateCheck:
    method: str
    side_choice: bool
    k: int
    cost: float  #: the controller's plan cost
    best: float  #: the best IPOPT cost over the guesses (nan: none converged)
    best_guess: str
    sides: str  #: the controller's sides
    converged: int  #: IPOPT runs that converged

    @property
    def ratio(self) -> float:
        return self.cost / self.best


def check_states(scenario, method: str, states, side_choice: bool, seed: int = 0,
                 margin: float | None = None) -> list[StateCheck]:
    """The controller's cost at each recorded state against the best IPOPT run from :func:`guesses`
    (``margin``: the robust ellipse margin the states were recorded with; default the study's)."""
    from ...solvers.reference import ReferenceNLP

    ctrl = study_controller(scenario, method, "paper", margin, side_choice=False)
    tt = study_tightening(scenario, "paper", margin)
    robust = {j: tt for j, s in enumerate(ctrl.horizon.segments) if s.kind == "robust"}
    nlp = ReferenceNLP(ctrl.horizon, scenario.obstacles, tightening=robust)
    out = []
    for k, x, info in states:
        best, name, ok = np.inf, "", 0
        for g, plan in guesses(scenario, ctrl.horizon, x, k, seed).items():
            ref = nlp.solve(x, k, plan)
            if ref.success:
                ok += 1
                if ref.objective < best:
                    best, name = ref.objective, g
        out.append(StateCheck(method, side_choice, k, info.cost, best if ok else np.nan, name,
                              "; ".join(f"{o}: {s}" for o, s in info.sides.items()), ok))
    return out


#: the rule of the fresh-controller check: the closed loops of these seeds (the study's controller, ``d`` uniform on D),
#: at these steps (before, beside and after the moving obstacle): 9 states per run, 27 per method
FRESH_SEEDS = (3, 4, 5)
FRESH_STEPS = tuple(range(2, 29, 3))
#: a plan is feasible for the reference when every one of its exact constraints holds to this (``>= -tol``)
FRESH_CONSTRAINT_TOL = 1e-6


_NLPS: dict = {}


@dataclass
class FreshCheck:
    """A controller made fresh at a recorded state, asked for one step, against the reference's best start."""

    method: str
    seed: int
    k: int
    status: str  #: the fresh controller's status
    cost: float  #: its plan priced by the reference's objective (nan: no plan of its own)
    feasible: bool  #: its plan meets every exact constraint of the reference (FRESH_CONSTRAINT_TOL)
    best: float  #: the best reference cost over the starts (nan: none converged)
    best_guess: str
    converged: int
    start: str = ""  #: where the fresh plan came from (:attr:`~granmpc.controller.StepInfo.chosen_start`)

    @property
    def within(self) -> float:
        """``cost / best - 1`` (inf: no plan, or one the reference's constraints reject)."""
        if not (self.feasible and np.isfinite(self.cost)):
            return np.inf
        return self.cost / self.best - 1.0


def fresh_states(scenario, method: str, seed: int, steps=FRESH_STEPS, **options) -> list[tuple[int, np.ndarray]]:
    """``(k, x)`` of the study controller's closed loop (seed ``seed``) at the given steps."""
    ctrl = study_controller(scenario, method, "paper", **options)
    model, D = ctrl.model, ctrl.model.disturbance
    rng = np.random.default_rng(seed)
    x, out = scenario.initial_state.copy(), []
    for k in range(max(steps) + 1):
        if k in steps:
            out.append((k, x.copy()))
        u, _ = ctrl.step(x, k)
        x = model.A @ x + model.B @ u + rng.uniform(D.lower, D.upper)
    return out


def check_fresh(scenario, method: str, states, seed: int = 0, **options) -> list[FreshCheck]:
    """At each ``(k, x)``: a controller made there (the study's, ``options`` passed on) for one step, its plan priced
    and checked by the reference NLP (:meth:`~granmpc.solvers.reference.ReferenceNLP.objective`,
    :meth:`~granmpc.solvers.reference.ReferenceNLP.constraint_values`), against the best reference run over the
    starts of :func:`guesses` and the reference's own held start — none of them built from the controller."""
    from ...solvers.reference import ReferenceNLP

    tt = study_tightening(scenario, "paper")
    out = []
    for k, x in states:
        ctrl = study_controller(scenario, method, "paper", tightening=tt, **options)
        # one reference NLP per (scenario, method, horizon) and process: its build is the slow part
        key = (scenario.content_hash, method, tuple(s.steps for s in ctrl.horizon.segments))
        if (nlp := _NLPS.get(key)) is None:
            robust = {j: tt for j, s in enumerate(ctrl.horizon.segments) if s.kind == "robust"}
            nlp = _NLPS[key] = ReferenceNLP(ctrl.horizon, scenario.obstacles, tightening=robust)
        _, info = ctrl.step(x, k)
        planned = info.feasible
        cost = nlp.objective(info.plan) if planned else np.nan
        ok = planned and min(nlp.constraint_values(info.plan, k, x).values()) >= -FRESH_CONSTRAINT_TOL
        best, name, conv = np.inf, "", 0
        starts = {**guesses(scenario, ctrl.horizon, x, k, seed), "hold": None}
        for g, plan in starts.items():
            ref = nlp.solve(x, k, plan)
            if ref.success:
                conv += 1
                if ref.objective < best:
                    best, name = ref.objective, g
        out.append(FreshCheck(method, seed, k, str(info.status), cost, bool(ok), best if conv else np.nan, name,
                              conv, info.chosen_start))
    return out


def main(argv=None) -> None:  # pragma: no cover - a measurement script
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--every", type=int, default=2)
    ap.add_argument("--tolerance", type=float, default=1e-3)
    ap.add_argument("--solver", default=None, help="QP back-end of the controllers (default: the study's)")
    ap.add_argument("--margin", type=float, default=None, help="robust ellipse margin (default: the study's)")
    args = ap.parse_args(argv)
    opts = {} if args.solver is None else {"solver": args.solver}
    opts["ellipse_margin"] = args.margin
    from ..scenario import load_scenario

    robot = load_scenario("robot_paper")
    t0 = time.perf_counter()
    for sc in (True, False):
        rows = []
        for method in ("granularity", "single_rsmpc", "single_rmpc"):
            for seed in range(args.seeds):
                states = recorded_states(robot, method, seed, sc, args.every, **opts)
                rows += check_states(robot, method, states, sc, seed, args.margin)
        good = [r for r in rows if np.isfinite(r.best)]
        within = [r for r in good if r.cost <= r.best * (1 + args.tolerance)]
        worst = max(good, key=lambda r: r.ratio)
        print(f"side choice {'on ' if sc else 'off'}: {len(within)} of {len(good)} states within"
              f" {args.tolerance:g} of the best IPOPT cost ({100 * len(within) / len(good):.1f} %); worst"
              f" {worst.method} k = {worst.k}: {worst.cost:.2f} vs {worst.best:.2f} ({worst.best_guess})"
              f" [{time.perf_counter() - t0:.0f} s]")
        for r in good:
            if r.cost > r.best * (1 + args.tolerance):
                print(f"   {r.method:13s} k = {r.k:2d}: {r.cost:9.2f} vs {r.best:9.2f} (+{100 * (r.ratio - 1):.2f} %,"
                      f" best from {r.best_guess}); controller: {r.sides}")


if __name__ == "__main__":  # pragma: no cover
    main()
