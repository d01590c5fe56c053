"""Ctrl-C (SIGINT) at any moment of a command: the one-line interrupted message within seconds, exit code 130, no
traceback, and no worker left behind; what was finished stays saved."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_campaign_workers import SWEEP, _alive, _children

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not Path("/proc").is_dir(), reason="reads the process table from /proc"),
              pytest.mark.skipif(not Path(sys.executable).with_name("granmpc").exists(),
                                 reason="the granmpc console script is not installed beside this Python")]

#: what the test allows between the SIGINT and the command's end (the command aims at about one second, its grace
#: for the runs in progress; a loaded CI machine gets room)
ANSWER_S = 4.0
#: the console script a user runs (its start-up is what the SIGINT "while importing" meets)
GRANMPC = str(Path(sys.executable).with_name("granmpc"))


def _interrupt_when(cmd: list[str], ready, timeout: float = 240.0) -> tuple[int, str, float, set[int]]:
    """Start ``cmd``, wait until ``ready(elapsed)`` holds, send SIGINT; returns (exit code, stderr, seconds from the
    signal to the end, every child process seen)."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0, kids = time.time(), set()
    while time.time() - t0 < timeout and p.poll() is None and not ready(time.time() - t0):
        kids |= _children(p.pid)
        time.sleep(0.02)
    if p.poll() is not None:
        pytest.fail(f"the command ended (exit {p.returncode}) before the moment came: {p.stderr.read()[-500:]}")
    kids |= _children(p.pid)
    t1 = time.time()
    os.kill(p.pid, signal.SIGINT)
    try:
        _, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail("the command did not end within 60 s of the SIGINT")
    return p.returncode, err, time.time() - t1, kids


def _sweep_cmd(tmp_path) -> tuple[list[str], Path]:
    (tmp_path / "killme.toml").write_text(SWEEP)
    out = tmp_path / "out"
    return [GRANMPC, "sweep", str(tmp_path / "killme.toml"), "--out", str(out), "--jobs", "2", "--quiet"], out / "runs"


@pytest.mark.parametrize("moment", ["while importing", "first run saved"])
def test_sigint_during_a_sweep(tmp_path, moment):
    cmd, runs = _sweep_cmd(tmp_path)
    # (before about 0.1 s the interpreter itself is starting, ahead of any code of granmpc's)
    ready = (lambda t: t > 0.3) if moment == "while importing" else (lambda t: any(runs.glob("*.parquet")))
    code, err, wall, kids = _interrupt_when(cmd, ready)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 130 and "Traceback" not in err, err[-2000:]
    assert len(lines) == 1 and lines[0].startswith("granmpc: interrupted"), err[-2000:]
    assert wall < ANSWER_S, wall
    time.sleep(0.5)
    assert not any(_alive(k) for k in kids), "a worker outlived the interrupted command"
    if moment == "first run saved":
        assert "runs are saved" in lines[0] and any(runs.glob("*.parquet"))


def test_sigint_in_the_figure_phase_of_reproduce(tmp_path):
    out = tmp_path / "study"
    cmd = [GRANMPC, "reproduce", "--runs", "2", "--sweep-runs", "0", "--side-runs", "0", "--out", str(out), "--quiet"]
    runs = out / "main" / "runs"
    code, err, wall, kids = _interrupt_when(cmd, lambda t: len(list(runs.glob("*.parquet"))) == 6
                                            and (out / "figures").is_dir())
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 130 and "Traceback" not in err, err[-2000:]
    assert len(lines) == 1 and lines[0].startswith("granmpc: interrupted"), err[-2000:]
    assert wall < ANSWER_S, wall
    time.sleep(0.5)
    assert not any(_alive(k) for k in kids), "a figure worker outlived the interrupted command"


def test_a_lost_interrupt_is_delivered_again_until_it_is_taken(monkeypatch):
    """A KeyboardInterrupt raised where Python ignores exceptions is lost; the command delivers it again every
    quarter second until code that handles it acknowledges it, and does not print the lost one."""
    import _thread
    import time as time_

    from granmpc import _interrupt, cli

    calls = []
    monkeypatch.setattr(time_, "sleep", lambda s: None)
    monkeypatch.setattr(_thread, "interrupt_main", lambda: (calls.append(1), len(calls) == 3 and
                                                            _interrupt.acknowledge()))
    _interrupt.reset()
    cli._redeliver()
    assert len(calls) == 3  # delivered until taken, then no more
    printed = []
    monkeypatch.setattr(sys, "__unraisablehook__", printed.append)

    class Info:
        def __init__(self, exc):
            self.exc_value = exc

    cli._unraisable(Info(KeyboardInterrupt()))
    cli._unraisable(Info(ValueError("other")))
    assert [type(i.exc_value) for i in printed] == [ValueError]
