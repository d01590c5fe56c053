"""The condensing reduction (granmpc.solvers.condensing): the reduced QP's solution, mapped back by the inverse, is
the equality-constrained QP's, which a KKT solve written here finds independently."""

import numpy as np
import pytest

from granmpc.errors import ValidationError
from granmpc.solvers.condensing import Condensation


def test_the_reduction_and_its_inverse_solve_the_equality_constrained_qp(rng):
    n, me = 9, 4
    L = rng.normal(size=(n, n))
    P, q = L @ L.T + np.eye(n), rng.normal(size=n)
    Ae, b = rng.normal(size=(me, n)), rng.normal(size=me)
    c = Condensation(P, q, Ae)
    assert c.size == n - me
    np.testing.assert_allclose(c.T.T @ P @ c.T, np.eye(c.size), atol=1e-10)  # identity Hessian
    xp = c.particular(b)
    np.testing.assert_allclose(Ae @ xp, b, atol=1e-10)
    w = -c.linear_cost(xp)  # the unconstrained optimum of ½ wᵀw + fᵀw
    x = c.expand(w, xp)
    K = np.block([[P, Ae.T], [Ae, np.zeros((me, me))]])  # the KKT system, solved directly
    ref = np.linalg.solve(K, np.concatenate([-q, b]))[:n]
    np.testing.assert_allclose(x, ref, atol=1e-9)
    # the reduced objective plus the constant is the sparse objective
    assert 0.5 * w @ w + c.linear_cost(xp) @ w + c.constant(xp) == pytest.approx(0.5 * x @ P @ x + q @ x)
    Ain = rng.normal(size=(3, n))
    np.testing.assert_allclose(c.rows(Ain) @ w + c.offsets(Ain, xp), Ain @ x, atol=1e-10)


def test_a_cost_that_leaves_a_free_direction_is_refused():
    P = np.diag([1.0, 1.0, 0.0])
    with pytest.raises(ValidationError, match="not positive definite"):
        Condensation(P, np.zeros(3), np.array([[1.0, 0.0, 0.0]]))
