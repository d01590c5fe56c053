"""The house rules, measured from the code: imports run downward only, the core never imports the study,
functions stay short."""

import ast
import re
from pathlib import Path

import granmpc

ROOT = Path(granmpc.__file__).parent
ALLOWED_STUDY_IMPORTERS = {"granmpc.cli", "granmpc.__main__"}
#: functions longer than this must say why in a comment on their first line
MAX_FUNCTION_LINES = 60


def _modules() -> dict[str, Path]:
    out = {}
    for f in ROOT.rglob("*.py"):
        parts = list(f.relative_to(ROOT.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _imports(mod: str, path: Path, mods: dict[str, Path]) -> set[str]:
    """Every module of the package that ``mod`` imports, lazy imports inside functions included."""
    pkg = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = pkg[: len(pkg) - (node.level - 1)] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            names = [name] + [f"{name}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out.update(n for n in names if n in mods and n != mod)
    return out


def _graph():
    mods = _modules()
    return mods, {m: _imports(m, p, mods) for m, p in mods.items()}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Cycles of the import graph; a package's ``__init__`` importing its own submodules does not count."""
    def edges(u):
        return [v for v in graph[u] if not v.startswith(u + ".")]

    found, state = [], {}

    def visit(u, stack):
        state[u] = 1
        stack.append(u)
        for v in edges(u):
            if state.get(v) == 1:
                found.append(stack[stack.index(v):] + [v])
            elif v not in state:
                visit(v, stack)
        stack.pop()
        state[u] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    return found


def test_import_graph_has_no_cycle():
    _, graph = _graph()
    # the graph sees the packages
    assert "granmpc.qp.problem" in graph and "granmpc.study.reproduction.reproduce" in graph
    assert _cycles(graph) == []


def test_the_cycle_check_can_fail():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"p": {"p.x"}, "p.x": set()}) == []  # a package re-exporting its submodule


def test_core_never_imports_the_study():
    _, graph = _graph()
    upward = sorted(f"{m} -> {v}" for m, deps in graph.items() for v in deps
                    if v.startswith("granmpc.study") and not m.startswith("granmpc.study")
                    and m not in ALLOWED_STUDY_IMPORTERS)
    assert upward == []


REPRODUCTION = "granmpc.study.reproduction"


def _engine_imports_of_the_reproduction(graph) -> list[str]:
    return sorted(f"{m} -> {v}" for m, deps in graph.items() for v in deps
                  if v.startswith(REPRODUCTION) and not m.startswith(REPRODUCTION) and m != "granmpc.cli")


def test_the_study_engine_never_imports_the_reproduction():
    """The engine (``granmpc.study`` outside ``granmpc.study.reproduction``) knows nothing of the paper's study:
    no import of the reproduction, at module level or inside a function, and no factory path naming it in code."""
    _, graph = _graph()
    assert any(m.startswith(REPRODUCTION) for m in graph) and "granmpc.study.campaign" in graph
    assert _engine_imports_of_the_reproduction(graph) == []
    assert _engine_imports_of_the_reproduction({"granmpc.study.sweep": {f"{REPRODUCTION}.paper"}}) != []  # can fail
    named = [m for m, path in _modules().items() if m.startswith("granmpc.study") and not m.startswith(REPRODUCTION)
             and any(isinstance(n, ast.Constant) and isinstance(n.value, str)
                     and re.fullmatch(rf"{REPRODUCTION}[\w.]*:\w+", n.value)
                     for n in ast.walk(ast.parse(path.read_text())))]
    assert named == []


def test_core_names_no_robot_coordinates():
    """The robot's state names belong to the study's scenario, not to the core's defaults."""
    offenders = []
    for m, path in _modules().items():
        if m.startswith("granmpc.study") or m == "granmpc.cli":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and node.value in ("px", "py", "vx", "vy"):
                offenders.append(f"{m}:{node.lineno} {node.value!r}")
    assert offenders == []


def test_functions_are_short():
    long = []
    for m, path in _modules().items():
        lines = path.read_text().splitlines()
        for node in ast.walk(ast.parse("\n".join(lines))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES and "# long:" not in lines[node.lineno - 1]:
                    long.append(f"{m}.{node.name} ({n} lines)")
    assert long == []
