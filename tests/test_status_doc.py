"""docs/statuses.md documents every step status, QP status and run outcome the code has, and nothing else; its
set columns agree with the code's status sets."""

import ast
import inspect
import re
from pathlib import Path

import granmpc.controller as C
from granmpc.solvers import base
from granmpc.study import outcomes

PAGE = Path(__file__).resolve().parents[1] / "docs" / "statuses.md"


def _table(heading: str) -> tuple[list[str], list[list[str]]]:
    """The header cells and the rows of the first table under ``## heading`` (cells stripped)."""
    lines = PAGE.read_text().splitlines()
    start = lines.index(f"## {heading}")
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
        elif rows:
            break  # the first table ended
    assert len(rows) >= 3 and set(rows[1][0]) <= set("-:"), f"no table under ## {heading}"
    return rows[0], rows[2:]


def _first_cell(row: list[str]) -> str:
    (value,) = re.findall(r"`([^`]+)`", row[0])
    return value


def _set_columns(header: list[str], module) -> dict[int, frozenset]:
    """Column index -> the status set named (in backticks) in its header."""
    cols = {}
    for i, cell in enumerate(header):
        for name in re.findall(r"`([A-Z_]+)`", cell):
            cols[i] = getattr(module, name)
    return cols


def _yes_no(cell: str) -> bool:
    assert cell in ("yes", "no"), cell
    return cell == "yes"


def test_every_step_status_is_documented_and_every_documented_one_is_a_status():
    _, rows = _table("Step statuses")
    documented = [_first_cell(r) for r in rows]
    assert len(documented) == len(set(documented))
    assert set(documented) == {s.value for s in C.Status}


def test_the_set_columns_agree_with_the_status_sets_and_every_set_has_a_column():
    header, rows = _table("Step statuses")
    cols = _set_columns(header, C)
    defined = {name for name, v in vars(C).items() if name.endswith("_STATUSES") and isinstance(v, frozenset)}
    named = {n for cell in header for n in re.findall(r"`([A-Z_]+_STATUSES)`", cell)}
    assert named == defined and len(cols) == len(defined) == 3
    for i, members in cols.items():
        marked = {_first_cell(r) for r in rows if _yes_no(r[i])}
        assert marked == {s.value for s in members}, header[i]
    # the feasible column is the one Status.feasible and StepInfo.feasible read
    (feasible,) = [i for i, cell in enumerate(header) if "`FEASIBLE_STATUSES`" in cell]
    for r in rows:
        assert _yes_no(r[feasible]) is C.Status(_first_cell(r)).feasible
    # every status in exactly one set, as the page says
    for s in C.Status:
        assert sum(s in members for members in cols.values()) == 1, s


def test_every_qp_status_is_documented_and_the_solution_column_agrees():
    header, rows = _table("QP statuses")
    documented = [_first_cell(r) for r in rows]
    assert len(documented) == len(set(documented))
    assert set(documented) == {s.value for s in base.QPStatus}
    cols = _set_columns(header, base)
    assert list(cols.values()) == [base.SOLUTION_PRESENT]
    (i,) = cols
    assert {_first_cell(r) for r in rows if _yes_no(r[i])} == {s.value for s in base.SOLUTION_PRESENT}


def _outcome_keys() -> set[str]:
    """The string keys of the dict literal that :func:`granmpc.study.outcomes.outcome` returns."""
    tree = ast.parse(inspect.getsource(outcomes.outcome))
    (ret,) = [n for n in ast.walk(tree) if isinstance(n, ast.Return) and isinstance(n.value, ast.Dict)]
    keys = {k.value for k in ret.value.keys if isinstance(k, ast.Constant)}
    assert keys and None not in ret.value.keys  # no ``**spread`` the page could not follow
    return keys


def _added_keys() -> set[str]:
    """The string keys of the dict literal that the study's :func:`granmpc.study.reproduction.outcomes.outcome`
    adds to the engine's outcome (its ``out.update({...})``)."""
    from granmpc.study.reproduction import outcomes as paper

    tree = ast.parse(inspect.getsource(paper.outcome))
    (call,) = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "attr", "") == "update"]
    (arg,) = call.args
    return {k.value for k in arg.keys if isinstance(k, ast.Constant)}


def test_every_run_outcome_is_documented_and_the_reverse():
    _, rows = _table("Run outcomes")
    documented = [_first_cell(r) for r in rows]
    assert len(documented) == len(set(documented))
    assert set(documented) == _outcome_keys()
    _, rows = _table("Outcomes of the paper's study")
    assert {_first_cell(r) for r in rows} == _added_keys()

