"""A killed campaign (SIGKILL of the parent) leaves no worker process behind."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc")

SCRIPT = """
import sys
from granmpc.study.campaign import campaign_specs, run_campaign
from granmpc.study.reproduction.config import StudyConfig
specs = campaign_specs(("granularity", "single_rmpc"), 20, StudyConfig(), code="test")
run_campaign(specs, sys.argv[1], jobs=2, progress=False)
"""


def _children(pid: int) -> set[int]:
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.add(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _kill_busy_parent(cmd: list[str], runs: Path) -> set[int]:
    """Start ``cmd``, wait until its pool of two workers runs and the first run file lies in ``runs`` (an event,
    not a time: on a loaded machine the first run can take many seconds), SIGKILL it, and give the workers 10 s
    to end; returns the workers' pids."""
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: set[int] = set()
    deadline = time.time() + 180
    while time.time() < deadline and parent.poll() is None and (len(workers) < 2 or not any(runs.glob("*.parquet"))):
        workers |= _children(parent.pid)
        time.sleep(0.05)
    if parent.poll() is not None:
        pytest.fail(f"the campaign ended (exit {parent.returncode}) before it could be killed")
    assert len(workers) >= 2, "the pool did not start"
    assert any(runs.glob("*.parquet")), "no run was finished within 180 s"
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    return workers


def test_workers_die_with_a_killed_parent(tmp_path):
    workers = _kill_busy_parent([sys.executable, "-c", SCRIPT, str(tmp_path)], tmp_path / "runs")
    assert not any(_alive(w) for w in workers), "workers outlived their killed parent"


SWEEP = """
[sweep]
name = "killme"
methods = ["granularity", "single_rmpc"]
runs = 20

[[axes]]
name = "risk"
keys = ["scenario.risk"]
values = [0.7, 0.9]
"""


def test_sweep_workers_die_with_a_killed_parent(tmp_path):
    """The same for ``granmpc sweep`` on local worker processes."""
    (tmp_path / "killme.toml").write_text(SWEEP)
    workers = _kill_busy_parent([sys.executable, "-m", "granmpc.cli", "sweep", str(tmp_path / "killme.toml"),
                                 "--out", str(tmp_path / "out"), "--jobs", "2", "--quiet"],
                                tmp_path / "out" / "runs")
    assert not any(_alive(w) for w in workers), "sweep workers outlived their killed parent"
    assert any((tmp_path / "out" / "runs").glob("*.parquet")), "no run was finished before the kill"
    assert sum(1 for _ in (tmp_path / "out" / "runs").glob("*.parquet")) < 80, "the sweep ended before the kill"


@pytest.mark.slow
def test_figure_workers_die_with_a_reproduce_killed_in_its_figure_phase(tmp_path):
    """``granmpc reproduce`` killed (SIGKILL) once its figure workers run: none outlives it (the figure pool has the
    campaign's worker initializer: each worker watches its parent)."""
    out = tmp_path / "study"
    cmd = [sys.executable, "-m", "granmpc.cli", "reproduce", "--runs", "2", "--sweep-runs", "0", "--side-runs", "0",
           "--out", str(out), "--quiet"]
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    runs = out / "main" / "runs"
    seen: set[int] = set()
    figure_workers: set[int] = set()
    deadline = time.time() + 240
    while time.time() < deadline and parent.poll() is None:
        kids = _children(parent.pid)
        if len(list(runs.glob("*.parquet"))) == 6:  # every run saved: the workers alive now draw figures
            figure_workers |= kids - seen
            if figure_workers:
                break
        else:
            seen |= kids
        time.sleep(0.05)
    if parent.poll() is not None:
        pytest.fail(f"the study ended (exit {parent.returncode}) before its figure phase could be caught")
    assert figure_workers, "no figure worker was seen"
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 10
    while time.time() < deadline and any(_alive(w) for w in figure_workers):
        time.sleep(0.2)
    assert not any(_alive(w) for w in figure_workers), "figure workers outlived their killed parent"
