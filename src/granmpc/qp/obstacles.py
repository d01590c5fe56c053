"""Obstacle rows of the QP: one supporting halfspace per (segment, obstacle, step), re-linearised per iteration.

At every sequential-convex iteration the non-convex constraint "position outside the obstacle"
becomes the supporting halfspace of the obstacle at the current linearisation point
(:meth:`~granmpc.constraints.Obstacle.supporting_halfspaces`), moved by the segment's margin:
``h_{CZ}(n)`` for a robust segment (paper eq. (10) applied to the halfspace) and
``Phi^{-1}(p) sqrt(n^T C Sigma_k C^T n)`` for a stochastic one (eq. (20)).  A
stochastic segment in the paper's form (:attr:`ChanceObstacles.GRADIENT`, the default) linearises
the obstacle's own function ``g`` instead of taking the tangent (eq. (16) in eq. (20): the cut
``g(z_hat) + grad g^T (z - z_hat) >= gamma``, divided by ``||grad g||``, so the margin is the same
expression in the cut's unit normal).  For an ellipse, a point within
:data:`~granmpc.settings.CUT_FIXED_POINT_BAND` of the fixed point on its ray from the centre (where the cut holds
with equality at its own point) is linearised at that fixed point
(:meth:`~granmpc.constraints.EllipseObstacle.cuts_at_fixed_points`): the same normal, and the same active rows at
every fixed point of the iterations (the same converged plans), reached without the paper's cut's linear
contraction.  Only the coefficients and the upper bounds of these rows change after set-up.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import settings
from ..constraints import EllipseObstacle, Obstacle
from ..horizon import Horizon, SegmentKind
from ..settings import ChanceObstacles, EnlargementCoordinates, RobustObstacles
from ..tightening import ChanceMargin, RobustTightening, quantile
from .assemble import Rows
from .layout import Layout

__all__ = ["ObstacleRows", "obstacle_rows", "ShiftTables"]


@dataclass
class ObstacleRows:
    """Rows of one (segment, obstacle) pair: one halfspace per predicted step."""

    segment: int
    kind: SegmentKind
    geometry: Obstacle  #: what is linearised (the obstacle, or its given / enlarged robust geometry)
    source: Obstacle  #: the user's obstacle
    rows: np.ndarray  #: constraint row indices (k,)
    entry_ids: np.ndarray  #: positions of the coefficients in the constraint matrix data (k, d)
    cols: np.ndarray  #: variable columns of the positions (k, d)
    steps: np.ndarray  #: step offsets within the horizon (k,)
    margin: Callable[[np.ndarray], np.ndarray]  #: normals (k, d) -> margins (k,)
    first_order: bool = False  #: linearise the obstacle's function g (paper eq. (16)), not its tangent
    handover: bool = False  #: the soft row of a robust segment's hand-over (its detailed extension, one step)

    def halfspaces(self, points: np.ndarray, k: int, backoff: float) -> tuple[np.ndarray, np.ndarray]:
        """Normals (k, d) and upper bounds (k,) of the rows linearised at ``points``, absolute step ``k``."""
        steps = k + self.steps
        if not self.first_order:
            normals, offsets = self.geometry.supporting_halfspaces(points, steps)
            return normals, offsets - self.margin(normals) - backoff
        normals, offsets = self.geometry.first_order_cuts(points, steps)
        margins = self.margin(normals)
        upper = offsets - margins - backoff
        band = settings.CUT_FIXED_POINT_BAND
        if band > 0 and isinstance(self.geometry, EllipseObstacle):  # near its fixed point: the cut there
            upper = self.geometry.cuts_at_fixed_points(points, steps, normals, upper, margins + backoff, band)
        return normals, upper


def obstacle_rows(R: Rows, horizon: Horizon, layout: Layout, obstacles, tightening: dict[int, RobustTightening],
                  covariances: dict[int, np.ndarray], mode: RobustObstacles,
                  coordinates: EnlargementCoordinates,
                  chance: ChanceObstacles = ChanceObstacles.GRADIENT) -> list[ObstacleRows]:
    """Rows (coefficients 1.0, unbounded, until the first linearisation) of every obstacle in every segment.

    An obstacle applies to every segment whose model has states named like its coordinates.
    """
    out = []
    for j, (s, start) in enumerate(zip(horizon.segments, horizon.starts)):
        m = s.model
        for o in obstacles:
            if not set(o.coordinates) <= set(m.state_names):
                continue
            idx = m.state_index(o.coordinates, "obstacle coordinates")
            cols = layout.x_cols[j][:, idx]  # (N_j + 1, d)
            k = s.steps + 1
            r = R.add(k, -np.inf, np.inf)
            ids = R.entries.add(np.repeat(r, len(idx)), cols.ravel(), 1.0).reshape(k, len(idx))
            C = np.eye(m.nx)[idx]
            first_order = False
            if s.kind is SegmentKind.ROBUST:
                geometry, margin = _robust(tightening[j], o, idx, C, mode, coordinates, np.arange(k))
            else:
                Sp = np.einsum("ia,kab,jb->kij", C, covariances[j], C)
                geometry, margin = o, ChanceMargin(quantile(horizon.segment_risk(j)), Sp)
                first_order = chance is ChanceObstacles.GRADIENT
            out.append(ObstacleRows(j, s.kind, geometry, o, r, ids, cols, start + np.arange(k), margin, first_order))
    out += _handover_rows(R, horizon, layout, obstacles, tightening, mode, coordinates)
    return out


def _handover_rows(R: Rows, horizon: Horizon, layout: Layout, obstacles, tightening: dict[int, RobustTightening],
                   mode: RobustObstacles, coordinates: EnlargementCoordinates) -> list[ObstacleRows]:
    """The robust obstacle rows of each hand-over's extension ``x̄_{Ns+1}``, softened by its slack.

    They come after every other group, so that the shift tables take ``x̄_{Ns+1}`` (not the stochastic
    segment's point) as the position at step ``Ns + 1``: the next step's robust segment linearises there.
    """
    out = []
    for h in layout.hand_overs:
        j = h.segment
        m = horizon.segments[j].model
        for o in obstacles:
            if not set(o.coordinates) <= set(m.state_names):
                continue
            idx = m.state_index(o.coordinates, "obstacle coordinates")
            cols = h.x_cols[idx][None, :]
            r = R.add(1, -np.inf, np.inf)
            ids = R.entries.add(np.repeat(r, len(idx)), cols.ravel(), 1.0).reshape(1, len(idx))
            R.entries.add(r, [h.slack_col], -1.0)
            geometry, margin = _robust(tightening[j], o, idx, np.eye(m.nx)[idx], mode, coordinates,
                                       np.array([horizon.segments[j].steps + 1]))
            step = horizon.starts[j] + horizon.segments[j].steps + 1
            out.append(ObstacleRows(j, SegmentKind.ROBUST, geometry, o, r, ids, cols, np.array([step]), margin,
                                    handover=True))
    return out


def _robust(tt: RobustTightening, o: Obstacle, idx: np.ndarray, C: np.ndarray, mode: RobustObstacles,
            coordinates: EnlargementCoordinates, steps: np.ndarray):
    """Geometry and margin of a robust segment's rows: given geometry, enlarged geometry, or ``h_{CZ}`` (``h_{C F_i}``
    per row for the growing tightening, ``steps``: the rows' steps within their segment)."""
    given = tt.given_obstacle(o)
    if given is not None:
        return given, _no_margin
    if mode is RobustObstacles.ENLARGE:
        return tt.enlarged_obstacle(o, idx, coordinates), _no_margin
    return o, tt.position_margin(C, steps) if tt.growing else tt.position_margin(C)


def _no_margin(normals: np.ndarray) -> np.ndarray:
    return np.zeros(normals.shape[0])


class ShiftTables:
    """Per obstacle group: the position columns at each absolute horizon step, for shifted linearisations.

    ``points(x, shift)`` gives each group's positions ``shift`` steps later in the plan ``x``; beyond the
    plan's end the last planned step is continued (``p_{N+j} = p_N + j (p_N - p_{N-1})``: the last
    planned velocity held), so a shifted plan does not stand still while a moving obstacle goes on.
    The index tables are computed once per shift.
    """

    def __init__(self, groups: list[ObstacleRows]):
        self.groups = groups
        by_obstacle: dict[int, dict[int, np.ndarray]] = {}
        for ob in groups:
            table = by_obstacle.setdefault(id(ob.source), {})
            for t, cols in zip(ob.steps, ob.cols):
                table[int(t)] = cols  # later segments overwrite the shared boundary step
        self.tables = [by_obstacle[id(ob.source)] for ob in groups]
        self.columns: dict[int, list[np.ndarray]] = {}
        self.flat: dict[int, tuple[np.ndarray, ...]] = {}

    def _tables(self, shift: int) -> list:
        """Per group: the columns, the steps beyond the plan's end, its last two planned positions (once a shift)."""
        if shift not in self.columns:
            self.columns[shift] = [self._columns(ob, table, shift) for ob, table in
                                   zip(self.groups, self.tables)]
        return self.columns[shift]

    def points(self, x: np.ndarray, shift: int) -> list[np.ndarray]:
        return [x[cols] + beyond[:, None] * (x[last] - x[before])
                for cols, beyond, last, before in self._tables(shift)]

    def flat_points(self, x: np.ndarray, shift: int) -> np.ndarray:
        """:meth:`points` flat (every group's ``(m, d)`` points raveled, one group after the other), in three
        gathers: the same numbers."""
        if shift not in self.flat:
            parts = self._tables(shift)
            self.flat[shift] = (
                np.concatenate([c.ravel() for c, _, _, _ in parts] or [np.zeros(0, int)]),
                np.concatenate([np.repeat(b, c.shape[1]) for c, b, _, _ in parts] or [np.zeros(0)]),
                np.concatenate([np.tile(la, c.shape[0]) for c, _, la, _ in parts] or [np.zeros(0, int)]),
                np.concatenate([np.tile(be, c.shape[0]) for c, _, _, be in parts] or [np.zeros(0, int)]))
        cols, beyond, last, before = self.flat[shift]
        return x[cols] + beyond * (x[last] - x[before])

    def _columns(self, ob, table: dict[int, np.ndarray], shift: int):
        """Columns of the shifted positions, steps beyond the plan's end, and the last two planned positions."""
        end = max(table)  # the last step at which the plan has this obstacle's coordinates
        rows, beyond = [], []
        for t, own in zip(ob.steps, ob.cols):
            want = int(t) + shift
            tt = min(want, end)
            while tt >= 0 and tt not in table:
                tt -= 1
            rows.append(table[tt] if tt >= 0 else own)
            beyond.append(float(max(want - end, 0)) if tt == end else 0.0)
        before = table.get(end - 1, table[end])
        return (np.array(rows, dtype=int).reshape(ob.cols.shape), np.array(beyond),
                np.asarray(table[end], dtype=int), np.asarray(before, dtype=int))
