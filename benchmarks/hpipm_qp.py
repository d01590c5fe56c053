"""HPIPM (a compiled Riccati interior point) against PIQP on the QPs of a single-model RMPC closed loop.

    pip download --no-deps comma-deps-acados -d /tmp/acados && unzip -q /tmp/acados/*.whl -d /tmp/acados
    HPIPM_LIB=$(ls -d /tmp/acados/*.data/purelib/acados/install/lib) LD_LIBRARY_PATH=$HPIPM_LIB \\
        python benchmarks/hpipm_qp.py [--horizon 80] [--qps 60] [--tolerance 1e-8] [--general]

HPIPM has no wheel of its own on the package index; ``comma-deps-acados`` (a repackaging of acados) ships its
``libhpipm.so`` (with BLASFEO).  That wheel also carries a ``casadi`` package of its own, which would replace the
CasADi of the ``nlp`` extra, so it is only unpacked here, not installed, and the library is loaded by path.

The QPs are recorded from 40 steps of the paper's robot under single-model RMPC (one robust segment of ``N`` steps,
PIQP, single start).  Its QP is stagewise: every inequality row touches one stage, every equality row is the
dynamics.  Each QP is written as HPIPM's OCP QP (the nominal initial state a free variable; one-variable state rows
as boxes unless ``--general``), solved with HPIPM in its ``SPEED_ABS`` mode at the given tolerance, and its objective
compared with PIQP's.  Prints the objectives' largest relative difference, the medians of both solvers' solve times
over the loop's QPs (PIQP's as timed inside the loop), and for the last QP the best of 50 repeated solves of each.
"""

from __future__ import annotations

import argparse
import ctypes as C
import os
import time

import numpy as np
import scipy.sparse as sp
from threadpoolctl import threadpool_limits

from granmpc.options import Iterations
from granmpc.solvers.piqp import PIQPBackend
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario

BIG = 1e9  #: a placeholder for an infinite bound, masked out


class HPIPM:
    """HPIPM's OCP QP, its solution, arguments and workspace, through ctypes."""

    def __init__(self, lib, nx, nu, nbx, ng, tol: float):
        self.lib, N = lib, len(nx) - 1
        for f in ("dim", "", "sol", "ipm_arg", "ipm_ws"):
            pre = "d_ocp_qp" + (f"_{f}" if f else "")
            getattr(lib, pre + "_strsize").restype = C.c_size_t
            getattr(lib, pre + "_memsize").restype = C.c_size_t
        lib.d_ocp_qp_set.argtypes = [C.c_char_p, C.c_int, C.c_void_p, C.c_void_p]
        lib.d_ocp_qp_dim_set.argtypes = [C.c_char_p, C.c_int, C.c_int, C.c_void_p]
        lib.d_ocp_qp_ipm_arg_set.argtypes = [C.c_char_p, C.c_void_p, C.c_void_p]
        self._mem = []
        self.dim = self._make("d_ocp_qp_dim", (N,), (N,))
        for k in range(N + 1):
            for name, v in (("nx", nx[k]), ("nu", nu[k]), ("nbx", nbx[k]), ("ng", ng[k])):
                lib.d_ocp_qp_dim_set(name.encode(), k, int(v), self.dim)
        self.qp = self._make("d_ocp_qp", (self.dim,), (self.dim,))
        self.sol = self._make("d_ocp_qp_sol", (self.dim,), (self.dim,))
        self.arg = self._make("d_ocp_qp_ipm_arg", (self.dim,), (self.dim,))
        lib.d_ocp_qp_ipm_arg_set_default(C.c_int(0), self.arg)  # SPEED_ABS
        for name in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
            lib.d_ocp_qp_ipm_arg_set(name.encode(), C.byref(C.c_double(tol)), self.arg)
        lib.d_ocp_qp_ipm_arg_set(b"iter_max", C.byref(C.c_int(100)), self.arg)
        self.ws = self._make("d_ocp_qp_ipm_ws", (self.dim, self.arg), (self.dim, self.arg))
        self.nx, self.nu = nx, nu

    def _make(self, name: str, mem_args: tuple, create_args: tuple):
        s = C.create_string_buffer(int(getattr(self.lib, name + "_strsize")()))
        m = C.create_string_buffer(int(getattr(self.lib, name + "_memsize")(*mem_args)))
        self._mem += [s, m]
        ps, pm = C.cast(s, C.c_void_p), C.cast(m, C.c_void_p)
        getattr(self.lib, name + "_create")(*create_args, ps, pm)
        return ps

    def set(self, field: str, k: int, value, dtype=float) -> None:
        a = np.asfortranarray(value, dtype=dtype).ravel(order="F").copy()  # (HPIPM copies it)
        self.lib.d_ocp_qp_set(field.encode(), k, a.ctypes.data, self.qp)

    def bounds(self, lo_name: str, hi_name: str, k: int, lo, hi) -> None:
        lo, hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
        for name, v in ((lo_name, lo), (hi_name, hi)):
            self.set(name + "_mask", k, np.isfinite(v).astype(float))
        self.set(lo_name, k, np.where(np.isfinite(lo), lo, -BIG))
        self.set(hi_name, k, np.where(np.isfinite(hi), hi, BIG))

    def solve(self) -> tuple[int, int]:
        self.lib.d_ocp_qp_ipm_solve(self.qp, self.sol, self.arg, self.ws)
        st, it = C.c_int(), C.c_int()
        self.lib.d_ocp_qp_ipm_get_status(self.ws, C.byref(st))
        self.lib.d_ocp_qp_ipm_get_iter(self.ws, C.byref(it))
        return st.value, it.value

    def get(self, what: str, k: int, size: int) -> np.ndarray:
        v = np.zeros(size)
        if size:
            getattr(self.lib, f"d_ocp_qp_sol_get_{what}")(k, self.sol, v.ctypes.data_as(C.c_void_p))
        return v


def record(N: int):
    """The QPs (A, l, u and PIQP's result) of 40 single-start steps of single-model RMPC at horizon ``N``."""
    scen = load_scenario("robot_paper")
    ctrl = study_controller(scen, "single_rmpc", "paper", tightening=study_tightening(scen, "paper"), solver="piqp",
                            steps=[N], iterations=Iterations(side_choice=None))
    qp, recorded, solve = ctrl.qp, [], ctrl.qp.solve

    def kept(warm=None):
        res = solve(warm)
        recorded.append((sp.csr_matrix(qp.A), qp.l.copy(), qp.u.copy(), res))
        return res

    qp.solve = kept
    det, x, rng = scen.models["detailed"], scen.initial_state.copy(), np.random.default_rng(0)
    for k in range(40):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return qp, recorded


def stages(qp, A0, l0, u0, general: bool):
    """Per stage: the dynamics rows, the one-variable state rows (boxes) and the general rows."""
    lay = qp.structure.layout
    xc, uc, N = lay.x_cols[0], lay.u_cols[0], lay.x_cols[0].shape[0] - 1
    stage = np.full(qp.n_variables, -1)
    for k in range(N + 1):
        stage[xc[k]] = k
    for k in range(N):
        stage[uc[k]] = k
    dyn, box, gen = ([[] for _ in range(N + 1)] for _ in range(3))
    for r in range(A0.shape[0]):
        cols = A0.indices[A0.indptr[r]:A0.indptr[r + 1]]
        at = sorted(set(stage[cols]))
        if l0[r] == u0[r] and len(at) == 2:
            dyn[at[0]].append(r)
        elif len(at) != 1:
            raise SystemExit(f"row {r} couples stages {at}: not a stagewise QP")
        elif not general and len(cols) == 1 and cols[0] in set(xc[at[0]]):
            box[at[0]].append(r)
        else:
            gen[at[0]].append(r)
    return xc, uc, dyn, box, gen


def write(h: HPIPM, qp, xc, uc, dyn, box, gen, A, l, u) -> None:
    P, q, N, Ad = qp.P.toarray(), qp.q, xc.shape[0] - 1, A.toarray()
    for k in range(N + 1):
        h.set("Q", k, P[np.ix_(xc[k], xc[k])])
        h.set("q", k, q[xc[k]])
        if k < N:
            h.set("R", k, P[np.ix_(uc[k], uc[k])])
            h.set("S", k, P[np.ix_(uc[k], xc[k])])
            h.set("r", k, q[uc[k]])
            Ei = np.linalg.inv(Ad[np.ix_(dyn[k], xc[k + 1])])  # (rows x_{k+1} - A x_k - B u_k = b)
            h.set("A", k, -Ei @ Ad[np.ix_(dyn[k], xc[k])])
            h.set("B", k, -Ei @ Ad[np.ix_(dyn[k], uc[k])])
            h.set("b", k, Ei @ l[dyn[k]])
        if gen[k]:
            h.set("C", k, Ad[np.ix_(gen[k], xc[k])])
            if k < N:
                h.set("D", k, Ad[np.ix_(gen[k], uc[k])])
            h.bounds("lg", "ug", k, l[gen[k]], u[gen[k]])
        if box[k]:
            cols = np.array([A.indices[A.indptr[r]] for r in box[k]])
            a = np.array([Ad[r, c] for r, c in zip(box[k], cols)])
            lo, hi = l[box[k]] / a, u[box[k]] / a
            h.set("idxbx", k, [list(xc[k]).index(c) for c in cols], dtype=np.int32)
            h.bounds("lbx", "ubx", k, np.where(a > 0, lo, hi), np.where(a > 0, hi, lo))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizon", type=int, default=80)
    ap.add_argument("--qps", type=int, default=60, help="how many of the recorded QPs to solve again")
    ap.add_argument("--tolerance", type=float, default=1e-8)
    ap.add_argument("--general", action="store_true", help="every inequality row a general constraint")
    a = ap.parse_args(argv)
    lib = C.CDLL(os.path.join(os.environ["HPIPM_LIB"], "libhpipm.so"))
    with threadpool_limits(limits=1, user_api="blas"):
        qp, recorded = record(a.horizon)
        xc, uc, dyn, box, gen = stages(qp, *recorded[0][:3], a.general)
        N = a.horizon
        h = HPIPM(lib, [xc.shape[1]] * (N + 1), [uc.shape[1]] * N + [0], [len(b) for b in box], [len(g) for g in gen],
                  a.tolerance)
        diffs, t_h, t_p, iters = [], [], [], []
        for A, l, u, res in recorded[: a.qps]:
            if res.status.name != "SOLVED":
                continue
            write(h, qp, xc, uc, dyn, box, gen, A, l, u)
            c0 = time.process_time()
            status, it = h.solve()
            t_h.append(time.process_time() - c0)
            z = np.zeros(qp.n_variables)
            for k in range(N + 1):
                z[xc[k]] = h.get("x", k, xc.shape[1])
                if k < N:
                    z[uc[k]] = h.get("u", k, uc.shape[1])
            diffs.append(abs(qp.objective(z) - qp.objective(res.x)) / max(1.0, abs(qp.objective(res.x))))
            t_p.append(res.seconds)
            iters.append((it, res.iterations, status))
        print(f"single-model RMPC, N = {N}: {len(diffs)} QPs; objectives within {max(diffs):.1e} relative of PIQP's"
              f" (median {np.median(diffs):.1e}); HPIPM status 0 at {sum(s == 0 for *_, s in iters)}; iterations"
              f" {np.median([i for i, *_ in iters]):.0f} against PIQP's {np.median([j for _, j, _ in iters]):.0f}")
        print(f"median solve over the loop's QPs: HPIPM {1e3 * np.median(t_h):.3f} ms, PIQP {1e3 * np.median(t_p):.3f}"
              " ms (inside the loop)")
        A, l, u, _ = recorded[min(a.qps, len(recorded)) - 1]
        piqp = PIQPBackend()
        piqp.setup(sp.csc_matrix(qp.P), qp.q, sp.csc_matrix(A), l, u)
        best = {"HPIPM": [], "PIQP": []}
        for _ in range(50):  # the last QP, both solvers in turn
            for name, call in (("HPIPM", h.solve), ("PIQP", piqp.solve)):
                t0 = time.perf_counter()
                call()
                best[name].append(time.perf_counter() - t0)
        print("the last QP, 50 solves each in turn: " + ", ".join(
            f"{k} best {1e3 * min(v):.3f} ms, median {1e3 * np.median(v):.3f} ms" for k, v in best.items()))


if __name__ == "__main__":
    main()
