"""A car with lateral actuator lag overtakes a slower car on a two-lane road — granmpc's Python API only.

    python examples/vehicle_overtaking.py [--out docs/figures/vehicle_overtaking.png] [--seed 0] [--steps 75]

The detailed model (robust segment, 7 steps) has five states in road coordinates: the car's position
``s`` and speed along the road, its lateral position ``d`` and speed, and its lateral acceleration, which
follows the command with a lag tau = 0.4 s.  The coarse model (stochastic segment, 13 steps) is a point
mass with velocity inputs whose Gaussian noise is derived from the detailed model
(granmpc.derived_noise_cov).  The same system is the bundled scenario ``vehicle_overtaking``
(``granmpc run vehicle_overtaking``).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import scipy.linalg

from granmpc import (
    Box,
    Controller,
    Cost,
    EllipseObstacle,
    Formulation,
    GaussianModel,
    Horizon,
    LinearModel,
    Projection,
    Segment,
    derived_noise_cov,
    lqr_gain,
)
from granmpc.simulate import simulate

DT, TAU = 0.2, 0.4


def models() -> tuple[LinearModel, GaussianModel, Projection]:
    # continuous time: s' = vs, vs' = as, d' = vd, vd' = ad, ad' = (ad_cmd - ad) / tau; exact zero-order hold
    Ac = np.zeros((5, 5))
    Ac[0, 1] = Ac[2, 3] = Ac[3, 4] = 1.0
    Ac[4, 4] = -1.0 / TAU
    Bc = np.zeros((5, 2))
    Bc[1, 0], Bc[4, 1] = 1.0, 1.0 / TAU
    E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((2, 7))]]) * DT)
    A, B = E[:5, :5], E[:5, 5:]
    K = lqr_gain(A, B, np.diag([1.0, 1.0, 1.0, 1.0, 0.1]), np.eye(2))  # u = -K x + nu
    car = LinearModel(A, B, K, ("s", "vs", "d", "vd", "ad"), ("as", "ad_cmd"), "car",
                      disturbance=Box.symmetric([0.0, 0.1, 0.0, 0.05, 0.05]))
    Kc = lqr_gain(np.eye(2), DT * np.eye(2), np.eye(2), np.eye(2))
    point = GaussianModel(np.eye(2), DT * np.eye(2), Kc, ("s", "d"), ("vs", "vd"), "point", G=np.eye(2),
                          noise_cov=np.zeros((2, 2)))
    M = np.zeros((4, 7))
    M[0, 0] = M[1, 2] = M[2, 1] = M[3, 3] = 1.0  # (s, d, vs, vd) = Proj(x, u)
    # the coarse noise: the detailed closed loop's one-step error under D, seen through the projection
    point = dataclasses.replace(point, noise_cov=derived_noise_cov(Projection(M, car, point), point.G))
    return car, point, Projection(M, car, point)


def controller() -> Controller:
    car, point, proj = models()
    X = Box([-np.inf, 0.0, -0.6, -2.5, -3.0], [np.inf, 20.0, 4.1, 2.5, 3.0])   # road: right lane d = 0
    U = Box([-5.0, -3.0], [3.0, 3.0])
    Xi, V = proj.project_sets(X, U)
    ref = [160.0, 14.0, 0.0, 0.0, 0.0]  # far ahead, 14 m/s, back in the right lane
    horizon = Horizon([
        Segment(car, 7, "robust", Cost(np.diag([0.01, 0.05, 1.0, 0.1, 0.1]), 0.1 * np.eye(2), ref), X, U),
        Segment(point, 13, "stochastic", Cost(np.diag([0.01, 1.0]), np.diag([0.001, 0.1]), [160.0, 0.0]), Xi, V),
    ], [proj], risk=0.9)
    slow = EllipseObstacle([18.0, 0.0], [4.5, 1.8], velocity=[6.0, 0.0], dt=DT, name="slow car",
                           coordinates=("s", "d"))
    # the exact tube of the coupled 5-state model has 532 generators; the certified invariant Z' has 53
    return Controller(horizon, [slow], formulation=Formulation(tube_set="reduced"))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="vehicle_overtaking.png")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=75, help="step limit (the run stops at the target)")
    args = ap.parse_args(argv)
    ctrl = controller()
    x0 = np.array([0.0, 10.0, 0.0, 0.0, 0.0])
    loop = simulate(ctrl, x0, args.steps, seed=args.seed, stop=lambda x, k: np.hypot(x[0] - 110.0, x[2]) < 3.0)
    p = loop.states[:, [0, 2]]
    slow = ctrl.obstacles[0]
    ahead = p[-1, 0] > slow.centers([loop.steps])[0, 0]
    noise = np.diag(ctrl.horizon.segments[1].model.noise_cov)
    print(f"{loop.steps} steps, overtook: {ahead}, fallback steps: {loop.fallback_steps},"
          f" median step {1e3 * np.median(loop.solve_time):.2f} ms, derived coarse noise (diagonal) {noise}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, ax = plt.subplots(figsize=(10, 3.2))
    for k in range(0, loop.steps + 1, 5):
        c = slow.centers([k])[0]
        shade = 0.08 + 0.5 * k / max(loop.steps, 1)
        ax.add_patch(Ellipse(c, 2 * slow.semi_axes[0], 2 * slow.semi_axes[1], color="tab:blue", alpha=shade))
        ax.plot(*p[k], "o", color="tab:orange", ms=4)
        ax.annotate(f"k={k}", p[k], textcoords="offset points", xytext=(0, 6), fontsize=7, ha="center")
    ax.plot(*p.T, color="tab:orange", lw=2, label="overtaking car (real path)")
    for y in (-0.6, 4.1):
        ax.axhline(y, color="k", lw=1.5)
    ax.axhline(1.75, color="k", lw=0.8, ls="--")
    ax.set_xlabel("s: along the road [m]")
    ax.set_ylabel("d: across [m] (scale ≠ s)")
    ax.set_title("granularity R+SMPC: overtaking a slower car (every 5th step, the slow car darker later)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
