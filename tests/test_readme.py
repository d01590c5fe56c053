"""The README's Python API example runs as printed."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_api_example_runs():
    code = re.search(r"## Python API\n\n```python\n(.*?)```", README.read_text(), re.S).group(1)
    ns: dict = {}
    exec(compile(code, "README.md", "exec"), ns)  # noqa: S102 - the README's own example
    info = ns["info"]
    assert info.feasible and info.status == "optimal"
    assert [p.kind for p in info.plan] == ["robust", "stochastic"]
    assert ns["u"][0] > 1.0  # heads for the target
