"""The recovery phase (elastic rows, penalty convex-concave procedure), relaxed plans and out-of-range states."""

import numpy as np
import pytest

from granmpc import FAILED_STATUSES, Iterations, NotFiniteError, Status
from granmpc.controller import RELAXED_STATUSES
from granmpc.qp.elastic import ElasticQP
from granmpc.recovery import Recovery
from granmpc.settings import STATE_RANGE
from granmpc.solvers.reference import ReferenceNLP, have_casadi
from granmpc.study.reproduction.bench import _steps
from granmpc.study.reproduction.paper import study_controller, study_tightening
from granmpc.study.scenario import load_scenario


def _pass_state(robot, k: int = 14, seed: int = 3):
    ctrl = study_controller(robot, "granularity")
    det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(seed)
    for j in range(k):
        u, _ = ctrl.step(x, j)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return x


# ---------------------------------------------------------------------------------------------- out of range
@pytest.mark.parametrize("name", ["robot_paper", "vehicle_overtaking"])
def test_no_exception_for_any_finite_state(name):
    """Any finite state gets a status: beyond STATE_RANGE the named status out_of_range and an input in U (measured
    before: ZeroDivisionError at (1e200, 0, 0, 0) on both systems); non-finite states keep raising."""
    scen = load_scenario(name)
    method = next(iter(scen.methods))
    ctrl = scen.controller(method)
    U = ctrl.horizon.segments[0].input_set
    nx = ctrl.model.nx
    for magnitude in (1e11, 1e13, 1e100, 1e200, 1e300, 1.7e308):
        for i in range(nx):
            for sign in (1, -1):
                x = np.zeros(nx)
                x[i] = sign * magnitude
                ctrl.reset()
                u, info = ctrl.step(x, 3)
                assert np.all(np.isfinite(u)) and U.contains(u, tol=1e-9), (magnitude, i, u)
                if magnitude > STATE_RANGE:
                    assert info.status is Status.OUT_OF_RANGE and info.status in FAILED_STATUSES
                    assert ctrl.model.state_names[i] in info.message
    with pytest.raises(NotFiniteError):
        ctrl.step(np.full(nx, np.nan), 0)


# ---------------------------------------------------------------------------------------------- the elastic QP
def test_the_elastic_penalty_is_exact_at_a_feasible_linearisation(robot):
    """At the linearisation of a converged plan the elastic QP with a large penalty has zero slack and the QP's own
    optimum (an exact penalty: Lipp & Boyd 2016); its measure of the QP's solution finds no violated row."""
    ctrl = study_controller(robot, "granularity", side_choice=False, solver="piqp")
    x = _pass_state(robot)
    ctrl.step(x, 14)
    _, info = ctrl.step(x, 14)  # a second step at the same state: its linearisation is the converged plan's
    qp, sol = ctrl.qp, ctrl.solution
    el = ElasticQP(qp)
    at = el.measure(sol)
    assert at.robust_violation <= qp.backoff and at.chance_violation == 0.0 and at.feasible(qp.backoff)
    res = el.solve(1e4)
    assert res.feasible(qp.backoff)
    assert qp.objective(res.x) == pytest.approx(qp.objective(sol), rel=1e-5)



def _infeasible_linearisation(robot, solver: str):
    """The QP of a granularity controller on ``solver`` after its first step at the start, its rows written at that
    plan's points moved through the moving obstacle (a linearisation the ordinary QP cannot meet)."""
    ctrl = study_controller(robot, "granularity", side_choice=False, solver=solver)
    x = robot.initial_state.copy()
    ctrl.step(x, 0)
    qp = ctrl.qp
    pts = qp.flat_positions(ctrl.solution).reshape(-1, 2) + np.array([0.0, -6.0])  # through the obstacle, below
    qp.set_initial_state(x)
    qp.write_rows(pts.ravel(), 0)
    return qp


@pytest.mark.parametrize("solver", ["piqp", "daqp"])
def test_the_elastic_qp_matches_an_independent_solve_with_its_slacks_as_rows(robot, solver):
    """At an infeasible linearisation (a side start pushed through the moving obstacle) the elastic QP — on PIQP its
    slacks bounded as PIQP's own variable bounds, on DAQP the rows soft as DAQP's own soft constraints (their weights
    per unit of violation, no slack variable) — has the optimum of the same problem written out independently,
    slacks ``s >= 0`` as rows, solved by Clarabel: objective within 1e-6 relative, the same robust and chance
    violations."""
    import clarabel
    import scipy.sparse as sp

    qp = _infeasible_linearisation(robot, solver)
    el = ElasticQP(qp)
    assert el.native == (solver == "daqp")
    tau = 10.0
    res = el.solve(tau)
    assert res.x is not None and res.chance_violation > 0  # a linearisation the ordinary QP cannot meet
    # the same elastic QP from the QP's rows: min 1/2 y'Py + q'y + w's  s.t.  l <= A y - c s <= u (slack rows only),
    # s >= 0; the slack coefficients and weights as the module docstring states them
    n, rows = qp.n_variables, el._slack_rows
    sigma = el._sigmas()
    coef = el._sign * np.where(el._robust_slack, 1.0, sigma)
    scale = 1.0 / min(1.0, max(float(sigma[el._n_robust:].min(initial=1.0)), 1e-3))
    w = np.where(el._robust_slack, el.robust_weight * tau * scale, tau)
    ns = rows.size
    S = sp.csc_matrix((coef, (rows, np.arange(ns))), shape=(qp.n_constraints, ns))
    A = sp.hstack([qp.A, S]).tocsc()
    P = sp.block_diag([qp.P, sp.identity(ns) * 1e-6]).tocsc()
    q = np.concatenate([qp.q, w])
    eq = np.isfinite(qp.l) & (qp.l == qp.u)
    up, lo = ~eq & np.isfinite(qp.u), ~eq & np.isfinite(qp.l)
    G = sp.vstack([A[eq], A[up], -A[lo], sp.hstack([sp.csc_matrix((ns, n)), -sp.identity(ns)])]).tocsc()
    h = np.concatenate([qp.l[eq], qp.u[up], -qp.l[lo], np.zeros(ns)])
    cones = [clarabel.ZeroConeT(int(eq.sum())), clarabel.NonnegativeConeT(int(up.sum() + lo.sum() + ns))]
    settings = clarabel.DefaultSettings()
    settings.verbose, settings.tol_gap_abs, settings.tol_gap_rel = False, 1e-10, 1e-10
    ref = clarabel.DefaultSolver(sp.triu(P).tocsc(), q, G, h, cones, settings).solve()
    y = np.asarray(ref.x)[:n]
    objective = lambda v, s: 0.5 * v @ (qp.P @ v) + qp.q @ v + w @ s + 0.5e-6 * s @ s  # noqa: E731
    s_ref = np.asarray(ref.x)[n:]
    Ay = qp.A @ res.x
    s_el = np.maximum(np.where(el._sign < 0, Ay[rows] - qp.u[rows], qp.l[rows] - Ay[rows]), 0.0) / np.abs(coef)
    assert objective(res.x, s_el) == pytest.approx(objective(y, s_ref), rel=1e-6)
    check = el.measure(y)
    assert check.chance_violation == pytest.approx(res.chance_violation, rel=1e-3, abs=1e-6)
    assert check.robust_violation == pytest.approx(res.robust_violation, abs=1e-6)

def test_a_failed_solve_on_the_soft_rows_goes_to_the_slack_form(robot, monkeypatch):
    """Where DAQP's soft rows give no solution (here: its iteration limit), that elastic QP is solved in the slack form
    on PIQP instead: the same solution as the slack form's own, the failure named in its message."""
    from granmpc.solvers import QPResult, QPStatus
    from granmpc.solvers.condensed import DAQPBackend

    qp = _infeasible_linearisation(robot, "daqp")
    slack = ElasticQP(qp)
    slack.native = False
    want = slack.solve(10.0)
    failed = QPResult(np.full(qp.n_variables, np.nan), np.zeros(0), QPStatus.MAX_ITER, 2000, np.nan, 0.0,
                      message="DAQP exit flag -4")
    monkeypatch.setattr(DAQPBackend, "solve_soft", lambda self, *a, **kw: failed)
    el = ElasticQP(qp)
    assert el.native
    got = el.solve(10.0)
    assert got.x is not None and "exit flag -4" in got.message
    np.testing.assert_allclose(got.x, want.x, atol=1e-9)
    assert got.chance_violation == pytest.approx(want.chance_violation)


def test_recovery_settings_are_checked():
    with pytest.raises(ValueError, match="iterations"):
        Recovery(iterations=0)
    for bad in ({"iterations": 3.5}, {"candidate_iterations": "2"}, {"relaxed_plans": "no"}, {"growth": "2"}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            Recovery(**bad)
    assert Recovery(iterations=np.int64(4), candidate_iterations=2.0).iterations == 4
    with pytest.raises(ValueError, match="growth"):
        Recovery(growth=0.5)
    with pytest.raises(ValueError, match="allowed keys"):
        Recovery.of({"iteration": 3})
    assert Recovery.of(False) is None and Recovery.of(True) == Recovery()


# ---------------------------------------------------------------------------------------------- relaxed plans
@pytest.mark.skipif(not have_casadi(), reason="checks the plan with the reference NLP (extra granmpc[nlp])")
def test_a_relaxed_plan_keeps_every_robust_row(robot):
    """At p = 0.9999 a fresh controller mid-pass finds no plan that keeps every chance row: it returns a relaxed plan
    (never counted as feasible) that meets the reference's exact robust, hard and initial constraints, and reports
    the violation in standard deviations and the implied per-row probability; with relaxed plans off the step is a
    failed one."""
    x = _pass_state(robot)
    scen = robot.with_overrides([("scenario.risk", 0.9999)])
    ctrl = study_controller(scen, "granularity")
    _, info = ctrl.step(x, 14)
    assert info.status is Status.RELAXED and info.status in RELAXED_STATUSES and not info.feasible
    assert info.chance_violation > 0 and 0 < info.largest_chance_slack <= info.chance_violation
    assert 0.5 < info.implied_risk < 0.9999 and "relaxed plan" in info.message
    tt = study_tightening(scen, "paper")
    robust = {j: tt for j, s in enumerate(ctrl.horizon.segments) if s.kind == "robust"}
    values = ReferenceNLP(ctrl.horizon, scen.obstacles, tightening=robust).constraint_values(info.plan, 14, x)
    first = {name: v for name, v in values.items() if name.endswith("[0]") or "[0] " in name or name == "initial"}
    assert {"state[0]", "initial", "dynamics[0]"} <= set(first) and any(n.startswith("obstacle[0]") for n in first)
    assert min(first.values()) >= -1e-6, first  # the robust segment: every row holds
    assert min(v for n, v in values.items() if n.startswith("obstacle[1]")) < 0  # a chance row does not
    off = study_controller(scen, "granularity", recovery={"relaxed_plans": False})
    _, info = off.step(x, 14)
    assert info.status in FAILED_STATUSES and "relaxed plans are off" in info.message


def test_a_stalled_side_recovery_is_given_up_once_a_plan_keeps_every_row(robot, monkeypatch):
    """The bench's fresh step (granularity R+SMPC, N = 20, k = 0): several side-choice starts recover to a chance
    violation that stops falling while the penalty grows, and end relaxed, of no use beside the plans that keep every
    row.  Given up at that stall, they take fewer elastic QPs; the chosen plan is the same to the last bit."""
    import granmpc.controller as controller
    from granmpc.qp import elastic

    def fresh_step(give_up: bool):
        solves = []
        real = elastic.ElasticQP.solve
        monkeypatch.setattr(elastic.ElasticQP, "solve", lambda self, *a, **kw: solves.append(1) or real(self, *a, **kw))
        if not give_up:
            inner = controller.recover
            monkeypatch.setattr(controller, "recover", lambda *a, **kw: inner(*a, **{**kw, "relaxed_useless": False}))
        ctrl = study_controller(robot, "granularity")
        u, info = ctrl.step(robot.initial_state, 0)
        monkeypatch.undo()
        return u, info, ctrl.solution, len(solves)

    u_off, info_off, plan_off, solves_off = fresh_step(False)
    u_on, info_on, plan_on, solves_on = fresh_step(True)
    assert info_on.status is Status.OPTIMAL and info_on.chosen_start == info_off.chosen_start
    assert np.array_equal(u_on, u_off) and np.array_equal(plan_on, plan_off)
    assert solves_on <= solves_off - 3, (solves_on, solves_off)


# ---------------------------------------------------------------------------------------------- the iterations
def test_where_no_recovery_runs_the_iterations_are_bit_for_bit_the_same(robot):
    """Two controllers with the same first plan (made without the recovery), one with the recovery phase from then on:
    at every step where it did not run, the same input to the last bit."""
    on, off = (study_controller(robot, "granularity", recovery=False) for _ in range(2))
    det, rng = robot.models["detailed"], np.random.default_rng(7)
    x = robot.initial_state.copy()
    u0, _ = on.step(x, 0)
    assert np.array_equal(u0, off.step(x, 0)[0])
    on.recovery = Recovery()
    x = det.A @ x + det.B @ u0 + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    for k in range(1, 40):
        u, info = on.step(x, k)
        v, _ = off.step(x, k)
        assert not info.recovered and np.array_equal(u, v), k
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)


def test_a_long_stochastic_segment_no_longer_strands_the_controller(robot):
    """Granularity R+SMPC at N = 40 (Ns = 7, Nl = 33), the bench's episode 0: 30 of 40 steps fell back before the
    recovery phase (the plan kept its stochastic points in a gap the robust tightening closes); now every step has a
    fresh plan. Without the recovery phase, the fresh controller's starts from the unobstructed plan alone also
    keep this loop from falling back (measured: no fallback step); without both it falls back as before."""
    from granmpc.sides import SideChoice

    det = robot.models["detailed"]
    counts = {}
    for recovery, unobstructed in ((True, True), (False, True), (False, False)):
        ctrl = study_controller(robot, "granularity", steps=_steps("granularity", 40), recovery=recovery,
                                side_choice=SideChoice(unobstructed=unobstructed))
        x, rng = robot.initial_state.copy(), np.random.default_rng(0)
        fell = relaxed = 0
        for k in range(40):
            u, info = ctrl.step(x, k)
            fell += info.status in FAILED_STATUSES
            relaxed += info.status in RELAXED_STATUSES
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        counts[recovery, unobstructed] = (fell, relaxed)
    assert counts[True, True] == (0, 0), counts
    assert counts[False, True] == (0, 0), counts
    assert counts[False, False][0] > 10, counts


# ---------------------------------------------------------------------------------------------- the counters
def test_relaxed_steps_are_counted_apart_and_never_as_feasible():
    """Every counter counts relaxed steps apart from the fallback steps: the record's, the bench's, the sweep's."""
    from granmpc.simulate import StepCounts
    from granmpc.study.reproduction.bench import _stats
    from granmpc.study.sweep_data import POINT_COLUMNS

    statuses = ["optimal", "relaxed", "fallback", "no_plan", "out_of_range", "relaxed", "stalled"]
    rec = StepCounts()
    rec.status, rec.qp_status = np.array(statuses), np.array(["solved"] * len(statuses))
    assert (rec.fallback_steps, rec.relaxed_steps) == (3, 2)
    assert not Status.RELAXED.feasible and Status.RELAXED not in FAILED_STATUSES
    planned = [Status(s).feasible for s in statuses]
    out = _stats([1e-3] * 7, [1] * 7, [1] * 7, {}, planned, None, statuses, [False, True] + [False] * 5)
    assert (out["fallback_steps"], out["relaxed_steps"], out["recovered_steps"]) == (3, 2, 1)
    assert "relaxed_steps" in POINT_COLUMNS and "fallback_steps" in POINT_COLUMNS


@pytest.mark.parametrize("solver, form", [("daqp", "soft rows"), ("piqp", "slack form")])
def test_the_controller_says_how_its_elastic_qp_is_solved(robot, solver, form):
    """``Controller.elastic_form``: DAQP's soft rows on DAQP, the slack form on PIQP; none without the recovery."""
    assert study_controller(robot, "granularity", solver=solver).elastic_form == form
    off = study_controller(robot, "granularity", solver=solver, iterations=Iterations(recovery=False))
    assert off.elastic_form is None
