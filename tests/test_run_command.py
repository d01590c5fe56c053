"""``granmpc run``: one episode of any scenario file — record, figure, animation — with nothing robot-shaped."""

import json

import pandas as pd

from granmpc.cli import main
from granmpc.study.scenario import scenario_path

BASE = scenario_path("robot_paper").read_text()


def _renamed_without_box(tmp_path):
    """The robot with other state names (x, u, y, w), other model names, no box and no [paper] table."""
    s = BASE[: BASE.index('[[obstacles]]\nkind = "box"')] + BASE[BASE.index("[methods.granularity]"):]
    s = s[: s.index("[paper]")]
    for a, b in (('"px"', '"x"'), ('"py"', '"y"'), ('"vx"', '"u"'), ('"vy"', '"w"'), ("detailed", "fine"),
                 ('"coarse"', '"rough"'), ("models.coarse", "models.rough")):
        s = s.replace(a, b)
    s = s.replace("target_radius = 0.5", 'target_radius = 0.5\nposition_coordinates = ["x", "y"]')
    p = tmp_path / "mine.toml"
    p.write_text(s)
    return p


def _png(path):
    return path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


def test_run_writes_record_figure_and_animation(tmp_path, capsys):
    path = _renamed_without_box(tmp_path)
    out = tmp_path / "ep"
    assert main(["run", str(path), "--method", "single_rmpc", "--steps", "15", "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "single_rmpc" and summary["steps"] == 15
    assert summary["steps_violating_a_true_constraint"] == 0 and summary["fallback_steps"] == 0
    df = pd.read_parquet(out / "run.parquet")
    assert {"x", "u", "y", "w"} <= set(df.columns) and len(df) == 16  # 15 steps and the final state
    from granmpc.study.results import Run

    run = Run.from_frame(df)  # the record reads back with the system's own names
    assert run.state_names == ("x", "u", "y", "w") and run.coordinates == ("x", "y") and run.steps == 15
    assert _png(out / "trajectory.png")
    assert (out / "run.gif").read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_run_of_the_bundled_robot_without_animation(tmp_path, capsys):
    out = tmp_path / "robot"
    assert main(["run", "--steps", "10", "--out", str(out), "--no-animation"]) == 0
    assert json.loads(capsys.readouterr().out)["method"] == "granularity"
    assert _png(out / "trajectory.png") and not (out / "run.gif").exists()


def test_run_errors_are_one_line(tmp_path, capsys):
    path = _renamed_without_box(tmp_path)
    for argv, needle in ((["--method", "fastest"], "unknown method 'fastest'"), (["--steps", "0"], "--steps must be")):
        assert main(["run", str(path), "--out", str(tmp_path / "x"), *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("granmpc: error:") and needle in err and "\n" not in err
    bad = tmp_path / "bad.toml"
    bad.write_text(path.read_text().replace("dt = 0.2", "dt = -1"))
    assert main(["run", str(bad)]) == 2
    assert "'scenario.dt'" in capsys.readouterr().err


def test_step_takes_a_state_and_k(capsys):
    assert main(["step", "--state", "8,2,1.2,0", "--k", "12", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["k"] == 12 and out["state"] == [8.0, 2.0, 1.2, 0.0] and out["status"] == "optimal"
    assert set(out["sides"]) == {"moving obstacle", "static box"}
    for argv, needle in ((["--state", "1,2"], "--state must have 4 finite entries (px, vx, py, vy)"),
                         (["--state", "a,b"], "--state must be comma-separated numbers"),
                         (["--k", "-1"], "--k must be a non-negative integer")):
        assert main(["step", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("granmpc: error:") and needle in err and "\n" not in err


def test_sets_names_the_systems_own_states(tmp_path, capsys):
    """`granmpc sets` labels the tightened bounds by the model's own state and input names; the paper's rows only
    where the scenario has a [paper] table."""
    path = _renamed_without_box(tmp_path)
    assert main(["sets", str(path)]) == 0
    out = capsys.readouterr().out
    assert "u_nom in" in out and "y_nom in" in out and "ax_nom in" in out
    assert "moving obstacle: robust semi-axes" in out and "paper:" not in out and "|a_nom|" not in out
    assert main(["sets"]) == 0
    assert "paper: |a_nom| <=" in capsys.readouterr().out


def test_validate_prints_what_the_method_computes(tmp_path, capsys):
    """Z, the tightened sets, the projected sets and the covariance at the switch, from the file alone."""
    assert main(["validate", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    det, coarse = rep["models"]["detailed"], rep["models"]["coarse"]
    assert det["tube"]["s"] == 79 and det["tube"]["support_along_states"]["px"] == 0.070755
    assert coarse["state_set"] == {"py": [-0.5, 2.5]}  # projected from the detailed model (Assumption 1b)
    robust, stoch = rep["methods"]["granularity"]["segments"]
    assert robust["tightened_input_bounds"]["ax"] == [-2.415141, 2.415141]
    assert robust["tightened_state_bounds"]["py"] == [-0.429245, 2.429245]
    assert stoch["first_step"] == 7 and stoch["covariance_at_first_step_diagonal"] == [0.140288, 0.103049]
    assert rep["methods"]["granularity"]["qp"]["variables"] == 100
    assert main(["validate", str(_renamed_without_box(tmp_path))]) == 0
    assert "X ⊖ Z {'u': [-2.836718, 2.836718]" in capsys.readouterr().out
    bad = tmp_path / "bad.toml"
    bad.write_text(BASE.replace("risk = 0.8 ", "risk = 2 "))
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("granmpc: error:") and "'scenario.risk'" in err and "\n" not in err


def test_the_trajectory_figure_shows_a_moving_obstacle_where_the_path_passed_it(tmp_path, monkeypatch):
    """The quadrotor passes the moving bird: the figure fills the bird where it was at the step the real path came
    nearest it (that step by brute force over the recorded positions and the bird's own centres), draws its
    other positions faded, and names every drawn set in the legend."""
    import matplotlib.pyplot as plt
    import numpy as np

    from granmpc.study.episode import _closest_approach, trajectory_figure
    from granmpc.study.results import simulate_run
    from granmpc.study.scenario import load_scenario

    scen = load_scenario("planar_quadrotor")
    ctrl = scen.controller("granularity")
    run = simulate_run(scen, ctrl, method="granularity", seed=0)
    bird = scen.obstacles[0]
    p = run.positions()
    dist = [float(np.hypot(*(p[k] - bird.centers([k])[0]))) for k in range(len(p))]
    kc = _closest_approach(bird, p)
    assert kc == int(np.argmin(dist)) and 0 < kc < len(p) - 1
    figs = []
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    trajectory_figure(run, scen, ctrl, tmp_path / "t.png", k=8)
    labels = [t.get_text() for t in figs[-1].axes[0].get_legend().get_texts()]
    assert f"bird at k = {kc}, the closest approach" in labels and "building" in labels
    assert {"state bounds", "real path", "target", "tube x̄ ⊕ Z"} <= set(labels)
    assert any(lab.startswith("bird at k = 0, ") for lab in labels)
    ax = figs[-1].axes[0]
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel().startswith("z [m]")  # the scenario's units
    assert (tmp_path / "t.png").stat().st_size > 10_000



def test_the_animation_draws_the_plan_the_tube_the_target_and_the_bounds(tmp_path, monkeypatch):
    """Each frame of granmpc run's GIF shows the plan made at that step (robust and stochastic parts, the tube
    outlines around the robust one), on axes that hold the state bounds (the quadrotor's 0 <= z <= 6) and the
    target."""
    import matplotlib.animation as anim
    import numpy as np

    from granmpc.study.episode import episode_animation
    from granmpc.study.results import simulate_run
    from granmpc.study.scenario import load_scenario

    scen = load_scenario("planar_quadrotor")
    ctrl = scen.controller("granularity")
    run = simulate_run(scen, ctrl, method="granularity", seed=0)
    seen = {}

    class Frames:
        def __init__(self, fig, func, frames, blit):
            seen["fig"], seen["draw"] = fig, func

        def save(self, path, writer):
            seen["artists"] = seen["draw"](10)

    monkeypatch.setattr(anim, "FuncAnimation", Frames)
    episode_animation(run, scen, tmp_path / "a.gif", ctrl=ctrl)
    ax = seen["fig"].axes[0]
    lines = {ln.get_label(): ln for ln in ax.lines}
    assert len(lines["robust plan"].get_xdata()) == len(run.robust_plans[10])
    assert len(lines["stochastic plan"].get_xdata()) > 0 and "target" in lines
    tubes = [a for a in seen["artists"] if hasattr(a, "get_color") and a.get_color() == "tab:green"]
    assert len(tubes) > len(run.robust_plans[10])  # (the robust plan and a tube outline at each of its steps)
    lo, hi = ax.get_ylim()
    assert lo < 0.0 and hi > 6.0 and np.isclose(lines["target"].get_xdata()[0], 10.0)
