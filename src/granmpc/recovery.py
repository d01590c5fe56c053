"""The recovery phase of the sequential-convex iterations: from an infeasible linearisation toward a plan.

The iterations of :class:`~granmpc.controller.Controller` stop when a linearisation of the obstacle
rows leaves the QP without a solution.  The recovery phase starts from the same linearisation
points and runs the penalty convex–concave procedure (Lipp & Boyd 2016, Algorithm 3.1) on the
elastic QP of :mod:`granmpc.qp.elastic`: solve with the chance rows' penalty ``τ`` (the robust
obstacle rows' ``robust_weight · τ``), re-linearise at the solution, ``τ ← min(growth · τ, τ_max)``.

* As soon as a solution has zero slack on every row (each as the QP's own solve checks it), the
  linearisation at it is feasible for the ordinary QP: the ordinary iterations take over from there
  (the plan is then an ordinary plan with every promise of one).
* If the phase ends with zero slack on the robust rows but not on every chance row, the last such
  solution (the one of least chance violation, Σ sᵢ/σᵢ, of the run) is a **relaxed** plan: every hard
  and robust row holds (the tube's guarantee for the robust segments), the chance rows it violates
  hold with the smaller probabilities it reports.
* A side-choice start's run, once the step holds a plan that keeps every row, has no use for a relaxed plan: it ends
  as soon as its chance violation stops falling while the penalty grows (:func:`recover`, ``relaxed_useless``).

``τ`` is in units of the cost's scale (the largest entry of the Hessian, at least 1), so that the
procedure does not depend on the units the user's cost is written in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._validate import is_bool, is_real, positive_integer, settings_of
from .errors import ValidationError
from .qp.elastic import ElasticQP, ElasticSolution

__all__ = ["Recovery", "RecoveryRun"]


@dataclass(frozen=True)
class Recovery:
    """Settings of the recovery phase (``Iterations(recovery=...)``, :mod:`granmpc.options`).

    Parameters
    ----------
    iterations : int
        Elastic QPs per recovery run at most (from the step's own start or the cold start).
    candidate_iterations : int
        ... from a side-choice start (one of several starts: a start that does not recover soon is given up).
    initial_weight, growth, max_weight : float
        The chance rows' penalty ``τ``: its first value, its factor per iteration, its cap (in units of the
        cost's scale).
    robust_weight : float
        A robust obstacle row's penalty per unit of position, in units of ``τ``.
    relaxed_plans : bool
        Whether a plan that keeps every robust row but violates a chance row may be returned (status
        ``relaxed``); if not, such a step falls back as a failed one.
    """

    iterations: int = 12
    candidate_iterations: int = 5
    initial_weight: float = 1.0
    growth: float = 10.0
    max_weight: float = 1e4
    robust_weight: float = 1e2
    relaxed_plans: bool = True

    def __post_init__(self):
        for name in ("iterations", "candidate_iterations"):
            object.__setattr__(self, name, positive_integer(getattr(self, name), f"recovery {name}"))
        for name in ("initial_weight", "growth", "max_weight", "robust_weight"):
            v = getattr(self, name)
            if not (is_real(v) and np.isfinite(v) and v > 0):
                raise ValidationError(f"recovery {name} must be a positive number; got {v!r}")
            object.__setattr__(self, name, float(v))
        if not is_bool(self.relaxed_plans):
            raise ValidationError(f"recovery relaxed_plans must be True or False; got {self.relaxed_plans!r}")
        object.__setattr__(self, "relaxed_plans", bool(self.relaxed_plans))
        if self.growth < 1 or self.max_weight < self.initial_weight:
            raise ValidationError(f"recovery needs growth >= 1 and max_weight >= initial_weight; got growth"
                                  f" {self.growth}, initial_weight {self.initial_weight}, max_weight {self.max_weight}")

    @classmethod
    def of(cls, value) -> Recovery | None:
        """``True``: the defaults; ``False``/``None``: off; a dict: settings; an instance: itself."""
        return settings_of(cls, value, "recovery")


@dataclass
class RecoveryRun:
    """Outcome of one recovery run."""

    points: np.ndarray  #: the linearisation points at its end (flat)
    best: ElasticSolution | None  #: the last robust-feasible solution (``None``: none reached)
    feasible: bool  #: ``best`` meets every row: the ordinary iterations take over at ``points``
    scp_iterations: int
    qp_iterations: int


#: a run at the penalty's cap ends when its chance violation fell by less than this fraction in one iteration
STALL_FRACTION = 0.05


def recover(qp, elastic: ElasticQP, settings: Recovery, points: np.ndarray, k: int, warm: np.ndarray | None,
            tolerance: float, difference, iterations: int | None = None, relaxed_useless: bool = False) -> RecoveryRun:
    """One run of the penalty convex–concave procedure from ``points`` (see the module docstring), of at most
    ``iterations`` (default ``settings.iterations``) elastic QPs; at the penalty's cap it ends when the points stop
    moving or the chance violation stalls (falls by less than :data:`STALL_FRACTION`).

    ``relaxed_useless``: the caller already holds a plan that keeps every row, so a relaxed plan is of no use to it;
    the run then also ends as soon as the chance violation stalls below the cap (every robust row kept at two
    successive iterates, the chance violation positive and fallen by less than :data:`STALL_FRACTION` from one
    iterate to the next, the penalty grown by ``settings.growth`` between them), where it would end relaxed
    (measured at the 81 fresh-controller states: no run that stalls so reached zero slack and gave the chosen plan;
    about a tenth of the fresh step's elastic QPs saved)."""
    scale = max(1.0, float(np.abs(qp.P.data).max(initial=0.0)))
    tau = settings.initial_weight * scale
    cap = settings.max_weight * scale
    elastic.robust_weight = settings.robust_weight
    best, its, qp_its, last = None, 0, 0, np.inf
    for _ in range(settings.iterations if iterations is None else iterations):
        qp.write_rows(points, k)
        sol = elastic.solve(tau, warm)
        its += 1
        qp_its += sol.iterations
        if sol.x is None:
            break
        new = qp.flat_positions(sol.x)
        moved = difference(new, points) if new.size else 0.0
        warm = sol.x
        if sol.robust_feasible(qp.backoff):
            if sol.feasible(qp.backoff):
                return RecoveryRun(new, sol, True, its, qp_its)
            if best is None or (sol.chance_violation, qp.objective(sol.x)) <= (best.chance_violation,
                                                                               qp.objective(best.x)):
                best = sol
        points = new
        violation = sol.chance_violation if sol.robust_feasible(qp.backoff) else np.inf
        stalled = violation > (1.0 - STALL_FRACTION) * last
        if tau >= cap and (moved <= tolerance or stalled):
            break
        if relaxed_useless and stalled and np.isfinite(violation):
            break  # where it would end relaxed (``stalled``, finite: both iterates kept every robust row)
        last = violation
        tau = min(tau * settings.growth, cap)
    return RecoveryRun(points, best, False, its, qp_its)
