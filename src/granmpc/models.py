"""Linear prediction models and the projection between them (paper Section 2).

Sign convention (used everywhere in granmpc)
--------------------------------------------
Feedback gains stabilise with ``u = -K x``: the closed-loop matrix is ``Phi = A - B K`` and the
tube / stochastic input decompositions of the paper read

    u_k = -K x_k + nu_k          (paper: u_k = K x_k + nu_k, with Phi = A + B K)
    v_k = -K_c xi_k + c_k

so the paper's printed gains (``K = [[3.77, 4.67, 0, 0], [0, 0, 3.77, 4.67]]``,
``K_c = diag(2.32, 4.14)``) are used as printed: with the paper's own ``Phi = A + B K`` they would
be destabilising for the robot, which shows the printed values assume ``u = -K x``.

* :class:`LinearModel` — the detailed model, paper eq. (1a):
  ``x+ = A x + B u + d``, ``d in D`` (bounded, compact, convex, contains the origin).
* :class:`GaussianModel` — the coarse model, paper eq. (1b):
  ``xi+ = A xi + B v + G w``, ``w ~ N(0, Sigma_w)``.
* :class:`Projection` — paper Assumption 1: ``(xi, v) = Proj(x, u)``, linear.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from ._validate import as_matrix
from .errors import DimensionError, StabilityError, ValidationError
from .sets import Box, ConvexSet, Polytope, Zonotope

__all__ = ["LinearModel", "GaussianModel", "Projection", "lqr_gain", "spectral_radius", "derived_noise_cov",
           "zero_order_hold", "sampled_disturbance", "sampled_noise_cov", "statespace_matrices"]


def spectral_radius(M: np.ndarray) -> float:
    """Largest eigenvalue modulus of a square matrix."""
    return float(np.max(np.abs(np.linalg.eigvals(M)))) if M.size else 0.0


def lqr_gain(A, B, Q, R) -> np.ndarray:
    """Infinite-horizon discrete LQR gain ``K`` for ``u = -K x`` (granmpc's sign convention)."""
    A = as_matrix(A, "A")
    B = as_matrix(B, "B", shape=(A.shape[0], None))
    Q = as_matrix(Q, "Q", shape=A.shape)
    R = as_matrix(R, "R", shape=(B.shape[1], B.shape[1]))
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def zero_order_hold(A, B, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact discretisation of ``ẋ = A x + B u`` with the input held over each sample of ``dt``:
    ``(e^{A dt}, ∫_0^dt e^{A τ} dτ B)``, from one matrix exponential of ``[[A, B], [0, 0]] dt``."""
    A = as_matrix(A, "A")
    B = as_matrix(B, "B", shape=(A.shape[0], None))
    dt = _positive(dt, "dt")
    n, m = B.shape
    E = scipy.linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * dt)
    return E[:n, :n], E[:n, n:]


def sampled_disturbance(A, half_widths, dt: float) -> Box:
    """A box containing every sampled disturbance ``d = ∫_0^dt e^{A τ} w(t - τ) dτ`` of ``ẋ = A x + … + w``,
    ``|w(t)| <= half_widths`` (elementwise, any measurable ``w``): half-widths ``∫_0^dt e^{|A| τ} dτ · half_widths``,
    an over-approximation (``|e^{A τ}| <= e^{|A| τ}`` entry by entry; exact for ``A >= 0`` entrywise, e.g. a chain of
    integrators), from one matrix exponential."""
    A = as_matrix(A, "A")
    w = np.asarray(half_widths, dtype=float).ravel()
    if w.shape != (A.shape[0],) or not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValidationError(f"disturbance half_widths must be {A.shape[0]} non-negative numbers; got {w.tolist()}")
    n = A.shape[0]
    E = scipy.linalg.expm(np.block([[np.abs(A), np.eye(n)], [np.zeros((n, 2 * n))]]) * _positive(dt, "dt"))
    return Box.symmetric(E[:n, n:] @ w)


def sampled_noise_cov(A, G, spectral_density, dt: float) -> np.ndarray:
    """The covariance ``∫_0^dt e^{A τ} G S Gᵀ e^{Aᵀ τ} dτ`` of the sampled noise of ``ẋ = A x + … + G w`` with white
    noise ``w`` of spectral density ``S`` (Van Loan 1978: one matrix exponential)."""
    A = as_matrix(A, "A")
    n = A.shape[0]
    G = np.eye(n) if G is None else as_matrix(G, "G", shape=(n, None))
    S = as_matrix(spectral_density, "noise spectral density", shape=(G.shape[1], G.shape[1]))
    M = np.block([[-A, G @ S @ G.T], [np.zeros((n, n)), A.T]]) * _positive(dt, "dt")
    E = scipy.linalg.expm(M)
    Phi = E[n:, n:].T
    cov = Phi @ E[:n, n:]
    return 0.5 * (cov + cov.T)


def statespace_matrices(system, dt: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of a ``control.StateSpace`` (python-control, the extra ``control``) as a discrete-time model: a
    discrete system's own matrices (its ``dt`` must then equal ``dt`` where both are given), a continuous one's
    zero-order-hold discretisation over ``dt`` (:func:`zero_order_hold`; ``dt`` required).  ``C`` and ``D`` are not
    used: granmpc's models are in their states."""
    if not all(hasattr(system, k) for k in ("A", "B", "dt")):
        raise ValidationError(f"expected a control.StateSpace (with A, B and dt); got {type(system).__name__}")
    A, B, sdt = np.asarray(system.A, dtype=float), np.asarray(system.B, dtype=float), system.dt
    if sdt in (0, None) or sdt is False:  # continuous time (python-control: dt = 0)
        if dt is None:
            raise ValidationError("a continuous-time StateSpace needs dt (the sampling time) to be discretised")
        return zero_order_hold(A, B, dt)
    if dt is not None and sdt is not True and not np.isclose(float(sdt), float(dt)):
        raise ValidationError(f"the StateSpace is sampled at dt = {sdt}; got dt = {dt}")
    return A, B


def _positive(v, name: str) -> float:
    if isinstance(v, bool) or not np.isscalar(v) or not np.isfinite(v) or not v > 0:
        raise ValidationError(f"{name} must be a positive number; got {v!r}")
    return float(v)


def _gain_of(gain, A, B, kwargs: dict):
    """A gain matrix as given, or ``"lqr"``: :func:`lqr_gain` of ``Q``, ``R`` taken from ``kwargs``."""
    if isinstance(gain, str):
        if gain != "lqr":
            raise ValidationError(f"gain must be a matrix or \"lqr\"; got {gain!r}")
        missing = [k for k in ("Q", "R") if k not in kwargs]
        if missing:
            raise ValidationError(f"gain = \"lqr\" needs the weights {missing} (Q=..., R=...)")
        return lqr_gain(A, B, kwargs.pop("Q"), kwargs.pop("R"))
    return gain


def _names(names: Sequence[str] | None, n: int, prefix: str, arg: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{prefix}{i}" for i in range(n))
    out = tuple(str(s) for s in names)
    if len(out) != n:
        raise DimensionError(f"{arg} has the wrong length: expected {n} names, got {len(out)} ({list(out)})")
    if len(set(out)) != n:
        raise ValidationError(f"{arg} must be unique; got {list(out)}")
    return out


def _contains_origin(D: ConvexSet) -> bool:
    if isinstance(D, Box):
        return bool(np.all(D.lower <= 0) and np.all(D.upper >= 0))
    if isinstance(D, Polytope):
        return bool(np.all(D.h >= -1e-12))
    if isinstance(D, Zonotope):
        return D.contains(np.zeros(D.dim))
    raise ValidationError(f"disturbance must be a Box, Polytope or Zonotope; got {type(D).__name__}")


@dataclass(frozen=True, eq=False)
class _Model:
    A: np.ndarray
    B: np.ndarray
    gain: np.ndarray | None = None
    state_names: Sequence[str] | None = None
    input_names: Sequence[str] | None = None
    name: str = "model"

    def _check_common(self) -> None:
        A = as_matrix(self.A, "A")
        if A.shape[0] != A.shape[1]:
            raise DimensionError(f"A must be square; got shape {A.shape}")
        n = A.shape[0]
        if self.state_names is not None and len(tuple(self.state_names)) != n:
            raise DimensionError(f"state_names has the wrong length: expected {n} (A is {n} x {n}), got"
                                 f" {len(tuple(self.state_names))}")
        B = as_matrix(self.B, "B", shape=(n, None))
        m = B.shape[1]
        K = np.zeros((m, n)) if self.gain is None else as_matrix(self.gain, "gain", shape=(m, n))
        Phi = A - B @ K
        rho = spectral_radius(Phi)
        if self.gain is not None and np.any(K) and rho >= 1:  # (a zero gain is no feedback, as no gain)
            raise StabilityError(f"gain does not stabilise model '{self.name}': spectral radius of"
                                 f" Phi = A - B K is {rho:.6g}, expected < 1 (granmpc uses u = -K x;"
                                 " a gain written for u = +K x must be negated)")
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "gain", K)
        object.__setattr__(self, "state_names", _names(self.state_names, n, "x", "state_names"))
        object.__setattr__(self, "input_names", _names(self.input_names, m, "u", "input_names"))

    @property
    def nx(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    @property
    def Phi(self) -> np.ndarray:
        """Closed-loop matrix ``A - B K`` (paper: ``A + B K``, see the module's sign convention)."""
        return self.A - self.B @ self.gain

    def state_index(self, names: Sequence[str], arg: str = "names") -> np.ndarray:
        """Indices of the named states (clear error for an unknown name)."""
        return _index(self.state_names, names, f"{arg} (states of model '{self.name}')")

    def input_index(self, names: Sequence[str], arg: str = "names") -> np.ndarray:
        """Indices of the named inputs."""
        return _index(self.input_names, names, f"{arg} (inputs of model '{self.name}')")


def _index(have: Sequence[str], want: Sequence[str], arg: str) -> np.ndarray:
    out = []
    for w in want:
        if w not in have:
            raise ValidationError(f"{arg}: unknown name '{w}'; expected one of {list(have)}")
        out.append(have.index(w))
    return np.array(out, dtype=int)


@dataclass(frozen=True, eq=False)
class LinearModel(_Model):
    """Detailed model ``x+ = A x + B u + d``, ``d in D`` (paper eq. (1a)).

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    disturbance : Box or Polytope, optional
        The bounded disturbance set ``D``; it must contain the origin.  Required for robust
        segments.
    gain : (m, n) array_like, optional
        Tube feedback ``K`` for ``u = -K x + nu``; ``Phi = A - B K`` must be Schur stable.
    state_names, input_names : sequence of str, optional
    name : str
    """

    disturbance: ConvexSet | None = field(default=None, kw_only=True)

    @classmethod
    def from_statespace(cls, system, gain, *, dt: float | None = None, **kwargs) -> LinearModel:
        """A detailed model from a ``control.StateSpace`` (:func:`statespace_matrices`: a continuous one discretised by
        zero-order hold over ``dt``); ``gain``: a matrix or ``"lqr"`` with ``Q=``, ``R=`` among ``kwargs`` (the LQR
        gain on the discrete model); the other keywords as for the constructor (``disturbance`` is the discrete
        model's set: for a bound on a continuous-time disturbance see :func:`sampled_disturbance`)."""
        A, B = statespace_matrices(system, dt)
        return cls(A, B, _gain_of(gain, A, B, kwargs), **kwargs)

    def __post_init__(self) -> None:
        self._check_common()
        D = self.disturbance
        if D is not None:
            if not isinstance(D, Box | Polytope):  # the minimal RPI set's algorithm needs one of these
                raise ValidationError(f"disturbance of model '{self.name}' must be a granmpc Box or Polytope"
                                      f" (H-representation); got {type(D).__name__}")
            if D.dim != self.nx:
                raise DimensionError(f"disturbance has dimension {D.dim}; model '{self.name}' has {self.nx}"
                                     " states")
            if not _contains_origin(D):
                raise ValidationError(f"disturbance of model '{self.name}' must contain the origin"
                                      f" (paper Section 2); got {D!r}")


@dataclass(frozen=True, eq=False)
class GaussianModel(_Model):
    """Coarse model ``xi+ = A xi + B v + G w``, ``w ~ N(0, Sigma_w)`` (paper eq. (1b)).

    Parameters
    ----------
    A, B : array_like
    G : (n, q) array_like
        Noise input matrix ``G_c``.
    noise_cov : (q, q) array_like
        Covariance ``Sigma_w``; symmetric positive semidefinite.
    gain : (m, n) array_like, optional
        Feedback ``K_c`` for ``v = -K_c xi + c``.
    """

    G: np.ndarray = field(default=None, kw_only=True)  # type: ignore[assignment]
    noise_cov: np.ndarray = field(default=None, kw_only=True)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self._check_common()
        G = np.eye(self.nx) if self.G is None else as_matrix(self.G, "G", shape=(self.nx, None))
        if self.noise_cov is None:
            raise ValidationError(f"noise_cov is required for GaussianModel '{self.name}'")
        S = as_matrix(self.noise_cov, "noise_cov", shape=(G.shape[1], G.shape[1]))
        if not np.allclose(S, S.T, atol=1e-12, rtol=1e-10):
            raise ValidationError(f"noise_cov must be symmetric; max |S - S^T| = {np.abs(S - S.T).max():.3g}")
        lam = float(np.linalg.eigvalsh(0.5 * (S + S.T)).min())
        if lam < -1e-12 * max(1.0, np.abs(S).max()):
            raise ValidationError(f"noise_cov must be positive semidefinite; its smallest eigenvalue is {lam:.6g}")
        object.__setattr__(self, "G", G)
        object.__setattr__(self, "noise_cov", 0.5 * (S + S.T))

    @classmethod
    def from_statespace(cls, system, gain, *, dt: float | None = None, **kwargs) -> GaussianModel:
        """A coarse model from a ``control.StateSpace`` (as :meth:`LinearModel.from_statespace`); ``noise_cov`` (and
        ``G``) among ``kwargs`` are the discrete model's (for white noise of a continuous-time system see
        :func:`sampled_noise_cov`)."""
        A, B = statespace_matrices(system, dt)
        return cls(A, B, _gain_of(gain, A, B, kwargs), **kwargs)

    @classmethod
    def copy_of(cls, model: LinearModel, noise_cov=None, name: str | None = None) -> GaussianModel:
        """The Gaussian copy of a detailed model, for single-model R+SMPC: its ``A``, ``B``, gain and names, noise
        on every state (``G = I``) of covariance ``noise_cov`` — by default derived from its disturbance through the
        identity projection (:func:`derived_noise_cov`: then ``Σ_w = diag(w_D²)``, the largest variance each
        component can have on D's bounding box).  Pair it with :meth:`Projection.identity`."""
        if not isinstance(model, LinearModel):
            raise ValidationError(f"copy_of needs a LinearModel; got {type(model).__name__}")
        name = f"{model.name} (Gaussian copy)" if name is None else str(name)
        common = dict(gain=model.gain, state_names=model.state_names, input_names=model.input_names, name=name)
        if noise_cov is not None:
            return cls(model.A, model.B, noise_cov=noise_cov, **common)
        placeholder = cls(model.A, model.B, noise_cov=np.zeros((model.nx, model.nx)), **common)
        return cls(model.A, model.B, noise_cov=derived_noise_cov(Projection.identity(model, placeholder)), **common)

    @classmethod
    def derived(cls, A, B, gain, state_names, input_names, name: str = "coarse", *, source: LinearModel, matrix,
                G=None) -> tuple[GaussianModel, Projection]:
        """A coarse model whose noise is derived from the detailed model ``source`` through the projection
        ``[xi; v] = matrix [x; u]`` (:func:`derived_noise_cov`), and that projection: the coarse model's own
        ``A``, ``B``, gain (``lqr_gain(A, B, Q, R)`` for an LQR gain) and names, and ``G`` (default the identity);
        no model to build first.

        Returns
        -------
        (GaussianModel, Projection)
        """
        dynamics = LinearModel(A, B, gain, state_names, input_names, name)
        Sigma = derived_noise_cov(Projection(matrix, source, dynamics), G)
        G = np.eye(dynamics.nx) if G is None else G
        model = cls(dynamics.A, dynamics.B, dynamics.gain, dynamics.state_names, dynamics.input_names, name, G=G,
                    noise_cov=Sigma)
        return model, Projection(matrix, source, model)

    def covariances(self, steps: int, initial=None) -> np.ndarray:
        """Error covariances ``Sigma_0 .. Sigma_steps`` of paper eq. (14).

        ``Sigma_{k+1} = Phi Sigma_k Phi^T + G Sigma_w G^T`` with ``Sigma_0 = initial`` (default 0,
        paper Assumption 2).

        Returns
        -------
        (steps + 1, n, n) ndarray
        """
        n = self.nx
        S = np.zeros((n, n)) if initial is None else as_matrix(initial, "initial", shape=(n, n))
        W = self.G @ self.noise_cov @ self.G.T
        Phi = self.Phi
        out = np.empty((steps + 1, n, n))
        out[0] = S
        for k in range(steps):
            S = Phi @ S @ Phi.T + W
            out[k + 1] = S
        return out


@dataclass(frozen=True, eq=False)
class Projection:
    """Linear projection ``[xi; v] = M [x; u]`` between two models (paper Assumption 1).

    Parameters
    ----------
    matrix : (n_xi + n_v, n_x + n_u) array_like
    source, target : LinearModel or GaussianModel
        The models it maps from and to.
    """

    matrix: np.ndarray
    source: _Model
    target: _Model

    def __post_init__(self) -> None:
        rows = self.target.nx + self.target.nu
        cols = self.source.nx + self.source.nu
        M = as_matrix(self.matrix, "projection matrix", shape=(rows, cols))
        rank = int(np.linalg.matrix_rank(M))
        if rank < rows:
            raise ValidationError(f"projection matrix must be surjective (paper Assumption 1a): rank {rank},"
                                  f" expected {rows}")
        object.__setattr__(self, "matrix", M)

    @classmethod
    def identity(cls, source: _Model, target: _Model) -> Projection:
        """``(xi, v) = (x, u)``: between a model and its copy (:meth:`GaussianModel.copy_of`), whose states and inputs
        are the same."""
        if (source.nx, source.nu) != (target.nx, target.nu):
            raise DimensionError(f"an identity projection needs models of equal sizes; '{source.name}' has"
                                 f" {source.nx} states and {source.nu} inputs, '{target.name}' {target.nx} and"
                                 f" {target.nu}")
        return cls(np.eye(source.nx + source.nu), source, target)

    @property
    def state_part(self) -> tuple[np.ndarray, np.ndarray]:
        """``(P_x, P_u)`` with ``xi = P_x x + P_u u``."""
        n = self.target.nx
        return self.matrix[:n, : self.source.nx], self.matrix[:n, self.source.nx:]

    @property
    def input_part(self) -> tuple[np.ndarray, np.ndarray]:
        """``(Q_x, Q_u)`` with ``v = Q_x x + Q_u u``."""
        n = self.target.nx
        return self.matrix[n:, : self.source.nx], self.matrix[n:, self.source.nx:]

    @property
    def uses_input(self) -> bool:
        """Whether the projection depends on the source input ``u`` at the switching step."""
        return bool(np.any(self.matrix[:, self.source.nx:] != 0))

    def __call__(self, x, u=None) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.zeros(self.source.nu) if u is None else np.asarray(u, dtype=float)
        y = self.matrix @ np.concatenate([x, u])
        return y[: self.target.nx], y[self.target.nx:]

    def error_map(self) -> np.ndarray:
        """Map of a state error under the source feedback: ``e_xi = (P_x - P_u K) e_x``."""
        Px, Pu = self.state_part
        return Px - Pu @ self.source.gain

    def project_sets(self, state_set: Box, input_set: Box) -> tuple[Box, Box]:
        """``(Xi, V) = Proj(X, U)`` (paper Assumption 1b) for boxes and coordinate-selection maps.

        Exact when every row of the matrix has a single non-zero entry (a scaled selection, as in
        the paper's robot); other cases must give the coarse constraint sets explicitly.
        """
        if not (isinstance(state_set, Box) and isinstance(input_set, Box)):
            raise ValidationError("project_sets needs Box state and input sets; give the coarse sets explicitly")
        M = self.matrix
        if np.any(np.count_nonzero(M, axis=1) != 1):
            raise ValidationError("project_sets is exact only for coordinate-selection projections (one non-zero"
                                  " per row); give the coarse constraint sets explicitly")
        lo = np.concatenate([state_set.lower, input_set.lower])
        hi = np.concatenate([state_set.upper, input_set.upper])
        col = np.argmax(M != 0, axis=1)
        scale = M[np.arange(M.shape[0]), col]
        a, b = scale * lo[col], scale * hi[col]
        lo_t, hi_t = np.minimum(a, b), np.maximum(a, b)
        n = self.target.nx
        return Box(lo_t[:n], hi_t[:n]), Box(lo_t[n:], hi_t[n:])


def derived_noise_cov(projection: Projection, G=None) -> np.ndarray:
    """``Σ_w`` of a coarse model derived from the detailed model that projects into it (moment matching).

    The criterion: ``G w`` has the covariance of the detailed closed loop's one-step prediction error under
    the bounded disturbance, as the coarse model sees it through the projection.  With
    ``z = P_x x`` (``P_u = 0``), ``v = Q_x x + Q_u u``, the tube feedback ``u = -K x + ν`` and the error
    ``e = x - x_nom`` (``e+ = Φ e + d``), the coarse model's one-step error caused by the disturbance is

        w = M e + P_x d,    M = P_x A - A_c P_x - B_c Q_x - (P_x B - B_c Q_u) K,

    and with ``Σ_d = diag(w_D²)`` (the largest variance each component can have on ``D``'s bounding
    box ``|d_i| <= w_i``: ``d_i = ±w_i``) and the stationary ``Σ_e = Φ Σ_e Φᵀ + Σ_d``,

        Cov(w) = M Σ_e Mᵀ + P_x Σ_d P_xᵀ,    Σ_w = G⁺ Cov(w) G⁺ᵀ.

    What the coarse model ignores deterministically (for the robot: the acceleration, which it does not
    model) is not noise and is not included.  ``G`` defaults to the target model's (the identity for a target
    without noise, a :class:`LinearModel`: the projection may lead to the coarse dynamics alone; see also
    :meth:`GaussianModel.derived`).
    """
    import scipy.linalg

    det, coarse = projection.source, projection.target
    if not isinstance(det, LinearModel) or det.disturbance is None:
        raise ValidationError(f"a derived noise needs a detailed model with a bounded disturbance as the"
                              f" projection's source; '{det.name}' has none")
    Px, Pu = projection.state_part
    if np.any(Pu != 0):
        raise ValidationError("a derived noise needs a projection whose coarse state does not depend on the input")
    Qx, Qu = projection.input_part
    w = np.maximum(np.abs(det.disturbance.support(np.eye(det.nx))), np.abs(det.disturbance.support(-np.eye(det.nx))))
    Sd = np.diag(w**2)
    Se = scipy.linalg.solve_discrete_lyapunov(det.Phi, Sd)
    M = Px @ det.A - coarse.A @ Px - coarse.B @ Qx - (Px @ det.B - coarse.B @ Qu) @ det.gain
    cov = M @ Se @ M.T + Px @ Sd @ Px.T
    if G is None:  # the target's own G where it has one, else the identity
        G = coarse.G if isinstance(coarse, GaussianModel) else np.eye(coarse.nx)
    G = as_matrix(G, "G", shape=(coarse.nx, None))
    Gp = np.linalg.pinv(G)
    S = Gp @ cov @ Gp.T
    return 0.5 * (S + S.T)
