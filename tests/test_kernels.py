"""The compiled obstacle rows against each group's own NumPy methods (which the kernel must reproduce)."""

import warnings

import numpy as np
import pytest

from granmpc import _jit
from granmpc.constraints import BoxObstacle, EllipseObstacle, PolytopeObstacle
from granmpc.qp.kernels import FusedRows
from granmpc.study.reproduction.paper import study_controller

pytestmark = pytest.mark.skipif(_jit.kernel_choice() != "numba", reason="numba is not installed")


def _numpy_rows(groups, points, k, backoff):
    n = np.concatenate([g.halfspaces(p, k, backoff)[0].ravel() for g, p in zip(groups, points)])
    c = np.concatenate([g.halfspaces(p, k, backoff)[1] for g, p in zip(groups, points)])
    return n, c


def _hard_points(g, k, rng):
    """Points around the group's geometry: outside, inside, on a centre, on a corner, on the boundary."""
    m, ext = g.geometry.frame(k + g.steps)
    p = m + ext * rng.uniform(-3, 3, size=m.shape)
    p[0] = m[0]  # the centre (ellipse: the fallback direction; box: a face of least penetration)
    p[1] = m[1] + 0.3 * ext  # inside
    p[2] = m[2] + ext  # the frame's corner (on a box corner, outside an ellipse)
    p[3] = m[3] + np.r_[ext[0], np.zeros(ext.size - 1)]  # on the boundary of both
    return p


@pytest.mark.parametrize("method", ["granularity", "single_rsmpc", "single_rmpc"])
def test_fused_rows_equal_the_groups_numpy_rows(robot, method):
    """Every row (normal and bound, margins and back-off included) of the robot's QP, at random points and at
    the corner cases of each geometry, equal to 1e-12 to the groups' own halfspaces and margins."""
    ctrl = study_controller(robot, method, "paper")
    qp, rng = ctrl.qp, np.random.default_rng(1)
    fused = FusedRows.of(qp.obstacle_rows)
    assert fused is not None and fused.rows == sum(g.steps.size for g in qp.obstacle_rows)
    for k in (0, 7, 31):
        for _ in range(20):
            points = [_hard_points(g, k, rng) for g in qp.obstacle_rows]
            n_ref, c_ref = _numpy_rows(qp.obstacle_rows, points, k, qp.backoff)
            n, c = np.empty(n_ref.size), np.empty(c_ref.size)
            fused(np.concatenate(points), k, qp.backoff, n, c)
            np.testing.assert_allclose(n, n_ref, rtol=0, atol=1e-12)
            np.testing.assert_allclose(c, c_ref, rtol=1e-12, atol=1e-12)


def test_the_qp_uses_the_kernel_and_numpy_when_told(robot, monkeypatch):
    """``GRANMPC_KERNEL=numpy`` gives the NumPy path, and the same closed-loop step to 1e-9."""
    fast = study_controller(robot, "granularity", "paper")
    monkeypatch.setenv("GRANMPC_KERNEL", "numpy")
    slow = study_controller(robot, "granularity", "paper")
    assert fast.qp._fused is not None and slow.qp._fused is None
    x = robot.initial_state
    for k in range(3):
        u1, i1 = fast.step(x, k)
        u2, i2 = slow.step(x, k)
        np.testing.assert_allclose(u1, u2, atol=1e-9)
        assert abs(i1.cost - i2.cost) <= 1e-9 * abs(i2.cost)
        x = robot.models["detailed"].A @ x + robot.models["detailed"].B @ u1


def test_three_dimensional_obstacles_and_unsupported_ones():
    """A 3-d ellipse and box (no margin) through the kernel; a polytope keeps the NumPy path."""
    from granmpc.qp.obstacles import ObstacleRows, _no_margin

    rng = np.random.default_rng(2)
    geos = [EllipseObstacle([1, 2, 3], [1, 2, 0.5], velocity=[0.1, 0, -0.2], dt=0.5, coordinates=("x", "y", "z")),
            BoxObstacle([0, 0, 0], [1, 2, 3], coordinates=("x", "y", "z"))]
    groups = [ObstacleRows(0, None, g, g, np.arange(6), np.zeros((6, 3), int), np.zeros((6, 3), int), np.arange(6),
                           _no_margin, first_order=fo) for g in geos for fo in (False, True)]
    fused = FusedRows.of(groups)
    assert fused is not None
    points = [_hard_points(g, 4, rng) for g in groups]
    n_ref, c_ref = _numpy_rows(groups, points, 4, 0.01)
    n, c = np.empty(n_ref.size), np.empty(c_ref.size)
    fused(np.concatenate(points), 4, 0.01, n, c)
    np.testing.assert_allclose(n, n_ref, atol=1e-12)
    np.testing.assert_allclose(c, c_ref, atol=1e-12)
    poly = PolytopeObstacle(np.vstack([np.eye(3), -np.eye(3)]), np.ones(6), coordinates=("x", "y", "z"))
    assert FusedRows.of([*groups, ObstacleRows(0, None, poly, poly, np.arange(6), np.zeros((6, 3), int),
                                               np.zeros((6, 3), int), np.arange(6), _no_margin)]) is None


def test_residual_and_sparse_row_product_equal_numpy():
    """The compiled residual of a CSC matrix and the product of a block of sparse rows against NumPy."""
    import scipy.sparse as sp

    rng = np.random.default_rng(3)
    A = sp.random(40, 30, density=0.2, format="csc", random_state=4)
    x, lo, hi = rng.normal(size=30), -np.abs(rng.normal(size=40)), np.abs(rng.normal(size=40))
    lo[::7], hi[::5] = -np.inf, np.inf
    Ax = A @ x
    ref = max(np.max(Ax - hi, initial=0.0), np.max(lo - Ax, initial=0.0))
    assert ref > 0
    assert _jit.CSCResidual.of(A)(x, lo, hi) == pytest.approx(ref, rel=1e-14)
    S = np.zeros((6, 30))
    rows, cols = np.repeat(np.arange(6), 2), rng.permutation(30)[:12]  # distinct places
    S[rows, cols] = rng.normal(size=12)
    T, v = rng.normal(size=(30, 9)), rng.normal(size=30)
    out, out_v = np.empty((6, 9)), np.empty(6)
    _jit.SparseRowProduct.of(rows, cols)(S, T, v, out, out_v)
    np.testing.assert_allclose(out, S @ T, atol=1e-13)
    np.testing.assert_allclose(out_v, S @ v, atol=1e-13)
    P = sp.random(30, 30, density=0.2, format="csc", random_state=5)
    P = sp.csc_matrix(P @ P.T + sp.eye(30))
    q = rng.normal(size=30)
    quad = _jit.CSCQuadratic.of(P, q, 2.5)
    assert quad(x) == pytest.approx(0.5 * x @ (P @ x) + q @ x + 2.5, rel=1e-13)
    with pytest.raises(ValueError, match=r"x must have shape \(30,\)"):
        quad(x[:29])


def test_the_second_stops_kernels_equal_numpy():
    """The cost's gradient norm ``|P x + q|_inf`` and the moved rows with their largest multiplier, against NumPy."""
    import scipy.sparse as sp

    rng = np.random.default_rng(6)
    P = sp.random(30, 30, density=0.2, format="csc", random_state=7)
    P = sp.csc_matrix(P + P.T)
    q, x = rng.normal(size=30), rng.normal(size=30)
    assert _jit.CSCGradientNorm.of(P, q)(x) == pytest.approx(np.abs(P @ x + q).max(), rel=1e-14)
    cols = np.arange(0, 30, 3)
    assert _jit.CSCGradientNorm.of(P, q, cols)(x) == pytest.approx(np.abs((P @ x + q)[cols]).max(), rel=1e-14)
    starts, rows = np.array([0, 2, 4, 7]), np.array([5, 1, 8, 3])  # rows of 2, 2, 3 and 1 points
    y = rng.normal(size=10)
    new = rng.normal(size=8)
    points = new.copy()
    points[[3, 5]] += [0.5, -2e-3]  # the second row moves by 0.5, the third by 2e-3; the others stay
    moved = _jit.MovedRows.of(starts, rows, 8)
    assert moved(new, points, y, 1e-3) == pytest.approx(max(abs(y[1]), abs(y[8])), rel=1e-15)
    np.testing.assert_array_equal(moved.moved, [False, True, True, False])
    assert moved(new, points, y, 1e-2) == pytest.approx(abs(y[1]), rel=1e-15)
    assert moved(new, new, y, 1e-3) == -1.0 and not moved.moved.any()  # nothing moved
    with pytest.raises(ValueError, match="do not match"):
        moved(new[:7], points[:7], y, 1e-3)
    # against the NumPy path of HorizonQP.solves_relinearised, at random points, and with NaNs (moved; refused)
    for _ in range(20):
        pts = new + rng.normal(scale=2e-3, size=8)
        ref = ~(np.maximum.reduceat(np.abs(new - pts), starts) <= 1e-3)
        worst = moved(new, pts, y, 1e-3)
        np.testing.assert_array_equal(moved.moved, ref)
        assert worst == (np.abs(y[rows[ref]]).max() if ref.any() else -1.0)
    bad = points.copy()
    bad[2] = np.nan  # the first entry of row 1, its second one not moved: the row counts as moved
    bad[3] = new[3]
    assert moved(new, bad, y, 1e-3) == pytest.approx(max(abs(y[1]), abs(y[8])), rel=1e-15) and moved.moved[1]
    y_nan = y.copy()
    y_nan[1] = np.nan
    assert np.isnan(moved(new, bad, y_nan, 1e-3))  # (no threshold accepts it)
    # each entry's move times a scale (the tolerance graded along the horizon): the third row's 2e-3 move, taken at
    # 0.4, is within 1e-3; ones give the unscaled verdicts exactly
    scale = np.ones(8)
    scale[4:7] = 0.4
    assert moved(new, points, y, 1e-3, scale) == pytest.approx(abs(y[1]), rel=1e-15)
    np.testing.assert_array_equal(moved.moved, [False, True, False, False])
    assert moved(new, points, y, 1e-3, np.ones(8)) == moved(new, points, y, 1e-3)
    with pytest.raises(ValueError, match="do not match"):
        moved(new, points, y, 1e-3, scale[:7])


def test_the_qp_objective_is_the_compiled_one_and_equals_numpy(robot):
    """The cost of eq. ``modifiedocp`` at a plan: the compiled pass against ``½ xᵀ P x + qᵀ x + c`` in NumPy."""
    ctrl = study_controller(robot, "granularity", "paper")
    u, info = ctrl.step(robot.initial_state, 0)
    qp, x = ctrl.qp, ctrl.solution
    assert qp._objective is not None
    ref = 0.5 * x @ (qp.P @ x) + qp.q @ x + qp.cost_constant
    assert qp.objective(x) == pytest.approx(ref, rel=1e-13) and info.cost == pytest.approx(ref, rel=1e-13)


def test_a_kernel_that_fails_leaves_the_numpy_path_with_a_warning(robot, monkeypatch):
    """A numba that imports but cannot compile: the QP warns once per kernel and computes with NumPy."""
    from granmpc.qp import kernels as k

    def broken(*args):
        raise RuntimeError("no LLVM today")

    monkeypatch.setattr(_jit, "compiled", lambda f: broken)
    monkeypatch.setattr(k, "compiled", lambda f: broken)
    with pytest.warns(RuntimeWarning, match="compiled kernel failed"):
        ctrl = study_controller(robot, "granularity", "paper")
    assert ctrl.qp._fused is None and ctrl.qp._residual is None and ctrl.qp.backend._positions
    assert all(hit[3] is None for hit in ctrl.qp.backend._positions.values())
    assert ctrl._flat_frames._kernel is None  # the side choice's push too, at set-up
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (nothing left to warn about inside a step)
        u, info = ctrl.step(robot.initial_state, 0)
    assert info.feasible


def test_the_convergence_measure_and_the_push_equal_numpy():
    """How far the linearisation points moved (compiled) is NumPy's ``max |a - b|``, 0 for no points; the compiled
    push of one obstacle's points is its NumPy operations bit for bit."""
    rng = np.random.default_rng(7)
    diff = _jit.max_abs_difference()
    for n in (0, 1, 5, 168):
        a, b = rng.normal(size=n), rng.normal(size=n)
        assert diff(a, b) == float(np.abs(a - b).max(initial=0.0))
        scale = rng.uniform(0.1, 1.0, size=n)  # (the graded tolerance's factors)
        scaled = _jit.max_abs_difference(scale=scale)
        assert scaled(a, b) == float((np.abs(a - b) * scale).max(initial=0.0))
        assert _jit.max_abs_difference(False, scale)(a, b) == scaled(a, b)  # the NumPy path: the same number
    assert np.isnan(_jit.max_abs_difference(scale=np.ones(2))(np.array([0.0, np.nan]), np.zeros(2)))
    push = _jit.compiled_push()
    assert push is not None
    flat, C, E = rng.normal(size=12), rng.normal(size=12), rng.uniform(0.5, 2.0, size=12)
    at = np.array([2, 3, 4, 5, 8, 9])
    on_axis = np.array([True, False, True, False, True, False])
    for sign in (1, -1):
        r = flat - C
        idx = at[on_axis]
        r[idx] = sign * np.maximum(sign * r[idx], 0.3 * E[idx])
        want = flat.copy()
        want[at] = C[at] + r[at]
        out = np.empty(12)
        push(flat, C, E, at, on_axis, sign, 0.3, out)
        np.testing.assert_array_equal(out, want)


@pytest.mark.parametrize("method", ["granularity", "single_rmpc"])
def test_a_closed_loop_loads_no_kernel_after_the_set_up(robot, method, monkeypatch):
    """Every compiled kernel a step calls is loaded (with the argument types the step passes: a row block of an
    F-ordered matrix is a strided array to numba) while the controller is set up, not inside a timed step: fresh
    dispatchers, then a 12-step closed loop with the side choice adds no signature to any of them."""
    monkeypatch.setattr(_jit, "_CACHE", {})
    ctrl = study_controller(robot, method, "paper")
    assert ctrl.side_choice is not None and ctrl._flat_frames is not None  # (built at set-up)
    loaded = {f.__name__: len(d.signatures) for f, d in _jit._CACHE.items()}
    assert {"_row_block", "_pushed", "_quadratic"} <= set(loaded)
    det, x, rng = robot.models["detailed"], robot.initial_state.copy(), np.random.default_rng(0)
    for k in range(12):
        u, _ = ctrl.step(x, k)
        x = det.A @ x + det.B @ u + rng.uniform(det.disturbance.lower, det.disturbance.upper)
    assert {f.__name__: len(d.signatures) for f, d in _jit._CACHE.items()} == loaded


def test_kernels_load_only_for_a_qp_with_obstacle_rows(robot):
    """A QP without obstacle rows (one convex QP a step) leaves numba unloaded; the robot's QP, whose
    iterations solve several a step, uses the compiled residual, objective and point difference."""
    import subprocess
    import sys

    code = ("import sys\nfrom granmpc.study.reproduction.chain import chain_controller, chain_start\n"
            "c = chain_controller(4)\nc.step(chain_start(4), 0)\n"
            "assert 'numba' not in sys.modules, 'numba loaded'\nassert c.qp._residual is None\nprint('ok')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
    ctrl = study_controller(robot, "granularity", "paper")
    assert ctrl.qp._residual is not None and ctrl.qp._objective is not None
    a, b = np.zeros(3), np.array([0.0, -2.0, 1.0])
    assert ctrl._difference(a, b) == 2.0 and type(ctrl._difference).__name__ == "CPUDispatcher"


_FIRST_RUN = """
import resource, sys
import granmpc._jit as j
from granmpc._warm import warm_up
warm_up()
misses = sum(sum(d.stats.cache_misses.values()) for d in j._CACHE.values())
hits = sum(sum(d.stats.cache_hits.values()) for d in j._CACHE.values())
# this process image's own peak (VmHWM: Linux carries ru_maxrss across exec, so a child of a large process reads the
# parent's peak there)
peak = next(int(line.split()[1]) // 1024 for line in open("/proc/self/status") if line.startswith("VmHWM"))
print(misses, hits, peak, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss // 1024)
"""


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="reads the peak from /proc")
def test_a_first_run_compiles_the_kernels_in_a_child_and_loads_them(tmp_path):
    """With numba's cache empty, the kernels are compiled by a child process and this process only loads them
    (every kernel a cache hit, none compiled here), staying lighter than a process that compiles them itself."""
    import os
    import subprocess
    import sys

    def run(cache, child):
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / cache), "GRANMPC_KERNEL_CHILD": child}
        out = subprocess.run([sys.executable, "-c", _FIRST_RUN], capture_output=True, text=True, timeout=600, env=env)
        assert out.returncode == 0, out.stderr[-2000:]
        return [int(v) for v in out.stdout.split()]

    misses, hits, peak, child_peak = run("a", "1")
    assert misses == 0 and hits >= 7, (misses, hits)  # every kernel loaded from the cache the child wrote
    assert child_peak > 0
    misses_here, _, peak_here, no_child = run("b", "0")
    assert misses_here >= 7 and no_child == 0  # the process compiled them itself, no child
    assert peak < peak_here - 20, (peak, peak_here)  # the compiler's heap stayed in the child
    again = run("a", "1")  # the cache is warm: no child is started
    assert again[0] == 0 and again[3] == 0, again


@pytest.mark.slow
@pytest.mark.skipif(not __import__("os").path.exists("/proc/self/status"), reason="finds the child through /proc")
def test_the_compile_child_ends_with_its_killed_parent(tmp_path):
    """A controller killed (SIGKILL) while its kernels compile in the child leaves no child running."""
    import os
    import signal
    import subprocess
    import sys
    import time

    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"), "GRANMPC_KERNEL_CHILD": "1"}
    parent = subprocess.Popen([sys.executable, "-c", "from granmpc._warm import warm_up; warm_up()"], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def children():
        found = []
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                with open(f"/proc/{pid}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmd = f.read()
            except (OSError, ValueError, IndexError):
                continue
            if cmd.split(b"\0")[1:3] == [b"-m", b"granmpc._warm"] and ppid == parent.pid:
                found.append(pid)
        return found

    seen: list = []
    deadline = time.monotonic() + 60
    while not seen and time.monotonic() < deadline and parent.poll() is None:
        seen = children()
        time.sleep(0.05)
    assert seen, "no compile child started"
    parent.send_signal(signal.SIGKILL)
    parent.wait(timeout=10)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and any(os.path.exists(f"/proc/{p}") and _alive(p) for p in seen):
        time.sleep(0.1)
    assert not any(os.path.exists(f"/proc/{p}") and _alive(p) for p in seen), "the compile child outlived its parent"


def _alive(pid: str) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
