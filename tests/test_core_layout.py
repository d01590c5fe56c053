"""Where each segment's variables sit in the QP's decision vector, and reading a plan back, by hand counts."""

import numpy as np
import pytest

from granmpc import (
    Box,
    Cost,
    GaussianModel,
    Horizon,
    HorizonQP,
    LinearModel,
    Projection,
    Segment,
    SegmentKind,
    lqr_gain,
)
from granmpc.qp.layout import Layout, handover_segments

DT = 0.2
A2 = np.array([[1.0, DT], [0.0, 1.0]])
B2 = np.array([[DT**2 / 2], [DT]])
K2 = lqr_gain(A2, B2, np.diag([1.0, 0.1]), [[0.1]])
KC = 2.0  # the coarse gain, v = -KC z + c

SELECT = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]  # (z, vel) = (p, v)
WITH_INPUT = [[1.0, 0.0, 0.0], [0.0, 1.0, DT]]  # (z, vel) = (p, v + dt a): the projection reads the input


def _horizon(matrix=SELECT, Ns=3, Nl=2):
    """Robust double integrator (2 states, 1 input, Ns steps) then a stochastic integrator (1 state, 1 input)."""
    det = LinearModel(A2, B2, K2, ("p", "v"), ("a",), "det", disturbance=Box.symmetric([0.0, 0.01]))
    co = GaussianModel([[1.0]], [[DT]], [[KC]], ("p",), ("vel",), "coarse", noise_cov=[[0.01]])
    return Horizon([
        Segment(det, Ns, "robust", Cost(np.diag([1.0, 0.1]), [[0.1]]), Box([-5.0, -2.0], [5.0, 2.0]),
                Box([-1.0], [1.0])),
        Segment(co, Nl, "stochastic", Cost([[1.0]], [[0.1]]), Box([-5.0], [5.0]), Box([-2.0], [2.0])),
    ], [Projection(matrix, det, co)], risk=0.9)


def test_columns_of_a_two_segment_horizon_by_hand():
    # segment 0: x_nom at steps 0..3 (4 x 2 = 8 columns), nu at 0..2 (3); segment 1: z at 3..5 (3), c at 3..4 (2)
    lay = Layout.of(_horizon(), 0)
    np.testing.assert_array_equal(lay.x_cols[0], [[0, 1], [2, 3], [4, 5], [6, 7]])
    np.testing.assert_array_equal(lay.u_cols[0], [[8], [9], [10]])
    np.testing.assert_array_equal(lay.x_cols[1], [[11], [12], [13]])
    np.testing.assert_array_equal(lay.u_cols[1], [[14], [15]])
    assert lay.u_end_cols == (None, None)
    assert lay.lift_cols.size == 0 and lay.hand_overs == ()
    assert lay.n_variables == 16
    # every column used exactly once
    used = np.concatenate([c.ravel() for c in (*lay.x_cols, *lay.u_cols)])
    np.testing.assert_array_equal(np.sort(used), np.arange(16))


def test_a_projection_that_reads_the_input_adds_one_input_at_the_switch():
    lay = Layout.of(_horizon(WITH_INPUT), 0)
    np.testing.assert_array_equal(lay.u_end_cols[0], [11])  # nu_Ns, right after segment 0's inputs
    assert lay.u_end_cols[1] is None  # the last segment has nothing to project into
    np.testing.assert_array_equal(lay.x_cols[1], [[12], [13], [14]])
    np.testing.assert_array_equal(lay.u_cols[1], [[15], [16]])
    assert lay.n_variables == 17


def test_lifting_and_hand_over_columns_come_last():
    hz = _horizon()
    assert handover_segments(hz) == [0]
    lay = Layout.of(hz, 5, handover=True)
    np.testing.assert_array_equal(lay.lift_cols, np.arange(16, 21))
    (h,) = lay.hand_overs
    assert h.segment == 0 and h.own_input
    np.testing.assert_array_equal(h.x_cols, [21, 22])  # x_nom_{Ns+1}
    np.testing.assert_array_equal(h.u_cols, [23])  # its own nu_Ns
    assert h.slack_col == 24 and lay.n_variables == 25
    # with the projection's extra input the hand-over shares it: no input of its own
    lay = Layout.of(_horizon(WITH_INPUT), 0, handover=True)
    (h,) = lay.hand_overs
    assert not h.own_input
    np.testing.assert_array_equal(h.u_cols, lay.u_end_cols[0])
    np.testing.assert_array_equal(h.x_cols, [17, 18])
    assert h.slack_col == 19 and lay.n_variables == 20


def test_no_hand_over_without_a_robust_segment_followed_by_a_stochastic_one():
    hz = _horizon()
    robust_only = Horizon([hz.segments[0]])
    assert handover_segments(robust_only) == []
    lay = Layout.of(robust_only, 0, handover=True)
    assert lay.hand_overs == () and lay.n_variables == 4 * 2 + 3


@pytest.mark.parametrize(("matrix", "handover", "n", "free"), [
    (SELECT, False, 16, 6),       # x_nom_0 (2) + nu_0..2 (3) + c_4 (1): z_3 and c_3 are fixed by the projection
    (WITH_INPUT, False, 17, 7),   # ... + nu_3, the projection's input
    (SELECT, True, 20, 8),        # ... + the hand-over's nu_3 and its slack
    (WITH_INPUT, True, 20, 8),    # the hand-over shares nu_3: only its slack more
])
def test_the_qp_of_a_horizon_has_the_hand_counted_sizes(matrix, handover, n, free):
    qp = HorizonQP(_horizon(matrix), handover=handover)
    assert qp.initial.lift_size == 0  # a planar Z has facets: no lifting variables
    assert qp.layout.n_variables == qp.n_variables == n
    assert qp.free_variables == free


def test_a_plan_read_back_from_a_known_vector():
    hz = _horizon()
    lay = Layout.of(hz, 0)
    x = np.arange(lay.n_variables, dtype=float) / 10  # every entry tells its column
    k = 7
    det_plan, coarse_plan = lay.plan(x, hz, k)
    assert det_plan.kind is SegmentKind.ROBUST and det_plan.model == "det"
    assert coarse_plan.kind is SegmentKind.STOCHASTIC and coarse_plan.model == "coarse"
    np.testing.assert_array_equal(det_plan.steps, [7, 8, 9, 10])  # absolute steps k + k_j + i
    np.testing.assert_array_equal(coarse_plan.steps, [10, 11, 12])  # the switch step 10 is in both
    np.testing.assert_allclose(det_plan.states, [[0.0, 0.1], [0.2, 0.3], [0.4, 0.5], [0.6, 0.7]])
    np.testing.assert_allclose(coarse_plan.states, [[1.1], [1.2], [1.3]])
    # inputs u_nom = -K x_nom + nu and v = -K_c z + c
    nu = np.array([0.8, 0.9, 1.0])
    np.testing.assert_allclose(det_plan.inputs[:, 0], nu - det_plan.states[:-1] @ K2[0])
    np.testing.assert_allclose(coarse_plan.inputs[:, 0], [1.4 - KC * 1.1, 1.5 - KC * 1.2])
    assert det_plan.handover_state is None and det_plan.handover_input is None


def test_a_plan_with_the_hand_over_reads_the_extension():
    hz = _horizon()
    lay = Layout.of(hz, 0, handover=True)
    x = np.arange(lay.n_variables, dtype=float)
    det_plan, _ = lay.plan(x, hz, 0)
    np.testing.assert_array_equal(det_plan.handover_state, [16.0, 17.0])
    # u_nom_Ns = -K x_nom_Ns + nu_Ns with x_nom_Ns = (6, 7), nu_Ns = 18
    np.testing.assert_allclose(det_plan.handover_input, [18.0 - K2[0] @ [6.0, 7.0]])


def test_the_primal_shift_moves_every_segment_one_step_earlier():
    lay = Layout.of(_horizon(), 0)
    x = np.arange(lay.n_variables, dtype=float)
    shifted = x[lay.primal_shift()]
    # segment 0: states (0,1)..(6,7) -> (2,3)..(6,7) with the last repeated; inputs 8, 9, 10 -> 9, 10, 10
    np.testing.assert_array_equal(shifted[:8], [2, 3, 4, 5, 6, 7, 6, 7])
    np.testing.assert_array_equal(shifted[8:11], [9, 10, 10])
    np.testing.assert_array_equal(shifted[11:16], [12, 13, 13, 15, 15])
    # with the hand-over, segment 0's new last step is the extension it handed over
    lay = Layout.of(_horizon(), 0, handover=True)
    x = np.arange(lay.n_variables, dtype=float)
    shifted = x[lay.primal_shift()]
    np.testing.assert_array_equal(shifted[6:8], [16, 17])
    assert shifted[10] == 18
    np.testing.assert_array_equal(shifted[16:], [16, 17, 18, 19])
