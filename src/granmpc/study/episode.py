"""``granmpc run``: one closed-loop episode of any scenario file, its record, a figure and an animation.

Nothing here assumes the paper's robot: the positions are the scenario's ``position_coordinates``,
the obstacles are drawn by their kind (ellipse, box, polytope) in those coordinates, the position
bounds come from the measured model's state set, and the axes fit the data.  Output in ``DIR``:
``run.parquet`` (the study record, :class:`~granmpc.study.results.Run`), ``trajectory.png`` (the
real path, the obstacles — a moving one along time, filled where it was when the path came nearest it —, the
state bounds, the plan of a chosen step with its robust tube ``x_nom ⊕ C Z``) and ``run.gif``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle, LinearRows, PolytopeObstacle
from ..errors import ScenarioError
from ..horizon import SegmentKind
from .plotting import pyplot, support_outline
from .results import Run, simulate_run

__all__ = ["run_episode", "trajectory_figure", "episode_animation"]


def _check_plane(scenario) -> tuple[str, str]:
    if len(scenario.positions) != 2:
        raise ScenarioError(f"{scenario.source}: the trajectory figure needs two position coordinates; the"
                            f" scenario has {list(scenario.positions)} ('scenario.position_coordinates')")
    return tuple(scenario.positions)


def _obstacle_patch(ob, k: int, **style):
    """A matplotlib patch of an obstacle at step ``k`` (ellipse, box, or a polytope in the plane)."""
    import matplotlib.patches as mp

    if isinstance(ob, EllipseObstacle):
        c = ob.centers([k])[0]
        return mp.Ellipse(c, 2 * ob.semi_axes[0], 2 * ob.semi_axes[1], **style)
    if isinstance(ob, BoxObstacle):
        return mp.Rectangle(ob.lower, *(ob.upper - ob.lower), **style)
    if isinstance(ob, PolytopeObstacle):
        from scipy.spatial import HalfspaceIntersection

        centre, _ = ob.frame([k])
        hs = HalfspaceIntersection(np.column_stack([ob.H, -ob.h]), centre[0])
        pts = hs.intersections
        order = np.argsort(np.arctan2(*(pts - pts.mean(axis=0)).T[::-1]))
        return mp.Polygon(pts[order], **style)
    return None


def _bounds(ax, scenario, model, names) -> None:
    """The state set's rows on one position coordinate, as lines (one legend entry)."""
    X = scenario.sets[model.name][0]
    rows = LinearRows.from_set(X, model.nx)
    label = "state bounds"
    for n, lo, hi in zip(rows.N, rows.lower, rows.upper):
        nz = np.flatnonzero(n)
        if nz.size != 1 or model.state_names[nz[0]] not in names:
            continue
        axis = names.index(model.state_names[nz[0]])
        for b in (lo, hi):
            if np.isfinite(b):
                (ax.axvline if axis == 0 else ax.axhline)(b / n[nz[0]], color="k", lw=1.5, label=label)
                label = None


def _tube(ax, ctrl, plan_positions: np.ndarray, names) -> None:
    """``x_nom ⊕ C Z`` at each robust step of a plan (outlines, one legend entry), if the first segment is robust
    (the growing tightening: ``F_i`` at step ``i``)."""

    if ctrl.Z is None:
        return
    m = ctrl.model
    C = np.eye(m.nx)[m.state_index(names)]
    tt = ctrl.qp.tightening.get(0)
    growing = tt is not None and tt.growing
    for i, p in enumerate(plan_positions):
        Z = tt.sets[min(i, len(tt.sets) - 1)] if growing else ctrl.Z
        outline = support_outline(lambda th, Z=Z: Z.support(th @ C))
        ax.plot(*(p + outline).T, color="tab:green", lw=0.5, alpha=0.6,
                label=None if i else ("reachable error sets F_i around the plan" if growing else "tube x̄ ⊕ Z"))


def _axis_labels(ax, scenario, model, names) -> None:
    """The position coordinates' names with their units where the scenario gives them (``units`` of the model)."""
    units = scenario.units.get(model.name, {}) if hasattr(scenario, "units") else {}
    ax.set_xlabel(f"{names[0]} [{units[names[0]]}]" if names[0] in units else names[0])
    ax.set_ylabel(f"{names[1]} [{units[names[1]]}]" if names[1] in units else names[1])


def _closest_approach(ob, p: np.ndarray) -> int:
    """The step at which the real path ``p`` (positions per step) comes nearest the obstacle's centre."""
    centres, _ = ob.frame(np.arange(len(p)))
    return int(np.argmin(np.linalg.norm(p - centres, axis=1)))


def _obstacles(ax, scenario, names, p: np.ndarray) -> None:
    """Every obstacle in the plane, labelled: a static one as it is; a moving one along time (faded outlines every
    few steps, its track) and filled where it was when the path came nearest it, with the path's own position then."""
    steps = len(p)
    for ob in scenario.obstacles:
        if tuple(ob.coordinates) != names:
            continue
        moving = isinstance(ob, EllipseObstacle) and np.any(ob.velocity != 0)
        if not moving:
            patch = _obstacle_patch(ob, 0, color="tab:blue", alpha=0.35, zorder=2, label=ob.name)
            if patch is not None:
                ax.add_patch(patch)
            continue
        kc = _closest_approach(ob, p)
        times = np.unique(np.linspace(0, steps - 1, 7).astype(int))
        for k in times:  # (fainter the earlier; the legend shows the latest)
            ax.add_patch(_obstacle_patch(ob, int(k), fill=False, ec="tab:blue", lw=0.8, alpha=0.15 + 0.5 * k / steps,
                                         zorder=2, label=f"{ob.name} at k = {', '.join(map(str, times))}"
                                         if k == times[-1] else None))
        ax.plot(*ob.centers(np.arange(steps)).T, color="tab:blue", lw=0.8, ls=":")
        ax.add_patch(_obstacle_patch(ob, kc, color="tab:blue", alpha=0.45, zorder=3,
                                     label=f"{ob.name} at k = {kc}, the closest approach"))
        ax.plot(*p[kc], "o", color="tab:orange", mec="k", ms=6, zorder=5, label=f"position at k = {kc}")


def trajectory_figure(run: Run, scenario, ctrl, path, k: int | None = None):
    """The real path, the obstacles (a moving one along time and where it was at the path's closest approach), the
    state bounds and the plan made at step ``k`` (default: the last) with its tube, every drawn set in the legend."""
    names = _check_plane(scenario)
    plt = pyplot()
    k = run.steps - 1 if k is None else int(k)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    _bounds(ax, scenario, ctrl.model, names)
    p = run.positions()
    _obstacles(ax, scenario, names, p)
    ax.plot(*p.T, color="tab:orange", lw=2, label="real path")
    if 0 <= k < len(run.robust_plans) and run.robust_plans[k] is not None and len(run.robust_plans[k]):
        ax.plot(*run.robust_plans[k].T, "-", color="tab:green", lw=1.5, label=f"robust plan (k = {k})")
        _tube(ax, ctrl, run.robust_plans[k], names)
    if 0 <= k < len(run.stochastic_plans) and run.stochastic_plans[k] is not None and len(run.stochastic_plans[k]):
        ax.plot(*run.stochastic_plans[k].T, "--", color="tab:purple", lw=1.5, label="stochastic plan")
    if scenario.target.size == 2:
        ax.plot(*scenario.target, "k*", ms=12, label="target")
    _axis_labels(ax, scenario, ctrl.model, names)
    _fit(fig, ax)
    w, h = fig.get_size_inches()
    fig.set_size_inches(w + 3.4, max(h, 3.2))  # the legend beside the axes, not over the scene
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)
    ax.set_title(f"{scenario.name}: {run.method}, seed {run.seed}, {run.steps} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120, bbox_inches="tight")  # nothing clipped: the axis labels and the legend beside
    plt.close(fig)
    return Path(path)


def _fit(fig, ax, autoscale: bool = True, width: float = 10.0) -> None:
    """Equal axis scales with the figure's height fitted to the data; for a long, narrow scene (a road: height
    under a sixth of the width) the scales differ instead, and the axis label says so."""
    if autoscale:
        ax.relim()
        ax.autoscale_view()
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    ratio = (y1 - y0) / max(x1 - x0, 1e-12)
    if ratio < 1 / 6:
        fig.set_size_inches(width, 4.0)
        ax.set_ylabel(f"{ax.get_ylabel()} (scale ≠ {ax.get_xlabel()})")
        return
    fig.set_size_inches(width, float(np.clip(width * ratio + 1.2, 2.5, 8.0)))
    ax.set_aspect("equal", adjustable="box")


def episode_animation(run: Run, scenario, path, fps: int = 10, ctrl=None) -> Path:
    """The path growing step by step with the obstacles moving, and at each step the plan made there (robust and
    stochastic parts, with the tube around the robust part where ``ctrl`` is given), the target and the state
    bounds, on axes that hold all of them (GIF)."""
    names = _check_plane(scenario)
    plt = pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    p = run.positions()
    fig, ax = _animation_axes(run, scenario, names, p, ctrl, plt)
    (line,) = ax.plot([], [], color="tab:orange", lw=2, label="real path")
    (robust,) = ax.plot([], [], "-", color="tab:green", lw=1.5, label="robust plan")
    (stoch,) = ax.plot([], [], "--", color="tab:purple", lw=1.5, label="stochastic plan")
    drawn: list = []
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)
    w, h = fig.get_size_inches()
    fig.set_size_inches(w + 2.4, max(h, 3.0))

    def plan(parts, k):
        return parts[k] if k < len(parts) and parts[k] is not None and len(parts[k]) else np.zeros((0, 2))

    def draw(k):
        for q in drawn:
            q.remove()
        drawn.clear()
        for ob in scenario.obstacles:
            if tuple(ob.coordinates) == names:
                q = _obstacle_patch(ob, k, color="tab:blue", alpha=0.35)
                if q is not None:
                    drawn.append(ax.add_patch(q))
        line.set_data(p[: k + 1, 0], p[: k + 1, 1])
        r, st = plan(run.robust_plans, k), plan(run.stochastic_plans, k)
        robust.set_data(*r.T) if r.size else robust.set_data([], [])
        stoch.set_data(*st.T) if st.size else stoch.set_data([], [])
        if ctrl is not None and r.size:
            before = len(ax.lines)
            _tube(ax, ctrl, r, names)
            drawn.extend(ax.lines[before:])
        ax.set_title(f"{scenario.name}: {run.method}, k = {k}")
        return [line, robust, stoch, *drawn]

    ax.set_title(f"{scenario.name}: {run.method}, k = 0")  # (a title before the layout, which keeps room for it)
    fig.tight_layout()
    anim = FuncAnimation(fig, draw, frames=len(p), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return Path(path)


def _animation_axes(run: Run, scenario, names, p: np.ndarray, ctrl, plt):
    """The animation's fixed parts: the state bounds, the target, the whole path faint, on limits that hold them and
    every position the obstacles take."""
    fig, ax = plt.subplots(figsize=(8, 4))
    model = ctrl.model if ctrl is not None else scenario.horizon(run.method).segments[0].model
    _bounds(ax, scenario, model, names)
    if scenario.target.size == 2:
        ax.plot(*scenario.target, "k*", ms=12, label="target")
    ax.plot(*p.T, color="tab:orange", lw=0.8, alpha=0.25)  # (the whole path, faint: it sets the axes too)
    for ob in scenario.obstacles:  # (every position the obstacles take, for the axes' limits only)
        if tuple(ob.coordinates) == names:
            for k in (0, len(p) - 1):
                q = _obstacle_patch(ob, k, alpha=0.0)
                if q is not None:
                    ax.add_patch(q)
    _fit(fig, ax)
    ax.set_autoscale_on(False)
    _axis_labels(ax, scenario, model, names)
    return fig, ax


def run_episode(scenario, method: str, *, seed: int = 0, steps: int | None = None, out: str | Path = "run",
                controller=None, animation: bool = True, log=print) -> dict:
    """Simulate one episode of ``method`` and write ``run.parquet``, ``trajectory.png`` (and ``run.gif``).

    ``controller``: the controller to run (default: the scenario's own, :meth:`Scenario.controller
    <granmpc.study.scenario.Scenario.controller>`); a study built on the engine passes its own.  Returns a small
    summary.
    """
    from .outcomes import violations

    if method not in scenario.methods:
        raise ScenarioError(f"unknown method {method!r}; the scenario defines {sorted(scenario.methods)}")
    ctrl = scenario.controller(method) if controller is None else controller
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run = simulate_run(scenario, ctrl, method=method, seed=seed, max_steps=steps,
                       labels={"seed": seed})
    wall = time.perf_counter() - t0
    from .lock import writing

    with writing(out / "run.parquet"):
        run.to_frame().to_parquet(out / "run.parquet", index=False)
    made = [out / "run.parquet"]
    if len(scenario.positions) == 2:
        made.append(trajectory_figure(run, scenario, ctrl, out / "trajectory.png", k=min(run.steps - 1, 8)))
        if animation:
            made.append(episode_animation(run, scenario, out / "run.gif", ctrl=ctrl))
    viol = violations(run.states, scenario, method)
    robust = [s for s in ctrl.horizon.segments if s.kind is SegmentKind.ROBUST]
    summary = {"method": method, "seed": seed, "steps": run.steps, "reached_target": bool(run.reached_target),
               "fallback_steps": int(run.fallback_steps), "relaxed_steps": int(run.relaxed_steps),
               "steps_violating_a_true_constraint": int(np.any(np.column_stack(list(viol.values())) > 0,
                                                               axis=1).sum()),
               "median_step_ms": float(1e3 * np.median(run.solve_time)), "wall_s": wall,
               "robust_segments": len(robust), "files": [str(f) for f in made]}
    log(f"{method}: {run.steps} steps, reached target: {run.reached_target}, fallback steps:"
        f" {run.fallback_steps}, relaxed steps: {run.relaxed_steps}, steps violating a true constraint:"
        f" {summary['steps_violating_a_true_constraint']},"
        f" median step {summary['median_step_ms']:.2f} ms; wrote {', '.join(map(str, made))}")
    return summary
