"""granmpc — combined robust and stochastic MPC for models of different granularity.

Implements Brüdigam, Teutsch, Wollherr & Leibold, "Combined Robust and Stochastic Model
Predictive Control for Models of Different Granularity", IFAC 2020: tube-based robust MPC on a
detailed model for the first ``Ns`` steps, chance-constrained stochastic MPC on a coarse model
for the remaining ``Nl`` steps, linked by a projection.

Sign convention: gains stabilise with ``u = -K x`` (``Phi = A - B K``); see :mod:`granmpc.models`.
The paper's robot study lives in :mod:`granmpc.study`, which this package never imports.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the names for type checkers and editors; at run time they load on first use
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


#: where each exported name lives: ``import granmpc`` loads nothing heavy, a name loads its module at first use
_EXPORTS = {
    "BoxObstacle": "constraints",
    "EllipseObstacle": "constraints",
    "LinearRows": "constraints",
    "PolytopeObstacle": "constraints",
    "FAILED_STATUSES": "controller",
    "FEASIBLE_STATUSES": "controller",
    "RELAXED_STATUSES": "controller",
    "Controller": "controller",
    "SegmentPlan": "controller",
    "Status": "controller",
    "StepInfo": "controller",
    "DimensionError": "errors",
    "DisturbanceTooLargeError": "errors",
    "NotFiniteError": "errors",
    "ScenarioError": "errors",
    "SolverError": "errors",
    "StabilityError": "errors",
    "ValidationError": "errors",
    "Cost": "horizon",
    "Horizon": "horizon",
    "Segment": "horizon",
    "SegmentKind": "horizon",
    "RPIResult": "invariant",
    "minimal_rpi": "invariant",
    "GaussianModel": "models",
    "LinearModel": "models",
    "Projection": "models",
    "derived_noise_cov": "models",
    "lqr_gain": "models",
    "Formulation": "options",
    "Iterations": "options",
    "HorizonQP": "qp",
    "Recovery": "recovery",
    "Box": "sets",
    "HullSum": "sets",
    "Polytope": "sets",
    "Zonotope": "sets",
    "ChanceObstacles": "settings",
    "EnlargementCoordinates": "settings",
    "RobustObstacles": "settings",
    "SolverName": "settings",
    "SideChoice": "sides",
    "RobustTightening": "tightening",
}


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'granmpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
