"""A sweep's report: the grid as a table per method, and why each cell that is not clean fails, from its
counterfactuals in the grid.

A cell (a method at a grid point) is **clean** when every run passed (reached the target with no true-constraint
violation) with no fallback and no relaxed step.  For a cell that is not, the report looks at the cells that differ
from it in one setting only: the same method with one axis at another value, and the other methods at the same
point.  Each such cell that is clean names a cause: the axis (its ``cause`` from the sweep file where it has one,
e.g. "the coarse noise") or the method.  A cell no single change makes clean is said to be so: its cause lies
outside the grid's settings (the controller, or the task itself).  Every sentence is computed from the runs.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["cells", "explanations", "write_report"]


def _clean(row: dict) -> bool:
    return row["pass_rate"] == 1.0 and row["fallback_steps"] == 0 and row["relaxed_steps"] == 0


def cells(sweep, points, specs, point_index: dict) -> dict[tuple[str, tuple], dict]:
    """``{(method, ((axis name, value index), ...)): its row of points.csv}``: the axes the method does not skip, in
    the sweep file's order."""
    order = {a.name: j for j, a in enumerate(sweep.axes)}
    index = {(s.method, s.group): tuple(sorted(point_index[s.key].items(), key=lambda t: order[t[0]])) for s in specs}
    return {(r["method"], index[r["method"], r["point"]]): r for r in points.to_dict(orient="records")}


def _name(sweep, idx: tuple) -> str:
    axes = {a.name: a for a in sweep.axes}
    return ", ".join(f"{n} = {axes[n].shown(i)}" for n, i in idx) or "the only point"


def _counterfactuals(sweep, table: dict, method: str, idx: tuple) -> list[tuple[str, str]]:
    """The one-setting changes of a cell that make it clean: ``(cause, words)`` per axis (its clean values) and per
    other method clean at the same point."""
    axes = {a.name: a for a in sweep.axes}
    found = []
    for pos, (n, i) in enumerate(idx):
        clean = [axes[n].shown(j) for j in range(len(axes[n].values))
                 if j != i and (o := table.get((method, idx[:pos] + ((n, j),) + idx[pos + 1:]))) is not None
                 and _clean(o)]
        if clean:
            found.append((axes[n].cause or n, f"clean with {n} = {' or '.join(clean)}"
                          + (f" ({axes[n].cause})" if axes[n].cause else "")))
    here = dict(idx)
    for (m, other_idx), row in table.items():
        if m != method and all(here.get(n) == i for n, i in other_idx) and _clean(row):
            found.append(("the method", f"{m} is clean at this point (the method)"))
    return found


def explanations(sweep, table: dict) -> dict[str, dict]:
    """Per method, ``cells``: a sentence for each cell that is not clean (its counts and the changes that make it
    clean), and ``shared``: where several fail, what they share (else ``None``)."""
    out: dict[str, dict] = {m: {"cells": [], "shared": None} for m in sweep.methods}
    failing: dict[str, list] = {m: [] for m in sweep.methods}
    for (method, idx), row in table.items():
        if _clean(row):
            continue
        counts = (f"pass rate {row['pass_rate']:.2f} of {row['runs']} runs, {row['fallback_steps']} fallback and"
                  f" {row['relaxed_steps']} relaxed steps, mean cost {row['mean_cost']:.2f}")
        found = _counterfactuals(sweep, table, method, idx)
        failing[method].append((idx, {c for c, _ in found}))
        names = [n for n, _ in idx]
        why = ("; ".join(w for _, w in found) if found else "no single change of "
               + (", ".join(names) if names else "the grid") + (" or of the method" if len(sweep.methods) > 1 else "")
               + " makes it clean: the cause lies outside this grid's settings (the controller, or the task itself)")
        out[method]["cells"].append(f"{_name(sweep, idx)}: {counts}. {why[0].upper() + why[1:]}.")
    for m, cells_ in failing.items():
        if len(cells_) > 1:
            shared = set(cells_[0][0]).intersection(*(set(i) for i, _ in cells_[1:]))
            causes = set(cells_[0][1]).intersection(*(c for _, c in cells_[1:]))
            common = _name(sweep, tuple(sorted(shared, key=cells_[0][0].index)))
            out[m]["shared"] = ((f"All {len(cells_)} share {common}" if shared else f"The {len(cells_)} share no"
                                 " setting")
                                + (f"; each is made clean by a change of {', '.join(sorted(causes))}" if causes
                                   else "; no one change makes all of them clean") + ".")
    return out


def _table(sweep, table: dict, method: str) -> list[str]:
    rows = sorted(((idx, r) for (m, idx), r in table.items() if m == method), key=lambda t: t[0])
    names = [n for n, _ in rows[0][0]] if rows else []
    axes = {a.name: a for a in sweep.axes}
    head = [*names, "runs", "pass rate", "fallback steps", "relaxed steps", "mean cost", "clean"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for idx, r in rows:
        vals = [axes[n].shown(i) for n, i in idx]
        lines.append("| " + " | ".join([*vals, str(r["runs"]), f"{r['pass_rate']:.2f}", str(r["fallback_steps"]),
                                        str(r["relaxed_steps"]), f"{r['mean_cost']:.2f}",
                                        "yes" if _clean(r) else "**no**"]) + " |")
    return lines


def write_report(sweep, table: dict, path: Path) -> Path:
    """``report.md``: a table per method and why each cell that is not clean fails."""
    why = explanations(sweep, table)
    failing = sum(len(v["cells"]) for v in why.values())
    lines = [f"# {sweep.name}: {sweep.description or 'the grid'}", "",
             f"Scenario `{sweep.scenario}`, {sweep.runs} seeded runs per cell; {len(table)} cells, {failing} not"
             " clean. A cell is clean when every run passed (reached the target with no true-constraint violation)"
             " with no fallback and no relaxed step; a cell that is not is explained by the cells that differ from it"
             " in one setting (one axis at another value, or another method at the same point).", ""]
    for m in sweep.methods:
        lines += [f"## {m}", "", *_table(sweep, table, m), ""]
        if why[m]["cells"]:
            lines += [f"Why {len(why[m]['cells'])} of its cells are not clean:", "",
                      *(f"* {s}" for s in why[m]["cells"]), ""]
            if why[m]["shared"]:
                lines += [why[m]["shared"], ""]
        else:
            lines += ["Every cell clean.", ""]
    path.write_text("\n".join(lines))
    return path
