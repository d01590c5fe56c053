"""Minimal RPI approximation (Raković et al. 2005): closed forms and invariance certificates."""

import numpy as np
import pytest
from conftest import random_stable, unit_directions

from granmpc.errors import StabilityError, ValidationError
from granmpc.invariant import minimal_rpi
from granmpc.sets import Box, HullSum, Polytope, Zonotope


@pytest.mark.parametrize("a", [0.5, -0.8, 0.95, 0.0])
def test_scalar_closed_form(a):
    # x+ = a x + d, |d| <= w: F_inf = [-w / (1 - |a|), w / (1 - |a|)]
    w, eps = 0.3, 1e-6
    res = minimal_rpi([[a]], Box.symmetric([w]), eps)
    exact = w / (1 - abs(a))
    h = res.Z.support(np.array([[1.0], [-1.0]]))
    assert np.all(h >= exact - 1e-12)
    assert np.all(h <= exact + eps)
    assert res.error_bound <= eps


def test_decoupled_closed_form(rng):
    a = np.array([0.3, -0.6, 0.9])
    w = np.array([0.1, 0.5, 0.2])
    res = minimal_rpi(np.diag(a), Box.symmetric(w), 1e-5)
    h = res.Z.support(np.eye(3))
    np.testing.assert_array_less(w / (1 - np.abs(a)) - 1e-12, h)
    np.testing.assert_array_less(h, w / (1 - np.abs(a)) + 1e-5)
    # decoupled: Z is the box itself (generators merge per axis)
    assert res.Z.order == 3


def _tail_support(Phi, D, d, terms=4000):
    """Support of F_inf = sum_i Phi^i D along rows of d (long truncated sum plus nothing)."""
    out = np.zeros(d.shape[0])
    P = np.eye(Phi.shape[0])
    for _ in range(terms):
        out += D.support(d @ P)
        P = Phi @ P
        if np.abs(P).max() < 1e-18:
            break
    return out


@pytest.mark.parametrize("seed", range(8))
def test_invariance_and_epsilon_random_systems(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 5))
    Phi = random_stable(rng, n, rho=rng.uniform(0.3, 0.9))
    D = Box.symmetric(rng.uniform(0.05, 0.5, n))
    eps = 1e-3
    res = minimal_rpi(Phi, D, eps)
    Z = res.Z
    d = unit_directions(rng, 400, n)
    # Phi Z ⊕ D ⊆ Z  (support functions in many directions)
    lhs = Z.support(d @ Phi) + D.support(d)
    assert np.all(lhs <= Z.support(d) + 1e-9)
    # F_inf ⊆ Z ⊆ F_inf ⊕ B_inf(eps): along the axes and in random directions (||n||_1 eps bound)
    f = _tail_support(Phi, D, d)
    hz = Z.support(d)
    assert np.all(hz >= f - 1e-9)
    assert np.all(hz <= f + eps * np.abs(d).sum(axis=1) + 1e-9)
    assert res.error_bound <= eps and res.s >= 1


def test_degenerate_disturbance_velocities_only(robot):
    m = robot.models["detailed"]
    D = m.disturbance  # velocities only: empty interior
    eps = 1e-4
    res = minimal_rpi(m.Phi, D, eps)
    assert res.inflation > 0
    rng = np.random.default_rng(1)
    d = unit_directions(rng, 500, 4)
    Z = res.Z
    assert np.all(Z.support(d @ m.Phi) + D.support(d) <= Z.support(d) + 1e-9)
    f = _tail_support(m.Phi, D, np.eye(4))
    hz = Z.support(np.eye(4))
    assert np.all(hz >= f - 1e-9) and np.all(hz <= f + eps)


def test_polytope_disturbance_gives_hullsum(rng):
    Phi = random_stable(rng, 2, 0.8)
    # a triangle containing the origin in its interior
    H = np.array([[1.0, 1.0], [-1.0, 0.5], [0.2, -1.0]])
    D = Polytope(H, [0.3, 0.2, 0.25])
    res = minimal_rpi(Phi, D, 1e-4)
    assert isinstance(res.Z, HullSum)
    d = unit_directions(rng, 300, 2)
    assert np.all(res.Z.support(d @ Phi) + D.support(d) <= res.Z.support(d) + 1e-9)


def test_box_and_polytope_paths_agree(robot):
    m = robot.models["detailed"]
    D = Box.symmetric([0.1] * 4)
    z1 = minimal_rpi(m.Phi, D, 1e-4).Z
    z2 = minimal_rpi(m.Phi, Polytope(D.H, D.h), 1e-4).Z
    assert isinstance(z1, Zonotope)
    np.testing.assert_allclose(z1.support(np.eye(4)), z2.support(np.eye(4)), atol=1e-9)


def test_errors():
    with pytest.raises(StabilityError, match="spectral radius"):
        minimal_rpi([[1.1]], Box.symmetric([0.1]))
    with pytest.raises(ValidationError, match="contain the origin"):
        minimal_rpi([[0.5]], Box([0.1], [0.2]))
    with pytest.raises(ValidationError, match="epsilon"):
        minimal_rpi([[0.5]], Box.symmetric([0.1]), epsilon=0)
