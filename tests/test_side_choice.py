"""The global choice of each obstacle's side: labels, starts, the choice itself, and the multi-start check."""

import re
from pathlib import Path

import numpy as np
import pytest

from granmpc import BoxObstacle, Controller, EllipseObstacle, Formulation, Iterations, SideChoice
from granmpc.errors import ValidationError
from granmpc.sides import closeness, pushed, side_label

TANGENT = Formulation(chance_obstacles="tangent")
EVERY_STEP = Iterations(side_choice={"recheck_steps": 1})  #: the sides weighed at every step

README = Path(__file__).resolve().parents[1] / "README.md"
ELL = EllipseObstacle([0.0, 0.0], [1.0, 2.0], velocity=[1.0, 0.0], dt=1.0, coordinates=("a", "b"))
BOX = BoxObstacle([2.0, -1.0], [4.0, 1.0], coordinates=("a", "b"))


def test_side_labels_name_the_faces_passed_in_order():
    steps = np.zeros(5)
    above = np.array([[-3, 0.5], [-1.5, 1], [0, 2.5], [1.5, 1], [3, 0.2]])  # behind, over the top, ahead
    assert side_label(ELL, above, steps) == "-a +b +a"
    assert side_label(ELL, np.array([[-3, 0.0], [-2, 0.0]]), np.zeros(2)) == "-a"  # waits behind
    assert side_label(BOX, np.array([[1.0, -3.0], [3.0, -1.5], [5.0, -3.0]]), np.zeros(3)) == "-b"  # below
    # never beside a face (diagonal only): the half-axis of the closest approach
    assert side_label(BOX, np.array([[0.0, 3.0], [1.5, 2.0]]), np.zeros(2)) == "+b"
    # the obstacle moves: the same point is behind it later
    assert side_label(ELL, np.array([[0.0, 0.0]]), np.array([3])) == "-a"


def test_pushed_points_lie_on_the_side_and_keep_the_other_axis():
    pts = np.array([[0.2, 0.1], [-3.0, 0.0], [1.5, 5.0]])
    up = pushed(ELL, pts, np.zeros(3), axis=1, sign=1, clearance=1.1)
    np.testing.assert_allclose(up, [[0.2, 2.2], [-3.0, 2.2], [1.5, 5.0]])  # 1.1 * b = 2.2; beyond stays
    back = pushed(ELL, pts, np.array([0, 0, 2]), axis=0, sign=-1, clearance=1.1)
    np.testing.assert_allclose(back, [[-1.1, 0.1], [-3.0, 0.0], [0.9, 5.0]])  # centre at a = 2 on step 2
    np.testing.assert_allclose(closeness(BOX, np.array([[3.0, 0.0], [7.0, 0.5]]), np.zeros(2)), [0.0, 4.0])


def test_side_choice_settings_are_validated():
    assert SideChoice.of(True) == SideChoice() and SideChoice.of(False) is None
    assert SideChoice.of({"max_obstacles": 1}).max_obstacles == 1
    for bad, match in (({"max_obstacles": 0}, "max_obstacles"), ({"reach": -1.0}, "reach"),
                       ({"hysteresis": 1.0}, "hysteresis"), ("yes", "side_choice must be")):
        with pytest.raises(ValidationError, match=match):
            SideChoice.of(bad)


def _readme_controller():
    code = re.search(r"## Python API\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - the README's own example
    return ns["ctrl"]


def test_the_single_start_stays_behind_and_the_side_choice_passes():
    """From rest straight behind the moving obstacle the single start converges behind it (the halfspace normal
    is horizontal there); the side choice finds the plan over the top, about 5 % cheaper."""
    ctrl = _readme_controller()
    single = Controller(ctrl.horizon, ctrl.obstacles, formulation=TANGENT, iterations=Iterations(side_choice=False))
    chosen = Controller(ctrl.horizon, ctrl.obstacles, formulation=TANGENT)
    _, a = single.step(np.zeros(4), 0)
    _, b = chosen.step(np.zeros(4), 0)
    assert a.sides == {"ellipse": "-px"} and a.side_candidates == 0
    # 2 sides x 2 axes of one obstacle, from the cold start's points and from the unobstructed plan's
    assert "+py" in b.sides["ellipse"].split() and b.side_candidates == 8
    assert b.cost < 0.96 * a.cost
    assert b.scp_iterations > a.scp_iterations  # every start's effort is counted


def test_the_side_choices_part_of_a_step_is_counted_apart_from_its_own_start():
    """``StepInfo.side_scp_iterations`` is the side choice's part of the step: the rest is the step's own start,
    which at a fresh controller's state is exactly a single start's run (the same cold start, the same QPs); on a step
    where the sides are not weighed the part is 0; the side choice's time is part of the step's."""
    ctrl = _readme_controller()
    single = Controller(ctrl.horizon, ctrl.obstacles, formulation=TANGENT, iterations=Iterations(side_choice=False))
    chosen = Controller(ctrl.horizon, ctrl.obstacles, formulation=TANGENT)
    _, a = single.step(np.zeros(4), 0)
    _, b = chosen.step(np.zeros(4), 0)
    assert a.side_scp_iterations == 0 and a.side_time == 0.0 and a.side_cpu_time == 0.0
    assert b.side_scp_iterations > 0
    assert b.scp_iterations - b.side_scp_iterations == a.scp_iterations
    assert a.chosen_start == "own" and b.chosen_start == "side"  # the plan over the top: a side-choice start's
    assert 0.0 < b.side_time <= b.solve_time
    u, x = b.input, np.zeros(4)
    for k in range(1, 4):  # following its own plan, before the recheck is due: no side weighed
        x = ctrl.horizon.segments[0].model.A @ x + ctrl.horizon.segments[0].model.B @ u
        u, info = chosen.step(x, k)
        assert info.side_candidates == 0 and info.side_scp_iterations == 0, k


def test_hysteresis_keeps_the_incumbent():
    """A candidate must be cheaper by more than the hysteresis: at 10 % the single start's plan is kept."""
    ctrl = _readme_controller()
    lazy = Controller(ctrl.horizon, ctrl.obstacles, formulation=TANGENT,
                      iterations=Iterations(side_choice={"hysteresis": 0.1}))
    _, info = lazy.step(np.zeros(4), 0)
    assert info.sides == {"ellipse": "-px"} and info.side_candidates == 8


@pytest.mark.slow
@pytest.mark.parametrize("margin", [0.3, 0.7])
def test_side_choice_plans_are_globally_good(robot, margin):
    """At >= 50 recorded closed-loop states of the three methods, the chosen plan costs at most the best of IPOPT
    runs of the independent reference NLP from five guesses (above, below, behind, two random) times 1 + 1e-3, in
    at least 98 % of them (measured: 66 of 66 at robust ellipse margin 0.3, 66 of 66 at the study's 0.7; the single
    start: 63 of 66 and 58 of 67 with PIQP, 52 of 93 with OSQP).

    The starts push each group's points in the frame of the geometry its rows linearise: a robust segment's given
    obstacle is larger than the obstacle itself (pushed in the obstacle's own frame, at margin 0.7 six RMPC plans
    kept sitting on the box's left face next to its corner, 1-6 % costlier than IPOPT's)."""
    pytest.importorskip("casadi")
    from granmpc.study.reproduction.side_check import check_states, recorded_states

    rows = []
    for method in ("granularity", "single_rsmpc", "single_rmpc"):
        states = recorded_states(robot, method, 0, True, 2, solver="piqp", ellipse_margin=margin)
        rows += check_states(robot, method, states, True, margin=margin)
    good = [r for r in rows if np.isfinite(r.best)]
    within = [r for r in good if r.cost <= r.best * (1 + 1e-3)]
    assert len(good) >= 50 and len(good) >= 0.95 * len(rows)
    assert len(within) >= 0.98 * len(good), [(r.method, r.k, r.cost, r.best) for r in good if r not in within]


def test_a_start_that_reaches_a_known_plan_stops_and_changes_nothing(robot, monkeypatch):
    """A side-choice start whose iterate comes within the convergence tolerance of a plan already converged in
    this step stops there: over a closed loop (granularity, 40 steps) the inputs and costs are those of the
    side choice that runs every start to the end, with fewer QPs (both without the one-QP screen, which would end
    most of those starts before)."""
    from granmpc.study.reproduction.paper import study_controller

    screened = Controller._screened_iterate
    monkeypatch.setattr(Controller, "_screened_iterate",
                        lambda self, p, k, warm, known, incumbent: screened(self, p, k, warm, known, None))

    def episode():  # (the sides weighed at every step: the mechanism at many steps)
        ctrl = study_controller(robot, "granularity", "paper", solver="daqp", iterations=EVERY_STEP)
        det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(1)
        inputs, costs, qps = [], [], 0
        for k in range(40):
            u, info = ctrl.step(x, k)
            inputs.append(u)
            costs.append(info.cost)
            qps += info.scp_iterations
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        return np.array(inputs), np.array(costs), qps

    u_join, c_join, q_join = episode()
    iterate = Controller._iterate
    monkeypatch.setattr(Controller, "_iterate", lambda self, p, k, warm, known=None, limit=None:
                        iterate(self, p, k, warm, None, limit))
    u_all, c_all, q_all = episode()
    # (1e-6: the fresh controller's first step runs starts through the recovery phase, whose interior-point
    # solution seeds the ordinary iterations; a start that joins a known plan ends 1.4e-7 from where it would end)
    np.testing.assert_allclose(u_join, u_all, atol=1e-6)
    np.testing.assert_allclose(c_join[1:], c_all[1:], rtol=1e-6)
    np.testing.assert_allclose(c_join[2:], c_all[2:], rtol=1e-9)
    assert q_join < 0.9 * q_all


@pytest.mark.parametrize("solver", ["daqp", "piqp"])
def test_no_candidate_runs_when_no_obstacle_binds_the_incumbent_and_nothing_changes(robot, monkeypatch, solver):
    """When no obstacle row is active at the incumbent it solves the QP without obstacle rows, a relaxation of every
    candidate's QP, so the side choice runs no candidate: over a closed loop (granularity, 60 steps) the inputs and
    costs are those of the side choice that runs them, in fewer QPs, and such steps occur (candidates = 0 while an
    obstacle is within reach)."""
    from granmpc.study.reproduction.paper import study_controller

    def episode():
        ctrl = study_controller(robot, "granularity", "paper", solver=solver, iterations=EVERY_STEP)
        det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(2)
        inputs, costs, qps, skipped = [], [], 0, 0
        for k in range(60):
            u, info = ctrl.step(x, k)
            inputs.append(u)
            costs.append(info.cost)
            qps += info.scp_iterations
            skipped += info.side_candidates == 0
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        return np.array(inputs), np.array(costs), qps, skipped

    u_skip, c_skip, q_skip, n_skip = episode()
    monkeypatch.setattr(type(study_controller(robot, "granularity", "paper", solver=solver).qp),
                        "obstacles_unbound", lambda self, *a: False)
    u_all, c_all, q_all, n_all = episode()
    np.testing.assert_allclose(u_skip, u_all, atol=1e-6)
    np.testing.assert_allclose(c_skip, c_all, rtol=1e-7, atol=1e-6)  # (PIQP: its warm starts differ)
    assert n_skip >= n_all + 10 and q_skip < 0.9 * q_all


def test_an_active_obstacle_row_binds_the_plan(robot):
    """At a plan that touches an obstacle's row the test says it binds (so the candidates run)."""
    from granmpc.sides import UNBOUND_DUAL, UNBOUND_SLACK
    from granmpc.study.reproduction.paper import study_controller

    ctrl = study_controller(robot, "granularity", "paper", solver="daqp")
    det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(0)
    bound = 0
    for k in range(30):
        u, info = ctrl.step(x, k)
        qp = ctrl.qp
        qp.set_initial_state(x)
        assert qp.linearise(qp.flat_positions(ctrl.solution), k)
        r = qp.solve()
        rows = qp._obstacle_row_ids
        active = np.min(qp.u[rows] - (qp.A @ r.x)[rows]) <= 1e-9
        assert qp.obstacles_unbound(r.x, r.y, UNBOUND_SLACK, UNBOUND_DUAL) is not bool(active)
        bound += bool(active)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    assert bound >= 5


def test_no_start_runs_twice_in_a_step(robot, monkeypatch):
    """Two pushes that give the very same start (another obstacle's or axis's) run it once per step."""
    from granmpc.study.reproduction.paper import study_controller

    seen, repeats = set(), []
    iterate = Controller._iterate

    def recorded(self, points, k, warm, known=None, limit=None):
        if known is not None:  # a side-choice start (or its iterations after the one-QP screen)
            key = (k, np.asarray(points).tobytes())
            repeats.append(key in seen)
            seen.add(key)
        return iterate(self, points, k, warm, known, limit)

    monkeypatch.setattr(Controller, "_iterate", recorded)
    ctrl = study_controller(robot, "granularity", "paper", solver="daqp", iterations=EVERY_STEP)
    det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(0)
    for k in range(40):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    assert len(repeats) > 100 and not any(repeats)


def test_flat_frames_give_the_per_group_closeness_and_pushes_bit_for_bit(robot):
    """The side choice's whole-array frames (moving ellipse, box, and a subclass moving on a curve, whose frame the
    inherited linear motion would get wrong) equal closeness_in_frame and pushed_in_frame per group, exactly; a push
    of the points near the frame only leaves the others where they are."""
    from granmpc.sides import FlatFrames, closeness_in_frame, pushed_in_frame
    from granmpc.study.reproduction.paper import study_controller

    class OnlyFrame(EllipseObstacle):  # a user's obstacle that moves on a curve: only its frame knows
        def centers(self, steps):
            k = np.asarray(steps, dtype=float).reshape(-1, 1)
            return super().centers(steps) + np.hstack([np.cos(k), np.sin(k)])

    ctrl = study_controller(robot, "granularity", "paper", solver="daqp")
    groups = [(ob.geometry, ob.steps, ob.source) for ob in ctrl.qp.obstacle_rows]
    odd = OnlyFrame([3.0, 1.0], [1.0, 0.5], velocity=[0.5, 0.1], dt=0.2, coordinates=("px", "py"))
    groups.append((odd, np.arange(4), odd))
    frames = FlatFrames(groups)
    rng = np.random.default_rng(5)
    pts = [rng.uniform(-5, 25, (st.size, g.dim)) for g, st, _ in groups]
    flat = np.concatenate([p.ravel() for p in pts])
    for k in (0, 7, 31):
        C, E = frames.at(k)
        per_group = [closeness_in_frame(p, *g.frame(k + st)) for p, (g, st, _) in zip(pts, groups)]
        assert frames.closeness(flat, C, E).tolist() == [float(np.min(c)) for c in per_group]
        for src in {id(s): s for _, _, s in groups}.values():
            for axis in range(2):
                for sign in (1, -1):
                    want = np.concatenate([pushed_in_frame(p, *g.frame(k + st), axis, sign, 1.1).ravel() if s is src
                                           else p.ravel() for p, (g, st, s) in zip(pts, groups)])
                    assert np.array_equal(frames.push(flat, C, E, src, axis, sign, 1.1), want)
                    # only the points within 2 half-extents of their group's frame (the unobstructed plan's pushes)
                    near = np.concatenate([np.repeat(c <= 2.0, p.shape[1]) for c, p in zip(per_group, pts)])
                    assert np.array_equal(frames.push(flat, C, E, src, axis, sign, 1.1, 2.0),
                                          np.where(near, want, flat))


def test_a_controller_without_side_choice_needs_no_obstacle_frames(robot):
    """The frames are built at the first side choice: an unbounded polytope (a wall, which has no frame) is fine
    without it."""
    from granmpc import PolytopeObstacle

    wall = PolytopeObstacle([[0.0, 1.0]], [-3.0], name="wall", coordinates=("px", "py"))
    ctrl = Controller(robot.horizon("single_rmpc"), [wall], iterations=Iterations(side_choice=False), solver="daqp")
    u, info = ctrl.step(robot.initial_state, 0)
    assert info.feasible and np.all(np.isfinite(u))


def test_the_sides_are_weighed_when_due_and_at_least_every_recheck_steps(robot):
    """A fresh controller weighs the sides at its first step; while it follows its own plans it weighs them again
    at most every ``recheck_steps`` steps plus when an obstacle not weighed comes within reach (two obstacles here:
    at most two such steps), far less often than at every step; after ``reset`` it weighs them again at once.  The
    settings are validated."""
    from granmpc.study.reproduction.paper import study_controller

    def checks(iterations, steps=40):
        ctrl = study_controller(robot, "granularity", "paper", solver="daqp", iterations=iterations)
        det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(0)
        out = []
        for k in range(steps):
            u, info = ctrl.step(x, k)
            assert info.feasible
            out.append(info.side_candidates > 0)
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        ctrl.reset()
        return np.flatnonzero(out), ctrl.step(robot.initial_state.copy(), 0)[1].side_candidates

    every, _ = checks(EVERY_STEP)
    rare, after_reset = checks(Iterations())
    assert rare[0] == 0 and after_reset > 0
    assert len(every) >= 20 and len(rare) <= 40 // SideChoice().recheck_steps + 2 < len(every)
    with pytest.raises(ValidationError, match="recheck_steps"):
        SideChoice(recheck_steps=0)
    with pytest.raises(ValidationError, match="side_choice.unobstructed must be True or False; got 'no'"):
        SideChoice(unobstructed="no")
    assert SideChoice(unobstructed=np.False_).unobstructed is False


def test_the_one_qp_screen_keeps_the_plans_in_fewer_qps(robot, monkeypatch):
    """Each side-choice start is screened by one QP against the best plan so far (the iterations descend, so that
    QP's cost bounds the start's converged cost above) and converged only if already better: over a closed loop
    (granularity, 40 steps, the sides weighed at every step) the plans cost what the unscreened side choice's cost
    (the same sides, costs within 1e-4) in at most 80 % of its QPs (measured: 249 of 332; 271 of 388 with the paper's
    cut at every point, ``CUT_FIXED_POINT_BAND = 0``, whose unscreened runs take more QPs)."""
    from granmpc.study.reproduction.paper import study_controller

    def episode():
        ctrl = study_controller(robot, "granularity", "paper", solver="daqp", iterations=EVERY_STEP)
        det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(3)
        costs, sides, qps = [], [], 0
        for k in range(40):
            u, info = ctrl.step(x, k)
            costs.append(info.cost)
            sides.append(info.sides)
            qps += info.scp_iterations
            x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
        return np.array(costs), sides, qps

    c_screen, s_screen, q_screen = episode()
    screened = Controller._screened_iterate
    monkeypatch.setattr(Controller, "_screened_iterate",
                        lambda self, p, k, warm, known, incumbent: screened(self, p, k, warm, known, None))
    c_all, s_all, q_all = episode()
    assert s_screen == s_all
    np.testing.assert_allclose(c_screen, c_all, rtol=1e-4)
    assert q_screen <= 0.8 * q_all


def _rmpc40(robot, recovery=True, **side):
    from granmpc.study.reproduction.bench import _steps
    from granmpc.study.reproduction.paper import study_controller

    return study_controller(robot, "single_rmpc", steps=_steps("single_rmpc", 40),
                            iterations=Iterations(side_choice=SideChoice(**side), recovery=recovery))


def test_a_fresh_controller_pushes_the_unobstructed_plan_over_and_ahead_of_the_moving_obstacle(robot):
    """Single-model RMPC at N = 40, made fresh at step 8 of the study's closed loop (seed 4): the pushes of its cold
    start pass the moving obstacle where it stands (over it, ``"-px +py"``); the unobstructed plan's pushes find
    the class over and then ahead of it (``"-px +py +px"``), 28 % cheaper (measured 3 450 against 4 811; the
    best of six IPOPT starts of the reference NLP 3 432, ``benchmarks/fresh_controllers.py --horizon 40``)."""
    from granmpc.study.reproduction.side_check import fresh_states

    k, x = fresh_states(robot, "single_rmpc", 4)[2]
    assert k == 8
    _, a = _rmpc40(robot, unobstructed=False).step(x, k)
    _, b = _rmpc40(robot).step(x, k)
    assert a.sides["moving obstacle"] == "-px +py" and b.sides["moving obstacle"] == "-px +py +px"
    assert b.cost < 0.75 * a.cost
    assert b.side_candidates > a.side_candidates
    # a fresh controller has no plan to follow with the recovery phase off too: the unobstructed plan is pushed
    _, c = _rmpc40(robot, recovery=False, unobstructed=False).step(x, k)
    _, d = _rmpc40(robot, recovery=False).step(x, k)
    assert d.side_candidates > c.side_candidates


def test_with_the_unobstructed_plan_single_model_rmpc_at_n40_reaches_the_target(robot):
    """The closed loop of single-model RMPC at N = 40 from the paper's start (seed 0): with the unobstructed plan's
    starts at its fresh step it passes over and ahead of the moving obstacle and reaches the target (measured in
    44 steps); without them it stays over the obstacle and has not reached it after the scenario's 100 steps."""
    from granmpc.simulate import simulate

    reached = []
    for side in ({}, {"unobstructed": False}):
        ctrl = _rmpc40(robot, **side)
        stop = robot.stop_at_target(ctrl.model)
        loop = simulate(ctrl, robot.initial_state, robot.max_steps, seed=0, stop=stop, record_plans=False)
        reached.append(len(loop.stage_cost) < robot.max_steps)
    assert reached == [True, False]
