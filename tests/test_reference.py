"""The sequential-convex QP controller against the independent reference NLP (paper eq. modifiedocp, IPOPT).

The reference (:mod:`granmpc.solvers.reference`) is written from the horizon declaration, the
models, the obstacles and the tube sets, never from the QP's rows, so a formulation error of the QP
shows as a difference.  The agreement tolerances below were set from the closed loops of
``test_rmpc_matches_reference`` (both tightening modes, every step k = 3..24): objectives within
7.2e-5 relative (the QP's back-off of 1e-4 makes it slightly costlier), states within 1.9e-3 (5.8e-4
on the recorded steps; SCP tolerance 1e-3).
"""

import dataclasses

import numpy as np
import pytest

pytest.importorskip("casadi", reason="the reference NLP needs the 'nlp' extra: pip install 'granmpc[nlp]'")

from granmpc import Controller, Formulation, GaussianModel, LinearModel, Projection  # noqa: E402
from granmpc.constraints import EllipseObstacle, PolytopeObstacle  # noqa: E402
from granmpc.errors import ValidationError  # noqa: E402
from granmpc.horizon import Cost, Horizon, Segment  # noqa: E402
from granmpc.sets import Box, HullSum, Polytope, Zonotope  # noqa: E402
from granmpc.solvers.reference import ReferenceNLP, compare  # noqa: E402
from granmpc.study.reproduction.config import DEFAULT_ELLIPSE_MARGIN  # noqa: E402
from granmpc.study.reproduction.paper import study_controller, study_tightening  # noqa: E402
from granmpc.tightening import RobustTightening  # noqa: E402

OBJECTIVE_TOL = 1e-3  #: relative objective difference
STATE_TOL = 1e-2  #: largest nominal state difference
CONSTRAINT_TOL = 1e-6  #: the controller's plan on the reference's exact constraints
#: recorded closed-loop states; k = 0..2 are left out: from the "hold" cold start the SCP keeps p_y = 0
#: behind the moving obstacle (the halfspace normal is horizontal there), a stationary point of the
#: exact NLP that IPOPT leaves (objective 0.2-1.2 % lower, plans up to 1.7 m apart)
RECORDED = (3, 6, 10, 14, 18, 24)
#: robust ellipse margin of the `paper` mode in these tests: the study's (the tolerances above hold at 0.3 as well)
MARGIN = DEFAULT_ELLIPSE_MARGIN


def _closed_loop(robot, ctrl, last: int, *others):
    """States and step infos of a closed loop of ``ctrl`` (seeded disturbance), ``others`` stepped alongside."""
    det = robot.models["detailed"]
    x = robot.initial_state.copy()
    rng = np.random.default_rng(7)
    out = []
    for k in range(last + 1):
        u, info = ctrl.step(x, k)
        assert info.feasible, (k, info.status)
        out.append((k, x.copy(), info, [o.step(x, k)[1] for o in others]))
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return out


def _reference(robot, horizon, mode: str) -> ReferenceNLP:
    tt = study_tightening(robot, mode, MARGIN if mode == "paper" else None)
    robust = None if tt is None else {j: tt for j, s in enumerate(horizon.segments) if s.kind == "robust"}
    return ReferenceNLP(horizon, robot.obstacles, tightening=robust)


def _sides(nlp, plan, k):
    """Which side of every obstacle each planned position is on: {(segment, obstacle): (N_j + 1,) codes}."""
    out = {}
    for j, (seg, p) in enumerate(zip(nlp.horizon.segments, plan)):
        for ob in nlp.obstacles:
            if not set(ob.coordinates) <= set(seg.model.state_names):
                continue
            P = np.asarray(p.states)[:, seg.model.state_index(ob.coordinates)]
            if isinstance(ob, EllipseObstacle):
                rel = P - ob.centers(k + nlp.horizon.starts[j] + np.arange(P.shape[0]))
                # +-2: above / below the moving obstacle; +-1: ahead / behind it (|dy| < 0.5)
                code = np.where(np.abs(rel[:, 1]) > 0.5, 2 * np.sign(rel[:, 1]), np.sign(rel[:, 0]))
            else:
                c, half = (ob.lower + ob.upper) / 2, (ob.upper - ob.lower) / 2
                face = np.argmax(np.abs(P - c) - half, axis=1)
                code = (face + 1) * np.sign(P[np.arange(len(P)), face] - c[face])
            out[j, ob.name] = code
    return out


def _check_agreement(nlp, info, x, k):
    """The agreement check: IPOPT from the controller's plan; objectives, plans, sides, exact constraints."""
    ref = nlp.solve(x, k, info.plan)
    assert ref.success, (k, ref.status)
    c = compare(info, ref)
    assert abs(c.objective_difference) <= OBJECTIVE_TOL, (k, info.cost, ref.objective, c.objective_difference)
    assert c.max_state_difference <= STATE_TOL, (k, c.state_differences)
    ours, theirs = _sides(nlp, info.plan, k), _sides(nlp, ref.plan, k)
    for key in ours:
        np.testing.assert_array_equal(ours[key], theirs[key], err_msg=str((k, key)))
    values = nlp.constraint_values(info.plan, k, x)
    worst = min(values, key=values.get)
    assert values[worst] >= -CONSTRAINT_TOL, (k, worst, values[worst])


# ---------------------------------------------------------------------------- 1. where the QP follows the paper
@pytest.mark.parametrize("mode", ["paper", "computed"])
def test_rmpc_matches_reference(robot, mode):
    ctrl = study_controller(robot, "single_rmpc", mode, MARGIN, solver="piqp")
    nlp = _reference(robot, ctrl.horizon, mode)
    for k, x, info, _ in _closed_loop(robot, ctrl, max(RECORDED)):
        if k not in RECORDED:
            continue
        assert info.cost == pytest.approx(nlp.objective(info.plan), rel=1e-9)  # the QP's cost is the paper's
        _check_agreement(nlp, info, x, k)


def _chain(disturbance, kind: str) -> Horizon:
    """A triple integrator (coupled tube: no H-representation) in the chains the robot does not use."""
    A = np.array([[1, 0.1, 0], [0, 1, 0.1], [0, 0, 1.0]])
    B = np.array([[0.0], [0.0], [0.1]])
    K = np.array([[10.0, 11.0, 5.0]])
    names = ("p", "v", "a")
    X3, X2 = Box([-np.inf, -0.35, -2], [np.inf, 0.35, 2]), Box([-np.inf, -0.35], [np.inf, 0.35])
    U, R = Box([-3.0], [3.0]), Box([-1.0], [1.0])
    c3 = Cost(np.diag([1.0, 0.1, 0.1]), [[0.1]], reference=[1.0, 0, 0])
    c2, c1 = Cost(np.diag([1.0, 0.1]), [[0.1]], reference=[1.0, 0]), Cost([[1.0]], [[0.1]], reference=[1.0])
    det = LinearModel(A, B, gain=K, state_names=names, name="detailed", disturbance=disturbance)
    g3 = GaussianModel(A, B, gain=K, G=np.eye(3), noise_cov=1e-3 * np.eye(3), state_names=names, name="g3")
    g2 = GaussianModel(A[:2, :2], [[0.0], [0.1]], gain=[[5.0, 5.0]], G=np.eye(2), noise_cov=1e-3 * np.eye(2),
                       state_names=names[:2], name="g2")
    g1 = GaussianModel([[1.0]], [[0.1]], gain=[[3.0]], G=np.eye(1), noise_cov=1e-3 * np.eye(1),
                       state_names=names[:1], name="g1")
    if kind == "robust":
        return Horizon([Segment(det, 8, "robust", c3, X3, U, R)])
    if kind == "stochastic first":
        return Horizon([Segment(g3, 8, "stochastic", c3, X3, U, R)], risk=0.9)
    # robust -> stochastic -> stochastic: the second covariance starts from the first's, mapped
    return Horizon([Segment(det, 4, "robust", c3, X3, U, R), Segment(g2, 4, "stochastic", c2, X2, U, R),
                    Segment(g1, 4, "stochastic", c1, Box([-np.inf], [0.6]), U, R)],
                   [Projection(np.eye(3, 4), det, g2), Projection(np.eye(2, 3), g2, g1)], risk=0.9)


@pytest.mark.parametrize("kind", ["robust", "stochastic first", "robust, stochastic, stochastic"])
@pytest.mark.parametrize("disturbance", [Box.symmetric([0.01] * 3),
                                         Polytope(np.vstack([np.eye(3), -np.eye(3), np.ones((1, 3))]),
                                                  np.r_[np.full(6, 0.01), 0.015])], ids=["box", "polytope"])
def test_reference_matches_qp_on_convex_chains(disturbance, kind):
    """No obstacles: the QP is the OCP itself; lifted zonotope / HullSum tubes, chance rows, rates, chains."""
    h = _chain(disturbance, kind)
    nlp = ReferenceNLP(h)
    if h.segments[0].kind == "robust":  # the tube needs a lifting: no H-representation of Z
        Z = RobustTightening.compute(h.segments[0].model).Z
        assert isinstance(Z, HullSum) or (isinstance(Z, Zonotope) and Z.to_polytope() is None)
    x0 = np.array([0.0, 0.3, 0.0])
    # the exact tube (the reference's; "auto" would pick the reduced Z' for this 3-state coupled tube)
    _, info = Controller(h, (), solver="piqp", formulation=Formulation(tube_set="exact")).step(x0, 0)
    ref = nlp.solve(x0, 0, info.plan)
    assert ref.success
    c = compare(info, ref)
    assert abs(c.objective_difference) <= OBJECTIVE_TOL and c.max_state_difference <= STATE_TOL, c
    values = nlp.constraint_values(info.plan, 0, x0)
    assert min(values.values()) >= -CONSTRAINT_TOL, values
    active = nlp.constraint_values(ref.plan, 0, x0)
    assert all(abs(active[f"state[{j}]"]) <= 1e-6 for j in range(len(h.segments)))  # every segment's bounds bind


# ---------------------------------------------------------------------------- 2. where today's QP deviates
def test_rsmpc_switching_input_cost_counted_once(robot):
    ctrl = study_controller(robot, "single_rsmpc", "paper", MARGIN, solver="piqp")
    nlp = _reference(robot, ctrl.horizon, "paper")
    k, x, info, _ = _closed_loop(robot, ctrl, 6)[-1]
    assert info.cost == pytest.approx(nlp.objective(info.plan), rel=1e-9)


#: a state where the robust bound on u_Ns binds: reversing at 2 m/s, the plan accelerates at the bound
#: through the robust segment and the paper's optimum still wants |u_Ns| = 3 (the bound of V) at Ns
REVERSING = np.array([0.0, -2.0, 0.0, 0.0])


def test_switching_input_wants_more_than_robust_bound(robot):
    """Precondition of the next test (reference only): at REVERSING the paper's u_Ns exceeds the robust 1.73."""
    nlp = _reference(robot, robot.horizon("single_rsmpc"), "paper")
    ref = nlp.solve(REVERSING, 0)
    assert ref.success
    assert ref.plan[1].inputs[0, 0] == pytest.approx(3.0, abs=1e-6)  # v_Ns = u_Ns at the bound of V


def test_rsmpc_switching_input_not_robustly_bounded(robot):
    ctrl = study_controller(robot, "single_rsmpc", "paper", MARGIN, solver="piqp")
    nlp = _reference(robot, ctrl.horizon, "paper")
    _, info = ctrl.step(REVERSING, 0)
    _check_agreement(nlp, info, REVERSING, 0)


def test_stochastic_ellipse_active_at_recorded_state(robot):
    """Precondition of the next test (reference only): the stochastic ellipse constraint binds at k = 6."""
    ctrl = study_controller(robot, "granularity", "paper", MARGIN, solver="piqp")
    nlp = _reference(robot, ctrl.horizon, "paper")
    k, x, info, _ = _closed_loop(robot, ctrl, 6)[-1]
    ref = nlp.solve(x, k, info.plan)
    assert ref.success
    assert abs(nlp.constraint_values(ref.plan, k, x)["obstacle[1] moving obstacle"]) <= 1e-6


def test_granularity_stochastic_ellipse_follows_paper(robot):
    ctrl = study_controller(robot, "granularity", "paper", MARGIN, solver="piqp")
    nlp = _reference(robot, ctrl.horizon, "paper")
    k, x, info, _ = _closed_loop(robot, ctrl, 6)[-1]
    _check_agreement(nlp, info, x, k)


# ---------------------------------------------------------------------------- 3. planted errors are caught
def _caught(nlp, info, x, k) -> dict:
    """What the comparison sees for a controller plan: differences beyond tolerance and violated constraints."""
    ref = nlp.solve(x, k, info.plan)
    assert ref.success
    c = compare(info, ref)
    values = nlp.constraint_values(info.plan, k, x)
    return {"objective": abs(c.objective_difference) > OBJECTIVE_TOL, "states": c.max_state_difference > STATE_TOL,
            "violated": {g: v for g, v in values.items() if v < -CONSTRAINT_TOL}, "comparison": c}


def test_planted_wrong_input_matrix_is_caught(robot):
    """B[1, 0] scaled by 1.1 in the controller's detailed model.

    Checked at k = 3, while the plan still accelerates at the robust input bound (a_x = 1.73): the
    error is 0.1 * B[1, 0] * a_x = 0.0346 m/s per step (it vanishes while cruising, k = 6..18, a_x = 0).
    """
    tt = study_tightening(robot, "paper", MARGIN)
    h = robot.horizon("single_rmpc")
    det = h.segments[0].model
    B = det.B.copy()
    B[1, 0] *= 1.1
    wrong = LinearModel(det.A, B, gain=det.gain, state_names=det.state_names, input_names=det.input_names,
                        name=det.name, disturbance=det.disturbance)
    h_wrong = Horizon([dataclasses.replace(h.segments[0], model=wrong)], risk=h.risk)
    ctrl = Controller(h, robot.obstacles, tightening={0: tt}, solver="piqp")
    bad = Controller(h_wrong, robot.obstacles, tightening={0: tt}, solver="piqp")
    nlp = _reference(robot, h, "paper")
    k, x, info, (info_bad,) = _closed_loop(robot, ctrl, 3, bad)[-1]
    _check_agreement(nlp, info, x, k)  # the true model agrees at this state
    seen = _caught(nlp, info_bad, x, k)
    assert seen["states"] and seen["comparison"].max_state_difference > 0.03  # measured 0.0345
    assert seen["violated"].get("dynamics[0]", 0.0) == pytest.approx(-0.1 * 0.2 * 1.73, abs=1e-3)


def test_planted_halved_robust_margin_is_caught(robot):
    """The controller gets Z / 2 (computed tightening), the reference the true Z.

    Checked at k = 6, cruising at the tightened velocity bound 3 - h_Z(e_vx) (and earlier at the
    tightened input bound): with Z / 2 the plan runs at the bound of the halved margin.
    """
    h = robot.horizon("single_rmpc")
    res = RobustTightening.compute(h.segments[0].model)
    ctrl = Controller(h, robot.obstacles, solver="piqp")
    bad = Controller(h, robot.obstacles, tightening={0: RobustTightening(res.Z.scale(0.5), res.rpi)}, solver="piqp")
    nlp = _reference(robot, h, "computed")
    k, x, info, (info_bad,) = _closed_loop(robot, ctrl, 6, bad)[-1]
    _check_agreement(nlp, info, x, k)
    seen = _caught(nlp, info_bad, x, k)
    assert seen["objective"] and seen["states"]  # measured: objective -1.45 %, plans 0.28 apart
    half_margin = 0.5 * res.Z.support(np.eye(4)[1])  # the half of the v_x margin the controller dropped
    assert seen["violated"]["state[0]"] == pytest.approx(-half_margin, abs=1e-3)  # measured -0.0815


# ---------------------------------------------------------------------------- 4. input validation
def test_reference_rejects_unsupported_obstacles(robot):
    tri = PolytopeObstacle([[1, 0], [0, 1], [-1, -1]], [12, 1, -11.5], name="triangle", coordinates=("px", "py"))
    with pytest.raises(ValidationError, match="PolytopeObstacle 'triangle'"):
        ReferenceNLP(robot.horizon("single_rmpc"), [tri])


def test_reference_settings_and_warm_start(robot):
    """Pinned IPOPT settings; a previous result is shifted one step as the warm start."""
    nlp = ReferenceNLP(robot.horizon("granularity"), robot.obstacles, ipopt_options={"max_iter": 500})
    assert nlp.settings == {"tol": 1e-8, "max_iter": 500, "print_level": 0}
    first = nlp.solve(robot.initial_state, 0)
    shifted = first.shifted()
    np.testing.assert_array_equal(shifted[1].states[:-1], first.plan[1].states[1:])
    np.testing.assert_array_equal(shifted[1].states[-1], first.plan[1].states[-1])
    x1 = first.plan[0].states[1]
    again = nlp.solve(x1, 1, first)
    assert first.success and again.success and again.iterations < first.iterations
