"""Where the paper scenario's Gaussian noise acts, and what it gives the stochastic segments (paper Section 4.1).

The paper's ``w`` over-approximates the bounded disturbance ``d``, and ``d`` acts on the velocities
(``|d_vx|, |d_vy| <= 0.1``).  The coarse model has positions only, so its ``w`` enters the positions; the
detailed model of single-model R+SMPC has velocities, so its ``w`` enters there.  The position-noise
reading is kept as the method ``single_rsmpc_position_noise``.
"""

import numpy as np

from granmpc.horizon import SegmentKind


def _closed_form(A, B, K, G, W, steps):
    """``Sigma_k`` of ``e+ = (A - B K) e + G w`` from 0 (paper eq. propagation), written out."""
    Phi, S, out = A - B @ K, np.zeros_like(A), []
    for _ in range(steps + 1):
        out.append(S)
        S = Phi @ S @ Phi.T + G @ W @ G.T
    return np.array(out)


def test_single_model_noise_acts_where_the_disturbance_acts(robot):
    det, gauss = robot.models["detailed"], robot.models["detailed_gaussian"]
    d_rows = {det.state_names[i] for i in np.flatnonzero(det.disturbance.upper)}
    w_rows = {gauss.state_names[i] for i in np.flatnonzero(np.any(gauss.G != 0, axis=1))}
    assert d_rows == w_rows == {"vx", "vy"}
    np.testing.assert_array_equal(gauss.noise_cov, robot.models["coarse"].noise_cov)  # the paper's 0.1 I


def test_single_model_stochastic_covariances_follow_the_velocity_noise(robot):
    """The QP's covariances of single-model R+SMPC are eq. propagation with w on the velocities: the positions get
    variance 0.0042 at Ns (the coarse model's: 0.140 / 0.103), the velocities 0.103."""
    ctrl = robot.controller("single_rsmpc")
    seg = ctrl.horizon.segments[1]
    assert seg.kind is SegmentKind.STOCHASTIC and seg.model.name == "detailed_gaussian"
    G = np.array([[0, 0], [1, 0], [0, 0], [0, 1.0]])
    ref = _closed_form(seg.model.A, seg.model.B, seg.model.gain, G, 0.1 * np.eye(2), 20)[7:]
    np.testing.assert_allclose(ctrl.qp.covariances[1], ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.diag(ref[0])[[0, 2]], 0.004206, rtol=1e-3)
    np.testing.assert_allclose(np.diag(ref[0])[[1, 3]], 0.102875, rtol=1e-3)


def test_position_noise_is_kept_as_an_option(robot):
    ctrl = robot.controller("single_rsmpc_position_noise")
    S = ctrl.qp.covariances[1][0]
    coarse = robot.controller("granularity").qp.covariances[1][0]
    ratio = np.diag(S)[[0, 2]] / np.diag(coarse)
    np.testing.assert_allclose(ratio, [0.3434254 / 0.14028804, 0.3434254 / 0.10304859], rtol=1e-6)
    assert np.all(ratio > 2.4)
