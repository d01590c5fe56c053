"""Obstacles' supporting halfspaces, cuts, distances and motion, and linear rows, against closed-form answers."""

import numpy as np
import pytest

from granmpc import BoxObstacle, DimensionError, EllipseObstacle, LinearRows, PolytopeObstacle, ValidationError
from granmpc.sets import Box, Polytope, Zonotope

XY = ("px", "py")


def _halfspace(obstacle, point, step=0):
    n, c = obstacle.supporting_halfspaces(np.atleast_2d(np.asarray(point, dtype=float)), np.array([step]))
    return n[0], float(c[0])


def _interior_points(center, semi_axes, count=400, seed=0):
    """Points strictly inside an axis-aligned ellipse (radius < 0.999 in its unit-circle coordinates)."""
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0, 2 * np.pi, count)
    rad = 0.999 * np.sqrt(rng.uniform(0, 1, count))
    return np.asarray(center) + np.c_[np.cos(ang), np.sin(ang)] * rad[:, None] * np.asarray(semi_axes)


# ---------------------------------------------------------------------------- ellipses


def test_circle_halfspace_is_the_tangent_at_the_radial_point():
    # circle of radius 2 about (1, -1); the point lies 5 away along (0.6, 0.8): the tangent touches at (2.2, 0.6)
    circle = EllipseObstacle([1.0, -1.0], [2.0, 2.0], coordinates=XY)
    n, c = _halfspace(circle, [4.0, 3.0])
    np.testing.assert_allclose(n, [-0.6, -0.8], atol=1e-15)
    assert c == pytest.approx(-1.8, abs=1e-14)  # 0.6 x + 0.8 y >= 1.8
    assert n @ [2.2, 0.6] == pytest.approx(c, abs=1e-14)  # through the tangent point
    assert n @ [4.0, 3.0] < c  # the point itself is on the free side


def test_ellipse_halfspace_is_the_tangent_line_and_leaves_the_interior_out():
    # x^2/4 + y^2 = 1; from (2, 2) the radial point is (2, 2)/sqrt(5), whose tangent is x + 4 y = 2 sqrt(5)
    ell = EllipseObstacle([0.0, 0.0], [2.0, 1.0], coordinates=XY)
    n, c = _halfspace(ell, [2.0, 2.0])
    np.testing.assert_allclose(n, -np.array([1.0, 4.0]) / np.sqrt(17), atol=1e-15)
    assert c == pytest.approx(-2 * np.sqrt(5) / np.sqrt(17), abs=1e-14)
    # on the axes: the vertex tangents
    for point, normal, offset in (([4.0, 0.0], [-1.0, 0.0], -2.0), ([0.0, -3.0], [0.0, 1.0], -1.0)):
        n2, c2 = _halfspace(ell, point)
        np.testing.assert_allclose(n2, normal, atol=1e-15)
        assert c2 == pytest.approx(offset, abs=1e-15)
    # every interior point violates the halfspace: it never cuts into the obstacle (and normals are unit)
    pts = np.random.default_rng(1).normal(size=(50, 2)) * 3
    pts = pts[np.sum((pts / [2.0, 1.0]) ** 2, axis=1) > 1.0]
    N, C = ell.supporting_halfspaces(pts, np.zeros(len(pts), dtype=int))
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-14)
    inside = _interior_points([0.0, 0.0], [2.0, 1.0])
    assert np.all(inside @ N.T > C - 1e-12)
    assert np.all(np.einsum("ij,ij->i", N, pts) <= C + 1e-12)  # each linearisation point is kept feasible


def test_ellipse_at_its_centre_uses_the_fallback_direction():
    ell = EllipseObstacle([1.0, 2.0], [3.0, 0.5], coordinates=XY)
    n, c = _halfspace(ell, [1.0, 2.0])  # default: the last axis
    np.testing.assert_allclose(n, [0.0, -1.0], atol=1e-15)
    assert c == pytest.approx(-2.5)  # y >= 2 + 0.5
    side = EllipseObstacle([1.0, 2.0], [3.0, 0.5], fallback_direction=[-2.0, 0.0], coordinates=XY)
    n, c = _halfspace(side, [1.0, 2.0])
    np.testing.assert_allclose(n, [1.0, 0.0], atol=1e-15)
    assert c == pytest.approx(-2.0)  # x <= 1 - 3


def test_moving_ellipse_centres_and_halfspaces_follow_the_velocity():
    ell = EllipseObstacle([1.0, 0.0], [1.0, 1.0], velocity=[0.5, -0.25], dt=0.2, coordinates=XY)
    np.testing.assert_allclose(ell.centers([0, 10, 25]), [[1.0, 0.0], [2.0, -0.5], [3.5, -1.25]], atol=1e-14)
    # the same point relative to the centre at step 0 and at step 10: same normal, offset moved by n . (2 - 1, -0.5)
    rel = np.array([3.0, 4.0]) / 5.0 * 3.0
    n0, c0 = _halfspace(ell, np.array([1.0, 0.0]) + rel, step=0)
    n10, c10 = _halfspace(ell, np.array([2.0, -0.5]) + rel, step=10)
    np.testing.assert_allclose(n10, n0, atol=1e-15)
    assert c10 == pytest.approx(c0 + n0 @ [1.0, -0.5], abs=1e-14)
    # the frame moves linearly, and frame_motion says so bit for bit
    centre, change, half = ell.frame_motion()
    frames, halves = ell.frame(np.arange(7))
    np.testing.assert_array_equal(frames, centre + np.arange(7)[:, None] * change)
    np.testing.assert_array_equal(half, [1.0, 1.0])
    np.testing.assert_array_equal(halves, half)
    # the distance function at the moving centre: -1 at every step
    np.testing.assert_allclose(ell.distance_function(ell.centers(np.arange(4)), np.arange(4)), -1.0)


def test_first_order_cut_of_a_circle_lies_at_r2_plus_1_over_2r():
    circle = EllipseObstacle([0.0, 0.0], [1.0, 1.0], coordinates=XY)
    pts = np.array([[2.0, 0.0], [0.0, -4.0], [0.5, 0.0], [1.0, 0.0], [0.0, 0.0]])
    n, c = circle.first_order_cuts(pts, np.zeros(5, dtype=int))
    np.testing.assert_allclose(n[:4], [[-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [-1.0, 0.0]], atol=1e-15)
    # c = -(r^2 + 1) / (2 r) at r = 2, 4, 0.5 (inside), and the tangent itself at r = 1
    np.testing.assert_allclose(c[:4], [-1.25, -(17 / 8), -1.25, -1.0], atol=1e-14)
    # at the centre the gradient vanishes: the supporting halfspace (fallback direction) stands in
    n_s, c_s = _halfspace(circle, [0.0, 0.0])
    np.testing.assert_allclose(n[4], n_s)
    assert c[4] == pytest.approx(c_s)
    # never less conservative than the tangent at the same ray, for points outside
    n_t, c_t = circle.supporting_halfspaces(pts[:2], np.zeros(2, dtype=int))
    assert np.all(c[:2] <= c_t + 1e-15)


def test_ellipse_distance_function_and_enlargement():
    ell = EllipseObstacle([1.0, 1.0], [2.0, 1.0], velocity=[1.0, 0.0], dt=0.5, name="moving", coordinates=XY)
    d = ell.distance_function(np.array([[3.0, 1.0], [1.0, 3.0], [2.0, 1.5]]), np.zeros(3, dtype=int))
    np.testing.assert_allclose(d, [0.0, 3.0, 0.25 + 0.25 - 1.0])
    big = ell.enlarged(np.array([9.0, 9.0]), 0.3)  # an ellipse grows by the radius on both axes
    np.testing.assert_allclose(big.semi_axes, [2.3, 1.3])
    np.testing.assert_array_equal(big.velocity, ell.velocity)
    assert big.name == "moving" and big.coordinates == XY and big.dt == 0.5


def test_ellipse_rejects_bad_arguments_by_name():
    with pytest.raises(ValidationError, match="semi_axes must be positive"):
        EllipseObstacle([0.0, 0.0], [1.0, 0.0], coordinates=XY)
    with pytest.raises(DimensionError, match="semi_axes"):
        EllipseObstacle([0.0, 0.0], [1.0, 1.0, 1.0], coordinates=XY)
    with pytest.raises(DimensionError, match="velocity"):
        EllipseObstacle([0.0, 0.0], [1.0, 1.0], velocity=[1.0], coordinates=XY)
    with pytest.raises(ValidationError, match="dt must be positive"):
        EllipseObstacle([0.0, 0.0], [1.0, 1.0], dt=0.0, coordinates=XY)
    with pytest.raises(DimensionError, match="coordinates must name 2"):
        EllipseObstacle([0.0, 0.0], [1.0, 1.0], coordinates=("px",))


# ---------------------------------------------------------------------------- boxes


BOX_POINTS = np.array([
    [4.0, 0.5],    # right of the box: its right face
    [1.0, -3.0],   # below: the bottom face
    [4.0, 3.5],    # beyond the corner (2.5, 1.5): the diagonal through the corner, along (1.5, 2) / 2.5
    [2.3, 0.5],    # inside, nearest the right face (0.2)
    [0.0, 1.3],    # inside, nearest the top face (0.2)
    [-0.3, 0.5],   # inside, nearest the left face (0.2)
])
BOX_NORMALS = np.array([[-1.0, 0.0], [0.0, 1.0], [-0.6, -0.8], [-1.0, 0.0], [0.0, -1.0], [1.0, 0.0]])
BOX_OFFSETS = np.array([-2.5, -0.5, -2.7, -2.5, -1.5, -0.5])


def test_box_halfspaces_are_faces_and_corners_by_hand():
    box = BoxObstacle([0.0, 0.0], [2.0, 1.0], margin=0.5, coordinates=XY)
    np.testing.assert_array_equal(box.lower, [-0.5, -0.5])
    np.testing.assert_array_equal(box.upper, [2.5, 1.5])
    assert box.margin == 0.0  # the margin is applied once, into the corners
    n, c = box.supporting_halfspaces(BOX_POINTS, np.zeros(6, dtype=int))
    np.testing.assert_allclose(n, BOX_NORMALS, atol=1e-15)
    np.testing.assert_allclose(c, BOX_OFFSETS, atol=1e-14)
    # the same answers one point at a time (the all-outside and the mixed paths agree)
    for p, normal, offset in zip(BOX_POINTS, BOX_NORMALS, BOX_OFFSETS):
        n1, c1 = _halfspace(box, p)
        np.testing.assert_allclose(n1, normal, atol=1e-15)
        assert c1 == pytest.approx(offset, abs=1e-14)
    # the halfspace of a point outside passes through the nearest box point and keeps the box out
    corners = np.array([[-0.5, -0.5], [2.5, -0.5], [2.5, 1.5], [-0.5, 1.5]])
    assert np.all(corners @ n[:3].T >= c[:3] - 1e-12)


def test_box_distance_function_frame_and_enlargement():
    box = BoxObstacle([-0.5, -0.5], [2.5, 1.5], coordinates=XY)
    d = box.distance_function(BOX_POINTS, np.zeros(6, dtype=int))
    np.testing.assert_allclose(d, [1.5, 2.5, 2.5, -0.2, -0.2, -0.2], atol=1e-14)
    centre, change, half = box.frame_motion()
    np.testing.assert_allclose(centre, [1.0, 0.5])
    np.testing.assert_array_equal(change, [0.0, 0.0])
    np.testing.assert_allclose(half, [1.5, 1.0])
    frames, _ = box.frame(np.arange(3))
    np.testing.assert_allclose(frames, [[1.0, 0.5]] * 3)
    big = box.enlarged(np.array([0.1, 0.2]), 99.0)  # a box grows per axis (the radius is for ellipses)
    np.testing.assert_allclose(big.lower, [-0.6, -0.7])
    np.testing.assert_allclose(big.upper, [2.6, 1.7])


def test_box_rejects_bad_arguments_by_name():
    with pytest.raises(ValidationError, match="margin must be non-negative"):
        BoxObstacle([0.0, 0.0], [1.0, 1.0], margin=-0.1, coordinates=XY)
    with pytest.raises(ValidationError, match="lower < upper"):
        BoxObstacle([0.0, 2.0], [1.0, 1.0], coordinates=XY)
    with pytest.raises(DimensionError, match="upper"):
        BoxObstacle([0.0, 0.0], [1.0, 1.0, 1.0], coordinates=XY)
    with pytest.raises(DimensionError, match="coordinates"):
        BoxObstacle([0.0, 0.0], [1.0, 1.0], coordinates=("px", "py", "pz"))


# ---------------------------------------------------------------------------- polytopes


def test_polytope_halfspace_is_the_facet_of_largest_signed_distance():
    # the unit square, written with unnormalised rows
    sq = PolytopeObstacle([[2.0, 0.0], [0.0, 3.0], [-1.0, 0.0], [0.0, -1.0]], [2.0, 3.0, 0.0, 0.0], coordinates=XY)
    np.testing.assert_allclose(np.linalg.norm(sq.H, axis=1), 1.0)
    np.testing.assert_allclose(sq.h, [1.0, 1.0, 0.0, 0.0])
    pts = np.array([[3.0, 0.5], [0.5, -2.0], [0.9, 0.5]])
    n, c = sq.supporting_halfspaces(pts, np.zeros(3, dtype=int))
    np.testing.assert_allclose(n, [[-1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_allclose(c, [-1.0, 0.0, -1.0])  # x >= 1, y <= 0, x >= 1
    np.testing.assert_allclose(sq.distance_function(pts, np.zeros(3, dtype=int)), [2.0, 2.0, -0.1])
    # a triangle: the hypotenuse x + y <= 2 is the facet seen from (2, 2)
    tri = PolytopeObstacle([[-1.0, 0.0], [0.0, -1.0], [1.0, 1.0]], [0.0, 0.0, 2.0], coordinates=XY)
    n, c = _halfspace(tri, [2.0, 2.0])
    np.testing.assert_allclose(n, -np.array([1.0, 1.0]) / np.sqrt(2))
    assert c == pytest.approx(-np.sqrt(2))
    centre, change, half = tri.frame_motion()  # the bounding box by linear programs
    np.testing.assert_allclose(centre, [1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(half, [1.0, 1.0], atol=1e-9)
    np.testing.assert_array_equal(change, [0.0, 0.0])


def test_polytope_enlargement_is_the_minkowski_sum_with_the_box():
    sq = PolytopeObstacle([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]], [1.0, 1.0, 0.0, 0.0], coordinates=XY)
    big = sq.enlarged(np.array([0.1, 0.2]), 0.0)
    np.testing.assert_allclose(big.h, [1.1, 1.2, 0.1, 0.2])
    assert big.distance_function(np.array([[1.1, 1.2]]), np.zeros(1, dtype=int))[0] == pytest.approx(0.0, abs=1e-15)


def test_polytope_rejects_zero_rows_and_an_unbounded_region():
    with pytest.raises(ValidationError, match="zero rows"):
        PolytopeObstacle([[1.0, 0.0], [0.0, 0.0]], [1.0, 1.0], coordinates=XY)
    half_plane = PolytopeObstacle([[1.0, 0.0]], [1.0], coordinates=XY)
    with pytest.raises(ValidationError, match="empty or unbounded"):
        half_plane.frame(np.arange(2))


# ---------------------------------------------------------------------------- linear rows


def test_linear_rows_of_a_box_keep_the_bounded_coordinates():
    rows = LinearRows.from_set(Box([-1.0, -np.inf, -np.inf], [2.0, 3.0, np.inf]), 3)
    assert rows.count == 2
    np.testing.assert_array_equal(rows.N, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    np.testing.assert_array_equal(rows.lower, [-1.0, -np.inf])
    np.testing.assert_array_equal(rows.upper, [2.0, 3.0])
    lo, hi = rows.tightened(Box.symmetric([0.1, 0.2, 5.0]))
    np.testing.assert_allclose(lo, [-0.9, -np.inf])
    np.testing.assert_allclose(hi, [1.9, 2.8])
    # by a zonotope: its supports along +-e_0 are 0.1 + 0.1, along +-e_1 0.2
    Z = Zonotope(np.zeros(3), [[0.1, 0.1], [0.0, 0.2], [0.0, 0.0]])
    lo, hi = rows.tightened(Z)
    np.testing.assert_allclose(lo, [-0.8, -np.inf])
    np.testing.assert_allclose(hi, [1.8, 2.8])
    # tightening returns copies, and None leaves the bounds as they are
    lo, hi = rows.tightened(None)
    lo[0] = 7.0
    assert rows.lower[0] == -1.0 and hi[1] == 3.0


def test_linear_rows_of_a_polytope_drop_the_infinite_facets():
    P = Polytope([[1.0, 1.0], [1.0, -1.0], [-1.0, 0.0]], [1.0, np.inf, 0.5])
    rows = LinearRows.from_set(P, 2)
    np.testing.assert_array_equal(rows.N, [[1.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_array_equal(rows.lower, [-np.inf, -np.inf])
    np.testing.assert_array_equal(rows.upper, [1.0, 0.5])
    lo, hi = rows.tightened(Box.symmetric([0.1, 0.2]))
    np.testing.assert_allclose(hi, [1.0 - 0.3, 0.5 - 0.1])
    np.testing.assert_array_equal(lo, [-np.inf, -np.inf])
    empty = LinearRows.from_set(None, 4)
    assert empty.count == 0 and empty.N.shape == (0, 4)
    with pytest.raises(DimensionError, match="dimension 2; expected 3"):
        LinearRows.from_set(P, 3)
