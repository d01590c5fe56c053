"""A controller made fresh at any state of a closed loop finds the best plan (the recovery phase, the side choice).

At the 81 states of the rule :data:`~granmpc.study.reproduction.side_check.FRESH_SEEDS` x
:data:`~granmpc.study.reproduction.side_check.FRESH_STEPS` (the three methods' own closed loops, before, beside
and after the
moving obstacle), a controller made with the study's defaults is asked for one step.  Its plan is priced by the
reference NLP's objective and checked against the reference's exact constraints; the reference runs IPOPT from
six starts none of which comes from the controller (above, below, behind, two random walks, the held state).
Measured: 81 of 81 within 1 % (79 before the side choice's unobstructed plan's starts, the two others then +2.8 % and
+2.2 %), every plan accepted; with the recovery phase off
(the iterations as before it) 47 of 81 and 14 states without a plan the reference accepts.
"""

import numpy as np
import pytest

from granmpc.solvers.reference import have_casadi
from granmpc.study.reproduction.side_check import FRESH_SEEDS, check_fresh, fresh_states

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not have_casadi(), reason="needs casadi (extra granmpc[nlp])")]

TOLERANCE = 0.01  #: a plan within 1 % of the best reference start
SHARE = 0.98  #: ... at this share of the states at least (81 of 81 measured; 79 without the unobstructed plan)


def test_fresh_controllers_find_the_best_plan(robot):
    rows = []
    for method in ("granularity", "single_rsmpc", "single_rmpc"):
        for seed in FRESH_SEEDS:
            rows += check_fresh(robot, method, fresh_states(robot, method, seed), seed)
    assert len(rows) >= 80
    solved = [r for r in rows if np.isfinite(r.best)]
    assert len(solved) >= 80  # the reference found a feasible plan at (nearly) every state
    # no state without a plan of the controller's own that meets every exact constraint where the reference has one
    missing = [(r.method, r.seed, r.k, r.status) for r in solved if not r.feasible]
    assert missing == []
    within = [r for r in solved if r.within <= TOLERANCE]
    worst = sorted(((r.within, r.method, r.seed, r.k) for r in solved), reverse=True)[:5]
    assert len(within) >= SHARE * len(solved), worst
