"""The paper's simulation study (Section 4): tightening modes and the study's controllers.

Three tightening modes for the robust segments:

* ``"computed"``: granmpc's own sets — ``Z`` from the disturbance set ``D`` of the scenario
  (:func:`~granmpc.invariant.minimal_rpi`), constraints ``X ⊖ Z``, ``U ⊖ K Z``, obstacle
  halfspaces moved by the support function of ``C Z``;
* ``"paper-literal"``: every tightened value the paper publishes in Section 4.1, as printed
  (``|a| <= 1.73``, ``|v| <= 2.26``, ``-0.22 <= p_y <= 2.22``, robust ellipse ``a = b = 2.10``,
  robust box ``(10.2, 1.2)-(15.8, 3.8)``);
* ``"paper"`` (default of the reproduction): the published values with one documented
  deviation, the robust ellipse margin (semi-axis minus the true semi-axis 1): read literally,
  the published 2.10 leaves the robot no way past the obstacle (issue 3, item 6), so the default
  uses :data:`DEFAULT_ELLIPSE_MARGIN`, a margin inside the band in which both R+SMPC methods pass
  and single-model RMPC does not (measured by the margin sweep of ``granmpc reproduce``).

In the two ``paper`` modes the tube set ``Z`` of the initial constraint ``x_0 - x_nom_0 ∈ Z`` is
still computed from ``D`` (the paper does not publish ``Z``).  Every published value is at least
as tight as the computed one (see ``granmpc sets``), so the tube guarantee of the computed ``Z``
carries over to the published constraints.
"""

from __future__ import annotations

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle
from ..errors import ValidationError
from ..tightening import RobustTightening
from ..sets import Box

__all__ = ["TIGHTENING_MODES", "DEFAULT_ELLIPSE_MARGIN", "METHODS", "COLD_STARTS", "study_tightening",
           "study_controller", "literal_margin", "computed_margin", "above_guess"]

TIGHTENING_MODES = ("paper", "paper-literal", "computed")
#: QP back-end of the study unless told otherwise (its margin band was measured with it)
STUDY_SOLVER = "osqp"
#: cold-start linearisation of the sequential-convex solver at step 0: ``hold`` (the controller's
#: default: every predicted position at the current one) or ``above`` (:func:`above_guess`)
COLD_STARTS = ("hold", "above")
METHODS = ("granularity", "single_rsmpc", "single_rmpc")

#: Robust ellipse margin (semi-axis - 1) of ``--tightening paper``; chosen inside the band measured
#: by ``granmpc reproduce``'s margin sweep (README, "Where the paper's numbers lead").
DEFAULT_ELLIPSE_MARGIN = 0.3


def _paper_obstacles(scenario):
    ellipse = next((o for o in scenario.obstacles if isinstance(o, EllipseObstacle)), None)
    box = next((o for o in scenario.obstacles if isinstance(o, BoxObstacle)), None)
    if ellipse is None or box is None:
        raise ValidationError(f"{scenario.source}: the paper's tightening modes need an ellipse and a box obstacle")
    return ellipse, box


def literal_margin(scenario) -> float:
    """The published robust ellipse margin: ``[paper] ellipse_axes`` minus the true semi-axis (1.10)."""
    ellipse, _ = _paper_obstacles(scenario)
    return float(np.max(np.asarray(scenario.paper["ellipse_axes"], float) - ellipse.semi_axes))


def computed_margin(scenario, model: str = "detailed") -> float:
    """Largest distance ``max ||C z||`` of the computed tube ``Z`` in the position plane."""
    from ..invariant import minimal_rpi

    m = scenario.models[model]
    Z = minimal_rpi(m.Phi, m.disturbance, float(scenario.tightening.get("epsilon", 1e-4))).Z
    ellipse, _ = _paper_obstacles(scenario)
    return float(Z.max_norm(m.state_index(ellipse.coordinates))[0])


def study_tightening(scenario, mode: str = "paper", ellipse_margin: float | None = None,
                     model: str = "detailed") -> RobustTightening | None:
    """The robust-segment tightening of a tightening mode (``None`` for ``"computed"``).

    Parameters
    ----------
    scenario : Scenario
        Must have the ``[paper]`` table (``input_max``, ``velocity_max``, ``py_bounds``,
        ``ellipse_axes``, ``box``).
    mode : {"paper", "paper-literal", "computed"}
    ellipse_margin : float, optional
        Robust ellipse margin for ``"paper"`` (default :data:`DEFAULT_ELLIPSE_MARGIN`); ignored by
        the other modes.
    """
    if mode not in TIGHTENING_MODES:
        raise ValidationError(f"tightening must be one of {TIGHTENING_MODES}; got {mode!r}")
    if mode == "computed":
        return None
    need = {"input_max", "velocity_max", "py_bounds", "ellipse_axes", "box"}
    missing = sorted(need - set(scenario.paper))
    if missing:
        raise ValidationError(f"{scenario.source}: tightening {mode!r} needs [paper] keys {missing}")
    m = scenario.models[model]
    eps = float(scenario.tightening.get("epsilon", 1e-4))
    base = RobustTightening.compute(m, eps)
    P = scenario.paper
    names = list(m.state_names)
    lo, hi = np.full(m.nx, -np.inf), np.full(m.nx, np.inf)
    for v in ("vx", "vy"):
        lo[names.index(v)], hi[names.index(v)] = -P["velocity_max"], P["velocity_max"]
    lo[names.index("py")], hi[names.index("py")] = P["py_bounds"]
    umax = float(P["input_max"])
    ellipse, box = _paper_obstacles(scenario)
    if mode == "paper-literal":
        axes = np.asarray(P["ellipse_axes"], float)
    else:
        margin = DEFAULT_ELLIPSE_MARGIN if ellipse_margin is None else float(ellipse_margin)
        if not (margin >= 0 and np.isfinite(margin)):
            raise ValidationError(f"ellipse_margin must be a non-negative number; got {ellipse_margin!r}")
        axes = ellipse.semi_axes + margin
    (bx0, by0), (bx1, by1) = P["box"]
    obstacles = {
        ellipse.name: EllipseObstacle(ellipse.center, axes, ellipse.velocity, ellipse.dt, ellipse.fallback_direction,
                                      ellipse.name, coordinates=ellipse.coordinates),
        box.name: BoxObstacle([bx0, by0], [bx1, by1], 0.0, box.name, coordinates=box.coordinates),
    }
    return RobustTightening(base.Z, base.rpi, state_set=Box(lo, hi),
                            input_set=Box(np.full(m.nu, -umax), np.full(m.nu, umax)), obstacles=obstacles)


def above_guess(height: float = 2.0, length: float = 10.0):
    """Cold-start guess that passes above the obstacle: ``p_y`` ramps to ``height`` over the first
    quarter of the horizon while ``p_x`` advances ``length`` metres (a path over the top)."""

    def guess(k, x0, N):
        t = np.arange(N + 1) / N
        return {("px", "py"): np.column_stack([x0[0] + t * length, np.minimum(height, 4 * height * t)])}

    return guess


def study_controller(scenario, method: str, mode: str = "paper", ellipse_margin: float | None = None,
                     tightening: RobustTightening | None = None, cold_start: str = "hold",
                     steps: list[int] | None = None, **options):
    """Controller of one of the paper's methods under a tightening mode.

    ``tightening`` may pass a pre-computed :func:`study_tightening` (shared between controllers).
    Every robust segment of the method uses it; ``steps`` overrides the segment lengths.
    ``cold_start="above"`` starts the sequential-convex iterations of the first step from
    :func:`above_guess`.  The QP back-end
    is :data:`STUDY_SOLVER` unless ``solver=`` is given.
    """
    if cold_start not in COLD_STARTS:
        raise ValidationError(f"cold_start must be one of {COLD_STARTS}; got {cold_start!r}")
    if cold_start == "above":
        options.setdefault("initial_guess", above_guess())
    # the study's band of margins was measured with OSQP (README); the library default is PIQP
    options.setdefault("solver", STUDY_SOLVER)
    tt = tightening if tightening is not None else study_tightening(scenario, mode, ellipse_margin)
    if tt is None:
        return scenario.controller(method, steps, **options)
    h = scenario.horizon(method, steps)
    robust = {j: tt for j, s in enumerate(h.segments) if s.kind == "robust"}
    return scenario.controller(method, steps, tightening=robust, **options)
