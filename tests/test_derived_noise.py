"""The coarse model's noise derived from the detailed model, against a simulation of the closed loop."""

import numpy as np
import pytest

from granmpc.errors import ScenarioError
from granmpc.models import derived_noise_cov


def _simulated_error_cov(projection, steps=200_000, seed=0):
    """Covariance of the coarse model's one-step error on the real closed loop minus the same on the nominal one
    (the part the disturbance causes), with d_i = ±w_i at random: computed from trajectories, not the formula."""
    det, coarse = projection.source, projection.target
    Px, _ = projection.state_part
    Qx, Qu = projection.input_part
    w = det.disturbance.upper
    rng = np.random.default_rng(seed)
    x, xn = np.zeros(det.nx), np.zeros(det.nx)
    errs = []
    for k in range(steps):
        nu = np.zeros(det.nu)
        u, un = -det.gain @ x + nu, -det.gain @ xn + nu
        d = w * rng.choice([-1.0, 1.0], size=det.nx)
        x1, xn1 = det.A @ x + det.B @ u + d, det.A @ xn + det.B @ un
        e_real = Px @ x1 - coarse.A @ (Px @ x) - coarse.B @ (Qx @ x + Qu @ u)
        e_nom = Px @ xn1 - coarse.A @ (Px @ xn) - coarse.B @ (Qx @ xn + Qu @ un)
        if k > 200:
            errs.append(e_real - e_nom)
        x, xn = x1, xn1
    return np.cov(np.array(errs).T)


@pytest.mark.parametrize("target", ["coarse", "detailed_gaussian"])
def test_derived_noise_matches_the_simulated_closed_loop(robot, target):
    proj = robot.projections[("detailed", target)]
    G = robot.models[target].G
    derived = derived_noise_cov(proj, G)
    sim = _simulated_error_cov(proj, steps=100_000)
    Gp = np.linalg.pinv(G)
    sim_w = Gp @ sim @ Gp.T
    assert np.allclose(derived, sim_w, rtol=0.05, atol=0.01 * np.abs(sim_w).max())


def test_derived_noise_of_the_robot_against_the_papers_choice(robot):
    # the paper's hand-picked 0.1 I is about a thousand times the coarse model's one-step error under D
    coarse = derived_noise_cov(robot.projections[("detailed", "coarse")], robot.models["coarse"].G)
    assert coarse == pytest.approx(np.diag([8.93e-5, 8.93e-5]), rel=2e-3)
    # a model equal to the detailed one with the noise where d acts: the disturbance's own largest variance
    same = derived_noise_cov(robot.projections[("detailed", "detailed_gaussian")], robot.models["detailed_gaussian"].G)
    assert same == pytest.approx(0.01 * np.eye(2), rel=1e-9)


def test_scenario_option_derived(robot):
    s = robot.with_overrides((("models.coarse.noise_cov", "derived"),))
    want = derived_noise_cov(robot.projections[("detailed", "coarse")], robot.models["coarse"].G)
    assert np.allclose(s.models["coarse"].noise_cov, want)
    assert s.projections[("detailed", "coarse")].target is s.models["coarse"]  # the projections use the new model
    with pytest.raises(ScenarioError, match="must be a matrix or \"derived\""):
        robot.with_overrides((("models.coarse.noise_cov", "guess"),))


def test_a_coarse_model_with_derived_noise_needs_no_model_built_first():
    """``GaussianModel.derived`` from the detailed model, the projection matrix and the coarse dynamics alone equals
    the derivation through a hand-built projection; a noiseless target (a LinearModel) gives the same covariance;
    ``G`` defaults to the target's own."""
    import numpy as np

    from granmpc import Box, GaussianModel, LinearModel, Projection, derived_noise_cov

    dt = 0.2
    A = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]])
    B = np.array([[dt**2 / 2, 0], [dt, 0], [0, dt**2 / 2], [0, dt]])
    det = LinearModel(A, B, [[3.77, 4.67, 0, 0], [0, 0, 3.77, 4.67]], ("px", "vx", "py", "vy"), ("ax", "ay"), "d",
                      disturbance=Box.symmetric([0.01, 0.1, 0.01, 0.1]))
    M = np.zeros((4, 6))
    M[0, 0] = M[1, 2] = M[2, 1] = M[3, 3] = 1
    Kc = np.diag([2.32, 4.14])
    coarse, proj = GaussianModel.derived(np.eye(2), dt * np.eye(2), Kc, ("px", "py"), ("vx", "vy"), "c",
                                         source=det, matrix=M)
    by_hand = GaussianModel(np.eye(2), dt * np.eye(2), Kc, ("px", "py"), ("vx", "vy"), "c", G=np.eye(2),
                            noise_cov=np.eye(2))
    expected = derived_noise_cov(Projection(M, det, by_hand))
    assert np.allclose(coarse.noise_cov, expected, rtol=1e-12, atol=1e-15) and np.all(np.diag(expected) > 0)
    assert proj.source is det and proj.target is coarse
    noiseless = LinearModel(np.eye(2), dt * np.eye(2), Kc, ("px", "py"), ("vx", "vy"), "c")
    assert np.allclose(derived_noise_cov(Projection(M, det, noiseless)), expected, rtol=1e-12, atol=1e-15)
    scaled = GaussianModel(np.eye(2), dt * np.eye(2), Kc, ("px", "py"), ("vx", "vy"), "c", G=2 * np.eye(2),
                           noise_cov=np.eye(2))
    assert np.allclose(derived_noise_cov(Projection(M, det, scaled)), expected / 4, rtol=1e-12, atol=1e-15)
