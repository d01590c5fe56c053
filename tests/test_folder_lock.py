"""One writer per output folder: a second command on a held folder is refused in one line naming the holder; the
lock goes with its process, however that process ends."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from granmpc.cli import main
from granmpc.errors import ValidationError
from granmpc.study.lock import LOCK_NAME, folder_lock

HOLD = """
import sys, time
from granmpc.study.lock import folder_lock
with folder_lock(sys.argv[1], "granmpc sweep held_by_test"):
    print("held", flush=True)
    time.sleep(120)
"""


def _holder(folder):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL is POSIX")
def test_a_second_writer_is_refused_naming_the_holder_and_the_lock_dies_with_its_process(tmp_path, capsys):
    folder = tmp_path / "out"
    holder = _holder(folder)
    try:
        for argv in (["sweep", "sweep_risk", "--out", str(folder), "--quiet"],
                     ["run", "robot_paper", "--steps", "2", "--out", str(folder), "--no-animation"],
                     ["reproduce", "--runs", "1", "--sweep-runs", "0", "--side-runs", "0", "--out", str(folder),
                      "--quiet", "--no-figures"]):
            assert main(argv) == 2, argv
            err = capsys.readouterr().err
            assert err.count("\n") == 1 and "is in use by granmpc sweep held_by_test" in err, err
            assert f"(process {holder.pid}," in err
        assert sorted(p.name for p in folder.iterdir()) == [LOCK_NAME]  # nothing written by the refused ones
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait(10)
        holder.stdout.close()
    t0 = time.perf_counter()
    with folder_lock(folder, "granmpc test"):  # released by the operating system at the holder's SIGKILL
        assert time.perf_counter() - t0 < 5


def test_the_lock_is_exclusive_within_a_process_too_and_released_after_the_block(tmp_path):
    with folder_lock(tmp_path, "first"):
        with pytest.raises(ValidationError, match="is in use by first"):
            with folder_lock(tmp_path, "second"):
                pass
    with folder_lock(tmp_path, "third"):
        assert (tmp_path / LOCK_NAME).read_text().startswith('{"pid": ' + str(os.getpid()))


def test_a_full_disk_names_the_file_it_could_not_write(tmp_path, capsys, monkeypatch):
    """pyarrow reports a full disk without a file name; the command's one line names the file."""
    import pandas as pd

    def full(self, *a, **k):
        raise OSError("IOError: No space left on device. Detail: [errno 28] No space left on device")

    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    out = tmp_path / "run"
    assert main(["run", "robot_paper", "--steps", "2", "--out", str(out), "--no-animation"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err and str(out / "run.parquet") in err, err
