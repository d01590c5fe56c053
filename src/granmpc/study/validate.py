"""``granmpc validate``: check a scenario file and print what the method computes from it, without running.

For every model: its size, the spectral radius of ``Phi = A - B K``, its state and input sets (the
projected ones where the file says ``project_constraints_from``); for a model with a disturbance the
tube set ``Z`` (Minkowski terms ``s``, ``alpha``, ``epsilon``, the support along each state).  For every
method: its segments (model, kind, steps, first step), each robust segment's tightened state and input
bounds (``X ⊖ Z``, ``U ⊖ (−K Z)``, paper eq. (10)), each stochastic segment's covariance at its
first step (paper eq. (14), ``Σ`` at the switch) and the size of the method's QP.  The initial state is checked:
inside ``X``, outside every obstacle's true geometry at ``k = 0``, and a plan of its own for every method
(:func:`start_problems`; the command exits 1 when one fails).  A file the loader refuses is an error naming its
key (exit 2 on the command line).
"""

from __future__ import annotations

import numpy as np

from ..constraints import LinearRows
from ..horizon import SegmentKind
from ..models import LinearModel
from ..tightening import initial_set_size
from .tightening_report import named_bounds

__all__ = ["validate", "format_validation"]


def _bounds(S, names) -> dict:
    if S is None:
        return {}
    rows = LinearRows.from_set(S, len(names))
    return named_bounds(rows.N, rows.lower, rows.upper, names)


def _model_entry(scenario, name: str) -> dict:
    m = scenario.models[name]
    X, U, R = scenario.sets[name]
    out = {"kind": "linear" if isinstance(m, LinearModel) else "gaussian", "states": list(m.state_names),
           "inputs": list(m.input_names), "spectral_radius_Phi": float(np.max(np.abs(np.linalg.eigvals(m.Phi)))),
           "state_set": _bounds(X, m.state_names), "input_set": _bounds(U, m.input_names),
           "input_rate_set": _bounds(R, m.input_names)}
    if getattr(m, "disturbance", None) is not None:
        tube = scenario.tube(name)
        res = tube.rpi
        kind, size = initial_set_size(tube.Z)
        out["tube"] = {"s": int(res.s), "alpha": float(res.alpha), "epsilon": float(res.epsilon),
                       "support_along_states": dict(zip(m.state_names, np.round(tube.Z.support(np.eye(m.nx)),
                                                                                 6).tolist())),
                       "set": "reduced" if tube.reduced is not None else "exact", "initial_constraint": {kind: size},
                       "choice": tube.choice or f"{scenario.tightening.get('tube_set', 'auto')} (pinned)"}
    if hasattr(m, "noise_cov"):
        out["noise_cov_diagonal"] = np.diag(m.noise_cov).round(6).tolist()
    return out


def _segment_entry(ctrl, j: int) -> dict:
    seg, start = ctrl.horizon.segments[j], ctrl.horizon.starts[j]
    m = seg.model
    out = {"model": m.name, "kind": str(seg.kind), "steps": seg.steps, "first_step": int(start)}
    if seg.kind is SegmentKind.ROBUST:
        tt = ctrl.tightening[j]
        X = LinearRows.from_set(seg.state_set, m.nx)
        U = LinearRows.from_set(seg.input_set, m.nu)
        (Xr, xlo, xhi), (Ur, ulo, uhi) = tt.state_rows(X), tt.input_rows(U, m.gain)
        if tt.growing:  # per-step bounds: the segment's last (tightest) step, and the rule
            xlo, xhi, ulo, uhi = xlo[-1], xhi[-1], ulo[-1], uhi[-1]
            out["tightening"] = tt.choice + "; the bounds below: the segment's last step"
        out["tightened_state_bounds"] = named_bounds(Xr.N, xlo, xhi, m.state_names, 6)
        out["tightened_input_bounds"] = named_bounds(Ur.N, ulo, uhi, m.input_names, 6)
    else:
        S = ctrl.qp.covariances[j][0]
        out["covariance_at_first_step_diagonal"] = np.diag(S).round(6).tolist()
        out["risk"] = float(ctrl.horizon.segment_risk(j))
    return out


def start_problems(scenario, controllers: dict) -> list[str]:
    """What is wrong with the scenario's initial state, one sentence each (empty: nothing): a coordinate outside
    the measured model's state set ``X``, a position inside an obstacle's true geometry at ``k = 0``, a method
    that makes no plan of its own from it (its first step's status)."""
    from .outcomes import measured_model

    x0, out = scenario.initial_state, []
    model = measured_model(scenario)
    X = scenario.sets[model.name][0]
    if X is not None:
        rows = LinearRows.from_set(X, model.nx)
        v = rows.N @ x0
        for i in np.flatnonzero((v < rows.lower - 1e-9) | (v > rows.upper + 1e-9)):
            (j,) = np.flatnonzero(rows.N[i]) if np.count_nonzero(rows.N[i]) == 1 else (None,)
            what = f"state {model.state_names[j]!r} = {x0[j]:g}" if j is not None else f"row {i} of X"
            out.append(f"the initial state is outside X: {what} not in [{rows.lower[i]:g}, {rows.upper[i]:g}]")
    for ob in scenario.obstacles:
        p = x0[model.state_index(ob.coordinates)][None, :]
        if ob.distance_function(p, np.array([0]))[0] < 0:
            out.append(f"the initial position {p[0].tolist()} lies inside obstacle {ob.name!r} at k = 0")
    for name, ctrl in controllers.items():
        _, info = ctrl.step(x0, 0)
        ctrl.reset()
        if not info.feasible:
            out.append(f"method {name!r} makes no plan from the initial state (its first step: {info.status}); a run"
                       " starts on its fallback")
    return out


def validate(scenario) -> dict:
    """The JSON object of ``granmpc validate`` for a loaded scenario (``start_problems``: what is wrong with its
    initial state, empty when nothing is)."""
    methods, controllers = {}, {}
    for name in scenario.methods:
        ctrl = controllers[name] = scenario.controller(name)
        methods[name] = {"segments": [_segment_entry(ctrl, j) for j in range(len(ctrl.horizon.segments))],
                         "qp": {"variables": int(ctrl.qp.n_variables), "constraints": int(ctrl.qp.n_constraints),
                                "nonzeros": int(ctrl.qp.nnz)}}
    return {"scenario": scenario.source, "name": scenario.name, "dt": scenario.dt, "risk": scenario.risk,
            "initial_state": scenario.initial_state.tolist(), "max_steps": scenario.max_steps,
            "positions": list(scenario.positions),
            "obstacles": [{"name": o.name, "kind": type(o).__name__, "coordinates": list(o.coordinates)}
                          for o in scenario.obstacles],
            "models": {n: _model_entry(scenario, n) for n in scenario.models}, "methods": methods,
            "start_problems": start_problems(scenario, controllers)}


def format_validation(rep: dict) -> str:
    """Plain text of :func:`validate`: one line per fact."""
    lines = [f"scenario {rep['name']} ({rep['scenario']}): dt = {rep['dt']:g} s, risk {rep['risk']:g},"
             f" {rep['max_steps']} steps, positions {rep['positions']}, start {rep['initial_state']}"]
    for o in rep["obstacles"]:
        lines.append(f"  obstacle {o['name']}: {o['kind']} in {o['coordinates']}")
    for n, m in rep["models"].items():
        lines.append(f"model {n} ({m['kind']}): states {m['states']}, inputs {m['inputs']},"
                     f" spectral radius of Phi {m['spectral_radius_Phi']:.4f}")
        lines.append(f"  X {m['state_set']}; U {m['input_set']}" + (f"; rate {m['input_rate_set']}"
                                                                   if m["input_rate_set"] else ""))
        if "tube" in m:
            t = m["tube"]
            lines.append(f"  Z: s = {t['s']}, alpha = {t['alpha']:.3g}, epsilon = {t['epsilon']:g}; h_Z along the"
                         f" states {t['support_along_states']}")
            lines.append(f"  tube set: {t['choice']}")
    for n, meth in rep["methods"].items():
        q = meth["qp"]
        lines.append(f"method {n}: QP {q['variables']} variables, {q['constraints']} rows, {q['nonzeros']} non-zeros")
        for s in meth["segments"]:
            head = f"  {s['kind']} {s['model']}, steps {s['first_step']}..{s['first_step'] + s['steps']}"
            if s["kind"] == "robust":
                Z, note = ("F_Ns", " (its last step; step i is tightened by F_i)") if "tightening" in s else ("Z", "")
                lines.append(f"{head}: X ⊖ {Z} {s['tightened_state_bounds']}; U ⊖ (-K {Z})"
                             f" {s['tightened_input_bounds']}{note}")
            else:
                lines.append(f"{head}: risk {s['risk']:g}, Sigma at the switch (diagonal)"
                             f" {s['covariance_at_first_step_diagonal']}")
    problems = rep.get("start_problems", [])
    lines += [f"start: {p}" for p in problems] or ["start: inside X, outside every obstacle, every method plans"]
    return "\n".join(lines)
