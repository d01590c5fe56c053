"""granmpc — combined robust and stochastic MPC for models of different granularity.

Implements Brüdigam, Teutsch, Wollherr & Leibold, "Combined Robust and Stochastic Model
Predictive Control for Models of Different Granularity", IFAC 2020: tube-based robust MPC on a
detailed model for the first ``Ns`` steps, chance-constrained stochastic MPC on a coarse model
for the remaining ``Nl`` steps, linked by a projection.

Sign convention: gains stabilise with ``u = -K x`` (``Phi = A - B K``); see :mod:`granmpc.models`.
The paper's robot study lives in :mod:`granmpc.study`, which this package never imports.
"""

from .constraints import BoxObstacle, EllipseObstacle, LinearRows, PolytopeObstacle
from .controller import (
    FAILED_STATUSES,
    FEASIBLE_STATUSES,
    RELAXED_STATUSES,
    Controller,
    SegmentPlan,
    Status,
    StepInfo,
)
from .errors import (
    DimensionError,
    DisturbanceTooLargeError,
    NotFiniteError,
    ScenarioError,
    SolverError,
    StabilityError,
    ValidationError,
)
from .horizon import Cost, Horizon, Segment, SegmentKind
from .invariant import RPIResult, minimal_rpi
from .models import GaussianModel, LinearModel, Projection, derived_noise_cov, lqr_gain
from .options import Formulation, Iterations
from .qp import HorizonQP
from .recovery import Recovery
from .sets import Box, HullSum, Polytope, Zonotope
from .settings import ChanceObstacles, EnlargementCoordinates, RobustObstacles, SolverName
from .sides import SideChoice
from .tightening import RobustTightening

__version__ = "0.1.0"

__all__ = [
    "Box", "Polytope", "Zonotope", "HullSum", "minimal_rpi", "RPIResult",
    "LinearModel", "GaussianModel", "Projection", "lqr_gain", "derived_noise_cov",
    "EllipseObstacle", "BoxObstacle", "PolytopeObstacle", "LinearRows",
    "Cost", "Segment", "SegmentKind", "Horizon", "HorizonQP", "RobustTightening",
    "Controller", "StepInfo", "Status", "FEASIBLE_STATUSES", "FAILED_STATUSES", "SegmentPlan",
    "SolverName", "RobustObstacles", "ChanceObstacles", "EnlargementCoordinates", "SideChoice", "Formulation",
    "Iterations", "Recovery", "RELAXED_STATUSES",
    "ValidationError", "DimensionError", "NotFiniteError", "StabilityError", "DisturbanceTooLargeError",
    "ScenarioError", "SolverError",
]
