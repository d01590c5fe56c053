"""What the library computes for a scenario's robust tightening, beside the paper's published values.

Used by ``granmpc sets``.  For the robot scenario both readings of the paper's disturbance
``|d|_inf <= 0.1`` are computed: on the velocities only (the scenario's reading, the paper's text:
"accounting for d_vx and d_vy") and on all four states.
"""

from __future__ import annotations

import math

import numpy as np

from ..constraints import BoxObstacle, EllipseObstacle, LinearRows
from ..sets import Box
from ..settings import RPI_EPSILON
from ..tightening import check_fit
from .scenario import Scenario

__all__ = ["tightening_report", "format_report"]


def named_bounds(N: np.ndarray, lo, hi, names, digits: int | None = None) -> dict[str, list[float]]:
    """``{name: [lower, upper]}`` of rows ``lower <= n^T y <= upper``, each named by its largest coefficient."""
    r = (lambda v: float(v)) if digits is None else (lambda v: round(float(v), digits))
    return {names[int(np.argmax(np.abs(n)))]: [r(a), r(b)] for n, a, b in zip(N, lo, hi)}


def _reading(scen: Scenario, model_name: str, epsilon: float, check: bool = True) -> dict:
    """One disturbance reading; ``check``: refuse a tightened set that is empty (the scenario's own reading)."""
    m = scen.models[model_name]
    tube = scen.tube(model_name, epsilon)
    res, Z = tube.rpi, tube.Z
    eye = np.eye(m.nx)
    hZ = dict(zip(m.state_names, np.round(Z.support(eye), 6).tolist()))
    X, U, _ = scen.sets[model_name]
    Xr, Ur = LinearRows.from_set(X, m.nx), LinearRows.from_set(U, m.nu)
    xlo, xhi = Xr.tightened(Z)
    ulo, uhi = Ur.tightened(Z.linear_map(-m.gain))
    if check:  # the paper's Z ⊂ int(X), K Z ⊂ int(U): else no nominal trajectory exists
        check_fit(Xr, xlo, xhi, "state", m.name, 0)
        check_fit(Ur, ulo, uhi, "input", m.name, 0)
    state_bounds = named_bounds(Xr.N, xlo, xhi, m.state_names)
    input_bounds = named_bounds(Ur.N, ulo, uhi, m.input_names)
    tightened: dict = {"state_bounds": state_bounds, "input_bounds": input_bounds}
    if input_bounds:
        tightened["input_max"] = round(min(b for _, b in input_bounds.values()), 4)
    vel = [b for name, (_, b) in state_bounds.items() if name.startswith("v")]
    if vel:
        tightened["velocity_max"] = round(min(vel), 4)
    if "py" in state_bounds:
        tightened["py_bounds"] = [round(v, 4) for v in state_bounds["py"]]
    r_state, exact_state = Z.max_norm(None)
    obstacles = []
    for o in scen.obstacles:
        if not set(o.coordinates) <= set(m.state_names):
            continue
        idx = m.state_index(o.coordinates)
        per_axis = Z.support(eye[idx])
        r_pos, _ = Z.max_norm(idx)
        entry = {"name": getattr(o, "name", type(o).__name__), "support_along_axes": per_axis.round(4).tolist()}
        if isinstance(o, EllipseObstacle):
            entry["semi_axes"] = o.semi_axes.tolist()
            entry["enlarged_semi_axes_state_norm"] = (o.semi_axes + r_state).round(4).tolist()
            entry["enlarged_semi_axes_position_norm"] = (o.semi_axes + r_pos).round(4).tolist()
            tightened.setdefault("ellipse_axes", entry["enlarged_semi_axes_state_norm"])
        if isinstance(o, BoxObstacle):
            lo, hi = o.lower - per_axis, o.upper + per_axis
            entry["corners"] = [lo.round(4).tolist(), hi.round(4).tolist()]
            tightened.setdefault("box", entry["corners"])
        obstacles.append(entry)
    tightened["obstacles"] = obstacles
    tightened["max_norm_state"] = round(r_state, 4)
    D = m.disturbance
    disturbed = ([n for n, w in zip(m.state_names, D.upper) if w > 0] if isinstance(D, Box) else list(m.state_names))
    return {"model": model_name, "disturbed_states": disturbed, "s": res.s, "alpha": res.alpha,
            "epsilon": res.epsilon, "error_bound": res.error_bound, "inflation": res.inflation,
            "seconds": res.seconds, "generators": getattr(Z, "order", None), "max_norm_exact": exact_state,
            "hZ": hZ, "tightened": tightened, "tube_set": "reduced" if tube.reduced is not None else "exact",
            "tube_choice": tube.choice or f"{scen.tightening.get('tube_set', 'auto')} (pinned)",
            "reduced": _reduced(scen, model_name, epsilon, tube)}


def _reduced(scen: Scenario, model_name: str, epsilon: float, tube) -> dict:
    """The certified reduced tube set ``Z'`` and its conservatism against the exact ``Z`` (whether or not the
    scenario uses it): generators, exact terms, shape, certificate, support ratios in random directions."""
    from ..errors import ValidationError

    try:
        red = tube.reduced if tube.reduced is not None else scen.tube(model_name, epsilon, "reduced").reduced
    except ValidationError as exc:
        return {"available": False, "why": str(exc)}
    exact = getattr(tube.rpi.Z, "order", None)
    return {"available": True, "generators": red.Z.order, "exact_generators": exact, "terms": red.terms,
            "form": red.form, "shape": red.shape,
            "contraction": red.contraction if math.isfinite(red.contraction) else None, "certificate": red.certificate,
            "support_ratio_mean": None if red.support_ratio is None else red.support_ratio[0],
            "support_ratio_max": None if red.support_ratio is None else red.support_ratio[1]}


def tightening_report(scen: Scenario, epsilon: float | None = None) -> dict:
    """The ``granmpc sets`` JSON object for the first robust model of the scenario."""
    eps = float(epsilon if epsilon is not None else scen.tightening.get("epsilon", RPI_EPSILON))
    name = next((n for n, m in scen.models.items() if getattr(m, "disturbance", None) is not None), None)
    if name is None:
        from ..errors import ScenarioError

        raise ScenarioError(f"{scen.source}: no model with a disturbance set; nothing to tighten")
    main = _reading(scen, name, eps)
    readings = {"scenario": main}
    D = scen.models[name].disturbance
    if isinstance(D, Box) and np.any(D.upper == 0):
        w = float(D.upper.max())
        alt = scen.with_disturbance(np.full(D.dim, w))
        readings["all_states"] = _reading(alt, name, eps, check=False)  # a reading to compare, not the scenario
    paper = dict(scen.paper)
    return {**main, "scenario": scen.source, "reading": "scenario", "paper": paper, "readings": readings}


def _reduced_rows(cols: list[dict]) -> list[list[str]]:
    """Rows on the tube set in use and the certified reduced Z' (its conservatism against the exact Z)."""
    rows = [["tube set in use", "-"] + [c["tube_set"] for c in cols],
            ["why", "-"] + [c["tube_choice"] for c in cols]]
    red = [c["reduced"] for c in cols]
    rows.append(["reduced Z': generators (exact Z)", "-"]
                + [f"{r['generators']} ({r['exact_generators']}), {r['form']}" if r["available"] else "not available"
                   for r in red])
    rows.append(["reduced Z': support / Z's, mean, max", "-"]
                + [f"{r['support_ratio_mean']:.3f}, {r['support_ratio_max']:.3f}"
                   if r["available"] and r["support_ratio_max"] is not None else "-" for r in red])
    rows.append(["reduced Z': invariance certificate (<= 1)", "-"]
                + [f"{r['certificate']:.6f}" if r["available"] else "-" for r in red])
    return rows


def format_report(rep: dict) -> str:
    """Plain-text table: paper | each reading."""
    names = list(rep["readings"])
    cols = [rep["readings"][n] for n in names]
    head = ["quantity", "paper"] + [f"{n} (d on {', '.join(c['disturbed_states'])})" for n, c in zip(names, cols)]
    rows = [["s", "-"] + [str(c["s"]) for c in cols],
            ["alpha", "-"] + [f"{c['alpha']:.3g}" for c in cols],
            ["epsilon", "-"] + [f"{c['epsilon']:.3g}" for c in cols],
            ["inflation delta", "-"] + [f"{c['inflation']:.3g}" for c in cols],
            ["time to compute Z [s]", "-"] + [f"{c['seconds']:.4f}" for c in cols]]
    for s in cols[0]["hZ"]:
        rows.append([f"h_Z({s})", "-"] + [f"{c['hZ'][s]:.4f}" for c in cols])
    paper = rep.get("paper", {})

    def fmt(v):
        if isinstance(v, list):
            return "(" + ", ".join(fmt(x) for x in v) + ")"
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    # the tightened bounds of every bounded state and input, by the model's own names
    for kind in ("state_bounds", "input_bounds"):
        for name in cols[0]["tightened"][kind]:
            rows.append([f"{name}_nom in", "-"] + [fmt(c["tightened"][kind].get(name, "-")) for c in cols])
    for o in cols[0]["tightened"]["obstacles"]:
        for key, label in (("enlarged_semi_axes_state_norm", "robust semi-axes"), ("corners", "robust corners")):
            if key in o:
                rows.append([f"{o['name']}: {label}", "-"] + [fmt(next((e.get(key, "-") for e in c["tightened"][
                    "obstacles"] if e["name"] == o["name"]), "-")) for c in cols])
    if paper:  # the paper's published values beside the computed ones (the robot scenario)
        for key, label in (("input_max", "paper: |a_nom| <="), ("velocity_max", "paper: |v_nom| <="),
                           ("py_bounds", "paper: py_nom in"), ("ellipse_axes", "paper: robust ellipse a, b"),
                           ("box", "paper: robust box corners")):
            if key in cols[0]["tightened"] or key in paper:
                rows.append([label, fmt(paper.get(key, "-"))] + [fmt(c["tightened"].get(key, "-")) for c in cols])
    rows.append(["max ||z|| (state)", "1.10 (implied)" if paper else "-"]
                + [f"{c['tightened']['max_norm_state']:.4f}" for c in cols])
    rows += _reduced_rows(cols)
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(len(head))]
    line = lambda r: "  ".join(x.ljust(w) for x, w in zip(r, widths))  # noqa: E731
    out = [f"scenario: {rep['scenario']}   model: {rep['model']}", line(head), line(["-" * w for w in widths])]
    out += [line(r) for r in rows]
    return "\n".join(out)
