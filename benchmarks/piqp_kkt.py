#!/usr/bin/env python3
"""PIQP's KKT solvers side by side: closed loops interleaved, and one recorded long-horizon QP.

    python benchmarks/piqp_kkt.py [--horizons 20,40,80,160] [--kkt sparse_ldlt,sparse_ldlt_cond] [--recorded 160]
                                  [--chain 4,12,20]

*Closed loops*: for every N, the three methods on PIQP with each KKT solver (``solver_settings={"kkt_solver": ...}``),
single start, two 40-step episodes (disturbance seeds 0 and 1), stepped interleaved so that a drift of the machine
hits all alike; prints per method the median CPU time of a step for each KKT solver, the ratio to the first one,
the largest difference of the applied inputs and the steps without a plan of their own.

*Recorded QP* (``--recorded N``, 0 skips it): the first QP a granularity loop at horizon N hands PIQP, solved 20
times by every KKT solver of this PIQP, in the QP's own column order and after a reverse Cuthill-McKee ordering of
the variables (the multistage solver looks for block-tridiagonal structure); prints the median solve, the interior-
point iterations and the objective.

*Chain* (``--chain``): tube MPC on the generated chain (:mod:`granmpc.study.reproduction.chain`) with the reduced and
the exact
tube set, each KKT solver, stepped interleaved from the chain's start (10 steps; 3 with the exact set, whose
eliminated system is dense); prints the fill ratio the back-end's automatic choice reads
(:data:`granmpc.solvers.piqp.CONDENSED_KKT_FILL`), its choice, and the median CPU time per step of each.
Run from the project root (``pip install -e .``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.sparse as sp

import granmpc.solvers.piqp as piqp_backend
import granmpc.study.reproduction.bench as B
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.scenario import load_scenario


class _Quiet:
    def update(self, n):
        pass


def closed_loops(scen, tt, N: int, kkts: list[str]) -> None:
    ctrls = {(str(m), v): study_controller(scen, m, "paper", tightening=tt, solver="piqp", steps=B._steps(m, N),
                                           side_choice=False, solver_settings={"kkt_solver": v})
             for m in B.METHODS for v in kkts}
    data, _ = B._episodes(scen, ctrls, 40, 2, None, _Quiet())  # (the bench's interleaved loops)
    for m in B.METHODS:
        base = data[(str(m), kkts[0])]
        parts = []
        for v in kkts:
            d = data[(str(m), v)]
            du = float(np.max(np.abs(np.array(d["u"]) - np.array(base["u"]))))
            parts.append(f"{v} {1e3 * np.median(d['cpu']):.3f} ms (x{np.median(d['cpu']) / np.median(base['cpu']):.3f},"
                         f" max|du| {du:.1e}, {d['planned'].count(False)}/80 fallback)")
        print(f"N={N:<4}{m:<14}" + "; ".join(parts))


def recorded(scen, tt, N: int) -> None:
    import piqp
    from scipy.sparse.csgraph import reverse_cuthill_mckee

    store = {}
    original = piqp_backend.PIQPBackend.solve

    def keep(self):  # the first QP as PIQP receives it (equality and inequality blocks)
        store.setdefault("qp", (self.P_setup, self._Ae.copy(), self._b.copy(), self._G.copy(), self._hl.copy(),
                                self._hu.copy(), self.q_setup))
        return original(self)

    original_setup = piqp_backend.PIQPBackend.setup

    def setup(self, P, q, A, l, u):
        self.P_setup, self.q_setup = sp.csc_matrix(P), np.asarray(q, dtype=float)
        original_setup(self, P, q, A, l, u)

    piqp_backend.PIQPBackend.solve, piqp_backend.PIQPBackend.setup = keep, setup
    try:
        ctrl = study_controller(scen, "granularity", "paper", tightening=tt, solver="piqp",
                                steps=B._steps("granularity", N), side_choice=False)
        ctrl.step(scen.initial_state.copy(), 0)
    finally:
        piqp_backend.PIQPBackend.solve, piqp_backend.PIQPBackend.setup = original, original_setup
    P, Ae, b, G, hl, hu, q = store["qp"]
    n = P.shape[0]
    coupling = (abs(P) + abs(Ae.T) @ abs(Ae) + abs(G.T) @ abs(G)).tocsr()
    orders = {"own order": np.arange(n), "RCM order": reverse_cuthill_mckee(coupling, symmetric_mode=True)}
    print(f"recorded QP, N = {N}: {n} variables, {Ae.shape[0]} equality and {G.shape[0]} inequality rows")
    for label, p in orders.items():
        T = coupling[p][:, p].tocoo()
        print(f"  {label}: bandwidth of the variables' coupling {int(np.max(np.abs(T.row - T.col)))}")
        for name in piqp.KKTSolver.__members__:
            if name in ("dense_cholesky", "sparse_multistage_parallel"):
                continue
            s = piqp.SparseSolver()
            for k, v in {**piqp_backend.DEFAULT_SETTINGS, "kkt_solver": getattr(piqp.KKTSolver, name)}.items():
                setattr(s.settings, k, v)
            s.setup(sp.triu(P[p][:, p], format="csc"), q[p], Ae[:, p].tocsc(), b, G[:, p].tocsc(), hl, hu)
            times = []
            for _ in range(20):
                t0 = time.perf_counter()
                s.solve()
                times.append(time.perf_counter() - t0)
            info = s.result.info
            print(f"    {name:<22} {1e3 * np.median(times):8.3f} ms  {info.iter} iterations"
                  f"  objective {info.primal_obj:.9g}")


def chain(states: list[int], kkts: list[str]) -> None:
    from granmpc.study.reproduction.chain import chain_controller, chain_model, chain_start

    for n in states:
        for tube in ("reduced", "exact"):
            ctrls = {v: chain_controller(n, tube_set=tube, solver="piqp", side_choice=False,
                                         solver_settings={"kkt_solver": v}) for v in kkts}
            qp = next(iter(ctrls.values())).qp
            P, _, A, lo, hi = qp.matrices()
            auto = piqp_backend.kkt_choice(P, A, lo, hi)
            eq = np.isfinite(lo) & (lo == hi)
            A = sp.csc_matrix(A)
            ones = [piqp_backend._pattern(M) for M in (P, A[eq], A[~eq])]
            elim = sp.triu(ones[0] + ones[1].T @ ones[1] + ones[2].T @ ones[2] + sp.eye(P.shape[0])).nnz
            full = sp.triu(ones[0] + sp.eye(P.shape[0])).nnz + ones[1].nnz + ones[2].nnz + A.shape[0]
            model, times = chain_model(n), {v: [] for v in kkts}
            xs = {v: chain_start(n) for v in kkts}
            for k in range(3 if tube == "exact" else 10):
                for v, ctrl in ctrls.items():
                    c0 = time.process_time()
                    u, _ = ctrl.step(xs[v], k)
                    times[v].append(time.process_time() - c0)
                    xs[v] = model.A @ xs[v] + model.B @ u
            print(f"chain n={n:<3}{tube:<8} fill {elim / full:6.2f} -> {auto:<17}"
                  + "; ".join(f"{v} {1e3 * np.median(t):.2f} ms" for v, t in times.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", default="20,40,80,160")
    ap.add_argument("--kkt", default="sparse_ldlt,sparse_ldlt_cond")
    ap.add_argument("--recorded", type=int, default=160)
    ap.add_argument("--chain", default="4,12,20")
    args = ap.parse_args()
    scen = load_scenario(B.DEFAULT_SCENARIO)
    tt = B.study_tightening(scen, B.TighteningMode.PAPER)
    kkts = args.kkt.split(",")
    for N in (int(h) for h in args.horizons.split(",") if h):
        closed_loops(scen, tt, N, kkts)
    if args.recorded:
        recorded(scen, tt, args.recorded)
    if args.chain:
        chain([int(n) for n in args.chain.split(",")], kkts)


if __name__ == "__main__":
    main()
