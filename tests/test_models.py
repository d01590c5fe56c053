"""Construction-time validation: each bad input raises a ValueError subclass naming the argument."""

import numpy as np
import pytest

from granmpc import Box, Cost, GaussianModel, Horizon, LinearModel, Projection, Segment
from granmpc.errors import DimensionError, NotFiniteError, StabilityError, ValidationError

A = np.array([[1.0, 0.2], [0.0, 1.0]])
B = np.array([[0.02], [0.2]])
K = np.array([[3.77, 4.67]])


def test_shapes_expected_vs_actual():
    with pytest.raises(DimensionError, match=r"B has the wrong number of rows: expected 2, got 3"):
        LinearModel(A, np.ones((3, 1)))
    with pytest.raises(DimensionError, match=r"gain has the wrong number of columns: expected 2, got 3"):
        LinearModel(A, B, np.ones((1, 3)))
    with pytest.raises(DimensionError, match="A must be square"):
        LinearModel(np.ones((2, 3)), B)
    with pytest.raises(DimensionError, match="disturbance has dimension 3"):
        LinearModel(A, B, K, disturbance=Box.symmetric([0.1] * 3))
    with pytest.raises(DimensionError, match="state_names has the wrong length: expected 2"):
        LinearModel(A, B, K, state_names=["p"])


def test_finite_entries():
    bad = A.copy()
    bad[0, 1] = np.nan
    with pytest.raises(NotFiniteError, match=r"A must be finite; entry \(0, 1\) is nan"):
        LinearModel(bad, B)
    with pytest.raises(NotFiniteError, match="noise_cov must be finite"):
        GaussianModel(A, B, G=np.eye(2), noise_cov=[[np.inf, 0], [0, 1]])


def test_stabilising_gain_sign_convention():
    LinearModel(A, B, K)  # the paper's gain stabilises with u = -K x
    with pytest.raises(StabilityError, match=r"spectral radius of Phi = A - B K is [0-9.]+, expected < 1"):
        LinearModel(A, B, -K)  # the paper's literal Phi = A + B K


def test_disturbance_must_contain_origin():
    with pytest.raises(ValidationError, match="must contain the origin"):
        LinearModel(A, B, K, disturbance=Box([0.1, 0.1], [0.2, 0.2]))


def test_covariance_symmetric_psd():
    with pytest.raises(ValidationError, match="noise_cov must be symmetric"):
        GaussianModel(A, B, G=np.eye(2), noise_cov=[[1, 0.5], [0, 1]])
    with pytest.raises(ValidationError, match=r"noise_cov must be positive semidefinite; its smallest eigenvalue"):
        GaussianModel(A, B, G=np.eye(2), noise_cov=[[1, 0], [0, -1]])
    with pytest.raises(DimensionError, match="noise_cov has the wrong number of rows: expected 1"):
        GaussianModel(A, B, G=np.ones((2, 1)), noise_cov=np.eye(2))


@pytest.mark.parametrize("p", [0.5, 1.0, 0.3, 2.0])
def test_risk_range(p):
    det = LinearModel(A, B, K, disturbance=Box.symmetric([0.0, 0.1]), name="d")
    g = GaussianModel(A, B, K, G=np.eye(2), noise_cov=0.01 * np.eye(2), name="g")
    P = Projection(np.eye(3), det, g)
    c = Cost(np.eye(2), np.eye(1))
    with pytest.raises(ValidationError, match=rf"risk must satisfy 0.5 < risk < 1 .*got {p}"):
        Horizon([Segment(det, 3, "robust", c), Segment(g, 3, "stochastic", c)], [P], risk=p)


def test_projection_checks():
    det = LinearModel(A, B, K, name="d")
    g = GaussianModel(np.eye(1), np.eye(1), G=np.eye(1), noise_cov=[[1.0]], name="g")
    with pytest.raises(DimensionError, match="projection matrix has the wrong number of rows: expected 2"):
        Projection(np.ones((3, 3)), det, g)
    with pytest.raises(ValidationError, match="surjective"):
        Projection(np.array([[1.0, 0, 0], [2.0, 0, 0]]), det, g)


def test_robot_projection_of_constraint_sets(robot):
    P = robot.projections[("detailed", "coarse")]
    X, U, _ = robot.sets["detailed"]
    Xi, V = P.project_sets(X, U)
    np.testing.assert_allclose(Xi.lower, [-np.inf, -0.5])
    np.testing.assert_allclose(Xi.upper, [np.inf, 2.5])
    np.testing.assert_allclose(V.upper, [3.0, 3.0])
    xi, v = P(np.array([1.0, 2.0, 3.0, 4.0]), np.array([5.0, 6.0]))
    np.testing.assert_allclose(xi, [1.0, 3.0])
    np.testing.assert_allclose(v, [2.0, 4.0])


def test_segment_kind_checks():
    det = LinearModel(A, B, K, name="d")  # no disturbance
    c = Cost(np.eye(2), np.eye(1))
    with pytest.raises(ValidationError, match="robust segment needs a LinearModel with a disturbance"):
        Segment(det, 3, "robust", c)
    with pytest.raises(ValidationError, match="kind must be one of 'robust', 'stochastic'; got 'tube'"):
        Segment(det, 3, "tube", c)
    with pytest.raises(ValidationError, match="steps must be a positive integer"):
        Segment(det, 0, "stochastic", c)


def test_a_zonotope_disturbance_is_refused_at_the_model_not_later_at_the_tube():
    import numpy as np
    import pytest

    from granmpc import LinearModel, ValidationError, Zonotope

    with pytest.raises(ValidationError, match="disturbance of model 'z' must be a granmpc Box or Polytope"):
        LinearModel(np.eye(2), np.eye(2), 0.5 * np.eye(2), ("a", "b"), ("u", "v"), "z",
                    disturbance=Zonotope(np.zeros(2), 0.1 * np.eye(2)))
