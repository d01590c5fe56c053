"""numba's first compile of the kernels, in a short-lived child process (``python -m granmpc._warm``).

On a machine whose numba cache holds none of the kernels yet (a fresh install, or after an upgrade changed their
source), the first controller with obstacle rows would compile them in its own process: about 6 s and, for
LLVM's compiler, some 55 MB of heap that the process keeps for its whole life (the allocator does not hand it
back).  :func:`granmpc._jit.compiled` runs this module instead, once, in a child process that builds and steps a
small controller of the same shape as the robot's (an ellipse and a box, a robust and a stochastic segment, the
condensed back-end, the side choice), so that every kernel is compiled with the signatures the controllers call it
with and written to numba's cache; the parent then loads them from the cache (``GRANMPC_KERNEL_CHILD=0``: compile
in the process itself, as before).  A kernel the child did not compile for some signature is compiled where it is
first called, as without the child.  The child ends with its parent (a killed controller leaves no compile running;
numba writes each cache file whole, by renaming it into place).
"""

from __future__ import annotations

import numpy as np


def warm_up() -> None:
    """Build and step a small controller (every compiled kernel is called, and so compiled and cached)."""
    from .constraints import BoxObstacle, EllipseObstacle
    from .controller import Controller

    horizon, A, B = _horizon()
    pos = ("p1", "p2")
    obstacles = [EllipseObstacle([6, 0], [1, 1], velocity=[0.6, 0], dt=0.2, coordinates=pos),
                 BoxObstacle([11, 2], [15, 3], margin=0.5, coordinates=pos)]
    ctrl = Controller(horizon, obstacles)
    x = np.zeros(4)
    for k in range(3):
        u, _ = ctrl.step(x, k)
        x = A @ x + B @ u


def _horizon():
    """A planar double integrator (robust, tube MPC) then a point mass (stochastic), as the paper's study has them."""
    from .horizon import Cost, Horizon, Segment
    from .models import GaussianModel, LinearModel, Projection
    from .sets import Box

    dt = 0.2
    A = np.array([[1, dt, 0, 0], [0, 1, 0, 0], [0, 0, 1, dt], [0, 0, 0, 1]], dtype=float)
    B = np.array([[dt**2 / 2, 0], [dt, 0], [0, dt**2 / 2], [0, dt]])
    K = np.array([[3.77, 4.67, 0, 0], [0, 0, 3.77, 4.67]])
    detailed = LinearModel(A, B, K, ("p1", "v1", "p2", "v2"), ("a1", "a2"), "detailed",
                           disturbance=Box.symmetric([0, 0.1, 0, 0.1]))
    coarse = GaussianModel(np.eye(2), dt * np.eye(2), np.diag([2.32, 4.14]), ("p1", "p2"), ("v1", "v2"), "coarse",
                           G=np.eye(2), noise_cov=0.1 * np.eye(2))
    M = np.zeros((4, 6))
    M[0, 0] = M[1, 2] = M[2, 1] = M[3, 3] = 1
    proj = Projection(M, detailed, coarse)
    X, U = Box([-np.inf, -3, -0.5, -3], [np.inf, 3, 2.5, 3]), Box([-3, -3], [3, 3])
    Xi, V = proj.project_sets(X, U)
    return Horizon([
        Segment(detailed, 7, "robust", Cost(np.diag([1, .1, 1, .1]), .1 * np.eye(2), [19, 0, 0, 0]), X, U),
        Segment(coarse, 13, "stochastic", Cost(np.eye(2), .1 * np.eye(2), [19, 0]), Xi, V,
                input_rate=Box([-0.6, -0.6], [0.6, 0.6])),
    ], [proj], risk=0.8), A, B


#: the child checks this often (seconds) whether its parent is still there
PARENT_POLL_S = 0.2


def _end_with_parent() -> None:
    """End this process when its parent is gone (a killed controller leaves no compile behind it): a daemon thread
    polls ``getppid`` (numba's compiler, Python, lets it run between its steps)."""
    import os
    import threading
    import time

    # the parent's id as it started this child (it may be gone already, this one handed to another parent)
    parent = int(os.environ.get("GRANMPC_WARM_PARENT", os.getppid()))
    if os.getppid() != parent:
        os._exit(1)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="granmpc-warm-parent-watch").start()


if __name__ == "__main__":  # pragma: no cover - run as a child process by granmpc._jit
    _end_with_parent()
    warm_up()
