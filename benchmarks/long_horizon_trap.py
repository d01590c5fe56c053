"""Why the granularity method falls back at long horizons in the bench's episodes (the robot, N >= 40).

    python benchmarks/long_horizon_trap.py [--N 40] [--seed 0] [--side-choice] [--solver auto]

Runs the bench's closed loop (episode ``seed``) until the first step without a plan of its own, then
reports from that run's data: which obstacle rows make that step's QP infeasible (each obstacle group's
rows dropped in turn, the step's own linearisation), where the plan of the step before put its
stochastic segment's points, and each obstacle's slack at each of those points (the row linearised at the
point itself) under the chance rows of the stochastic segment and under the robust rows of the first
segment at the same absolute time.  Every sentence it prints is computed from these numbers.
"""

from __future__ import annotations

import argparse

import numpy as np

from granmpc.solvers import QPStatus, make_backend
from granmpc.study.paper import study_controller
from granmpc.study.scenario import load_scenario


def _first_fallback(scen, ctrl, steps: int, seed: int):
    det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(seed)
    ctrl.reset()
    last = None
    for k in range(steps):
        u, info = ctrl.step(x, k)
        if not info.feasible:
            return k, x, info, last
        last = (k, ctrl.solution.copy())
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return None, x, None, last


def _solvable(qp, upper) -> bool:
    P, q, A, lo, _ = qp.matrices()
    b = make_backend("piqp")
    b.setup(P, q, A, lo, upper)
    return b.solve().status is QPStatus.SOLVED


def _slack(g, i: int, t: int, p: np.ndarray) -> float:
    """``c - nᵀ p`` of group ``g``'s row of step index ``i`` at absolute time ``t``, linearised at ``p`` itself (the
    point keeps the tightened obstacle iff it is >= 0; a robust margin does not depend on the step)."""
    s = int(g.steps[i])
    n, c = g.halfspaces(np.tile(p, (g.steps.size, 1)), t - s, 0.0)
    return float(c[i] - n[i] @ p)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--side-choice", action="store_true")
    ap.add_argument("--solver", default="auto")
    a = ap.parse_args(argv)
    scen = load_scenario("robot_paper")
    ctrl = study_controller(scen, "granularity", "paper", steps=[7, a.N - 7], solver=a.solver,
                            side_choice=a.side_choice)
    k, x, info, last = _first_fallback(scen, ctrl, a.steps, a.seed)
    if k is None:
        print(f"N = {a.N}, episode {a.seed}: every one of {a.steps} steps made a plan")
        return
    print(f"N = {a.N}, episode {a.seed}, side choice {'on' if a.side_choice else 'off'}: first step without a plan"
          f" k = {k} ({info.status}: {info.message})")
    qp = ctrl.qp
    k0, plan = last
    qp.set_initial_state(x)
    qp.linearise(qp.shifted_flat_positions(plan, k - k0), k)
    _, _, _, _, upper = qp.matrices()
    verdict = []
    for g in qp.obstacle_rows:
        u = upper.copy()
        u[g.rows] = np.inf
        seg = qp.horizon.segments[g.segment].kind
        verdict.append(f"{g.source.name} ({seg} segment): {'feasible' if _solvable(qp, u) else 'still infeasible'}")
    print(f"its QP at the shifted plan is {'feasible' if _solvable(qp, upper) else 'infeasible'}; without the rows"
          " of " + "; ".join(verdict))
    robust = [(g, g.steps.size - 1) for g in qp.obstacle_rows if g.segment == 0]
    stoch = [g for g in qp.obstacle_rows if g.segment == 1]
    pts = qp.unflatten(qp.flat_positions(plan))
    moving = next(g for g in stoch if np.any(g.source.centers(0) != g.source.centers(10)))
    ys = pts[qp.obstacle_rows.index(moving)]
    centres = moving.source.centers(k0 + moving.steps)
    dx = ys[:, 0] - centres[:, 0]
    print(f"the plan of k = {k0} puts its stochastic segment's points (steps {int(moving.steps[0])}–"
          f"{int(moving.steps[-1])}) at p_y {ys[:, 1].min():.2f}–{ys[:, 1].max():.2f}, within"
          f" {np.abs(dx).max():.2f} in p_x of the moving obstacle's centre (p_y {centres[:, 1].min():.2f})")
    robust = {g.source.name: g for g in qp.obstacle_rows if g.segment == 0}
    chance = np.array([[_slack(g, i, int(t), p) for g in stoch] for i, (p, t) in enumerate(zip(ys, k0 + moving.steps))])
    rob = np.array([[_slack(robust[g.source.name], robust[g.source.name].steps.size - 1, int(t), p) for g in stoch]
                    for p, t in zip(ys, k0 + moving.steps)])
    squeezed = int(np.count_nonzero(np.all(chance < qp.backoff + 1e-6, axis=1)))  # active: the back-off left
    print(f"at {squeezed} of those {len(ys)} points the chance rows of both obstacles are active (no more than the"
          f" back-off {qp.backoff:g} left): there the plan passes between the two through a gap of no width")
    names = ", ".join(f"{g.source.name} by up to {max(0.0, -rob[:, j].min()):.3f}" for j, g in enumerate(stoch))
    bad = int(np.count_nonzero(np.any(rob < -1e-6, axis=1)))
    print(f"under the robust rows (the first segment's tightening) {bad} of them are inadmissible ({names})")
    if bad:
        print("so the stochastic segment plans through a gap that the robust tightening closes: as these points enter"
              " the robust segment (one step per control step) the QP loses its solution and the loop falls back")

if __name__ == "__main__":
    main()
