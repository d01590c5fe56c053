"""DAQP back-end on the condensed QP (dual active set, Arnström et al. 2022), warm-started by its working set.

The equality rows (the dynamics, the projections, the initial condition) are eliminated once at set-up by
:class:`~granmpc.solvers.condensing.Condensation`: ``x = T w + x_p(b)`` with ``T = N R⁻¹`` (``N`` a basis of
``ker A_e``, ``Nᵀ P N = Rᵀ R``), so the QP handed to DAQP has the identity as Hessian and the rows ``A_i T``;
DAQP's own factorisation (its least-distance form ``A R⁻¹``) is then the matrix itself, so a change of some rows
of ``A`` costs a copy, not a triangular solve with every row.  This back-end only translates: per step only ``b``
changes (the reduction's particular point, linear cost and bound offsets), per sequential-convex iteration only
the obstacle rows (their rows of ``A_i T`` re-computed from their few non-zeros, compiled where numba is
installed, the others kept), and a solution comes back through the reduction's inverse.  For eq.
(21) ``w`` has as many components as the initial nominal state and the decision inputs together.
DAQP keeps its working set between solves, so consecutive iterations and steps, whose active rows barely change,
start from the previous optimum's active set; after a failed (infeasible) solve the next one starts from the last
optimum's active set, read from the signs of its multipliers, not from the failed one's nor from an empty one.

Dense condensing pays for short horizons (tens of decision variables); the cost of refreshing
DAQP's factorisation after a change of ``A`` grows with rows × variables², so for long horizons
the sparse interior point (PIQP) is faster (``docs/performance.md``).
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp

from .._jit import RowBlock, SparseRowProduct, scratch_like, works
from ..errors import ValidationError
from ..settings import SolverName
from .base import QPBackend, QPResult, QPStatus, as_slice, entry_coordinates
from .condensing import Condensation

__all__ = ["DAQPBackend", "DEFAULT_SETTINGS", "INFINITY"]

#: DAQP's tolerances (its defaults are 1e-6 primal / 1e-12 dual); the constraint back-off covers them
DEFAULT_SETTINGS = dict(primal_tol=1e-7, iter_limit=2000)
#: what an infinite bound becomes for DAQP (its own infinity)
INFINITY = 1e30

#: active-set iterations a shifted working set gets before the solve goes on from the unshifted one instead
SHIFT_ITERATIONS = 10
#: the shifted working set is tried only where a step's first QP last took more iterations than this from the
#: unshifted one (setting a working set costs its factorisation: where the unshifted start is good it does not pay;
#: measured: single-model RMPC's waiting plans take 60–87 from the unshifted set and gain, granularity's 25–40 not)
SHIFT_WORTH = 40
#: after ``f`` failed shifted starts in a row the next ``2**min(f, SHIFT_BACKOFF)`` shifted guesses are skipped
SHIFT_BACKOFF = 6

#: DAQP's flag of a soft row (its ``sense``)
SOFT = 8

_STATUS = {1: QPStatus.SOLVED, 2: QPStatus.SOLVED, -1: QPStatus.INFEASIBLE, -4: QPStatus.MAX_ITER}


class DAQPBackend(QPBackend):
    """Condensed dense QP solved by DAQP; see the module docstring."""

    name = SolverName.DAQP
    repeated_bounds_matter = False  # update_bounds compares, and an unchanged row changes nothing
    takes_shifted_duals = True  # a step's first QP may start from the last plan's working set shifted one stage
    takes_soft_rows = True  # soft_rows / solve_soft: the recovery's elastic QP on DAQP's own soft constraints

    def __init__(self, **settings):
        try:
            import daqp  # noqa: F401
        except ImportError as exc:  # pragma: no cover - depends on the environment
            raise ValidationError("solver 'daqp' needs the package: pip install daqp") from exc
        self.settings = {**DEFAULT_SETTINGS, **settings}

    # ------------------------------------------------------------------ set-up: the elimination, once
    def setup(self, P, q, A, l, u):
        A = sp.csc_matrix(A)
        l, u = np.asarray(l, dtype=float), np.asarray(u, dtype=float)
        eq = np.isfinite(l) & (l == u)
        self._eq, self._in = np.flatnonzero(eq), np.flatnonzero(~eq)
        self._slot = np.full(A.shape[0], -1, dtype=np.int64)  # row -> position in its block
        self._slot[self._eq] = np.arange(self._eq.size)
        self._slot[self._in] = np.arange(self._in.size)
        Ae = A[self._eq].toarray()
        self._Ain = A[self._in].toarray()  # inequality rows (dense: coefficients are written in place)
        rows, cols = entry_coordinates(A)
        self._entry_row, self._entry_col = self._slot[rows], cols  # of every A.data entry, in the blocks
        self._entry_eq = eq[rows]
        Pd = sp.csc_matrix(P)
        Pd = (Pd + sp.triu(Pd, 1).T).toarray() if sp.tril(Pd, -1).nnz == 0 else Pd.toarray()
        self._c = Condensation(Pd, q, Ae)  # the reduction and its inverse (granmpc.solvers.condensing)
        self._T = self._c.T  # (the compiled row kernels read it)
        self._b = l[self._eq].copy()
        self._lo, self._hi = l[self._in].copy(), u[self._in].copy()
        self._G = self._c.rows(self._Ain)
        self._hi_out, self._lo_out = np.empty(self._in.size), np.empty(self._in.size)
        self._product = None  # the compiled product for the dirty rows, when they are one known block
        self._dirty: np.ndarray | None = None  # inequality rows whose coefficients changed since the last solve
        self._splits: dict = {}
        self._positions: dict = {}
        self._blocks: dict = {}
        self._block_written = False  # update_rows wrote a block's coefficients, products and shifted bounds
        self._new_b = self._new_bounds = False
        self._lam_ok: np.ndarray | None = None  # multipliers of the last solved QP (its active set)
        self._guess: np.ndarray | None = None  # (warm_start_duals) the shifted working set for the next solve
        self._owed: dict = {}  # changes a soft solve brought in that the main model has not been given yet
        self._soft = None  # (soft_rows) the model of the QP with soft rows, and their slots
        self._shift_failures = self._shift_skip = 0
        self._first, self._unshifted_iterations = False, 0  # a step's first QP; its last count from the unshifted set
        self._offset = None  # (allocated by the first refresh, then written in place)
        self._refresh_offsets()
        self._build_model()

    def _build_model(self) -> None:
        import daqp

        self.model = daqp.Model()
        self.model.settings = self.settings
        n = self._G.shape[1]
        flag, _ = self.model.setup(np.eye(n), self._f, self._G, *self._bounds(), np.zeros(self._G.shape[0], np.int32))
        if flag < 0:
            raise ValidationError(f"DAQP set-up failed (exit flag {flag})")

    def _refresh_offsets(self) -> None:
        """``x_p``, the linear cost and the bound offsets for the current right-hand side ``b``."""
        c = self._c
        self._xp = c.particular(self._b)
        self._f = c.linear_cost(self._xp)
        if self._offset is None:
            self._offset = np.empty(self._Ain.shape[0])
        c.offsets(self._Ain, self._xp, out=self._offset)  # in place: the one-pass block holds views of it
        # the objective's part that does not depend on v (so the result's objective is the sparse QP's)
        self._constant = c.constant(self._xp)

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The shifted bounds, infinite ones as DAQP's infinity (the offsets are finite)."""
        hi = np.subtract(self._hi, self._offset, out=self._hi_out)
        lo = np.subtract(self._lo, self._offset, out=self._lo_out)
        return np.minimum(hi, INFINITY, out=hi), np.maximum(lo, -INFINITY, out=lo)

    # ------------------------------------------------------------------ updates
    def _split(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Where the given rows live: (positions among ``rows``, slots) in the equality and the inequality block
        (cached per row array: the QP hands over the same arrays at every step)."""
        hit = self._splits.get(id(rows))
        if hit is not None and hit[0] is rows:
            return hit[1]
        is_eq = np.isin(rows, self._eq)
        e, g = np.flatnonzero(is_eq), np.flatnonzero(~is_eq)
        # (positions, slots) in each block; contiguous ones as slices, so that reading and writing them are views
        split = (as_slice(e), as_slice(self._slot[rows[e]]), as_slice(g), as_slice(self._slot[rows[g]]))
        self._splits[id(rows)] = (rows, split)
        return split

    def update_bounds(self, rows, lower=None, upper=None):
        e, se, g, sg = self._split(rows)
        if lower is not None:
            lower = lower if np.ndim(lower) else np.full(len(rows), lower)
            if _changed(self._b, se, lower, e):  # the same state again: nothing to refresh
                self._b[se] = lower[e]
                self._new_b = True
            if _changed(self._lo, sg, lower, g):  # (a fresh attempt at the same state)
                self._lo[sg] = lower[g]
                self._new_bounds = True
        if upper is not None:
            upper = upper if np.ndim(upper) else np.full(len(rows), upper)
            if _changed(self._hi, sg, upper, g):
                self._hi[sg] = upper[g]
                self._new_bounds = True

    def _place(self, ids: np.ndarray) -> tuple:
        """Where the entries ``ids`` live (cached per array: the QP hands over the same one every iteration):
        ``(ids, (slot rows, columns), changed rows — a slice when contiguous —, the compiled product or None)``."""
        hit = self._positions.get(id(ids))
        if hit is not None and hit[0] is ids:
            return hit
        if np.any(self._entry_eq[ids]):
            raise ValidationError("DAQP back-end: only inequality rows may change their coefficients")
        r = self._entry_row[ids]
        rows, product = np.unique(r), None
        if rows.size and rows[-1] - rows[0] + 1 == rows.size:  # contiguous (the obstacle rows): a view
            inside = (self._entry_row >= rows[0]) & (self._entry_row <= rows[-1]) & ~self._entry_eq
            if np.count_nonzero(inside) == ids.size:  # every non-zero of these rows is handed over
                product = SparseRowProduct.of(r - rows[0], self._entry_col[ids])
                if product is not None and not works(product, self._Ain[rows[0]:rows[-1] + 1], self._T, self._xp,
                                                     np.empty((rows.size, self._T.shape[1])), np.empty(rows.size)):
                    product = None  # (loaded now, into scratch, not inside a timed solve)
            rows = slice(int(rows[0]), int(rows[-1]) + 1)
        hit = (ids, (r, self._entry_col[ids]), rows, product)
        self._positions[id(ids)] = hit
        return hit

    def prepare(self, matrix_ids, bound_rows=()):
        self._place(matrix_ids)
        for rows in bound_rows:
            self._split(rows)
            self._block(matrix_ids, rows)

    def update_matrix(self, ids, values):
        hit = self._place(ids)
        self._Ain[hit[1]] = values
        if self._dirty is None or self._dirty is hit[2]:
            self._dirty, self._product = hit[2], hit[3]
        else:
            self._product = None
            self._dirty = np.union1d(np.arange(self._in.size)[self._dirty], np.arange(self._in.size)[hit[2]])

    def update_rows(self, ids, values, rows, upper):
        """The re-linearised rows in one compiled pass (:class:`~granmpc._jit.RowBlock`) where they are one block of
        inequality rows handed over whole and in order; else as :meth:`update_matrix` and :meth:`update_bounds`."""
        block = self._block(ids, rows)
        if block is None or self._dirty is not None:
            return super().update_rows(ids, values, rows, upper)
        kernel, views = block
        kernel(values, upper, self._T, self._xp, *views, INFINITY)
        self._block_written = True

    def _block(self, ids: np.ndarray, rows: np.ndarray):
        """``(kernel, views of the rows' block)`` for :meth:`update_rows` (cached per array pair), or ``None``."""
        key = (id(ids), id(rows))
        hit = self._blocks.get(key)
        if hit is not None and hit[0] is ids and hit[1] is rows:
            return hit[2]
        place, block = self._place(ids), None
        slots = self._slot[rows]
        if isinstance(place[2], slice) and place[3] is not None and not np.isin(rows, self._eq).any():
            sl = place[2]
            if slots.size == sl.stop - sl.start and np.array_equal(slots, np.arange(sl.start, sl.stop)):
                kernel = RowBlock.of(self._entry_row[ids] - sl.start, self._entry_col[ids])
                # the block's views, made once: the arrays they view are written in place, never replaced
                views = (self._Ain[sl], self._G[sl], self._offset[sl], self._hi[sl], self._lo[sl], self._hi_out[sl],
                         self._lo_out[sl])
                if kernel is not None and works(kernel, np.zeros(ids.size), self._hi[sl].copy(), self._T, self._xp,
                                                *map(scratch_like, views), INFINITY):
                    block = (kernel, views)  # (loaded now, on scratch copies laid out as the views, not in a step)
        self._blocks[key] = (ids, rows, block)
        return block

    def warm_start(self, x: np.ndarray) -> None:
        """Ignored: DAQP starts from a working set (:meth:`warm_start_duals`, else its previous solve's)."""

    def warm_start_duals(self, y: np.ndarray) -> None:
        """The next solve starts from the working set of ``y`` (the last plan's multipliers shifted one stage) for at
        most :data:`SHIFT_ITERATIONS` active-set iterations, then from the previous solve's as without it.  Where the
        shifted set does not pay (a shift that moves the active rows, as where a plan's segments differ), the
        failures back it off: after ``f`` in a row the next ``2**f`` guesses (at most ``2**SHIFT_BACKOFF``) are
        skipped, so the price of a useless guess stays a few iterations in many steps."""
        self._first = True
        if self._shift_skip > 0:
            self._shift_skip -= 1
        elif self._unshifted_iterations > SHIFT_WORTH and y.shape == self._slot.shape:
            self._guess = _active_set(y[self._in], self._in.size)

    # ------------------------------------------------------------------ soft rows (the recovery's elastic QP)
    def soft_rows(self, upper: np.ndarray, lower: np.ndarray) -> None:
        """Set up, once, a second DAQP model of the same condensed QP whose rows ``upper`` (their upper bounds) and
        ``lower`` (their lower bounds) are soft — DAQP's own soft constraints: a violation ``v`` costs
        ``w v + ½ q v²`` (:meth:`solve_soft`), with no slack variable; the rows stay as they are for :meth:`solve`."""
        import daqp

        up, lo = self._slot[np.asarray(upper, dtype=np.int64)], self._slot[np.asarray(lower, dtype=np.int64)]
        sense = np.zeros(self._in.size, np.int32)
        sense[up] = sense[lo] = SOFT
        self._owed.update(self._pending())
        model = daqp.Model()
        model.settings = self.settings
        flag, _ = model.setup(np.eye(self._G.shape[1]), self._f, self._G, self._hi_out, self._lo_out, sense)
        if flag < 0:
            raise ValidationError(f"DAQP set-up of the soft rows failed (exit flag {flag})")
        weights = [np.zeros(self._in.size) for _ in range(2)] + [np.full(self._in.size, 1.0) for _ in range(2)]
        self._soft = (model, up, lo, sense, weights)

    def solve_soft(self, w_upper: np.ndarray, w_lower: np.ndarray, q_upper: np.ndarray,
                   q_lower: np.ndarray, restart: bool = False) -> QPResult:
        """Solve the QP with the rows of :meth:`soft_rows` soft: per unit of violation of an upper (lower) bound the
        linear weight ``w_upper`` (``w_lower``) and the quadratic ``q_upper`` (``q_lower``, positive), in the order
        the rows were given.  The current numbers (rows, bounds, cost) are the ones :meth:`solve` would use; the
        model keeps its working set from its last solve, as the main one does, unless ``restart``."""
        model, up, lo, _, (wu, wl, ru, rl) = self._soft
        self._owed.update(self._pending())  # (the main model takes them at its next solve)
        wu[up], wl[lo] = w_upper, w_lower
        ru[up], rl[lo] = 1.0 / np.asarray(q_upper), 1.0 / np.asarray(q_lower)
        t0 = time.perf_counter()
        # ``restart`` (a new recovery run, from other points than the last solve's): start from the main model's last
        # optimum's working set (its rows bounding the incumbent's plan), not from the last run's end (measured at the
        # bench's first state, N = 40: 820 against 871 active-set iterations for granularity, 10.4 against 15.1 ms)
        start = {"sense": self._soft[3] | _active_set(self._lam_ok, self._in.size)} if restart else {}
        model.update(A=self._G, f=self._f, bupper=self._hi_out, blower=self._lo_out, **start)
        model.soft_weights(rho_l=rl, rho_u=ru, w_l=wl, w_u=wu)
        v, fval, flag, info = model.solve()
        dt = time.perf_counter() - t0
        status = _STATUS.get(int(flag), QPStatus.ERROR)
        return QPResult(self._c.expand(v, self._xp), np.zeros(0), status, int(info["iterations"]),
                        float(fval) + self._constant, dt,
                        message="" if status is QPStatus.SOLVED else f"DAQP exit flag {int(flag)}")

    # ------------------------------------------------------------------ the solve
    def reset(self) -> None:
        if self._soft is not None:
            self._soft[0].update(sense=self._soft[3])  # its working set forgotten too
        self._lam_ok, self._guess = None, None
        self._shift_failures = self._shift_skip = 0
        self._first, self._unshifted_iterations = False, 0
        self.model.update(sense=_active_set(None, self._in.size))  # the empty working set of a fresh solver

    def _pending(self) -> dict:
        """Bring the condensed rows, linear cost and bounds up to the handed-over numbers; what the DAQP model must be
        given for them (the arrays, written in place)."""
        changes = {}
        if self._dirty is not None:
            rows, self._dirty = self._dirty, None
            changed = self._Ain[rows]
            if self._product is not None:  # the few non-zeros of each changed row only
                self._product(changed, self._T, self._xp, self._G[rows], self._offset[rows])
            elif isinstance(rows, slice):
                self._c.rows(changed, out=self._G[rows])
                self._c.offsets(changed, self._xp, out=self._offset[rows])
            else:
                self._G[rows] = self._c.rows(changed)
                self._offset[rows] = self._c.offsets(changed, self._xp)
            changes["A"] = self._G
            self._new_bounds = True
        if self._block_written:  # (update_rows) the block's rows and shifted bounds are written already
            changes["A"], self._block_written = self._G, False
            changes["bupper"], changes["blower"] = self._hi_out, self._lo_out
        if self._new_b:
            self._refresh_offsets()
            changes["f"] = self._f
            self._new_b, self._new_bounds = False, True
        if self._new_bounds:
            changes["bupper"], changes["blower"] = self._bounds()
            self._new_bounds = False
        return changes

    def solve(self) -> QPResult:
        model = self.model
        changes, self._owed = {**self._owed, **self._pending()}, {}  # (with what a soft solve took in before)
        t0 = time.perf_counter()
        guess, self._guess = self._guess, None
        if guess is not None:
            changes["sense"] = guess
            model.settings = {"iter_limit": SHIFT_ITERATIONS}
        if changes:
            model.update(**changes)
        v, fval, flag, info = model.solve()
        if guess is not None:
            v, fval, flag, info = self._after_guess(v, fval, flag, info)
        elif self._first:
            self._unshifted_iterations = int(info["iterations"])
        self._first = False
        dt = time.perf_counter() - t0
        status = _STATUS.get(int(flag), QPStatus.ERROR)
        lam = info["lam"]
        if status is QPStatus.SOLVED:
            self._lam_ok = lam
        else:
            # the working set of a failed solve is no guess for the next problem: start the next one from the
            # last optimum's active set (its multipliers' signs), or afresh when there is none
            model.update(sense=_active_set(self._lam_ok, self._in.size))
        x = self._c.expand(v, self._xp)  # the reduction's inverse
        y = np.zeros(self._slot.size) if lam.size == self._in.size else np.zeros(0)  # (no multipliers: none)
        if y.size:
            y[self._in] = lam
        return QPResult(x, y, status, int(info["iterations"]), float(fval) + self._constant, dt,
                        message="" if status is QPStatus.SOLVED else f"DAQP exit flag {int(flag)}")

    def _after_guess(self, v, fval, flag, info):
        """A solve from the shifted working set: where it did not finish in :data:`SHIFT_ITERATIONS`, go on from the
        last optimum's working set (as without the guess; the iterations of both counted) and back the guesses off."""
        model = self.model
        model.settings = {"iter_limit": self.settings["iter_limit"]}
        if int(flag) != -4:
            self._shift_failures = 0
            return v, fval, flag, info
        self._shift_failures += 1
        self._shift_skip = 2 ** min(self._shift_failures, SHIFT_BACKOFF)
        spent = int(info["iterations"])
        model.update(sense=_active_set(self._lam_ok, self._in.size))
        v, fval, flag, info = model.solve()
        self._unshifted_iterations = int(info["iterations"])
        info = {**info, "iterations": self._unshifted_iterations + spent}
        return v, fval, flag, info


def _changed(kept: np.ndarray, at, new: np.ndarray, of) -> bool:
    """Whether ``new[of]`` differs from ``kept[at]`` (nothing to compare: no change)."""
    a, b = kept[at], new[of]
    return a.size > 0 and not (a == b).all()


def _active_set(lam: np.ndarray | None, rows: int) -> np.ndarray:
    """DAQP's ``sense`` for the active set of multipliers ``lam``: upper bound active (``lam > 0``) 1, lower
    (``lam < 0``) 1 + 2 (DAQP's flags ACTIVE and LOWER), else 0."""
    if lam is None or lam.size != rows:
        return np.zeros(rows, np.int32)
    return np.where(lam > 0, 1, np.where(lam < 0, 3, 0)).astype(np.int32)
