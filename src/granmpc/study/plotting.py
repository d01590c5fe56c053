"""What every figure of the engine shares: a headless pyplot, set outlines, one colour per method."""

from __future__ import annotations

import numpy as np

__all__ = ["pyplot", "support_outline", "method_color", "OUTLINE_DIRECTIONS"]

#: directions of the tangent lines that outline a convex set given by its support function
OUTLINE_DIRECTIONS = 180

_CYCLE = ("tab:orange", "tab:red", "tab:purple", "tab:blue", "tab:green", "tab:brown", "tab:pink", "tab:olive")


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg back-end (figures are files, never windows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def method_color(index: int) -> str:
    """The colour of the ``index``-th method of a figure (a fixed cycle, so a method keeps its colour)."""
    return _CYCLE[index % len(_CYCLE)]


def support_outline(support, n: int = OUTLINE_DIRECTIONS) -> np.ndarray:
    """Vertices ``(n, 2)`` of ``∩_i {p : θ_i·p <= h(θ_i)}`` for ``n`` unit directions ``θ_i``.

    Consecutive tangent lines ``θ_i·p = h(θ_i)`` and ``θ_{i+1}·p = h(θ_{i+1})`` meet at a vertex of
    the polygon that circumscribes the convex set with support function ``h``.
    """
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    th = np.column_stack([np.cos(t), np.sin(t)])
    h = np.asarray(support(th), dtype=float)
    th2, h2 = np.roll(th, -1, axis=0), np.roll(h, -1)
    det = th[:, 0] * th2[:, 1] - th[:, 1] * th2[:, 0]  # sin of the angle step
    return np.column_stack([(h * th2[:, 1] - h2 * th[:, 1]) / det, (th[:, 0] * h2 - th2[:, 0] * h) / det])
