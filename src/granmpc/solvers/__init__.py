"""QP back-ends behind one small interface.

A back-end is set up once with a sparse problem

    minimise ½ xᵀ P x + qᵀ x   subject to   l <= A x <= u

and afterwards only receives new numbers for ``q``, ``l``, ``u`` and the non-zeros of ``A`` (same
pattern).  :class:`OSQPBackend` is the default (OSQP updates its KKT factorisation in place);
:class:`ClarabelBackend` (extra ``granmpc[clarabel]``) re-solves from scratch and serves as an
independent check.
"""

from __future__ import annotations

from .base import QPBackend, QPResult, QPStatus, make_backend
from .osqp_backend import OSQPBackend

__all__ = ["QPBackend", "QPResult", "QPStatus", "OSQPBackend", "make_backend"]
