"""The back-end interface: set up once, then receive only the numbers that changed.

A back-end is set up once with a sparse problem

    minimise ½ xᵀ P x + qᵀ x   subject to   l <= A x <= u

whose sparsity pattern never changes.  Afterwards the QP hands it only what changed — the bounds
of some rows (:meth:`QPBackend.update_bounds`) and some non-zeros of ``A``
(:meth:`QPBackend.update_matrix`, addressed by their position in ``A.data`` of the set-up matrix)
— and the back-end writes them in place into its own copies before the next :meth:`QPBackend.solve`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from enum import StrEnum
from typing import ClassVar

import numpy as np
import scipy.sparse as sp

from ..settings import SolverName

__all__ = ["QPStatus", "SOLUTION_PRESENT", "QPResult", "QPBackend", "as_slice", "entry_coordinates"]


class QPStatus(StrEnum):
    """Outcome of one QP solve."""

    SOLVED = "solved"
    SOLVED_INACCURATE = "solved_inaccurate"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"
    ERROR = "error"  #: the back-end failed (raised, or returned a non-finite solution)
    VIOLATED = "violated"  #: a returned solution violates its rows by more than the back-off


#: statuses whose ``x`` is a usable solution
SOLUTION_PRESENT = frozenset({QPStatus.SOLVED, QPStatus.SOLVED_INACCURATE})


@dataclass
class QPResult:
    """Outcome of one QP solve."""

    x: np.ndarray
    y: np.ndarray  #: the multipliers, one per row (empty when the back-end has none)
    status: QPStatus
    iterations: int
    objective: float
    seconds: float
    message: str = ""  #: what went wrong, when something did
    residual: float = float("nan")  #: largest row violation of ``x`` (set by the QP that solved it)


class QPBackend(ABC):
    """Interface: :meth:`setup` once, then :meth:`update_bounds` / :meth:`update_matrix` and :meth:`solve`."""

    name: ClassVar[SolverName]
    #: whether handing rows the bounds they already have can change the next solve (OSQP's iterates after an
    #: infeasible solve depend on it); a back-end that says ``False`` is not handed a fresh attempt's unchanged
    #: initial bounds again
    repeated_bounds_matter: ClassVar[bool] = True

    @abstractmethod
    def setup(self, P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray) -> None:
        """Take the problem; its pattern is fixed from now on."""

    @abstractmethod
    def update_bounds(self, rows: np.ndarray, lower: np.ndarray | None = None,
                      upper: np.ndarray | None = None) -> None:
        """New lower and/or upper bounds of the given rows (the others keep theirs)."""

    @abstractmethod
    def update_matrix(self, ids: np.ndarray, values: np.ndarray) -> None:
        """New values of the non-zeros ``A.data[ids]`` of the set-up matrix (same pattern)."""

    def update_rows(self, ids: np.ndarray, values: np.ndarray, rows: np.ndarray, upper: np.ndarray) -> None:
        """New values of the entries ``ids`` and new upper bounds of the rows ``rows`` together (the re-linearised
        rows; a back-end may do both in one pass)."""
        self.update_matrix(ids, values)
        self.update_bounds(rows, upper=upper)

    @abstractmethod
    def solve(self) -> QPResult:
        """Solve with the current numbers."""

    #: whether :meth:`warm_start_duals` is used (the QP then maps the last plan's multipliers one stage on)
    takes_shifted_duals = False
    #: whether the back-end solves the QP with some rows soft itself (``soft_rows``, ``solve_soft``: the recovery's
    #: elastic QP then goes to it instead of a PIQP instance of its own)
    takes_soft_rows = False
    #: whether the sequential-convex iterations first test if the last solution already solves the re-linearised QP
    #: (:meth:`~granmpc.qp.problem.HorizonQP.solves_relinearised`) before asking for another: worth it where the next
    #: QP starts afresh and the multipliers are accurate (the interior points PIQP and Clarabel); off for DAQP (its
    #: next QP starts from the last working set), OSQP (ADMM multipliers) and, unless it says so, a user's back-end
    relinearised_stop = False

    def warm_start(self, x: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Optional: seed the next solve with a primal guess."""

    def warm_start_duals(self, y: np.ndarray) -> None:  # noqa: B027 - optional hook
        """Optional (with :attr:`takes_shifted_duals`): seed the next solve with multipliers of every row (the last
        plan's, shifted one stage: :meth:`~granmpc.qp.problem.HorizonQP.seed_shifted_duals`)."""

    def reset(self) -> None:  # noqa: B027 - optional hook
        """Optional: forget what the last solves left for the next one (a working set, dual iterates), so that the
        next solve starts as the first one after :meth:`setup` did (the controller's ``reset``)."""

    def prepare(self, matrix_ids: np.ndarray, bound_rows: tuple[np.ndarray, ...] = ()) -> None:  # noqa: B027
        """Optional, once after :meth:`setup`: the entries and the rows later updates will change (the very
        arrays that will be handed over), so a back-end can place them now instead of at the first step."""


class ChangeTracker:
    """Shared bookkeeping of the back-ends: own copies of ``l``, ``u``, ``A.data`` and what changed since the
    last solve."""

    def track(self, A: sp.csc_matrix, l: np.ndarray, u: np.ndarray) -> None:
        self.l = np.array(l, dtype=float)
        self.u = np.array(u, dtype=float)
        self.Ax = np.array(A.data, dtype=float)
        self.changed_l = self.changed_u = self.changed_A = False

    def update_bounds(self, rows, lower=None, upper=None) -> None:
        if lower is not None:
            self.l[rows] = lower
            self.changed_l = True
        if upper is not None:
            self.u[rows] = upper
            self.changed_u = True

    def update_matrix(self, ids, values) -> None:
        self.Ax[ids] = values
        self.changed_A = True

    def clear(self) -> None:
        self.changed_l = self.changed_u = self.changed_A = False


def as_slice(idx: np.ndarray) -> np.ndarray | slice:
    """``idx`` as a slice when it is a contiguous increasing range (indexing then gives views), else itself."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size and np.all(np.diff(idx) == 1):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def entry_coordinates(A: sp.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of every entry of ``A.data`` (CSC order)."""
    cols = np.repeat(np.arange(A.shape[1]), np.diff(A.indptr))
    return A.indices.astype(np.int64), cols
