"""``granmpc sweep``: the sweep file, local processes against a real Dask LocalCluster, resume, damaged files,
workers that die."""

import os
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from granmpc.cli import main
from granmpc.errors import ScenarioError
from granmpc.study.campaign import FAULT_KILL_ONCE
from granmpc.study.sweep import load_sweep, run_sweep, sweep_specs

TINY = """
[sweep]
name = "tiny"
scenario = "robot_paper"
methods = ["granularity", "single_rmpc"]
runs = 2
max_steps = 5

[[axes]]
name = "risk"
keys = ["scenario.risk"]
values = [0.7, 0.9]
"""


@pytest.fixture
def tiny(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return load_sweep(p)


def _states(out: Path) -> dict:
    """Every run file's numbers (states, inputs, disturbances, nominal states, costs, residuals; not the step
    times), by file name."""
    out_ = {}
    for f in sorted((out / "runs").glob("*.parquet")):
        d = pd.read_parquet(f).drop(columns=["solve_time_s"]).select_dtypes("number")
        assert {"px", "vx", "py", "vy", "ax", "ay", "nominal_px", "stage_cost"} <= set(d.columns)
        out_[f.name] = d.to_numpy(dtype=float)
    return out_


def _quiet(*a):
    pass


def test_grid_and_skipped_axes(tiny):
    specs, points = sweep_specs(tiny)
    # granularity: 2 risk values x 2 runs; RMPC has no stochastic segment: it skips the risk axis (2 runs)
    assert sorted((s.method, s.group) for s in specs) == [
        ("granularity", "tiny-risk=0.7"), ("granularity", "tiny-risk=0.7"), ("granularity", "tiny-risk=0.9"),
        ("granularity", "tiny-risk=0.9"), ("single_rmpc", "tiny"), ("single_rmpc", "tiny")]
    assert {s.overrides for s in specs if s.method == "granularity"} == {(("scenario.risk", 0.7),),
                                                                         (("scenario.risk", 0.9),)}
    assert all(points[s.key] == {} for s in specs if s.method == "single_rmpc")


@pytest.mark.parametrize("text, message", [
    (TINY.replace("runs = 2", "runz = 2"), "unknown key in [sweep]: 'runz' (did you mean 'runs'?)"),
    (TINY.replace('"scenario.risk"', '"scenario.riks"'), "axis 'risk', value 0 (0.7): "),
    (TINY.replace('"scenario.risk"', '"scenaro.risk"'), "no table 'scenaro' (did you mean 'scenario'?)"),
    (TINY.replace("[0.7, 0.9]", "[0.7, 1.5]"), "axis 'risk', value 1 (1.5)"),
    (TINY.replace('"single_rmpc"', '"rmpc"'), "unknown method 'rmpc'"),
    (TINY.replace('name = "risk"', 'name = "the risk"'), "must be a word"),
])
def test_bad_sweep_files_name_the_key(tmp_path, text, message, capsys):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ScenarioError, match=None) as exc:
        load_sweep(p)
    assert message in str(exc.value)
    assert main(["sweep", str(p), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_dask_local_cluster_gives_the_local_processes_results(tiny, tmp_path, capsys):
    """``granmpc sweep --scheduler local`` (a real Dask LocalCluster of 2 worker processes) runs the same sweep as
    the local executor: the same run files, the same numbers to the last bit, the same per-point summary."""
    assert main(["sweep", tiny.source, "--out", str(tmp_path / "local"), "--jobs", "2", "--quiet"]) == 0
    assert main(["sweep", tiny.source, "--out", str(tmp_path / "dask"), "--jobs", "2", "--scheduler", "local",
                 "--quiet"]) == 0
    assert "(local)" in capsys.readouterr().out
    sa, sb = _states(tmp_path / "local"), _states(tmp_path / "dask")
    assert sa.keys() == sb.keys() and len(sa) == 6
    assert all(np.array_equal(sa[k], sb[k], equal_nan=True) for k in sa)
    pa, pb = pd.read_csv(tmp_path / "local" / "points.csv"), pd.read_csv(tmp_path / "dask" / "points.csv")
    cols = ["point", "method", "runs", "pass_rate", "collisions", "mean_cost", "violation_rate"]
    pd.testing.assert_frame_equal(pa[cols], pb[cols])
    assert (tmp_path / "dask" / "figures" / "sweep_risk.png").stat().st_size > 1000


def test_an_existing_dask_cluster_by_its_address(tiny, tmp_path):
    """``--scheduler tcp://…`` submits to a cluster that is already running (here one started by the test)."""
    from dask.distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        summary = run_sweep(tiny, tmp_path / "tcp", scheduler=cluster.scheduler_address, progress=False, log=_quiet)
    assert summary["executor"].startswith("tcp://") and summary["runs_computed"] == 6
    ref = run_sweep(tiny, tmp_path / "ref", jobs=1, progress=False, log=_quiet)
    a, b = _states(tmp_path / "tcp"), _states(tmp_path / "ref")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    assert ref["total_runs"] == 6


def test_resume_computes_only_missing_and_rejects_damaged_files(tiny, tmp_path):
    out = tmp_path / "s"
    first = run_sweep(tiny, out, jobs=1, progress=False, log=_quiet)
    assert first["runs_computed"] == 6
    before = _states(out)
    files = sorted((out / "runs").glob("*.parquet"))
    files[0].unlink()  # interrupted: a run missing
    files[1].write_bytes(files[1].read_bytes()[:100])  # truncated
    files[2].write_bytes(b"")  # empty
    files[3].write_bytes(b"not parquet at all" * 10)  # garbage
    files[5].write_bytes(files[4].read_bytes())  # another run's valid file under this run's name
    again = run_sweep(tiny, out, jobs=1, progress=False, log=_quiet)
    assert again["runs_computed"] == 5  # the missing one and the four damaged or foreign ones, nothing else
    assert sorted(p.name for p in (out / "rejected").iterdir()) == sorted(f.name for f in (files[1], files[2],
                                                                                           files[3], files[5]))
    after = _states(out)
    assert after.keys() == before.keys() and all(np.array_equal(after[k], before[k], equal_nan=True) for k in before)
    assert len(pd.read_parquet(out / "runs.parquet")) == 6


@pytest.mark.parametrize("scheduler", [None, "local"])
def test_a_worker_killed_mid_run_has_its_run_retried(tiny, tmp_path, monkeypatch, scheduler):
    """The first worker to start a run kills itself (SIGKILL) mid-run; the run is retried and the sweep's results
    equal an undisturbed sweep's."""
    clean = tmp_path / "clean"
    run_sweep(tiny, clean, jobs=2, progress=False, log=_quiet)
    flag = tmp_path / "killed"
    monkeypatch.setenv(FAULT_KILL_ONCE, str(flag))
    out = tmp_path / "faulty"
    summary = run_sweep(tiny, out, jobs=2, scheduler=scheduler, progress=False, log=_quiet)
    assert flag.exists()  # a worker did die
    assert summary["runs_computed"] == 6
    a, b = _states(clean), _states(out)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


def test_cli_sweep_and_its_scheduler_errors(tmp_path, capsys, tiny):
    assert main(["sweep", tiny.source, "--out", str(tmp_path / "o"), "--jobs", "1", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "tiny-risk=0.7" in out and "6 runs" in out
    import json

    import pyarrow.parquet as pq

    f = next((tmp_path / "o" / "runs").glob("tiny-risk=0.9__granularity__*.parquet"))
    spec = json.loads(pq.read_schema(f).metadata[b"granmpc_run_spec"])  # every setting, the grid point's too
    assert spec["overrides"] == [["scenario.risk", 0.9]] and spec["method"] == "granularity"
    assert spec["solver"] == "auto" and spec["side_choice"] is True
    assert main(["sweep", tiny.source, "--out", str(tmp_path / "p"), "--scheduler", "nowhere", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--scheduler must be 'local' or a scheduler address" in err and err.count("\n") == 1
    assert main(["sweep", "no_such_sweep", "--quiet"]) == 2
    assert "sweep file not found" in capsys.readouterr().err


def test_bundled_example_sweep_parses():
    sw = load_sweep("sweep_risk")
    specs, _ = sweep_specs(sw)
    by = {m: sum(s.method == m for s in specs) for m in sw.methods}
    # 6 risk levels x 4 splits x 10 runs; RMPC skips both axes (10 runs)
    assert by == {"granularity": 240, "single_rsmpc": 240, "single_rmpc": 10}
    assert os.path.basename(sw.source) == "sweep_risk.toml"


def test_matrix_and_string_values_and_a_sweep_without_axes(tmp_path):
    """An axis may set a matrix or a string (the coarse noise: 0.1 I or "derived"); a sweep without axes runs its
    methods once (a plain Monte Carlo comparison)."""
    p = tmp_path / "noise.toml"
    p.write_text("""
[sweep]
name = "noise"
methods = ["granularity", "single_rsmpc"]
runs = 1
max_steps = 4

[[axes]]
name = "coarse_noise"
keys = ["models.coarse.noise_cov"]
values = [[[0.1, 0.0], [0.0, 0.1]], "derived"]
""")
    summary = run_sweep(load_sweep(p), tmp_path / "o", jobs=1, progress=False, log=_quiet)
    assert summary["skipped_axes"] == {"granularity": [], "single_rsmpc": ["coarse_noise"]}
    assert sorted(pt["point"] for pt in summary["points"]) == ["noise", "noise-coarse_noise#0", "noise-coarse_noise#1"]
    q = tmp_path / "plain.toml"
    q.write_text('[sweep]\nname = "plain"\nmethods = ["granularity", "three_level"]\nruns = 1\nmax_steps = 3\n')
    plain = run_sweep(load_sweep(q), tmp_path / "p", jobs=1, progress=False, log=_quiet)
    assert [(pt["point"], pt["method"], pt["runs"]) for pt in plain["points"]] == [
        ("plain", "granularity", 1), ("plain", "three_level", 1)]


@pytest.mark.parametrize("name", ["sweep_risk", "three_granularities", "coarse_noise"])
def test_every_bundled_sweep_loads(name):
    assert load_sweep(name).name == name


def test_a_sweep_of_a_scenario_without_published_values_works_with_the_defaults(tmp_path):
    """The bundled planar_quadrotor has no [paper] table and no single_rsmpc method: the sweep's defaults are its
    own methods and its own controllers; asking for the paper's published tightening through the reproduction's
    controller factory is refused before any run, naming the key; so are a factory that does not import and an
    option the factory does not take."""
    text = ('[sweep]\nname = "bird"\nscenario = "planar_quadrotor"\nruns = 1\n\n[[axes]]\nname = "speed"\n'
            'keys = ["obstacles.0.velocity"]\nvalues = [[0.2, 0.0], [0.3, 0.0], [0.4, 0.0]]\n')
    path = tmp_path / "bird.toml"
    path.write_text(text)
    sw = load_sweep(path)
    assert sw.methods == ("granularity", "single_rmpc") and sw.factory == "" and sw.options == ()
    paper = 'controller = "granmpc.study.reproduction.paper:paper_controller"\n'
    for extra, words in [(paper + 'options = { tightening = "paper" }',
                          r"\[sweep\]\.controller .* needs \[paper\] keys"),
                         (paper + 'options = { tightening = "computed" , margin = 1 }',
                          r"\[sweep\]\.controller .*unknown controller option 'margin'"),
                         ('controller = "no.such:thing"', r"controller factory 'no.such:thing' does not import"),
                         ("options = { a = 1 }", r"\[sweep\]\.options needs \[sweep\]\.controller")]:
        (tmp_path / "bad.toml").write_text(text.replace("runs = 1", "runs = 1\n" + extra))
        with pytest.raises(ScenarioError, match=words):
            load_sweep(tmp_path / "bad.toml")


def test_the_quadrotor_sweep_runs_with_its_defaults_and_names_its_points_by_value(tmp_path):
    """The bundled 3 x 3 sweep on the third example (three obstacle speeds, three seeded runs): the scenario's
    own methods and the sweep's defaults; granularity R+SMPC reaches the hover point at every speed with no
    fallback, relaxed or violating step; no method collides or leaves its bounds."""
    sw = load_sweep("quadrotor_bird")
    assert sw.methods == ("granularity", "single_rmpc") and sw.factory == ""
    summary = run_sweep(sw, tmp_path / "o", jobs=2, progress=False, log=_quiet)
    points = {(p["point"], p["method"]): p for p in summary["points"]}
    names = sorted({p for p, _ in points})
    assert names == ["quadrotor_bird-bird_velocity=0.15,0", "quadrotor_bird-bird_velocity=0.3,0",
                     "quadrotor_bird-bird_velocity=0.45,0"], names
    runs = pd.read_parquet(tmp_path / "o" / "runs.parquet")
    assert len(runs) == 18
    gran = runs[runs.method == "granularity"]
    assert gran.passed.all() and (gran.fallback_steps == 0).all() and (gran.relaxed_steps == 0).all()
    assert (runs.violation_rate == 0).all() and not runs.collision.any() and (runs.input_violations == 0).all()
    assert all(p["runs"] == 3 for p in points.values())


@pytest.mark.parametrize("line, words", [
    ('options = "x"\ncontroller = "granmpc.study.reproduction.paper:paper_controller"',
     "[sweep].options must be a table"),
    ('ellipse_margin = 0.7', "unknown key in [sweep]: 'ellipse_margin'"),
    ('side_choice = "no"', "[sweep].side_choice must be true or false"),
    ("max_steps = 0", "[sweep].max_steps must be an integer >= 1"),
    ("base_seed = -1", "[sweep].base_seed must be an integer >= 0"),
    ("methods = []", "[sweep].methods must be a non-empty list"),
    ('name = "../../evil"', "[sweep].name must be a word"),
    ("scenario = 3", "[sweep].scenario must be a scenario file"),
])
def test_every_setting_of_a_sweep_is_checked_before_the_first_run(tmp_path, line, words):
    p = tmp_path / "bad.toml"
    p.write_text(f'[sweep]\nruns = 1\n{line}\n')
    with pytest.raises(ScenarioError) as exc:
        load_sweep(p)
    assert words in str(exc.value) and str(p) in str(exc.value), str(exc.value)


def test_a_sweep_file_whose_name_is_no_word_gets_a_name_that_is(tmp_path):
    p = tmp_path / "my-sweep.toml"
    p.write_text('[sweep]\nruns = 1\nmethods = ["granularity"]\n')
    assert load_sweep(p).name == "my_sweep"


def _report_sweep(tmp_path):
    p = tmp_path / "env.toml"
    p.write_text('[sweep]\nname = "env"\nmethods = ["granularity", "single_rsmpc"]\nruns = 1\nmax_steps = 3\n'
                 'controller = "granmpc.study.reproduction.paper:paper_controller"\n'
                 '[[axes]]\nname = "risk"\nkeys = ["scenario.risk"]\nvalues = [0.8, 0.95]\ncause = "the risk"\n'
                 '[[axes]]\nname = "tightening"\nkeys = ["options.tightening"]\nvalues = ["paper", "computed"]\n'
                 'labels = ["published", "computed"]\ncause = "the margins"\n')
    return load_sweep(p)


def test_an_axis_may_set_an_option_of_the_controller_factory(tmp_path):
    sw = _report_sweep(tmp_path)
    specs, points = sweep_specs(sw)
    assert len(specs) == 8  # 2 x 2 points x 2 methods, 1 run
    for s in specs:
        assert s.overrides[0][0] == "scenario.risk" and len(s.overrides) == 1  # the option is no scenario key
        assert s.option("tightening") == ("paper", "computed")[points[s.key]["tightening"]]
        assert s.factory.endswith("paper:paper_controller")
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nruns = 1\n[[axes]]\nname = "t"\nkeys = ["options.tightening"]\nvalues = ["paper"]\n')
    with pytest.raises(ScenarioError, match="sets a controller option .* needs \\[sweep\\].controller"):
        load_sweep(bad)
    bad.write_text(sw.source and (tmp_path / "env.toml").read_text().replace('"computed"]', '"nonsense"]'))
    with pytest.raises(ScenarioError, match="axis 'tightening', value 1 .*tightening must be one of"):
        load_sweep(bad)


def test_the_report_names_each_failing_cells_counterfactuals(tmp_path):
    """A hand-made grid: granularity fails at (risk 0.95, published) only; the report says the cell is clean with
    the other risk, with the computed margins and under the other method, and says when no change helps."""
    from granmpc.study.sweep_report import cells, explanations, write_report

    sw = _report_sweep(tmp_path)
    specs, points = sweep_specs(sw)
    rows = []
    for s in specs:
        if s.run:
            continue
        idx = points[s.key]
        bad = s.method == "granularity" and idx == {"risk": 1, "tightening": 0}
        rows.append({"point": s.group, "method": s.method, "runs": 1, "pass_rate": 0.0 if bad else 1.0,
                     "fallback_steps": 2 if bad else 0, "relaxed_steps": 0, "mean_cost": 91.5 if bad else 60.6})
    table = cells(sw, pd.DataFrame(rows), specs, points)
    why = explanations(sw, table)
    (sentence,) = why["granularity"]["cells"]
    assert sentence.startswith("risk = 0.95, tightening = published: pass rate 0.00 of 1 runs, 2 fallback")
    assert "Clean with risk = 0.8 (the risk); clean with tightening = computed (the margins); single_rsmpc is" \
           " clean at this point (the method)." in sentence
    assert why["single_rsmpc"] == {"cells": [], "shared": None}
    for r in rows:  # every cell of granularity failing: nothing in the grid explains them
        if r["method"] == "granularity":
            r.update(pass_rate=0.5)
    for r in rows:
        if r["method"] == "single_rsmpc":
            r.update(relaxed_steps=1)
    why = explanations(sw, cells(sw, pd.DataFrame(rows), specs, points))
    words = "no single change of risk, tightening or of the method makes it clean"
    assert len(why["granularity"]["cells"]) == 4 and all(words in s.lower() for s in why["granularity"]["cells"])
    assert why["granularity"]["shared"] == "The 4 share no setting; no one change makes all of them clean."
    text = write_report(sw, table, tmp_path / "report.md").read_text()
    assert "8 cells, 1 not clean" in text and "| 0.95 | published | 1 | 0.00 | 2 | 0 | 91.50 | **no** |" in text


@pytest.mark.parametrize("address", ["nowhere", "tcp://[::1]:notaport", "http://host:8786", "tcp://:8786",
                                     "tcp://host", "tcp://host:0"])
def test_a_scheduler_address_is_checked_before_any_work(tmp_path, capsys, tiny, address):
    assert main(["sweep", tiny.source, "--out", str(tmp_path / "o"), "--scheduler", address, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--scheduler must be 'local' or a scheduler address" in err and err.count("\n") == 1, err
    assert not (tmp_path / "o" / "runs").exists()  # refused before the first run


def _drain_connect_threads() -> None:
    """Let the abandoned connection attempt end (its listener is closed now) and collect its socket here, so that
    its ResourceWarning does not surface in a later test."""
    import gc
    import threading
    import warnings

    for t in threading.enumerate():
        if t.name == "granmpc-dask-connect":
            t.join(60)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ResourceWarning)
        gc.collect()


def test_a_listener_that_never_answers_dask_is_refused_in_one_line_within_seconds(tmp_path, capsys, tiny):
    import socket
    import time

    from granmpc.study import dask_executor

    pytest.importorskip("distributed")
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(5)
        address = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        t0 = time.perf_counter()
        old, dask_executor.CONNECT_TIMEOUT = dask_executor.CONNECT_TIMEOUT, 2.0
        try:
            code = main(["sweep", tiny.source, "--out", str(tmp_path / "o"), "--scheduler", address, "--quiet"])
        finally:
            dask_executor.CONNECT_TIMEOUT = old
        wall = time.perf_counter() - t0
    _drain_connect_threads()
    err = capsys.readouterr().err
    assert code == 2 and f"--scheduler: no Dask scheduler at {address}" in err and err.count("\n") == 1, err
    assert wall < 60, wall  # (Dask's own timeout alone never returned: the listener accepts and stays silent)


def test_the_local_cluster_serves_no_dashboard():
    pytest.importorskip("distributed")
    import urllib.error
    import urllib.request

    from granmpc.study.dask_executor import connect

    client, cluster = connect("local", 1)
    try:
        port = cluster.scheduler.http_server.port
        assert port != 8787
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(f"http://127.0.0.1:{port}/status", timeout=5)
        exc.value.close()  # (the error holds the response's socket)
        assert exc.value.code == 404  # no route at all: no dashboard, no metrics
    finally:
        client.close()
        cluster.close()


def test_a_port_that_answers_http_is_no_scheduler_and_says_so_in_one_line(tmp_path, capsys, tiny):
    """A web server where a scheduler should be, answering every connection at once with an HTTP error and closing
    it: Dask reads the answer as a frame length (once: 'Unable to allocate 3.07 EiB'); the command says there is no
    scheduler there, in one line.  (A server that waits for a request line, as http.server's does, never answers
    Dask's binary frame: that is the silent listener of the test above.)"""
    import socket
    import threading

    pytest.importorskip("distributed")
    srv = socket.create_server(("127.0.0.1", 0))

    def serve() -> None:
        while True:
            try:
                conn, _ = srv.accept()
            except OSError:  # closed: the test is over
                return
            with conn:
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")

    threading.Thread(target=serve, daemon=True).start()
    try:
        address = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        code = main(["sweep", tiny.source, "--out", str(tmp_path / "o"), "--scheduler", address, "--quiet"])
    finally:
        srv.close()
    _drain_connect_threads()
    err = capsys.readouterr().err
    assert code == 2 and f"--scheduler: no Dask scheduler at {address}" in err and err.count("\n") == 1, err


def test_local_jobs_beyond_the_cores_are_capped_with_a_note(tmp_path, capsys, tiny):
    import os

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert main(["sweep", tiny.source, "--out", str(tmp_path / "o"), "--jobs", "1000", "--quiet"]) == 0
    assert f"granmpc: note: --jobs 1000 capped at the {cores} cores of this machine" in capsys.readouterr().err


def test_a_long_sweep_says_how_many_runs_and_about_how_long_before_it_starts(tmp_path):
    from granmpc.study import campaign

    lines = []
    sw = load_sweep("sweep_risk")
    specs, _ = sweep_specs(sw)
    campaign.announce(specs, 2, None, lines.append)
    (line,) = lines
    assert line.startswith("490 runs planned: about ") and " min on " in line and "one timed run per method" in line
    t = float(line.split("about ")[1].split(" min")[0])
    assert 0 < t < 60  # 490 short runs: seconds to a minute, not hours
    few = []
    campaign.announce(specs[:campaign.ESTIMATE_FROM_RUNS - 1], 2, None, few.append)
    assert few == []  # a short campaign starts at once
