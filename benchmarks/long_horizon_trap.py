"""Why a granularity closed loop makes no plan at a step (the robot at long horizons, N >= 40, by default).

    python benchmarks/long_horizon_trap.py [--N 40] [--seed 0] [--side-choice] [--solver auto] [--no-recovery]

With the recovery phase (the default) every step of these episodes makes a plan; ``--no-recovery`` shows the trap
the recovery phase removes.

Runs the bench's closed loop (episode ``seed``) until the first step without a plan of its own, then
reports from that run's data: whether that step's QP (linearised at the shifted plan, as the step does)
has a solution without each obstacle group's rows, without all rows of the robust segment, without
only the robust rows of its last step (the step the stochastic points enter next), and without all
rows of the stochastic segment; where the plan of the step before put its stochastic points; and each
obstacle's slack at those points (each row linearised at the point itself) under the chance rows of
the stochastic segment and under the robust rows at the same absolute time.  Every sentence it prints,
the conclusion included, is computed from these numbers.
"""

from __future__ import annotations

import argparse

import numpy as np

from granmpc.solvers import QPStatus, make_backend
from granmpc.study.reproduction.paper import study_controller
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


def _solvable(qp, drop: np.ndarray) -> bool:
    """Whether the current QP without the rows ``drop`` has a solution (the rows removed, not relaxed)."""
    P, q, A, lo, up = qp.matrices()
    keep = np.setdiff1d(np.arange(A.shape[0]), drop)
    b = make_backend("piqp")
    b.setup(P, q, A[keep], lo[keep], up[keep])
    return b.solve().status is QPStatus.SOLVED


def _slack(g, i: int, t: int, p: np.ndarray) -> float:
    """``c - nᵀ p`` of group ``g``'s row of step index ``i`` at absolute time ``t``, linearised at ``p`` itself (the
    point keeps the tightened obstacle iff it is >= 0; a robust margin does not depend on the step)."""
    s = int(g.steps[i])
    n, c = g.halfspaces(np.tile(p, (g.steps.size, 1)), t - s, 0.0)
    return float(c[i] - n[i] @ p)


def _rows(groups) -> np.ndarray:
    return np.concatenate([g.rows for g in groups]) if groups else np.zeros(0, int)


def _verdicts(qp) -> dict[str, bool]:
    rob = [g for g in qp.obstacle_rows if g.segment == 0]
    sto = [g for g in qp.obstacle_rows if g.segment > 0]
    out = {f"{g.source.name} ({qp.horizon.segments[g.segment].kind} segment)": _solvable(qp, g.rows)
           for g in qp.obstacle_rows}
    out["every robust row"] = _solvable(qp, _rows(rob))
    out["the robust rows of the last robust step"] = _solvable(qp, np.array([g.rows[-1] for g in rob], dtype=int))
    out["every stochastic row"] = _solvable(qp, _rows(sto))
    return out


def _conclusion(v: dict, bad: int) -> str:
    if v["every stochastic row"] and not v["every robust row"]:
        return ("the stochastic segment's own rows leave no solution: its last plan rode a gap of (almost) no width"
                " between the obstacles, which the next state and linearisation do not leave open")
    if v["the robust rows of the last robust step"] and bad:
        return ("the robust rows at the step where the stochastic points enter the robust segment exclude them: the"
                " stochastic segment planned through a gap that the robust tightening closes")
    return "neither rule alone explains it (see the verdicts above)"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--N", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--side-choice", action="store_true")
    ap.add_argument("--solver", default="auto")
    ap.add_argument("--no-recovery", action="store_true",
                    help="the recovery phase off (the iterations end at an infeasible linearisation, as before it)")
    a = ap.parse_args(argv)
    scen = load_scenario("robot_paper")
    ctrl = study_controller(scen, "granularity", "paper", steps=[7, a.N - 7], solver=a.solver,
                            recovery=not a.no_recovery,
                            side_choice=a.side_choice)
    k, x, info, last = _first_fallback(scen, ctrl, a.steps, a.seed)
    head = f"N = {a.N}, episode {a.seed}, side choice {'on' if a.side_choice else 'off'}"
    if k is None or last is None:
        print(f"{head}: " + (f"every one of {a.steps} steps made a plan" if k is None else
                             f"step {k} made no plan and there is no earlier plan to examine"))
        return
    print(f"{head}: first step without a plan k = {k} ({info.status}: {info.message})")
    qp = ctrl.qp
    k0, plan = last
    qp.set_initial_state(x)
    qp.linearise(qp.shifted_flat_positions(plan, k - k0), k)
    v = _verdicts(qp)
    print(f"its QP at the shifted plan has {'a' if _solvable(qp, np.zeros(0, int)) else 'no'} solution; without "
          + "; ".join(f"{name}: {'a solution' if ok else 'none'}" for name, ok in v.items()))
    sto = [g for g in qp.obstacle_rows if g.segment == 1]
    rob = {id(g.source): g for g in qp.obstacle_rows if g.segment == 0}
    moving = [g for g in sto if hasattr(g.source, "velocity") and np.any(g.source.velocity != 0)]
    if not moving or any(id(g.source) not in rob for g in sto):
        print("(no moving obstacle in the stochastic segment, or an obstacle only there: no slacks to compare)")
        return
    pts = qp.unflatten(qp.flat_positions(plan))[qp.obstacle_rows.index(moving[0])]
    times = k0 + moving[0].steps
    centres = moving[0].source.centers(times)
    print(f"the plan of k = {k0} puts its stochastic points (steps {int(moving[0].steps[0])}–"
          f"{int(moving[0].steps[-1])}) at p_y {pts[:, 1].min():.2f}–{pts[:, 1].max():.2f}, within"
          f" {np.abs(pts[:, 0] - centres[:, 0]).max():.2f} in p_x of the moving obstacle's centre")
    chance = np.array([[_slack(g, i, int(t), p) for g in sto] for i, (p, t) in enumerate(zip(pts, times))])
    robust = np.array([[_slack(rob[id(g.source)], rob[id(g.source)].steps.size - 1, int(t), p) for g in sto]
                       for p, t in zip(pts, times)])
    squeezed = int(np.count_nonzero(np.all(chance < qp.backoff + 1e-6, axis=1)))  # active: only the back-off left
    print(f"at {squeezed} of those {len(pts)} points the chance rows of every obstacle are active (no more than the"
          f" back-off {qp.backoff:g} left)" + (": there the plan passes between them through a gap of no width"
                                               if squeezed else ""))
    bad = int(np.count_nonzero(np.any(robust < -1e-6, axis=1)))
    names = ", ".join(f"{g.source.name} by up to {max(0.0, -robust[:, j].min()):.3f}" for j, g in enumerate(sto))
    print(f"under the robust rows {bad} of them are inadmissible ({names})")
    print("so " + _conclusion(v, bad))


if __name__ == "__main__":
    main()
