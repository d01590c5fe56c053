"""The back-end interface and its typed result."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["QPStatus", "QPResult", "QPBackend", "make_backend"]


class QPStatus:
    """Named statuses of a QP solve."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"
    ERROR = "error"

    SOLUTION_PRESENT = (SOLVED, SOLVED_INACCURATE)


@dataclass
class QPResult:
    """Outcome of one QP solve."""

    x: np.ndarray
    y: np.ndarray
    status: str
    iterations: int
    objective: float
    seconds: float


class QPBackend:
    """Interface: ``setup`` once, then ``update`` numbers and ``solve``."""

    name = "base"

    def setup(self, P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray) -> None:
        raise NotImplementedError  # pragma: no cover

    def update(self, q=None, l=None, u=None, Ax=None) -> None:
        raise NotImplementedError  # pragma: no cover

    def solve(self) -> QPResult:
        raise NotImplementedError  # pragma: no cover

    def warm_start(self, x=None, y=None) -> None:
        """Optional: seed the next solve."""


def make_backend(name: str = "osqp", **settings) -> QPBackend:
    """Back-end by name: ``"osqp"`` (default), ``"piqp"`` or ``"clarabel"``."""
    if name == "osqp":
        from .osqp_backend import OSQPBackend

        return OSQPBackend(**settings)
    if name == "clarabel":
        from .clarabel_backend import ClarabelBackend

        return ClarabelBackend(**settings)
    if name == "piqp":
        from .piqp_backend import PIQPBackend

        return PIQPBackend(**settings)
    from ..errors import ValidationError

    raise ValidationError(f"solver must be 'osqp', 'piqp' or 'clarabel'; got {name!r}")
