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
  the published 2.10 leaves the robot no way past the obstacle (README, "Where the paper's numbers
  lead"), so the default
  uses :data:`~granmpc.study.reproduction.config.DEFAULT_ELLIPSE_MARGIN`, a margin inside the band in which
  both R+SMPC methods pass and single-model RMPC does not (measured by the margin sweep of
  ``granmpc reproduce``).

In the two ``paper`` modes the tube set ``Z`` of the initial constraint ``x_0 - x_nom_0 ∈ Z`` is
still computed from ``D`` (the paper does not publish ``Z``).  Every published value is at least
as tight as the computed one (see ``granmpc sets``), so the tube guarantee of the computed ``Z``
carries over to the published constraints.
"""

from __future__ import annotations

import numpy as np

from ...constraints import BoxObstacle, EllipseObstacle
from ...errors import ValidationError
from ...horizon import SegmentKind
from ...sets import Box
from ...settings import choice
from ...tightening import RobustTightening
from ..outcomes import measured_model
from .config import DEFAULT_ELLIPSE_MARGIN, STUDY_SOLVER, ColdStart, TighteningMode

__all__ = ["study_tightening", "study_controller", "paper_controller", "paper_options", "PAPER_FACTORY",
           "literal_margin", "computed_margin", "above_guess", "feasible_starts"]

#: keys of the scenario's ``[paper]`` table the two paper modes need
_PAPER_KEYS = {"input_max", "velocity_max", "py_bounds", "ellipse_axes", "box"}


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


def computed_margin(scenario, model: str | None = None) -> float:
    """Largest distance ``max ||C z||`` of the computed tube ``Z`` in the position plane.

    ``model`` defaults to the measured (first) model of the scenario's first method.
    """
    m = scenario.models[model] if model is not None else measured_model(scenario)
    ellipse, _ = _paper_obstacles(scenario)
    return float(scenario.tube(m.name).Z.max_norm(m.state_index(ellipse.coordinates))[0])


def _paper_state_set(model, P: dict) -> Box:
    """The published tightened state bounds: ``|v| <= velocity_max``, ``p_y`` in ``py_bounds``."""
    names = list(model.state_names)
    lo, hi = np.full(model.nx, -np.inf), np.full(model.nx, np.inf)
    for v in ("vx", "vy"):
        lo[names.index(v)], hi[names.index(v)] = -P["velocity_max"], P["velocity_max"]
    lo[names.index("py")], hi[names.index("py")] = P["py_bounds"]
    return Box(lo, hi)


def _paper_robust_obstacles(scenario, mode: TighteningMode, ellipse_margin: float | None) -> dict:
    """The published robust box and the robust ellipse of ``mode`` (published, or 1 + margin)."""
    P = scenario.paper
    ellipse, box = _paper_obstacles(scenario)
    if mode is TighteningMode.PAPER_LITERAL:
        axes = np.asarray(P["ellipse_axes"], float)
    else:
        margin = DEFAULT_ELLIPSE_MARGIN if ellipse_margin is None else float(ellipse_margin)
        if not (margin >= 0 and np.isfinite(margin)):
            raise ValidationError(f"ellipse_margin must be a non-negative number; got {ellipse_margin!r}")
        axes = ellipse.semi_axes + margin
    (bx0, by0), (bx1, by1) = P["box"]
    return {
        ellipse.name: EllipseObstacle(center=ellipse.center, semi_axes=axes, velocity=ellipse.velocity,
                                      dt=ellipse.dt, coordinates=ellipse.coordinates,
                                      fallback_direction=ellipse.fallback_direction, name=ellipse.name),
        box.name: BoxObstacle(lower=[bx0, by0], upper=[bx1, by1], margin=0.0, coordinates=box.coordinates,
                              name=box.name),
    }


def study_tightening(scenario, mode: TighteningMode | str = TighteningMode.PAPER, ellipse_margin: float | None = None,
                     model: str | None = None) -> RobustTightening | None:
    """The robust-segment tightening of a tightening mode (``None`` for ``"computed"``).

    Parameters
    ----------
    scenario : Scenario
        Must have the ``[paper]`` table (``input_max``, ``velocity_max``, ``py_bounds``,
        ``ellipse_axes``, ``box``).
    mode : TighteningMode or {"paper", "paper-literal", "computed"}
    ellipse_margin : float, optional
        Robust ellipse margin for ``"paper"`` (default
        :data:`~granmpc.study.reproduction.config.DEFAULT_ELLIPSE_MARGIN`); ignored by the other modes.
    model : str, optional
        The robust model (default: the measured model of the scenario's first method); its tube
        set ``Z`` is the scenario's (:meth:`Scenario.tube`).
    """
    mode = choice(TighteningMode, mode, "tightening")
    if mode is TighteningMode.COMPUTED:
        return None
    missing = sorted(_PAPER_KEYS - set(scenario.paper))
    if missing:
        raise ValidationError(f"{scenario.source}: tightening {str(mode)!r} needs [paper] keys {missing}")
    m = scenario.models[model] if model is not None else measured_model(scenario)
    base = scenario.tube(m.name)
    umax = float(scenario.paper["input_max"])
    return RobustTightening(base.Z, base.rpi, state_set=_paper_state_set(m, scenario.paper),
                            input_set=Box(np.full(m.nu, -umax), np.full(m.nu, umax)),
                            obstacles=_paper_robust_obstacles(scenario, mode, ellipse_margin))


def above_guess(height: float = 2.0, length: float = 10.0):
    """Cold-start guess that passes above the obstacle: ``p_y`` ramps to ``height`` over the first
    quarter of the horizon while ``p_x`` advances ``length`` metres (a path over the top)."""

    def guess(k, x0, N):
        t = np.arange(N + 1) / N
        return {("px", "py"): np.column_stack([x0[0] + t * length, np.minimum(height, 4 * height * t)])}

    return guess


def study_controller(scenario, method: str, mode: TighteningMode | str = TighteningMode.PAPER,
                     ellipse_margin: float | None = None, tightening: RobustTightening | None = None,
                     cold_start: ColdStart | str = ColdStart.HOLD, steps: list[int] | None = None, **options):
    """Controller of one of the paper's methods under a tightening mode.

    ``tightening`` may pass a pre-computed :func:`study_tightening` (shared between controllers).
    Every robust segment of the method uses it; ``steps`` overrides the segment lengths.
    ``cold_start="above"`` starts the sequential-convex iterations of the first step from
    :func:`above_guess`.  The QP back-end is :data:`~granmpc.study.reproduction.config.STUDY_SOLVER` unless
    ``solver=`` is given.
    """
    cold_start = choice(ColdStart, cold_start, "cold_start")
    if cold_start is ColdStart.ABOVE:
        options.setdefault("initial_guess", above_guess())
    # the library default (the study's outcomes do not depend on the back-end, README "Solver effect")
    options.setdefault("solver", STUDY_SOLVER)
    tt = tightening if tightening is not None else study_tightening(scenario, mode, ellipse_margin)
    if tt is None:
        return scenario.controller(method, steps, **options)
    h = scenario.horizon(method, steps)
    robust = {j: tt for j, s in enumerate(h.segments) if s.kind is SegmentKind.ROBUST}
    return scenario.controller(method, steps, tightening=robust, **options)


#: the controller factory of the paper's study, as a run spec or a sweep file names it
PAPER_FACTORY = "granmpc.study.reproduction.paper:paper_controller"


def paper_controller(scenario, method: str, *, tightening: TighteningMode | str = TighteningMode.PAPER,
                     ellipse_margin: float | None = None, cold_start: ColdStart | str = ColdStart.HOLD, **options):
    """The study's controller factory (:data:`PAPER_FACTORY`, the engine's factory signature): :func:`study_controller`
    with the tightening mode, the robust ellipse margin of a ``paper`` run (default
    :data:`~granmpc.study.reproduction.config.DEFAULT_ELLIPSE_MARGIN`; the other modes take none) and the cold start as
    named options; ``solver``, ``side_choice`` and the other controller options pass through."""
    mode = choice(TighteningMode, tightening, "tightening")
    if ellipse_margin is not None and mode is not TighteningMode.PAPER:
        raise ValidationError(f"ellipse_margin is an option of tightening 'paper' only; got tightening {str(mode)!r}")
    return study_controller(scenario, method, mode, ellipse_margin, cold_start=cold_start, **options)


def paper_options(tightening: TighteningMode | str, ellipse_margin: float | None = None,
                  cold_start: ColdStart | str = ColdStart.HOLD) -> dict:
    """The options of :func:`paper_controller` for a run of the study: every one spelled out (the run's labels)."""
    mode = choice(TighteningMode, tightening, "tightening")
    margin = (DEFAULT_ELLIPSE_MARGIN if ellipse_margin is None else float(ellipse_margin)) \
        if mode is TighteningMode.PAPER else None
    return {"tightening": str(mode), "ellipse_margin": margin, "cold_start": str(choice(ColdStart, cold_start,
                                                                                         "cold_start"))}


def feasible_starts(scenario, controller, count: int, rng) -> list[np.ndarray]:
    """The scenario's start and ``count - 1`` random robot states near it whose first QP is feasible
    (``p_x ∈ [0, 3]``, ``v_x ∈ [0, 1.5]``, ``p_y ∈ [-0.2, 2.2]``, ``v_y ∈ [-0.5, 0.5]``; the adversarial checks)."""
    out = [scenario.initial_state.copy()]
    while len(out) < count:
        x = np.array([rng.uniform(0, 3), rng.uniform(0, 1.5), rng.uniform(-0.2, 2.2), rng.uniform(-0.5, 0.5)])
        controller.reset()
        if controller.step(x, 0)[1].feasible:
            out.append(x)
    return out
