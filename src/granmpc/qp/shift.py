"""The one-step shift of a plan's rows: which row of the last step's QP stands, one stage later, for each row of
this step's QP — the dual counterpart of :meth:`~granmpc.qp.layout.Layout.primal_shift`.

A shifted plan is the classic warm start of a receding horizon; for an active-set back-end the matching guess is
the shifted working set (Ferreau, Bock & Diehl 2008, the online active set strategy): a row that was active one
stage later in the last plan starts active now.  Built once per QP from the constraint matrix's pattern:

* an inequality row whose columns the primal shift maps onto another row's columns, with the same coefficients,
  stands for that row (the bounds on inputs, input rates and states; their bounds may differ, as a tightening that
  grows along the horizon does);
* an obstacle row stands for the same obstacle's row of the next predicted step (its coefficients are written per
  linearisation, so they are not compared);
* every other row (the last stage, the initial set, the equality rows) stands for itself: it keeps its own activity.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["row_shift"]


def row_shift(A, l: np.ndarray, u: np.ndarray, primal: np.ndarray, obstacle_groups,
              fixed_rows: np.ndarray) -> np.ndarray:
    """Per row ``i``: the row of the last step's QP whose multiplier row ``i`` takes at the next step (itself where
    none stands for it); ``y_next = y[row_shift(...)]``.

    Parameters
    ----------
    A, l, u : the QP's constraint matrix (pattern and template coefficients) and bounds
    primal : the primal shift (``x_next = x[primal]``)
    obstacle_groups : the QP's :class:`~granmpc.qp.obstacles.ObstacleRows`
    fixed_rows : rows that keep their own activity whatever their pattern (the initial set)
    """
    A = sp.csr_matrix(A)
    A.sort_indices()
    primal = np.asarray(primal, dtype=np.int64)
    m, ind = A.shape[0], A.indices.astype(np.int64)
    out = np.arange(m, dtype=np.int64)
    own = np.isfinite(l) & (l == u)  # equality rows: always active, nothing to shift
    own[np.asarray(fixed_rows, dtype=np.int64)] = True
    by_source: dict[int, dict[int, int]] = {}
    for ob in obstacle_groups:
        own[ob.rows] = True
        if not ob.handover:
            table = by_source.setdefault(id(ob.source), {})
            for r, t in zip(ob.rows, ob.steps):
                table.setdefault(int(t), int(r))  # the first group of a shared boundary step
    for ob in obstacle_groups:
        if not ob.handover:
            table = by_source[id(ob.source)]
            for r, t in zip(ob.rows, ob.steps):
                out[r] = table.get(int(t) + 1, int(r))
    groups: dict[bytes, list[int]] = {}
    keys: list[bytes | None] = []
    for i in range(m):
        if own[i]:
            keys.append(None)
            continue
        a, b = A.indptr[i], A.indptr[i + 1]
        key = ind[a:b].tobytes() + A.data[a:b].tobytes()
        groups.setdefault(key, []).append(i)
        keys.append(key)
    rank: dict[bytes, int] = {}
    for i, key in enumerate(keys):
        if key is None:
            continue
        r = rank[key] = rank.get(key, -1) + 1  # the r-th row of its pattern stands for the r-th row of the target's
        a, b = A.indptr[i], A.indptr[i + 1]
        cols = primal[ind[a:b]]
        order = np.argsort(cols, kind="stable")
        target = groups.get(cols[order].tobytes() + A.data[a:b][order].tobytes())
        if target is not None and r < len(target):
            out[i] = target[r]
    return out
