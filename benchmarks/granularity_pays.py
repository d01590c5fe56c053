"""Where granularity pays: granularity R+SMPC against single-model R+SMPC on detailed models of 4 to 20 states.

    python benchmarks/granularity_pays.py [--states 4,6,12,20] [--horizons 20,40,80] [--steps 40] [--solver piqp]
                                          [--single-start] [--repeats 3] [--json out.json]

The paper claims that the coarse model of the long-term predictions saves computation (granularity R+SMPC needed
73 % of single-model R+SMPC's time).  On its robot the detailed model has 4 states and the coarse one 2, so the
stochastic segment shrinks only from 4 to 2 states per step.  Here the detailed model grows: a planar robot whose
tool (the first of ``m`` masses per axis, coupled by damped springs, the force on the last mass, a first-order
actuator lag when the axis has an odd number of states) must pass the paper's moving obstacle beside its box.

* ``n`` states, ``n / 2`` per axis: ``m = n // 4`` masses per axis (at least 1) and a lag when ``n / 2`` is odd;
  4 states: the paper's double integrators; 6: with actuator lag; 12: three masses per axis; 20: five.
* Springs of stiffness 25 and damping 5 (per unit mass), actuator lag 0.3 s, the tool's speed within 1.5 (with 3 the
  heavier chains reach states beside the moving obstacle from which no robust plan exists: 13 to 18 fallback steps
  at 20 states for both methods, measured; a horizon of 7 robust steps sees too little of so slow a system).
* Robust segment: the detailed model (Ns = 7), disturbance ±0.05 on every velocity, LQR gain, the certified reduced
  tube ``Z'`` (``tube_set = "reduced"``, for both methods).
* Granularity: a 2-state point mass (the tool's position, velocity inputs) with the noise derived from the detailed
  model (``derived_noise_cov``); single-model R+SMPC: the detailed model with Gaussian noise of the disturbance's
  bounding-box variance on the velocities, identity projection.  The same back-end for both (``--solver``).

Each case's two controllers are set up once; their closed loops (the same seed) then run in turn, ``--repeats``
times each with the order alternating, and the step times of the repeats are pooled, so that a drift of the
machine's speed between the two methods' loops does not set their ratio (BLAS on one thread, as ``granmpc bench``).
Per case: median step time, QPs per step (sequential-convex iterations, side-choice starts included), time per QP,
the QP's size (variables, rows, non-zeros), fallback and relaxed steps, and whether the tool ended ahead of the
moving obstacle;
the ratio granularity / single-model per (n, N).  The closing sentence is computed from the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from granmpc import Box, BoxObstacle, Controller, Cost, EllipseObstacle, Formulation, Horizon, Iterations, Segment
from granmpc.models import GaussianModel, LinearModel, Projection, derived_noise_cov, lqr_gain
from granmpc.simulate import simulate

DT, TAU, SPRING, DAMPING, DISTURBANCE, NS, SPEED = 0.2, 0.3, 25.0, 5.0, 0.05, 7, 1.5


def axis(a: int) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Continuous ``(A, B)`` of one axis with ``a`` states: ``a // 2`` masses (the tool first), a lag if ``a`` odd."""
    m, lag = max(a // 2, 1), a % 2 == 1
    A, B = np.zeros((a, a)), np.zeros((a, 1))
    for i in range(m):
        p, v = 2 * i, 2 * i + 1
        A[p, v] = 1.0
        for j in (i - 1, i + 1):  # damped springs to the neighbours
            if 0 <= j < m:
                A[v, p] -= SPRING
                A[v, 2 * j] += SPRING
                A[v, v] -= DAMPING
                A[v, 2 * j + 1] += DAMPING
    force_on = 2 * (m - 1) + 1
    if lag:
        A[force_on, a - 1] = 1.0
        A[a - 1, a - 1] = -1.0 / TAU
        B[a - 1, 0] = 1.0 / TAU
    else:
        B[force_on, 0] = 1.0
    names = [n for i in range(m) for n in (f"p{i}", f"v{i}")] + (["f"] if lag else [])
    return A, B, names


def models(n: int):
    """The detailed model, its Gaussian copy, the point mass and the two projections."""
    if n < 4 or n % 2:
        raise SystemExit(f"--states: even numbers >= 4; got {n}")
    Aa, Ba, names = axis(n // 2)
    a = n // 2
    Ac, Bc = scipy.linalg.block_diag(Aa, Aa), scipy.linalg.block_diag(Ba, Ba)
    E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((2, n + 2))]]) * DT)
    A, B = E[:n, :n], E[:n, n:]
    state_names = tuple(f"{s}x" if s not in ("p0", "v0") else {"p0": "px", "v0": "vx"}[s] for s in names) + \
        tuple(f"{s}y" if s not in ("p0", "v0") else {"p0": "py", "v0": "vy"}[s] for s in names)
    velocity = np.array([s.startswith("v") for s in state_names])
    Q = np.diag(np.where(velocity, 0.1, 1.0))
    R = 0.1 * np.eye(2)
    K = lqr_gain(A, B, Q, R)
    half = np.where(velocity, DISTURBANCE, 0.0)
    det = LinearModel(A, B, K, state_names, ("ux", "uy"), "detailed", disturbance=Box.symmetric(half))
    G = np.eye(n)[:, velocity]
    gauss = GaussianModel(A, B, K, state_names, ("ux", "uy"), "detailed_gaussian", G=G,
                          noise_cov=np.diag(half[velocity] ** 2 / 3.0))
    Kc = lqr_gain(np.eye(2), DT * np.eye(2), np.eye(2), 0.1 * np.eye(2))
    point = GaussianModel(np.eye(2), DT * np.eye(2), Kc, ("px", "py"), ("vx", "vy"), "point", G=np.eye(2),
                          noise_cov=np.zeros((2, 2)))
    M = np.zeros((4, n + 2))
    M[0, 0] = M[1, a] = M[2, 1] = M[3, a + 1] = 1.0  # (px, py, vx, vy) of the tool
    point = dataclasses.replace(point, noise_cov=derived_noise_cov(Projection(M, det, point), point.G))
    return det, gauss, point, Projection(M, det, point), Projection(np.eye(n + 2), det, gauss), Q, R


def controller(n: int, N: int, method: str, solver: str, side_choice: bool) -> Controller:
    det, gauss, point, to_point, to_gauss, Q, R = models(n)
    a = n // 2
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    lo[[1, a + 1]], hi[[1, a + 1]] = -SPEED, SPEED  # the tool's speed
    lo[a], hi[a] = -0.5, 2.5  # the tool's p_y
    X, U = Box(lo, hi), Box.symmetric([3.0, 3.0])
    ref = np.zeros(n)
    ref[[i for i, s in enumerate(det.state_names) if s.startswith("p") and s.endswith("x")]] = 19.0
    robust = Segment(det, NS, "robust", Cost(Q, R, ref), X, U)
    if method == "granularity":
        Xi, V = to_point.project_sets(X, U)
        tail = Segment(point, N - NS, "stochastic", Cost(np.eye(2), 0.1 * np.eye(2), [19.0, 0.0]), Xi, V,
                       input_rate=Box.symmetric([0.6, 0.6]))
        proj = to_point
    else:
        tail = Segment(gauss, N - NS, "stochastic", Cost(Q, R, ref), X, U)
        proj = to_gauss
    horizon = Horizon([robust, tail], [proj], risk=0.8)
    obstacles = [EllipseObstacle([6.0, 0.0], [1.0, 1.0], velocity=[0.6, 0.0], dt=DT, name="moving obstacle",
                                 coordinates=("px", "py")),
                 BoxObstacle([11.0, 2.0], [15.0, 3.0], margin=0.5, name="static box", coordinates=("px", "py"))]
    its = Iterations() if side_choice else Iterations(side_choice=False)
    return Controller(horizon, obstacles, formulation=Formulation(tube_set="reduced"), iterations=its,
                      solver=solver)


def pair(n: int, N: int, steps: int, solver: str, side_choice: bool, repeats: int) -> dict[str, dict]:
    """Both methods at ``(n, N)``: each controller set up once, then their closed loops (the same seed) run in turn,
    ``repeats`` times each, the order alternating (A B, B A, ...), so that a drift of the machine's speed hits both;
    the step times of all repeats pooled (the loops are the same each time: the same steps, timed again)."""
    ctrls, setup = {}, {}
    for method in ("granularity", "single_rsmpc"):
        t = time.perf_counter()
        ctrls[method] = controller(n, N, method, solver, side_choice)
        setup[method] = time.perf_counter() - t
    loops: dict[str, list] = {m: [] for m in ctrls}
    for r in range(repeats):
        for method in (tuple(ctrls) if r % 2 == 0 else tuple(ctrls)[::-1]):
            loops[method].append(simulate(ctrls[method], np.zeros(n), steps, seed=0))
    return {m: _summary(n, N, m, ctrls[m], loops[m], steps, setup[m]) for m in ctrls}


def _summary(n: int, N: int, method: str, ctrl, loops: list, steps: int, setup: float) -> dict:
    loop = loops[0]
    qps = loop.scp_iterations.astype(float)
    times = np.concatenate([lp.solve_time for lp in loops])
    tool = loop.states[:, [0, n // 2]]
    ahead = bool(tool[-1, 0] > 6.0 + 0.6 * steps * DT)  # ahead of the moving obstacle's centre at the end
    return dict(states=n, N=N, method=method, median_ms=1e3 * float(np.median(times)),
                p90_ms=1e3 * float(np.percentile(times, 90)), qps_per_step=float(np.mean(qps)),
                ms_per_qp=1e3 * float(times.sum() / max(len(loops) * qps.sum(), 1.0)), variables=ctrl.qp.n_variables,
                rows=ctrl.qp.n_constraints, nnz=ctrl.qp.nnz, fallback=loop.fallback_steps,
                relaxed=loop.relaxed_steps, ahead=ahead, setup_s=setup, tube_terms=_terms(ctrl), repeats=len(loops))


def _terms(ctrl) -> int:
    Z = ctrl.qp.tightening[0].Z
    return int(getattr(Z, "order", 0) or 0)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", default="4,6,12,20")
    ap.add_argument("--horizons", default="20,40,80")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--solver", default="piqp")
    ap.add_argument("--single-start", action="store_true")
    ap.add_argument("--repeats", type=int, default=3, help="closed loops per case, the two methods' in turn")
    ap.add_argument("--json", default=None)
    ap.add_argument("--markdown", default=None, help="print the README's table from this JSON file (no run)")
    a = ap.parse_args(argv)
    if a.markdown:
        with open(a.markdown) as f:
            print(markdown(json.load(f)))
        return
    with threadpool_limits(limits=1, user_api="blas"):  # (as granmpc bench: no spinning BLAS workers)
        _run(a)


def _run(a) -> None:
    rows = []
    print(f"{'n':>3} {'N':>3} {'method':>12} {'median ms':>9} {'p90 ms':>8} {'QPs/step':>8} {'ms/QP':>7} {'vars':>5}"
          f" {'rows':>5} {'nnz':>6} {'fallback':>8} {'relaxed':>7} {'ahead':>6} {'ratio':>6}")
    for n in (int(v) for v in a.states.split(",")):
        for N in (int(v) for v in a.horizons.split(",")):
            both = pair(n, N, a.steps, a.solver, not a.single_start, a.repeats)
            rows += list(both.values())
            ratio = both["granularity"]["median_ms"] / both["single_rsmpc"]["median_ms"]
            both["granularity"]["ratio"] = ratio
            for method, r in both.items():
                rt = f"{ratio:6.2f}" if method == "granularity" else ""
                print(f"{n:>3} {N:>3} {method:>12} {r['median_ms']:>9.2f} {r['p90_ms']:>8.2f} {r['qps_per_step']:>8.2f}"
                      f" {r['ms_per_qp']:>7.3f} {r['variables']:>5} {r['rows']:>5} {r['nnz']:>6} {r['fallback']:>8}"
                      f" {r['relaxed']:>7} {str(r['ahead']):>6} {rt:>6}", flush=True)
    ratios = [r for r in rows if "ratio" in r]
    pays = [(r["states"], r["N"]) for r in ratios if r["ratio"] <= 0.73]
    print(f"granularity / single-model median step: {min(r['ratio'] for r in ratios):.2f} to"
          f" {max(r['ratio'] for r in ratios):.2f}; at or below the paper's 0.73 in {len(pays)} of {len(ratios)}"
          f" cases ({', '.join(f'n = {n}, N = {N}' for n, N in pays) or 'none'})")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


def markdown(rows: list[dict]) -> str:
    """The README's table of a run's rows (``--json``): per (states, N) both methods side by side."""
    out = ["| states | N | granularity median step | single-model median step | ratio | QPs per step (gran. / single)"
           " | ms per QP (gran. / single) | QP variables (gran. / single) |", "|---|---|---|---|---|---|---|---|"]
    cases = {(r["states"], r["N"], r["method"]): r for r in rows}
    for n, N in dict.fromkeys((r["states"], r["N"]) for r in rows):
        g, s = cases[(n, N, "granularity")], cases[(n, N, "single_rsmpc")]
        out.append(f"| {n} | {N} | {g['median_ms']:.1f} ms | {s['median_ms']:.1f} ms | {g['ratio']:.2f} |"
                   f" {g['qps_per_step']:.1f} / {s['qps_per_step']:.1f} | {g['ms_per_qp']:.2f} / {s['ms_per_qp']:.2f} |"
                   f" {g['variables']:,} / {s['variables']:,} |".replace(",", " "))
    return "\n".join(out)


if __name__ == "__main__":
    main()
