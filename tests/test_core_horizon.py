"""Horizon chains built by hand: costs, segments, projections, step bookkeeping, errors naming the argument."""

import numpy as np
import pytest

from granmpc import (
    Box,
    Cost,
    DimensionError,
    GaussianModel,
    Horizon,
    LinearModel,
    NotFiniteError,
    Projection,
    Segment,
    SegmentKind,
    ValidationError,
    lqr_gain,
)

DT = 0.2
A2 = np.array([[1.0, DT], [0.0, 1.0]])
B2 = np.array([[DT**2 / 2], [DT]])


def _detailed(disturbance=True, name="detailed"):
    """A 1-D double integrator (position, velocity; acceleration)."""
    K = lqr_gain(A2, B2, np.diag([1.0, 0.1]), [[0.1]])
    D = Box.symmetric([0.0, 0.02]) if disturbance else None
    return LinearModel(A2, B2, K, ("p", "v"), ("a",), name, disturbance=D)


def _coarse(name="coarse", noise=0.01):
    """A single integrator in the position (velocity as input), Gaussian noise."""
    return GaussianModel([[1.0]], [[DT]], [[2.0]], ("p",), ("vel",), name, noise_cov=[[noise]])


def _medium(name="medium"):
    """The double integrator again, with Gaussian noise instead of a bounded disturbance."""
    return GaussianModel.copy_of(_detailed(), name=name)


def _selection(source, target):
    """(p, vel) = (p, v): the coarse model reads the detailed position and velocity."""
    return Projection([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], source, target)


# ---------------------------------------------------------------------------- Cost


def test_cost_defaults_reference_zero_and_terminal_equal_to_q():
    Q = np.diag([2.0, 0.5])
    c = Cost(Q, [[0.1]])
    np.testing.assert_array_equal(c.reference, [0.0, 0.0])
    np.testing.assert_array_equal(c.terminal, Q)
    assert c.Q.dtype == float and c.R.shape == (1, 1)
    t = Cost(Q, [[0.1]], reference=[3, -1], terminal=np.eye(2) * 7)
    np.testing.assert_array_equal(t.reference, [3.0, -1.0])
    np.testing.assert_array_equal(t.terminal, 7 * np.eye(2))


@pytest.mark.parametrize(("kwargs", "error", "name"), [
    ({"Q": [[1.0, 2.0], [0.0, 1.0]], "R": [[1.0]]}, ValidationError, "Q"),      # not symmetric
    ({"Q": np.diag([1.0, -0.1]), "R": [[1.0]]}, ValidationError, "Q"),         # indefinite
    ({"Q": np.eye(2), "R": [[-1.0]]}, ValidationError, "R"),                    # negative
    ({"Q": np.eye(2), "R": [[1.0, 0.0]]}, DimensionError, "R"),                 # not square
    ({"Q": [1.0, 2.0], "R": [[1.0]]}, DimensionError, "Q"),                     # a vector
    ({"Q": [[1.0, 0.0], [0.0, np.nan]], "R": [[1.0]]}, NotFiniteError, "Q"),
    ({"Q": np.eye(2), "R": [[1.0]], "reference": [1.0, 2.0, 3.0]}, DimensionError, "reference"),
    ({"Q": np.eye(2), "R": [[1.0]], "reference": [1.0, np.inf]}, NotFiniteError, "reference"),
    ({"Q": np.eye(2), "R": [[1.0]], "terminal": np.eye(3)}, DimensionError, "terminal"),
    ({"Q": np.eye(2), "R": [[1.0]], "terminal": -10 * np.eye(2)}, ValidationError, "terminal"),  # a non-convex QP
    ({"Q": np.eye(2), "R": [[1.0]], "terminal": [[1.0, 1.0], [0.0, 1.0]]}, ValidationError, "terminal"),
])
def test_cost_rejects_bad_weights_naming_the_argument(kwargs, error, name):
    with pytest.raises(error, match=rf"\b{name}\b"):
        Cost(**kwargs)


def test_error_classes_form_one_hierarchy_under_value_error():
    assert issubclass(DimensionError, ValidationError) and issubclass(NotFiniteError, ValidationError)
    assert issubclass(ValidationError, ValueError)


# ---------------------------------------------------------------------------- Segment


def test_segment_normalises_kind_and_steps():
    det = _detailed()
    s = Segment(det, np.int64(4), "robust", Cost(np.eye(2), [[1.0]]))
    assert s.kind is SegmentKind.ROBUST and type(s.steps) is int and s.steps == 4
    st = Segment(_coarse(), 2, SegmentKind.STOCHASTIC, Cost([[1.0]], [[1.0]]), risk=0.9)
    assert st.kind is SegmentKind.STOCHASTIC and st.risk == 0.9


@pytest.mark.parametrize("steps", [0, -3, 2.5, True, "3"])
def test_segment_steps_must_be_a_positive_integer(steps):
    with pytest.raises(ValidationError, match="steps"):
        Segment(_detailed(), steps, "robust", Cost(np.eye(2), [[1.0]]))


def test_segment_kind_must_be_known_and_the_error_lists_the_choices():
    with pytest.raises(ValidationError, match=r"kind must be one of 'robust', 'stochastic'; got 'tube'"):
        Segment(_detailed(), 3, "tube", Cost(np.eye(2), [[1.0]]))


def test_segment_kind_must_fit_the_model():
    cost2 = Cost(np.eye(2), [[1.0]])
    with pytest.raises(ValidationError, match="without disturbance"):
        Segment(_detailed(disturbance=False), 3, "robust", cost2)
    with pytest.raises(ValidationError, match="robust segment needs a LinearModel.*GaussianModel"):
        Segment(_medium(), 3, "robust", cost2)
    with pytest.raises(ValidationError, match="stochastic segment needs a GaussianModel.*LinearModel"):
        Segment(_detailed(), 3, "stochastic", cost2)


def test_segment_cost_must_fit_the_model():
    with pytest.raises(ValidationError, match=r"cost of segment on model 'detailed'.*expected \(2, 2\) and \(1, 1\)"):
        Segment(_detailed(), 3, "robust", Cost(np.eye(3), [[1.0]]))


@pytest.mark.parametrize(("name", "value"), [
    ("state_set", Box([-1.0], [1.0])),          # 1-D for a 2-state model
    ("input_set", Box([-1.0, -1.0], [1.0, 1.0])),
    ("input_rate", Box([-1.0, -1.0], [1.0, 1.0])),
    ("state_set", np.array([1.0, 1.0])),        # not a set at all
])
def test_segment_sets_must_have_the_models_dimension(name, value):
    with pytest.raises(ValidationError, match=rf"{name} of the segment on model 'detailed'"):
        Segment(_detailed(), 3, "robust", Cost(np.eye(2), [[1.0]]), **{name: value})


@pytest.mark.parametrize("risk", [0.5, 1.0, 0.2, "high"])
def test_segment_risk_must_lie_strictly_between_one_half_and_one(risk):
    with pytest.raises(ValidationError, match="risk"):
        Segment(_coarse(), 3, "stochastic", Cost([[1.0]], [[1.0]]), risk=risk)


# ---------------------------------------------------------------------------- Projection


def test_projection_maps_states_and_inputs_and_projects_sets_by_hand():
    det, co = _detailed(), _coarse()
    # (p_c, vel) = (2 p, -v + 0 a): a scaled selection with a negative scale
    P = Projection([[2.0, 0.0, 0.0], [0.0, -1.0, 0.0]], det, co)
    z, v = P([1.5, 0.25], [3.0])
    np.testing.assert_allclose(z, [3.0])
    np.testing.assert_allclose(v, [-0.25])
    assert not P.uses_input
    Xi, V = P.project_sets(Box([-1.0, -0.5], [2.0, 1.5]), Box([-3.0], [3.0]))
    np.testing.assert_allclose([Xi.lower, Xi.upper], [[-2.0], [4.0]])
    np.testing.assert_allclose([V.lower, V.upper], [[-1.5], [0.5]])  # the scale -1 swaps the bounds
    Px, Pu = P.state_part
    np.testing.assert_array_equal(Px, [[2.0, 0.0]])
    np.testing.assert_array_equal(Pu, [[0.0]])
    # the error map (P_x - P_u K) of a projection that reads the input
    Pi = Projection([[1.0, 0.0, 0.0], [0.0, 1.0, DT]], det, co)
    assert Pi.uses_input
    np.testing.assert_allclose(Pi.error_map(), [[1.0, 0.0]])


def test_projection_must_be_surjective_and_shaped_for_its_models():
    det, co = _detailed(), _coarse()
    with pytest.raises(ValidationError, match="surjective"):
        Projection([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], det, co)
    with pytest.raises(DimensionError, match="projection matrix"):
        Projection(np.eye(3), det, co)


# ---------------------------------------------------------------------------- Horizon


def _chain(steps=(3, 4, 5), risk=0.8):
    """detailed (robust) -> medium (stochastic) -> coarse (stochastic)."""
    det, med, co = _detailed(), _medium(), _coarse()
    segs = [
        Segment(det, steps[0], "robust", Cost(np.eye(2), [[0.1]]), Box([-5.0, -2.0], [5.0, 2.0]), Box([-1.0], [1.0])),
        Segment(med, steps[1], "stochastic", Cost(np.eye(2), [[0.1]]), Box([-5.0, -2.0], [5.0, 2.0])),
        Segment(co, steps[2], "stochastic", Cost([[1.0]], [[0.1]]), Box([-5.0], [5.0])),
    ]
    projs = [Projection.identity(det, med), _selection(med, co)]
    return Horizon(segs, projs, risk=risk), segs, projs


def test_horizon_step_bookkeeping_of_a_three_segment_chain():
    hz, segs, projs = _chain((3, 4, 5))
    assert hz.length == 12
    assert hz.starts == [0, 3, 7]
    assert isinstance(hz.segments, tuple) and isinstance(hz.projections, tuple)
    assert [s.kind for s in hz.segments] == [SegmentKind.ROBUST, SegmentKind.STOCHASTIC, SegmentKind.STOCHASTIC]
    assert hz.segment_risk(1) == hz.segment_risk(2) == 0.8
    # each projection links the last state of one segment to the first of the next
    for j, P in enumerate(hz.projections):
        assert P.source is hz.segments[j].model and P.target is hz.segments[j + 1].model
    single = Horizon([segs[0]])
    assert single.length == 3 and single.starts == [0] and single.risk is None


def test_a_segments_own_risk_overrides_the_horizons_and_can_replace_it():
    det, co = _detailed(), _coarse()
    segs = [Segment(det, 2, "robust", Cost(np.eye(2), [[0.1]])),
            Segment(co, 3, "stochastic", Cost([[1.0]], [[0.1]]), risk=0.95)]
    hz = Horizon(segs, [_selection(det, co)])  # no horizon risk needed: the stochastic segment has its own
    assert hz.risk is None and hz.segment_risk(1) == 0.95
    hz2 = Horizon(segs, [_selection(det, co)], risk=0.7)
    assert hz2.segment_risk(1) == 0.95 and hz2.risk == 0.7


def test_horizon_rejects_missing_or_wrong_projections():
    hz, segs, projs = _chain()
    with pytest.raises(ValidationError, match="at least one segment"):
        Horizon([])
    with pytest.raises(ValidationError, match=r"projections: expected 2 .* got 1"):
        Horizon(segs, projs[:1], risk=0.8)
    with pytest.raises(ValidationError, match=r"projections: expected 0 .* got 1"):
        Horizon(segs[:1], projs[:1])
    # the right matrix between the wrong models: named by its index
    swapped = [projs[0], _selection(_medium("other"), segs[2].model)]
    with pytest.raises(ValidationError, match=r"projections\[1\] must map model 'medium' to 'coarse'.*'other'"):
        Horizon(segs, swapped, risk=0.8)


def test_horizon_risk_is_required_for_stochastic_segments_and_checked():
    _, segs, projs = _chain()
    with pytest.raises(ValidationError, match="risk is required"):
        Horizon(segs, projs)
    for bad in (0.5, 1.0, 1.5):
        with pytest.raises(ValidationError, match=r"risk must satisfy 0.5 < risk < 1"):
            Horizon(segs, projs, risk=bad)
