"""Sets: support functions, Minkowski sums, Pontryagin differences, exact representations."""

import numpy as np
import pytest
from conftest import unit_directions

from granmpc.errors import DimensionError, ValidationError
from granmpc.sets import Box, HullSum, Polytope, Zonotope, minkowski_sum, polytope_vertices, pontryagin_difference


def test_box_support_closed_form_matches_lp(rng):
    b = Box([-1.0, -2.0, 0.5], [3.0, 1.0, 2.0])
    P = Polytope(b.H, b.h)
    d = unit_directions(rng, 50, 3)
    np.testing.assert_allclose(b.support(d), P.support(d), atol=1e-9)
    np.testing.assert_allclose(b.support(d), b.as_zonotope().support(d), atol=1e-12)


def test_zonotope_support_equals_vertex_maximum(rng):
    G = rng.normal(size=(2, 6))
    Z = Zonotope([0.3, -0.2], G)
    lam = np.array(np.meshgrid(*[[-1, 1]] * 6)).reshape(6, -1)
    pts = Z.center[:, None] + G @ lam
    d = unit_directions(rng, 40, 2)
    np.testing.assert_allclose(Z.support(d), (d @ pts).max(axis=1), atol=1e-12)


def test_minkowski_sum_support_identity(rng):
    A = Zonotope(rng.normal(size=3), rng.normal(size=(3, 4)))
    B = Zonotope(rng.normal(size=3), rng.normal(size=(3, 2)))
    S = minkowski_sum(A, B)
    d = unit_directions(rng, 60, 3)
    np.testing.assert_allclose(S.support(d), A.support(d) + B.support(d), atol=1e-12)
    b1, b2 = Box([-1, 0], [1, 2]), Box([-0.5, -0.5], [0.25, 1])
    s = b1.minkowski_sum(b2)
    assert isinstance(s, Box)
    np.testing.assert_allclose(s.lower, [-1.5, -0.5])
    np.testing.assert_allclose(s.upper, [1.25, 3.0])


def test_polygon_minkowski_sum_is_exact_in_the_plane(rng):
    # two random polygons: the sum's normals are the union of both -> exact
    p1 = _random_polygon(rng, 5)
    p2 = _random_polygon(rng, 4)
    S = p1.minkowski_sum(p2)
    d = unit_directions(rng, 200, 2)
    np.testing.assert_allclose(S.support(d), p1.support(d) + p2.support(d), atol=1e-7)


def test_pontryagin_difference_identities(rng):
    X = Box([-3, -1, -2], [3, 2, 5])
    Z = Zonotope(np.zeros(3), 0.2 * rng.normal(size=(3, 5)))
    T = pontryagin_difference(X, Z)
    # (X ⊖ Z) ⊕ Z ⊆ X, with equality along the box normals
    np.testing.assert_allclose(T.support(X.H) + Z.support(X.H), X.support(X.H), atol=1e-12)
    # for boxes: (X ⊖ Y) ⊕ Y = X exactly
    Y = Box([-0.5, -0.1, -1], [0.5, 0.3, 1])
    back = pontryagin_difference(X, Y).minkowski_sum(Y)
    np.testing.assert_allclose(back.lower, X.lower)
    np.testing.assert_allclose(back.upper, X.upper)
    # a general polytope: (P ⊖ Z) ⊕ Z ⊆ P in random directions
    P = _random_polygon(rng, 7).minkowski_sum(Box([-2, -2], [2, 2]))
    Z2 = Zonotope(np.zeros(2), 0.1 * rng.normal(size=(2, 3)))
    PZ = P.pontryagin_difference(Z2)
    d = unit_directions(rng, 100, 2)
    assert np.all(PZ.support(d) + Z2.support(d) <= P.support(d) + 1e-7)


def test_pontryagin_empty_box_raises():
    with pytest.raises(ValidationError, match="empty"):
        Box([-1], [1]).pontryagin_difference(Box([-2], [2]))


def test_zonotope_to_polytope_exact_for_planar_blocks(rng):
    G = np.zeros((4, 8))
    G[:2, :4] = rng.normal(size=(2, 4))
    G[2:, 4:] = rng.normal(size=(2, 4))
    Z = Zonotope(np.array([0.1, 0.0, -0.2, 0.3]), G)
    P = Z.to_polytope()
    assert P is not None and P.H.shape[0] == 16
    d = unit_directions(rng, 200, 4)
    np.testing.assert_allclose(P.support(d), Z.support(d), atol=1e-7)
    assert Zonotope(np.zeros(3), rng.normal(size=(3, 4))).to_polytope() is None


def test_zonotope_contains_and_vertices(rng):
    Z = Zonotope([1.0, 2.0], rng.normal(size=(2, 5)))
    v = Z.vertices_2d()
    assert v.shape == (10, 2)
    d = unit_directions(rng, 100, 2)
    np.testing.assert_allclose((d @ v.T).max(axis=1), Z.support(d), atol=1e-9)
    assert Z.contains(Z.center)
    far = Z.center + 2 * Z.bounding_box().upper
    assert not Z.contains(far + 10)


def test_max_norm_exact_for_planar_blocks(rng):
    G = np.zeros((4, 6))
    G[[0, 1], :3] = rng.normal(size=(2, 3))
    G[[2, 3], 3:] = rng.normal(size=(2, 3))
    Z = Zonotope(np.zeros(4), G)
    val, exact = Z.max_norm()
    lam = np.array(np.meshgrid(*[[-1, 1]] * 6)).reshape(6, -1)
    brute = np.linalg.norm(G @ lam, axis=0).max()
    assert exact
    assert val == pytest.approx(brute, rel=1e-12)


def test_hullsum_support_and_vertices():
    P = Polytope(np.vstack([np.eye(2), -np.eye(2)]), [1, 2, 1, 2])
    V = polytope_vertices(P)
    assert len(V) == 4
    H = HullSum((V.T, 0.5 * V.T))
    np.testing.assert_allclose(H.support(np.array([[1.0, 0], [0, 1.0]])), [1.5, 3.0])


def test_dimension_errors():
    with pytest.raises(DimensionError, match="expected 2, got 3"):
        Box([0, 0], [1, 1, 1])
    with pytest.raises(DimensionError, match="expected 2"):
        Box([0, 0], [1, 1]).support(np.ones(3))
    with pytest.raises(ValidationError, match="lower bound exceeds upper"):
        Box([1], [0])


def _random_polygon(rng, k):
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    H = np.stack([np.cos(ang), np.sin(ang)], axis=1)
    return Polytope(H, rng.uniform(0.5, 1.5, k))
