"""docs/scenario-format.md documents every key the scenario loader accepts, and nothing else."""

import re
from pathlib import Path

import granmpc.study.scenario as S

PAGE = Path(__file__).resolve().parents[1] / "docs" / "scenario-format.md"


def _documented() -> dict[str, set[str]]:
    """Per ``### section`` heading, the keys in the first column of its table (``a``, ``b`` cells split)."""
    out, section = {}, None
    for line in PAGE.read_text().splitlines():
        m = re.match(r"### ([\w.]+)", line)
        if m:
            section = m.group(1)
            out[section] = set()
        elif section and line.startswith("| `"):
            out[section] |= set(re.findall(r"`([^`]+)`", line.split("|")[1]))
    return out


def test_every_key_the_loader_accepts_is_documented_and_the_reverse():
    doc = _documented()
    common = S._MODEL_COMMON
    expected = {
        "top": S._TOP, "scenario": S._SCENARIO, "models": common,
        "models.linear": S._MODEL["linear"] - common, "models.gaussian": S._MODEL["gaussian"] - common,
        "disturbance": S._DISTURBANCE, "projections": S._PROJECTION,
        **{f"obstacles.{k}": v for k, v in S._OBSTACLE.items()},
        "methods": S._METHOD, "segments": S._SEGMENT, "tightening": S._TIGHTENING, "paper": S._PAPER,
    }
    assert set(doc) == set(expected)
    for section, keys in expected.items():
        assert doc[section] == set(keys), (section, sorted(doc[section] ^ set(keys)))


def test_the_bundled_scenario_uses_only_documented_keys():
    import tomllib

    raw = tomllib.loads(S.scenario_path("robot_paper").read_text())
    doc = _documented()
    assert set(raw) <= doc["top"] and set(raw["scenario"]) <= doc["scenario"]
    for m in raw["models"].values():
        assert set(m) <= doc["models"] | doc[f"models.{m['kind']}"]
