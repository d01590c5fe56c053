"""`granmpc bench`: the JSON shape, the interleaved cases, the reference; no wall-clock assertions."""

import json

import numpy as np
import pytest

from granmpc.cli import main
from granmpc.errors import ValidationError
from granmpc.study.reproduction.bench import REFERENCE_START, bench, format_bench, side_price

KEYS = {"method", "N", "median_step_s", "p95_step_s", "p99_step_s", "scp_iterations", "qp_iterations",
        "n_variables", "n_constraints"}


def test_bench_json_shape_small():
    pytest.importorskip("casadi", reason="the reference needs the 'nlp' extra")
    out = bench((12, 16), steps=3, episodes=1, progress=False)
    assert {"cases", "reference", "ratio_granularity_vs_single", "speedup_vs_reference", "rpi_seconds"} <= set(out)
    assert len(out["cases"]) == 6 and {(c["method"], c["N"]) for c in out["cases"]} == {
        (m, n) for m in ("granularity", "single_rsmpc", "single_rmpc") for n in (12, 16)}
    for c in out["cases"] + out["reference"]:
        assert KEYS <= set(c) and c["steps"] == 3
        assert 0 < c["median_step_s"] <= c["p95_step_s"] <= c["p99_step_s"]
    for c in out["cases"]:  # how many steps fell back, and the CPU time, are part of every case
        assert c["fallback_steps"] == 0 and c["median_planned_step_s"] == pytest.approx(c["median_step_s"])
        assert 0 < c["median_cpu_step_s"] <= c["p99_cpu_step_s"] and 0 <= c["preempted_steps"] <= c["steps"]
        assert c["median_step_s"] <= c["p90_step_s"] <= c["p95_step_s"] and c["p90_scp_iterations"] >= 1
        assert 0 < c["setup_s"] < 60
        # the back-end `auto` resolved to, and where the recovery's elastic QP goes (DAQP's soft rows on DAQP)
        assert c["backend"] == "daqp" and c["elastic_form"] == "soft rows"
    # problem sizes grow with N; the coarse tail is smaller than the detailed one
    size = {(c["method"], c["N"]): c["n_variables"] for c in out["cases"]}
    assert size["granularity", 16] - size["granularity", 12] == 4 * 4  # 4 coarse steps of (z, c): 2 + 2
    assert size["single_rsmpc", 16] - size["single_rsmpc", 12] == 4 * 6  # detailed (x, nu): 4 + 2
    assert size["granularity", 16] < size["single_rsmpc", 16]
    assert set(out["ratio_granularity_vs_single"]) == {"12", "16"}
    assert set(out["speedup_vs_reference"]["granularity"]) == {"12", "16"}
    assert all(r["successes"] == 3 and 0 < r["median_success_step_s"] for r in out["reference"])
    assert set(out["speedup_vs_reference_all_solves"]["granularity"]) == {"12", "16"}
    # the reference's pinned settings and starting-point rule are part of the result
    assert out["reference_settings"] == {"solver": "ipopt", "ipopt": {"tol": 1e-8, "max_iter": 1000, "print_level": 0},
                                         "start": REFERENCE_START,
                                         "states": "visited by the granularity controller in episode 0 of this run"}
    assert all(r["qp_iterations"] > 0 and r["n_variables"] > 0 and r["nnz"] > 0 for r in out["reference"])
    assert "exponent" in out and "ratio granularity" in format_bench(out)
    assert out["blas_threads"] == 1


def test_the_bench_runs_blas_on_one_thread(monkeypatch):
    """Set-up, closed loops and reference run with every BLAS library limited to one thread (its spinning workers
    would share the cores with the timed steps), and the limit is lifted afterwards."""
    from threadpoolctl import threadpool_info

    from granmpc.study.reproduction import bench as B

    seen = {}
    monkeypatch.setattr(B, "_bench", lambda *a: seen.setdefault("inside", [
        lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]))
    before = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    B.bench((12,), steps=1, episodes=1, reference=False, progress=False)
    assert seen["inside"] and set(seen["inside"]) == {1}
    assert [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"] == before


def test_bench_cli_json_and_errors(tmp_path, capsys):
    f = tmp_path / "b.json"
    png = tmp_path / "b.png"
    assert main(["bench", "--json", "--horizons", "12", "--steps", "2", "--episodes", "1", "--no-reference",
                 "--out", str(f), "--plot", str(png)]) == 0
    assert png.stat().st_size > 1000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    printed = json.loads(capsys.readouterr().out)
    assert printed == json.loads(f.read_text()) and printed["reference"] == []
    assert "skipped" in printed["reference_note"]
    for argv, needle in ((["--horizons", "5"], "must be integers > 7"), (["--horizons", "a,b"], "comma-separated"),
                         (["--solvers", "gurobi"], "gurobi"), (["--scp-iterations", "0"], "at least 1"),
                         (["--plot", str(tmp_path / "no" / "b.png")], "--plot: the folder")):
        assert main(["bench", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("granmpc: error:") and needle in err and "\n" not in err


def test_bench_counts_the_steps_that_fell_back():
    """A case's statistics say how many steps made no plan of their own and give the median of the planned ones,
    and the table names such cases (from the numbers, not fixed text)."""
    from granmpc.study.reproduction.bench import _stats

    st = _stats([1e-3, 2e-3, 9e-3, 3e-3], [2, 2, 0, 2], [5, 5, 0, 5], {"n_variables": 1, "n_constraints": 1, "nnz": 1},
                [True, True, False, True])
    assert st["fallback_steps"] == 1 and st["median_planned_step_s"] == pytest.approx(2e-3)
    assert st["median_step_s"] == pytest.approx(2.5e-3)
    assert _stats([1e-3], [0], [0], {}, [False])["median_planned_step_s"] is None
    case = {"method": "granularity", "solver": "auto", "N": 40, **st}
    out = {"cases": [case], "reference": [], "ratio_granularity_vs_single": {}, "rpi_seconds": 0.0,
           "peak_rss_mb": 1.0}
    text = format_bench(out)
    assert "granularity auto N=40: 1/4, 2.000 ms" in text and "1/4" in text.splitlines()[1]


def test_bench_separates_the_steps_the_machine_took_away():
    """With each step's CPU time, a case gives the CPU-time median and p99 and counts the steps whose wall time
    exceeds their CPU time by more than a millisecond (descheduled); the table shows the CPU p99 and names them."""
    from granmpc.study.reproduction.bench import PREEMPTED_S, _stats

    wall = [1e-3, 1.1e-3, 5.4e-3, 1.2e-3, 1.0e-3]
    cpu = [1e-3, 1.1e-3, 1.3e-3, 1.2e-3, 1.0e-3 - 0.5 * PREEMPTED_S]  # the third lost 4.1 ms, the last none
    st = _stats(wall, [2] * 5, [5] * 5, {"n_variables": 1, "n_constraints": 1, "nnz": 1}, [True] * 5, cpu)
    assert st["preempted_steps"] == 1
    assert st["median_cpu_step_s"] == pytest.approx(1.1e-3)
    assert st["p99_cpu_step_s"] == pytest.approx(float(np.percentile(cpu, 99)))
    assert st["p99_step_s"] > 5e-3 > 1.3e-3 >= st["p99_cpu_step_s"]
    out = {"cases": [{"method": "granularity", "solver": "auto", "N": 20, **st}], "reference": [],
           "ratio_granularity_vs_single": {}, "rpi_seconds": 0.0, "peak_rss_mb": 1.0}
    text = format_bench(out)
    assert "CPU p99" in text.splitlines()[0] and f"{1e3 * st['p99_cpu_step_s']:.2f}" in text.splitlines()[1]
    assert "descheduled" in text and "granularity auto N=20: 1/5" in text
    assert "descheduled" not in format_bench({**out, "cases": [{**out["cases"][0], "preempted_steps": 0}]})


def test_the_reference_restarts_after_a_failure_and_counts_only_its_successes(monkeypatch, robot):
    """A failed IPOPT solve is no warm start (the next one holds x0 again) and no reference: the row's
    ``median_success_step_s`` and the speed-ups use the successful solves only (the median over all solves, failed
    ones included, stays beside them)."""
    pytest.importorskip("casadi", reason="the reference needs the 'nlp' extra")
    from granmpc.solvers.reference import ReferenceNLP, ReferenceResult
    from granmpc.study.reproduction import bench as B

    guesses, outcome = [], iter([True, False, False, True, True])
    seconds = iter([0.010, 0.500, 0.400, 0.020, 0.030])

    def fake_solve(self, state, k, initial_guess=None):
        guesses.append(initial_guess)
        return ReferenceResult(0.0, [], np.asarray(state), next(outcome), "", 5, next(seconds))

    monkeypatch.setattr(ReferenceNLP, "solve", fake_solve)
    visited = [(k, robot.initial_state) for k in range(5)]
    row = B._reference_row(robot, 12, B.study_tightening(robot, "paper"), visited)
    assert guesses[0] is None and guesses[1] is not None and guesses[1].success  # after a success: its solution
    assert guesses[2] is None and guesses[3] is None  # after a failure: held at x0 again
    assert guesses[4] is not None and guesses[4].success
    assert row["successes"] == 3 and row["median_success_step_s"] == pytest.approx(0.020)
    assert row["median_step_s"] == pytest.approx(0.030)
    out = {"cases": [{"method": m, "N": 12, "solver": "auto", "median_step_s": 0.001, "mean_step_s": 0.001,
                      "median_cpu_step_s": 0.002} for m in ("granularity", "single_rsmpc", "single_rmpc")],
           "reference": [dict(row, median_success_cpu_s=0.030)], "solvers": ["auto"]}
    B._summary(out, [12], True)
    assert out["speedup_vs_reference_cpu"]["single_rmpc"]["12"] == pytest.approx(15.0)  # CPU time of both
    assert out["speedup_vs_reference"]["granularity"]["12"] == pytest.approx(20.0)
    assert out["speedup_vs_reference_all_solves"]["granularity"]["12"] == pytest.approx(30.0)


def test_a_reference_that_solves_nothing_at_some_horizon(tmp_path):
    """A horizon where IPOPT solved no state has no speed-up against successful solves ('none solved' in the table,
    its all-solves figure beside), the reference's exponent is fitted over the horizons it solved (and says which),
    and the figure draws only those."""
    from granmpc.study.reproduction.bench import _summary, plot_bench

    def ref(N, ok, med):
        return {"method": "granularity", "N": N, "solver": "ipopt", "median_step_s": 0.1 * N / 20, "p95_step_s": 1.0,
                "p99_step_s": 1.0, "scp_iterations": 1.0, "qp_iterations": 9.0, "n_variables": 1, "n_constraints": 1,
                "steps": 4, "successes": ok, "median_success_step_s": med}

    cases = [{"method": m, "N": N, "solver": "auto", "median_step_s": 1e-3 * N / 20, "mean_step_s": 1e-3 * N / 20,
              "p95_step_s": 1e-3, "p99_step_s": 1e-3, "scp_iterations": 2.0, "qp_iterations": 5.0, "n_variables": 1,
              "n_constraints": 1, "steps": 4}
             for m in ("granularity", "single_rsmpc", "single_rmpc") for N in (20, 40, 80)]
    out = {"cases": cases, "reference": [ref(20, 3, 0.02), ref(40, 0, None), ref(80, 2, 0.08)], "solvers": ["auto"],
           "rpi_seconds": 0.0, "peak_rss_mb": 1.0}
    _summary(out, [20, 40, 80], True)
    assert set(out["speedup_vs_reference"]["granularity"]) == {"20", "80"}
    assert out["speedup_vs_reference_all_solves"]["granularity"]["40"] == pytest.approx(100.0)
    assert out["reference_exponent_horizons"] == [20, 80]
    assert out["exponent"]["reference"] == pytest.approx(1.0)  # 0.02 -> 0.08 over 20 -> 80
    text = format_bench(out)
    assert "N=40: none solved (100.0x)" in text and "N=20: 20.0x (100.0x)" in text
    plot_bench({"side choice": out}, tmp_path / "b.png")
    assert (tmp_path / "b.png").stat().st_size > 1000
    none = {**out, "reference": [ref(20, 0, None)]}
    _summary(none, [20], True)
    assert none["speedup_vs_reference"]["granularity"] == {} and "none solved" in format_bench(none)


def test_frozen_reference_states_are_recorded_once_and_then_solved(monkeypatch, tmp_path):
    """``reference_states``: a horizon the file lacks is recorded from the run's visited states; a later run (here
    with a single start, whose own states differ) solves the reference at the file's states, not at its own."""
    pytest.importorskip("casadi", reason="the reference needs the 'nlp' extra")
    from granmpc.solvers.reference import ReferenceNLP, ReferenceResult
    from granmpc.study.reproduction import bench as B

    solved = []

    def fake_solve(self, state, k, initial_guess=None):
        solved.append((k, np.asarray(state).copy()))
        return ReferenceResult(0.0, [], np.asarray(state), True, "", 5, 0.01)

    monkeypatch.setattr(ReferenceNLP, "solve", fake_solve)
    path = tmp_path / "states.json"
    first = B.bench((12,), 4, 1, reference_states=path, progress=False)
    assert path.exists() and "recorded in this run" in first["reference_settings"]["states"]
    frozen = B.read_frozen_states(path)[12]
    assert [k for k, _ in frozen] == [0, 1, 2, 3] and len(solved) == 4
    solved.clear()
    second = B.bench((12,), 4, 1, reference_states=path, progress=False, side_choice=False)
    assert second["reference_settings"]["states"] == f"frozen: {path}"
    assert all(k == kf and np.array_equal(x, xf) for (k, x), (kf, xf) in zip(solved, frozen)) and len(solved) == 4
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValidationError, match="reference-states"):
        B.bench((12,), 2, 1, reference_states=tmp_path / "bad.json", progress=False)


def test_the_side_choices_price_compares_each_step_with_its_own_start():
    """Whole steps against their own starts, on the same steps: means and p90s of the QPs, CPU and wall time."""
    d = {"scp": [10, 2, 2, 4], "side_scp": [8, 0, 0, 1], "cpu": [0.010, 0.001, 0.001, 0.003],
         "side_cpu": [0.008, 0.0, 0.0, 0.001], "t": [0.010, 0.001, 0.001, 0.003], "side_t": [0.008, 0.0, 0.0, 0.001]}
    p = side_price(d)
    assert p["own_qps_mean"] == pytest.approx(2.25) and p["ratio_qps_mean"] == pytest.approx(18 / 9)
    assert p["own_qps_p90"] == pytest.approx(np.percentile([2, 2, 2, 3], 90))
    assert p["ratio_qps_p90"] == pytest.approx(np.percentile([10, 2, 2, 4], 90) / np.percentile([2, 2, 2, 3], 90))
    assert p["own_cpu_mean"] == pytest.approx(1.5) and p["ratio_cpu_mean"] == pytest.approx(15 / 6)
    assert p["ratio_time_mean"] == pytest.approx(p["ratio_cpu_mean"])
    assert side_price({**d, "side_scp": [0] * 4, "side_cpu": [0.0] * 4, "side_t": [0.0] * 4})["ratio_qps_mean"] == 1.0
