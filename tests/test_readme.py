"""The README's Python API example runs as printed."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_api_example_runs():
    code = re.search(r"## Python API\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - the README's own example
    info = ns["info"]
    named = set(re.findall(r"\binfo\.([a-z_]+)", README.read_text()))  # every StepInfo attribute the README names
    assert {"status", "solve_time", "plan", "chance_violation", "recovered"} <= named
    assert all(hasattr(info, a) for a in named), sorted(a for a in named if not hasattr(info, a))
    assert info.feasible and info.status == "optimal"
    assert [p.kind for p in info.plan] == ["robust", "stochastic"]
    assert ns["u"][0] > 1.0  # heads for the target


def test_readme_closed_loop_example_runs(tmp_path, monkeypatch):
    text = README.read_text()
    code = re.search(r"```python\n(.*?)```", text[text.index("In code — the generic"):], re.S).group(1)
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - the README's own example
    assert ns["loop"].steps == 100 and ns["run"].reached_target
    fields = re.search(r"# ClosedLoop: (.*)", code).group(1).split(", ")  # the fields the comment names exist
    assert fields and all(hasattr(ns["loop"], f) for f in fields), fields
    assert ns["loop"].fallback_steps == 0 and ns["loop"].relaxed_steps == 0
    named = set(re.findall(r"\bloop\.([a-z_]+)", text))  # every ClosedLoop attribute the README names
    assert named and all(hasattr(ns["loop"], a) for a in named), sorted(a for a in named if not hasattr(ns["loop"], a))
    assert (tmp_path / "run.parquet").stat().st_size > 1000
