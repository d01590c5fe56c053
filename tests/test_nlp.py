"""The sequential-convex solution against the IPOPT reference NLP on recorded closed-loop states."""

import numpy as np
import pytest

pytest.importorskip("casadi", reason="the reference NLP needs the 'nlp' extra: pip install 'granmpc[nlp]'")

from granmpc.constraints import BoxObstacle, EllipseObstacle  # noqa: E402
from granmpc.solvers.reference import ReferenceNLP  # noqa: E402
from granmpc.study.paper import study_controller  # noqa: E402

RECORDED = (0, 6, 12, 16, 20, 24)


def _side(ob, P, k):
    """Which side of the obstacle each predicted position is on (per step)."""
    geo = ob.obstacle
    if isinstance(geo, EllipseObstacle):
        rel = P - geo.centers(k + ob.steps)
        # +-2: passing above / below the moving obstacle; +-1: ahead / behind it (|dy| < 0.5)
        return np.where(np.abs(rel[:, 1]) > 0.5, 2 * np.sign(rel[:, 1]), np.sign(rel[:, 0]))
    assert isinstance(geo, BoxObstacle)
    c, half = (geo.lower + geo.upper) / 2, (geo.upper - geo.lower) / 2
    d = (np.abs(P - c) - half)
    face = np.argmax(d, axis=1)
    return face * np.sign(P[np.arange(len(P)), face] - c[face])


@pytest.fixture(scope="module", params=["granularity", "single_rsmpc", "single_rmpc"])
def recorded(request, robot):
    """A closed loop of the SCP controller (default back-end); the states and warm starts it saw."""
    det = robot.models["detailed"]
    ctrl = study_controller(robot, request.param, "paper", solver="piqp")
    x = robot.initial_state.copy()
    rng = np.random.default_rng(7)
    out = []
    for k in range(max(RECORDED) + 1):
        guess = ctrl._x[ctrl._primal_shift] if ctrl._x is not None else np.zeros(ctrl.qp.n_variables)
        u, info = ctrl.step(x, k)
        assert info.feasible
        if k in RECORDED:
            out.append((k, x.copy(), guess, ctrl._x.copy(), info.cost))
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return ctrl, out


def test_scp_matches_ipopt_local_optimum(recorded):
    ctrl, states = recorded
    nlp = ReferenceNLP(ctrl)
    for k, x, guess, y_scp, cost in states:
        ref = nlp.solve(x, k, guess)  # IPOPT from the same warm start the SCP had
        assert ref.success, (k, ref.status)
        assert abs(cost - ref.objective) <= 0.01 * abs(ref.objective), (k, cost, ref.objective)
        for ob in ctrl.qp.obstacle_rows:
            np.testing.assert_array_equal(_side(ob, y_scp[ob.cols], k), _side(ob, ref.x[ob.cols], k))
        # the SCP plan satisfies the exact constraints the NLP imposes (up to the solver tolerance)
        g = np.asarray(nlp.solver.get_function("nlp_g")(y_scp, k)).ravel()[nlp.lin_rows.size:]
        assert g.min() >= -1e-6, (k, g.min())


def test_reference_rejects_unsupported_obstacles(robot):
    from granmpc.constraints import PolytopeObstacle
    from granmpc.controller import Controller

    h = robot.horizon("single_rmpc")
    tri = PolytopeObstacle([[1, 0], [0, 1], [-1, -1]], [12, 1, -11.5])
    with pytest.raises(ValueError, match="ellipse and box obstacles"):
        ReferenceNLP(Controller(h, [tri]))
