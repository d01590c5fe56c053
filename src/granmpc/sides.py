"""The global choice of each obstacle's side (homotopy class) for the sequential-convex iterations.

Sequential convex programming replaces every obstacle by a supporting halfspace at the current
iterate (:mod:`granmpc.constraints`), so it converges to a local optimum of the homotopy class its
first linearisation lies in: a plan that starts straight behind an obstacle stays behind it, one
that starts below stays below.  Which class a single start lands in is an accident of the start
(and, where the start is symmetric, of rounding).  The side choice makes it a decision: besides the
usual start, the controller runs the iterations from starts that pass each reachable obstacle on
each side and keeps the cheapest feasible plan.

**Sides.**  An obstacle in ``d`` position coordinates has ``2 d`` sides, the half-axes of its frame
(:meth:`~granmpc.constraints.Obstacle.frame`, centre and half-extent): for the robot's
``("px", "py")`` they are ``+py`` (pass above), ``-py`` (below), ``-px`` (stay behind, wait) and
``+px`` (ahead).  A start for side ``(axis, sign)`` moves the obstacle's linearisation points to
that side, ``r_axis <- sign * max(sign * r_axis, clearance * extent_axis)`` with ``r`` the point
relative to the centre, and leaves the other obstacles' points as they are.

**Which obstacles.** Those the incumbent plan comes near: within :data:`SIDE_REACH` frame half-extents (box norm) at
some step, nearest first, at most ``max_obstacles`` of them. At most ``1 + 2 d * max_obstacles`` iteration runs per
step (``1 + 4 d * max_obstacles`` with the unobstructed plan's starts).

**Starts from the unobstructed plan.** The incumbent's pushes keep the incumbent's timing: a cold start (every point
at the present position) pushed to a side of a moving obstacle puts every point beside the obstacle, which can leave
out the classes that pass it and then get ahead of it (at N = 40, single-model RMPC's pushes from the cold start
stay over the moving obstacle, where the plan over and then ahead of it is 12–40 % cheaper). A controller without a
plan to follow (fresh, or its own start recovered) therefore also pushes the *unobstructed plan*, the optimum of eq.
(21) without obstacle rows (one QP of its own, set up with the controller): its points within
:data:`UNOBSTRUCTED_REACH` half-extents of each nearby obstacle go to each side, the others stay on the unobstructed
path. Measured at the 81 fresh-controller states (``benchmarks/fresh_controllers.py``): within 1 % of the best
reference start at 81 of 81 states at N = 20 (79 without), 80 of 81 at N = 40 (67 without), and single-model RMPC at
N = 40 reaches the target in 44 steps instead of not at all in the scenario's 100. Along a closed loop that follows
its own plans the incumbent's pushes suffice (the same closed-loop costs at N = 40 with the unobstructed plan's
starts at every check).

**Which plan.**  The cheapest feasible candidate replaces the incumbent (the plan from the shifted
previous solution) only if it is cheaper by more than the relative hysteresis, so two plans of
equal cost do not alternate.

**When the sides are weighed.**  The classes' ranking changes slowly along a closed loop that follows its own
plans (measured on the paper's study: after the first step the side choice changed the plan only by refinements
below 0.2 % of its cost), so the candidates run when the controller has no plan of its own to follow (a fresh
controller, or the step after a fallback), when the incumbent's own start did not converge (the retry or the
recovery ran, or its iterations stalled), when an obstacle comes within reach whose sides were not weighed at the
last check, and at least every ``recheck_steps`` steps; at the other steps the shifted plan is the incumbent
alone (``StepInfo.side_candidates`` is 0).  ``recheck_steps = 1`` weighs the sides at every step.

**The one-QP screen.**  Each start's iterations descend (every iterate meets the next linearisation, whose
halfspaces support the obstacle at points outside it), so the cost of its first QP bounds its converged cost from
above.  A start is screened by that QP against the best plan so far (the incumbent's, where its own iterations
made one, or a converged start's): it is converged only if already cheaper by more than the hysteresis.  A start
that would descend from above the best plan to below it is missed; measured on the paper's study, the plans stay
within 0.1 % of the best of five IPOPT starts at every recorded state (docs/performance.md).

**Starts that need the recovery phase.**  A fresh controller's start whose first linearisation is infeasible (the
points of an early step pushed where the present state cannot reach) goes through the recovery phase
(:mod:`granmpc.recovery`), after every other start has run: its run is then screened against the best of them
and stops where it joins one of their plans (measured at the 81 fresh-controller states: 18–23 ms mean fresh step
against 24–35 ms when each start recovered in turn, the same 79 of 81 within 1 % of the best reference start).

**When no obstacle binds.**  Every candidate's QP has the incumbent's rows but for the obstacle rows
(the same state, cost, dynamics and bounds; only the linearisation points differ), so the QP without
any obstacle row is a relaxation of all of them.  When no obstacle row is active at the incumbent
(slack above :data:`UNBOUND_SLACK`, multiplier below :data:`UNBOUND_DUAL` times the cost's gradient), the
incumbent solves that relaxation (a convex QP: its constraints near the solution are the same), no
candidate can be cheaper, and none is run.  Exact for an active-set solver (DAQP: inactive rows have
multiplier 0), up to the solver's tolerance, far below the hysteresis, for the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._jit import compiled_push
from ._validate import is_bool, positive_integer, settings_of
from .constraints import Obstacle
from .errors import ValidationError

__all__ = ["SideChoice", "FlatFrames", "side_label", "closeness", "closeness_in_frame", "pushed", "pushed_in_frame",
           "SIDE_REACH", "SIDE_MAX_OBSTACLES",
           "SIDE_HYSTERESIS", "SIDE_CLEARANCE", "SIDE_RECHECK_STEPS", "UNBOUND_SLACK", "UNBOUND_DUAL",
           "UNOBSTRUCTED_REACH"]

#: an obstacle is a candidate when a planned position comes within this many frame half-extents of it
SIDE_REACH = 3.0
#: at most this many obstacles get side candidates per step (the nearest)
SIDE_MAX_OBSTACLES = 3
#: a candidate replaces the incumbent plan only if cheaper by more than this fraction of its cost
SIDE_HYSTERESIS = 1e-4
#: while the controller follows its own plans, the sides are weighed again at least every this many steps
SIDE_RECHECK_STEPS = 10
#: a start for a side puts the linearisation points this many half-extents out on that side
SIDE_CLEARANCE = 1.1
#: the unobstructed plan's starts move only its points within this many frame half-extents (box norm) of the obstacle
UNOBSTRUCTED_REACH = 2.0
#: an obstacle row with more slack than this at the incumbent (and a small multiplier, UNBOUND_DUAL) does not bind
#: it (above every back-end's feasibility tolerance; the rows are backed off by 1e-4)
UNBOUND_SLACK = 1e-6
#: ... and a multiplier of at most this times the cost's gradient (an interior point leaves about 1e-4 on
#: inactive rows of the robot, whose active rows carry 2 to 50 and whose cost gradient is of that order)
UNBOUND_DUAL = 1e-3


@dataclass(frozen=True)
class SideChoice:
    """Settings of the side choice (``Iterations(side_choice=...)``, :mod:`granmpc.options`).

    Parameters
    ----------
    max_obstacles : int
        Obstacles that get candidates per step (the nearest within ``reach``).
    reach : float
        Frame half-extents (box norm) within which a planned position makes an obstacle a candidate.
    hysteresis : float
        Relative cost improvement a candidate needs to replace the incumbent plan.
    clearance : float
        How far out (in half-extents) a side's start puts the linearisation points.
    recheck_steps : int
        While the controller follows its own plans, the sides are weighed again at least every this many steps
        (and whenever an obstacle not weighed at the last check comes within reach); 1: at every step.
    unobstructed : bool
        A controller without a plan to follow (fresh, or its own start recovered) also pushes the unobstructed plan, the
        optimum without obstacles, to each side of each nearby obstacle (see "Starts from the unobstructed plan" above);
        ``False``: only the incumbent's points (cheaper fresh steps, classes missed at longer horizons).
    """

    max_obstacles: int = SIDE_MAX_OBSTACLES
    reach: float = SIDE_REACH
    hysteresis: float = SIDE_HYSTERESIS
    clearance: float = SIDE_CLEARANCE
    recheck_steps: int = SIDE_RECHECK_STEPS
    unobstructed: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.max_obstacles, bool) or int(self.max_obstacles) != self.max_obstacles \
                or self.max_obstacles < 1:
            raise ValidationError(f"side_choice.max_obstacles must be a positive integer; got {self.max_obstacles!r}")
        for name in ("reach", "clearance"):
            if not (getattr(self, name) > 0 and np.isfinite(getattr(self, name))):
                raise ValidationError(f"side_choice.{name} must be positive; got {getattr(self, name)!r}")
        if not (0 <= self.hysteresis < 1):
            raise ValidationError(f"side_choice.hysteresis must lie in [0, 1); got {self.hysteresis!r}")
        object.__setattr__(self, "recheck_steps", positive_integer(self.recheck_steps, "side_choice.recheck_steps"))
        if not is_bool(self.unobstructed):
            raise ValidationError(f"side_choice.unobstructed must be True or False; got {self.unobstructed!r}")
        object.__setattr__(self, "unobstructed", bool(self.unobstructed))

    @classmethod
    def of(cls, value) -> SideChoice | None:
        """``True``/``None``-like values to settings: ``True`` the defaults, ``False``/``None`` off."""
        return settings_of(cls, value, "side_choice")


def closeness(obstacle: Obstacle, points: np.ndarray, steps: np.ndarray) -> np.ndarray:
    """Per point, its distance from the obstacle's centre in frame half-extents (box norm; < 1 inside the frame)."""
    return closeness_in_frame(points, *obstacle.frame(steps))


def closeness_in_frame(points: np.ndarray, center: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """:func:`closeness` in a frame computed beforehand (``center`` (k, d), ``extent`` (d,))."""
    return np.max(np.abs((np.asarray(points, dtype=float) - center) / extent), axis=1)


def side_label(obstacle: Obstacle, points: np.ndarray, steps: np.ndarray) -> str:
    """The homotopy class of the positions around the obstacle: the frame's faces they pass, in order.

    A position lies beside face ``(axis, sign)`` when it is beyond the frame on that axis only
    (within the half-extent on every other one).  Passing above a moving obstacle from behind
    reads ``"-px +py"`` (or ``"-px +py +px"`` once past it), waiting behind ``"-px"``, passing below
    a box ``"-py"``.  Positions that are never beside a face are named by the half-axis of their
    closest approach.
    """
    m, ext = obstacle.frame(steps)
    r = (np.asarray(points, dtype=float) - m) / ext
    beyond = np.abs(r) > 1.0
    beside = np.count_nonzero(beyond, axis=1) == 1
    if beside.any():
        rb = r[beside]
        axis = np.argmax(beyond[beside], axis=1)
        code = 2 * axis + (rb[np.arange(rb.shape[0]), axis] > 0)
        code = code[np.r_[True, code[1:] != code[:-1]]]  # consecutive repeats are one face
        return " ".join(("+" if c % 2 else "-") + obstacle.coordinates[c // 2] for c in code.tolist())
    i = int(np.argmin(np.max(np.abs(r), axis=1)))
    axis = int(np.argmax(np.abs(r[i])))
    return ("+" if r[i, axis] >= 0 else "-") + obstacle.coordinates[axis]


def pushed(obstacle: Obstacle, points: np.ndarray, steps: np.ndarray, axis: int, sign: int,
           clearance: float = SIDE_CLEARANCE) -> np.ndarray:
    """The points moved to the side ``(axis, sign)`` of the obstacle (a start in that homotopy class)."""
    m, ext = obstacle.frame(steps)
    return pushed_in_frame(points, m, ext, axis, sign, clearance)


def pushed_in_frame(points: np.ndarray, center: np.ndarray, extent: np.ndarray, axis: int, sign: int,
                    clearance: float = SIDE_CLEARANCE) -> np.ndarray:
    """:func:`pushed` in a frame computed beforehand (``center`` (k, d), ``extent`` (d,))."""
    r = np.asarray(points, dtype=float) - center
    r[:, axis] = sign * np.maximum(sign * r[:, axis], clearance * extent[axis])
    return center + r


class FlatFrames:
    """Every obstacle group's frame at each of its linearisation points, in the flat layout of the points
    (:meth:`~granmpc.qp.HorizonQP.flatten`: each group's ``(m, d)`` points raveled, one group after the other), so
    that the side choice's per-step work takes a few whole-array operations instead of a few per group.

    :meth:`closeness` and :meth:`push` give bit for bit what :func:`closeness_in_frame` and
    :func:`pushed_in_frame` give per group.  ``groups``: per group ``(geometry, steps, source)`` with ``steps`` the
    horizon steps of its points (offsets to the absolute step) and ``source`` the obstacle it stands for.
    """

    def __init__(self, groups):
        self.groups = [(g, np.asarray(st, dtype=np.int64), src) for g, st, src in groups]
        dims = [g.dim for g, _, _ in self.groups]
        counts = [st.size for _, st, _ in self.groups]
        size = int(sum(c * d for c, d in zip(counts, dims)))
        self.axis = np.concatenate([np.tile(np.arange(d), c) for c, d in zip(counts, dims)] or [np.zeros(0, int)])
        self.steps = np.concatenate([np.repeat(st.astype(float), g.dim) for g, st, _ in self.groups]
                                    or [np.zeros(0)])
        self.c0, self.v, self.ext = np.zeros(size), np.zeros(size), np.ones(size)
        self.other = []  # groups whose frame only ``frame`` knows: (index, entries)
        self.entries, start = [], 0
        for i, (g, st, _) in enumerate(self.groups):
            sl = slice(start, start + st.size * g.dim)
            start = sl.stop
            self.entries.append(sl)
            motion = g.frame_motion()
            if motion is None:
                self.other.append(i)
                continue
            c0, v, ext = (np.asarray(a, dtype=float) for a in motion)
            self.c0[sl], self.v[sl], self.ext[sl] = np.tile(c0, st.size), np.tile(v, st.size), np.tile(ext, st.size)
        self.point_dims = np.array([d for c, d in zip(counts, dims) for _ in range(c)], dtype=np.int64)
        self.point_starts = np.cumsum(np.r_[0, self.point_dims])[:-1]
        self.group_points = np.cumsum([0] + counts)  # each group's first point (its index among all points)
        self._filled = np.diff(self.group_points) > 0  # the groups with points, and their first points
        self._filled_starts = self.group_points[:-1][self._filled]
        self._no_points = np.full(len(self.groups), np.inf)
        self._masks: dict = {}  # per (obstacle, axis): the entries it moves (the obstacle kept: its id stays its)
        self._kernel = compiled_push()

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Centres and half-extents at every entry for the horizon starting at absolute step ``k``."""
        C = self.c0 + (k + self.steps) * self.v
        E = self.ext
        if self.other:
            E = E.copy()
            for i in self.other:
                g, st, _ = self.groups[i]
                m, ext = g.frame(k + st)
                C[self.entries[i]] = np.asarray(m, dtype=float).ravel()
                E[self.entries[i]] = np.tile(np.asarray(ext, dtype=float), st.size)
        return C, E

    def closeness(self, flat: np.ndarray, C: np.ndarray, E: np.ndarray) -> np.ndarray:
        """Per group, the smallest :func:`closeness_in_frame` of its points (``inf`` for a group without points)."""
        out = self._no_points.copy()
        if flat.size == 0:
            return out
        out[self._filled] = np.minimum.reduceat(self._per_point(flat, C, E), self._filled_starts)
        return out

    def _per_point(self, flat: np.ndarray, C: np.ndarray, E: np.ndarray) -> np.ndarray:
        """Every point's :func:`closeness_in_frame` (``flat`` not empty)."""
        return np.maximum.reduceat(np.abs((flat - C) / E), self.point_starts)

    def push(self, flat: np.ndarray, C: np.ndarray, E: np.ndarray, source, axis: int, sign: int,
             clearance: float, within: float = np.inf) -> np.ndarray:
        """``flat`` with the points of every group of ``source`` moved to its side ``(axis, sign)``; with ``within``
        finite, only those within that many half-extents of its frame (box norm), the others as they are."""
        if within < np.inf and flat.size:
            out = self.push(flat, C, E, source, axis, sign, clearance)
            far = np.repeat(self._per_point(flat, C, E) > within, self.point_dims)
            out[far] = flat[far]
            return out
        key = (id(source), axis)
        if key not in self._masks:
            mine = np.zeros(flat.size, dtype=bool)
            for (_, _, src), sl in zip(self.groups, self.entries):
                if src is source:
                    mine[sl] = True
            at = np.flatnonzero(mine)
            self._masks[key] = (source, mine, mine & (self.axis == axis), at, (self.axis[at] == axis))
        _, mine, on_axis, at, at_axis = self._masks[key]
        if self._kernel is not None:  # the same operations, in one compiled pass
            out = np.empty_like(flat)
            self._kernel(flat, C, E, at, at_axis, sign, clearance, out)
            return out
        r = flat - C
        r[on_axis] = sign * np.maximum(sign * r[on_axis], clearance * E[on_axis])
        out = flat.copy()
        out[mine] = C[mine] + r[mine]
        return out
