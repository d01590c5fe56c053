"""The obstacle rows of every group in one compiled pass (numba, when installed; extra ``granmpc[fast]``).

Each sequential-convex iteration re-linearises every obstacle row (:mod:`granmpc.qp.obstacles`):
per row the supporting halfspace or first-order cut of its geometry at the linearisation point,
minus its margin (``h_{CZ}(n)`` of a robust segment, eq. (10); ``Phi^{-1}(p) sqrt(nᵀ Σ n)``
of a stochastic one, eq. (20)) and the back-off.  Row by row in NumPy this is a few
dozen small array operations per group, each costing more in the interpreter than in arithmetic;
:class:`FusedRows` packs the rows of all groups into flat tables once and computes them in one
loop.

Supported: :class:`~granmpc.constraints.EllipseObstacle` (tangent at the radial boundary point,
or the first-order cut of eq. (16), at its ray's fixed point near it) and
:class:`~granmpc.constraints.BoxObstacle`, with zonotope, chance or no margins.  Other geometries (and an
environment without numba, or with ``GRANMPC_KERNEL=numpy``) keep the per-group NumPy path, the same arithmetic
written with array operations (``tests/test_kernels.py`` checks the two against each other, the corner cases
included).
"""

from __future__ import annotations

import numpy as np

from .. import settings
from .._jit import compiled, kernel_choice, works
from ..constraints import BoxObstacle, EllipseObstacle
from ..tightening import ChanceMargin, RobustMargin
from .obstacles import _no_margin

__all__ = ["FusedRows"]

_ELLIPSE_TANGENT, _ELLIPSE_CUT, _BOX = 0, 1, 2
_NO_MARGIN, _ROBUST, _CHANCE = 0, 1, 2


class FusedRows:
    """The tables of every obstacle row, and the compiled pass that writes their coefficients and bounds.

    Built by :meth:`of` (``None`` when some group is not supported).  Row order is the groups' order,
    so the outputs line up with :attr:`HorizonQP._obstacle_values` / ``_obstacle_upper``.
    """

    def __init__(self, groups, kernel):
        d = groups[0].cols.shape[1]
        rows = sum(g.steps.size for g in groups)
        self.d, self.rows, self.kernel = d, rows, kernel
        self.kind = np.empty(rows, np.int64)
        self.steps = np.empty(rows)
        self.center, self.velocity = np.zeros((rows, d)), np.zeros((rows, d))
        self.a, self.b, self.fallback = np.ones((rows, d)), np.zeros((rows, d)), np.zeros((rows, d))
        self.margin = np.zeros(rows, np.int64)
        self.g0, self.g1 = np.zeros(rows, np.int64), np.zeros(rows, np.int64)
        self.cov, self.quantile = np.zeros((rows, d, d)), np.zeros(rows)
        gens, width, i = [], 0, 0
        for g in groups:
            r = slice(i, i + g.steps.size)
            self.steps[r] = g.steps
            geo = g.geometry
            if isinstance(geo, BoxObstacle):
                self.kind[r], self.a[r], self.b[r] = _BOX, geo.lower, geo.upper
            else:
                self.kind[r] = _ELLIPSE_CUT if g.first_order else _ELLIPSE_TANGENT
                self.center[r], self.velocity[r] = geo.center, geo.dt * geo.velocity
                self.a[r], self.fallback[r] = geo.semi_axes, geo.fallback_direction / geo.semi_axes
            m = g.margin
            if isinstance(m, RobustMargin):
                self.margin[r], self.g0[r], self.g1[r] = _ROBUST, width, width + m.generators.shape[1]
                gens.append(m.generators)
                width += m.generators.shape[1]
            elif isinstance(m, ChanceMargin):
                self.margin[r], self.cov[r], self.quantile[r] = _CHANCE, m.covariances, m.quantile
            i += g.steps.size
        self.fallback_norm2 = np.einsum("ij,ij->i", self.fallback, self.fallback)
        self.generators = np.ascontiguousarray(np.hstack(gens).T) if gens else np.zeros((0, d))  # one row per generator

    @classmethod
    def of(cls, groups) -> FusedRows | None:
        """The fused rows of ``groups``, or ``None`` (NumPy path) when the kernel is off or some group is not
        supported (another geometry, a margin without generators, mixed dimensions)."""
        if not groups or kernel_choice() != "numba":
            return None
        d = groups[0].cols.shape[1]
        for g in groups:
            if g.cols.shape[1] != d or not isinstance(g.geometry, (BoxObstacle, EllipseObstacle)):
                return None
            if isinstance(g.margin, RobustMargin) and g.margin.generators is None:
                return None
            if not isinstance(g.margin, (RobustMargin, ChanceMargin)) and g.margin is not _no_margin:
                return None
        out = cls(groups, compiled(_rows))
        rows = out.rows
        return out if works(out, np.zeros((rows, d)), 0, 0.0, np.empty(rows * d), np.empty(rows)) else None

    def __call__(self, points: np.ndarray, k: int, backoff: float, values: np.ndarray, upper: np.ndarray) -> None:
        """Write the rows linearised at ``points`` ((rows, d), the groups stacked) at absolute step ``k``."""
        self.kernel(points, float(k), float(backoff), float(settings.CUT_FIXED_POINT_BAND), self.kind, self.steps,
                    self.center, self.velocity, self.a, self.b, self.fallback, self.fallback_norm2, self.margin,
                    self.g0, self.g1, self.generators, self.cov, self.quantile, values, upper)


def _rows(P, k, backoff, band, kind, steps, center, velocity, a, b, fallback, fallback_norm2, margin, g0, g1, G,
          cov, quantile, values, upper):  # pragma: no cover - compiled by numba (the NumPy path: the groups' methods)
    rows, d = P.shape
    n, rel, q = np.empty(d), np.empty(d), np.empty(d)
    for i in range(rows):
        c, s, m, g2 = 0.0, 0.0, 0.0, 0.0
        if kind[i] == 2:  # box: through the closest box point; inside: the face of least penetration
            for j in range(d):
                q[j] = min(max(P[i, j], a[i, j]), b[i, j])
                s += (P[i, j] - q[j]) ** 2
            if np.sqrt(s) > 1e-9:
                for j in range(d):
                    n[j] = (q[j] - P[i, j]) / np.sqrt(s)
                    c += n[j] * q[j]
            else:
                face, best = 0, np.inf
                for f in range(2 * d):
                    pen = b[i, f] - P[i, f] if f < d else P[i, f - d] - a[i, f - d]
                    if pen < best:
                        face, best = f, pen
                n[:] = 0.0
                n[face % d] = -1.0 if face < d else 1.0
                c = -b[i, face] if face < d else a[i, face - d]
        else:
            for j in range(d):
                q[j] = center[i, j] + (k + steps[i]) * velocity[i, j]  # the centre at the row's step
                rel[j] = (P[i, j] - q[j]) / a[i, j]
                s += rel[j] ** 2
                g2 += (2.0 * rel[j] / a[i, j]) ** 2
            if kind[i] == 1 and np.sqrt(g2) > 1e-9:  # first-order cut of g = |rel|^2 - 1 (paper eq. (16))
                for j in range(d):
                    n[j] = -((2.0 * rel[j] / a[i, j]) / np.sqrt(g2))
                    c += n[j] * P[i, j]
                c += (s - 1.0) / np.sqrt(g2)
            else:  # tangent at the radial boundary point (the fallback direction at the centre)
                if np.sqrt(s) < 1e-9:  # (fallback direction / semi-axes and its squared norm, from set-up)
                    rel[:], s = fallback[i], fallback_norm2[i]
                r, gn2 = np.sqrt(s), 0.0
                for j in range(d):
                    rel[j] /= r  # on the unit circle
                    gn2 += (rel[j] / a[i, j]) ** 2
                for j in range(d):
                    n[j] = -((rel[j] / a[i, j]) / np.sqrt(gn2))
                    c += n[j] * (q[j] + rel[j] * a[i, j])
        for col in range(g0[i], g1[i]):  # robust rows: h_{CZ}(n) = sum |nᵀ C G| (empty range otherwise)
            t = 0.0
            for j in range(d):
                t += n[j] * G[col, j]
            m += abs(t)
        if margin[i] == 2:  # chance rows: Phi^{-1}(p) sqrt(nᵀ Σ n)
            for j in range(d):
                for l in range(d):
                    m += n[j] * cov[i, j, l] * n[l]
            m = quantile[i] * np.sqrt(max(m, 0.0))
        upper[i] = c - m - backoff
        if kind[i] == 1 and np.sqrt(g2) > 1e-9 and band > 0.0:  # near its ray's fixed point r*: the cut taken there
            r, mk = np.sqrt(s), (m + backoff) * np.sqrt(g2) / (2.0 * np.sqrt(s))  # M κ: κ = |u / a| = |grad g| / (2 r)
            r_star = mk + np.sqrt(mk * mk + 1.0)  # (EllipseObstacle.cuts_at_fixed_points; the same normal, closed form)
            upper[i] = c + (s + 1.0 - 2.0 * r_star * r) / np.sqrt(g2) if abs(r - r_star) <= band else upper[i]
        values[i * d:(i + 1) * d] = n
