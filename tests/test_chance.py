"""The chance constraints are calibrated: sampled violation rates per row and per step (paper Section 3.3).

At recorded closed-loop states of the robot's granularity controller (risk p = 0.8, 0.9, 0.99), the
plan of the stochastic segment is sampled from the coarse model's own Gaussian (eqs. ``decomp``,
``propagation``): ``xi_Ns = z_Ns + e`` with ``e ~ N(0, Sigma_Ns)``, then
``xi_{k+1} = A xi_k + B v_k + G w_k`` with ``v_k = -K_c xi_k + c_k``, ``c_k = v_k + K_c z_k`` from the plan
and a fresh ``w_k ~ N(0, Sigma_w)`` each step.  Each row is then checked against the rate that
eq. ``probeq_analytic`` promises, per row and per step:

* a road row of Xi (``-0.5 <= p_y <= 2.5``) that is active in the plan: its violation rate lies in the
  two-sided 3-sigma binomial band of ``1 - p`` (too few violations is over-tightening); an inactive one:
  at most the band's upper end;
* an obstacle row (the ellipse in the paper's form, eq. (7): the first-order cut of
  ``g = |p - m|^2 - 1`` at the planned position, whose crossing has probability ``1 - p`` where
  ``g(z) = gamma``; the box: its supporting halfspace): the rate of entering the obstacle itself
  (ellipse ``a = b = 1`` of the moving obstacle at that step, box enlarged by the robot radius) is at
  most the band's upper end, and no sample enters without crossing the row's halfspace at the planned
  position (the obstacle lies beyond it); the
  mean crossing rate of the active halfspaces lies in the two-sided band (the margin is neither too
  small nor too large), each row's below ``1 - p + 5 sigma``;
* the joint rate (any row of any step violated) is measured and reported; nothing bounds it by ``1 - p``.

The reference is written from the paper's printed numbers (Section 4.1), not from granmpc: its own
covariance recursion (closed form), quantile (``statistics.NormalDist``), supporting halfspaces and
obstacle tests; each is compared with the library's where the library has one.

``python tests/test_chance.py [samples]`` prints the measured rates (the numbers of docs/guarantees.md).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from statistics import NormalDist

import numpy as np
import pytest

from granmpc import Controller, Status
from granmpc.horizon import SegmentKind
from granmpc.options import controller_keywords
from granmpc.study.reproduction.paper import study_controller, study_tightening

RISKS = (0.8, 0.9, 0.99)
SAMPLES = 20_000
SEED = 2020
BAND_SIGMAS = 3.0
#: a row is active when its planned slack (c - margin) - n^T z is at most this (the QP's back-off is 1e-4)
ACTIVE_TOL = 1e-3

# ---- the paper's numbers (Section 4.1): coarse model, horizon, road, obstacles, disturbance
DT = 0.2
A_C, B_C, G_C = np.eye(2), DT * np.eye(2), np.eye(2)
K_C = np.diag([2.32, 4.14])  # granmpc's sign convention: v = -K_c xi + c
SIGMA_W = 0.1 * np.eye(2)
NS, NL = 7, 13
ROAD = (-0.5, 2.5)
V_MAX = 3.0  # V: |v| <= 3, the projection of |v_x|, |v_y| <= 3
ELLIPSE_START, ELLIPSE_VELOCITY = np.array([6.0, 0.0]), np.array([0.6, 0.0])  # a = b = 1
BOX_LOWER, BOX_UPPER = np.array([10.5, 1.5]), np.array([15.5, 3.5])  # (11, 2)-(15, 3) grown by the radius 0.5
D_HALF = np.array([0.0, 0.1, 0.0, 0.1])  # |d_vx|, |d_vy| <= 0.1

#: closed-loop starts (detailed state (px, vx, py, vy), absolute step) and why each is there
STARTS = {
    "paper start": ((0.0, 0.0, 0.0, 0.0), 0),  # the paper's run: plans around the moving obstacle
    "heading for the road edge": ((0.0, 0.0, 0.0, -1.0), 0),  # plans along p_y >= -0.5 behind the obstacle
    "behind the obstacle at the box": ((9.0, 1.0, 1.1, 0.0), 30),  # squeezed between obstacle and box
}
#: steps of each closed loop (offsets from its start) whose plans are sampled: the first converged plan at or
#: after each offset (a plan that hit the iteration cap is linearised at an iterate that is not its own)
SAMPLED_STEPS = (0, 4)
LOOP_STEPS = 8


# ------------------------------------------------------------------------------------------ the reference
def quantile(p: float) -> float:
    return NormalDist().inv_cdf(p)


def band(p: float, samples: int = SAMPLES) -> tuple[float, float]:
    """Two-sided ``BAND_SIGMAS`` binomial band of the violation rate ``1 - p``."""
    q = 1.0 - p
    s = BAND_SIGMAS * np.sqrt(q * (1.0 - q) / samples)
    return q - s, q + s


def reference_covariances() -> np.ndarray:
    """``Sigma_Ns .. Sigma_N`` of eq. ``propagation`` from ``Sigma_0 = 0`` (closed form: ``Phi_c``, ``G Sigma_w G^T``
    are diagonal here), shape (NL + 1, 2, 2)."""
    phi = np.diag(A_C - B_C @ K_C)  # (0.536, 0.172)
    W = G_C @ SIGMA_W @ G_C.T
    assert np.count_nonzero(W - np.diag(np.diag(W))) == 0
    k = np.arange(NS, NS + NL + 1)[:, None]
    var = np.diag(W) * (1.0 - phi ** (2 * k)) / (1.0 - phi**2)
    return var[:, :, None] * np.eye(2)


def ellipse_centres(steps: np.ndarray) -> np.ndarray:
    return ELLIPSE_START + np.outer(np.asarray(steps) * DT, ELLIPSE_VELOCITY)


def ellipse_halfspaces(z: np.ndarray, steps: np.ndarray, form: str = "gradient") -> tuple[np.ndarray, np.ndarray]:
    """``n^T p <= c`` (unit ``n``) outside the unit circle: the paper's first-order cut of ``g = |p - m|^2 - 1`` at
    ``z``, ``g(z) + grad g^T (p - z) >= 0`` with ``grad g = 2 (z - m)`` (``form="gradient"``), or the tangent at the
    radial projection of ``z`` (``"tangent"``)."""
    m = ellipse_centres(steps)
    r = np.linalg.norm(z - m, axis=1)
    u = (z - m) / r[:, None]
    if form == "gradient":  # divided by |grad g| = 2 r:  -u^T p <= -u^T z + (r^2 - 1) / (2 r)
        return -u, np.einsum("ij,ij->i", -u, z) + (r**2 - 1) / (2 * r)
    return -u, np.einsum("ij,ij->i", -u, m + u)


def box_halfspaces(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Halfspace through the box point closest to ``z`` (``z`` outside the box)."""
    q = np.clip(z, BOX_LOWER, BOX_UPPER)
    d = z - q
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    assert np.all(dist > 0), "a planned position inside the box"
    n = -d / dist
    return n, np.einsum("ij,ij->i", n, q)


def inside_ellipse(xi: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """(k, M) samples strictly inside the ellipse a = b = 1 of step ``steps[i]``."""
    return np.sum((xi - ellipse_centres(steps)[:, None, :]) ** 2, axis=-1) < 1.0


def inside_box(xi: np.ndarray) -> np.ndarray:
    return np.all((xi > BOX_LOWER) & (xi < BOX_UPPER), axis=-1)


def sample_segment(z: np.ndarray, v: np.ndarray, Sigma_Ns: np.ndarray, rng: np.random.Generator,
                   samples: int = SAMPLES) -> np.ndarray:
    """(NL + 1, M, 2) coarse-model trajectories about the plan ``(z, v)`` with the tube feedback ``-K_c (xi - z)``."""
    c = v + z[:-1] @ K_C.T
    xi = np.empty((z.shape[0], samples, 2))
    xi[0] = z[0] + rng.standard_normal((samples, 2)) @ np.linalg.cholesky(Sigma_Ns).T
    Lw = np.linalg.cholesky(SIGMA_W)
    for i in range(z.shape[0] - 1):
        vi = c[i] - xi[i] @ K_C.T
        w = rng.standard_normal((samples, 2)) @ Lw.T
        xi[i + 1] = xi[i] @ A_C.T + vi @ B_C.T + w @ G_C.T
    return xi


# ------------------------------------------------------------------------------------------ measurement
@dataclass
class Rows:
    """Rows of one kind over the steps of a plan."""

    kind: str  #: "road lower", "road upper", "ellipse", "box"
    slack: np.ndarray  #: (k,) planned slack (c - margin) - n^T z
    rate: np.ndarray  #: (k,) sampled rate of n^T xi > c (crossing the row's halfspace)
    enter: np.ndarray  #: (k,) obstacles: sampled rate of entering the obstacle; road rows: = rate

    @property
    def active(self) -> np.ndarray:
        return np.abs(self.slack) <= ACTIVE_TOL

    @property
    def obstacle(self) -> bool:
        return not self.kind.startswith("road")


@dataclass
class PlanResult:
    label: str  #: start and absolute step
    rows: list[Rows]
    joint: float  #: sampled rate of "any row of any step violated" (road left, ellipse or box entered)
    paper_enter: np.ndarray  #: entering rate at the active ellipse rows moved to eq. (7)'s radius
    qp_radius: np.ndarray  #: distance from the ellipse centre of the active ellipse rows
    paper_radius: np.ndarray  #: the radius eq. (7) asks for in the same direction
    input_rate: np.ndarray  #: sampled rate of |v| > V_MAX at the nominal inputs on a bound of V (not a chance row)


@dataclass
class Measurement:
    p: float
    samples: int
    plans: list[PlanResult] = field(default_factory=list)

    def rows(self, kind: str | None = None, obstacle: bool | None = None) -> list[Rows]:
        return [r for pl in self.plans for r in pl.rows
                if (kind is None or r.kind == kind) and (obstacle is None or r.obstacle == obstacle)]

    def rates(self, active: bool, *, kind=None, obstacle=None, enter=False) -> np.ndarray:
        rs = self.rows(kind, obstacle)
        return np.concatenate([(r.enter if enter else r.rate)[r.active == active] for r in rs] or [np.zeros(0)])


def controller(robot, p: float, form: str = "gradient") -> Controller:
    """The study's granularity controller (paper tightening, PIQP) with the risk ``p`` and the ellipse's form.

    A single start (no side choice): the starts of :data:`STARTS` are chosen for the rows their plans make
    active (along the road edge behind the obstacle, squeezed at the box), which the side choice would avoid.
    """
    h = dataclasses.replace(robot.horizon("granularity"), risk=p)
    return Controller(h, robot.obstacles, tightening={0: study_tightening(robot, "paper")}, solver="piqp",
                      **controller_keywords({**robot.tightening, "chance_obstacles": form, "side_choice": False}))


def closed_loop(ctrl: Controller, x0, k0: int, steps: int, seed: int):
    """``(k, x, info)`` of each step of a closed loop on the detailed model with ``d`` uniform on ``D``."""
    det = ctrl.model
    rng = np.random.default_rng(seed)
    x, out = np.array(x0, dtype=float), []
    ctrl.reset()
    for k in range(k0, k0 + steps + 1):
        u, info = ctrl.step(x, k)
        out.append((k, x.copy(), info))
        x = det.A @ x + det.B @ u + rng.uniform(-D_HALF, D_HALF)
    return out


def check_plan(info, k: int):
    """The sampled plan: converged, with the paper's step bookkeeping, dynamics and projection."""
    assert info.status is Status.OPTIMAL, f"step {k}: {info.status} (the halfspaces are those of a converged iterate)"
    robust, stoch = info.plan
    assert robust.kind is SegmentKind.ROBUST and stoch.kind is SegmentKind.STOCHASTIC
    np.testing.assert_array_equal(stoch.steps, k + NS + np.arange(NL + 1))
    z, v = stoch.states, stoch.inputs
    np.testing.assert_allclose(z[1:], z[:-1] @ A_C.T + v @ B_C.T, atol=1e-7)  # nominal: z+ = A z + B v
    xN = robust.states[-1]  # (px, vx, py, vy): (z, v)_Ns = Proj(x_nom_Ns, u_nom_Ns)
    np.testing.assert_allclose(z[0], xN[[0, 2]], atol=1e-7)
    np.testing.assert_allclose(v[0], xN[[1, 3]], atol=1e-7)
    return z, v, stoch.steps


def measure_plan(robot, label: str, info, k: int, p: float, rng, samples: int, form: str) -> PlanResult:
    """Rows, sampled rates, joint rate and eq. (7)'s comparison of one plan."""
    z, v, steps = check_plan(info, k)
    Sigma = reference_covariances()
    xi = sample_segment(z, v, Sigma[0], rng, samples)
    e = xi - z[:, None, :]
    for i in (0, NL // 2, NL):  # the sampler reproduces eq. propagation
        np.testing.assert_allclose(np.cov(e[i].T), Sigma[i], rtol=0.05, atol=4e-3)  # about 4 standard errors
    q = quantile(p)

    def rows(kind, n, c, inside=None):
        margin = q * np.sqrt(np.einsum("ki,kij,kj->k", n, Sigma, n))
        cross = np.einsum("kmi,ki->km", xi, n) > c[:, None]
        if inside is not None:
            assert not np.any(inside & ~cross), f"{kind}: a sample inside the obstacle short of its halfspace"
        hit = cross if inside is None else inside
        return Rows(kind, c - margin - np.einsum("ki,ki->k", n, z), cross.mean(axis=1), hit.mean(axis=1)), hit

    k1 = np.ones(z.shape[0])
    lo, hit_lo = rows("road lower", np.tile([0.0, -1.0], (z.shape[0], 1)), -ROAD[0] * k1)
    hi, hit_hi = rows("road upper", np.tile([0.0, 1.0], (z.shape[0], 1)), ROAD[1] * k1)
    ne, ce = ellipse_halfspaces(z, steps, form)
    nb, cb = box_halfspaces(z)
    # the library's geometry agrees with the reference
    ell, box = robot.obstacles
    for (n, c), ob in (((ne, ce), ell), ((nb, cb), box)):
        n2, c2 = ob.first_order_cuts(z, steps) if form == "gradient" else ob.supporting_halfspaces(z, steps)
        np.testing.assert_allclose(n2, n, atol=1e-10)
        np.testing.assert_allclose(c2, c, atol=1e-10)
    in_e, in_b = inside_ellipse(xi, steps), inside_box(xi)
    for i in (0, NL):
        np.testing.assert_array_equal(ell.distance_function(xi[i], np.full(samples, steps[i])) < 0, in_e[i])
        np.testing.assert_array_equal(box.distance_function(xi[i], steps[i]) < 0, in_b[i])
    el, hit_e = rows("ellipse", ne, ce, in_e)
    bx, hit_b = rows("box", nb, cb, in_b)
    joint = float(np.any(hit_lo | hit_hi | hit_e | hit_b, axis=0).mean())
    # eq. (7): g(z) >= Phi^-1(p) sqrt(grad g^T Sigma grad g), g = |p - m|^2 - 1, on the same ray: r^2 - 1 = 2 q r s
    act = el.active
    m = ellipse_centres(steps)[act]
    r_qp = np.linalg.norm(z[act] - m, axis=1)
    u = (z[act] - m) / r_qp[:, None]
    s = np.sqrt(np.einsum("ki,kij,kj->k", u, Sigma[act], u))
    r7 = q * s + np.sqrt((q * s) ** 2 + 1.0)
    moved = e[act] + (m + r7[:, None] * u)[:, None, :]  # the same errors about eq. (7)'s nominal point
    paper_enter = (np.sum((moved - m[:, None, :]) ** 2, axis=-1) < 1.0).mean(axis=1)
    # V acts on the nominal input only (as in the paper): v = v_nom - K_c e leaves it at half the samples
    on_bound = np.abs(V_MAX - np.abs(v)) <= ACTIVE_TOL  # (NL, 2)
    v_samples = v[:, None, :] - e[:-1] @ K_C.T
    over = (np.abs(v_samples) > V_MAX).mean(axis=1)
    return PlanResult(f"{label}, k = {k}", [lo, hi, el, bx], joint, paper_enter, r_qp, r7, over[on_bound])


def measure(robot, p: float, samples: int = SAMPLES, form: str = "gradient") -> Measurement:
    ctrl = controller(robot, p, form)
    # the QP's covariances are the paper's recursion (Sigma_Ns from Sigma_0 = 0 over Ns steps)
    np.testing.assert_allclose(ctrl.qp.covariances[1], reference_covariances(), rtol=1e-12, atol=0)
    rng = np.random.default_rng([SEED, int(round(p * 1000))])
    out = Measurement(p, samples)
    for label, (x0, k0) in STARTS.items():
        loop = closed_loop(ctrl, x0, k0, LOOP_STEPS, seed=SEED)
        used: set[int] = set()
        for i in SAMPLED_STEPS:
            k, _, info = next(s for s in loop[i:] if s[2].status is Status.OPTIMAL and s[0] not in used)
            used.add(k)
            out.plans.append(measure_plan(robot, label, info, k, p, rng, samples, form))
    return out


_MEASURED: dict[tuple[float, str], Measurement] = {}


def measured(robot, p: float, form: str = "gradient") -> Measurement:
    if (p, form) not in _MEASURED:
        _MEASURED[p, form] = measure(robot, p, form=form)
    return _MEASURED[p, form]


def report(meas: Measurement) -> str:
    """A Markdown table of one risk's measured rates."""
    p = meas.p
    lo, hi = band(p, meas.samples)
    lines = [f"p = {p}: 1 - p = {1 - p:.3f}, 3-sigma band [{lo:.4f}, {hi:.4f}] (M = {meas.samples})", "",
             "| plan | active road rows: rate | active ellipse rows: halfspace / entering | "
             "active box rows: halfspace / entering | joint |", "|---|---|---|---|---|"]

    def span(x):
        return "–" if x.size == 0 else f"{x.size}: {x.min():.4f}–{x.max():.4f}"

    for pl in meas.plans:
        road = np.concatenate([r.rate[r.active] for r in pl.rows if not r.obstacle])
        el, bx = pl.rows[2], pl.rows[3]
        lines.append(f"| {pl.label} | {span(road)} | {span(el.rate[el.active])} / {span(el.enter[el.active])} | "
                     f"{span(bx.rate[bx.active])} / {span(bx.enter[bx.active])} | {pl.joint:.4f} |")
    road = meas.rates(True, obstacle=False)
    lines += ["", f"all plans: active road rows {span(road)} (mean {road.mean() if road.size else np.nan:.4f}); "
              f"inactive road rows max {meas.rates(False, obstacle=False).max():.4f}"]
    for kind in ("ellipse", "box"):
        a, a_in = meas.rates(True, kind=kind), meas.rates(True, kind=kind, enter=True)
        rest = meas.rates(False, kind=kind, enter=True)
        lines.append(f"{kind}: active rows {a.size}, halfspace mean {a.mean():.4f}, entering mean {a_in.mean():.4f}"
                     f" (max {a_in.max():.4f}); inactive rows entering max {rest.max():.4f}"
                     if a.size else f"{kind}: no active row")
    r_qp = np.concatenate([pl.qp_radius for pl in meas.plans])
    r7 = np.concatenate([pl.paper_radius for pl in meas.plans])
    p7 = np.concatenate([pl.paper_enter for pl in meas.plans])
    if r_qp.size:
        lines.append(f"eq. (7) at the active ellipse rows: radius {r7.min():.3f}–{r7.max():.3f} (QP {r_qp.min():.3f}–"
                     f"{r_qp.max():.3f}), entering mean {p7.mean():.4f} (max {p7.max():.4f})")
    vr = np.concatenate([pl.input_rate for pl in meas.plans])
    if vr.size:
        lines.append(f"nominal inputs on a bound of V: {vr.size}, sampled |v| > 3 at {vr.min():.4f}–{vr.max():.4f}")
    joints = [pl.joint for pl in meas.plans]
    lines.append(f"joint rate over the plans: {min(joints):.4f}–{max(joints):.4f}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------ tests
def test_reference_is_the_papers_model(robot):
    """The sampler's numbers are the scenario's coarse model, horizon and obstacles (paper Section 4.1)."""
    m = robot.models["coarse"]
    for name, ours in (("A", A_C), ("B", B_C), ("G", G_C), ("gain", K_C), ("noise_cov", SIGMA_W)):
        np.testing.assert_array_equal(getattr(m, name), ours, err_msg=name)
    segs = robot.horizon("granularity").segments
    assert [(s.kind, s.steps) for s in segs] == [(SegmentKind.ROBUST, NS), (SegmentKind.STOCHASTIC, NL)]
    X = robot.sets["coarse"][0]
    np.testing.assert_array_equal(X.lower, [-np.inf, ROAD[0]])
    np.testing.assert_array_equal(X.upper, [np.inf, ROAD[1]])
    ell, box = robot.obstacles
    np.testing.assert_array_equal(ell.semi_axes, [1.0, 1.0])
    np.testing.assert_allclose(ell.centers([0, 10]), ellipse_centres([0, 10]), atol=1e-12)
    np.testing.assert_array_equal(box.lower, BOX_LOWER)
    np.testing.assert_array_equal(box.upper, BOX_UPPER)
    np.testing.assert_array_equal(robot.models["detailed"].disturbance.upper, D_HALF)
    V = robot.sets["coarse"][1]
    np.testing.assert_array_equal(V.upper, [V_MAX, V_MAX])
    np.testing.assert_array_equal(V.lower, [-V_MAX, -V_MAX])
    # Sigma_Ns: the recursion run for Ns steps from 0, not 0 and not the stationary covariance
    S = reference_covariances()
    np.testing.assert_allclose(np.diag(S[0]), [0.14028804, 0.10304859], rtol=1e-7)


def test_rebuilt_controller_is_the_studys(robot):
    """At the scenario's own risk the rebuilt controller plans what ``study_controller`` plans."""
    assert robot.risk == 0.8
    _, a = controller(robot, 0.8).step(robot.initial_state, 0)
    _, b = study_controller(robot, "granularity", "paper", solver="piqp", side_choice=False).step(
        robot.initial_state, 0)
    for pa, pb in zip(a.plan, b.plan):
        np.testing.assert_allclose(pa.states, pb.states, atol=1e-9)


def check_calibrated(meas: Measurement) -> None:
    """The assertions of the module docstring, on every row of every sampled plan."""
    p = meas.p
    lo, hi = band(p, meas.samples)
    gross = (1 - p) + 5 / BAND_SIGMAS * (hi - (1 - p))
    for pl in meas.plans:
        for r in pl.rows:
            where = f"p = {p}, {pl.label}, {r.kind}"
            assert np.all(r.slack >= -ACTIVE_TOL), f"{where}: the plan violates the reference's tightened row"
            if not r.obstacle:
                act = r.active
                assert np.all((r.rate[act] >= lo) & (r.rate[act] <= hi)), (
                    f"{where}: active rows violated at {r.rate[act]}, outside the band [{lo:.4f}, {hi:.4f}]")
                assert np.all(r.rate[~act] <= hi), f"{where}: inactive rows violated at {r.rate[~act]} > {hi:.4f}"
            else:
                assert np.all(r.enter <= hi), f"{where}: obstacle entered at {r.enter} > {hi:.4f}"
                # gross check of each halfspace (5 sigma: the per-row 3-sigma test of ~70 rows at 1 - p would
                # fail by chance; their calibration is tested on the mean below)
                assert np.all(r.rate <= gross), f"{where}: halfspace crossed at {r.rate} > {gross:.4f}"
        assert pl.joint >= max(float(r.enter.max()) for r in pl.rows)
    # the test checks something: rows of every kind are active in the sampled plans (a QP tightened more
    # than the reference leaves every row inactive and fails here)
    for kind in ("road lower", "ellipse", "box"):
        assert meas.rates(True, kind=kind).size >= 1, f"p = {p}: no active {kind} row in the sampled plans"
    # the obstacle margins are calibrated: the mean crossing rate of the active halfspaces (each of
    # expectation 1 - p) lies in the band of a single row (valid whatever their correlation)
    crossing = meas.rates(True, obstacle=True)
    assert lo <= crossing.mean() <= hi, f"p = {p}: active obstacle halfspaces crossed at {crossing.mean():.4f} on mean"


@pytest.mark.parametrize("form", ["gradient", "tangent"])
@pytest.mark.parametrize("p", RISKS)
def test_chance_rows_are_calibrated(robot, p, form):
    """Both forms of the ellipse row (the paper's default and the tangent option) are calibrated as rows."""
    meas = measured(robot, p, form)
    print("\n" + report(meas))
    check_calibrated(meas)


@pytest.mark.slow
@pytest.mark.parametrize("p", RISKS)
def test_chance_rows_are_calibrated_finely(robot, p):
    """The same plans with ten times the samples: a band three times narrower."""
    meas = measure(robot, p, samples=10 * SAMPLES)
    print("\n" + report(meas))
    check_calibrated(meas)


@pytest.mark.parametrize("p", RISKS)
def test_joint_rate_exceeds_the_per_row_bound(robot, p):
    """The guarantee is per row and per step: with several active rows the joint rate exceeds ``1 - p``."""
    meas = measured(robot, p)
    _, hi = band(p, meas.samples)
    assert max(pl.joint for pl in meas.plans) > hi


@pytest.mark.parametrize("p", RISKS)
def test_papers_ellipse_form_is_the_default_and_the_more_conservative(robot, p):
    """Eq. (7) linearises g = |p - m|^2 - 1 (convex) at z: its first-order cut lies outside the tangent, so it asks
    for a larger radius (at sigma^2 = 0.103, p = 0.8: 1.306 against 1.270) and its sampled entering rate is lower;
    both are at most 1 - p.  The default controller keeps eq. (7)'s radius at its active rows; the tangent option
    keeps the smaller one."""
    for form in ("gradient", "tangent"):
        meas = measured(robot, p, form)
        _, hi = band(p, meas.samples)
        assert sum(pl.qp_radius.size for pl in meas.plans) >= 1
        for pl in meas.plans:
            el = pl.rows[2]
            if form == "gradient":
                np.testing.assert_allclose(pl.qp_radius, pl.paper_radius, atol=ACTIVE_TOL)
            else:
                assert np.all(pl.paper_radius > pl.qp_radius + 0.01)
                assert np.all(pl.paper_enter <= el.enter[el.active] + 1e-12)
            assert np.all(pl.paper_enter <= hi)


def test_stochastic_inputs_are_bounded_on_the_nominal_only(robot):
    """What is not chance-constrained: V bounds the nominal input ``v = -K_c z + c`` (paper eq. modifiedocp), so a
    plan whose nominal input sits on ``|v| = 3`` has the sampled input ``v - K_c e`` beyond it half of the time."""
    meas = measured(robot, 0.8)
    rates = np.concatenate([pl.input_rate for pl in meas.plans])
    lo, hi = band(0.5, meas.samples)
    assert rates.size >= 1 and np.all((rates >= lo) & (rates <= hi)), rates


if __name__ == "__main__":  # python tests/test_chance.py [samples]
    import sys

    from granmpc.study.scenario import load_scenario

    scenario = load_scenario("robot_paper")
    for risk in RISKS:
        print(report(measure(scenario, risk, int(sys.argv[1]) if len(sys.argv) > 1 else SAMPLES)), end="\n\n")
