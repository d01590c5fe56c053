"""Exception hierarchy of granmpc.

Every error raised on bad user input derives from :class:`ValidationError`, itself a
:class:`ValueError`, so ``except ValueError`` keeps working for callers that do not care
about the finer classes.  Messages name the offending argument and give the expected and
the actual value.
"""

from __future__ import annotations

__all__ = [
    "ValidationError",
    "DimensionError",
    "NotFiniteError",
    "StabilityError",
    "DisturbanceTooLargeError",
    "ScenarioError",
    "SolverError",
]


class ValidationError(ValueError):
    """An argument does not satisfy a precondition of the method."""


class DimensionError(ValidationError):
    """An array has the wrong shape (expected vs actual in the message)."""


class NotFiniteError(ValidationError):
    """An array that must be finite holds NaN or infinity."""


class StabilityError(ValidationError):
    """A feedback gain does not stabilise its model (spectral radius of ``Phi`` >= 1)."""


class DisturbanceTooLargeError(ValidationError):
    """The invariant set ``Z`` does not fit inside the interior of the constraint set."""


class ScenarioError(ValidationError):
    """A scenario file is malformed: unknown key, wrong type or inconsistent values."""


class SolverError(RuntimeError):
    """A QP back-end failed in a way that is not a property of the problem (bad setup)."""
