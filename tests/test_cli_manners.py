"""Command-line manners: an output path that is a file, or lies under one, is refused by name before any work."""

import pytest

from granmpc.cli import main


@pytest.mark.parametrize("command", [["reproduce", "--runs", "1"], ["run"], ["sweep", "sweep_risk"]])
@pytest.mark.parametrize("under", [False, True])
def test_out_that_is_a_file_is_refused_in_one_line(tmp_path, capsys, command, under):
    f = tmp_path / "afile"
    f.write_text("x")
    out = f / "sub" if under else f
    assert main([*command, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out: '{f}' is a file, not a folder" in err and err.count("\n") == 1 and "Errno" not in err
    assert f.read_text() == "x"  # nothing written
