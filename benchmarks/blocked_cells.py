"""Why granularity R+SMPC does not pass in a cell of the long-segment grid: the noise, the method or the controller?

    python benchmarks/blocked_cells.py [--cells 13:0.95,33:0.9,33:0.95,73:0.95] [--seed 0] [--every 4]
                                       [--reference-loop]

For each cell (stochastic segment Nl, risk p) of ``granmpc sweep long_stochastic_segment`` where granularity
R+SMPC with the paper's coarse noise 0.1 I does not pass, three counterfactuals of one seeded run, each computed
here from its own closed loop:

* **the noise swapped**: the same cell with the coarse noise derived from the detailed model;
* **single-model R+SMPC** at the same Ns, Nl and p;
* **the reference NLP** at the blocked loop's states (every ``--every`` steps while it waits): IPOPT on the same
  OCP from six starts (above, below, behind, two random walks, the held state), none from the controller.  If a
  start finds a plan cheaper than the controller's by more than 1 %, the controller missed a better local optimum;
  if none does, the OCP itself keeps the plan behind the obstacle;
* with ``--reference-loop`` also **the reference NLP in the loop**: the same seeded closed loop with, at every step,
  the best of those six IPOPT starts and the shifted previous reference plan applied (``u = -K x0 + nu0``), and
  whether it passes.

Every sentence it prints is computed from these numbers.
"""

from __future__ import annotations

import argparse

import numpy as np

from granmpc.solvers.reference import ReferenceNLP
from granmpc.study.reproduction.outcomes import outcome
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.reproduction.side_check import guesses
from granmpc.study.results import simulate_run
from granmpc.study.scenario import load_scenario

PAPER_NOISE = [[0.1, 0.0], [0.0, 0.1]]


def _scenario(robot, Nl: int, p: float, noise):
    return robot.with_overrides([("scenario.risk", p), ("methods.granularity.segments.1.steps", Nl),
                                 ("methods.single_rsmpc.segments.1.steps", Nl), ("models.coarse.noise_cov", noise)])


def _run(scen, method: str, seed: int):
    run = simulate_run(scen, study_controller(scen, method, "paper"), method=method, seed=seed)
    out = outcome(run, scen)
    return run, out


def _reference_check(scen, run, every: int) -> tuple[int, int, float]:
    """At the loop's states every ``every`` steps: the controller's plan against the best reference start; returns
    (states checked, states where a start is cheaper by > 1 %, the largest relative saving found)."""
    ctrl = study_controller(scen, "granularity", "paper")
    tt = study_tightening(scen, "paper")
    robust = {j: tt for j, s in enumerate(ctrl.horizon.segments) if s.kind == "robust"}
    nlp = ReferenceNLP(ctrl.horizon, scen.obstacles, tightening=robust)
    checked = better = 0
    largest, where = 0.0, []
    for k in range(0, run.steps, every):
        x = run.states[k]
        ctrl.reset()
        _, info = ctrl.step(x, k)
        if not info.feasible:
            continue
        ours = nlp.objective(info.plan)
        starts = {**guesses(scen, ctrl.horizon, x, k), "hold": None}
        runs = {name: nlp.solve(x, k, g) for name, g in starts.items()}
        best, name = min(((r.objective, n) for n, r in runs.items() if r.success), default=(np.inf, ""))
        checked += 1
        saving = (ours - best) / ours
        largest = max(largest, saving)
        if saving > 0.01:
            better += 1
            where.append(f"k = {k}: {ours:.1f} vs {best:.1f} from '{name}' (controller {info.sides})")
    return checked, better, largest, where


def _reference_loop(scen, seed: int) -> dict:
    """The closed loop with the reference NLP as the controller (best of its starts and its shifted last plan)."""
    ctrl = study_controller(scen, "granularity", "paper")
    tt = study_tightening(scen, "paper")
    robust = {j: tt for j, s in enumerate(ctrl.horizon.segments) if s.kind == "robust"}
    nlp = ReferenceNLP(ctrl.horizon, scen.obstacles, tightening=robust)
    det, K = ctrl.model, ctrl.model.gain
    rng, stop = np.random.default_rng(seed), scen.stop_at_target(det)
    x, last, states, inputs, failed = scen.initial_state.copy(), None, [scen.initial_state.copy()], [], 0
    for k in range(scen.max_steps):
        starts = [*guesses(scen, ctrl.horizon, x, k).values(), None] + ([last] if last is not None else [])
        runs = [r for r in (nlp.solve(x, k, g) for g in starts) if r.success]
        if runs:
            last = min(runs, key=lambda r: r.objective)
            u = -K @ x + last.plan[0].inputs[0]
        else:  # no start converged: the shifted tail of the last plan (as the controller's fallback)
            failed += 1
            u = -K @ x + (last.plan[0].inputs[min(1, len(last.plan[0].inputs) - 1)] if last else np.zeros(det.nu))
        inputs.append(u)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        states.append(x)
        if stop(x, k + 1):
            break
    S, U = np.array(states), np.array(inputs)
    p = S[:, det.state_index(("px", "py"))]
    moving = next(o for o in scen.obstacles if hasattr(o, "centers"))
    overtook = bool(p[-1, 0] > float(moving.centers([len(U)])[0, 0]))
    return {"steps": len(U), "reached": bool(stop(x, len(U))), "overtook": overtook, "failed": failed}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", default="13:0.95,33:0.9,33:0.95,73:0.95")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--every", type=int, default=4)
    ap.add_argument("--reference-loop", action="store_true", help="also run the reference NLP as the controller")
    a = ap.parse_args()
    robot = load_scenario("robot_paper")
    for cell in a.cells.split(","):
        Nl, p = int(cell.split(":")[0]), float(cell.split(":")[1])
        blocked = _scenario(robot, Nl, p, PAPER_NOISE)
        run, out = _run(blocked, "granularity", a.seed)
        _, derived = _run(_scenario(robot, Nl, p, "derived"), "granularity", a.seed)
        _, single = _run(blocked, "single_rsmpc", a.seed)
        checked, better, largest, where = _reference_check(blocked, run, a.every)
        print(f"Nl = {Nl}, p = {p}: granularity (noise 0.1 I) passed {out['passed']}, fallback steps"
              f" {out['fallback_steps']}, relaxed {out['relaxed_steps']}; with the derived noise passed"
              f" {derived['passed']}; single-model R+SMPC passed {single['passed']}; the reference from six starts at"
              f" {checked} of its states: cheaper by more than 1 % at {better} (largest saving {100 * largest:.2f} %)"
              f" -> " + ("the controller missed a better plan" if better else
                        "no start of the reference is cheaper: the OCP with the paper's noise blocks the pass"))
        for w in where:
            print("   " + w)
        if a.reference_loop:
            r = _reference_loop(blocked, a.seed)
            print(f"   the reference NLP in the loop: {r['steps']} steps, reached the target {r['reached']}, ahead of"
                  f" the moving obstacle at the end {r['overtook']}, {r['failed']} steps where no start converged")


if __name__ == "__main__":
    main()
