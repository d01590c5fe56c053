"""Closed-loop simulation, campaigns (atomic files, resume), summary from Parquet, figures, reproduce CLI."""

import json
import re
import struct

import numpy as np
import pandas as pd
import pytest

from granmpc.cli import main
from granmpc.constraints import LinearRows
from granmpc.errors import ValidationError
from granmpc.settings import BACKOFF, RESIDUAL_TOLERANCE
from granmpc.simulate import DisturbanceMode, simulate, true_violations
from granmpc.study.campaign import RunSpec, campaign_specs, code_version, load_runs, run_campaign
from granmpc.study.reproduction.config import DEFAULT_ELLIPSE_MARGIN, StudyConfig, TighteningMode
from granmpc.study.reproduction.outcomes import outcome
from granmpc.study.reproduction.paper import literal_margin, study_controller, study_tightening
from granmpc.study.reproduction.reproduce import reproduce, summarize
from granmpc.study.results import Run, simulate_run

#: x0 - x_nom_0 in Z holds to the accuracy a QP solution is accepted with (the rows of Z carry no back-off; the
#: back-off of the other rows absorbs this much, see docs/guarantees.md)
TUBE_TOL = BACKOFF + RESIDUAL_TOLERANCE

METHODS = ("granularity", "single_rsmpc", "single_rmpc")


@pytest.fixture(scope="module")
def short_run(robot):
    ctrl = study_controller(robot, "granularity", "paper")
    return simulate_run(robot, ctrl, method="granularity", seed=3, max_steps=12,
                        labels={"tightening": "paper", "ellipse_margin": 0.3})


def test_simulate_follows_the_real_system(robot, short_run):
    r = short_run
    det = robot.models["detailed"]
    assert r.steps == 12 and r.states.shape == (13, 4) and r.inputs.shape == (12, 2)
    # x_{k+1} = A x_k + B u_k + d_k exactly, d_k in D (velocities only)
    pred = r.states[:-1] @ det.A.T + r.inputs @ det.B.T + r.disturbances
    np.testing.assert_allclose(r.states[1:], pred, atol=1e-12)
    assert np.all(np.abs(r.disturbances[:, [1, 3]]) <= 0.1) and np.all(r.disturbances[:, [0, 2]] == 0)
    # stage cost of the paper's comparison, l = ||x - (19,0,0,0)||_Q + ||u||_R
    Q, R = np.diag([1, 0.1, 1, 0.1]), np.diag([0.1, 0.1])
    e = r.states[:-1] - [19, 0, 0, 0]
    np.testing.assert_allclose(r.stage_cost, np.einsum("ki,ij,kj->k", e, Q, e)
                               + np.einsum("ki,ij,kj->k", r.inputs, R, r.inputs), rtol=1e-12)
    # tube: the real state stays in x_nom + Z at every step (Z from D)
    Z = study_tightening(robot, "paper").Z
    err = r.states[:-1] - r.nominal
    assert np.all(Z.to_polytope().H @ err.T <= Z.to_polytope().h[:, None] + TUBE_TOL)
    assert len(r.robust_plans) == 12 and r.robust_plans[0].shape == (8, 2)
    assert r.stochastic_plans[0].shape == (14, 2)
    # the robust prediction starts at the measured position and ends on the nominal plan (Phi stable)
    np.testing.assert_allclose(r.robust_predictions[5][0], r.positions()[5], atol=1e-12)


def test_seeded_runs_are_reproducible(robot, short_run):
    again = simulate_run(robot, study_controller(robot, "granularity", "paper"), method="granularity", seed=3,
                         max_steps=12)
    np.testing.assert_array_equal(again.disturbances, short_run.disturbances)
    np.testing.assert_allclose(again.states, short_run.states, atol=1e-9)
    other = simulate_run(robot, study_controller(robot, "granularity", "paper"), seed=4, max_steps=3)
    assert not np.allclose(other.disturbances, short_run.disturbances[:3])


def test_parquet_round_trip(tmp_path, short_run):
    f = tmp_path / "r.parquet"
    short_run.to_frame().to_parquet(f, index=False)
    back = Run.from_frame(pd.read_parquet(f))
    for name in ("states", "inputs", "disturbances", "nominal", "stage_cost", "solve_time", "residual"):
        np.testing.assert_array_equal(getattr(back, name), getattr(short_run, name))
    assert list(back.status) == list(short_run.status) and back.seed == 3 and back.method == "granularity"
    for a, b in zip(back.stochastic_plans, short_run.stochastic_plans):
        np.testing.assert_array_equal(a, b)
    assert back.labels["ellipse_margin"] == 0.3


def _same_run(a: Run, b: Run) -> None:
    from dataclasses import fields

    for f in fields(Run):
        u, v = getattr(a, f.name), getattr(b, f.name)
        if isinstance(u, np.ndarray):
            assert u.dtype == v.dtype and u.shape == v.shape, f.name
            np.testing.assert_array_equal(u, v, err_msg=f.name)
        elif isinstance(u, list):
            assert len(u) == len(v), f.name
            for p, q in zip(u, v):
                assert p.dtype == q.dtype and p.shape == q.shape, f.name
                np.testing.assert_array_equal(p, q)
        elif isinstance(u, dict):
            assert u.keys() == v.keys() and all(type(u[k]) is type(v[k]) for k in u), f.name
            assert all(u[k] == v[k] or (u[k] != u[k] and v[k] != v[k]) for k in u), f.name
        else:
            assert u == v and type(u) is type(v), f.name


def test_the_pyarrow_reader_gives_the_pandas_readers_run(robot, tmp_path, short_run):
    """The campaign's reader of run files (pyarrow, no pandas) and :meth:`Run.from_frame` give the same record,
    for a run with plans of every kind, one without a stochastic segment (empty plan columns), a missing numeric
    label (``nan``) and a file whose rows are not in step order."""
    import pyarrow.parquet as pq

    from granmpc.study.results import run_from_table

    rmpc = simulate_run(robot, study_controller(robot, "single_rmpc", "paper"), method="single_rmpc", seed=1,
                        max_steps=5, labels={"ellipse_margin": float("nan"), "run": 2})
    for i, (run, shuffle) in enumerate([(short_run, False), (rmpc, False), (short_run, True)]):
        df = run.to_frame()
        if shuffle:
            df = df.iloc[::-1]
        f, g = tmp_path / f"r{i}.parquet", tmp_path / f"t{i}.parquet"
        df.to_parquet(f, index=False)
        pq.write_table(run.to_table(), g)  # the campaign's writer: the same record without pandas
        ref = Run.from_frame(pd.read_parquet(f))
        for back in (run_from_table(pq.read_table(f)), run_from_table(pq.read_table(g)),
                     Run.from_frame(pd.read_parquet(g))):
            _same_run(back, ref)
    assert all(p.shape == (0, 2) for p in run_from_table(pq.read_table(tmp_path / "r1.parquet")).stochastic_plans)


def test_worst_case_disturbance_is_a_vertex_towards_the_obstacle(robot):
    ctrl = study_controller(robot, "granularity", "paper")
    r = simulate_run(robot, ctrl, seed=0, disturbance="worst-case", max_steps=6)
    assert np.all(np.abs(r.disturbances[:, [1, 3]]) == 0.1)
    # at the start the nearest true constraint is the road's lower bound p_y >= -0.5: push down
    assert np.all(r.disturbances[:2, 3] == -0.1)
    with pytest.raises(ValueError, match="disturbance must be one of"):
        simulate_run(robot, ctrl, disturbance="gaussian", max_steps=2)


def test_generic_closed_loop_record(robot):
    """The core loop knows no scenario: start state, step limit, stop rule and record are the caller's."""
    ctrl = study_controller(robot, "granularity", "paper")
    loop = simulate(ctrl, robot.initial_state, 4, seed=3, disturbance=DisturbanceMode.UNIFORM)
    assert loop.steps == 4 and not loop.stopped and len(loop.plans) == 4
    assert loop.disturbance_mode is DisturbanceMode.UNIFORM and loop.state_names == ("px", "vx", "py", "vy")
    # the same draws as the study's run of seed 3: one rng.uniform(D.lower, D.upper) per step
    D = robot.models["detailed"].disturbance
    rng = np.random.default_rng(3)
    np.testing.assert_array_equal(loop.disturbances, [rng.uniform(D.lower, D.upper) for _ in range(4)])
    assert [p.kind for p in loop.plans[0]] == ["robust", "stochastic"]
    stopped = simulate(ctrl, robot.initial_state, 10, stop=lambda x, k: k == 2, record_plans=False)
    assert stopped.stopped and stopped.steps == 2 and stopped.states.shape == (3, 4) and stopped.plans == []
    with pytest.raises(ValueError, match="steps must be a positive integer"):
        simulate(ctrl, robot.initial_state, 0)


def test_true_violations_of_known_points(robot):
    X = np.zeros((4, 4))
    X[0, [0, 2]] = [6.0, 0.5]   # inside the unit safety circle of the obstacle at k = 0
    X[1, [0, 2]] = [12.0, 1.6]  # inside the box enlarged by the robot radius (11-0.5 .. 15+0.5, 1.5 ..)
    X[2, [0, 2]] = [0.0, 2.7]   # above the road bound 2.5
    X[3, [0, 1, 2]] = [0.0, 3.5, 0.0]  # too fast, but not a collision
    det = robot.models["detailed"]
    v = true_violations(X, det, robot.obstacles, robot.sets["detailed"][0])
    assert v["moving obstacle"][0] == pytest.approx(1 - 0.25) and v["moving obstacle"][1:].max() == 0
    assert v["static box"][1] == pytest.approx(0.1) and v["static box"][[0, 2, 3]].max() == 0
    assert v["position bounds"][2] == pytest.approx(0.2) and v["other state bounds"][3] == pytest.approx(0.5)


def test_steady_state_fallback_brakes_at_the_last_planned_position(robot):
    ctrl = robot.controller("granularity")
    xs, us = ctrl.rest_point(np.array([4.0, 2.0, 1.0, -1.0]))
    np.testing.assert_allclose(xs, [4.0, 0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(us, [0.0, 0.0], atol=1e-12)


def test_paper_tightening_uses_published_values(robot):
    tt = study_tightening(robot, "paper-literal")
    np.testing.assert_allclose(tt.state_set.upper[[1, 2, 3]], [2.26, 2.22, 2.26])
    np.testing.assert_allclose(tt.input_set.upper, [1.73, 1.73])
    np.testing.assert_allclose(tt.obstacles["moving obstacle"].semi_axes, [2.10, 2.10])
    np.testing.assert_allclose(tt.obstacles["static box"].lower, [10.2, 1.2])
    assert literal_margin(robot) == pytest.approx(1.10)
    paper = study_tightening(robot, "paper")
    np.testing.assert_allclose(paper.obstacles["moving obstacle"].semi_axes, 1 + DEFAULT_ELLIPSE_MARGIN)
    assert study_tightening(robot, "computed") is None
    with pytest.raises(ValueError, match="tightening must be one of"):
        study_tightening(robot, "exact")
    # the controller's robust rows are the published ones, not X - Z
    ctrl = study_controller(robot, "single_rmpc", "paper-literal")
    rows, lo, hi = ctrl.tightening[0].state_rows(LinearRows.from_set(robot.sets["detailed"][0], 4))
    np.testing.assert_allclose(hi, [2.26, 2.22, 2.26])


@pytest.mark.slow
def test_published_ellipse_blocks_and_the_default_margin_passes(robot):
    """The literal values block the R+SMPC methods, with the side choice too; at the default margin every method
    passes, RMPC included: the paper's "RMPC never passes" does not hold for the global side choice."""
    res = {}
    for mode in ("paper-literal", "paper"):
        for m in METHODS:
            run = simulate_run(robot, study_controller(robot, m, mode), method=m, seed=0)
            res[mode, m] = outcome(run, robot)
    assert not res["paper-literal", "granularity"]["passed"]
    assert not res["paper-literal", "single_rsmpc"]["passed"]
    assert all(res["paper", m]["passed"] for m in METHODS)
    assert res["paper", "single_rmpc"]["obstacle_side"].split()[:2] == ["-px", "+py"]  # behind, then above it
    assert not any(o["collision"] for o in res.values())


def _campaign(tmp, specs):
    return run_campaign(specs, tmp, jobs=1, progress=False)


def test_run_keys_spell_out_every_setting_and_identity(robot):
    from granmpc.study.reproduction.paper import PAPER_FACTORY, paper_options

    spec = campaign_specs(("granularity",), 1, StudyConfig(max_steps=6), code="0.1.0+abc", factory=PAPER_FACTORY,
                          options=paper_options("paper"))[0]
    assert spec.key.startswith("main__granularity__paper-0.7000-hold__uniform__sides__auto__steps-6__seed0__"
                               "robot_paper__run0000__")
    assert spec.option("tightening") == "paper" and spec.option("ellipse_margin") == 0.7
    assert spec.scenario_hash == robot.content_hash and re.fullmatch(r"[0-9a-f]{12}", spec.key.rsplit("__")[-1])
    fields = {f: getattr(spec, f) for f in RunSpec.__dataclass_fields__}
    # any other value of any field, the code version and the scenario hash included, gives another file
    for name, other in (("code", "0.1.0+abd"), ("scenario_hash", "0" * 64), ("solver", "osqp"),
                        ("options", tuple(paper_options("paper", 0.35).items())), ("max_steps", 7),
                        ("options", tuple(paper_options("paper", cold_start="above").items())), ("seed", 1),
                        ("side_choice", False), ("factory", ""), ("factory", "mylab.controllers:tuned")):
        assert RunSpec(**{**fields, name: other}).key != spec.key
    assert RunSpec(**fields).key == spec.key
    own = campaign_specs(("granularity",), 1, StudyConfig(max_steps=6), code="0.1.0+abc")[0]
    assert own.factory == "" and own.options == () and "__granularity__own__" in own.key
    with pytest.raises(ValidationError, match="factory must be 'package.module:function'"):
        RunSpec(**{**fields, "factory": "not a path"})
    assert re.fullmatch(r"\d+\.\d+\.\d+\+[0-9a-f]{12}", code_version())


def test_resume_completes_only_missing_runs_and_equals_uninterrupted(tmp_path):
    specs = campaign_specs(METHODS, 2, StudyConfig(max_steps=6))
    full = tmp_path / "full"
    _campaign(full, specs)
    part = tmp_path / "part"
    first = _campaign(part, specs[:4])  # "interrupted" after 4 of 6 runs
    assert len(first.done) == 4
    (part / "runs" / ".stale.999.tmp").write_text("half-written")  # left by a killed worker
    again = _campaign(part, specs)
    assert [s.key for s in again.done] == [s.key for s in specs[4:]]
    assert [s.key for s in again.skipped] == [s.key for s in specs[:4]]
    assert not list((part / "runs").glob(".*.tmp"))
    a, b = load_runs(full, specs), load_runs(part, specs)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.states, y.states)
        np.testing.assert_array_equal(x.inputs, y.inputs)
        assert list(x.status) == list(y.status)
    third = _campaign(part, specs)
    assert not third.done and len(third.skipped) == 6


def test_parallel_campaign_equals_serial(tmp_path):
    specs = campaign_specs(("granularity", "single_rmpc"), 2, StudyConfig(max_steps=5))
    _campaign(tmp_path / "serial", specs)
    run_campaign(specs, tmp_path / "parallel", jobs=2, progress=False)
    for x, y in zip(load_runs(tmp_path / "serial", specs), load_runs(tmp_path / "parallel", specs)):
        np.testing.assert_array_equal(x.states, y.states)


def test_failed_run_is_reported_and_others_saved(tmp_path):
    config = StudyConfig(max_steps=3)
    specs = campaign_specs(("granularity",), 1, config) + campaign_specs(("no_such_method",), 1, config)
    res = _campaign(tmp_path, specs)
    assert len(res.done) == 1 and len(res.failed) == 1
    key = next(iter(res.failed))
    assert "no_such_method" in key and "unknown method" in res.failed[key]
    assert (tmp_path / "failed" / f"{key}.txt").exists()


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    config = StudyConfig(runs=2, jobs=2, sweep_runs=1, side_runs=1, max_steps=24, sweep_margins=(0.3,))
    summary = reproduce(out, config, progress=False, log=lambda *a: None)
    return out, summary


@pytest.mark.slow
def test_summary_is_recomputed_from_the_parquet_files(small_study):
    out, summary = small_study
    assert json.loads((out / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert set(summary["methods"]) == set(METHODS) and summary["runs"] == 2
    # independent recomputation from the raw files with pandas only
    frames = [pd.read_parquet(f) for f in sorted((out / "main" / "runs").glob("*.parquet"))]
    assert len(frames) == 6
    df = pd.concat(frames)
    steps = df[df["status"] != "end"]
    for m in METHODS:
        t = steps.loc[steps["method"] == m, "solve_time_s"]
        assert summary["methods"][m]["mean_solve_time_s"] == pytest.approx(t.mean(), rel=1e-12)
        assert summary["methods"][m]["median_solve_time_s"] == pytest.approx(t.median(), rel=1e-12)
        fb = steps.loc[steps["method"] == m, "status"].isin(["fallback", "fallback_exhausted", "no_plan"]).sum()
        assert summary["methods"][m]["fallback_steps"] == fb
        outside = (steps.loc[steps["method"] == m, ["ax", "ay"]].abs() > 3 + 1e-9).any(axis=1).sum()
        assert summary["methods"][m]["input_violation_steps"] == outside == 0
    g = steps.loc[steps["method"] == "granularity", "solve_time_s"].mean()
    s = steps.loc[steps["method"] == "single_rsmpc", "solve_time_s"].mean()
    assert summary["solve_time_ratio"] == pytest.approx(g / s, rel=1e-12)
    report = (out / "report.md").read_text()
    assert "| claim | paper | measured | holds | explanation |" in report
    assert re.search(r"issue \d", report, re.I) is None  # the method speaks, not the project's issue numbers
    # the measured ratio printed in the claim table is the summary's, beside the paper's 73 %
    row = next(line for line in report.splitlines() if "of the single-model R+SMPC computation time" in line)
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == "73 %" and cells[2].startswith(f"{100 * summary['solve_time_ratio']:.0f} % (means")
    assert f"{1e3 * summary['methods']['granularity']['mean_solve_time_s']:.2f} ms" in cells[2]
    assert cells[3] == ("yes" if summary["solve_time_ratio"] <= 0.73 else "**no**")
    assert f"(granmpc, {summary['solver']})" in report and summary["solver"] == "auto"


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return struct.unpack(">II", head[16:24])


@pytest.mark.slow
def test_figures_are_built_from_a_small_run(small_study):
    out, _ = small_study
    names = ["scenario", "granularity_k08", "granularity_k16", "granularity_k23", "single_rmpc_k08", "cost",
             "solve_time", "margin_sweep"]
    for n in names:
        w, h = _png_size(out / "figures" / f"{n}.png")
        assert w > 500 and h > 200
        assert (out / "figures" / f"{n}.png").stat().st_size > 10_000
    for m in METHODS:
        gif = (out / "figures" / f"{m}.gif").read_bytes()
        assert gif[:6] in (b"GIF89a", b"GIF87a") and len(gif) > 10_000


@pytest.mark.slow
def test_rerun_of_a_finished_study_reuses_every_run(small_study):
    out, summary = small_study
    msgs = []
    config = StudyConfig(runs=2, jobs=1, sweep_runs=1, side_runs=1, max_steps=24, sweep_margins=(0.3,),
                         figures=False)
    again = reproduce(out, config, progress=False, log=msgs.append)
    assert all(" 0 runs done" in m for m in msgs if "runs done" in m)
    assert again["methods"] == summary["methods"]


def test_summarize_counts_passed_runs(robot, short_run):
    s = summarize([short_run], [outcome(short_run, robot)], TighteningMode.PAPER)
    assert s["methods"]["granularity"]["runs"] == 1 and s["methods"]["granularity"]["passed"] == 0
    assert s["methods"]["single_rmpc"]["runs"] == 0


def test_reproduce_cli_errors_are_one_line(tmp_path, capsys):
    for argv, needle in ((["--runs", "0"], "runs (--runs) must be at least 1"),
                         (["--tightening", "exact"], "--tightening must be one of 'paper', 'paper-literal',"
                                                     " 'computed'; got 'exact'"),
                         (["--disturbance", "gauss"], "--disturbance must be one of"),
                         (["--solver", "cplex"], "--solver must be one of"),
                         (["--runs", "x"], "--runs: invalid int value"),
                         (["--ellipse-margin", "-1"], "ellipse_margin (--ellipse-margin) must be a non-negative"),
                         (["--jobs", "0"], "--jobs must be at least 1")):
        assert main(["reproduce", "--out", str(tmp_path / "x"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("granmpc: error:") and needle in err and "\n" not in err
    (tmp_path / "y").mkdir()
    (tmp_path / "y" / "config.json").write_text(json.dumps({"scenario": "robot_paper", "tightening": "computed"}))
    assert main(["reproduce", "--out", str(tmp_path / "y"), "--runs", "1"]) == 2
    assert "holds a study with tightening = 'computed'" in capsys.readouterr().err


@pytest.mark.slow
def test_the_literal_block_is_not_a_local_optimum(robot):
    """With every published value as printed, neither the side choice nor a single start from a path above the
    obstacle gets granularity R+SMPC past it: the block is the constraints', not the solver's."""
    for options in ({"side_choice": True}, {"side_choice": False, "cold_start": "above"}):
        lit = simulate_run(robot, study_controller(robot, "granularity", "paper-literal", **options),
                           method="granularity", seed=0)
        # (with the recovery phase no step lacks a plan: the robot waits behind the obstacle with plans of its own)
        assert not outcome(lit, robot)["passed"], options
        assert lit.fallback_steps == 0 or lit.infeasible_steps > 0, options
    with pytest.raises(ValueError, match="cold_start must be one of"):
        study_controller(robot, "granularity", cold_start="below")


@pytest.mark.parametrize("method", METHODS)
def test_tube_holds_under_the_worst_case_adversary(robot, method):
    """Vertex disturbances towards the nearest constraint: x - x_nom stays in Z, no true constraint is hit."""
    run = simulate_run(robot, study_controller(robot, method, "paper"), method=method, seed=0,
                       disturbance="worst-case", max_steps=40)
    Zp = study_tightening(robot, "paper").Z.to_polytope()
    ok = np.isin(run.status, ("optimal", "max_iterations", "stalled"))
    err = (run.states[:-1] - run.nominal)[ok]
    assert ok.sum() >= 35 and np.all(Zp.H @ err.T <= Zp.h[:, None] + TUBE_TOL)
    assert not outcome(run, robot)["collision"]


def test_study_config_defaults_and_errors_name_the_option():
    c = StudyConfig()
    assert c.solver == "auto" and c.ellipse_margin == DEFAULT_ELLIPSE_MARGIN == 0.7 and c.runs == 100
    assert c.side_choice is True
    assert c.tightening is TighteningMode.PAPER and c.disturbance is DisturbanceMode.UNIFORM
    assert StudyConfig(disturbance="worst-case").disturbance is DisturbanceMode.WORST_CASE
    for kw, needle in (({"runs": 0}, r"runs \(--runs\) must be at least 1"),
                       ({"side_runs": -1}, r"side_runs \(--side-runs\) must be at least 0"),
                       ({"tightening": "exact"}, r"tightening \(--tightening\) must be one of"),
                       ({"solver": "cplex"}, r"solver \(--solver\) must be one of 'piqp', 'osqp', 'clarabel'"),
                       ({"sweep_margins": (0.3, float("nan"))}, r"sweep_margins \(--sweep-margins\)")):
        with pytest.raises(ValueError, match=needle):
            StudyConfig(**kw)
    with pytest.raises(AttributeError):
        c.runs = 3  # frozen


def test_step_figure_draws_the_enforced_robust_regions(robot):
    """computed: O ⊕ (-C Z) from support functions; paper: the published box and the 1 + margin ellipse."""
    from granmpc.study.reproduction.figures import robust_geometry

    Z = robot.tube("detailed").Z
    hx, hy = Z.support(np.eye(4)[[0, 2]])
    ell, box = robot.obstacles
    for k in (0, 10):
        (e, b), (ylo, yhi) = robust_geometry(robot, "computed", float("nan"), "granularity", k)
        c = ell.centers([k])[0]
        assert e[:, 0].max() == pytest.approx(c[0] + 1 + hx, abs=1e-9)
        assert e[:, 1].max() == pytest.approx(c[1] + 1 + hy, abs=1e-9)
        assert b[:, 0].min() == pytest.approx(box.lower[0] - hx, abs=1e-9)
        assert (ylo, yhi) == pytest.approx((-0.5 + hy, 2.5 - hy))
        # the outline is the polygon of tangent lines of O ⊕ (-C Z): h(θ) = θ·c + ||θ|| + h_Z(-C^T θ)
        t = np.linspace(0, 2 * np.pi, len(e), endpoint=False)
        th = np.column_stack([np.cos(t), np.sin(t)])
        h = th @ c + 1.0 + Z.support(-th @ np.eye(4)[[0, 2]])
        np.testing.assert_allclose((e @ th.T).max(axis=0), h, atol=1e-9)
    (e, b), (ylo, yhi) = robust_geometry(robot, "paper", 0.3, "granularity", 0)
    assert e[:, 0].max() == pytest.approx(ell.center[0] + 1.3) and b[:, 0].min() == pytest.approx(10.2)
    assert (ylo, yhi) == pytest.approx((-0.22, 2.22))


def test_band_and_the_margin_nearest_the_published_one():
    """The band needs RMPC to fail; the default margin is the one nearest the published value at which both R+SMPC
    methods pass in the share of runs without a fallback step in any."""
    from granmpc.study.reproduction.reproduce import band, closest_passing_margin

    def row(margin, method, passed, fallback=0):
        return {"margin": margin, "method": method, "runs": 10, "passed": passed, "pass_rate": passed / 10,
                "runs_with_fallback": fallback}

    table = [row(m, meth, p, fb) for m, cells in {0.3: (10, 10, 10, 0), 0.6: (10, 10, 0, 0), 0.8: (10, 9, 10, 2),
                                                  1.1: (0, 2, 0, 10)}.items()
             for meth, p, fb in zip(("granularity", "single_rsmpc", "single_rmpc"), cells[:3], (cells[3],) * 3)]
    assert band(table, 0.9) == [0.6]
    assert closest_passing_margin(table, 0.9, 1.1) == 0.6  # 0.8 passes 9 of 10 but with fallback steps
    assert closest_passing_margin(table, 0.9, 0.2) == 0.3
    assert closest_passing_margin([r for r in table if r["margin"] > 1], 0.9, 1.1) is None


def test_rmpc_explanation_is_computed_from_the_runs():
    """The report's explanation of RMPC's outcome follows the numbers: the same code writes "a local optimum" only
    where a single start fails and another start passes, and never "does not pass" beside passes."""
    from granmpc.study.reproduction.config import ColdStart, single_start_label
    from granmpc.study.reproduction.report import _rmpc_pass_row

    def methods(passed, runs, ways):
        return {"methods": {"single_rmpc": {"passed": passed, "runs": runs, "ways_past_obstacle": ways}}}

    def texts(main, hold, above):
        summary = {"tightening": "paper", "ellipse_margin": 0.7, "side_choice": True, **methods(*main)}
        extra = {"single-start": {single_start_label("paper", ColdStart.HOLD): methods(*hold),
                                  single_start_label("paper", ColdStart.ABOVE): methods(*above)}}
        return _rmpc_pass_row(summary, extra)

    passing = texts((100, 100, {"above": 100}), (10, 10, {"above": 10}), (10, 10, {"above": 10}))
    assert passing[2].startswith("100 of 100 passed") and passing[3] == "**no**"
    assert "passes in 100 of 100 runs; its trajectories pass the moving obstacle: 100 above" in passing[4]
    assert "local optimum" not in passing[4] and "does not pass" not in passing[4]
    stuck = texts((0, 100, {"behind": 100}), (0, 10, {"behind": 10}), (10, 10, {"above": 10}))
    assert stuck[3] == "yes" and "100 behind" in stuck[4] and "local optimum" in stuck[4]
    blocked = texts((0, 100, {"behind": 100}), (0, 10, {"behind": 10}), (0, 10, {"behind": 10}))
    assert "local optimum" not in blocked[4]


def test_damaged_or_foreign_run_files_are_rejected_and_recomputed(tmp_path):
    """A truncated file, a file that is not Parquet and a valid file of another run under a run's name are each
    moved to rejected/ with the reason, recomputed, and never counted."""
    specs = campaign_specs(("granularity", "single_rmpc"), 2, StudyConfig(max_steps=4), code="0.1.0+abc")
    res = _campaign(tmp_path, specs)
    assert len(res.done) == 4 and not res.rejected
    runs = tmp_path / "runs"
    a, b, c = (runs / f"{s.key}.parquet" for s in specs[:3])
    good = load_runs(tmp_path, specs)
    a.write_bytes(a.read_bytes()[:200])  # truncated
    b.write_text("not a parquet file")  # garbage
    c.write_bytes((runs / f"{specs[3].key}.parquet").read_bytes())  # another run's valid file under c's name
    with pytest.raises(ValueError, match="does not open as Parquet|records granmpc_run_key"):
        load_runs(tmp_path, specs)  # the summary can never count them
    again = _campaign(tmp_path, specs)
    assert set(again.rejected) == {specs[0].key, specs[1].key, specs[2].key}
    assert "does not open as Parquet" in again.rejected[specs[0].key]
    assert "does not open as Parquet" in again.rejected[specs[1].key]
    assert f"records granmpc_run_key = '{specs[3].key}'" in again.rejected[specs[2].key]
    assert len(again.done) == 3 and len(again.skipped) == 1
    assert sorted(p.name for p in (tmp_path / "rejected").iterdir()) == sorted(f.name for f in (a, b, c))
    for r1, r2 in zip(good, load_runs(tmp_path, specs)):
        np.testing.assert_array_equal(r1.states, r2.states)


def test_run_files_of_earlier_versions_read_their_iteration_column(tmp_path, short_run):
    """Files written before the iterations' column was named ``scp_iterations`` (``sqp_iterations``) still read, by
    both readers, as the same record; the former attribute name warns."""
    import pyarrow.parquet as pq

    from granmpc.study.results import run_from_table

    table = short_run.to_table()
    old = table.rename_columns(["sqp_iterations" if c == "scp_iterations" else c for c in table.column_names])
    pq.write_table(old, tmp_path / "old.parquet")
    for back in (run_from_table(pq.read_table(tmp_path / "old.parquet")),
                 Run.from_frame(pd.read_parquet(tmp_path / "old.parquet"))):
        _same_run(back, short_run)
        assert "sqp_iterations" not in back.labels
    with pytest.warns(DeprecationWarning, match="scp_iterations"):
        assert np.array_equal(short_run.sqp_iterations, short_run.scp_iterations)
