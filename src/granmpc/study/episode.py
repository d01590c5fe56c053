"""``granmpc run``: one closed-loop episode of any scenario file, its record, a figure and an animation.

Nothing here assumes the paper's robot: the positions are the scenario's ``position_coordinates``,
the obstacles are drawn by their kind (ellipse, box, polytope) in those coordinates, the position
bounds come from the measured model's state set, and the axes fit the data.  Output in ``DIR``:
``run.parquet`` (the study record, :class:`~granmpc.study.results.Run`), ``trajectory.png`` (the
real path, the obstacles at the last step, the plan of a chosen step with its robust tube
``x_nom ⊕ C Z``) and ``run.gif``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle, LinearRows, PolytopeObstacle
from ..errors import ScenarioError
from ..horizon import SegmentKind
from .figures import _plt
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
    """The state set's rows on one position coordinate, as lines."""
    X = scenario.sets[model.name][0]
    rows = LinearRows.from_set(X, model.nx)
    for n, lo, hi in zip(rows.N, rows.lower, rows.upper):
        nz = np.flatnonzero(n)
        if nz.size != 1 or model.state_names[nz[0]] not in names:
            continue
        axis = names.index(model.state_names[nz[0]])
        for b in (lo, hi):
            if np.isfinite(b):
                (ax.axvline if axis == 0 else ax.axhline)(b / n[nz[0]], color="k", lw=1.5)


def _tube(ax, ctrl, plan_positions: np.ndarray, names) -> None:
    """``x_nom ⊕ C Z`` at each robust step of a plan (outlines), if the first segment is robust."""
    from .figures import _support_outline

    if ctrl.Z is None:
        return
    m = ctrl.model
    C = np.eye(m.nx)[m.state_index(names)]
    outline = _support_outline(lambda th: ctrl.Z.support(th @ C))
    for p in plan_positions:
        ax.plot(*(p + outline).T, color="tab:green", lw=0.5, alpha=0.6)


def trajectory_figure(run: Run, scenario, ctrl, path, k: int | None = None):
    """The real path, the obstacles at step ``k`` (default: the last) and the plan made at ``k`` with its tube."""
    names = _check_plane(scenario)
    plt = _plt()
    k = run.steps - 1 if k is None else int(k)
    fig, ax = plt.subplots(figsize=(9, 4.5))
    _bounds(ax, scenario, ctrl.model, names)
    for ob in scenario.obstacles:
        if tuple(ob.coordinates) == names:
            patch = _obstacle_patch(ob, k, color="tab:blue", alpha=0.35, zorder=2)
            if patch is not None:
                ax.add_patch(patch)
            if isinstance(ob, EllipseObstacle) and np.any(ob.velocity != 0):
                trail = ob.centers(np.arange(run.steps + 1))
                ax.plot(*trail.T, color="tab:blue", lw=0.8, ls=":")
    p = run.positions()
    ax.plot(*p.T, color="tab:orange", lw=2, label="real path")
    if 0 <= k < len(run.robust_plans) and run.robust_plans[k] is not None and len(run.robust_plans[k]):
        ax.plot(*run.robust_plans[k].T, "-", color="tab:green", lw=1.5, label=f"robust plan (k = {k})")
        _tube(ax, ctrl, run.robust_plans[k], names)
    if 0 <= k < len(run.stochastic_plans) and run.stochastic_plans[k] is not None and len(run.stochastic_plans[k]):
        ax.plot(*run.stochastic_plans[k].T, "--", color="tab:purple", lw=1.5, label="stochastic plan")
    if scenario.target.size == 2:
        ax.plot(*scenario.target, "k*", ms=12, label="target")
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    _fit(fig, ax)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{scenario.name}: {run.method}, seed {run.seed}, {run.steps} steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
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


def episode_animation(run: Run, scenario, path, fps: int = 10) -> Path:
    """The path growing step by step, with the obstacles moving (GIF)."""
    names = _check_plane(scenario)
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter

    p = run.positions()
    fig, ax = plt.subplots(figsize=(8, 4))
    pad = 1.0
    ax.set_xlim(p[:, 0].min() - pad, p[:, 0].max() + pad)
    ax.set_ylim(p[:, 1].min() - pad, p[:, 1].max() + pad)
    _fit(fig, ax, autoscale=False)
    ax.set_xlabel(names[0])
    ax.set_ylabel(names[1])
    (line,) = ax.plot([], [], color="tab:orange", lw=2)
    patches = []

    def draw(k):
        for q in patches:
            q.remove()
        patches.clear()
        for ob in scenario.obstacles:
            if tuple(ob.coordinates) == names:
                q = _obstacle_patch(ob, k, color="tab:blue", alpha=0.35)
                if q is not None:
                    patches.append(ax.add_patch(q))
        line.set_data(p[: k + 1, 0], p[: k + 1, 1])
        ax.set_title(f"{scenario.name}: {run.method}, k = {k}")
        return [line, *patches]

    anim = FuncAnimation(fig, draw, frames=len(p), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return Path(path)


def run_episode(scenario, method: str, *, seed: int = 0, steps: int | None = None, out: str | Path = "run",
                tightening=None, animation: bool = True, log=print) -> dict:
    """Simulate one episode of ``method`` and write ``run.parquet``, ``trajectory.png`` (and ``run.gif``).

    ``tightening`` is a tightening mode of the paper's study (``paper``, ``paper-literal``) for the
    robot scenario; default: the scenario's own (computed) tightening.  Returns a small summary.
    """
    from .outcomes import violations
    from .paper import study_controller

    if method not in scenario.methods:
        raise ScenarioError(f"unknown method {method!r}; the scenario defines {sorted(scenario.methods)}")
    ctrl = (scenario.controller(method) if tightening is None else study_controller(scenario, method, tightening))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run = simulate_run(scenario, ctrl, method=method, seed=seed, max_steps=steps,
                       labels={"seed": seed, "tightening": str(tightening or "scenario")})
    wall = time.perf_counter() - t0
    run.to_frame().to_parquet(out / "run.parquet", index=False)
    made = [out / "run.parquet"]
    if len(scenario.positions) == 2:
        made.append(trajectory_figure(run, scenario, ctrl, out / "trajectory.png", k=min(run.steps - 1, 8)))
        if animation:
            made.append(episode_animation(run, scenario, out / "run.gif"))
    viol = violations(run.states, scenario, method)
    robust = [s for s in ctrl.horizon.segments if s.kind is SegmentKind.ROBUST]
    summary = {"method": method, "seed": seed, "steps": run.steps, "reached_target": bool(run.reached_target),
               "fallback_steps": int(run.fallback_steps), "relaxed_steps": int(run.relaxed_steps),
               "steps_violating_a_true_constraint": int(np.any(np.column_stack(list(viol.values())) > 0,
                                                               axis=1).sum()),
               "median_step_ms": float(1e3 * np.median(run.solve_time)), "wall_s": wall,
               "robust_segments": len(robust), "files": [str(f) for f in made]}
    log(f"{method}: {run.steps} steps, reached target: {run.reached_target}, fallback steps:"
        f" {run.fallback_steps}, relaxed steps: {run.relaxed_steps},"
        f" median step {summary['median_step_ms']:.2f} ms; wrote {', '.join(map(str, made))}")
    return summary
