"""Horizon chains: segments of (model, steps, kind) linked by projections (paper Section 3).

The paper's three methods are three chains built by the same code:

* granularity R+SMPC: ``[Segment(detailed, Ns, "robust"), Segment(coarse, Nl, "stochastic")]``;
* single-model R+SMPC: ``[Segment(detailed, Ns, "robust"), Segment(detailed_gaussian, Nl, "stochastic")]``;
* single-model RMPC: ``[Segment(detailed, N, "robust")]``.

Nothing assumes two segments; a detailed → medium → coarse chain works the same way.  Obstacles
apply to every segment whose model has states named like the obstacle's coordinates.

Step bookkeeping (paper eq. (21)): segment ``j`` starts at step ``k_j`` and owns the
nominal states ``k_j .. k_j + N_j`` and inputs ``k_j .. k_j + N_j - 1``.  The state at
``k_{j+1} = k_j + N_j`` exists in both segments, linked by the projection
``(z, v)_{k_{j+1}} = Proj(x_nom, u_nom)_{k_{j+1}}``; state constraints of both segments apply
there (the paper constrains ``x_nom`` on ``0..Ns`` and ``xi`` on ``Ns..N``).  Stage costs of segment
``j`` run over its own inputs ``k_j .. k_j + N_j - 1``; the last segment adds the terminal cost.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

from ._validate import as_matrix, as_vector, check_probability
from .errors import ValidationError
from .models import GaussianModel, LinearModel, Projection, _Model
from .sets import Polytope
from .settings import choice

__all__ = ["Cost", "Segment", "SegmentKind", "SegmentPlan", "Horizon"]


class SegmentKind(StrEnum):
    """How a segment treats its uncertainty (paper Section 3)."""

    ROBUST = "robust"  #: tube MPC on a model with bounded disturbance (Sections 3.1-3.2)
    STOCHASTIC = "stochastic"  #: chance constraints on a model with Gaussian noise (Section 3.3)


@dataclass
class SegmentPlan:
    """Planned nominal trajectory of one segment."""

    kind: SegmentKind
    model: str
    steps: np.ndarray  #: absolute time steps of the states
    states: np.ndarray  #: (N_j + 1, n_x) nominal states (x_nom or z)
    inputs: np.ndarray  #: (N_j, n_u) nominal inputs (u_nom = -K x_nom + nu, or v = -K_c z + c)
    #: with the hand-over (a robust segment followed by a stochastic one): the detailed extension x_nom_{N_j + 1}
    handover_state: np.ndarray | None = None
    handover_input: np.ndarray | None = None  #: ... and its input u_nom_{N_j} = -K x_nom_{N_j} + nu_{N_j}


@dataclass(frozen=True, eq=False)
class Cost:
    """Quadratic stage cost ``||x - r||_Q^2 + ||u||_R^2`` (paper: ``l``, ``l_c``; ``||x||_Q := x^T Q x``).

    Parameters
    ----------
    Q : (n, n) array_like
    R : (m, m) array_like
    reference : (n,) array_like, optional
        State target ``r`` (the paper's ``p_target``); default 0.
    terminal : (n, n) array_like, optional
        Terminal weight ``V_f`` used when this is the last segment (default: ``Q``).  The paper
        prints ``V_f,c(z) = ||z||_Qc``; granmpc penalises ``||z_N - r||``, the reading consistent
        with its stage cost.
    """

    Q: np.ndarray
    R: np.ndarray
    reference: np.ndarray | None = None
    terminal: np.ndarray | None = None

    def __post_init__(self) -> None:
        Q = as_matrix(self.Q, "Q")
        n = Q.shape[0]
        Q = as_matrix(Q, "Q", shape=(n, n))
        R = as_matrix(self.R, "R")
        R = as_matrix(R, "R", shape=(R.shape[0], R.shape[0]))
        r = np.zeros(n) if self.reference is None else as_vector(self.reference, "reference", size=n)
        T = Q if self.terminal is None else as_matrix(self.terminal, "terminal", shape=(n, n))
        for name, M in (("Q", Q), ("R", R), ("terminal", T)):  # a convex QP needs all three
            if not np.allclose(M, M.T):
                raise ValidationError(f"{name} must be symmetric; max |M - M^T| = {np.abs(M - M.T).max():.3g}")
            lam = float(np.linalg.eigvalsh(0.5 * (M + M.T)).min())
            if lam < -1e-12:
                raise ValidationError(f"{name} must be positive semidefinite; its smallest eigenvalue is {lam:.6g}")
        object.__setattr__(self, "Q", Q)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "reference", r)
        object.__setattr__(self, "terminal", T)


@dataclass(frozen=True, eq=False)
class Segment:
    """One part of the prediction horizon.

    Parameters
    ----------
    model : LinearModel (robust) or GaussianModel (stochastic)
    steps : int
        Number of prediction steps ``N_j >= 1``.
    kind : SegmentKind or {"robust", "stochastic"}
    cost : Cost
    state_set : Box or Polytope, optional
        ``X`` (robust) or ``Xi`` (stochastic, chance-constrained with the horizon's risk).
    input_set : Box or Polytope, optional
        ``U`` (robust, tightened by ``K Z``) or ``V`` (stochastic, on the nominal input, as the paper).
    input_rate : Box or Polytope, optional
        Bounds on ``u_k - u_{k-1}`` within the segment (the paper's ``|v_k - v_{k-1}| <= 3 dt``).
    risk : float, optional
        Per-segment override of the horizon's risk parameter ``p``.
    """

    model: _Model
    steps: int
    kind: SegmentKind
    cost: Cost
    state_set: Polytope | None = None
    input_set: Polytope | None = None
    input_rate: Polytope | None = None
    risk: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "kind", choice(SegmentKind, self.kind, "kind"))
        if not isinstance(self.steps, (int, np.integer)) or isinstance(self.steps, bool) or self.steps < 1:
            raise ValidationError(f"steps must be a positive integer; got {self.steps!r}")
        m = self.model
        if self.kind is SegmentKind.ROBUST:
            if not isinstance(m, LinearModel) or m.disturbance is None:
                raise ValidationError(f"a robust segment needs a LinearModel with a disturbance set; model"
                                      f" '{m.name}' is a {type(m).__name__}"
                                      f"{' without disturbance' if isinstance(m, LinearModel) else ''}")
        elif not isinstance(m, GaussianModel):
            raise ValidationError(f"a stochastic segment needs a GaussianModel; model '{m.name}' is a"
                                  f" {type(m).__name__}")
        if self.cost.Q.shape[0] != m.nx or self.cost.R.shape[0] != m.nu:
            raise ValidationError(f"cost of segment on model '{m.name}' has Q {self.cost.Q.shape} and R"
                                  f" {self.cost.R.shape}; expected ({m.nx}, {m.nx}) and ({m.nu}, {m.nu})")
        for name, S, dim in (("state_set", self.state_set, m.nx), ("input_set", self.input_set, m.nu),
                             ("input_rate", self.input_rate, m.nu)):
            if S is not None and (not isinstance(S, Polytope) or S.dim != dim):
                raise ValidationError(f"{name} of the segment on model '{m.name}' must be a Box or Polytope of"
                                      f" dimension {dim}; got {S!r}")
        object.__setattr__(self, "steps", int(self.steps))
        if self.risk is not None:
            object.__setattr__(self, "risk", check_probability(self.risk))


@dataclass(frozen=True, eq=False)
class Horizon:
    """A chain of segments with one projection between each consecutive pair.

    Parameters
    ----------
    segments : sequence of Segment
    projections : sequence of Projection
        ``projections[j]`` maps ``segments[j].model`` to ``segments[j + 1].model``.
    risk : float
        The paper's risk parameter ``p`` (probability of satisfying each chance constraint),
        ``0.5 < p < 1``; required when a segment is stochastic.
    """

    segments: Sequence[Segment]
    projections: Sequence[Projection] = field(default_factory=tuple)
    risk: float | None = None

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        projs = tuple(self.projections)
        if not segs:
            raise ValidationError("a horizon needs at least one segment")
        if len(projs) != len(segs) - 1:
            raise ValidationError(f"projections: expected {len(segs) - 1} (one between each pair of segments),"
                                  f" got {len(projs)}")
        for j, P in enumerate(projs):
            if P.source is not segs[j].model or P.target is not segs[j + 1].model:
                raise ValidationError(f"projections[{j}] must map model '{segs[j].model.name}' to"
                                      f" '{segs[j + 1].model.name}'; it maps '{P.source.name}' to '{P.target.name}'")
        risk = None if self.risk is None else check_probability(self.risk)
        if any(s.kind is SegmentKind.STOCHASTIC and s.risk is None for s in segs) and risk is None:
            raise ValidationError("risk is required when a segment is stochastic (0.5 < risk < 1)")
        object.__setattr__(self, "segments", segs)
        object.__setattr__(self, "projections", projs)
        object.__setattr__(self, "risk", risk)

    @property
    def length(self) -> int:
        """Total number of prediction steps ``N``."""
        return sum(s.steps for s in self.segments)

    @property
    def starts(self) -> list[int]:
        """First step ``k_j`` of each segment."""
        out, k = [], 0
        for s in self.segments:
            out.append(k)
            k += s.steps
        return out

    def segment_risk(self, j: int) -> float:
        """Risk level of segment ``j``: its own, else the horizon's."""
        s = self.segments[j]
        return s.risk if s.risk is not None else self.risk  # type: ignore[return-value]

