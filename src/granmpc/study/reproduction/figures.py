"""Figures of the paper's study (its Figures 2-6, whose files are missing from the paper) and animations.

All figures are drawn from recorded runs (:class:`~granmpc.study.results.Run`), never from a live
controller, so they can be rebuilt from the Parquet files of a campaign.  The robust constraints
drawn in a step figure are the ones the controller enforces, built from the same tightening
object (:func:`robust_geometry`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...constraints import BoxObstacle, EllipseObstacle, LinearRows, PolytopeObstacle
from ...settings import EnlargementCoordinates, RobustObstacles, choice
from ..outcomes import first_box, measured_model, moving_obstacle
from ..plotting import pyplot, support_outline
from .config import METHODS
from .paper import study_tightening

__all__ = ["scenario_figure", "step_figure", "robust_geometry", "cost_figure", "solve_time_figure",
           "margin_sweep_figure", "animate_run", "COLORS", "LABELS"]

COLORS = {"granularity": "tab:orange", "single_rsmpc": "tab:purple", "single_rmpc": "tab:red"}
LABELS = {"granularity": "granularity R+SMPC", "single_rsmpc": "single-model R+SMPC",
          "single_rmpc": "single-model RMPC"}


def _landscape(ax, scenario, k: int | None = None, show_obstacle: bool = True):
    """Road, static box (true and robot-radius enlarged), target; the obstacle at step ``k``."""
    import matplotlib.patches as mp

    model = measured_model(scenario)
    X = scenario.sets[model.name][0]
    xname, yname = scenario.positions
    ix, iy = model.state_names.index(xname), model.state_names.index(yname)
    r = scenario.robot_radius
    lo, hi = X.lower[iy] - r, X.upper[iy] + r
    for y in (lo, hi):
        if np.isfinite(y):
            ax.axhline(y, color="k", lw=2)
    for ob in scenario.obstacles:
        if isinstance(ob, BoxObstacle):
            core_lo, core_hi = ob.lower + r, ob.upper - r  # the scenario's box margin is the robot radius
            if np.any(core_lo >= core_hi):
                core_lo, core_hi = ob.lower, ob.upper
            ax.add_patch(mp.Rectangle(core_lo, *(core_hi - core_lo), color="0.35", zorder=2))
            ax.add_patch(mp.Rectangle(ob.lower, *(ob.upper - ob.lower), fill=False, ec="0.35", ls="-", lw=0.8))
    if show_obstacle:
        ob = moving_obstacle(scenario)
        if ob is not None:
            c = ob.centers([0 if k is None else k])[0]
            ax.add_patch(mp.Circle(c, r, color="tab:blue", alpha=0.8, zorder=3))
            ax.add_patch(mp.Ellipse(c, *(2 * ob.semi_axes), fill=False, ec="tab:blue", ls="--", lw=1.5, zorder=3))
    xs = [float(scenario.initial_state[ix])]
    if scenario.target.size == 2:
        ax.plot(*scenario.target, marker="x", color="tab:green", ms=10, mew=2.5, zorder=4)
        xs.append(float(scenario.target[0]))
    ys = [float(scenario.initial_state[iy])] + ([float(scenario.target[1])] if scenario.target.size == 2 else [])
    lo = lo if np.isfinite(lo) else min(ys) - 3.0  # an open side: around the start and the target
    hi = hi if np.isfinite(hi) else max(ys) + 3.0
    ax.set_xlim(min(xs) - 1, max(xs) + 2)  # the robot: [-1, 21]
    ax.set_ylim(lo - 0.5, hi + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel(f"{xname} [m]" if xname != "px" else "$p_x$ [m]")
    ax.set_ylabel(f"{yname} [m]" if yname != "py" else "$p_y$ [m]")


def scenario_figure(scenario, path: str | Path) -> Path:
    """The setup (paper Fig. 2): robot, moving obstacle and its velocity, box, road, target."""
    import matplotlib.patches as mp

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(10, 3.2))
    _landscape(ax, scenario, 0)
    start = scenario.initial_state[measured_model(scenario).state_index(scenario.positions)]
    ax.add_patch(mp.Circle(start, scenario.robot_radius, color="tab:orange", zorder=3))
    ob = moving_obstacle(scenario)
    if ob is not None:
        c = ob.center
        ax.annotate("", c + 2.0 * ob.velocity / np.linalg.norm(ob.velocity), c,
                    arrowprops={"arrowstyle": "->", "color": "tab:blue", "lw": 2})
        ax.text(c[0], c[1] - 0.85, f"moving obstacle, $v_x$ = {ob.velocity[0]:g} m/s", ha="center", fontsize=8)
    ax.text(start[0], start[1] - 0.85, "robot (start)", ha="center", fontsize=8)
    ax.text(*(scenario.target + [0, 0.35]), "target", ha="center", fontsize=8, color="tab:green")
    box = first_box(scenario)
    if box is not None:
        ax.text(*((box.lower + box.upper) / 2), "static box", ha="center", va="center", color="w", fontsize=8,
                zorder=5)
    axes = f"a = b = {ob.semi_axes[0]:g}" if ob is not None and np.ptp(ob.semi_axes) == 0 else "semi-axes"
    ax.set_title(f"Simulation scenario (paper Section 4.1); dashed: safety ellipse {axes}")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def _obstacle_support(ob, k: int):
    """Support function ``h_O(θ)`` of an obstacle's region at step ``k`` (directions (m, d) -> (m,))."""
    if isinstance(ob, EllipseObstacle):
        c = ob.centers([k])[0]
        return lambda th: th @ c + np.linalg.norm(th * ob.semi_axes, axis=1)
    if isinstance(ob, BoxObstacle):
        mid, half = (ob.lower + ob.upper) / 2, (ob.upper - ob.lower) / 2
        return lambda th: th @ mid + np.abs(th) @ half
    if isinstance(ob, PolytopeObstacle):
        from scipy.optimize import linprog

        def h(th):
            return np.array([-linprog(-d, A_ub=ob.H, b_ub=ob.h, bounds=[(None, None)] * ob.dim,
                                      method="highs").fun for d in th])

        return h
    raise TypeError(f"no support function for a {type(ob).__name__}")  # pragma: no cover


def _robust_region(ob, tt, model, mode: RobustObstacles, enlarge: EnlargementCoordinates, k: int) -> np.ndarray:
    """Outline of the region the nominal position must avoid, as the controller tightens ``ob``.

    A given tightened obstacle (the paper's modes) is used as it is; in ``enlarge`` mode the
    obstacle enlarged by ``max ||z||``; otherwise (``support``) ``O ⊕ (-C Z)``, whose support
    function is ``h_O(θ) + h_{CZ}(-θ)``: the halfspace ``n·p <= c`` of ``O`` is tightened by ``h_{CZ}(n)``.
    """
    given = (tt.obstacles or {}).get(ob.name)
    if given is not None:
        return support_outline(_obstacle_support(given, k))
    idx = model.state_index(ob.coordinates)
    if mode is RobustObstacles.ENLARGE:
        return support_outline(_obstacle_support(tt.enlarged_obstacle(ob, idx, enlarge), k))
    h_O, margin = _obstacle_support(ob, k), tt.position_margin(np.eye(model.nx)[idx])
    return support_outline(lambda th: h_O(th) + margin(-th))


def _geometry_context(scenario, tightening: str, margin: float, method: str):
    """What the robust outlines of a tightening mode are drawn from (computed once per run): the tightening object
    the controller of ``method`` uses, the obstacle modes, and the tightened bounds of the second position."""
    model = measured_model(scenario, method)
    tt = study_tightening(scenario, tightening, None if np.isnan(margin) else margin, model=model.name)
    if tt is None:
        tt = scenario.tube(model.name)
    mode = choice(RobustObstacles, scenario.tightening.get("robust_obstacles", RobustObstacles.SUPPORT),
                  "robust_obstacles")
    enlarge = choice(EnlargementCoordinates,
                     scenario.tightening.get("enlargement_coordinates", EnlargementCoordinates.STATE),
                     "enlargement_coordinates")
    rows, lo, hi = tt.state_rows(LinearRows.from_set(scenario.sets[model.name][0], model.nx))
    e_y = np.eye(model.nx)[model.state_names.index(scenario.positions[1])]
    on_y = [i for i in range(rows.count) if np.array_equal(rows.N[i], e_y)]
    bounds = [float(v) for i in on_y for v in (lo[i], hi[i]) if np.isfinite(v)]
    obstacles = [ob for ob in scenario.obstacles if set(ob.coordinates) <= set(model.state_names)]
    return (lambda k: [_robust_region(ob, tt, model, mode, enlarge, k) for ob in obstacles]), bounds


def robust_geometry(scenario, tightening: str, margin: float, method: str, k: int):
    """Robust obstacle regions (outlines) at step ``k`` and tightened bounds of the second position coordinate
    (``p_y``) of a tightening mode.

    Drawn from the tightening object the controller of ``method`` uses: the mode's
    (:func:`~granmpc.study.reproduction.paper.study_tightening`) or, for ``computed``, the scenario's tube set.
    """
    regions, bounds = _geometry_context(scenario, tightening, margin, method)
    return regions(k), bounds


def step_figure(run, scenario, k: int, path: str | Path | None = None, ax=None, title: str | None = None):
    """One step of a run (paper Figs. 3 and 4).

    Past positions orange; planned robust trajectory (predicted from the measured state under the
    tube feedback, d = 0) red circles; planned stochastic trajectory purple asterisks; robust
    constraints at the current obstacle position dotted red; safety ellipse of the obstacle dashed blue.
    """
    import matplotlib.patches as mp

    plt = pyplot()
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(10, 3.4))
    k = int(min(k, run.steps - 1))
    _landscape(ax, scenario, k)
    regions, bounds = robust_geometry(scenario, str(run.labels.get("tightening", "computed")),
                                       float(run.labels.get("ellipse_margin", np.nan)), run.method, k)
    for poly in regions:
        ax.add_patch(mp.Polygon(poly, closed=True, fill=False, ec="tab:red", ls=":", lw=1.5, zorder=3))
    for y in bounds:
        ax.axhline(y, color="tab:red", ls=":", lw=1.2)
    p = run.positions()
    ax.plot(p[: k + 1, 0], p[: k + 1, 1], "o-", color="tab:orange", ms=3, lw=1, zorder=4, label="past steps")
    ax.add_patch(mp.Circle(p[k], scenario.robot_radius, fill=False, ec="tab:orange", lw=1.2, zorder=4))
    if k < len(run.robust_predictions) and run.robust_predictions[k].size:
        q = run.robust_predictions[k]
        ax.plot(q[:, 0], q[:, 1], "o", mfc="none", color="tab:red", ms=5, zorder=5, label="planned robust")
    if k < len(run.stochastic_plans) and run.stochastic_plans[k].size:
        q = run.stochastic_plans[k]
        ax.plot(q[:, 0], q[:, 1], "*", color="tab:purple", ms=6, zorder=5, label="planned stochastic")
    ax.set_title(title or f"{LABELS.get(run.method, run.method)}, step k = {k} (run {run.labels.get('run', '')},"
                 f" {run.status[k]})", fontsize=10)
    ax.legend(loc="lower right", fontsize=7, ncol=3)
    if own:
        fig.tight_layout()
        fig.savefig(path, dpi=130)
        plt.close(fig)
        return Path(path)
    return ax


def _per_step(runs, values, limit):
    M = np.full((len(runs), limit), np.nan)
    for i, v in enumerate(values):
        n = min(limit, len(v))
        M[i, :n] = v[:n]
    return M


def cost_figure(runs_by_method: dict, padded_costs: dict, path, limit: int) -> Path:
    """Mean stage cost per step over the runs (paper Fig. 5): above, each method's mean on a log scale (the costs
    span orders of magnitude from the start to the target); below, each method's mean minus granularity R+SMPC's,
    where curves that coincide above come apart."""
    plt = pyplot()
    fig, (ax, dx) = plt.subplots(2, 1, figsize=(7, 5.2), sharex=True, height_ratios=(3, 2))
    means = {m: np.nanmean(_per_step(runs_by_method[m], padded_costs[m], limit), axis=0)
             for m in METHODS if runs_by_method.get(m)}
    ref = "granularity" if "granularity" in means else next(iter(means))
    for m, mean in means.items():
        style = dict(color=COLORS[m], label=LABELS[m], lw=3 if m == ref else 1.6,
                     ls="--" if m == "single_rsmpc" else "-")
        ax.plot(np.arange(limit), mean, **style)
        dx.plot(np.arange(limit), mean - means[ref], **style)
    ax.set_yscale("log")
    dx.axhline(0.0, color="k", lw=0.6)
    dx.set_ylabel(f"minus {LABELS[ref]}")
    dx.grid(alpha=0.3)
    return _finish(plt, fig, ax, path, r"mean $l(x_k, u_k)$",
                   f"Cost comparison ({len(next(iter(runs_by_method.values())))} runs per method)", xaxis=dx)


def _finish(plt, fig, ax, path, ylabel: str, title: str, xaxis=None) -> Path:
    """Shared axes and saving of the per-step figures (``xaxis``: the axes that carry the step label)."""
    (xaxis or ax).set_xlabel("step k")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def solve_time_figure(runs_by_method: dict, path, limit: int) -> Path:
    """Per-step solve time normalised by the mean of single-model R+SMPC; dashed means (paper Fig. 6)."""
    plt = pyplot()
    base = np.mean(np.concatenate([r.solve_time for r in runs_by_method["single_rsmpc"]]))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for m in METHODS:
        if not runs_by_method.get(m):
            continue
        M = _per_step(runs_by_method[m], [r.solve_time for r in runs_by_method[m]], limit)
        active = np.isfinite(M).any(axis=0)  # steps some run reached (runs stop at the target)
        mean_k = np.nansum(M[:, active], axis=0) / np.isfinite(M[:, active]).sum(axis=0)
        ax.plot(np.arange(limit)[active], mean_k / base, color=COLORS[m], label=LABELS[m], lw=1.2)
        mean = np.mean(np.concatenate([r.solve_time for r in runs_by_method[m]])) / base
        ax.axhline(mean, color=COLORS[m], ls="--", lw=1.2)
    return _finish(plt, fig, ax, path, "solve time / mean of single-model R+SMPC",
                   f"Computational effort (base: {base * 1e3:.2f} ms per step)")


def margin_sweep_figure(table: list[dict], path, band: list[float], chosen: float | None, literal: float,
                        computed: float) -> Path:
    """Pass rate of each method against the robust ellipse margin."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    style = {"granularity": ("o", "-", 9), "single_rsmpc": ("s", "--", 6), "single_rmpc": ("^", ":", 6)}
    for m in METHODS:
        rows = [d for d in table if d["method"] == m]
        mk, ls, ms = style[m]
        ax.plot([d["margin"] for d in rows], [d["pass_rate"] for d in rows], marker=mk, ls=ls, ms=ms, mfc="none",
                mew=1.5, color=COLORS[m], label=LABELS[m])
    for b in band:
        ax.axvspan(b - 0.02, b + 0.02, color="tab:green", alpha=0.2, lw=0)
    ax.axvline(literal, color="k", ls="--", lw=1)
    ax.text(literal, 1.04, "published 1.10", ha="right", fontsize=8)
    ax.axvline(computed, color="0.4", ls=":", lw=1)
    ax.text(computed, 1.04, "computed from D", ha="left", fontsize=8)
    if chosen is not None:
        ax.axvline(chosen, color="tab:green", lw=1.5)
        ax.text(chosen, -0.12, f"default {chosen:g}", ha="center", fontsize=8, color="tab:green")
    ax.set_ylim(-0.18, 1.1)
    ax.set_xlabel("robust ellipse margin (semi-axis - 1) [m]")
    ax.set_ylabel("share of runs passed")
    runs = table[0]["runs"] if table else 0
    ax.set_title(f"Margin sweep ({runs} runs per point; green: both R+SMPC pass, RMPC never)", fontsize=10)
    ax.legend(fontsize=8, loc="center right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return Path(path)


def animate_run(run, scenario, path, fps: int = 10, every: int = 1) -> Path:
    """GIF of one run: the robot, its plans and the obstacle, step by step (the content of :func:`step_figure`).

    The static scene (road, box, target, tightened bounds, axes) is drawn once; each frame restores it and
    draws only what moves (the obstacle and its robust outline, the past path, the robot, the plans, the
    title) — blitting, about ten times faster than drawing every frame anew.  Pillow writes the GIF.
    """
    import matplotlib.patches as mp
    from PIL import Image

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 2.8), dpi=70)
    _landscape(ax, scenario, None, show_obstacle=False)
    regions, bounds = _geometry_context(scenario, str(run.labels.get("tightening", "computed")),
                                        float(run.labels.get("ellipse_margin", np.nan)), run.method)
    for y in bounds:
        ax.axhline(y, color="tab:red", ls=":", lw=1.2)
    dyn = _Moving(ax, scenario, mp)
    ax.legend(handles=dyn.legend, loc="lower right", fontsize=7, ncol=3)
    title = ax.set_title(" ", fontsize=10)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    p = run.positions()
    frames = []
    for k in range(0, run.steps, every):
        fig.canvas.restore_region(background)
        title.set_text(f"{LABELS.get(run.method, run.method)}: t = {k * scenario.dt:.1f} s")
        for artist in dyn.update(run, p, k, regions(k)) + [title]:
            artist.set_visible(True)
            fig.draw_artist(artist)
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3]).quantize(colors=128))
    plt.close(fig)
    if frames:
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return Path(path)


class _Moving:
    """The artists of an animation frame that move (created once, updated per step)."""

    def __init__(self, ax, scenario, mp):
        self.scenario, self.ax, self.mp = scenario, ax, mp
        r = scenario.robot_radius
        ob = moving_obstacle(scenario)
        self.obstacle = ob
        self.body = ax.add_patch(mp.Circle((0, 0), r, color="tab:blue", alpha=0.8, zorder=3, animated=True))
        self.safety = ax.add_patch(mp.Ellipse((0, 0), *(2 * ob.semi_axes), fill=False, ec="tab:blue", ls="--",
                                              lw=1.5, zorder=3, animated=True)) if ob is not None else None
        (self.past,) = ax.plot([], [], "o-", color="tab:orange", ms=3, lw=1, zorder=4, animated=True,
                               label="past steps")
        self.robot = ax.add_patch(mp.Circle((0, 0), r, fill=False, ec="tab:orange", lw=1.2, zorder=4, animated=True))
        (self.robust,) = ax.plot([], [], "o", mfc="none", color="tab:red", ms=5, zorder=5, animated=True,
                                 label="planned robust")
        (self.stochastic,) = ax.plot([], [], "*", color="tab:purple", ms=6, zorder=5, animated=True,
                                     label="planned stochastic")
        self.outlines: list = []
        self.legend = [self.past, self.robust, self.stochastic]

    def update(self, run, p: np.ndarray, k: int, regions) -> list:
        out = [self.past, self.robot, self.robust, self.stochastic]
        if self.obstacle is not None:
            c = self.obstacle.centers([k])[0]
            self.body.center, self.safety.center = c, c
            out += [self.body, self.safety]
        while len(self.outlines) < len(regions):
            self.outlines.append(self.ax.add_patch(self.mp.Polygon(np.zeros((3, 2)), closed=True, fill=False,
                                                                   ec="tab:red", ls=":", lw=1.5, zorder=3,
                                                                   animated=True)))
        for patch, poly in zip(self.outlines, regions):
            patch.set_xy(poly)
        out += self.outlines[: len(regions)]
        self.past.set_data(p[: k + 1, 0], p[: k + 1, 1])
        self.robot.center = p[k]
        for line, plans in ((self.robust, run.robust_predictions), (self.stochastic, run.stochastic_plans)):
            q = plans[k] if k < len(plans) and plans[k].size else np.zeros((0, 2))
            line.set_data(q[:, 0], q[:, 1])
        return out

