"""The QP hands its back-end only what changed, in place: checked with a recording back-end."""

import numpy as np
import pytest

from granmpc import Controller, Iterations
from granmpc.solvers import OSQPBackend, PIQPBackend, make_backend
from granmpc.solvers.base import QPBackend


class Recording(QPBackend):
    """Wraps a real back-end and records every call the QP makes."""

    def __init__(self, inner: QPBackend):
        self.inner = inner
        self.name = inner.name
        self.calls: list[tuple] = []

    def setup(self, P, q, A, l, u):
        self.calls.append(("setup", A.shape))
        self.nnz = A.nnz
        self.inner.setup(P, q, A, l, u)

    def update_bounds(self, rows, lower=None, upper=None):
        self.calls.append(("bounds", np.array(rows), lower is not None, upper is not None))
        self.inner.update_bounds(rows, lower, upper)

    def update_matrix(self, ids, values):
        self.calls.append(("matrix", np.array(ids), np.array(values)))
        self.inner.update_matrix(ids, values)

    def warm_start(self, x):
        self.calls.append(("warm",))
        self.inner.warm_start(x)

    def solve(self):
        self.calls.append(("solve",))
        return self.inner.solve()


@pytest.mark.parametrize("backend", [PIQPBackend, OSQPBackend])
def test_backend_receives_only_the_changed_rows_and_entries(robot, backend):
    rec = Recording(backend())
    ctrl = Controller(robot.horizon("granularity"), robot.obstacles, solver=rec)
    qp = ctrl.qp
    assert [c[0] for c in rec.calls] == ["setup"]  # set up once, valid at construction
    obstacle_rows = np.sort(np.concatenate([g.rows for g in qp.obstacle_rows]))
    obstacle_ids = np.sort(np.concatenate([g.entry_ids.ravel() for g in qp.obstacle_rows]))
    x = robot.initial_state.copy()
    det = robot.models["detailed"]
    for k in range(4):
        rec.calls.clear()
        u, info = ctrl.step(x, k)
        assert info.feasible
        kinds = [c[0] for c in rec.calls]
        assert "setup" not in kinds  # never set up again on the hot path
        x = det.A @ x + det.B @ u
        if info.recovered:  # the fresh controller's first step ran side-choice starts through the recovery phase
            assert k == 0  # (its elastic QPs go to a PIQP instance of their own, counted in scp_iterations)
            continue
        # the measured state: the bounds of the initial rows only, once per start (the step's and each
        # side-choice start's)
        first = rec.calls[0]
        assert first[0] == "bounds" and np.array_equal(first[1], qp.initial_rows)
        initial = [c for c in rec.calls if c[0] == "bounds" and np.array_equal(c[1], qp.initial_rows)]
        assert len(initial) == 1 + info.side_candidates and all(c[2] and c[3] for c in initial)
        iterations = kinds.count("solve")
        assert iterations == info.scp_iterations
        # per sequential-convex iteration: the obstacle coefficients and the obstacle upper bounds
        matrix = [c for c in rec.calls if c[0] == "matrix"]
        bounds = [c for c in rec.calls if c[0] == "bounds" and not np.array_equal(c[1], qp.initial_rows)]
        assert len(matrix) == len(bounds) == iterations
        for m in matrix:
            assert np.array_equal(np.sort(m[1]), obstacle_ids)
            assert m[1].size < rec.nnz / 3  # a small part of the matrix
        for b in bounds:
            assert np.array_equal(np.sort(b[1]), obstacle_rows) and not b[2] and b[3]
        assert len(obstacle_rows) < qp.n_constraints / 3


def test_in_place_updates_give_the_same_solution_as_a_fresh_setup(robot):
    """After the partial updates the back-end solves exactly the QP a fresh set-up of the same numbers gives
    (both solved to 1e-10: at PIQP's default accuracy the plan has a weakly curved direction along which two
    accurate solutions differ by ~3e-4 at the same cost to 2e-12)."""
    tight = dict(eps_abs=1e-10, eps_rel=1e-10)
    ctrl = Controller(robot.horizon("granularity"), robot.obstacles, solver="piqp", solver_settings=tight)
    x = np.array([4.0, 2.0, 0.6, 0.3])
    ctrl.step(x, 5)
    P, q, A, l, u = ctrl.qp.matrices()
    fresh = make_backend("piqp", **tight)
    fresh.setup(P, q, A, l, u)
    a, b = ctrl.qp.solve(), fresh.solve()
    assert a.status == b.status == "solved"
    np.testing.assert_allclose(a.x, b.x, atol=1e-8)


def test_backend_by_name_is_validated(robot):
    from granmpc.errors import ValidationError

    expected = "solver must be one of 'piqp', 'osqp', 'clarabel', 'daqp', 'auto'; got 'gurobi'"
    with pytest.raises(ValidationError, match=expected):
        Controller(robot.horizon("granularity"), robot.obstacles, solver="gurobi")


def test_piqp_chooses_its_kkt_system_by_fill_and_names_a_wrong_one(robot):
    """PIQP eliminates the equality and inequality rows from its KKT system where that keeps it sparse (the robot's
    QP, and its last resort) and keeps the full system where it would not (the chain with the exact tube set, whose
    lifted generators all meet in ``x0 - x̄0 = G ξ``; the eliminated system would be 12× denser); a given
    ``kkt_solver`` wins; both systems give the same closed-loop inputs (to 1e-6) and costs (to 1e-4 relative: a step
    that stops at its SCP iteration limit carries PIQP's 1e-6 accuracy through ten linearisations, 1e-5 seen) over 6
    steps; an unknown name is an error naming the setting and the names this PIQP has."""
    import piqp

    from granmpc.errors import ValidationError
    from granmpc.study.reproduction.chain import chain_controller

    h = robot.horizon("granularity")
    cond = Controller(h, robot.obstacles, solver="piqp", iterations=Iterations(side_choice=False))
    full = Controller(h, robot.obstacles, solver="piqp", iterations=Iterations(side_choice=False),
                      solver_settings={"kkt_solver": "sparse_ldlt"})
    assert cond.qp.backend.solver.settings.kkt_solver == piqp.KKTSolver.sparse_ldlt_cond
    assert full.qp.backend.solver.settings.kkt_solver == piqp.KKTSolver.sparse_ldlt
    assert cond.last_resort._pattern().settings == {"kkt_solver": "sparse_ldlt_cond"}
    for tube in ("exact", "reduced"):  # (fill 12.8 and 0.84: both keep the full system)
        chain = chain_controller(4, tube_set=tube, solver="piqp", side_choice=False)
        assert chain.qp.backend.solver.settings.kkt_solver == piqp.KKTSolver.sparse_ldlt
    x = robot.initial_state.copy()
    det = robot.models["detailed"]
    for k in range(6):
        (u1, i1), (u2, i2) = cond.step(x, k), full.step(x, k)
        np.testing.assert_allclose(u1, u2, atol=1e-6)
        assert i1.feasible and i2.feasible and abs(i1.cost - i2.cost) <= 1e-4 * abs(i2.cost)
        x = det.A @ x + det.B @ u1
    for wrong in ("cholesky", "dense_cholesky", "sparse_multistage_parallel", "name"):  # (the last three: members or
        with pytest.raises(ValidationError, match=rf"solver_settings\['kkt_solver'\].*'{wrong}'.*sparse_ldlt_cond"):
            Controller(h, robot.obstacles, solver="piqp", solver_settings={"kkt_solver": wrong})  # attributes of
            # piqp.KKTSolver that its sparse interface does not take)


def test_the_fill_that_chooses_piqps_kkt_system_is_counted_from_the_patterns():
    """The eliminated matrix's upper triangle counts structural zeros (coefficients not yet written) and the diagonal;
    the full KKT matrix's upper triangle is P's with the diagonal, both row blocks and one diagonal entry per row.
    A dense row couples every variable (the eliminated matrix is dense: full system); sparse rows do not."""
    import scipy.sparse as sp

    from granmpc.solvers.piqp import CONDENSED_KKT_FILL, _fill_choice, kkt_choice

    n = 6
    P = sp.eye(n, format="csc")
    G = sp.csc_matrix((np.zeros(n), (np.zeros(n, int), np.arange(n))), shape=(1, n))  # one row, structural zeros
    empty = sp.csc_matrix((0, n))
    # eliminated: triu(P + GᵀG + I) = the dense upper triangle, 21; full: 6 + 0 + 6 + 0 + 1 = 13; 21 > 0.6 * 13
    assert _fill_choice(P, empty, G) == "sparse_ldlt"
    bands = sp.csc_matrix(sp.diags([np.ones(n - 1), -np.ones(n - 1)], [0, 1], shape=(n - 1, n)))
    # eliminated: diagonal 6 + first off-diagonal 5 = 11; full: 6 + 10 + 5 = 21; 11 <= 0.6 * 21
    assert 11 <= CONDENSED_KKT_FILL * 21 and _fill_choice(P, empty, bands) == "sparse_ldlt_cond"
    A = sp.vstack([sp.csc_matrix(np.eye(1, n)), bands], format="csc")  # an equality row (l = u) and the band
    l, u = np.r_[0.0, -np.ones(n - 1)], np.r_[0.0, np.ones(n - 1)]
    assert kkt_choice(P, A, l, u) == "sparse_ldlt_cond"
