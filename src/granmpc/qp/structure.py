"""``QPStructure``: what a horizon's QP is, fixed at set-up — the tightening, the layout, the cost, the pattern and
templates of the rows, the obstacle row groups and the index arrays a step writes through.

:class:`~granmpc.qp.problem.HorizonQP` builds one and keeps, apart from it, its per-step state: the live numbers of
the rows that change (the initial set's bounds, the obstacle rows' coefficients and upper bounds), the measured
state, the last linearisation's screen, and its back-end.  Nothing here is written by a step.
"""

from __future__ import annotations

import numpy as np

from ..constraints import Obstacle
from ..errors import ValidationError
from ..horizon import Horizon, SegmentKind
from ..settings import (
    ChanceObstacles,
    EnlargementCoordinates,
    RobustObstacles,
    TubeSet,
    choice,
)
from ..solvers.base import as_slice, entry_coordinates
from ..tightening import GrowingTightening, RobustTightening, fitted_tube
from . import assemble
from .kernels import FusedRows
from .layout import Layout
from .obstacles import ObstacleRows, obstacle_rows

__all__ = ["QPStructure"]


class QPStructure:
    """The fixed data of a horizon's QP (the parameters are :class:`~granmpc.qp.problem.HorizonQP`'s).

    Attributes read by the QP, the controller and the recovery phase: ``horizon``, ``obstacles``, ``tightening``,
    ``covariances``, ``initial`` (the initial set's form), ``layout``, ``P``, ``q``, ``cost_constant``, ``A``, ``l``,
    ``u`` (the templates; the QP copies them), ``initial_rows``, ``obstacle_rows``, ``chance_bound_rows``,
    ``chance_bound_segments`` and the obstacle rows' index arrays.
    """

    def __init__(self, horizon: Horizon, obstacles, tightening, mode: RobustObstacles,
                 coords: EnlargementCoordinates, chance_obstacles: ChanceObstacles, epsilon: float, backoff: float,
                 tube_set, handover: bool):
        self.horizon = horizon
        self.obstacles = tuple(obstacles)
        for i, o in enumerate(self.obstacles):
            if not isinstance(o, Obstacle):
                raise ValidationError(f"obstacles[{i}] must be an Obstacle; got {type(o).__name__}")
        self.chance_obstacles = chance_obstacles
        self.backoff = float(backoff)
        given = dict(tightening or {})
        self.tightening: dict[int, RobustTightening] = {
            j: given.get(j) or _tube(s, j, epsilon, tube_set, handover)
            for j, s in enumerate(horizon.segments) if s.kind is SegmentKind.ROBUST}
        self.covariances = _covariances(horizon)
        self._fit_auto_tubes()
        self.initial = assemble.initial_set(horizon, self.tightening)
        self.layout = Layout.of(horizon, self.initial.lift_size, bool(handover))
        self.P, self.q, self.cost_constant = assemble.cost(horizon, self.layout)
        # the hand-over slacks' columns and their linear and quadratic weights (read per step, fixed here)
        self._handover_cols = np.array([h.slack_col for h in self.layout.hand_overs], dtype=np.int64)
        self._handover_weights = (self.q[self._handover_cols], 0.5 * self.P.diagonal()[self._handover_cols])
        self._assemble_rows(mode, coords)

    def _fit_auto_tubes(self) -> None:
        """A reduced ``Z'`` that ``tube_set="auto"`` chose but that does not fit in a segment's constraints (its
        tightened state, input or rate set empty, where the exact ``Z``'s is not) gives way to the exact ``Z``,
        and :attr:`~granmpc.tightening.RobustTightening.choice` says so."""
        for j, tt in list(self.tightening.items()):
            s = self.horizon.segments[j]
            self.tightening[j] = fitted_tube(tt, s.model, s.state_set, s.input_set, s.input_rate, j)

    def _assemble_rows(self, mode: RobustObstacles, coords: EnlargementCoordinates) -> None:
        """The rows of every part (templates: the rows that change per step hold placeholders until the QP writes
        them) and the index arrays through which a step writes the obstacle rows."""
        hz, lay = self.horizon, self.layout
        R = assemble.Rows()
        self.initial_rows = assemble.initial_rows(R, self.initial, lay, hz.segments[0].model.nx)
        tube_rows = R.count  # the initial set and its lifting weights: exact, never backed off
        assemble.dynamics(R, hz, lay)
        assemble.projections(R, hz, lay)
        self._segment_bounds(R)
        slack_rows = assemble.handover_rows(R, hz, lay, self.tightening)
        self.obstacle_rows: list[ObstacleRows] = obstacle_rows(R, hz, lay, self.obstacles, self.tightening,
                                                               self.covariances, mode, coords,
                                                               self.chance_obstacles)
        placed = {id(ob.source) for ob in self.obstacle_rows}
        for o in self.obstacles:
            if id(o) not in placed:
                models = {s.model.name: list(s.model.state_names) for s in hz.segments}
                raise ValidationError(f"obstacle {o.name!r} lives in the coordinates {list(o.coordinates)}, which no"
                                      f" segment's model has (states: {models})")
        self.A, position = R.entries.pattern((R.count, lay.n_variables))
        self.l, self.u = np.array(R.lower), np.array(R.upper)
        inequality = self.l < self.u
        inequality[:tube_rows] = False
        self.u[inequality & np.isfinite(self.u)] -= self.backoff
        self.l[inequality & np.isfinite(self.l)] += self.backoff
        self.l[slack_rows] = 0.0  # the hand-over's slack is a variable, not a row to back off
        for ob in self.obstacle_rows:
            ob.entry_ids = position[ob.entry_ids]
        self._obstacle_ids = np.concatenate([ob.entry_ids.ravel() for ob in self.obstacle_rows] or [np.zeros(0, int)])
        self._obstacle_row_ids = np.concatenate([ob.rows for ob in self.obstacle_rows] or [np.zeros(0, int)])
        # each obstacle entry's column and row (among the obstacle rows): their products without the whole A x
        at = np.full(R.count, -1)
        at[self._obstacle_row_ids] = np.arange(self._obstacle_row_ids.size)
        entry_rows, entry_cols = entry_coordinates(self.A)
        self._obstacle_entry_cols = entry_cols[self._obstacle_ids]
        self._obstacle_entry_rows = at[entry_rows[self._obstacle_ids]]
        self._obstacle_rows_linearised_only = bool(np.all(self._obstacle_entry_rows >= 0) and np.count_nonzero(
            np.isin(self.A.indices, self._obstacle_row_ids)) == self._obstacle_ids.size)
        self._obstacle_row_span = as_slice(self._obstacle_row_ids)  # (usually consecutive: bounds written as a view)
        self._value_slices = _slices([ob.entry_ids.size for ob in self.obstacle_rows])
        self._upper_slices = _slices([ob.rows.size for ob in self.obstacle_rows])
        self._fused = FusedRows.of(self.obstacle_rows)
        self._screen = self._first_step_rows()
        # every group's position columns in one flat index (the iterations compare and hand over points flat)
        self._flat_cols = np.concatenate([ob.cols.ravel() for ob in self.obstacle_rows] or [np.zeros(0, int)])
        self._flat_slices = _slices([ob.cols.size for ob in self.obstacle_rows])
        # where each obstacle row's point starts in a flat vector (rows in the order of the flat points)
        self._flat_row_starts = np.concatenate([s.start + ob.cols.shape[1] * np.arange(ob.cols.shape[0]) for ob, s in
                                                zip(self.obstacle_rows, self._flat_slices)] or [np.zeros(0, int)])

    def _segment_bounds(self, R: assemble.Rows) -> None:
        """The tightened bounds of every segment; the stochastic segments' chance-tightened state rows recorded
        (``chance_bound_rows``: the rows and each one's standard deviation ``√(nᵀ Σ_k n)``; ``chance_bound_segments``)
        for the recovery phase (:mod:`granmpc.qp.elastic`)."""
        hz, lay = self.horizon, self.layout
        rows, sigma, segments = [], [], []
        for j, s in enumerate(hz.segments):
            b = assemble.segment_bounds(hz, j, self.tightening, self.covariances)
            first = R.count
            assemble.bounds(R, hz, lay, b, j)
            if s.kind is SegmentKind.STOCHASTIC and b.X.count:  # the state rows come first, X.count per step
                count = lay.x_cols[j].shape[0] * b.X.count
                rows.append(first + np.arange(count))
                var = np.einsum("rj,kjl,rl->kr", b.X.N, self.covariances[j], b.X.N)
                sigma.append(np.sqrt(np.maximum(var, 0.0)).ravel())
                segments.append(np.full(count, j))
        self.chance_bound_rows = (np.concatenate(rows or [np.zeros(0, int)]).astype(np.int64),
                                  np.concatenate(sigma or [np.zeros(0)]))
        self.chance_bound_segments = np.concatenate(segments or [np.zeros(0, int)]).astype(np.int64)

    def _first_step_rows(self) -> list:
        """Per obstacle group of the first segment: its first row's places, the position indices and ``h_{CZ}``."""
        m0, tube = self.horizon.segments[0].model, self.tightening.get(0)
        out = []
        for ob, vs, us in zip(self.obstacle_rows, self._value_slices, self._upper_slices):
            if ob.segment != 0 or ob.steps[0] != 0:
                continue
            idx = m0.state_index(ob.source.coordinates)
            # (the growing tightening starts at x̄0 = x0, as a stochastic first segment)
            support = tube.position_margin(np.eye(m0.nx)[idx]) if tube is not None and not tube.growing else None
            out.append((ob.source.name, slice(vs.start, vs.start + idx.size), us.start, idx, support))
        return out


def _slices(sizes: list[int]) -> list[slice]:
    ends = np.cumsum([0, *sizes])
    return [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:])]


def _tube(segment, j: int, epsilon: float, tube_set, handover: bool) -> RobustTightening:
    """The computed tightening of robust segment ``j`` (:meth:`RobustTightening.compute`; ``tube_set="growing"``:
    :class:`GrowingTightening`, for the first segment only and without the hand-over)."""
    if choice(TubeSet, tube_set, "tube_set") is not TubeSet.GROWING:
        return RobustTightening.compute(segment.model, epsilon, tube_set)
    if j != 0:
        raise ValidationError(f"tube_set 'growing' tightens the first segment only; segment {j} is robust as well"
                              f" (use tube_set 'auto', 'exact' or 'reduced')")
    if handover:
        raise ValidationError("tube_set 'growing' and handover = true do not combine: the hand-over's step would need"
                              " F_{Ns+1}; use one of them")
    return GrowingTightening.of(segment.model, segment.steps)


def _covariances(horizon: Horizon) -> dict[int, np.ndarray]:
    """Error covariances of stochastic segments over their steps (paper eq. (14))."""
    out: dict[int, np.ndarray] = {}
    segs, starts = horizon.segments, horizon.starts
    for j, s in enumerate(segs):
        if s.kind is not SegmentKind.STOCHASTIC:
            continue
        if j == 0:
            start = None
        elif segs[j - 1].kind is SegmentKind.STOCHASTIC:
            T = horizon.projections[j - 1].error_map()
            start = T @ out[j - 1][-1] @ T.T
        else:
            # paper: Sigma_Ns pre-computed with the segment's own recursion from Sigma_0 = 0
            start = s.model.covariances(starts[j])[-1]
        out[j] = s.model.covariances(s.steps, initial=start)
    return out
