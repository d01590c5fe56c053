"""Convex sets: boxes, polytopes (H-representation) and zonotopes.

Everything the tube MPC needs from set theory is expressed through the **support function**
``h_S(n) = max_{s in S} n^T s``:

* Pontryagin difference of an H-polytope, ``P ⊖ S = {x : H x <= h - h_S(H_i)}``
  (Kolmanovsky & Gilbert 1998), exact for every compact convex ``S``;
* Minkowski sum ``h_{A ⊕ B} = h_A + h_B``, exact for zonotopes (concatenated generators),
  boxes, and H-polytopes whenever the normals of the sum are among the given normals
  (always the case for polygons in the plane);
* containment ``S ⊆ P  <=>  h_S(H_i) <= h_i`` for every row ``i`` of ``P``.

Support functions are vectorised: ``support(directions)`` accepts one direction ``(n,)``
or a stack ``(k, n)`` and returns a float or a ``(k,)`` array.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ._validate import as_matrix, as_vector
from .errors import DimensionError, ValidationError

__all__ = ["ConvexSet", "Polytope", "Box", "Zonotope", "HullSum", "minkowski_sum", "pontryagin_difference",
           "polytope_vertices"]


def linprog(*args, **kwargs):
    """:func:`scipy.optimize.linprog`, imported when first needed (SciPy's optimiser is slow to import)."""
    from scipy.optimize import linprog as _linprog

    return _linprog(*args, **kwargs)


def _directions(directions, dim: int) -> tuple[np.ndarray, bool]:
    d = np.asarray(directions, dtype=float)
    single = d.ndim == 1
    d = np.atleast_2d(d)
    if d.shape[1] != dim:
        raise DimensionError(f"support direction has the wrong length: expected {dim}, got {d.shape[1]}")
    return d, single


class ConvexSet:
    """Base class of the compact (or H-polytope, possibly unbounded) convex sets."""

    dim: int

    def support(self, directions):  # pragma: no cover - interface
        """Support function ``h_S(n) = max_{s in S} n^T s`` (vectorised over rows)."""
        raise NotImplementedError

    def bounding_box(self) -> Box:
        """The smallest axis-aligned box that contains the set."""
        eye = np.eye(self.dim)
        return Box(-self.support(-eye), self.support(eye))


@dataclass(frozen=True, eq=False)
class Polytope(ConvexSet):
    """H-polytope ``{x : H x <= h}``; entries of ``h`` may be ``+inf`` (row inactive).

    Parameters
    ----------
    H : (m, n) array_like
        Row normals.
    h : (m,) array_like
        Offsets.
    """

    H: np.ndarray
    h: np.ndarray

    def __post_init__(self) -> None:
        H = as_matrix(self.H, "H")
        h = as_vector(self.h, "h", size=H.shape[0], allow_inf=True)
        if np.any(h == -np.inf):
            raise ValidationError("h must not contain -inf (the polytope would be empty)")
        object.__setattr__(self, "H", H)
        object.__setattr__(self, "h", h)

    @property
    def dim(self) -> int:  # type: ignore[override]
        """Dimension of the space the polytope lives in."""
        return self.H.shape[1]

    def support(self, directions):
        d, single = _directions(directions, self.dim)
        out = np.empty(d.shape[0])
        finite = np.isfinite(self.h)
        for i, n in enumerate(d):
            res = linprog(-n, A_ub=self.H[finite], b_ub=self.h[finite], bounds=[(None, None)] * self.dim,
                          method="highs")
            if res.status == 3:
                out[i] = np.inf
            elif res.status == 2:
                raise ValidationError("the polytope is empty; its support function is undefined")
            elif res.status != 0:
                raise RuntimeError(f"support-function LP failed: {res.message}")
            else:
                out[i] = -res.fun
        return out[0] if single else out

    def contains(self, points, tol: float = 1e-9) -> np.ndarray | bool:
        """Whether each point (row) satisfies ``H x <= h + tol``."""
        x = np.asarray(points, dtype=float)
        single = x.ndim == 1
        ok = np.all(np.atleast_2d(x) @ self.H.T <= self.h + tol, axis=1)
        return bool(ok[0]) if single else ok

    def pontryagin_difference(self, other: ConvexSet) -> Polytope:
        """``self ⊖ other = {x : x + s in self for all s in other}`` (exact, paper eq. (10))."""
        _same_dim(self, other)
        return type(self)._from_h(self, self.h - _support_rows(other, self.H, self.h))

    def minkowski_sum(self, other: ConvexSet, normals=None) -> Polytope:
        """``{N x <= h_self(N) + h_other(N)}`` with normals ``N`` (default: those of both operands).

        Exact when every facet normal of the true sum is among ``N``; this holds for two polygons
        in the plane and for boxes.  Otherwise the result is an outer approximation.
        """
        _same_dim(self, other)
        if normals is None:
            normals = self.H if not isinstance(other, Polytope) else np.vstack([self.H, other.H])
        N = as_matrix(normals, "normals", shape=(None, self.dim))
        return Polytope(N, self.support(N) + other.support(N))

    @staticmethod
    def _from_h(template: Polytope, h: np.ndarray) -> Polytope:
        return Polytope(template.H, h)

    def __repr__(self) -> str:
        return f"Polytope(rows={self.H.shape[0]}, dim={self.dim})"


def _support_rows(other: ConvexSet, H: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Support of ``other`` along the rows of ``H`` whose offset is finite (0 for the others)."""
    out = np.zeros(H.shape[0])
    finite = np.isfinite(h)
    if finite.any():
        out[finite] = other.support(H[finite])
    return out


def _same_dim(a: ConvexSet, b: ConvexSet) -> None:
    if a.dim != b.dim:
        raise DimensionError(f"sets of different dimension: {a.dim} and {b.dim}")


class Box(Polytope):
    """Axis-aligned box ``{x : lower <= x <= upper}``; bounds may be infinite.

    A box is a polytope with rows ``[I; -I]`` and offsets ``[upper; -lower]``.
    """

    def __init__(self, lower, upper):
        lo = as_vector(lower, "lower", allow_inf=True)
        hi = as_vector(upper, "upper", size=lo.size, allow_inf=True)
        if np.any(lo > hi):
            i = int(np.argmax(lo > hi))
            raise ValidationError(f"Box lower bound exceeds upper bound in coordinate {i}: {lo[i]} > {hi[i]}")
        if np.any(lo == np.inf) or np.any(hi == -np.inf):
            raise ValidationError("Box bounds must not be +inf below or -inf above")
        n = lo.size
        super().__init__(np.vstack([np.eye(n), -np.eye(n)]), np.concatenate([hi, -lo]))

    @classmethod
    def symmetric(cls, half_widths) -> Box:
        """Box ``{|x_j| <= w_j}``."""
        w = as_vector(half_widths, "half_widths", allow_inf=True)
        if np.any(w < 0):
            raise ValidationError(f"half_widths must be non-negative; got {w}")
        return cls(-w, w)

    @property
    def lower(self) -> np.ndarray:
        """Lower corner (per coordinate; ``-inf``: unbounded below)."""
        return -self.h[self.dim:]

    @property
    def upper(self) -> np.ndarray:
        """Upper corner (per coordinate; ``inf``: unbounded above)."""
        return self.h[: self.dim]

    @property
    def center(self) -> np.ndarray:
        """Midpoint of the box."""
        return 0.5 * (self.lower + self.upper)

    def support(self, directions):
        d, single = _directions(directions, self.dim)
        with np.errstate(invalid="ignore"):
            terms = np.where(d > 0, d * self.upper, np.where(d < 0, d * self.lower, 0.0))
        out = terms.sum(axis=1)
        return out[0] if single else out

    def as_zonotope(self) -> Zonotope:
        """The box as a zonotope (requires finite bounds)."""
        if not np.all(np.isfinite(self.h)):
            raise ValidationError("only a bounded box is a zonotope")
        half = 0.5 * (self.upper - self.lower)
        keep = half > 0
        return Zonotope(self.center, np.diag(half)[:, keep])

    def pontryagin_difference(self, other: ConvexSet) -> Box:
        _same_dim(self, other)
        eye = np.eye(self.dim)
        lo = self.lower.copy()
        hi = self.upper.copy()
        lo_f, hi_f = np.isfinite(lo), np.isfinite(hi)
        if hi_f.any():
            hi[hi_f] -= other.support(eye[hi_f])
        if lo_f.any():
            lo[lo_f] += other.support(-eye[lo_f])
        if np.any(lo > hi):
            raise ValidationError("the Pontryagin difference is empty: the subtracted set does not fit in the box")
        return Box(lo, hi)

    def minkowski_sum(self, other: ConvexSet, normals=None) -> Polytope:
        if normals is None:
            _same_dim(self, other)
            eye = np.eye(self.dim)
            return Box(self.lower - other.support(-eye), self.upper + other.support(eye))
        return super().minkowski_sum(other, normals)

    @staticmethod
    def _from_h(template: Polytope, h: np.ndarray) -> Polytope:
        n = template.dim
        return Box(-h[n:], h[:n])

    def __repr__(self) -> str:
        return f"Box(lower={self.lower.tolist()}, upper={self.upper.tolist()})"


@dataclass(frozen=True, eq=False)
class Zonotope(ConvexSet):
    """Zonotope ``{c + G lam : ||lam||_inf <= 1}``, kept exactly by its generators.

    Parameters
    ----------
    center : (n,) array_like
    generators : (n, m) array_like
        One generator per column; ``m`` may be 0.
    """

    center: np.ndarray
    generators: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        c = as_vector(self.center, "center")
        G = np.zeros((c.size, 0)) if self.generators is None else np.array(self.generators, dtype=float)
        if G.ndim == 1:
            G = G.reshape(-1, 1)
        G = as_matrix(G, "generators", shape=(c.size, None))
        object.__setattr__(self, "center", c)
        object.__setattr__(self, "generators", G)

    @property
    def dim(self) -> int:  # type: ignore[override]
        """Dimension of the space the zonotope lives in."""
        return self.center.size

    @property
    def order(self) -> int:
        """Number of generators."""
        return self.generators.shape[1]

    def support(self, directions):
        d, single = _directions(directions, self.dim)
        out = d @ self.center + np.abs(d @ self.generators).sum(axis=1)
        return out[0] if single else out

    def linear_map(self, M) -> Zonotope:
        """Image ``M Z`` (exact)."""
        M = as_matrix(M, "M", shape=(None, self.dim))
        return Zonotope(M @ self.center, M @ self.generators)

    def scale(self, factor: float) -> Zonotope:
        """The zonotope scaled about the origin by ``factor``."""
        return Zonotope(factor * self.center, factor * self.generators)

    def minkowski_sum(self, other: ConvexSet, normals=None) -> ConvexSet:
        """The Minkowski sum with another set (a zonotope: centres added, generators side by side)."""
        if isinstance(other, Zonotope):
            _same_dim(self, other)
            return Zonotope(self.center + other.center, np.hstack([self.generators, other.generators]))
        if isinstance(other, Polytope):
            return other.minkowski_sum(self, normals)
        raise TypeError(f"cannot add a Zonotope and a {type(other).__name__}")

    def reduced(self, tol: float = 1e-12) -> Zonotope:
        """Drop zero generators and merge parallel ones (the set is unchanged, up to ``tol``)."""
        G = self.generators
        norms = np.linalg.norm(G, axis=0)
        G = G[:, norms > tol * max(1.0, norms.max(initial=0.0))]
        if G.shape[1] == 0:
            return Zonotope(self.center, G)
        # canonical sign: first non-zero entry positive, then merge equal directions
        first = np.argmax(np.abs(G) > 0, axis=0)
        sign = np.sign(G[first, np.arange(G.shape[1])])
        G = G * sign
        unit = np.round(G / np.linalg.norm(G, axis=0), 12)
        _, inverse = np.unique(unit.T, axis=0, return_inverse=True)
        merged = np.zeros((G.shape[0], inverse.max() + 1))
        np.add.at(merged.T, inverse.ravel(), G.T)
        return Zonotope(self.center, merged)

    def contains(self, point, tol: float = 1e-9) -> bool:
        """Point membership by an LP: find ``lam`` with ``G lam = x - c``, ``|lam| <= 1``."""
        x = as_vector(point, "point", size=self.dim)
        if self.order == 0:
            return bool(np.allclose(x, self.center, atol=tol))
        m = self.order
        # minimise t s.t. G lam = x - c, -t <= lam <= t
        c = np.zeros(m + 1)
        c[-1] = 1.0
        A_eq = np.hstack([self.generators, np.zeros((self.dim, 1))])
        A_ub = np.vstack([np.hstack([np.eye(m), -np.ones((m, 1))]), np.hstack([-np.eye(m), -np.ones((m, 1))])])
        res = linprog(c, A_ub=A_ub, b_ub=np.zeros(2 * m), A_eq=A_eq, b_eq=x - self.center,
                      bounds=[(None, None)] * m + [(0, None)], method="highs")
        return bool(res.status == 0 and res.fun <= 1 + tol)

    def vertices_2d(self) -> np.ndarray:
        """Vertices (counter-clockwise) of a planar zonotope: ``2 m`` points for ``m`` generators."""
        if self.dim != 2:
            raise DimensionError(f"vertices_2d needs a planar zonotope; this one has dimension {self.dim}")
        G = self.reduced().generators
        if G.shape[1] == 0:
            return self.center.reshape(1, 2)
        G = G * np.where(G[1] < 0, -1.0, np.where((G[1] == 0) & (G[0] < 0), -1.0, 1.0))
        G = G[:, np.argsort(np.arctan2(G[1], G[0]))]
        start = self.center - G.sum(axis=1)
        edges = np.hstack([2 * G, -2 * G])
        return start + np.cumsum(edges, axis=1).T  # walk around the boundary (last = start)

    def max_norm(self, coordinates=None) -> tuple[float, bool]:
        """``max ||z||_2`` over the (centred) zonotope restricted to ``coordinates``.

        Exact when the zonotope splits into coordinate blocks of dimension at most two (each
        block's vertices are enumerated); otherwise the bounding-box upper bound is returned.

        Returns
        -------
        value : float
        exact : bool
            Whether ``value`` is exact (``False``: an upper bound).
        """
        idx = np.arange(self.dim) if coordinates is None else np.asarray(coordinates, dtype=int)
        G = self.generators[idx]
        c = self.center[idx]
        if np.any(c != 0):
            # general centre: fall back to the bound
            bb = np.maximum(np.abs(self.bounding_box().upper[idx]), np.abs(self.bounding_box().lower[idx]))
            return float(np.linalg.norm(bb)), False
        blocks = _coordinate_blocks(G)
        total = 0.0
        exact = True
        for block in blocks:
            Gb = G[np.ix_(block, np.flatnonzero(np.any(np.abs(G[block]) > 0, axis=0)))]
            if len(block) == 1:
                total += float(np.abs(Gb).sum()) ** 2
            elif len(block) == 2:
                v = Zonotope(np.zeros(2), Gb).vertices_2d()
                total += float(np.max(np.sum(v**2, axis=1)))
            else:
                exact = False
                total += float(np.sum(np.abs(Gb).sum(axis=1) ** 2))
        return float(np.sqrt(total)), exact

    def to_polytope(self) -> Polytope | None:
        """Exact H-representation when the zonotope is a parallelotope or splits into coordinate blocks of
        dimension <= 2.

        A planar block with ``m`` (reduced) generators has ``2 m`` edges with normals
        perpendicular to the generators; a 1-D block is an interval.  Returns ``None`` for other
        zonotopes (their facet count grows like ``m^(n-1)``).
        """
        Z = self.reduced()
        G = Z.generators
        if G.shape[0] == G.shape[1] and G.shape[0] > 2 and np.linalg.cond(G) < 1e10:
            # a parallelotope: its 2 n facets are the rows of G^-1
            H = np.linalg.inv(G)
            H /= np.linalg.norm(H, axis=1, keepdims=True)
            H = np.vstack([H, -H])
            return Polytope(H, Z.support(H))
        rows = []
        for block in _coordinate_blocks(G):
            if len(block) > 2:
                return None
            used = np.flatnonzero(np.any(np.abs(G[block]) > 0, axis=0))
            if len(block) == 1:
                normals = np.ones((1, 1))
            else:
                Gb = G[np.ix_(block, used)]
                normals = np.stack([-Gb[1], Gb[0]], axis=1)
                normals /= np.linalg.norm(normals, axis=1, keepdims=True)
                if normals.shape[0] == 0:
                    normals = np.eye(2)
            N = np.zeros((normals.shape[0], self.dim))
            N[:, block] = normals
            rows.append(N)
            rows.append(-N)
        H = np.vstack(rows)
        return Polytope(H, Z.support(H))

    def __repr__(self) -> str:
        return f"Zonotope(dim={self.dim}, generators={self.order})"


def _coordinate_blocks(G: np.ndarray) -> list[list[int]]:
    """Group coordinates that share a generator (connected components)."""
    n = G.shape[0]
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for col in (np.abs(G) > 0).T:
        rows = np.flatnonzero(col)
        for r in rows[1:]:
            parent[find(r)] = find(rows[0])
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return list(groups.values())


def minkowski_sum(a: ConvexSet, b: ConvexSet, normals=None) -> ConvexSet:
    """``a ⊕ b`` (see :meth:`Zonotope.minkowski_sum`, :meth:`Polytope.minkowski_sum`)."""
    if isinstance(a, Zonotope):
        return a.minkowski_sum(b, normals)
    if isinstance(a, Polytope):
        return a.minkowski_sum(b, normals)
    raise TypeError(f"cannot add a {type(a).__name__}")


def pontryagin_difference(a: Polytope, b: ConvexSet) -> Polytope:
    """``a ⊖ b`` for an H-polytope ``a`` (exact)."""
    if not isinstance(a, Polytope):
        raise TypeError("the Pontryagin difference is implemented for an H-polytope minuend;"
                        f" got {type(a).__name__}")
    return a.pontryagin_difference(b)


@dataclass(frozen=True, eq=False)
class HullSum(ConvexSet):
    """Minkowski sum of convex hulls ``scale * (conv V_1 ⊕ ... ⊕ conv V_s)``, kept exactly.

    This is the exact form of the invariant set ``Z`` of Raković et al. (2005) when the
    disturbance set is a general polytope with vertices ``V``: ``V_i = Phi^i V``.

    Parameters
    ----------
    points : sequence of (n, q_i) arrays
        The point sets ``V_i`` (one point per column).
    """

    points: tuple[np.ndarray, ...]

    def __post_init__(self) -> None:
        pts = tuple(as_matrix(p, f"points[{i}]") for i, p in enumerate(self.points))
        if not pts:
            raise ValidationError("HullSum needs at least one point set")
        n = pts[0].shape[0]
        for i, p in enumerate(pts):
            if p.shape[0] != n:
                raise DimensionError(f"points[{i}] has {p.shape[0]} rows; expected {n}")
        object.__setattr__(self, "points", pts)

    @property
    def dim(self) -> int:  # type: ignore[override]
        """Dimension of the space the set lives in."""
        return self.points[0].shape[0]

    def support(self, directions):
        d, single = _directions(directions, self.dim)
        out = np.zeros(d.shape[0])
        for p in self.points:
            out += (d @ p).max(axis=1)
        return out[0] if single else out

    def linear_map(self, M) -> HullSum:
        """The image of the set under ``x -> M x``."""
        M = as_matrix(M, "M", shape=(None, self.dim))
        return HullSum(tuple(M @ p for p in self.points))

    def scale(self, factor: float) -> HullSum:
        """The set scaled about the origin by ``factor``."""
        return HullSum(tuple(factor * p for p in self.points))

    def max_norm(self, coordinates=None) -> tuple[float, bool]:
        """Upper bound ``sum_i max_v ||v||`` of ``max ||z||_2`` (flagged as not exact)."""
        idx = np.arange(self.dim) if coordinates is None else np.asarray(coordinates, dtype=int)
        return float(sum(np.linalg.norm(p[idx], axis=0).max() for p in self.points)), False

    def __repr__(self) -> str:
        return f"HullSum(dim={self.dim}, terms={len(self.points)})"


def polytope_vertices(P: Polytope) -> np.ndarray:
    """Vertices (rows) of a bounded, full-dimensional H-polytope."""
    from scipy.spatial import HalfspaceIntersection

    if not np.all(np.isfinite(P.h)):
        raise ValidationError("vertex enumeration needs a bounded polytope (all offsets finite)")
    n = P.dim
    if n == 1:
        return np.array([[-P.support(np.array([-1.0]))], [P.support(np.array([1.0]))]])
    # Chebyshev centre as the interior point
    norms = np.linalg.norm(P.H, axis=1)
    res = linprog(np.r_[np.zeros(n), -1.0], A_ub=np.hstack([P.H, norms[:, None]]), b_ub=P.h,
                  bounds=[(None, None)] * n + [(0, None)], method="highs")
    if res.status != 0 or res.x[-1] <= 1e-12:
        raise ValidationError("the polytope has an empty interior; vertices cannot be enumerated")
    hs = HalfspaceIntersection(np.hstack([P.H, -P.h[:, None]]), res.x[:n])
    v = hs.intersections
    # merge duplicates produced by degenerate vertices
    return np.unique(np.round(v, 12), axis=0)
