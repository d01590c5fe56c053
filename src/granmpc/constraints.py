"""Constraints: linear rows and convex obstacles that a position must stay outside of.

Every constraint the QP sees is a row ``lower <= n^T y <= upper`` on a predicted nominal quantity
(see ``DESIGN.md``).  Linear state and input sets become :class:`LinearRows`.  An obstacle is a
convex region ``O`` in a position space (named model coordinates, e.g. ``("px", "py")``); the
non-convex constraint ``p not in int(O)`` is replaced, at every sequential-convex iteration, by a
**supporting halfspace** of ``O`` chosen at the current iterate ``p_hat``:

    n^T p <= c     with    {p : n^T p <= c} ∩ int(O) = ∅.

Because ``O`` is convex such a halfspace lies inside the true feasible region, so every iterate
that satisfies it satisfies the true constraint (the paper linearises the ellipse function
``g_k`` of eq. (25) at the predicted state; the supporting halfspace is the same idea,
moved to touch the ellipse, which is never more conservative than the first-order cut).

Normals are unit vectors pointing *into* the obstacle side: the halfspace is ``n^T p <= c``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ._validate import as_matrix, as_vector
from .errors import DimensionError, ValidationError
from .sets import Box, ConvexSet, Polytope

__all__ = ["LinearRows", "Obstacle", "EllipseObstacle", "BoxObstacle", "PolytopeObstacle"]


@dataclass(frozen=True, eq=False)
class LinearRows:
    """Two-sided rows ``lower <= N y <= upper`` (``±inf`` for an absent side).

    Built from a set with :meth:`from_set`; a :class:`~granmpc.sets.Box` gives one row per bounded
    coordinate, a general polytope one row per facet.
    """

    N: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def from_set(cls, S: Polytope | None, dim: int) -> LinearRows:
        """The rows ``lower <= N y <= upper`` of a Box or Polytope in ``dim`` coordinates (none for ``None``)."""
        if S is None:
            return cls(np.zeros((0, dim)), np.zeros(0), np.zeros(0))
        if S.dim != dim:
            raise DimensionError(f"constraint set has dimension {S.dim}; expected {dim}")
        if isinstance(S, Box):
            keep = np.isfinite(S.lower) | np.isfinite(S.upper)
            return cls(np.eye(dim)[keep], S.lower[keep], S.upper[keep])
        keep = np.isfinite(S.h)
        return cls(S.H[keep], np.full(int(keep.sum()), -np.inf), S.h[keep])

    @property
    def count(self) -> int:
        """Number of rows."""
        return self.N.shape[0]

    def tightened(self, S: ConvexSet | None) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of ``N y ∈ [lower, upper] ⊖ N S``: ``lower + h_S(-n)``, ``upper - h_S(n)`` (exact)."""
        lo, hi = self.lower.copy(), self.upper.copy()
        if S is None or self.count == 0:
            return lo, hi
        f_hi, f_lo = np.isfinite(hi), np.isfinite(lo)
        if f_hi.any():
            hi[f_hi] -= S.support(self.N[f_hi])
        if f_lo.any():
            lo[f_lo] += S.support(-self.N[f_lo])
        return lo, hi


class Obstacle:
    """A convex region a position must stay outside of (possibly moving with the step index)."""

    coordinates: tuple[str, ...]

    @property
    def dim(self) -> int:
        return len(self.coordinates)

    def supporting_halfspaces(self, points: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals ``n`` (k, d) and offsets ``c`` (k,) of supporting halfspaces at ``points``.

        Parameters
        ----------
        points : (k, d) ndarray
            Linearisation points (current iterate of the predicted positions).
        steps : (k,) ndarray of int
            Absolute time steps of the points (for moving obstacles).
        """
        raise NotImplementedError  # pragma: no cover

    def first_order_cuts(self, points: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit normals and offsets of the first-order cuts ``g(p_hat) + grad g(p_hat)^T (p - p_hat) >= 0`` of
        the obstacle's constraint function ``g`` (paper eq. (16)), written ``n^T p <= c`` with
        ``n = -grad g / ||grad g||``.

        For a convex ``g`` the cut never meets the obstacle.  For an obstacle whose ``g`` is linear on
        each face (box, polytope) the cut is the supporting halfspace; curved obstacles override this.
        """
        return self.supporting_halfspaces(points, steps)

    def distance_function(self, points: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """A function that is ``>= 0`` exactly outside the open obstacle (for checks)."""
        raise NotImplementedError  # pragma: no cover

    def enlarged(self, radius_per_axis: np.ndarray, radius: float) -> Obstacle:
        """The obstacle enlarged for the paper's simplified robust constraint (Section 4.1)."""
        raise NotImplementedError  # pragma: no cover

    def frame(self, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre (k, d) at the given absolute steps and half-extent (d,) of the axis-aligned box around the obstacle.

        The side choice (:mod:`granmpc.sides`) names and builds the ways past an obstacle in this frame.
        """
        raise NotImplementedError  # pragma: no cover

    def frame_motion(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The frame as ``(centre at step 0, change of the centre per step, half-extent)`` when its centre moves
        linearly (:meth:`frame` at step ``k`` is then ``centre + k * change``, bit for bit); ``None`` (the default
        for an obstacle of the user's own): only :meth:`frame` knows it."""
        return None


def _overrides(obj, cls: type, names: tuple[str, ...]) -> bool:
    """Whether ``obj``'s class replaces any of ``cls``'s methods ``names`` (its frame is then its own)."""
    return any(getattr(type(obj), n) is not getattr(cls, n) for n in names)


def _coords(coordinates: Sequence[str], d: int) -> tuple[str, ...]:
    c = tuple(str(s) for s in coordinates)
    if len(c) != d:
        raise DimensionError(f"coordinates must name {d} position coordinates; got {list(c)}")
    return c


@dataclass(frozen=True, eq=False)
class EllipseObstacle(Obstacle):
    """Axis-aligned ellipse ``sum_j ((p_j - m_j(k)) / a_j)^2 < 1`` (paper eq. (25)).

    Parameters
    ----------
    center : (d,) array_like
        Centre at step 0.
    semi_axes : (d,) array_like
        Semi-axes ``a, b`` (the paper's ``a = b = 1`` includes both radii).
    velocity : (d,) array_like, optional
        Centre velocity per second; the centre at step ``k`` is ``center + velocity * k * dt``.
    dt : float
        Sampling time of the step index.
    fallback_direction : (d,) array_like, optional
        Direction used when a linearisation point coincides with the centre (default: last axis).
    name : str
    coordinates : sequence of str (keyword, required)
        Names of the model states the ellipse lives in (e.g. ``("px", "py")``).
    """

    center: np.ndarray
    semi_axes: np.ndarray
    velocity: np.ndarray | None = None
    dt: float = 1.0
    fallback_direction: np.ndarray | None = field(default=None)
    name: str = "ellipse"
    coordinates: tuple[str, ...] = field(kw_only=True)

    def __post_init__(self) -> None:
        c = as_vector(self.center, "center")
        d = c.size
        a = as_vector(self.semi_axes, "semi_axes", size=d)
        if np.any(a <= 0):
            raise ValidationError(f"semi_axes must be positive; got {a.tolist()}")
        v = np.zeros(d) if self.velocity is None else as_vector(self.velocity, "velocity", size=d)
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValidationError(f"dt must be positive; got {self.dt}")
        fb = np.eye(d)[-1] if self.fallback_direction is None else as_vector(self.fallback_direction,
                                                                              "fallback_direction", size=d)
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "semi_axes", a)
        object.__setattr__(self, "velocity", v)
        object.__setattr__(self, "coordinates", _coords(self.coordinates, d))
        object.__setattr__(self, "fallback_direction", fb / np.linalg.norm(fb))

    def centers(self, steps) -> np.ndarray:
        """Centre positions at the given absolute steps, shape (k, d)."""
        k = np.asarray(steps, dtype=float).reshape(-1, 1)
        return self.center + k * (self.dt * self.velocity)

    def supporting_halfspaces(self, points, steps):
        m = self.centers(steps)
        rel = (np.asarray(points, dtype=float) - m) / self.semi_axes  # in unit-circle coordinates
        r = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        small = r < 1e-9
        if small.any():
            rel[small] = self.fallback_direction / self.semi_axes
            r[small] = np.sqrt(np.einsum("ij,ij->i", rel[small], rel[small]))
        u = rel / r[:, None]  # unit-circle boundary point (radial projection)
        q = m + u * self.semi_axes  # boundary point of the ellipse
        g = u / self.semi_axes  # outward normal of the ellipse at q (gradient direction)
        g /= np.sqrt(np.einsum("ij,ij->i", g, g))[:, None]
        # outside: g^T (p - q) >= 0  <=>  (-g)^T p <= -g^T q
        n = -g
        return n, np.einsum("ij,ij->i", n, q)

    def first_order_cuts(self, points, steps):
        """Cuts of ``g = sum_j ((p_j - m_j) / a_j)^2 - 1`` (paper eq. (25)) at ``points``.

        The cut at ``p_hat`` lies beyond the tangent at the ellipse point on the same ray (for a circle at
        distance ``r``: ``(r^2 + 1) / (2 r) >= 1``); it is the tangent itself on the boundary.  At the centre,
        where ``grad g = 0``, the supporting halfspace is used.
        """
        p = np.asarray(points, dtype=float)
        rel = (p - self.centers(steps)) / self.semi_axes
        g = np.einsum("ij,ij->i", rel, rel) - 1.0
        grad = 2 * rel / self.semi_axes
        norm = np.sqrt(np.einsum("ij,ij->i", grad, grad))
        ok = norm > 1e-9
        if ok.all():
            n = grad / -norm[:, None]
            return n, np.einsum("ij,ij->i", n, p) + g / norm
        n, c = self.supporting_halfspaces(p, steps)
        n[ok] = -grad[ok] / norm[ok, None]
        c[ok] = np.einsum("ij,ij->i", n[ok], p[ok]) + g[ok] / norm[ok]
        return n, c

    def cuts_at_fixed_points(self, points, steps, normals, upper, margins, band):
        """The upper bounds ``upper`` of the first-order cuts at ``points`` (normals ``normals``, each tightened by
        ``margins``: ``n^T p <= c - margin``), where a point lies within ``band`` of its ray's fixed point replaced by
        the bound of the cut taken at that fixed point.

        Along the ray ``m + r u a`` (``|u| = 1``, unit coordinates) the cut's normal is the same, and the cut at the
        point of radius ``r`` holds with equality there where ``r^2 - 1 = 2 M κ r`` (``M`` the margin, ``κ = |u / a|
        = |grad g| / (2 r)``): at ``r* = M κ + sqrt((M κ)^2 + 1)``.  The paper's cut at ``r > r*`` lies between ``r*``
        and ``r`` (at ``(r^2 + 1) / (2 r) + M κ`` along the ray, in units of ``1 / κ``), so its iterations approach
        ``r*`` by a factor ``(1 - 1 / r*^2) / 2`` per step (for a circle).  An active row at a fixed point (``r = r*``)
        is the same row either way; an inactive one in the band (``r* < r <= r* + band``) is looser and stays inactive.
        Where ``grad g`` vanishes (no ray) the bound stays, as in :meth:`first_order_cuts`.  (The compiled rows compute
        ``κ`` the same way; at a point exactly on the band's edge the two may still decide differently in the last
        bit, both giving a valid cut.)
        """
        p = np.asarray(points, dtype=float)
        m = self.centers(steps)
        rel = (p - m) / self.semi_axes
        r = np.sqrt(np.einsum("ij,ij->i", rel, rel))
        grad = 2 * rel / self.semi_axes
        grad_norm = np.sqrt(np.einsum("ij,ij->i", grad, grad))
        ok = grad_norm > 1e-9  # (the rows of first_order_cuts: the supporting halfspace where grad g vanishes)
        safe_r = np.where(ok, r, 1.0)
        mk = margins * np.where(ok, grad_norm, 0.0) / (2.0 * safe_r)  # M κ
        r_star = mk + np.sqrt(mk * mk + 1.0)
        near = ok & (np.abs(r - r_star) <= band)
        at_fixed = np.einsum("ij,ij->i", normals, m + (r_star / safe_r)[:, None] * rel * self.semi_axes)
        return np.where(near, at_fixed, upper)

    def distance_function(self, points, steps):
        rel = (np.asarray(points, dtype=float) - self.centers(steps)) / self.semi_axes
        return np.sum(rel**2, axis=1) - 1.0

    def frame(self, steps):
        return self.centers(steps), self.semi_axes.copy()

    def frame_motion(self):
        if _overrides(self, EllipseObstacle, ("frame", "centers")):
            return None  # a subclass that moves otherwise: only its frame knows
        return self.center, self.dt * self.velocity, self.semi_axes

    def enlarged(self, radius_per_axis, radius):
        return EllipseObstacle(self.center, self.semi_axes + radius, self.velocity, self.dt, self.fallback_direction,
                               self.name, coordinates=self.coordinates)


@dataclass(frozen=True, eq=False)
class BoxObstacle(Obstacle):
    """Static axis-aligned box ``lower < p < upper`` (the paper's road narrowing).

    The supporting halfspace at ``p_hat`` passes through the box point closest to ``p_hat``
    (diagonal near a corner); for a point inside the box, the facet of least penetration.

    Parameters
    ----------
    lower, upper : (d,) array_like
        Corners of the region to stay outside of (enlarge by the robot radius yourself, or use
        ``margin``).
    margin : float
        Added on every side (e.g. the robot radius 0.5 of the paper).
    """

    lower: np.ndarray
    upper: np.ndarray
    margin: float = 0.0
    name: str = "box"
    coordinates: tuple[str, ...] = field(kw_only=True)

    def __post_init__(self) -> None:
        lo = as_vector(self.lower, "lower")
        hi = as_vector(self.upper, "upper", size=lo.size)
        if self.margin < 0:
            raise ValidationError(f"margin must be non-negative; got {self.margin}")
        lo, hi = lo - self.margin, hi + self.margin
        if np.any(lo >= hi):
            raise ValidationError(f"box obstacle needs lower < upper; got {lo.tolist()} and {hi.tolist()}")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "margin", 0.0)
        object.__setattr__(self, "coordinates", _coords(self.coordinates, lo.size))

    def supporting_halfspaces(self, points, steps):
        p = np.asarray(points, dtype=float)
        q = np.clip(p, self.lower, self.upper)
        diff = p - q
        dist = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        outside = dist > 1e-9
        if outside.all():  # the usual case: every point outside the box
            n = diff / -dist[:, None]
            return n, np.einsum("ij,ij->i", n, q)
        n = np.zeros_like(p)
        c = np.zeros(p.shape[0])
        if outside.any():
            g = diff[outside] / dist[outside, None]
            n[outside] = -g
            c[outside] = np.einsum("ij,ij->i", -g, q[outside])
        inside = ~outside
        if inside.any():
            pin = p[inside]
            d = pin.shape[1]
            pen = np.hstack([self.upper - pin, pin - self.lower])  # distance to each face (2d)
            face = np.argmin(pen, axis=1)
            axis = face % d
            sign = np.where(face < d, 1.0, -1.0)  # outward normal of the face
            g = np.zeros_like(pin)
            g[np.arange(pin.shape[0]), axis] = sign
            bound = np.where(face < d, self.upper[axis], -self.lower[axis])  # g^T q on the face
            n[inside] = -g
            c[inside] = -bound
        return n, c

    def distance_function(self, points, steps):
        p = np.asarray(points, dtype=float)
        q = np.clip(p, self.lower, self.upper)
        out = np.linalg.norm(p - q, axis=1)
        inside_depth = np.min(np.hstack([self.upper - p, p - self.lower]), axis=1)
        return np.where(out > 0, out, -np.maximum(inside_depth, 0.0))

    def frame(self, steps):
        k = np.asarray(steps).size
        return np.tile((self.lower + self.upper) / 2, (k, 1)), (self.upper - self.lower) / 2

    def frame_motion(self):
        if _overrides(self, BoxObstacle, ("frame",)):
            return None
        return (self.lower + self.upper) / 2, np.zeros(self.dim), (self.upper - self.lower) / 2

    def enlarged(self, radius_per_axis, radius):
        r = np.asarray(radius_per_axis, dtype=float)
        return BoxObstacle(self.lower - r, self.upper + r, 0.0, self.name, coordinates=self.coordinates)


@dataclass(frozen=True, eq=False)
class PolytopeObstacle(Obstacle):
    """Static convex polytope ``{p : H p < h}``; linearised by the facet of largest signed distance.

    Parameters
    ----------
    H : (r, d) array_like
    h : (r,) array_like
    """

    H: np.ndarray
    h: np.ndarray
    name: str = "polytope"
    coordinates: tuple[str, ...] = field(kw_only=True)

    def __post_init__(self) -> None:
        H = as_matrix(self.H, "H")
        h = as_vector(self.h, "h", size=H.shape[0])
        norms = np.linalg.norm(H, axis=1)
        if np.any(norms == 0):
            raise ValidationError("H must not have zero rows")
        object.__setattr__(self, "H", H / norms[:, None])
        object.__setattr__(self, "h", h / norms)
        object.__setattr__(self, "coordinates", _coords(self.coordinates, H.shape[1]))

    def supporting_halfspaces(self, points, steps):
        p = np.asarray(points, dtype=float)
        i = np.argmax(p @ self.H.T - self.h, axis=1)
        # outside the facet: H_i p >= h_i  <=>  -H_i p <= -h_i
        return -self.H[i], -self.h[i]

    def distance_function(self, points, steps):
        p = np.asarray(points, dtype=float)
        return np.max(p @ self.H.T - self.h, axis=1)

    def frame(self, steps):
        lo, hi = self._bounds()
        return np.tile((lo + hi) / 2, (np.asarray(steps).size, 1)), (hi - lo) / 2

    def frame_motion(self):
        if _overrides(self, PolytopeObstacle, ("frame",)):
            return None
        lo, hi = self._bounds()
        return (lo + hi) / 2, np.zeros(self.dim), (hi - lo) / 2

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The bounding box, one linear program per side (computed once, then kept)."""
        if getattr(self, "_bounding_box", None) is None:
            object.__setattr__(self, "_bounding_box", self._box_lps())
        return self._bounding_box

    def _box_lps(self) -> tuple[np.ndarray, np.ndarray]:
        from scipy.optimize import linprog

        d = self.H.shape[1]
        ends = []
        for c in np.vstack([np.eye(d), -np.eye(d)]):
            res = linprog(c, A_ub=self.H, b_ub=self.h, bounds=[(None, None)] * d, method="highs")
            if res.status != 0:
                raise ValidationError(f"polytope obstacle {self.name!r} is empty or unbounded (linprog: {res.message})")
            ends.append(res.x @ c)
        return np.array(ends[:d]), -np.array(ends[d:])

    def enlarged(self, radius_per_axis, radius):
        r = np.asarray(radius_per_axis, dtype=float)
        return PolytopeObstacle(self.H, self.h + np.abs(self.H) @ r, self.name, coordinates=self.coordinates)

