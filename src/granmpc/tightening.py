"""The one source of every constraint margin: robust tubes and chance constraints (paper Section 3).

Every constraint the QP sees is a row ``n^T y <= c`` on a predicted nominal quantity ``y``; each
segment kind moves ``c`` by its own margin.

Robust (tube) segments, paper eq. (10): the row on the true quantity becomes
``n^T y_nom <= c - h_S(n)``, with ``S`` the set the error ``y - y_nom`` lives in:

* states: ``S = Z``;
* inputs (``u = u_nom - K e`` with granmpc's ``u = -K x + nu``): ``S = -K Z``;
* input rates (``e_k - e_{k-1} = (Phi - I) e_{k-1} + d``): ``S = -K (Phi - I) Z ⊕ -K D``;
* positions (obstacle halfspaces): ``S = C Z`` with ``C`` the position selection.

Stochastic segments, paper eq. (18) to eq. (20): ``Pr(n^T xi <= c) >= p`` with
``xi = z + e``, ``e ~ N(0, Sigma_k)`` becomes

    n^T z <= c - Phi^{-1}(p) sqrt(n^T Sigma_k n),

identical to the paper's ``sqrt(2 n^T Sigma n) erfinv(2p - 1)`` for a unit (or any) normal ``n``
of a *linear* constraint.  ``Sigma_k`` follows eq. (14).  For an obstacle, granmpc
applies this to the supporting halfspace at the linearisation point (the tangent's unit normal);
the paper's eq. (20) takes the gradient of the obstacle's own function ``g`` and its value — the
two agree for linear ``g`` and differ for the ellipse (see the README's choices).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import erfinv, ndtri

from ._validate import check_probability
from .constraints import LinearRows, Obstacle
from .errors import DisturbanceTooLargeError, StabilityError, ValidationError
from .invariant import RPIResult, minimal_rpi
from .sets import Box, ConvexSet, Polytope, Zonotope
from .settings import RPI_EPSILON, EnlargementCoordinates, TubeSet, choice

__all__ = ["quantile", "paper_quantile", "stochastic_margin", "ChanceMargin", "RobustMargin", "RobustTightening",
           "GrowingTightening", "GrowingMargin", "error_input_set", "error_rate_set", "check_fit", "initial_set_size",
           "fitted_tube"]


def quantile(p: float) -> float:
    """``Phi^{-1}(p)``, the standard normal quantile."""
    return float(ndtri(check_probability(p)))


def paper_quantile(p: float) -> float:
    """The paper's form ``sqrt(2) erfinv(2p - 1)`` (equal to :func:`quantile`)."""
    return float(np.sqrt(2.0) * erfinv(2.0 * check_probability(p) - 1.0))


def stochastic_margin(p: float, Sigma: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """``Phi^{-1}(p) sqrt(n^T Sigma n)`` for each normal (rows) — or per step when ``Sigma`` is (k, d, d)."""
    n = np.atleast_2d(normals)
    S = np.asarray(Sigma, dtype=float)
    return ChanceMargin(quantile(p), S if S.ndim == 3 else np.broadcast_to(S, (n.shape[0], *S.shape)))(n)


@dataclass(frozen=True)
class ChanceMargin:
    """Chance-constraint margins of one stochastic segment (paper eq. (20)).

    Parameters
    ----------
    quantile : float
        ``Phi^{-1}(p)`` of the segment's risk ``p``.
    covariances : (k, d, d) ndarray
        Error covariance of the constrained quantity at each of the segment's steps.
    """

    quantile: float
    covariances: np.ndarray

    def __call__(self, normals: np.ndarray) -> np.ndarray:
        """Margin of one row per step: ``normals`` (k, d) -> (k,)."""
        var = np.einsum("ij,ijk,ik->i", normals, self.covariances, normals)
        return self.quantile * np.sqrt(np.maximum(var, 0.0))

    def grid(self, normals: np.ndarray) -> np.ndarray:
        """Margins of fixed rows at every step: ``normals`` (r, d) -> (k, r)."""
        var = np.einsum("rj,kjl,rl->kr", normals, self.covariances, normals)
        return self.quantile * np.sqrt(np.maximum(var, 0.0))


class RobustMargin:
    """``h_{M Z}(n)``, the robust margin of rows on ``M y`` (paper eq. (10)).

    For a zonotope ``Z`` (generators ``G``) it is ``sum |n^T M G|``, evaluated with one product.
    """

    def __init__(self, Z: ConvexSet, M: np.ndarray):
        self.M = np.asarray(M, dtype=float)
        self.generators = self.M @ Z.generators if isinstance(Z, Zonotope) else None
        self.Z = Z
        self.dim = self.M.shape[0]

    def __call__(self, normals: np.ndarray) -> np.ndarray:
        """Margin per row: ``normals`` (k, d) -> (k,)."""
        if self.generators is not None:
            return np.abs(normals @ self.generators).sum(axis=1)
        return np.atleast_1d(self.Z.support(np.atleast_2d(normals) @ self.M))

    def support(self, directions):
        """The support function of ``M Z`` (so a margin can stand where a set is expected)."""
        d = np.asarray(directions, dtype=float)
        return self.Z.support(d @ self.M)


def error_input_set(Z: ConvexSet, K: np.ndarray):
    """Set of the input error ``u - u_nom = -K e``, ``e in Z``."""
    return Z.linear_map(-K) if isinstance(Z, Zonotope) else RobustMargin(Z, -K)


def error_rate_set(Z: ConvexSet, D: ConvexSet, Phi: np.ndarray, K: np.ndarray):
    """Set of the input-rate error ``-K (Phi - I) e - K d`` (``e in Z``, ``d in D``)."""
    M = -K @ (Phi - np.eye(Phi.shape[0]))
    if not isinstance(Z, Zonotope):
        return _SumSet(RobustMargin(Z, M), D, -K)
    a = Z.linear_map(M)
    if isinstance(D, Zonotope):
        return a.minkowski_sum(D.linear_map(-K))
    if isinstance(D, Box):
        return a.minkowski_sum(D.as_zonotope().linear_map(-K)) if np.any(D.upper > D.lower) else a
    return _SumSet(a, D, -K)


class _SumSet(ConvexSet):
    """``A ⊕ M D`` through support functions only."""

    def __init__(self, A: ConvexSet, D: ConvexSet, M: np.ndarray):
        self.A, self.D, self.M = A, D, M
        self.dim = A.dim

    def support(self, directions):
        d = np.atleast_2d(directions)
        out = self.A.support(d) + self.D.support(d @ self.M)
        return out[0] if np.ndim(directions) == 1 else out


#: what the automatic choice adds where it falls back to a large exact Z
GROWING_OFFER = ("; tube_set = \"growing\" needs no tube set in the QP (the nominal start at the measured state, each"
                 " step tightened by its reachable error set)")

#: tube sets computed in this process, by (Phi, disturbance, epsilon, form) (:meth:`RobustTightening.compute`)
_TUBES: dict = {}


def _exact_key(obj):
    """A key that tells apart any two different sets: their type and every attribute, arrays by their bytes."""
    items = vars(obj).items() if hasattr(obj, "__dict__") else ()
    return (type(obj).__qualname__, tuple(
        (k, (v.dtype.str, v.shape, v.tobytes()) if isinstance(v, np.ndarray) else
         _exact_key(v) if hasattr(v, "__dict__") else repr(v)) for k, v in sorted(items)))


@dataclass(frozen=True)
class RobustTightening:
    """What a robust segment is tightened with: the tube set ``Z`` (and how it was obtained).

    By default the nominal constraints are computed from ``Z`` (paper Section 3.1:
    ``X ⊖ Z``, ``U ⊖ K Z`` and the obstacle halfspaces moved by ``h_{CZ}``).  Published or
    hand-made tightened constraints can be given instead; ``Z`` is then still the set of the
    initial constraint ``x_0 - x_nom_0 ∈ Z`` and of the tube feedback, and the given values
    replace the computed ones unchanged (no further tightening).

    Parameters
    ----------
    Z : ConvexSet
        Tube set (robust positively invariant for ``Phi`` and the disturbance).
    rpi : RPIResult, optional
        How ``Z`` was computed.
    state_set, input_set, rate_set : Box or Polytope, optional
        Tightened nominal state set, nominal input set (on ``u_nom = -K x_nom + nu``) and input-rate set.
    obstacles : dict {obstacle name: Obstacle}, optional
        Geometry the nominal positions must avoid, used without further margin (e.g. the
        paper's enlarged ellipse ``a = b = 2.10`` and box).  Obstacles not named keep the
        computed margin.
    reduced : ReducedRPI, optional
        Set when ``Z`` is the certified reduced tube set (:meth:`compute` with ``tube_set="reduced"``);
        ``rpi`` is then the exact set's computation it was compared with.
    """

    Z: ConvexSet
    rpi: RPIResult | None = None
    state_set: ConvexSet | None = None
    input_set: ConvexSet | None = None
    rate_set: ConvexSet | None = None
    obstacles: dict | None = None
    reduced: object | None = None  #: the :class:`~granmpc.reduced.ReducedRPI` when ``Z`` is the reduced set
    choice: str = ""  #: with ``tube_set="auto"``: which set was chosen and why (one sentence)
    growing: bool = False  #: :class:`GrowingTightening`: no tube set in the QP, per-step tightening

    @classmethod
    def compute(cls, model, epsilon: float = RPI_EPSILON, tube_set: TubeSet | str = TubeSet.EXACT) -> RobustTightening:
        """``Z`` from the model's ``Phi`` and disturbance set.

        ``tube_set="exact"``: :func:`~granmpc.invariant.minimal_rpi`; ``"reduced"``: the certified invariant
        ``Z'`` of :func:`~granmpc.reduced.reduced_rpi` (``rpi`` then holds the exact set's computation,
        ``reduced`` that of ``Z'``); ``"auto"``: the exact ``Z`` where the initial constraint ``x0 - x_nom_0 ∈ Z``
        takes at most :data:`~granmpc.settings.AUTO_TUBE_ROWS` facets (an H-representation) or
        :data:`~granmpc.settings.AUTO_TUBE_GENERATORS` lifting variables, else ``Z'`` where one certifies, else the
        exact ``Z``; :attr:`choice` says which and why.
        """
        form = choice(TubeSet, tube_set, "tube_set")
        if form is TubeSet.GROWING:
            raise ValidationError("tube_set 'growing' depends on the segment's length: the controller builds it"
                                  " (GrowingTightening.of(model, steps))")
        D = model.disturbance
        key = (model.Phi.tobytes(), model.Phi.shape, _exact_key(D), float(epsilon), str(form))
        hit = _TUBES.get(key)
        if hit is None:  # a pure function of Phi, D and epsilon: computed once per process (sweeps, benches)
            if len(_TUBES) >= 32:
                _TUBES.clear()
            hit = _TUBES[key] = cls._computed(model, epsilon, form)
        return hit

    @classmethod
    def _computed(cls, model, epsilon: float, form: TubeSet) -> RobustTightening:
        res = minimal_rpi(model.Phi, model.disturbance, epsilon)
        if form is TubeSet.EXACT:
            return cls(res.Z, res)
        if form is TubeSet.AUTO:
            return cls._auto(model, res)
        from .reduced import reduced_rpi

        exact = res.Z if isinstance(res.Z, Zonotope) else None
        red = reduced_rpi(model.Phi, model.disturbance, terms=None if exact is not None else 0, exact=exact)
        return cls(red.Z, res, reduced=red)

    @classmethod
    def _auto(cls, model, res) -> RobustTightening:
        """:attr:`TubeSet.AUTO`: the exact ``Z`` if the QP enforces it cheaply, else a certified ``Z'``."""
        from .reduced import reduced_rpi
        from .settings import AUTO_TUBE_GENERATORS, AUTO_TUBE_ROWS

        size = initial_set_size(res.Z)
        if size[1] <= (AUTO_TUBE_ROWS if size[0] == "facets" else AUTO_TUBE_GENERATORS):
            return cls(res.Z, res, choice=f"exact Z ({size[1]} {_what(size[0])}): small enough for the QP")
        if not isinstance(res.Z, Zonotope) or not isinstance(model.disturbance, Box):
            return cls(res.Z, res, choice=f"exact Z ({size[1]} {_what(size[0])}): no reduced set for a"
                                          f" {type(model.disturbance).__name__} disturbance{GROWING_OFFER}")
        try:
            red = reduced_rpi(model.Phi, model.disturbance, terms=None, exact=res.Z)
        except (ValidationError, StabilityError) as exc:
            return cls(res.Z, res, choice=f"exact Z ({size[1]} {_what(size[0])}, a large QP): no smaller certified"
                                          f" set ({exc}){GROWING_OFFER}")
        small = initial_set_size(red.Z)
        return cls(red.Z, res, reduced=red,
                   choice=f"reduced Z' ({small[1]} {_what(small[0])}, supports at most"
                          f" {red.support_ratio[1]:.2f} times the exact set's) instead of the exact Z ({size[1]}"
                          f" {_what(size[0])})")

    def state_rows(self, rows: LinearRows) -> tuple[LinearRows, np.ndarray, np.ndarray]:
        """Rows and bounds of ``X_bar = X ⊖ Z`` (or the given tightened state set)."""
        if self.state_set is not None:
            R = LinearRows.from_set(self.state_set, rows.N.shape[1])
            return R, R.lower, R.upper
        return (rows, *rows.tightened(self.Z))

    def input_rows(self, rows: LinearRows, K: np.ndarray) -> tuple[LinearRows, np.ndarray, np.ndarray]:
        """Rows and bounds of ``U_bar = U ⊖ (-K Z)`` on ``u_nom`` (or the given tightened input set)."""
        if self.input_set is not None:
            R = LinearRows.from_set(self.input_set, rows.N.shape[1])
            return R, R.lower, R.upper
        return (rows, *rows.tightened(error_input_set(self.Z, K)))

    def rate_rows(self, rows: LinearRows, model) -> tuple[LinearRows, np.ndarray, np.ndarray]:
        """Rows and bounds of the input-rate set tightened by the rate error set (or the given one)."""
        if self.rate_set is not None:
            R = LinearRows.from_set(self.rate_set, rows.N.shape[1])
            return R, R.lower, R.upper
        if not rows.count:
            return rows, rows.lower, rows.upper
        return (rows, *rows.tightened(error_rate_set(self.Z, model.disturbance, model.Phi, model.gain)))

    def fitted_rows(self, X: LinearRows, U: LinearRows, rate: LinearRows, model, segment: int = 0) -> tuple:
        """``(X, x_lo, x_hi, U, u_lo, u_hi, rate, r_lo, r_hi)``: :meth:`state_rows`, :meth:`input_rows` and
        :meth:`rate_rows` of a robust segment, each checked by :func:`check_fit` (raises
        :class:`~granmpc.errors.DisturbanceTooLargeError` where a tightened set is empty; a given rate set is not
        checked; per-step bounds, :class:`GrowingTightening`'s, are checked at every step)."""
        X, xlo, xhi = self.state_rows(X)
        U, ulo, uhi = self.input_rows(U, model.gain)
        rate, rlo, rhi = self.rate_rows(rate, model)
        checked = [("state", X, xlo, xhi), ("input", U, ulo, uhi)]
        if rate.count and self.rate_set is None:
            checked.append(("input rate", rate, rlo, rhi))
        for what, rows, lo, hi in checked:
            for a, b in zip(np.atleast_2d(lo), np.atleast_2d(hi)):
                check_fit(rows, a, b, what, model.name, segment)
        return X, xlo, xhi, U, ulo, uhi, rate, rlo, rhi

    def position_margin(self, C: np.ndarray) -> RobustMargin:
        """Margin ``h_{CZ}(n)`` of a halfspace ``n^T C x_nom <= c`` on positions ``C x``."""
        return RobustMargin(self.Z, C)

    def given_obstacle(self, obstacle: Obstacle) -> Obstacle | None:
        """The tightened geometry given for ``obstacle`` (by name), checked, or ``None``."""
        given = (self.obstacles or {}).get(obstacle.name)
        if given is not None and tuple(given.coordinates) != tuple(obstacle.coordinates):
            raise ValidationError(f"tightening.obstacles[{obstacle.name!r}] lives in {given.coordinates};"
                                  f" the obstacle in {obstacle.coordinates}")
        return given

    def enlarged_obstacle(self, obstacle: Obstacle, index: np.ndarray,
                          coordinates: EnlargementCoordinates) -> Obstacle:
        """The paper's simplified robust obstacle (Section 4.1): enlarged by ``max ||z||`` over ``Z``.

        ``coordinates`` says whether the norm is taken over the full state (what reproduces the
        published 2.10) or over the obstacle's position coordinates ``index``; boxes grow by ``h_Z``
        along each axis.
        """
        radius, _ = self.Z.max_norm(None if coordinates is EnlargementCoordinates.STATE else index)
        per_axis = self.Z.support(np.eye(self.Z.dim)[index])
        return obstacle.enlarged(per_axis, radius)


@dataclass(frozen=True)
class GrowingTightening(RobustTightening):
    """The first robust segment without a tube set in the QP (``tube_set="growing"``).

    The nominal plan starts at the measured state, ``x̄_0 = x_0``, and the tube feedback ``u = ū - K (x - x̄)``
    keeps the error ``e_i = x_i - x̄_i`` of the plan's step ``i`` in the reachable set
    ``F_i = D ⊕ Φ D ⊕ … ⊕ Φ^{i-1} D`` (``F_0 = {0}``: ``e_{i+1} = Φ e_i + d_i``).  Step ``i`` is tightened by ``F_i``
    instead of ``Z``: ``X ⊖ F_i``, ``U ⊖ K F_i``, the rate between steps ``i`` and ``i + 1`` by
    ``-K (Φ - I) F_i ⊕ -K D``, the robust obstacle rows by ``h_{C F_i}`` (constraint tightening, Chisci, Rossiter
    and Zappa 2001).  The true state then keeps every robust row of the plan at every one of its steps, as with
    ``Z`` (docs/guarantees.md); the QP has no initial-set rows and no lifting variables, and the early steps are
    tightened less (``F_i ⊆ F_∞ ⊆ Z``), the later ones up to ``F_{N_s}``.  :attr:`Z` is ``F_{N_s}``, the largest of
    the segment's error sets (for reports); :attr:`sets` holds ``F_0 … F_{N_s + 1}``.
    """

    sets: tuple = ()  #: ``F_0, F_1, …, F_{N_s + 1}`` (zonotopes)
    growing: bool = True

    @classmethod
    def of(cls, model, steps: int) -> GrowingTightening:
        """The error sets of a robust segment of ``steps`` steps on ``model`` (a box or zonotope disturbance)."""
        D = model.disturbance
        if isinstance(D, Box):
            D = D.as_zonotope()
        if not isinstance(D, Zonotope):
            raise ValidationError(f"tube_set 'growing' needs a box or zonotope disturbance; model {model.name!r} has"
                                  f" a {type(D).__name__}")
        sets, F, P = [], Zonotope(np.zeros(model.nx), np.zeros((model.nx, 0))), np.eye(model.nx)
        for _ in range(int(steps) + 2):
            sets.append(F)
            F = F.minkowski_sum(D.linear_map(P))
            P = model.Phi @ P
        last = sets[int(steps)]
        return cls(last, sets=tuple(sets),
                   choice=f"growing: no tube set in the QP (the nominal start at the measured state; step i tightened"
                          f" by its reachable error set F_i; F_{int(steps)} has {last.order} generators, none of them"
                          f" a QP variable)")

    def state_rows(self, rows: LinearRows) -> tuple[LinearRows, np.ndarray, np.ndarray]:
        """Rows and per-step bounds ``(N_s + 1, rows)`` of ``X ⊖ F_i``."""
        lo, hi = zip(*(rows.tightened(F) for F in self.sets[:-1]))
        return rows, np.array(lo), np.array(hi)

    def input_rows(self, rows: LinearRows, K: np.ndarray) -> tuple[LinearRows, np.ndarray, np.ndarray]:
        """Rows and per-step bounds ``(N_s, rows)`` of ``U ⊖ (-K F_i)`` on ``ū_i``."""
        lo, hi = zip(*(rows.tightened(error_input_set(F, K)) for F in self.sets[:-2]))
        return rows, np.array(lo), np.array(hi)

    def rate_rows(self, rows: LinearRows, model) -> tuple[LinearRows, np.ndarray, np.ndarray]:
        """Rows and per-step bounds ``(N_s - 1, rows)`` of the rate ``ū_{i+1} - ū_i`` tightened by its error set."""
        pairs = self.sets[:-3]
        if not rows.count or not pairs:
            return rows, np.tile(rows.lower, (len(pairs), 1)), np.tile(rows.upper, (len(pairs), 1))
        lo, hi = zip(*(rows.tightened(error_rate_set(F, model.disturbance, model.Phi, model.gain)) for F in pairs))
        return rows, np.array(lo), np.array(hi)

    def position_margin(self, C: np.ndarray, steps: np.ndarray | None = None) -> GrowingMargin:
        """Margins ``h_{C F_i}(n)`` of the rows at the segment's steps ``steps``."""
        if steps is None:
            raise ValidationError("the growing tightening's margin depends on the step: give the rows' steps")
        return GrowingMargin([np.asarray(C, dtype=float) @ self.sets[int(i)].generators for i in steps])

    def enlarged_obstacle(self, obstacle: Obstacle, index: np.ndarray, coordinates) -> Obstacle:
        raise ValidationError("tube_set 'growing' tightens obstacles by their support margin only: robust_obstacles"
                              " must be 'support'")


class GrowingMargin:
    """``h_{C F_i}(n)`` per row, each row at its own step (:class:`GrowingTightening`): ``sum |nᵀ C G_i|``."""

    def __init__(self, generators: list[np.ndarray]):
        width = max((g.shape[1] for g in generators), default=0)
        d = generators[0].shape[0] if generators else 0
        self.generators = np.zeros((len(generators), d, width))  # (rows, d, generators), zero-padded
        for r, g in enumerate(generators):
            self.generators[r, :, : g.shape[1]] = g

    def __call__(self, normals: np.ndarray) -> np.ndarray:
        """Margin per row: ``normals`` (rows, d) -> (rows,), row ``r`` at its own step."""
        return np.abs(np.einsum("rd,rdg->rg", np.atleast_2d(normals), self.generators)).sum(axis=1)


def check_fit(rows: LinearRows, lo: np.ndarray, hi: np.ndarray, what: str, model: str, j: int) -> None:
    """Paper Section 3.1: ``Z ⊂ int(X)`` and ``K Z ⊂ int(U)``; otherwise no nominal trajectory exists.

    Checked as "the tightened set has a non-empty interior" (``Z`` fits in the interior of ``X``
    up to a translation), which equals the paper's condition when ``X`` is centred on the origin.
    """
    bad = lo >= hi
    if bad.any():
        i = int(np.argmax(bad))
        width = rows.upper[i] - rows.lower[i]
        raise DisturbanceTooLargeError(
            f"disturbance too large for the constraints: in segment {j} (model '{model}') the {what} row"
            f" {rows.N[i].tolist()} with bounds [{rows.lower[i]}, {rows.upper[i]}] (width {width:.4g}) is"
            f" tightened to the empty interval [{lo[i]:.4g}, {hi[i]:.4g}]; the tube set does not fit in the"
            f" interior of the {what} set (paper: Z ⊂ int(X), K Z ⊂ int(U))")
    if rows.count and not _has_interior(rows.N, lo, hi):
        raise DisturbanceTooLargeError(
            f"disturbance too large for the constraints: in segment {j} (model '{model}') the tightened {what}"
            " set has an empty interior; the tube set does not fit in the interior of the"
            f" {what} set (paper: Z ⊂ int(X), K Z ⊂ int(U))")


#: answers of :func:`_has_interior` by its exact arguments (a campaign asks the same few questions per run)
_INTERIOR: dict = {}


def _has_interior(N: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Whether ``{y : lo <= N y <= hi}`` has a ball of positive radius inside (Chebyshev LP; remembered)."""
    key = (N.shape, N.tobytes(), np.asarray(lo, float).tobytes(), np.asarray(hi, float).tobytes())
    if key not in _INTERIOR:
        if len(_INTERIOR) >= 256:
            _INTERIOR.clear()
        _INTERIOR[key] = _chebyshev_interior(N, lo, hi)
    return _INTERIOR[key]


def _chebyshev_interior(N: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    nonzero = N != 0
    if np.all(nonzero.sum(axis=1) == 1):  # every row bounds one coordinate: an interval per coordinate, no LP
        col = np.argmax(nonzero, axis=1)
        a = N[np.arange(N.shape[0]), col]
        with np.errstate(invalid="ignore"):
            low, high = np.where(a > 0, lo / a, hi / a), np.where(a > 0, hi / a, lo / a)
        lower, upper = np.full(N.shape[1], -np.inf), np.full(N.shape[1], np.inf)
        np.maximum.at(lower, col, low)
        np.minimum.at(upper, col, high)
        return bool(np.all(lower < upper))
    from scipy.optimize import linprog

    norms = np.linalg.norm(N, axis=1)
    up, dn = np.isfinite(hi), np.isfinite(lo)
    A = np.vstack([np.hstack([N[up], norms[up, None]]), np.hstack([-N[dn], norms[dn, None]])])
    b = np.concatenate([hi[up], -lo[dn]])
    n = N.shape[1]
    res = linprog(np.r_[np.zeros(n), -1.0], A_ub=A, b_ub=b, bounds=[(None, None)] * n + [(0, 1.0)],
                  method="highs")
    return bool(res.status == 0 and -res.fun > 1e-12)


def initial_set_size(Z) -> tuple[str, int]:
    """How the QP enforces ``x0 - x_nom_0 ∈ Z`` and its size: ``("facets", count)`` with an exact H-representation
    (:meth:`~granmpc.sets.Zonotope.to_polytope`), else ``("generators", lifting variables)``."""
    P = Z.to_polytope() if isinstance(Z, Zonotope) else Z if isinstance(Z, Polytope) else None
    if P is not None:
        return "facets", int(np.isfinite(P.h).sum())
    if isinstance(Z, Zonotope):
        return "generators", int(Z.order)
    return "generators", int(sum(p.shape[1] for p in getattr(Z, "points", ())))


def _what(kind: str) -> str:
    return "facets" if kind == "facets" else "lifting variables"


def fitted_tube(tt: RobustTightening, model, state_set=None, input_set=None, input_rate=None,
                segment: int = 0) -> RobustTightening:
    """``tt``, or the exact ``Z`` where ``tube_set="auto"`` chose a reduced ``Z'`` that does not fit in the segment's
    constraints (its tightened state, input or rate set empty, paper: ``Z ⊂ int(X)``, ``K Z ⊂ int(U)``), with
    :attr:`RobustTightening.choice` saying so.  The controller (``HorizonQP``) and the scenario's reports
    (``Scenario.tube``: ``granmpc validate``, ``granmpc sets``) both ask here, so they see the same set."""
    if tt.reduced is None or not tt.choice or tt.rpi is None:
        return tt  # not an automatic choice of the reduced set
    try:
        tt.fitted_rows(LinearRows.from_set(state_set, model.nx), LinearRows.from_set(input_set, model.nu),
                       LinearRows.from_set(input_rate, model.nu), model, segment)
    except DisturbanceTooLargeError as exc:
        return RobustTightening(tt.rpi.Z, tt.rpi, choice=f"exact Z: the reduced Z' does not fit in the constraints"
                                                         f" ({exc}){GROWING_OFFER}")
    return tt
