"""docs/sweep-format.md documents every key the sweep loader accepts, and nothing else; its example sweep parses.

The loader's keys come from the code: ``granmpc.study.sweep._SWEEP_KEYS`` (the ``[sweep]`` table) and
``_AXIS_KEYS`` (each ``[[axes]]`` table); the top-level tables, which the loader checks without a constant, by
feeding it files (and by the ``allowed: [...]`` list its refusal names).
"""

import ast
import re
import tomllib
from pathlib import Path

import pytest

import granmpc.study.sweep as S
from granmpc.errors import ScenarioError
from granmpc.settings import SolverName
from granmpc.simulate import DisturbanceMode
from granmpc.study.sweep_data import POINT_COLUMNS

PAGE = Path(__file__).resolve().parents[1] / "docs" / "sweep-format.md"

#: a small sweep the loader accepts (a method without stochastic segments: nothing to run here, only to parse)
BASE = '[sweep]\nmethods = ["single_rmpc"]\nruns = 1\n'
AXIS = '\n[[axes]]\nname = "risk"\nkeys = ["scenario.risk"]\nvalues = [0.9]\n'


def _documented() -> dict[str, set[str]]:
    """Per ``### section`` heading (its first word), the keys in the first column of its table."""
    out, section = {}, None
    for line in PAGE.read_text().splitlines():
        m = re.match(r"### (\w+)", line)
        if m:
            section = m.group(1)
            out[section] = set()
        elif line.startswith("## "):
            section = None
        elif section and line.startswith("| `"):
            out[section] |= set(re.findall(r"`([^`]+)`", line.split("|")[1]))
    return out


def _example() -> str:
    blocks = re.findall(r"```toml\n(.*?)```", PAGE.read_text(), re.S)
    assert len(blocks) == 1, "the page has one example sweep (a ```toml block)"
    return blocks[0]


def _refusal(tmp_path: Path, text: str) -> str:
    p = tmp_path / "refused.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError) as exc:
        S.load_sweep(p)
    return str(exc.value)


def _allowed(message: str, key: str) -> set[str] | None:
    """The keys a refusal of the unknown ``key`` lists as allowed (``None``: it lists none)."""
    assert "unknown key" in message and repr(key) in message, message
    m = re.search(r"allowed: (\[[^\]]*\])", message)
    return set(ast.literal_eval(m.group(1))) if m else None


def test_every_key_the_loader_accepts_is_documented_and_the_reverse():
    doc = _documented()
    assert set(doc) == {"top", "sweep", "axes"}
    assert doc["sweep"] == set(S._SWEEP_KEYS), sorted(doc["sweep"] ^ set(S._SWEEP_KEYS))
    assert doc["axes"] == set(S._AXIS_KEYS), sorted(doc["axes"] ^ set(S._AXIS_KEYS))


def test_the_top_level_tables_are_those_the_loader_accepts(tmp_path):
    doc = _documented()["top"]
    assert doc == {"sweep", "axes"}  # the tables the rest of the page documents
    p = tmp_path / "top.toml"
    p.write_text(BASE + AXIS)  # every documented table at once: accepted
    assert len(S.load_sweep(p).axes) == 1
    message = _refusal(tmp_path, BASE + AXIS + "\n[grid]\nsize = 2\n")
    allowed = _allowed(message, "grid")
    assert allowed is None or allowed == doc, message


def test_an_undocumented_key_is_refused_and_the_refusal_lists_the_documented_keys(tmp_path):
    doc = _documented()
    message = _refusal(tmp_path, BASE + "seeds = 3\n" + AXIS)
    assert _allowed(message, "seeds") in (None, doc["sweep"]), message
    message = _refusal(tmp_path, BASE + AXIS + "step = 0.1\n")
    assert _allowed(message, "step") in (None, doc["axes"]), message


def test_the_example_parses_and_uses_every_documented_key(tmp_path):
    text = _example()
    raw = tomllib.loads(text)
    doc = _documented()
    assert set(raw) == doc["top"]
    # every documented key appears in the example, so its parsing shows the loader accepts each of them
    assert set(raw["sweep"]) == doc["sweep"], sorted(doc["sweep"] ^ set(raw["sweep"]))
    assert set().union(*raw["axes"]) == doc["axes"]
    p = tmp_path / "example.toml"
    p.write_text(text)
    sweep = S.load_sweep(p)
    assert sweep.name == raw["sweep"]["name"] and sweep.runs == raw["sweep"]["runs"]
    assert [a.name for a in sweep.axes] == [a["name"] for a in raw["axes"]]
    # what the page says about the example: the axes each method skips, and the grid points' labels it quotes
    assert S.skipped_axes(sweep) == {"granularity": [], "single_rsmpc": ["Ns", "coarse_noise"],
                                     "single_rmpc": ["risk", "Ns", "coarse_noise"]}
    specs, _ = S.sweep_specs(sweep)
    labels = {s.method: [] for s in specs}
    for s in specs:
        if s.group not in labels[s.method]:
            labels[s.method].append(s.group)
    quoted = re.findall(r"`(" + sweep.name + r"[^`]*)`", PAGE.read_text())
    assert quoted and set(quoted) <= {g for gs in labels.values() for g in gs}, (quoted, labels)
    assert labels["granularity"][0] in quoted and labels["single_rmpc"] == [sweep.name]
    assert len(labels["granularity"]) == 3 * 3 * 2


@pytest.mark.parametrize("key, enum", [("solver", SolverName), ("disturbance", DisturbanceMode)])
def test_the_choices_of_a_key_are_the_values_of_its_enum(key, enum):
    (row,) = [line for line in PAGE.read_text().splitlines() if line.startswith(f"| `{key}` |")]
    choices = set(re.findall(r'`"([^"`]+)"`', row.split("|")[2]))
    assert choices == {e.value for e in enum}, sorted(choices ^ {e.value for e in enum})


def test_a_file_without_a_sweep_table_is_refused(tmp_path):
    assert "missing table [sweep]" in _refusal(tmp_path, AXIS)


def test_the_bundled_sweeps_use_only_documented_keys():
    doc = _documented()
    files = sorted(S.BUNDLED.glob("*.toml"))
    assert files
    for f in files:
        raw = tomllib.loads(f.read_text())
        assert set(raw) <= doc["top"] and set(raw["sweep"]) <= doc["sweep"], f.name
        for axis in raw.get("axes", []):
            assert set(axis) <= doc["axes"], f.name


def test_every_column_of_points_csv_is_named():
    text = PAGE.read_text()
    (line,) = [p for p in text.split("\n* ") if p.startswith("`points.csv`")]
    named = set(re.findall(r"`(\w+)`", line))
    assert set(POINT_COLUMNS) <= named, sorted(set(POINT_COLUMNS) - named)

