"""Every setting of a study in one typed object, and every default of the study written once.

:class:`StudyConfig` is what ``granmpc reproduce`` runs; it is validated once, when built, with
errors that name the option.  The study runs on the library's defaults (QP back-end PIQP, the
side choice on); the margin sweep measured with OSQP gives the same outcomes (README, "Solver
effect").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from ...errors import ValidationError
from ...settings import DEFAULT_SOLVER, SolverName, choice
from ...simulate import DisturbanceMode
from ..scenario import DEFAULT_SCENARIO

__all__ = ["StudyConfig", "TighteningMode", "ColdStart", "Method", "METHODS", "STUDY_SOLVER",
           "DEFAULT_ELLIPSE_MARGIN", "SWEEP_MARGINS", "PASS_SHARE", "DEFAULT_SCENARIO", "option", "single_start_label"]


class TighteningMode(StrEnum):
    """How the robust segments are tightened (:mod:`granmpc.study.reproduction.paper`)."""

    PAPER = "paper"  #: the published values, with the robust ellipse margin of the study
    PAPER_LITERAL = "paper-literal"  #: every published value as printed
    COMPUTED = "computed"  #: granmpc's own sets, from the disturbance set D


class ColdStart(StrEnum):
    """Linearisation of the sequential-convex solver at step 0."""

    HOLD = "hold"  #: the controller's default: every predicted position at the current one
    ABOVE = "above"  #: a path above the obstacle (:func:`granmpc.study.reproduction.paper.above_guess`)


class Method(StrEnum):
    """The paper's three methods (horizon chains of the scenario file)."""

    GRANULARITY = "granularity"  #: robust detailed, then stochastic coarse
    SINGLE_RSMPC = "single_rsmpc"  #: robust detailed, then stochastic detailed
    SINGLE_RMPC = "single_rmpc"  #: robust detailed only


METHODS = tuple(Method)
#: QP back-end of the study: the library's default (with the side choice the outcomes do not depend on it)
STUDY_SOLVER = DEFAULT_SOLVER
#: Robust ellipse margin (semi-axis - 1) of ``--tightening paper``: the margin nearest the published 1.10 at
#: which both R+SMPC methods passed in every run without a fallback step, measured by the margin sweep with
#: both back-ends before the recovery phase (with it the rule gives 0.9; kept at 0.7 so that the study's main part
#: stays comparable: README, "Where the paper's numbers lead"; ``closest_passing_margin`` in every report).
DEFAULT_ELLIPSE_MARGIN = 0.7
#: Robust ellipse margins of the sweep (the published one is appended, the computed one prepended)
SWEEP_MARGINS = (0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
#: a method "passes" at a margin of the sweep when at least this share of its runs passes
PASS_SHARE = 0.9


def single_start_label(mode, cold_start) -> str:
    """The name of one cell of the study's single-start part (a tightening mode and a cold start)."""
    return f"{mode}, single start, cold start {cold_start}"


def option(name: str) -> str:
    """How a field of :class:`StudyConfig` is named in errors: the field and its command-line flag."""
    return f"{name} (--{name.replace('_', '-')})"


def _count(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
        raise ValidationError(f"{option(name)} must be an integer; got {value!r}")
    if int(value) < minimum:
        raise ValidationError(f"{option(name)} must be at least {minimum}; got {value}")
    return int(value)


def _margin(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (math.isfinite(value) and value >= 0):
        raise ValidationError(f"{option(name)} must be a non-negative number; got {value!r}")
    return float(value)


@dataclass(frozen=True)
class StudyConfig:
    """The settings of one study (``granmpc reproduce``).

    Parameters
    ----------
    runs : int
        Monte Carlo runs per method of the main part (at least 1).
    jobs : int, optional
        Worker processes (default: all cores).
    tightening : TighteningMode
        Tightening of the main part.
    ellipse_margin : float
        Robust ellipse margin (semi-axis minus the true one) of every ``paper`` part.
    sweep_runs, side_runs : int
        Runs per margin and method of the margin sweep, and per method of the other tightening
        modes and of each cell of the single-start part (0: skip the part).
    disturbance : DisturbanceMode
    max_steps : int, optional
        Step limit per run (default: the scenario's).
    scenario : str
        Scenario file or bundled name.
    figures, animations : bool
        Draw the figures, and the GIF animations (only with figures).
    sweep_margins : tuple of float
        The margin grid of the sweep.
    solver : SolverName
        QP back-end of every controller of the study.
    base_seed, sweep_seed : int
        Seed of run 0 of the main and side parts, and of the sweep (run ``i`` uses ``seed + i``).
    side_choice : bool
        The controllers of the main part and the sweep choose each obstacle's side globally
        (:mod:`granmpc.sides`, the library's default); ``False``: a single start, as the paper's fmincon.
    pass_share : float
        Share of passed runs at which a method "passes" at a margin of the sweep.
    """

    runs: int = 100
    jobs: int | None = None
    tightening: TighteningMode = TighteningMode.PAPER
    ellipse_margin: float = DEFAULT_ELLIPSE_MARGIN
    sweep_runs: int = 10
    side_runs: int = 10
    disturbance: DisturbanceMode = DisturbanceMode.UNIFORM
    max_steps: int | None = None
    scenario: str = DEFAULT_SCENARIO
    figures: bool = True
    animations: bool = True
    sweep_margins: tuple[float, ...] = SWEEP_MARGINS
    solver: SolverName = STUDY_SOLVER
    base_seed: int = 0
    sweep_seed: int = 1000
    pass_share: float = PASS_SHARE
    side_choice: bool = True

    def __post_init__(self) -> None:
        put = lambda name, v: object.__setattr__(self, name, v)  # noqa: E731 (frozen dataclass)
        put("runs", _count(self.runs, "runs", 1))
        for name in ("sweep_runs", "side_runs", "base_seed", "sweep_seed"):
            put(name, _count(getattr(self, name), name, 0))
        for name in ("jobs", "max_steps"):
            if getattr(self, name) is not None:
                put(name, _count(getattr(self, name), name, 1))
        put("tightening", choice(TighteningMode, self.tightening, option("tightening")))
        put("disturbance", choice(DisturbanceMode, self.disturbance, option("disturbance")))
        put("solver", choice(SolverName, self.solver, option("solver")))
        put("ellipse_margin", _margin(self.ellipse_margin, "ellipse_margin"))
        try:
            grid = tuple(self.sweep_margins)
        except TypeError:
            raise ValidationError(f"{option('sweep_margins')} must be a sequence of numbers;"
                                  f" got {self.sweep_margins!r}") from None
        put("sweep_margins", tuple(_margin(m, "sweep_margins") for m in grid))
        if not isinstance(self.scenario, str) or not self.scenario:
            raise ValidationError(f"{option('scenario')} must be a scenario file or bundled name;"
                                  f" got {self.scenario!r}")
        for name in ("figures", "animations", "side_choice"):
            if not isinstance(getattr(self, name), bool):
                raise ValidationError(f"{option(name)} must be true or false; got {getattr(self, name)!r}")
        if not (isinstance(self.pass_share, int | float) and 0 < self.pass_share <= 1):
            raise ValidationError(f"{option('pass_share')} must be in (0, 1]; got {self.pass_share!r}")
        from ..limits import check

        if self.max_steps is not None:
            check("steps", self.max_steps, option("max_steps"))
        check("runs", self.planned_runs, "the study's runs (--runs, --sweep-runs, --side-runs)")

    @property
    def planned_runs(self) -> int:
        """How many runs the study plans at most: its main part, its sweep (the margins and the computed and
        published ones) and its side parts (two other tightening modes, four single-start cells), per method."""
        methods = len(METHODS)
        return methods * (self.runs + self.sweep_runs * (len(self.sweep_margins) + 2) + self.side_runs * 6)

    @property
    def draw_animations(self) -> bool:
        """Animations are drawn only with the figures."""
        return self.figures and self.animations

    def stored(self, scenario_source: str) -> dict:
        """The settings that decide what a study folder holds (``config.json``)."""
        return {"scenario": self.scenario if self.scenario == DEFAULT_SCENARIO else scenario_source,
                "tightening": str(self.tightening), "ellipse_margin": self.ellipse_margin,
                "disturbance": str(self.disturbance), "max_steps": self.max_steps, "solver": str(self.solver),
                "side_choice": self.side_choice}
