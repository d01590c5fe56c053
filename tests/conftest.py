import numpy as np
import pytest

from granmpc.study.scenario import load_scenario


@pytest.fixture(scope="session")
def robot():
    return load_scenario("robot_paper")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_stable(rng, n, rho=0.9):
    """Random matrix with spectral radius ``rho``."""
    M = rng.normal(size=(n, n))
    return M * (rho / np.max(np.abs(np.linalg.eigvals(M))))


def unit_directions(rng, k, n):
    d = rng.normal(size=(k, n))
    return d / np.linalg.norm(d, axis=1, keepdims=True)
