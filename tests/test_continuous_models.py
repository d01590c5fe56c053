"""Models as engineers write them: continuous-time matrices discretised by zero-order hold, the disturbance and the
noise sampled, LQR gains of the models' own stage costs — checked against references written apart from the code
(SciPy's ``cont2discrete``, closed forms, a fine simulation, the hand-discretised quadrotor of tests/data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.signal as sg

from granmpc.models import sampled_disturbance, sampled_noise_cov, zero_order_hold
from granmpc.study.scenario import ScenarioError, load_scenario

DATA = Path(__file__).parent / "data"


def test_zero_order_hold_is_scipys_discretisation(rng):
    A, B = rng.normal(size=(5, 5)), rng.normal(size=(5, 2))
    Ad, Bd = zero_order_hold(A, B, 0.07)
    ref = sg.cont2discrete((A, B, np.eye(5), np.zeros((5, 2))), 0.07, method="zoh")
    np.testing.assert_allclose(Ad, ref[0], atol=1e-12)
    np.testing.assert_allclose(Bd, ref[1], atol=1e-12)


def test_the_sampled_noise_is_van_loans_integral():
    """Scalar: q (e^{2 a dt} - 1) / (2 a); a 2-state system: the integral by a fine trapezoidal rule."""
    a, q, dt = -0.7, 2.0, 0.3
    assert sampled_noise_cov([[a]], None, [[q]], dt)[0, 0] == pytest.approx(q * (np.exp(2 * a * dt) - 1) / (2 * a))
    A, G, S = np.array([[0.0, 1.0], [-2.0, -0.4]]), np.array([[0.0], [1.0]]), np.array([[0.5]])
    taus = np.linspace(0.0, dt, 4001)
    vals = np.array([sla.expm(A * t) @ G @ S @ G.T @ sla.expm(A * t).T for t in taus])
    ref = np.trapezoid(vals, taus, axis=0) if hasattr(np, "trapezoid") else np.trapz(vals, taus, axis=0)
    np.testing.assert_allclose(sampled_noise_cov(A, G, S, dt), ref, atol=1e-9)


def test_the_sampled_disturbance_box_contains_every_sampled_disturbance(rng):
    """Piecewise-constant |w(t)| <= w on 50 sub-intervals, integrated exactly: every sampled d lies in the box; for a
    chain of integrators (A >= 0 entrywise) the box is tight (w held at its bound reaches it)."""
    A, w, dt = np.array([[0.0, 1.0], [-3.0, -0.5]]), np.array([0.0, 0.4]), 0.2
    box = sampled_disturbance(A, w, dt)
    h = dt / 50
    Ah, Bh = zero_order_hold(A, np.eye(2), h)
    for _ in range(200):
        d = np.zeros(2)
        for wk in rng.uniform(-w, w, size=(50, 2)) * rng.choice([0.0, 1.0], size=(50, 1)) + 0.0:
            d = Ah @ d + Bh @ wk
        assert bool(box.contains(d, tol=1e-12))
    chain = np.array([[0.0, 1.0], [0.0, 0.0]])
    tight = sampled_disturbance(chain, w, dt)
    np.testing.assert_allclose(tight.upper, zero_order_hold(chain, np.eye(2), dt)[1] @ w, atol=1e-12)


def test_the_bundled_quadrotor_is_the_hand_discretised_one():
    """planar_quadrotor (continuous time, gain = "lqr") against tests/data/quadrotor.toml, whose matrices and gains
    were discretised and computed by hand (to 4-6 digits); the sampled disturbance bounds the velocities by
    dt x 0.5 as the hand file does, and adds what the accelerations carry into the positions."""
    new, hand = load_scenario("planar_quadrotor"), load_scenario(DATA / "quadrotor.toml")
    for name in ("quad", "point"):
        a, b = new.models[name], hand.models[name]
        np.testing.assert_allclose(a.A, b.A, atol=5e-6)
        np.testing.assert_allclose(a.B, b.B, atol=5e-6)
        np.testing.assert_allclose(a.gain, b.gain, atol=5e-5)
    D = new.models["quad"].disturbance
    np.testing.assert_allclose(D.upper[[1, 3]], 0.05, atol=1e-12)
    np.testing.assert_allclose(D.upper[[0, 2]], 0.5 * 0.1**2 / 2, atol=1e-12)
    assert np.all(D.upper[[4, 5]] == 0)


def test_the_bundled_quadrotor_flies():
    """Its default controller reaches the target past the bird and over the building, no fallback or relaxed step,
    no true constraint violated, inputs in U."""
    from granmpc.simulate import simulate, true_violations

    scen = load_scenario("planar_quadrotor")
    ctrl = scen.controller("granularity")
    loop = simulate(ctrl, scen.initial_state, scen.max_steps, seed=0, stop=scen.stop_at_target(ctrl.model))
    assert loop.stopped and loop.fallback_steps == 0 and loop.relaxed_steps == 0
    seg = ctrl.horizon.segments[0]
    viol = true_violations(loop.states, seg.model, scen.obstacles, seg.state_set)
    assert {"bird", "building"} <= set(viol) and all(np.all(np.asarray(v) <= 0) for v in viol.values())
    assert all(seg.input_set.contains(u, tol=1e-9) for u in loop.inputs)


QUAD_GAIN = 'gain = "lqr"               # the LQR gain of Q and R below'
QUAD_TIME = "continuous = true          # A, B of"


@pytest.mark.parametrize("old, new, message", [
    (QUAD_GAIN, 'gain = "lqx" #', "models.quad.gain' must be a matrix, \"lqr\" or a table"),
    (QUAD_TIME, 'continuous = true\ndiscretisation = "euler" #', "models.quad.discretisation' must be \"zoh\""),
    (QUAD_TIME, 'continuous = "yes" #', "models.quad.continuous' must be true or false"),
    (QUAD_GAIN, "gain = { Q = [[1.0]], S = [[1.0]] } #", "models.quad.gain"),
    ('units = { x = "m",', 'units = { height = "m", x = "m",', "models.quad.units.height': 'height' is not a state"),
])
def test_a_wrong_model_key_is_named(tmp_path, old, new, message):
    text = (Path(__file__).parents[1] / "src/granmpc/study/scenarios/planar_quadrotor.toml").read_text()
    assert old in text
    path = tmp_path / "q.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(ScenarioError, match=message.replace(".", r"\.").replace("(", r"\(")):
        load_scenario(path)


def test_discretisation_applies_to_continuous_models_only(tmp_path):
    text = (DATA / "quadrotor.toml").read_text()
    text = text.replace('kind = "linear"', 'kind = "linear"\ndiscretisation = "zoh"', 1)
    path = tmp_path / "q.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError, match="applies to a model with continuous = true"):
        load_scenario(path)


def test_single_model_rsmpc_is_declared_in_one_line(tmp_path):
    """A stochastic segment on the linear model runs on its Gaussian copy (the same matrices and gain, the noise
    derived from its disturbance: diag(w²)), reached by the identity projection; it flies like the others."""
    from granmpc.models import GaussianModel, Projection
    from granmpc.simulate import simulate

    text = (Path(__file__).parents[1] / "src/granmpc/study/scenarios/planar_quadrotor.toml").read_text()
    text += ('\n[methods.single_rsmpc]\nsegments = [{ model = "quad", steps = 7, kind = "robust" },'
             ' { model = "quad", steps = 13, kind = "stochastic" }]\n')
    path = tmp_path / "q.toml"
    path.write_text(text)
    scen = load_scenario(path)
    quad, copy = scen.models["quad"], scen.models["quad (Gaussian copy)"]
    assert isinstance(copy, GaussianModel) and np.array_equal(copy.A, quad.A) and np.array_equal(copy.gain, quad.gain)
    np.testing.assert_allclose(copy.noise_cov, np.diag(quad.disturbance.upper ** 2), atol=1e-15)
    h = scen.horizon("single_rsmpc")
    assert [s.model.name for s in h.segments] == ["quad", "quad (Gaussian copy)"]
    assert np.array_equal(h.projections[0].matrix, np.eye(quad.nx + quad.nu))
    assert "single_rsmpc" in scen.methods and scen.raw["methods"]["single_rsmpc"]["segments"][1]["model"] == "quad"
    ctrl = scen.controller("single_rsmpc")
    loop = simulate(ctrl, scen.initial_state, scen.max_steps, seed=0, stop=scen.stop_at_target(ctrl.model))
    assert loop.stopped and loop.fallback_steps == 0 and loop.relaxed_steps == 0
    # the same through the API
    again = GaussianModel.copy_of(quad)
    np.testing.assert_allclose(again.noise_cov, copy.noise_cov)
    assert Projection.identity(quad, again).matrix.shape == (8, 8)


def test_a_python_control_statespace_makes_a_model():
    """control.StateSpace (the extra 'control'): a continuous system discretised by zero-order hold (SciPy's
    reference), the LQR gain of the given weights on the discrete model; a discrete one taken as it is; wrong
    input named."""
    control = pytest.importorskip("control")
    from granmpc import Box
    from granmpc.errors import ValidationError
    from granmpc.models import GaussianModel, LinearModel, lqr_gain

    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])
    sys_c = control.ss(A, B, np.eye(2), np.zeros((2, 1)))
    m = LinearModel.from_statespace(sys_c, "lqr", dt=0.1, Q=np.eye(2), R=np.eye(1),
                                    disturbance=Box.symmetric([0.0, 0.01]), name="di")
    ref = sg.cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), 0.1, method="zoh")
    np.testing.assert_allclose(m.A, ref[0], atol=1e-12)
    np.testing.assert_allclose(m.gain, lqr_gain(ref[0], ref[1], np.eye(2), np.eye(1)), atol=1e-10)
    sys_d = control.ss(ref[0], ref[1], np.eye(2), np.zeros((2, 1)), 0.1)
    g = GaussianModel.from_statespace(sys_d, m.gain, noise_cov=np.eye(2) * 1e-3, name="g")
    np.testing.assert_allclose(g.B, ref[1], atol=1e-12)
    with pytest.raises(ValidationError, match="needs dt"):
        LinearModel.from_statespace(sys_c, np.zeros((1, 2)))
    with pytest.raises(ValidationError, match="sampled at dt = 0.1; got dt = 0.2"):
        LinearModel.from_statespace(sys_d, np.zeros((1, 2)), dt=0.2)
    with pytest.raises(ValidationError, match="expected a control.StateSpace"):
        LinearModel.from_statespace("not a system", np.zeros((1, 2)))
    with pytest.raises(ValidationError, match=r"needs the weights \['R'\]"):
        LinearModel.from_statespace(sys_c, "lqr", dt=0.1, Q=np.eye(2))
