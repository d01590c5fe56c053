"""The chance rows of an ellipse linearised at their ray's fixed point (``CUT_FIXED_POINT_BAND``): the same row at
a fixed point, the cut through the fixed point near it, the paper's cut beyond, compiled as in NumPy, and fewer QPs
for the same closed loop."""

import numpy as np
import pytest

from granmpc import Status, _jit, settings
from granmpc.constraints import EllipseObstacle
from granmpc.qp.kernels import FusedRows
from granmpc.study.reproduction.paper import study_controller

ELLIPSE = EllipseObstacle(center=[1.0, -0.5], semi_axes=[2.0, 0.8], coordinates=("px", "py"))
M = 0.37  # a row's margin and back-off


def _ray_root(u: np.ndarray, a: np.ndarray, margin: float) -> float:
    """The radius on the unit-coordinate ray ``u`` (semi-axes ``a``) where ``g(p) = margin |grad g(p)|``, by bisection
    (not from the closed form the code uses)."""
    lo, hi = 1.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        rel = mid * u
        lo, hi = (mid, hi) if rel @ rel - 1.0 < margin * np.linalg.norm(2 * rel / a) else (lo, mid)
    return 0.5 * (lo + hi)


def _fixed_radius(u: np.ndarray) -> float:
    return _ray_root(u, ELLIPSE.semi_axes, M)


def _bounds(r: float, u: np.ndarray, band: float):
    p = (ELLIPSE.center + r * u * ELLIPSE.semi_axes)[None, :]
    n, c = ELLIPSE.first_order_cuts(p, np.zeros(1))
    paper = c - M
    return n, paper, ELLIPSE.cuts_at_fixed_points(p, np.zeros(1), n, paper, np.array([M]), band)


@pytest.mark.parametrize("angle", [0.3, 1.2, 2.5, 4.0])
def test_the_row_at_the_fixed_point_is_the_papers_cut(angle):
    u = np.array([np.cos(angle), np.sin(angle)])
    r_star = _fixed_radius(u)
    n, paper, moved = _bounds(r_star, u, band=1.0)
    np.testing.assert_allclose(moved, paper, rtol=0, atol=1e-9)  # the same row where the iterate is a fixed point
    for dr in (-0.6, 0.4, 0.9):  # near it: the cut taken at the fixed point (its normal is the ray's, the same)
        n2, paper2, moved2 = _bounds(r_star + dr, u, band=1.0)
        np.testing.assert_allclose(n2, n, rtol=0, atol=1e-12)
        np.testing.assert_allclose(moved2, paper, rtol=0, atol=1e-9)
        assert abs(paper2[0] - paper[0]) > 1e-3  # (the paper's cut there is another row)
    _, paper3, moved3 = _bounds(r_star + 1.5, u, band=1.0)  # beyond the band: the paper's cut
    np.testing.assert_array_equal(moved3, paper3)
    _, paper4, moved4 = _bounds(r_star + 0.4, u, band=0.0)  # no band: the paper's cut everywhere
    np.testing.assert_array_equal(moved4, paper4)


def test_the_papers_cut_contracts_toward_the_fixed_point_and_the_moved_row_does_not_need_to():
    """On a circle, iterating the paper's cut from outside reaches the fixed radius by a factor ``(1 - 1/r*^2)/2``
    per step; the moved row is at the fixed radius at once."""
    circle = EllipseObstacle(center=[0.0, 0.0], semi_axes=[1.0, 1.0], coordinates=("px", "py"))
    u, r = np.array([1.0, 0.0]), 2.0
    r_star = M + np.sqrt(M * M + 1.0)
    moves = []
    for _ in range(6):
        p = (r * u)[None, :]
        n, c = circle.first_order_cuts(p, np.zeros(1))
        new = -(c[0] - M)  # the bound along the ray: -n^T p <= -(c - M) with n = -u
        moves.append(abs(new - r))
        r = new
        moved = circle.cuts_at_fixed_points(p, np.zeros(1), n, c - M, np.array([M]), 10.0)
        assert -moved[0] == pytest.approx(r_star, abs=1e-12)
    ratios = np.array(moves[1:]) / np.array(moves[:-1])
    np.testing.assert_allclose(ratios[-2:], (1 - 1 / r_star**2) / 2, rtol=2e-2)  # (the early ones: farther out)


@pytest.mark.skipif(_jit.kernel_choice() != "numba", reason="numba is not installed")
@pytest.mark.parametrize("method", ["granularity", "single_rsmpc"])
def test_the_kernel_moves_the_same_rows(robot, method):
    """Points straddling every chance row's band: the compiled rows equal the groups' NumPy rows to 1e-12."""
    ctrl = study_controller(robot, method, "paper")
    qp, rng = ctrl.qp, np.random.default_rng(3)
    fused = FusedRows.of(qp.obstacle_rows)
    assert fused is not None
    for k in (0, 9):
        points = []
        for g in qp.obstacle_rows:
            m, ext = g.geometry.frame(k + g.steps)
            angle = rng.uniform(0, 2 * np.pi, size=g.steps.size)
            radius = rng.uniform(0.5, 3.5, size=g.steps.size)  # around r* (1.1-1.6 here) and beyond the band
            points.append(m + ext * radius[:, None] * np.c_[np.cos(angle), np.sin(angle)])
        n_ref = np.concatenate([g.halfspaces(p, k, qp.backoff)[0].ravel() for g, p in zip(qp.obstacle_rows, points)])
        c_ref = np.concatenate([g.halfspaces(p, k, qp.backoff)[1] for g, p in zip(qp.obstacle_rows, points)])
        n, c = np.empty(n_ref.size), np.empty(c_ref.size)
        fused(np.concatenate(points), k, qp.backoff, n, c)
        np.testing.assert_allclose(n, n_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(c, c_ref, rtol=1e-12, atol=1e-12)


def _chance_group(ctrl):
    return next(g for g in ctrl.qp.obstacle_rows if g.first_order and isinstance(g.geometry, EllipseObstacle))


def _fixed_points(g, k: int, backoff: float, rng):
    """Per row of the group ``g``: a random ray, its fixed point ``p*`` from the row's own margin and the back-off
    (bisection on ``g(p) = M |grad g(p)|``, not the code's closed form), the unit direction ``u`` and ``r*``."""
    geo, steps = g.geometry, k + g.steps
    m, a = geo.centers(steps), geo.semi_axes
    angle = rng.uniform(0, 2 * np.pi, size=steps.size)
    u = np.c_[np.cos(angle), np.sin(angle)]
    normals, _ = geo.first_order_cuts(m + 2.0 * u * a, steps)  # (the normal is the ray's, at any radius)
    M = g.margin(normals) + backoff
    r_star = np.array([_ray_root(u[i], a, M[i]) for i in range(steps.size)])
    return m, a, u, r_star, normals


@pytest.mark.parametrize("method", ["granularity", "single_rsmpc"])
def test_the_qps_rows_move_to_the_fixed_point_with_the_rows_margin_and_back_off(robot, method, monkeypatch):
    """The QP's own chance rows (NumPy path and compiled rows): at ``p*`` (found from the row's chance margin plus the
    QP's back-off) the row is ``nᵀ p <= nᵀ p*``; at ``r* ± 0.5`` it is the same row, which the paper's cut is not;
    with the band 0 both paths give the paper's cut (its offset minus margin and back-off)."""
    ctrl = study_controller(robot, method, "paper")
    qp, rng, k = ctrl.qp, np.random.default_rng(5), 9
    g = _chance_group(ctrl)
    m, a, u, r_star, normals = _fixed_points(g, k, qp.backoff, rng)
    fused = FusedRows.of([g]) if _jit.kernel_choice() == "numba" else None
    paths = [lambda p: g.halfspaces(p, k, qp.backoff)]
    if fused is not None:
        def compiled(p):
            n, c = np.empty(p.size), np.empty(p.shape[0])
            fused(p, k, qp.backoff, n, c)
            return n.reshape(p.shape), c
        paths.append(compiled)
    at_fixed = np.einsum("ij,ij->i", normals, m + r_star[:, None] * u * a)
    for path in paths:
        for dr in (0.0, -0.5, 0.5):
            n, c = path(m + (r_star + dr)[:, None] * u * a)
            np.testing.assert_allclose(n, normals, rtol=0, atol=1e-12)
            np.testing.assert_allclose(c, at_fixed, rtol=0, atol=1e-9)
    monkeypatch.setattr(settings, "CUT_FIXED_POINT_BAND", 0.0)
    p = m + (r_star + 0.5)[:, None] * u * a
    n0, c0 = g.geometry.first_order_cuts(p, k + g.steps)
    paper = c0 - g.margin(n0) - qp.backoff
    assert np.abs(paper - at_fixed).min() > 1e-3  # (the paper's cut there is another row)
    for path in paths:
        np.testing.assert_allclose(path(p)[1], paper, rtol=0, atol=1e-12)


def _loop(robot, monkeypatch, band: float, steps: int = 25):
    monkeypatch.setattr(settings, "CUT_FIXED_POINT_BAND", band)
    ctrl = study_controller(robot, "granularity", "paper", steps=[7, 33], side_choice=False)
    det, cost = robot.models["detailed"], robot.costs["detailed"]
    x, rng, qps, inputs, converged, total = robot.initial_state.copy(), np.random.default_rng(0), 0, [], [], 0.0
    for k in range(steps):
        u, info = ctrl.step(x, k)
        qps += info.scp_iterations
        inputs.append(u)
        converged.append(info.status is Status.OPTIMAL)
        e = x - cost.reference
        total += float(e @ cost.Q @ e + u @ cost.R @ u)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    return qps, np.array(inputs), np.array(converged), total


def test_the_same_closed_loop_in_fewer_qps(robot, monkeypatch):
    """Granularity at N = 40 (single start, the bench's noise): the same closed loop (its cost within 1e-3, the
    inputs of the steps both runs converged within 2e-2) in at least 5 % fewer QPs than with the paper's cut at every
    point (the first steps end at the cap of 10 QPs, at different iterates)."""
    qps_paper, u_paper, ok_paper, cost_paper = _loop(robot, monkeypatch, 0.0)
    qps, u, ok, cost = _loop(robot, monkeypatch, 1.0)
    assert qps < 0.95 * qps_paper
    assert cost == pytest.approx(cost_paper, rel=1e-3)
    both = ok & ok_paper
    assert both.sum() >= 15
    np.testing.assert_allclose(u[both], u_paper[both], rtol=0, atol=2e-2)
