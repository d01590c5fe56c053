"""Every default of the library and the names of its choices, written once (cf. cvxpy's ``settings.py``).

Constructors take their defaults from here; the command line builds its ``choices`` from the enums.
The study (:mod:`granmpc.study`) has its own defaults in :mod:`granmpc.study.reproduction.config`.
"""

from __future__ import annotations

from enum import StrEnum

from .errors import ValidationError

__all__ = ["SolverName", "RobustObstacles", "ChanceObstacles", "EnlargementCoordinates", "DEFAULT_SOLVER",
           "CONDENSED_LIMIT", "FIXED_ROWS_CONDENSED_LIMIT", "RPI_EPSILON", "BACKOFF", "SCP_TOLERANCE",
           "SCP_TOLERANCE_STEPS", "SQP_TOLERANCE", "RELINEARISED_DUAL", "CUT_FIXED_POINT_BAND", "SCP_MAX_ITERATIONS",
           "SQP_MAX_ITERATIONS", "RESIDUAL_TOLERANCE", "SCREEN_TOLERANCE", "LIFT_REGULARISATION", "HANDOVER_PENALTY",
           "AUTO_TUBE_ROWS", "AUTO_TUBE_GENERATORS", "TubeSet", "VIOLATION_TOLERANCE", "STATE_RANGE", "choice"]


class SolverName(StrEnum):
    """QP back-ends of :mod:`granmpc.solvers`."""

    PIQP = "piqp"
    OSQP = "osqp"
    CLARABEL = "clarabel"
    DAQP = "daqp"  #: condensed dense QP, dual active set (granmpc.solvers.condensed)
    AUTO = "auto"  #: DAQP when the condensed QP is small (CONDENSED_LIMIT, FIXED_ROWS_CONDENSED_LIMIT), else PIQP


class TubeSet(StrEnum):
    """Which robust positively invariant set is the tube ``Z`` (:class:`granmpc.tightening.RobustTightening`)."""

    EXACT = "exact"  #: the outer epsilon-approximation of the minimal RPI set (granmpc.invariant)
    REDUCED = "reduced"  #: a certified invariant Z' ⊇ Z with few generators (granmpc.reduced)
    #: the exact Z where the QP enforces it cheaply (:data:`AUTO_TUBE_ROWS`, :data:`AUTO_TUBE_GENERATORS`), else the
    #: reduced Z' where one certifies, else the exact Z (the choice and its reason: RobustTightening.choice)
    AUTO = "auto"
    #: no tube set in the QP: the nominal start at the measured state and each step ``i`` of the first robust segment
    #: tightened by the reachable error set ``F_i = D ⊕ Φ D ⊕ … ⊕ Φ^{i-1} D`` (constraint tightening, Chisci et al.
    #: 2001; :class:`granmpc.tightening.GrowingTightening`)
    GROWING = "growing"


class RobustObstacles(StrEnum):
    """How a robust segment tightens an obstacle (:class:`granmpc.qp.HorizonQP`)."""

    SUPPORT = "support"  #: supporting halfspace moved by the support function h_{CZ}(n): exact for the halfspace
    ENLARGE = "enlarge"  #: the paper's simplification (Section 4.1): obstacle enlarged by max ||z|| over Z


class ChanceObstacles(StrEnum):
    """How a stochastic segment writes an obstacle's chance constraint (:class:`granmpc.qp.HorizonQP`).

    Both bound the probability of entering the obstacle by ``1 - p`` (the constraint function ``g``
    of an ellipse or a box is convex); they differ for curved obstacles only.
    """

    GRADIENT = "gradient"  #: the paper's eq. (20): g(z) >= Phi^-1(p) sqrt(grad g^T Sigma grad g), linearised g
    TANGENT = "tangent"  #: the tangent halfspace at the obstacle, tightened along its unit normal (less conservative)


class EnlargementCoordinates(StrEnum):
    """What ``max ||z||`` measures in :attr:`RobustObstacles.ENLARGE` mode."""

    STATE = "state"  #: the full state (what reproduces the paper's published 2.10)
    POSITION = "position"  #: the obstacle's position coordinates only


#: QP back-end of a controller (chosen by measurement, docs/performance.md)
DEFAULT_SOLVER = SolverName.AUTO
#: "auto" condenses (DAQP) up to this many free variables (those left after the equality rows), else PIQP:
#: the crossover measured with ``granmpc bench --solvers daqp,piqp`` (docs/performance.md)
CONDENSED_LIMIT = 100
#: ... and up to this many when no row is linearised (no obstacles: the constraint matrix never changes, so DAQP only
#: takes new bounds and keeps its factorised working set); measured on the chain of ``granmpc bench --states``
#: (docs/performance.md): DAQP 0.62 / 1.29 / 3.23 ms against PIQP 2.14 / 6.85 / 19.6 ms at 174 / 289 / 405 free
#: variables, about even at 1 038, slower at 1 750
FIXED_ROWS_CONDENSED_LIMIT = 600
#: accuracy epsilon of the outer approximation of the minimal RPI set (Raković et al. 2005)
RPI_EPSILON = 1e-4
#: extra tightening of every inequality row against solver inaccuracy (position units for obstacles)
BACKOFF = 1e-4
#: a QP solution counts only if its largest row violation is at most back-off + this (round-off of A x)
RESIDUAL_TOLERANCE = 1e-7
#: a linearisation is infeasible without a solve when an obstacle row at the horizon's first step misses every
#: admissible initial nominal state by more than this (above every back-end's own feasibility tolerance)
SCREEN_TOLERANCE = 1e-6
#: sequential-convex iterations stop when the predicted positions move less than this (inf-norm)
SCP_TOLERANCE = 1e-3
#: the horizon steps over which that tolerance holds in full (``Iterations.scp_tolerance_steps``): beyond them the
#: positions of step j need only move less than SCP_TOLERANCE * j / steps.  None (the default): the full tolerance
#: at every step.  Off by default: on the robot at N = 80 a graded tolerance of 20 steps saves a single start's QPs
#: at the same closed loops, but on the overtaking vehicle a single start's distant points slide toward a cheaper
#: class over several steps, and stopping that slide early made single-model RMPC's closed loops 9.8 % (N = 40) and
#: 10 % (N = 80) dearer (``benchmarks/graded_tolerance.py --scenario vehicle_overtaking``, docs/performance.md)
SCP_TOLERANCE_STEPS: int | None = None
#: the sequential-convex iterations also stop where the last QP's solution solves the QP re-linearised at its own
#: positions (:meth:`~granmpc.qp.problem.HorizonQP.solves_relinearised`): every row whose point moved had a
#: multiplier of at most this times the cost's gradient and holds re-linearised
RELINEARISED_DUAL = 1e-7
#: a chance row of an ellipse (the paper's first-order cut, :attr:`ChanceObstacles.GRADIENT`) whose point lies within
#: this distance (in the ellipse's unit coordinates) of the point of its ray where the cut holds with equality at its
#: own point is linearised at that point (:mod:`granmpc.qp.obstacles`): the same normal, the same active rows at
#: every fixed point of the iterations (the same converged plans), reached without the paper's cut's slow
#: contraction toward it; 0: the paper's cut at every point.  Beyond it the paper's cut stays (without a band a single
#: start's cold first linearisation reaches another class; 0.3 to 3 give the same QP counts: docs/performance.md)
CUT_FIXED_POINT_BAND = 1.0
#: sequential-convex iterations per step (10: converged; 1: real-time iteration)
SCP_MAX_ITERATIONS = 10
#: the former names of the two above (deprecated; the iterations are sequential convex programming)
SQP_TOLERANCE, SQP_MAX_ITERATIONS = SCP_TOLERANCE, SCP_MAX_ITERATIONS
#: regularisation of variables the cost leaves free: the lifting of x0 - x_nom_0 in Z, the extra nu_Ns
LIFT_REGULARISATION = 1e-8
#: TubeSet.AUTO keeps the exact Z when its H-representation (enforcing x0 - x_nom_0 in Z) has at most this many facets
AUTO_TUBE_ROWS = 200
#: ... or, without an H-representation, at most this many lifting variables (one per generator)
AUTO_TUBE_GENERATORS = 100
#: weight of the hand-over's slack per unit of violation, in units of the cost Hessian's largest diagonal entry
#: (an exact penalty: above the multipliers of the hand-over rows wherever they can be met)
HANDOVER_PENALTY = 1e3
#: a measured state with a coordinate beyond this magnitude is out of range (status ``out_of_range``, no QP): its
#: squares (1e24) leave no significant digit of unit-scale bounds in the QP's float64 numbers
STATE_RANGE = 1e12
#: constraint violations of the real system smaller than this are numerical noise, not violations
VIOLATION_TOLERANCE = 1e-7


def choice(enum: type[StrEnum], value, name: str):
    """``enum(value)`` with an error that names the argument and lists the allowed values."""
    try:
        return enum(value)
    except ValueError:
        allowed = ", ".join(repr(m.value) for m in enum)
        raise ValidationError(f"{name} must be one of {allowed}; got {value!r}") from None
