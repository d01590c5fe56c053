"""``benchmarks/recovery_oracle.py``: its two lower bounds of the side choice's price are bounds of the measured one.

The README and docs/performance.md quote the script's bounds, so their accounting is tested: on the fresh steps of
a short loop every candidate recovery that did not give the chosen plan is skipped by the first oracle, and each
oracle's price lies between the own start's (ratio 1) and the measured one. The script's wrappers of the
controller's methods are taken away again when it returns.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from granmpc import controller as ctrl_module

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "recovery_oracle.py"


def _script():
    spec = importlib.util.spec_from_file_location("recovery_oracle", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_oracles_bound_the_measured_price_from_below(tmp_path):
    own = (ctrl_module.Controller._recover_from, ctrl_module.Controller._run_start)
    out = tmp_path / "oracle.json"
    _script().main(["--horizons", "20", "--steps", "3", "--episodes", "1", "--json", str(out)])
    assert (ctrl_module.Controller._recover_from, ctrl_module.Controller._run_start) == own
    rows = json.loads(out.read_text())
    assert [r["method"] for r in rows] == ["granularity", "single_rsmpc", "single_rmpc"]
    for r in rows:
        for kind in ("cpu", "qps"):
            measured = r[f"ratio_{kind}_mean"]
            assert 1.0 <= r[f"oracle_ratio_{kind}_mean"] <= measured + 1e-12
            assert 1.0 <= r[f"one_qp_ratio_{kind}_mean"] <= measured + 1e-12
        assert r["ratio_qps_mean"] > 1.0  # a fresh controller weighs the sides at its first step
        assert 0.0 < r["fresh_step_waste_share"] < 1.0  # some recoveries gave nothing, the rest of the step stays
        assert r["waste_share_of_side_cpu"] <= 1.0 + 1e-12


def test_a_step_without_candidate_recoveries_has_nothing_to_skip():
    oracle = _script()
    oracle._runs.clear()

    class Info:
        chosen_start = "own"

    assert oracle._bounds(None, Info()) == (0.0, 0, 0.0, 0)
