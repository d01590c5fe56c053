"""Compiled kernels of the hot path (numba, when installed: the extra ``granmpc[fast]``), and the switch.

Each kernel is a plain Python function written for numba's subset; :func:`compiled` returns its
compiled version (compiled on first use, cached on disk), or ``None`` when numba is missing or
``GRANMPC_KERNEL=numpy`` is set, and the caller then keeps its NumPy path (which the tests check the
kernels against).  numba is imported only when a kernel is first asked for, so ``import granmpc``
and the command line do not pay for it; and only a QP with obstacle rows asks (its sequential-convex
iterations solve several QPs a step, where the kernels pay): a QP without them is one convex QP a step,
where numba's loading (about 0.8 s and 100 MB in a process) would cost more than its kernels save.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

__all__ = ["kernel_choice", "compiled", "works", "scratch_like", "CSCResidual", "CSCQuadratic", "SparseRowProduct",
           "RowBlock", "max_abs_difference", "compiled_push", "CSCGradientNorm", "MovedRows"]

_NUMBA = None
_CACHE: dict = {}


def kernel_choice() -> str:
    """``"numba"`` when the compiled kernels are used, else ``"numpy"`` (``GRANMPC_KERNEL=numpy`` forces it)."""
    if os.environ.get("GRANMPC_KERNEL", "auto").strip().lower() == "numpy":
        return "numpy"
    return "numba" if _numba() is not None else "numpy"


def _numba():
    global _NUMBA
    if _NUMBA is None:
        try:
            import numba
        except ImportError:
            _NUMBA = False
        else:
            _NUMBA = numba
    return _NUMBA or None


def compiled(function):
    """The compiled ``function`` (one dispatcher per function), or ``None`` on the NumPy path.

    The first kernel a process asks for that numba's cache lacks has every kernel compiled in a child process first
    (:mod:`granmpc._warm`), so that this process loads them from the cache and never holds the compiler's heap."""
    if kernel_choice() != "numba":
        return None
    if function not in _CACHE:
        _CACHE[function] = _dispatcher(function)
        if not _WARMED and not _cached(_CACHE[function]):
            _warm_cache()
    return _CACHE[function]


def _dispatcher(function):
    return _numba().njit(cache=True, nogil=True)(function)


#: seconds the child compile may take before the process compiles in itself
WARM_TIMEOUT = 600.0


def _cached(dispatcher) -> bool:
    """Whether numba's cache holds an entry of ``dispatcher``'s function for its present source (read from the
    cache's index; ``True`` where this numba keeps its index elsewhere, so that nothing is spawned on a guess)."""
    load = getattr(getattr(getattr(dispatcher, "_cache", None), "_cache_file", None), "_load_index", None)
    if load is None:
        return True
    try:
        return bool(load())
    except Exception:  # noqa: BLE001 - an unreadable index: numba compiles where the kernel is called
        return True


_WARMED = False  # whether this process ran (or tried) the child compile


def _warm_cache() -> None:
    """Compile every kernel in a child process (:mod:`granmpc._warm`), once per process, the first time one is asked
    for that numba's cache lacks.  ``GRANMPC_KERNEL_CHILD=0``: no child (each kernel compiles where first called)."""
    global _WARMED
    _WARMED = True
    if os.environ.get("GRANMPC_KERNEL_CHILD", "1").strip() == "0":
        return
    import subprocess
    import sys

    # (the child compiles in itself, and ends with this process)
    env = {**os.environ, "GRANMPC_KERNEL_CHILD": "0", "GRANMPC_WARM_PARENT": str(os.getpid())}
    try:
        subprocess.run([sys.executable, "-m", "granmpc._warm"], env=env, timeout=WARM_TIMEOUT, check=False,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):  # no child (or too slow): the kernels compile where first called
        return


def works(call, *args) -> bool:
    """Make a kernel's first call (numba compiles it, or loads it from its cache, here); ``False`` with a warning
    when that fails, so the caller keeps its NumPy path instead of failing a step."""
    try:
        call(*args)
    except Exception as exc:  # a numba that imports but cannot compile: say so, and compute with NumPy
        warnings.warn(f"granmpc: a compiled kernel failed ({type(exc).__name__}: {exc}); the NumPy path is used"
                      " (GRANMPC_KERNEL=numpy silences this)", RuntimeWarning, stacklevel=3)
        return False
    return True


def scratch_like(a: np.ndarray) -> np.ndarray:
    """A copy of ``a`` with the same memory layout as numba types it (C, F or strided), so that a warm-up call
    on scratch arrays loads the very signature a later call on ``a`` itself needs."""
    if a.flags.c_contiguous:
        return np.array(a, order="C")
    if a.flags.f_contiguous:
        return np.array(a, order="F")
    wide = np.empty(a.shape[:-1] + (2 * a.shape[-1],), dtype=a.dtype)[..., ::2]  # strided, as a row block of an
    wide[...] = a  # F-ordered matrix is
    return wide


def max_abs_difference(compiled_kernel: bool = True, scale: np.ndarray | None = None):
    """A function ``(a, b) -> max |a - b|`` (0 for empty vectors), or with ``scale`` ``max |a - b| * scale`` (the
    vectors' size that of ``scale``): compiled (unless ``compiled_kernel`` is false), or NumPy's (the same number)."""
    if scale is not None:
        scale = np.ascontiguousarray(scale, dtype=float)
        kernel = compiled(_scaled_max_abs_difference) if compiled_kernel else None
        if kernel is not None and works(kernel, np.zeros(scale.size), np.ones(scale.size), scale):
            return lambda a, b: kernel(a, b, scale)
        return lambda a, b: float((np.abs(a - b) * scale).max(initial=0.0))
    kernel = compiled(_max_abs_difference) if compiled_kernel else None
    if kernel is not None and works(kernel, np.zeros(2), np.ones(2)):
        return kernel
    return lambda a, b: float(np.abs(a - b).max(initial=0.0))


def _max_abs_difference(a, b):  # pragma: no cover - compiled by numba
    worst = 0.0
    for i in range(a.size):
        d = abs(a[i] - b[i])
        if not d <= worst:  # (a NaN stays NaN, as in NumPy's max)
            worst = d
    return worst


def _scaled_max_abs_difference(a, b, scale):  # pragma: no cover - compiled by numba
    worst = 0.0
    for i in range(a.size):
        d = abs(a[i] - b[i]) * scale[i]
        if not d <= worst:
            worst = d
    return worst


def compiled_push():
    """The side choice's push of one obstacle's points (:meth:`~granmpc.sides.FlatFrames.push`, bit for bit its NumPy
    operations) compiled, or ``None`` on the NumPy path."""
    kernel = compiled(_pushed)
    if kernel is None:
        return None
    z = np.zeros(2)
    return kernel if works(kernel, z, z, np.ones(2), np.array([0]), np.array([True]), 1, 0.1, np.empty(2)) else None


def _pushed(flat, C, E, mine, on_axis, sign, clearance, out):  # pragma: no cover - compiled by numba
    out[:] = flat
    for t in range(mine.size):
        i = mine[t]
        r = flat[i] - C[i]
        if on_axis[t]:
            r = sign * max(sign * r, clearance * E[i])
        out[i] = C[i] + r


class CSCResidual:
    """``max(max(A x - u), max(l - A x), 0)`` for a CSC matrix ``A`` in one compiled pass (its data may change
    in place between calls)."""

    def __init__(self, A, kernel):
        self.A, self.kernel = A, kernel
        self._Ax = np.empty(A.shape[0])

    @classmethod
    def of(cls, A) -> CSCResidual | None:
        """The compiled residual of ``A`` (CSC), or ``None`` (NumPy: ``A @ x``) when the kernels are off."""
        kernel = compiled(_residual) if A.format == "csc" else None
        if kernel is None:
            return None
        out, n = cls(A, kernel), A.shape[0]
        return out if works(out, np.zeros(A.shape[1]), np.zeros(n), np.zeros(n)) else None  # loaded now, not at a step

    def __call__(self, x: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> float:
        A = self.A
        return float(self.kernel(A.indptr, A.indices, A.data, x, lower, upper, self._Ax))


class _CSCPass:
    """A compiled pass over a CSC matrix ``P`` and a vector ``q``, with one option of its own (the base of the two
    below): built by :meth:`of`, which loads the kernel now rather than at a step."""

    @staticmethod
    def _function():  # pragma: no cover - each subclass names its kernel
        raise NotImplementedError

    def __init__(self, P, q: np.ndarray, option, kernel):
        self.P, self.q, self.kernel = P, q, kernel
        self._take(option)

    def _take(self, option) -> None:  # pragma: no cover - each subclass reads its option
        raise NotImplementedError

    @classmethod
    def of(cls, P, q: np.ndarray, option=None):
        """The compiled pass, or ``None`` (NumPy: ``P @ x``) when the kernels are off."""
        kernel = compiled(cls._function()) if P.format == "csc" else None
        if kernel is None:
            return None
        out = cls(P, q, option, kernel)
        return out if works(out, np.zeros(P.shape[1])) else None  # loaded now, not at a step

    def _matrix(self, x: np.ndarray):
        P = self.P
        if x.shape != (P.shape[1],):  # (the kernel reads without bounds checks)
            raise ValueError(f"x must have shape ({P.shape[1]},); got {x.shape}")
        return P


class CSCQuadratic(_CSCPass):
    """``½ xᵀ P x + qᵀ x + c`` for a CSC matrix ``P`` in one compiled pass (no product vector allocated); the option
    is the constant ``c``."""

    @staticmethod
    def _function():
        return _quadratic

    def _take(self, constant) -> None:
        self.constant = float(constant or 0.0)

    def __call__(self, x: np.ndarray) -> float:
        P = self._matrix(x)
        return float(self.kernel(P.indptr, P.indices, P.data, self.q, x)) + self.constant


class CSCGradientNorm(_CSCPass):
    """``|P x + q|_inf`` for a CSC matrix ``P`` (all of it, not a triangle), over the entries of the option
    ``columns`` (all where ``None``): the product by the residual's compiled pass (its bounds infinite), the norm by
    NumPy."""

    @staticmethod
    def _function():
        return _residual

    def _take(self, columns) -> None:
        self.columns = columns
        n = self.P.shape[0]
        self._Px, self._free = np.empty(n), (np.full(n, -np.inf), np.full(n, np.inf))

    def __call__(self, x: np.ndarray) -> float:
        P = self._matrix(x)
        g = self._Px  # (scratch: P x, then |P x + q| in place)
        self.kernel(P.indptr, P.indices, P.data, x, *self._free, g)
        np.abs(np.add(g, self.q, out=g), out=g)
        return float((g if self.columns is None else g[self.columns]).max(initial=0.0))


class MovedRows:
    """Which rows' points moved by more than a tolerance (each row's points a run of a flat vector starting at
    ``starts[r]``; each entry's move times ``scale``, 1 unless given), and the largest ``|y[rows[r]]|`` over those
    rows (``-1`` where none moved), in one compiled pass; the mask is a scratch array, overwritten by the next call."""

    def __init__(self, starts: np.ndarray, rows: np.ndarray, size: int, kernel):
        self.starts, self.rows, self.size, self.kernel = starts, rows, int(size), kernel
        self.moved = np.zeros(starts.size, dtype=np.bool_)
        self.ones = np.ones(self.size)
        self._last_row = int(rows.max(initial=-1))

    @classmethod
    def of(cls, starts: np.ndarray, rows: np.ndarray, size: int) -> MovedRows | None:
        """The compiled pass over flat vectors of ``size`` entries, or ``None`` when the kernels are off."""
        kernel = compiled(_moved_rows)
        if kernel is None:
            return None
        out = cls(np.ascontiguousarray(starts, dtype=np.int64), np.ascontiguousarray(rows, dtype=np.int64), size,
                  kernel)
        z, y = np.zeros(out.size), np.zeros(out._last_row + 1)
        return out if works(out, z, z, y, 1.0) else None  # loaded now, not at a step

    def __call__(self, new: np.ndarray, points: np.ndarray, y: np.ndarray, tolerance: float,
                 scale: np.ndarray | None = None) -> float:
        scale = self.ones if scale is None else scale
        if new.shape != (self.size,) or points.shape != (self.size,) or scale.shape != (self.size,) \
                or y.size <= self._last_row:
            raise ValueError("MovedRows: the vectors do not match the rows it was built for")
        return float(self.kernel(self.starts, self.rows, new, points, y, float(tolerance), scale, self.moved))


class _AtEntries:
    """A compiled kernel over a block of dense rows whose non-zeros lie at known (row, column) places."""

    @staticmethod
    def _function():  # pragma: no cover - each subclass names its kernel
        raise NotImplementedError

    def __init__(self, rows: np.ndarray, cols: np.ndarray, kernel):
        self.rows, self.cols, self.kernel = np.ascontiguousarray(rows), np.ascontiguousarray(cols), kernel

    @classmethod
    def of(cls, rows: np.ndarray, cols: np.ndarray):
        """The compiled kernel at these entries, or ``None`` (NumPy) when the kernels are off."""
        kernel = compiled(cls._function())
        return None if kernel is None else cls(rows, cols, kernel)


class SparseRowProduct(_AtEntries):
    """``(S @ T, S @ v)`` for a block of dense rows ``S`` whose non-zeros lie at known (row, column) places —
    the changed obstacle rows of the condensed QP (``d`` entries each) times its basis ``T`` and the
    particular solution ``v``."""

    @staticmethod
    def _function():
        return _sparse_rows

    def __call__(self, S: np.ndarray, T: np.ndarray, v: np.ndarray, out: np.ndarray, out_v: np.ndarray) -> None:
        self.kernel(self.rows, self.cols, S, T, v, out, out_v)


class RowBlock(_AtEntries):
    """The re-linearised rows of the condensed QP in one compiled pass: a block of consecutive inequality rows whose
    non-zeros lie at known (row, column) places gets its new coefficients, its product with the basis ``T`` and the
    particular solution ``v`` (as :class:`SparseRowProduct`), its new upper bounds and both shifted bounds
    ``min(u - S v, inf)``, ``max(l - S v, -inf)`` (as the back-end's own NumPy path computes them)."""

    @staticmethod
    def _function():
        return _row_block

    def __call__(self, values, upper, T, v, S, out, out_v, hi, lo, hi_out, lo_out, infinity: float) -> None:
        self.kernel(self.rows, self.cols, values, upper, T, v, S, out, out_v, hi, lo, hi_out, lo_out, infinity)


def _row_block(rows, cols, values, upper, T, v, S, out, out_v, hi, lo, hi_out, lo_out,
               infinity):  # pragma: no cover - compiled by numba
    for e in range(rows.size):
        S[rows[e], cols[e]] = values[e]
    out[:, :] = 0.0  # the product as _sparse_rows computes it
    out_v[:] = 0.0
    for e in range(rows.size):
        r, c = rows[e], cols[e]
        a = S[r, c]
        out_v[r] += a * v[c]
        for j in range(T.shape[1]):
            out[r, j] += a * T[c, j]
    for i in range(upper.size):
        hi[i] = upper[i]
        h = hi[i] - out_v[i]
        hi_out[i] = infinity if h >= infinity else h  # (a NaN stays NaN, as with np.minimum)
        lw = lo[i] - out_v[i]
        lo_out[i] = -infinity if lw <= -infinity else lw


def _residual(indptr, indices, data, x, lower, upper, Ax):  # pragma: no cover - compiled by numba
    Ax[:] = 0.0
    for j in range(indptr.size - 1):
        xj = x[j]
        for p in range(indptr[j], indptr[j + 1]):
            Ax[indices[p]] += data[p] * xj
    worst = 0.0
    for i in range(Ax.size):
        worst = max(worst, Ax[i] - upper[i], lower[i] - Ax[i])
    return worst


def _quadratic(indptr, indices, data, q, x):  # pragma: no cover - compiled by numba
    quad = 0.0
    lin = 0.0
    for j in range(indptr.size - 1):
        xj = x[j]
        col = 0.0
        for p in range(indptr[j], indptr[j + 1]):
            col += data[p] * x[indices[p]]
        quad += col * xj
        lin += q[j] * xj
    return 0.5 * quad + lin


def _moved_rows(starts, rows, new, points, y, tolerance, scale, moved):  # pragma: no cover - compiled by numba
    worst = -1.0
    n = starts.size
    for r in range(n):
        end = starts[r + 1] if r + 1 < n else new.size
        hit = False
        for i in range(starts[r], end):
            if not abs(new[i] - points[i]) * scale[i] <= tolerance:  # (a NaN counts as moved)
                hit = True
                break
        moved[r] = hit
        if hit:
            v = abs(y[rows[r]])
            if v != v:  # a NaN multiplier: NaN, which no threshold accepts
                worst = v
            elif worst == worst and v > worst:
                worst = v
    return worst


def _sparse_rows(rows, cols, S, T, v, out, out_v):  # pragma: no cover - compiled by numba
    out[:, :] = 0.0
    out_v[:] = 0.0
    for e in range(rows.size):
        r, c = rows[e], cols[e]
        a = S[r, c]
        out_v[r] += a * v[c]
        for j in range(T.shape[1]):
            out[r, j] += a * T[c, j]
