"""QP back-ends behind one small interface, and their registry.

A back-end (:class:`~granmpc.solvers.base.QPBackend`) is set up once and afterwards receives only
the numbers that changed.  :class:`PIQPBackend` is the library default
(:data:`granmpc.settings.DEFAULT_SOLVER`); :class:`OSQPBackend` (ADMM) and :class:`ClarabelBackend`
(extra ``granmpc[clarabel]``, re-solves from scratch, an independent check) are the others.  The
reference NLP (:mod:`granmpc.solvers.reference`, extra ``granmpc[nlp]``) is not a QP back-end.
"""

from __future__ import annotations

from ..settings import SolverName, choice
from .base import SOLUTION_PRESENT, QPBackend, QPResult, QPStatus
from .clarabel import ClarabelBackend
from .condensed import DAQPBackend
from .osqp import OSQPBackend
from .piqp import PIQPBackend

__all__ = ["QPBackend", "QPResult", "QPStatus", "SOLUTION_PRESENT", "BACKENDS", "make_backend", "OSQPBackend",
           "PIQPBackend", "ClarabelBackend", "DAQPBackend"]

#: the registry: solver name -> back-end class
BACKENDS: dict[SolverName, type[QPBackend]] = {
    b.name: b for b in (PIQPBackend, OSQPBackend, ClarabelBackend, DAQPBackend)}


def make_backend(name: SolverName | str = SolverName.PIQP, **settings) -> QPBackend:
    """A new back-end by name (see :class:`~granmpc.settings.SolverName`; ``"auto"`` is resolved by
    :class:`~granmpc.qp.HorizonQP`, which knows the problem's size; here it means PIQP)."""
    name = choice(SolverName, name, "solver")
    return BACKENDS[SolverName.PIQP if name is SolverName.AUTO else name](**settings)
