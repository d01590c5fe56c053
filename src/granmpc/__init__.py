"""granmpc — combined robust and stochastic MPC for models of different granularity.

Implements Brüdigam, Teutsch, Wollherr & Leibold, "Combined Robust and Stochastic Model
Predictive Control for Models of Different Granularity", IFAC 2020: tube-based robust MPC on a
detailed model for the first ``Ns`` steps, chance-constrained stochastic MPC on a coarse model
for the remaining ``Nl`` steps, linked by a projection.

Sign convention: gains stabilise with ``u = -K x`` (``Phi = A - B K``); see :mod:`granmpc.models`.
"""

from .constraints import BoxObstacle, EllipseObstacle, LinearRows, PolytopeObstacle
from .controller import Controller, SegmentPlan, Status, StepInfo
from .errors import (
    DimensionError,
    DisturbanceTooLargeError,
    NotFiniteError,
    ScenarioError,
    SolverError,
    StabilityError,
    ValidationError,
)
from .horizon import Cost, Horizon, Segment
from .invariant import RPIResult, minimal_rpi
from .models import GaussianModel, LinearModel, Projection, lqr_gain
from .qp import HorizonQP, RobustTightening
from .sets import Box, HullSum, Polytope, Zonotope

__version__ = "0.1.0"

__all__ = [
    "Box", "Polytope", "Zonotope", "HullSum", "minimal_rpi", "RPIResult",
    "LinearModel", "GaussianModel", "Projection", "lqr_gain",
    "EllipseObstacle", "BoxObstacle", "PolytopeObstacle", "LinearRows",
    "Cost", "Segment", "Horizon", "HorizonQP", "RobustTightening",
    "Controller", "StepInfo", "Status", "SegmentPlan",
    "ValidationError", "DimensionError", "NotFiniteError", "StabilityError", "DisturbanceTooLargeError",
    "ScenarioError", "SolverError",
]
