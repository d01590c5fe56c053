"""A command killed (SIGKILL) at a moment defined by an event leaves no process behind, and its resume gives the
outputs of an undisturbed run (timings aside): sweeps on local processes and on Dask, and the study."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from granmpc.cli import main

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")]

SWEEP = """
[sweep]
name = "kr"
methods = ["granularity", "single_rmpc"]
runs = 4
max_steps = 60

[[axes]]
name = "risk"
keys = ["scenario.risk"]
values = [0.7, 0.9]
"""
RUNS = 12  # granularity 2 x 4, single_rmpc (which skips the risk) 4
#: columns of runs.parquet that are timings, not results
TIMINGS = ("step_ms_median", "step_ms_p95")


def _descendants(pid: int) -> set[int]:
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        for d in Path("/proc").iterdir():
            if d.name.isdigit():
                try:
                    if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == p:
                        out.add(int(d.name))
                        todo.append(int(d.name))
                except OSError:
                    continue
    return out


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _kill_at(cmd: list[str], moment) -> set[int]:
    """Run ``cmd`` until ``moment()`` holds, recording every descendant process; SIGKILL it; return the processes
    still alive 10 s later."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen, t0 = set(), time.time()
    while time.time() - t0 < 240 and p.poll() is None and not moment():
        seen |= _descendants(p.pid)
        time.sleep(0.02)
    if p.poll() is not None:
        pytest.fail(f"the command ended (exit {p.returncode}) before the moment came")
    seen |= _descendants(p.pid)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(s) for s in seen):
        time.sleep(0.2)
    return {s for s in seen if _alive(s)}


def _results(out: Path) -> pd.DataFrame:
    frame = pd.read_parquet(out / "runs.parquet").drop(columns=[*TIMINGS, "key"])
    return frame.sort_values(["method", "point", "seed"]).reset_index(drop=True)


@pytest.fixture(scope="module")
def sweep_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("kr")
    (d / "kr.toml").write_text(SWEEP)
    assert main(["sweep", str(d / "kr.toml"), "--out", str(d / "undisturbed"), "--jobs", "2", "--quiet"]) == 0
    return d / "kr.toml", _results(d / "undisturbed")


@pytest.mark.parametrize("executor, moment", [("local", "first run saved"), ("local", "all runs saved"),
                                              ("dask", "first run saved")])
def test_a_killed_sweep_leaves_no_process_and_resumes_to_the_undisturbed_results(tmp_path, sweep_file, executor,
                                                                                  moment, capsys):
    if executor == "dask":
        pytest.importorskip("distributed")
    path, undisturbed = sweep_file
    out = tmp_path / "out"
    extra = ["--scheduler", "local"] if executor == "dask" else []
    args = ["sweep", str(path), "--out", str(out), "--jobs", "2", "--quiet", *extra]
    runs = out / "runs"
    count = 1 if moment == "first run saved" else RUNS
    left = _kill_at([str(Path(sys.executable).with_name("granmpc")), *args],
                    lambda: sum(1 for _ in runs.glob("*.parquet")) >= count)
    assert not left, f"processes outlived the killed sweep: {sorted(left)}"
    assert main(args) == 0
    capsys.readouterr()
    pd.testing.assert_frame_equal(_results(out), undisturbed)


@pytest.fixture(scope="module")
def undisturbed_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "undisturbed"
    assert main(_study(out)) == 0
    return _study_results(out)


def _study(out, *extra):
    return ["reproduce", "--runs", "2", "--sweep-runs", "0", "--side-runs", "0", "--no-figures", "--quiet",
            "--out", str(out), *extra]


def _study_results(folder):
    s = json.loads((folder / "summary.json").read_text())
    return {m: {k: v for k, v in d.items() if "time" not in k and "ms" not in k} for m, d in s["methods"].items()}


@pytest.mark.parametrize("executor, moment", [("local", "first run saved"), ("local", "all runs saved"),
                                              ("dask", "first run saved")])
def test_a_killed_study_leaves_no_process_and_resumes_to_the_undisturbed_summary(tmp_path, undisturbed_study,
                                                                                 executor, moment):
    if executor == "dask":
        pytest.importorskip("distributed")
    out = tmp_path / "killed"
    extra = ("--scheduler", "local") if executor == "dask" else ()
    count = 1 if moment == "first run saved" else 6
    left = _kill_at([str(Path(sys.executable).with_name("granmpc")), *_study(out, *extra)],
                    lambda: sum(1 for _ in (out / "main" / "runs").glob("*.parquet")) >= count)
    assert not left, f"processes outlived the killed study: {sorted(left)}"
    assert main(_study(out, *extra)) == 0
    assert _study_results(out) == undisturbed_study
