"""The controller's options in two frozen groups: how the QP is written, and how each step iterates.

* :class:`Formulation` — the QP of eq. (21) (:class:`~granmpc.qp.HorizonQP`): how robust segments
  tighten an obstacle, how stochastic segments write its chance constraint, which invariant set is the tube
  ``Z`` and how accurately it is computed, the back-off of the rows.
* :class:`Iterations` — the sequential convex programming (SCP) of one step (:class:`~granmpc.controller.Controller`):
  its tolerance and iteration cap, the warm start, the side choice (:class:`~granmpc.sides.SideChoice`) and the
  recovery phase with its relaxed plans (:class:`~granmpc.recovery.Recovery`).

``Controller(horizon, obstacles, formulation=Formulation(tube_set="reduced"),
iterations=Iterations(side_choice=False))``.
The flat keywords of earlier versions (``Controller(tube_set=..., sqp_max_iterations=..., side_choice=...)``) are
deprecated aliases for one version (:func:`from_keywords` maps them, with a ``DeprecationWarning`` from the
controller); scenario files and the command line map onto the groups without a warning.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields, replace

from ._validate import from_fields, is_bool, is_real, positive_integer
from .errors import ValidationError
from .recovery import Recovery
from .settings import (
    BACKOFF,
    RPI_EPSILON,
    SCP_MAX_ITERATIONS,
    SCP_TOLERANCE,
    SCP_TOLERANCE_STEPS,
    ChanceObstacles,
    EnlargementCoordinates,
    RobustObstacles,
    TubeSet,
    choice,
)
from .sides import SideChoice

__all__ = ["Formulation", "Iterations", "from_keywords", "controller_keywords", "DEPRECATED_KEYWORDS"]


@dataclass(frozen=True)
class Formulation:
    """How the QP of eq. (21) is written (see :class:`~granmpc.qp.HorizonQP` for each choice).

    Parameters
    ----------
    robust_obstacles : RobustObstacles
        ``"support"`` (default: the supporting halfspace moved by ``h_{CZ}(n)``) or ``"enlarge"`` (the paper's
        enlarged obstacle, Section 4.1).
    enlargement_coordinates : EnlargementCoordinates
        What ``max ||z||`` measures in ``"enlarge"`` mode.
    chance_obstacles : ChanceObstacles
        ``"gradient"`` (default, eq. (20)) or ``"tangent"``.
    tube_set : TubeSet
        ``"auto"`` (default: the exact set where the QP enforces it cheaply, else a certified ``Z' ⊇ Z``; the choice
        is reported), ``"exact"`` (the minimal RPI set's outer approximation) or ``"reduced"`` (a certified ``Z'``).
    epsilon : float
        Accuracy of the computed invariant sets.
    backoff : float
        Extra tightening of every inequality row but the initial set's, against solver inaccuracy.
    handover : bool
        The soft hand-over rows (default off; not in the paper's problem): each robust segment followed by a
        stochastic one also plans its detailed extension ``x̄_{Ns+1} = Phi x̄_Ns + B nu_Ns`` admissible under the
        robust rows of that step, so that the shifted plan keeps every robust row at the next step
        (``docs/guarantees.md``).
    """

    robust_obstacles: RobustObstacles = RobustObstacles.SUPPORT
    enlargement_coordinates: EnlargementCoordinates = EnlargementCoordinates.STATE
    chance_obstacles: ChanceObstacles = ChanceObstacles.GRADIENT
    tube_set: TubeSet = TubeSet.AUTO
    epsilon: float = RPI_EPSILON
    backoff: float = BACKOFF
    handover: bool = False

    def __post_init__(self):
        for name, enum in (("robust_obstacles", RobustObstacles), ("enlargement_coordinates", EnlargementCoordinates),
                           ("chance_obstacles", ChanceObstacles), ("tube_set", TubeSet)):
            object.__setattr__(self, name, choice(enum, getattr(self, name), f"formulation.{name}"))
        if not _number(self.epsilon) or not self.epsilon > 0:
            raise ValidationError(f"formulation.epsilon must be a positive number; got {self.epsilon!r}")
        if not _number(self.backoff) or not self.backoff >= 0:
            raise ValidationError(f"formulation.backoff must be a non-negative number; got {self.backoff!r}")
        if not is_bool(self.handover):
            raise ValidationError(f"formulation.handover must be true or false; got {self.handover!r}")
        object.__setattr__(self, "handover", bool(self.handover))
        object.__setattr__(self, "epsilon", float(self.epsilon))
        object.__setattr__(self, "backoff", float(self.backoff))

    def qp_keywords(self) -> dict:
        """The keywords of :class:`~granmpc.qp.HorizonQP` this formulation sets."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


@dataclass(frozen=True)
class Iterations:
    """How the sequential convex programming of one step runs (:class:`~granmpc.controller.Controller`).

    Parameters
    ----------
    scp_tolerance : float
        Stop when the predicted positions move less than this (∞-norm, in position units).
    scp_tolerance_steps : int or None
        The horizon steps over which ``scp_tolerance`` holds in full; the positions of a later step ``j`` need only
        move less than ``scp_tolerance * j / scp_tolerance_steps``.  ``None`` (the default): the full tolerance at
        every step.  At a horizon of at most this many steps the iterations are the same either way.  It saves QPs
        where a long plan's distant points slide without changing the plan's class, and costs closed-loop quality
        where that slide is how a single start reaches a cheaper class (docs/performance.md).
    scp_max_iterations : int
        Iterations per start (10: converged; 1: real-time iteration).
    shift_warm_start : bool
        Seed the QP with the previous solution shifted one step (the obstacle linearisation is always shifted).
    side_choice : bool, dict or SideChoice
        The global choice of each obstacle's side (:mod:`granmpc.sides`); ``False``: a single start.
    recovery : bool, dict or Recovery
        The recovery phase after an infeasible linearisation and its relaxed plans (:mod:`granmpc.recovery`);
        ``False``: the iterations end there.
    """

    scp_tolerance: float = SCP_TOLERANCE
    scp_tolerance_steps: int | None = SCP_TOLERANCE_STEPS
    scp_max_iterations: int = SCP_MAX_ITERATIONS
    shift_warm_start: bool = True
    side_choice: SideChoice | None = SideChoice()
    recovery: Recovery | None = Recovery()

    def __post_init__(self):
        if not _number(self.scp_tolerance) or not self.scp_tolerance > 0:
            raise ValidationError(f"iterations.scp_tolerance must be a positive number; got {self.scp_tolerance!r}")
        object.__setattr__(self, "scp_tolerance", float(self.scp_tolerance))
        if self.scp_tolerance_steps is not None:
            object.__setattr__(self, "scp_tolerance_steps",
                               positive_integer(self.scp_tolerance_steps, "iterations.scp_tolerance_steps"))
        object.__setattr__(self, "scp_max_iterations",
                           positive_integer(self.scp_max_iterations, "iterations.scp_max_iterations"))
        if not (is_bool(self.shift_warm_start) or self.shift_warm_start in (0, 1)):
            raise ValidationError(f"iterations.shift_warm_start must be True or False; got {self.shift_warm_start!r}")
        object.__setattr__(self, "shift_warm_start", bool(self.shift_warm_start))
        object.__setattr__(self, "side_choice", SideChoice.of(self.side_choice))
        object.__setattr__(self, "recovery", Recovery.of(self.recovery))


#: the flat keywords of earlier versions: name -> (group, field)
DEPRECATED_KEYWORDS = {
    **{f.name: ("formulation", f.name) for f in fields(Formulation)},
    "sqp_tolerance": ("iterations", "scp_tolerance"), "sqp_max_iterations": ("iterations", "scp_max_iterations"),
    "shift_warm_start": ("iterations", "shift_warm_start"), "side_choice": ("iterations", "side_choice"),
    "recovery": ("iterations", "recovery"),
}


def from_keywords(flat: dict, formulation: Formulation | dict | None = None,
                  iterations: Iterations | dict | None = None, *, warn: bool = False,
                  stacklevel: int = 3) -> tuple[Formulation, Iterations]:
    """The two groups from their objects (or dicts of their fields) and flat keywords of earlier versions (see
    :data:`DEPRECATED_KEYWORDS`), which override the objects' fields; ``warn``: a ``DeprecationWarning`` per flat
    keyword.  An unknown keyword is an error that names the groups' fields."""
    form = _group(Formulation, formulation, "formulation")
    its = _group(Iterations, iterations, "iterations")
    changes: dict[str, dict] = {"formulation": {}, "iterations": {}}
    for key, value in flat.items():
        if key not in DEPRECATED_KEYWORDS:
            allowed = sorted(DEPRECATED_KEYWORDS)
            raise ValidationError(f"unknown controller option {key!r}; the options are formulation=Formulation(...) and"
                                  f" iterations=Iterations(...) (flat, deprecated: {allowed})")
        group, name = DEPRECATED_KEYWORDS[key]
        if warn:
            cls = "Formulation" if group == "formulation" else "Iterations"
            warnings.warn(f"Controller({key}=...) is deprecated; use Controller({group}=granmpc.{cls}({name}=...))",
                          DeprecationWarning, stacklevel=stacklevel)
        changes[group][name] = value
    return replace(form, **changes["formulation"]), replace(its, **changes["iterations"])


def controller_keywords(options: dict, base: dict | None = None) -> dict:
    """Keywords for :class:`~granmpc.controller.Controller` from a mapping that may hold the flat option names (a
    scenario file's ``[tightening]`` table, the study's and the command line's options): those go into the two
    groups, without a warning (they are this mapping's vocabulary, not a call of the deprecated keywords); the
    controller's own keywords pass unchanged.  ``base``: the keywords these options refine (a scenario's own): a
    group object given in ``options`` replaces the base's, a flat option changes one field of it."""
    opts = dict(options)
    base = dict(base or {})
    flat = {k: opts.pop(k) for k in list(opts) if k in DEPRECATED_KEYWORDS}
    form = opts.pop("formulation", None) or base.pop("formulation", None)
    its = opts.pop("iterations", None) or base.pop("iterations", None)
    form, its = from_keywords(flat, form, its)
    return {**base, **opts, "formulation": form, "iterations": its}


def _group(cls, value, name: str):
    return cls() if value is None else from_fields(cls, value, name)


def _number(v) -> bool:
    return is_real(v) and math.isfinite(v)
