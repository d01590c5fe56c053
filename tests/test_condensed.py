"""The condensed DAQP back-end and ``auto`` against the sparse back-ends; the reduced tube set's invariance."""

import numpy as np
import pytest

from granmpc import Iterations
from granmpc.errors import ValidationError
from granmpc.invariant import minimal_rpi
from granmpc.reduced import parallelotope_certificate, reduced_rpi, support_ratio
from granmpc.sets import Box, Zonotope
from granmpc.settings import SolverName
from granmpc.solvers import QPStatus
from granmpc.study.reproduction.chain import chain_controller, chain_model, chain_start
from granmpc.study.reproduction.outcomes import outcome
from granmpc.study.reproduction.paper import study_controller
from granmpc.study.results import simulate_run


@pytest.fixture(scope="module")
def recorded(robot):
    """(k, state, linearisation points) of a granularity closed loop (side choice, PIQP), every 3rd step."""
    ctrl = study_controller(robot, "granularity", "paper", solver="piqp")
    det = robot.models["detailed"]
    x, rng, out = robot.initial_state.copy(), np.random.default_rng(4), []
    for k in range(36):
        u, info = ctrl.step(x, k)
        if k % 3 == 1:
            out.append((k, x.copy(), [p.copy() for p in ctrl.qp.positions(ctrl.solution)]))
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return out


@pytest.mark.parametrize("solver, rtol", [("daqp", 1e-6), ("clarabel", 1e-6), ("osqp", 2e-3)])
def test_every_backend_gives_piqps_plan_on_recorded_states(robot, recorded, solver, rtol):
    """The same QP (recorded state, recorded linearisation) solved by each back-end: objective within ``rtol``
    of PIQP's (exact back-ends 1e-6; OSQP within its own accuracy) and the plan passes every obstacle on the
    same side."""
    ref = study_controller(robot, "granularity", "paper", solver="piqp")
    other = study_controller(robot, "granularity", "paper", solver=solver)
    assert other.qp.backend.name == solver
    for k, x, points in recorded:
        plans = []
        for c in (ref, other):
            c.qp.set_initial_state(x)
            c.qp.linearise(points, k)
            res = c.qp.solve()
            assert res.status == "solved", (solver, k, res.message)
            plans.append(res.x)
        f_ref, f = ref.qp.objective(plans[0]), other.qp.objective(plans[1])
        assert abs(f - f_ref) <= rtol * abs(f_ref), (solver, k, f, f_ref)
        assert other.sides(plans[1], k) == ref.sides(plans[0], k), (solver, k)


def test_auto_condenses_short_horizons_and_keeps_piqp_for_long_ones(robot):
    short = study_controller(robot, "granularity", "paper", solver="auto", steps=[7, 13])
    long = study_controller(robot, "granularity", "paper", solver="auto", steps=[7, 153])
    assert short.qp.free_variables <= 100 < long.qp.free_variables
    assert short.qp.backend.name == SolverName.DAQP and long.qp.backend.name == SolverName.PIQP


def test_auto_condenses_a_larger_qp_whose_rows_never_change():
    """Without obstacles the constraint matrix is fixed: ``auto`` condenses up to FIXED_ROWS_CONDENSED_LIMIT free
    variables (12-state chain, reduced tube: 174 > 100), not beyond (exact tube: 1 038); the condensed plan is
    PIQP's (objective within 1e-6 relative, inputs within 1e-5) over a short closed loop."""
    auto = chain_controller(12, tube_set="reduced", solver="auto", side_choice=False)
    piqp = chain_controller(12, tube_set="reduced", solver="piqp", side_choice=False)
    assert 100 < auto.qp.free_variables <= 600 and auto.qp.backend.name == SolverName.DAQP
    assert chain_controller(12, tube_set="exact", solver="auto", side_choice=False).qp.backend.name == SolverName.PIQP
    model, x = chain_model(12), chain_start(12)
    for k in range(5):
        ua, ia = auto.step(x, k)
        up, ip = piqp.step(x, k)
        assert ia.status == ip.status == "optimal", (k, ia.message, ip.message)
        fa, fp = auto.qp.objective(auto.solution), piqp.qp.objective(piqp.solution)
        assert abs(fa - fp) <= 1e-6 * abs(fp), (k, fa, fp)
        np.testing.assert_allclose(ua, up, atol=1e-5)
        x = model.A @ x + model.B @ up


def test_closed_loop_summary_is_the_same_for_the_default_backend_and_piqp(robot):
    """10 seeds of every method: the same outcome of each run (passed, collision, side of the obstacle,
    input-limit violations, fallback steps) and mean stage costs within 1e-4."""
    for method in ("granularity", "single_rsmpc", "single_rmpc"):
        rows = {}
        for solver in ("auto", "piqp"):
            ctrl = study_controller(robot, method, "paper", solver=solver)
            runs = [simulate_run(robot, ctrl, method=method, seed=s, record_plans=False) for s in range(10)]
            rows[solver] = [outcome(r, robot) for r in runs]
        for a, b in zip(rows["auto"], rows["piqp"]):
            for key in ("passed", "collision", "obstacle_side", "input_violations", "fallback_steps"):
                assert a[key] == b[key], (method, key)
            assert a["padded_cost"].mean() == pytest.approx(b["padded_cost"].mean(), rel=1e-4), method


def test_daqp_refuses_a_cost_that_is_not_positive_definite():
    import scipy.sparse as sp

    from granmpc.solvers.condensed import DAQPBackend

    P = sp.csc_matrix(np.diag([1.0, 0.0]))  # the second variable carries no cost and no equality
    with pytest.raises(ValidationError, match="not positive definite"):
        DAQPBackend().setup(P, np.zeros(2), sp.csc_matrix(np.eye(2)), -np.ones(2), np.ones(2))


# ---------------------------------------------------------------------- the reduced tube set
def _invariance_gap(Z: Zonotope, Phi: np.ndarray, D: Box, count: int = 4000) -> float:
    """max over random directions of h_{Phi Z ⊕ D}(d) - h_Z(d) (<= 0 for an invariant Z), by support functions
    of the generators alone (independent of the certificate's H-representation)."""
    d = np.random.default_rng(1).normal(size=(count, Z.dim))
    lhs = Z.linear_map(Phi).support(d) + np.abs(d) @ D.upper
    return float(np.max((lhs - Z.support(d)) / np.linalg.norm(d, axis=1)))


@pytest.mark.parametrize("n", [4, 12])
def test_reduced_tube_set_is_invariant_and_contains_the_exact_one(n):
    m = chain_model(n)
    exact = minimal_rpi(m.Phi, m.disturbance).Z
    for terms in (0, 3, None):
        red = reduced_rpi(m.Phi, m.disturbance, terms=terms, exact=exact)
        assert red.certificate <= 1.0
        assert _invariance_gap(red.Z, m.Phi, m.disturbance) <= 1e-12
        mean, worst = support_ratio(red.Z, exact)
        assert mean >= 1.0 - 1e-9 and red.support_ratio == (mean, worst)
    # the automatic choice of k keeps the largest support within 1.5 times the exact set's, with fewer generators
    assert red.support_ratio[1] <= 1.5 and red.Z.order < exact.order
    # the parallelotope alone (k = 0) is enforced by its facets: no lifting variable
    assert reduced_rpi(m.Phi, m.disturbance, terms=0).Z.to_polytope().H.shape[0] == 2 * n


@pytest.mark.parametrize("n", [4, 12])
def test_the_scaled_zonotope_has_few_generators_and_its_own_certificate(n):
    """Where ``Z'_k`` needs more than 7 n generators, the automatic choice is the order-7 zonotope scaled by the
    linear program: its certificate, computed again from its generators and witness, is <= 1, no random direction
    finds ``Φ Z ⊕ D`` outside it, it contains the exact set and stays within the support ratio 1.5, with far fewer
    generators than ``Z'_k``."""
    from granmpc.reduced import ORDER, zonotope_certificate

    m = chain_model(n)
    exact = minimal_rpi(m.Phi, m.disturbance).Z
    red = reduced_rpi(m.Phi, m.disturbance, terms=None, exact=exact)
    terms_only = reduced_rpi(m.Phi, m.disturbance, terms=red.terms, exact=exact)
    assert red.form == "scaled zonotope" and red.Z.order <= ORDER * n < terms_only.Z.order
    assert zonotope_certificate(red.Z.generators, m.Phi, m.disturbance.upper, red.witness) <= 1.0
    assert red.certificate <= 1.0
    assert _invariance_gap(red.Z, m.Phi, m.disturbance) <= 1e-12
    mean, worst = support_ratio(red.Z, exact)
    assert 1.0 - 1e-9 <= mean and worst <= 1.5


def test_the_zonotope_certificate_fails_for_a_set_that_is_not_invariant():
    from granmpc.reduced import zonotope_certificate

    m = chain_model(4)
    red = reduced_rpi(m.Phi, m.disturbance, terms=None, exact=minimal_rpi(m.Phi, m.disturbance).Z)
    G, w = red.Z.generators, m.disturbance.upper
    assert zonotope_certificate(G, m.Phi, w, red.witness) <= 1.0
    q = G.shape[1]
    shrunk = np.hstack([red.witness[:, :q], red.witness[:, q:] / 0.9])  # the witness for 0.9 Z
    assert zonotope_certificate(0.9 * G, m.Phi, w, shrunk) > 1.0
    assert _invariance_gap(Zonotope(np.zeros(4), 0.9 * G), m.Phi, m.disturbance) > 0


def test_the_certificate_fails_for_a_set_that_is_not_invariant():
    m = chain_model(4)
    red = reduced_rpi(m.Phi, m.disturbance, terms=0)
    G = red.parallelotope.generators
    w = m.disturbance.upper
    assert parallelotope_certificate(G, m.Phi, w) <= 1.0
    assert parallelotope_certificate(0.9 * G, m.Phi, w) > 1.0
    assert _invariance_gap(Zonotope(np.zeros(4), 0.9 * G), m.Phi, m.disturbance) > 0


def test_no_contractive_shape_is_reported():
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    Phi = 0.99 * np.array([[c, -s], [s, c]])  # |Re| + |Im| = 1.4 in every orthonormal shape
    with pytest.raises(ValidationError, match="no invariant parallelotope"):
        reduced_rpi(Phi, Box.symmetric([0.01, 0.01]), terms=0)


def _two_masses():
    """Two masses coupled by a damped spring (stiffness 4, damping 1), the force on the second, the first's position
    the output; zero-order hold at 0.2 s, LQR gain, disturbance ±0.05 on both velocities: lightly damped modes
    for which no parallelotope shape is contractive."""
    import scipy.linalg

    from granmpc import lqr_gain

    Ac = np.array([[0, 1, 0, 0], [-4, -1, 4, 1], [0, 0, 0, 1], [4, 1, -4, -1]], dtype=float)
    Bc = np.array([[0], [0], [0], [1.0]])
    E = scipy.linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 5))]]) * 0.2)
    A, B = E[:4, :4], E[:4, 4:]
    K = lqr_gain(A, B, np.diag([1, 0.1, 1, 0.1]), 0.1 * np.eye(1))
    return A - B @ K, Box.symmetric([0, 0.05, 0, 0.05])


def test_without_an_invariant_parallelotope_a_scaled_zonotope_certifies():
    """Where every shape has ρ(|T⁻¹ Φ T|) >= 1, the automatic choice scales the reduced exact partial sum F_k by the
    linear program alone: certified, invariant in every random direction, containing the exact set within the
    support ratio 1.5, with fewer generators; asked for the parallelotope alone (terms = 0) it still refuses."""
    from granmpc.reduced import _fit, _shapes, zonotope_certificate

    Phi, D = _two_masses()
    assert all(_fit(Phi, D.upper, T) is None for T in _shapes(Phi, None).values())
    exact = minimal_rpi(Phi, D).Z
    red = reduced_rpi(Phi, D, terms=None, exact=exact)
    assert red.form == "scaled zonotope" and red.parallelotope is None and red.Z.order < exact.order
    assert zonotope_certificate(red.Z.generators, Phi, D.upper, red.witness) <= 1.0
    assert _invariance_gap(red.Z, Phi, D) <= 1e-12
    mean, worst = support_ratio(red.Z, exact)
    assert 1.0 - 1e-9 <= mean and worst <= 1.5
    with pytest.raises(ValidationError, match="no invariant parallelotope"):
        reduced_rpi(Phi, D, terms=0)


def test_parallelotope_h_representation_is_exact(rng):
    G = rng.normal(size=(3, 3))
    P = Zonotope(np.array([1.0, -2.0, 0.5]), G).to_polytope()
    assert P.H.shape == (6, 3)
    for lam in rng.uniform(-1, 1, size=(20, 3)):
        assert P.contains(np.array([1.0, -2.0, 0.5]) + G @ lam, tol=1e-9)
    assert not P.contains(np.array([1.0, -2.0, 0.5]) + G @ np.array([1.05, 0, 0]), tol=1e-9)


def test_chain_with_the_reduced_tube_keeps_its_constraints():
    """Tube MPC on the 12-state chain with the reduced tube set and the default back-end: every step planned,
    the real states inside X and the inputs inside U (the tube holds with Z')."""
    n = 12
    ctrl = chain_controller(n, tube_set="reduced", side_choice=False)
    m = chain_model(n)
    X, U = ctrl.horizon.segments[0].state_set, ctrl.horizon.segments[0].input_set
    x, rng = chain_start(n), np.random.default_rng(0)
    for k in range(25):
        u, info = ctrl.step(x, k)
        assert info.feasible and U.contains(u, tol=1e-9) and X.contains(x, tol=1e-9)
        x = m.A @ x + m.B @ u + rng.choice([-0.01, 0.01], size=n)  # vertices of D


def test_auto_falls_back_to_piqp_where_daqp_refuses_the_condensed_qp():
    """A cost without weight on a state leaves the condensed Hessian singular: DAQP refuses it by name, ``auto``
    uses PIQP instead and the controller works."""
    from granmpc import Controller, Cost, Horizon, LinearModel, Segment

    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    m = LinearModel(A, B, np.array([[3.0, 2.5]]), ("p", "v"), ("a",), "di", disturbance=Box.symmetric([0.0, 0.01]))
    seg = Segment(m, 10, "robust", Cost(np.diag([0.0, 1.0]), np.eye(1)), Box([-10, -2], [10, 2]), Box([-5], [5]))
    with pytest.raises(ValidationError, match="not positive definite"):
        Controller(Horizon([seg], []), solver="daqp", iterations=Iterations(side_choice=False))
    ctrl = Controller(Horizon([seg], []), solver="auto", iterations=Iterations(side_choice=False))
    assert ctrl.qp.backend.name == SolverName.PIQP
    u, info = ctrl.step(np.array([1.0, 0.5]), 0)
    assert info.feasible


def test_a_failed_solve_restarts_from_the_last_optimums_active_set(robot):
    """After an infeasible QP, DAQP starts from the active set of the last optimum (read from the signs of
    its multipliers): the feasible QP again takes at most 2 active-set iterations and gives the same plan, where
    a cold start takes dozens."""
    ctrl = study_controller(robot, "granularity", "paper", solver="daqp")
    ctrl.step(robot.initial_state, 0)
    qp = ctrl.qp
    qp.linearise(qp.positions(ctrl.solution), 0)
    good = qp.solve()
    rows, upper = qp._obstacle_row_ids, qp.u[qp._obstacle_row_ids].copy()

    def after_failure():
        qp.backend.update_bounds(rows, upper=np.full(rows.size, -1e3))  # every obstacle row unattainable
        assert qp.solve().status is QPStatus.INFEASIBLE
        qp.backend.update_bounds(rows, upper=upper)
        return qp.solve()

    again = after_failure()
    assert again.status is QPStatus.SOLVED and again.iterations <= 2
    np.testing.assert_allclose(again.x, good.x, atol=1e-9)
    qp.backend._lam_ok = None  # no optimum to return to: a cold start
    cold = after_failure()
    assert cold.iterations >= 10 * max(again.iterations, 1)
    np.testing.assert_allclose(cold.x, good.x, atol=1e-9)


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
def test_the_first_step_screen_skips_only_infeasible_qps(robot, solver, monkeypatch):
    """Every linearisation the first-step screen declares infeasible, solved anyway, is infeasible for the
    back-end; and the screen finds most of the infeasible ones (granularity, side choice, 30 steps)."""
    from granmpc.qp.problem import HorizonQP

    screen, verdicts = HorizonQP.excluded_start, []

    def solve_anyway(qp):
        verdicts.append([screen(qp) is not None, None])
        return None  # hand the rows over and solve, as without the screen

    monkeypatch.setattr(HorizonQP, "excluded_start", solve_anyway)
    ctrl = study_controller(robot, "granularity", "paper", solver=solver)
    solve = ctrl.qp.solve

    def recorded(warm=None):
        res = solve(warm)
        verdicts[-1][1] = res.status
        return res

    ctrl.qp.solve = recorded
    det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(0)
    for k in range(30):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    screened = [status for said, status in verdicts if said]
    infeasible = [said for said, status in verdicts if status is QPStatus.INFEASIBLE]
    assert screened and all(status is QPStatus.INFEASIBLE for status in screened)
    assert sum(infeasible) >= 0.5 * len(infeasible)


@pytest.mark.skipif(__import__("granmpc._jit", fromlist=["kernel_choice"]).kernel_choice() != "numba",
                    reason="the one-pass block needs numba")
def test_the_re_linearised_rows_in_one_pass_equal_the_separate_updates(robot):
    """DAQP's one-pass hand-over of the obstacle rows (coefficients, their product with the basis, the new upper
    bounds and both shifted bounds) leaves the back-end exactly as the separate matrix and bound updates do: a
    closed loop with each gives the same inputs, costs and active-set iterations, bit for bit."""
    from granmpc.solvers.base import QPBackend

    ctrl = study_controller(robot, "granularity", "paper", solver="daqp")
    twin = study_controller(robot, "granularity", "paper", solver="daqp")
    qp, be, be2 = ctrl.qp, ctrl.qp.backend, twin.qp.backend
    assert be._block(qp._obstacle_ids, qp._obstacle_row_ids) is not None  # the one-pass path is the one taken
    be2.update_rows = lambda *a: QPBackend.update_rows(be2, *a)  # the twin: separate updates
    kernel, _ = be._block(qp._obstacle_ids, qp._obstacle_row_ids)
    calls, run = [0], kernel.kernel

    def counted(*a):
        calls[0] += 1
        return run(*a)

    kernel.kernel = counted
    det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(5)
    for k in range(30):
        u1, i1 = ctrl.step(x, k)
        u2, i2 = twin.step(x, k)
        np.testing.assert_array_equal(u1, u2)
        assert (i1.cost, i1.qp_iterations, i1.side_candidates) == (i2.cost, i2.qp_iterations, i2.side_candidates)
        for name in ("_Ain", "_G", "_offset", "_hi", "_hi_out", "_lo_out"):
            np.testing.assert_array_equal(getattr(be, name), getattr(be2, name), err_msg=name)
        x = det.A @ x + det.B @ u1 + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    assert calls[0] >= 30  # the one-pass path ran (at least one re-linearisation per step)


def test_the_scaled_zonotopes_program_on_piqp_matches_highs(monkeypatch):
    """The reduced set's linear program goes to PIQP; HiGHS, an independent solver, finds the same optimum of the
    12-state chain's program (objective within 1e-6 relative), and where PIQP does not solve, HiGHS takes over and
    the set still certifies."""
    import scipy.optimize as so

    import granmpc.reduced as R
    from granmpc.invariant import minimal_rpi
    from granmpc.study.reproduction.chain import chain_model

    m = chain_model(12)
    exact = minimal_rpi(m.Phi, m.disturbance, 1e-3).Z
    seen = {}
    lp, linprog = R._lp, so.linprog

    def recorded(cost, A_eq, b_eq, A_ub):
        x = lp(cost, A_eq, b_eq, A_ub)
        ref = linprog(cost, A_ub=A_ub, b_ub=np.zeros(A_ub.shape[0]), A_eq=A_eq, b_eq=b_eq, bounds=(0, None),
                      method="highs-ipm")
        seen["piqp"], seen["highs"] = float(cost @ x), float(ref.fun)
        return x

    monkeypatch.setattr(R, "_lp", recorded)
    fast = R.reduced_rpi(m.Phi, m.disturbance, None, exact)
    assert fast.form == "scaled zonotope" and fast.certificate <= 1.0
    assert seen["piqp"] == pytest.approx(seen["highs"], rel=1e-6)
    monkeypatch.setattr(R, "_lp", lambda *a: None)  # PIQP "fails": HiGHS solves it
    slow = R.reduced_rpi(m.Phi, m.disturbance, None, exact)
    assert slow.form == "scaled zonotope" and slow.certificate <= 1.0
    assert slow.support_ratio[1] == pytest.approx(fast.support_ratio[1], rel=1e-3)
