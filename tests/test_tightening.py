"""Chance-constraint tightening and covariance propagation (paper eqs. propagation, probeq_analytic)."""

import numpy as np
import pytest
from scipy.stats import norm

from granmpc.errors import ValidationError
from granmpc.models import GaussianModel
from granmpc.tightening import paper_quantile, quantile, stochastic_margin


@pytest.mark.parametrize("p", [0.51, 0.8, 0.9, 0.99, 0.999])
def test_quantile_matches_scipy_and_paper_form(p):
    assert quantile(p) == pytest.approx(norm.ppf(p), rel=1e-12)
    assert paper_quantile(p) == pytest.approx(norm.ppf(p), rel=1e-10)


def test_margin_by_sampling():
    rng = np.random.default_rng(7)
    S = np.array([[0.3, 0.1], [0.1, 0.2]])
    n = np.array([[0.6, -0.8], [1.0, 0.0], [0.0, 1.0]])
    p = 0.8
    m = stochastic_margin(p, S, n)
    e = rng.multivariate_normal(np.zeros(2), S, size=200_000)
    frac = (e @ n.T <= m).mean(axis=0)
    # binomial standard error ~ 0.0009
    np.testing.assert_allclose(frac, p, atol=0.005)


def test_covariance_recursion_matches_paper_and_samples(robot):
    m = robot.models["coarse"]
    covs = m.covariances(10)
    Phi, W = m.A - m.B @ m.gain, m.G @ m.noise_cov @ m.G.T
    S = np.zeros((2, 2))
    for k in range(10):
        S = Phi @ S @ Phi.T + W  # paper eq. (propagation), written out
        np.testing.assert_allclose(covs[k + 1], S, rtol=1e-13)
    # Monte Carlo of e_{k+1} = Phi_c e_k + G w_k from e_0 = 0
    rng = np.random.default_rng(3)
    e = np.zeros((100_000, 2))
    for _ in range(10):
        e = e @ Phi.T + rng.multivariate_normal(np.zeros(2), m.noise_cov, size=e.shape[0]) @ m.G.T
    np.testing.assert_allclose(np.cov(e.T), covs[-1], rtol=0.03, atol=1e-3)
    # the paper's numbers: Phi_c = diag(1 - 0.2*2.32, 1 - 0.2*4.14)
    np.testing.assert_allclose(np.diag(Phi), [0.536, 0.172], atol=1e-12)


def test_scalar_stationary_covariance():
    m = GaussianModel([[0.5]], [[1.0]], [[0.0]], noise_cov=[[2.0]])
    assert m.covariances(200)[-1, 0, 0] == pytest.approx(2.0 / (1 - 0.25), rel=1e-12)


def test_bad_risk():
    for p in (0.5, 1.0, 0.2, 1.5):
        with pytest.raises(ValidationError, match="0.5 < risk < 1"):
            quantile(p)


def test_interior_of_axis_rows_without_a_linear_program_matches_chebyshev():
    """Rows that each bound one coordinate are intervals: their interior check (no LP) equals the Chebyshev ball
    LP's answer on random sets, empty, touching and unbounded ones included."""
    from scipy.optimize import linprog

    from granmpc.tightening import _chebyshev_interior

    rng = np.random.default_rng(0)
    answers = set()
    for _ in range(300):
        n, m = int(rng.integers(1, 5)), int(rng.integers(1, 8))
        N = np.zeros((m, n))
        N[np.arange(m), rng.integers(0, n, m)] = rng.choice([-2.0, -1.0, 0.5, 1.0, 3.0], m)
        lo = rng.normal(size=m) - rng.uniform(0, 1, m)
        hi = lo + rng.uniform(-0.5, 2, m)
        lo[rng.uniform(size=m) < 0.2], hi[rng.uniform(size=m) < 0.2] = -np.inf, np.inf
        if not np.all(lo < hi):
            continue
        norms, up, dn = np.linalg.norm(N, axis=1), np.isfinite(hi), np.isfinite(lo)
        A = np.vstack([np.hstack([N[up], norms[up, None]]), np.hstack([-N[dn], norms[dn, None]])])
        res = linprog(np.r_[np.zeros(n), -1.0], A_ub=A, b_ub=np.concatenate([hi[up], -lo[dn]]),
                      bounds=[(None, None)] * n + [(0, 1.0)], method="highs")
        expected = bool(res.status == 0 and -res.fun > 1e-12)
        assert _chebyshev_interior(N, lo, hi) == expected
        answers.add(expected)
    assert answers == {True, False}  # both answers met
